"""Scenario files: every shipped file loads and validates; bad files fail listing every problem."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from districtfr.core.contract import Constraints
from districtfr.core.paths import REPO, shared_data_dir
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import ScenarioError, apply_overrides, load_scenario, parse_scenario, resolve
from districtfr.models.twosite import PLANT

SCENARIOS = sorted((REPO / "scenarios").glob("*.toml"))


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


MINIMAL = """
[controller]
type = "feedforward"
"""


def test_scenarios_directory_is_not_empty():
    names = {p.name for p in SCENARIOS}
    assert {"open_loop.toml", "open_loop_day.toml"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.name for p in SCENARIOS])
def test_every_shipped_scenario_loads_and_validates(path):
    """Schema, signal file and its coverage of the run, controller settings (through the
    controller's own factory) and the plant (FMU interface check) — everything `cosim run` checks
    before the first step."""
    sc = load_scenario(path)
    prep = prepare(sc)
    try:
        assert prep.settings.n_steps >= 1
        assert prep.controller.preview_length >= 1
        json.dumps(resolve(sc))  # metadata must be JSON
    finally:
        prep.plant.close()


def test_open_loop_scenarios_have_the_documented_lengths():
    sc = load_scenario(REPO / "scenarios" / "open_loop.toml")
    assert (sc.run.t_start_s, sc.n_steps()) == (-180.0, 1290)
    assert sc.controller.type == "feedforward" and sc.plant.kind == "fmu"
    assert sc.signal.file == shared_data_dir().resolve() / "regd_paper_40min_2s.csv"
    day = load_scenario(REPO / "scenarios" / "open_loop_day.toml")
    assert (day.run.t_start_s, day.n_steps()) == (0.0, 43_200)


def test_defaults(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL))
    assert sc.name == "s"
    assert sc.plant.kind == "fmu" and sc.plant.fallback
    assert (sc.run.ts_s, sc.run.t_start_s, sc.run.duration_s) == (2.0, -180.0, None)
    assert sc.constraints == PLANT.default_constraints == Constraints((730.0, 830.0), (0.0, 0.0), (1.0, 1.0))
    # y2 reference: the model's equilibrium at nominal power, 1.686667 MJ/s (the independently computed reference)
    assert sc.setpoints() == {"y2_mjps": pytest.approx(1.686667, abs=1e-6)}
    # duration from the signal: its last sample (t = 2400 s) is used by the last decision
    from districtfr.cosim.market.pjm import load_regd
    assert sc.n_steps(load_regd(sc.signal.file)) == (2400 - (-180)) // 2 + 1


def test_unknown_keys_everywhere_are_listed_at_once(tmp_path):
    p = write(tmp_path, """
        nmae = "typo"
        [plant]
        knd = "fmu"
        [plant.params]
        Q_L9 = 1.0
        [signal]
        amplitude = 2.0
        [run]
        duraton_s = 10
        [constraints]
        band = [1, 2]
        [extra]
        x = 1
        [controller]
        type = "feedforward"
    """.replace("\n        ", "\n"))
    sc_text = p.read_text().replace('knd = "fmu"', 'knd = "fmu"\nkind = "python"')
    p.write_text(sc_text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    paths = [q.split(":")[0] for q in exc.value.problems]
    assert sorted(paths) == sorted(["nmae", "extra", "plant.knd", "plant.params.Q_L9", "signal.amplitude",
                                    "run.duraton_s", "constraints.band"])
    assert "unknown key" in str(exc.value)


def test_wrong_types_and_values_are_listed_at_once(tmp_path):
    p = write(tmp_path, """
[plant]
kind = "gpu"
substep_s = -1
initial_state = [1, 2]
[plant.params]
Q_L2 = "five"
[plant.variables]
u1 = 3
[signal]
nominal_mw = "5"
[run]
ts_s = 0
duration_s = 7.0
clip_inputs = "yes"
[constraints]
pressure_band_kpa = [830, 730]
u_max = [1.0]
[controller]
type = "no_such_controller"
""")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    got = {q.split(":")[0] for q in exc.value.problems}
    assert got == {"plant.kind", "plant.substep_s", "plant.initial_state", "plant.params.Q_L2",
                   "plant.variables.u1", "signal.nominal_mw", "run.ts_s", "run.clip_inputs",
                   "constraints.pressure_band_kpa", "constraints.u_max", "controller.type"}


def test_duration_must_be_whole_steps_and_controller_section_is_required(tmp_path):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, "[run]\nduration_s = 7.0\n"))
    msg = str(exc.value)
    assert "run.duration_s" in msg and "whole number of steps" in msg
    assert "controller: missing section" in msg


def test_duration_counts_from_t0_and_the_lead_in_comes_on_top(tmp_path):
    """``run.duration_s`` is where the run ends (t = 0 is the signal's start); the lead-in from
    ``t_start_s`` < 0 is added: the paper's 40-min runs are 180 s + 2400 s = 1,290 steps."""
    p = write(tmp_path, MINIMAL)
    for over, n in ((["run.duration_s=600"], 390), (["run.duration_s=0"], 90),
                    (["run.duration_s=600", "run.t_start_s=0"], 300),
                    (["run.duration_s=600", "run.t_start_s=-20"], 310)):
        assert load_scenario(p, over).n_steps() == n, over
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p, ["run.duration_s=-180"])
    assert "run.duration_s" in str(exc.value) and "at least one step after run.t_start_s" in str(exc.value)
    # the paper scenarios keep their published 1,290 steps from t = −180 s
    for f in sorted((REPO / "scenarios").glob("*.toml")):
        if f.stem.startswith("fig") or f.stem in ("min_heat_flow", "open_loop"):
            sc = load_scenario(f)
            assert (sc.run.t_start_s, sc.run.duration_s, sc.n_steps()) == (-180.0, 2400.0, 1290), f.name


def test_model_parameter_values_are_checked(tmp_path):
    with pytest.raises(ScenarioError, match="Q_L2=-1"):
        load_scenario(write(tmp_path, MINIMAL + "[plant.params]\nQ_L2 = -1.0\n"))


def test_overrides(tmp_path):
    p = write(tmp_path, MINIMAL)
    sc = load_scenario(p, ["run.duration_s=420", "controller.gain=0.5", "plant.kind=python",
                           "constraints.pressure_band_kpa=false", "plant.params.Q_L2=5.5"])
    assert sc.run.duration_s == 420.0 and sc.n_steps() == 300  # t = −180 … 420 s
    assert sc.controller.settings["gain"] == 0.5
    assert sc.plant.kind == "python"  # a bare word is a string
    assert sc.constraints.pressure_band_kpa is None
    assert sc.plant_params().Q_L2 == 5.5 and sc.model_params().Q_L2 == 5.0  # truth, not the model
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p, ["run.duration_s", "run.nope=1", "controller.type.x=1"])
    msg = str(exc.value)
    assert "expected key=value" in msg and "run.nope" in msg and "controller.type is not a table" in msg


