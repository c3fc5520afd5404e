"""Fault injection on inputs: every bad input is named (file, line, key) with exit 2, and bad
content is echoed only in part."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from districtfr.cosim.cli.main import main
from districtfr.cosim.market.pjm import load_regd
from districtfr.cosim.market.signal import SignalError

REPO = Path(__file__).resolve().parents[1]
OPEN_LOOP = str(REPO / "scenarios" / "open_loop.toml")
SHORT = ["--plant", "python", "--set", "run.duration_s=4", "--no-figures", "--quiet"]


def _signal(tmp_path, text: str | bytes, name="sig.csv") -> Path:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


def test_a_header_with_spaces_is_accepted(tmp_path):
    rows = "".join(f"{2 * i}, {0.1 * (i % 5):.1f}\n" for i in range(20))
    sig = load_regd(_signal(tmp_path, "t_s, regd\n" + rows))
    assert sig.dt_s == 2.0 and np.allclose(sig.values[:5], [0.0, 0.1, 0.2, 0.3, 0.4])


def test_a_non_utf8_signal_names_file_and_line(tmp_path, capsys):
    p = _signal(tmp_path, b"t_s,regd\n0,0\n2,0.5\xff\n4,0\n")
    with pytest.raises(SignalError, match=r"sig\.csv: line 3: not UTF-8"):
        load_regd(p)
    assert main(["run", OPEN_LOOP, *SHORT, "--set", f"signal.file='{p}'"]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "not UTF-8" in err and "Traceback" not in err


def test_a_non_utf8_scenario_names_the_file(tmp_path, capsys):
    sc = tmp_path / "bad.toml"
    sc.write_bytes(b'name = "caf\xe9"\n[controller]\ntype = "feedforward"\n')
    assert main(["run", str(sc), "--check"]) == 2
    err = capsys.readouterr().err
    assert str(sc) in err and "line 1: not UTF-8" in err


def test_a_huge_header_is_not_echoed_whole(tmp_path, capsys):
    p = _signal(tmp_path, "x" * 5_000_000 + "\n0,0\n")
    with pytest.raises(SignalError) as e:
        load_regd(p)
    assert "line 1" in str(e.value) and len(str(e.value)) < 500
    # a header of many short names: the found names are clipped as well
    p2 = _signal(tmp_path, ",".join(f"c{i}" for i in range(200_000)) + "\n", "wide.csv")
    with pytest.raises(SignalError) as e2:
        load_regd(p2)
    assert len(str(e2.value)) < 600


def test_a_huge_bad_scenario_value_is_clipped(tmp_path, capsys):
    sc = tmp_path / "big.toml"
    sc.write_text(f'[run]\nts_s = "{"9" * 2_000_000}"\n[controller]\ntype = "feedforward"\n')
    assert main(["run", str(sc), "--check"]) == 2
    err = capsys.readouterr().err
    assert "run.ts_s" in err and len(err) < 2000


def test_a_bad_data_line_is_clipped(tmp_path):
    p = _signal(tmp_path, "t_s,regd\n0,0\n2," + "a" * 1_000_000 + "\n")
    with pytest.raises(SignalError, match="line 3") as e:
        load_regd(p)
    assert len(str(e.value)) < 500


def test_an_output_folder_that_is_a_file_is_named(tmp_path, capsys):
    f = tmp_path / "plain_file"
    f.write_text("")
    assert main(["run", OPEN_LOOP, *SHORT, "--out", str(f)]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "not a directory" in err


@pytest.mark.parametrize("key,value", [("backoff_kpa", "nan"), ("penalty_per_kpa", "nan"),
                                       ("det_min", "inf"), ("Q_z", "[10, 1, 1, 1, nan, 10, 1, 1, 1]"),
                                       ("R", "nan")])
def test_nan_and_inf_settings_are_exit_2_naming_the_key(key, value, capsys):
    fig6 = str(REPO / "scenarios" / "fig6.toml")
    assert main(["run", fig6, "--plant", "python", "--check", "--set", f"controller.{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert key in err and ("finite" in err or "nan" in err)


def test_horizon_and_substep_bounds_are_exit_2_before_building(capsys, monkeypatch):
    from districtfr.controllers.ltv_mpc import controller as ltv

    built = []

    class Refuse:
        def __init__(self, *a, **k):   # a horizon of 2000 took > 300 s to build
            built.append(a)
            raise AssertionError("the linearization was built")

    monkeypatch.setattr(ltv, "HorizonLinearizer", Refuse)
    fig6 = str(REPO / "scenarios" / "fig6.toml")
    assert main(["run", fig6, "--plant", "python", "--check", "--set", "controller.horizon=2000"]) == 2
    assert "horizon must be in 1…100" in capsys.readouterr().err
    assert built == []                            # refused from the settings, nothing built
    monkeypatch.undo()
    assert main(["run", fig6, "--plant", "python", "--check", "--set", "controller.substep_s=0.3"]) == 2
    assert "stable RK4 step 0.139 s" in capsys.readouterr().err
    assert main(["run", OPEN_LOOP, "--plant", "python", "--check", "--set", "plant.substep_s=0.3"]) == 2
    assert "plant.substep_s: 0.3 s exceeds the model's stable RK4 step 0.139 s" in capsys.readouterr().err


def test_the_stable_step_bound_is_where_the_plant_diverges():
    """Oracle: the plant's RK4 from a perturbed equilibrium stays bounded just below the bound and
    diverges at 1.5× it."""
    from districtfr.models.twosite.equilibrium import equilibrium, max_stable_rk4_step_s
    from districtfr.models.twosite.plant import PythonPlant
    h = max_stable_rk4_step_s()
    x, u = equilibrium()
    ok = PythonPlant(substep_s=0.95 * h)
    ok.reset(x * 1.01, 0.0)
    for _ in range(100):
        ok.step(u, 2.0)                       # sub-steps of at most 0.95 h
    assert np.abs(ok.x - x).max() < 0.05
    bad = PythonPlant(substep_s=1.5 * h)
    bad.reset(x * 1.01, 0.0)
    with pytest.raises(FloatingPointError):
        for _ in range(100):
            bad.step(u, 2.0)


@pytest.mark.parametrize("table,what", [("{bogus = 1}", "osqp.bogus: unknown OSQP setting"),
                                        ("{eps_abs = -1.0}", "osqp.eps_abs: must be in [0"),
                                        ("{max_iter = 2.5}", "osqp.max_iter: must be an integer"),
                                        ("{alpha = nan}", "osqp.alpha: must be a finite number"),
                                        ("{polishing = \"yes\"}", "osqp.polishing: must be true or false")])
def test_osqp_settings_are_checked_so_check_agrees_with_the_run(table, what, tmp_path, capsys):
    fig6 = str(REPO / "scenarios" / "fig6.toml")
    bad = ["--plant", "python", "--set", f"controller.osqp={table}"]
    assert main(["run", fig6, *bad, "--check"]) == 2
    assert what in capsys.readouterr().err
    assert main(["run", fig6, *bad, "--set", "run.duration_s=4", "--out", str(tmp_path / "r")]) == 2
    assert what in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_valid_osqp_settings_pass():
    from districtfr.controllers.ltv_mpc.osqp_settings import osqp_problems
    assert osqp_problems({"eps_abs": 1e-6, "max_iter": 100, "polishing": False, "alpha": 1.6}) == []
