"""The house takes any plant and any market without an edit outside their own packages.

* a toy plant package (``tests/toyplant``: one steam drum, one input named ``fuel``, its own
  description, supervisor view and controller) runs through the loop, the recorder, the scenario
  parser, the supervisor, the metrics, the figures and the CLI; every number is checked against the
  drum's closed-form response;
* a second market (``tests/toymarket.py``, one module) is one registry line away from a run scored
  and settled by its rules, checked against the rules computed here by hand.
"""
from __future__ import annotations

import ast
import json

import numpy as np
import pandas as pd
import pytest

from districtfr.core.paths import REPO
from districtfr.cosim.cli.main import main
from districtfr.cosim.loop.master import MasterSettings, run, trajectory_columns
from districtfr.cosim.loop.recording import RunRecorder, load_run
from districtfr.cosim.market import base as market_base
from districtfr.cosim.market.base import RegulationReference
from districtfr.cosim.market.signal import MarketSignal
from districtfr.cosim.metrics import compute_metrics
from tests import toymarket, toyplant

TOY = REPO / "tests" / "toyplant"
SCENARIO = TOY / "toy.toml"


def _drum_pressure(fuel: np.ndarray, p: toyplant.ToyParams, dt_s: float) -> np.ndarray:
    """The drum pressure at each t_k for the fuel held over each step: closed form."""
    return toyplant.NOMINAL_KPA + np.concatenate(([0.0], np.cumsum(p.gain_kpa_per_s * (fuel[:-1] - p.load) * dt_s)))


def test_the_toy_package_uses_only_the_contract():
    """What makes it pluggable: it imports the core contract, nothing of the loop or the two-site plant."""
    imported = set()
    for f in TOY.glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                imported.add(node.module)
            elif isinstance(node, ast.Import):
                imported.update(a.name for a in node.names)
    ours = {m for m in imported if m.startswith("districtfr")}
    assert ours and all(m.startswith("districtfr.core.") for m in ours), ours


def test_the_loop_and_the_recorder_take_the_toy_plant(tmp_path):
    sig = MarketSignal(t_s=np.arange(200) * 2.0, values=np.sin(np.arange(200) / 15.0), dt_s=2.0, source="sine")
    ref = RegulationReference(sig, "power_mw", nominal_mw=5.0, amplitude_mw=1.0)
    params = toyplant.ToyParams()
    rec = RunRecorder(tmp_path / "run", metadata={"scenario": {"name": "toy"}})
    res = run(toyplant.ToyPlant(params), toyplant.ToyFeedForward(params.p_max_mw), ref,
              MasterSettings(n_steps=150, t0_s=-10.0), rec)
    assert res.status == "complete"
    traj, meta = load_run(tmp_path / "run")
    assert list(traj.columns) == trajectory_columns(toyplant.PLANT, ("power_mw",), ["fuel_cmd"])
    assert meta["steps_completed"] == 150
    # the law: fuel = reference / p_max; the plant: power = p_max · fuel applied, drum in closed form
    np.testing.assert_allclose(traj["fuel"], traj["power_ref_mw"] / params.p_max_mw, rtol=0, atol=1e-15)
    np.testing.assert_allclose(traj["power_mw"].iloc[1:], params.p_max_mw * traj["fuel"].iloc[:-1], atol=1e-12)
    np.testing.assert_allclose(traj["drum_kpa"], _drum_pressure(traj["fuel"].to_numpy(), params, 2.0), atol=1e-9)
    np.testing.assert_array_equal(traj["p"], traj["drum_kpa"])          # the state under its own name
    assert set(traj["status"]) == {"OPEN_LOOP"}
    # metrics named from the toy's own outputs and input
    m = compute_metrics(traj, model=toyplant.PLANT, band_kpa=(760.0, 800.0), u_min=(0.0,), u_max=(1.0,),
                        t_from_s=0.0)
    sel = traj[traj["t_s"] >= 0]
    assert m["power_err_rms_mw"] == pytest.approx(np.sqrt(np.mean((sel.power_mw - sel.power_ref_mw) ** 2)))
    assert m["drum_max_kpa"] == pytest.approx(sel.drum_kpa.max()) and "fuel_saturated_time_s" in m
    assert not any(k.startswith(("y1", "y2", "pressure", "u1")) for k in m)