def test_apply_overrides_does_not_touch_the_input():
    raw = {"run": {"ts_s": 2.0}}
    out, problems = apply_overrides(raw, ["run.ts_s=1.0", "signal.file='x.csv'"])
    assert raw == {"run": {"ts_s": 2.0}} and not problems
    assert out == {"run": {"ts_s": 1.0}, "signal": {"file": "x.csv"}}


def test_signal_file_resolution(tmp_path):
    # next to the scenario file first
    (tmp_path / "mine.csv").write_text("t_s,regd\n0,0\n2,0.5\n4,1\n")
    sc = load_scenario(write(tmp_path, MINIMAL + '[signal]\nfile = "mine.csv"\n'))
    assert sc.signal.file == (tmp_path / "mine.csv").resolve()
    # then the shared data directory
    sc = load_scenario(write(tmp_path, MINIMAL + '[signal]\nfile = "regd_alt_40min_2s.csv"\n'))
    assert sc.signal.file.name == "regd_alt_40min_2s.csv" and sc.signal.file.is_file()
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, MINIMAL + '[signal]\nfile = "nothing.csv"\n'))
    assert "signal.file" in str(exc.value) and str(tmp_path) in str(exc.value)


def test_prepare_collects_signal_controller_and_plant_problems(tmp_path):
    """A misspelled controller key and an FMU that does not exist are found in one pass of the
    schema; then a signal too short for the run and a controller the factory rejects (a back-off
    wider than the band) are found by ``prepare``: one error with both."""
    (tmp_path / "short.csv").write_text("t_s,regd\n0,0\n2,0.5\n4,1\n")
    text = """
[plant]
kind = "fmu"
fmu = "missing.fmu"
[signal]
file = "short.csv"
[run]
duration_s = 400
[controller]
type = "feedforward"
gian = 2
"""
    with pytest.raises(ScenarioError) as exc:
        load_scenario(write(tmp_path, text))
    paths = sorted(q.split(":")[0] for q in exc.value.problems)
    assert paths == ["controller.gian", "plant.fmu"]      # one pass: both at once
    assert "known: gain, u_nom" in str(exc.value)
    text = text.replace('fmu = "missing.fmu"', "").replace('type = "feedforward"\ngian = 2',
                                                          'type = "ltv_mpc"\nbackoff_kpa = 60.0')
    sc = load_scenario(write(tmp_path, text))
    with pytest.raises(ScenarioError) as exc:
        prepare(sc, plant_kind="python")
    msg = str(exc.value)
    assert "signal.file" in msg and "run needs" in msg
    assert "controller:" in msg and "back-off 60" in msg
    assert len(exc.value.problems) == 2


def test_malformed_signal_is_a_scenario_problem(tmp_path):
    (tmp_path / "bad.csv").write_text("t_s,regd\n0,0\n2,zwei\n4,1\n")
    sc = load_scenario(write(tmp_path, MINIMAL + '[signal]\nfile = "bad.csv"\n[run]\nduration_s = 4\n'))
    with pytest.raises(ScenarioError, match="line 3"):
        prepare(sc, plant_kind="python")


def test_python_plant_rejects_fmu_only_parameters(tmp_path):
    with pytest.raises(ScenarioError, match="plant.params.heat_demand_site2"):
        load_scenario(write(tmp_path, MINIMAL + '[plant]\nkind = "python"\n[plant.params]\nheat_demand_site2 = 5.0\n'))
    # for an FMU the name may be the FMU's own parameter: checked when the FMU is loaded
    sc = load_scenario(write(tmp_path, MINIMAL + '[plant.params]\nheat_demand_site2 = 5.0\n'))
    with pytest.raises(ScenarioError, match="parameter heat_demand_site2: missing"):
        prepare(sc)


def test_resolve_is_complete_and_json(tmp_path):
    sc = load_scenario(write(tmp_path, MINIMAL + "[run]\nduration_s = 20\n"))
    r = resolve(sc)
    assert set(r) == {"name", "description", "source", "plant", "signal", "run", "constraints", "controller",
                      "figure", "model", "sensors", "disturbances", "supervisor"}
    assert r["run"]["deadline_s"] == 2.0 and r["signal"]["y2_ref_mjps"] == pytest.approx(1.686667, abs=1e-6)
    assert r["constraints"]["pressure_band_kpa"] == [730.0, 830.0]
    json.dumps(r)


def test_parse_scenario_from_a_dict():
    sc = parse_scenario({"controller": {"type": "feedforward", "u_nom": "model"}})
    assert sc.controller.settings["u_nom"] == "model"
    with pytest.raises(TypeError):
        sc.controller.settings["gain"] = 1.0  # frozen: read-only mapping


def test_no_compiler_falls_back_to_the_python_plant_with_a_warning(monkeypatch):
    """The documented fallback: ensure_fmu() warns and returns None where no C compiler exists."""
    import warnings

    import districtfr.fmus.build
    from districtfr.models.twosite.plant import PythonPlant

    def no_compiler(spec, path=None, fmi_version=2):
        warnings.warn("no C compiler found: falling back to the Python plant", RuntimeWarning, stacklevel=2)
        return None

    monkeypatch.setattr(districtfr.fmus.build, "ensure_fmu", no_compiler)
    sc = load_scenario(REPO / "scenarios" / "open_loop.toml")
    with pytest.warns(RuntimeWarning, match="falling back to the Python plant"):
        prep = prepare(sc)
    assert isinstance(prep.plant, PythonPlant)
    assert prep.plant_info["kind"] == "python" and prep.plant_info["fallback_from"] == "fmu"
    assert any("no C compiler" in w for w in prep.warnings)
    sc = load_scenario(REPO / "scenarios" / "open_loop.toml", ["plant.fallback=false"])
    with pytest.raises(ScenarioError, match="plant.fallback = false"):
        prepare(sc)


def test_cosim_run_without_a_scenario_runs_fig6_else_the_open_loop(monkeypatch, tmp_path, capsys):
    """`cosim run` alone: the paper's Fig. 6 case; a package that ships only the open-loop scenario
    runs that one instead."""
    import shutil

    from districtfr.cosim import scenario as scenario_module
    from districtfr.cosim.cli.main import main

    assert main(["run", "--check", "--plant", "python"]) == 0
    assert capsys.readouterr().out.startswith(str(REPO / "scenarios" / "fig6.toml") + ": valid; 1290 steps")
    shutil.copy(REPO / "scenarios" / "open_loop.toml", tmp_path / "open_loop.toml")
    monkeypatch.setattr(scenario_module, "scenarios_dir", lambda: tmp_path)
    assert main(["run", "--check", "--plant", "python"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(str(tmp_path / "open_loop.toml") + ": valid") and "controller feedforward" in out