def test_the_cli_runs_scores_and_draws_the_toy_scenario(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(SCENARIO), "--quiet", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "toy: complete, 310 steps" in text and "power error RMS [MW]" in text and "drum max [kPa]" in text
    traj, meta = load_run(out)
    assert meta["scenario"]["plant"]["model"] == "tests.toyplant:PLANT"
    assert meta["controller"] == {"type": "tests.toyplant:from_settings", "name": "toy_feedforward"}
    # the reference is the market's: nominal + amplitude · RegD, the scenario's 0.5 MW
    np.testing.assert_allclose(traj["power_ref_mw"], 5.0 + 0.5 * traj["signal"], atol=1e-12)
    p = toyplant.ToyParams()
    np.testing.assert_allclose(traj["drum_kpa"], _drum_pressure(traj["fuel"].to_numpy(), p, 2.0), atol=1e-9)
    metrics = json.loads((out / "metrics.json").read_text())
    sel = traj[traj["t_s"] >= 0]
    assert metrics["power_err_rms_mw"] == pytest.approx(np.sqrt(np.mean((sel.power_mw - sel.power_ref_mw) ** 2)))
    assert metrics["pjm_n_windows"] == 2 and 0.0 < metrics["pjm_composite"] <= 1.0
    assert (out / "figures" / "run.png").stat().st_size > 10_000
    assert not (out / "figures" / "portrait.png").exists()   # the toy draws no (y1, y2) portrait


def test_the_toy_supervisor_trips_and_holds_the_drum(tmp_path, capsys):
    """A band the open-loop law cannot hold: the toy's own safety trips it, its safe law (fire at
    the load) holds the pressure, the run says so in its status and exit code."""
    out = tmp_path / "run"
    rc = main(["run", str(SCENARIO), "--quiet", "--no-figures", "--out", str(out),
               "--set", "constraints.pressure_band_kpa=[779.5, 780.5]", "--set", "supervisor.pressure_margin_kpa=1.0"])
    assert rc == 3
    traj, meta = load_run(out)
    assert meta["status"].startswith("tripped")
    k = int(np.flatnonzero(traj["safe_mode"].to_numpy(bool))[0])
    assert abs(traj["drum_kpa"].iloc[k] - 780.0) > 1.5                  # tripped beyond band + margin
    held = traj.iloc[k + 1:]
    np.testing.assert_allclose(held["fuel"], toyplant.ToyParams().load)
    assert np.ptp(held["drum_kpa"]) < 1e-9                              # the drum holds


def test_bad_toy_settings_are_listed(tmp_path, capsys):
    rc = main(["run", str(SCENARIO), "--quiet", "--out", str(tmp_path / "r"), "--set", "controller.p_max=1",
               "--set", "plant.params.gain=2", "--set", "plant.initial_state=[1, 2]"])
    assert rc == 2
    err = capsys.readouterr().err
    for what in ("controller.p_max", "gain", "plant.initial_state"):
        assert what in err, err


# ------------------------------------------------------------------------------------- market seam
@pytest.fixture
def flat_market(monkeypatch, tmp_path):
    monkeypatch.setitem(market_base.MARKETS, "toy_flat", "tests.toymarket:MARKET")   # the one line
    t = np.arange(0.0, 3600.0, 2.0)
    dispatch = np.round(0.6 * np.sin(2 * np.pi * t / 1200.0), 6)
    f = tmp_path / "dispatch.csv"
    pd.DataFrame({"t_s": t, "dispatch": dispatch}).to_csv(f, index=False)
    return f


def test_a_second_market_is_one_module_and_one_line(flat_market, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(SCENARIO), "--quiet", "--no-figures", "--out", str(out),
                 "--set", "signal.market=toy_flat", "--set", f"signal.file={flat_market}",
                 "--set", "run.duration_s=1800"]) == 0
    assert "FLAT tracking" in capsys.readouterr().out
    traj, meta = load_run(out)
    assert meta["scenario"]["signal"]["market"] == "toy_flat"
    assert meta["scenario"]["signal"]["column"] == "dispatch"
    metrics = json.loads((out / "metrics.json").read_text())
    assert not any(k.startswith("pjm") for k in metrics)
    # the market's rule by hand: 15-min intervals of 1 − mean|response − signal| / 2
    sel = traj[traj["t_s"] >= 0]
    e = np.abs((sel.power_mw.to_numpy() - 5.0) / 0.5 - sel.signal.to_numpy())
    expected = np.mean([1 - e[i * 450:(i + 1) * 450].mean() / 2 for i in range(2)])
    assert metrics["flat_n_windows"] == 2
    assert metrics["flat_tracking"] == pytest.approx(expected, rel=1e-12)
    # and it settles by its own rule
    settled = toymarket.MARKET.settle(2.0, [0.9, 0.8], [10.0, 20.0])
    assert settled == {"total_usd": pytest.approx(2.0 * (0.9 * 10 + 0.8 * 20)), "unpriced_hours": 0}


def test_an_unknown_market_is_named_with_the_known_ones(tmp_path, capsys):
    assert main(["run", str(SCENARIO), "--quiet", "--out", str(tmp_path / "r"),
                 "--set", "signal.market=ercot"]) == 2
    err = capsys.readouterr().err
    assert "ercot" in err and "pjm_regd" in err
