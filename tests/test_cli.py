"""The ``cosim`` command: run, report, fmu, bench; user errors are messages with exit code 2."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from districtfr.controllers import registry
from districtfr.core.contract import Decision
from districtfr.core.paths import REPO
from districtfr.cosim.cli.main import available_benchmarks, main
from districtfr.cosim.loop.recording import load_run

OPEN_LOOP = str(REPO / "scenarios" / "open_loop.toml")
SHORT = ["--set", "run.duration_s=420", "--quiet"]  # t = −180 … 420 s


def test_run_writes_a_run_directory_and_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", OPEN_LOOP, *SHORT, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "open_loop: complete, 300 steps" in text and "y1 error RMS [MW]" in text
    assert str(out) in text and "figures/run.png" in text
    for name in ("trajectory.csv", "trajectory.parquet", "metadata.json", "metrics.json",
                 "figures/run.png", "figures/portrait.pdf"):
        assert (out / name).is_file(), name
    traj, meta = load_run(out)
    assert len(traj) == 300 and meta["plant"]["kind"] == "fmu"
    assert meta["scenario"]["run"]["duration_s"] == 420.0


def test_run_plant_override_and_progress_on_stderr(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", OPEN_LOOP, "--set", "run.duration_s=120", "--plant", "python",
                 "--out", str(out), "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "y1 RMS" in err and "kPa" in err and "100%" in err and "t = 120/120 s" in err
    assert load_run(out)[1]["plant"]["kind"] == "python"
    assert not (out / "figures").exists()


def test_bad_scenario_is_a_message_and_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[run]\nts_s = "two"\nfoo = 1\n[controller]\ntype = "feedforward"\n')
    assert main(["run", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "run.ts_s" in err and "run.foo" in err
    assert "Traceback" not in err
    assert main(["run", OPEN_LOOP, "--set", "controller.gian=1", "--quiet"]) == 2
    assert "gian" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_bad_signal_is_a_message_and_exit_code_2(tmp_path, capsys):
    sig = tmp_path / "sig.csv"
    sig.write_text("t_s,regd\n0,0\n2,1.5\n4,0\n")
    assert main(["run", OPEN_LOOP, "--set", f"signal.file='{sig}'", *SHORT]) == 2
    err = capsys.readouterr().err
    assert "line 3" in err and "outside [-1, 1]" in err


def test_existing_run_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", OPEN_LOOP, *SHORT, "--plant", "python", "--no-figures", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["run", OPEN_LOOP, *SHORT, "--plant", "python", "--out", str(out)]) == 2
    assert "already holds a run" in capsys.readouterr().err


def test_check_validates_without_running(tmp_path, capsys):
    assert main(["run", OPEN_LOOP, "--check"]) == 0
    assert "valid; 1290 steps of 2 s from t = -180 s" in capsys.readouterr().out


class _Interrupting:
    name = "interrupting"
    preview_length = 1

    def reset(self, m):
        pass

    def decide(self, m, pv):
        if m.k == 7:
            raise KeyboardInterrupt
        return Decision(u=np.array([0.5, 0.42]))


def make_interrupting(settings, ctx):
    return _Interrupting()


def test_ctrl_c_saves_the_completed_steps(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(registry.REGISTRY, "interrupting", "tests.test_cli:make_interrupting")
    out = tmp_path / "run"
    rc = main(["run", OPEN_LOOP, *SHORT, "--plant", "python", "--out", str(out),
               "--set", "controller.type=interrupting"])
    assert rc == 130
    err = capsys.readouterr().err
    assert "steps 0…6 are recorded" in err and str(out) in err
    traj, meta = load_run(out)
    assert len(traj) == 7 and meta["status"] == "interrupted at step 7: KeyboardInterrupt"


@pytest.mark.slow
def test_report_tabulates_and_compares(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["run", OPEN_LOOP, *SHORT, "--plant", "python", "--no-figures", "--out", str(a)]) == 0
    assert main(["run", OPEN_LOOP, *SHORT, "--plant", "python", "--no-figures", "--out", str(b),
                 "--set", "controller.gain=0.5"]) == 0
    capsys.readouterr()
    assert main(["report", str(a), str(b), "--out", str(tmp_path / "cmp")]) == 0
    text = capsys.readouterr().out
    assert "PJM composite" in text and "open_loop (b)" in text
    assert (a / "figures" / "run.png").is_file() and (b / "figures" / "portrait.png").is_file()
    assert (tmp_path / "cmp" / "comparison.png").is_file()
    assert (tmp_path / "cmp" / "comparison_portrait.pdf").is_file()
    assert (tmp_path / "cmp" / "comparison_sites.png").is_file()   # each site's pressure and y2
    # the table's numbers are the run's metrics
    rms = json.loads((a / "metrics.json").read_text())["y1_err_rms_mw"]
    assert f"{rms:.4f}" in text
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_fmu_info_and_build(capsys, tmp_path):
    from districtfr.fmus.build import ensure_fmu
    from tests.helpers import twosite_spec
    path = ensure_fmu(twosite_spec())
    if path is None:
        pytest.skip("no C compiler: no FMU")
    assert main(["fmu", "build"]) == 0  # up to date: returns the path without rebuilding
    assert capsys.readouterr().out.strip() == f"{path}: up to date"
    assert main(["fmu", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "u1" in text and "pressure_kpa" in text and "canGetAndSetFMUstate" in text
    assert main(["fmu", "info", str(tmp_path / "none.fmu")]) == 2
    assert "not found" in capsys.readouterr().err


def test_bench_dispatch(capsys):
    names = available_benchmarks()
    assert "master" in names and "plant" in names
    assert main(["bench", "nonexistent"]) == 2
    err = capsys.readouterr().err
    assert "available:" in err and "master" in err


def test_console_script_entry_point(tmp_path):
    """The installed ``cosim`` command (pyproject: districtfr.cosim.cli.main:main) runs and reports errors plainly."""
    exe = Path(sys.executable).with_name("cosim")
    if not exe.exists():
        pytest.skip("console script not installed in this environment")
    proc = subprocess.run([str(exe), "run", OPEN_LOOP, "--check"], capture_output=True, text=True,
                          timeout=300, env={**os.environ})
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([str(exe), "run", str(tmp_path / "x.toml")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def make_half_ts_nmpc(settings, ctx):
    """An NMPC discretized for half the run's sampling period (a factory that ignores ctx.ts_s)."""
    from districtfr.controllers.nmpc import NMPC
    return NMPC(ts_s=ctx.ts_s / 2, params=ctx.params, constraints=ctx.constraints)


def test_controller_for_another_sampling_time_is_exit_code_2_naming_both(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(registry.REGISTRY, "half_ts", "tests.test_cli:make_half_ts_nmpc")
    out = tmp_path / "run"
    rc = main(["run", OPEN_LOOP, *SHORT, "--plant", "python", "--out", str(out),
               "--set", "controller.type=half_ts"])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "Traceback" not in err
    assert "Ts = 1 s" in err and "every 2 s" in err and "run.ts_s" in err
    assert not out.exists()


def test_resolved_prints_every_default_a_scenario_leaves_out(capsys):
    """The shipped scenarios state only what differs from the plant's and market's defaults;
    ``--resolved`` shows the rest, as the run's metadata records it."""
    assert main(["run", str(REPO / "scenarios" / "fig6.toml"), "--resolved", "--plant", "python"]) == 0
    shown = json.loads(capsys.readouterr().out)
    text = (REPO / "scenarios" / "fig6.toml").read_text()
    assert "ts_s" not in text and "pressure_band_kpa" not in text.split("[figure]")[0]
    assert shown["run"]["ts_s"] == 2.0 and shown["run"]["t_start_s"] == -180.0
    assert shown["constraints"] == {"pressure_band_kpa": [730.0, 830.0], "u_min": [0.0, 0.0], "u_max": [1.0, 1.0]}
    assert shown["signal"]["file"].endswith("regd_paper_40min_2s.csv") and shown["signal"]["amplitude_mw"] == 2.0


def test_plant_fmu_measured_runs_the_measured_only_fmu_with_the_ekf(tmp_path, capsys):
    """`cosim run --plant fmu-measured`: the FMU exposing only inputs and measured outputs, and the
    EKF in place of the full-state read (said on stderr)."""
    from districtfr.cosim.cli.main import main

    out = tmp_path / "run"
    rc = main(["run", "fig6.toml", "--plant", "fmu-measured", "--set", "run.duration_s=-170", "--main-only",
               "--no-figures", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert 'estimator set to "ekf"' in err
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["scenario"]["plant"]["fmu"].endswith("TwoSiteDHCMeasured.fmu")
    assert meta["scenario"]["controller"]["estimator"] == "ekf"


def test_a_bare_study_name_finds_the_shipped_studies(tmp_path, monkeypatch):
    from districtfr.cosim.scenario import find_study, studies_dir

    monkeypatch.chdir(tmp_path)
    assert find_study("capability") == studies_dir() / "capability.toml"
    assert find_study("capability.toml").is_file()
    assert find_study("no_such_study.toml") == Path("no_such_study.toml")


def test_each_site_pressure_in_kpa_in_the_table_the_metrics_and_the_run_figure(tmp_path, capsys):
    """The supply contract is per site: the run table and metrics.json give each site's range, time
    outside the band and excursion in kPa (equal to the trajectory's own p1_kpa, p2_kpa), and the
    run figure draws each site in the pressure panel."""
    from districtfr.cosim.plots import plot_run
    from districtfr.models import plant_model

    out = tmp_path / "run"
    assert main(["run", "fig6.toml", "--plant", "python", "--set", "run.duration_s=60", "--main-only",
                 "--no-figures", "--quiet", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    traj, _ = load_run(out)
    m = json.loads((out / "metrics.json").read_text())
    sel = traj[traj["t_s"] >= 0]
    for site in ("p1", "p2"):
        lo, hi = float(sel[f"{site}_kpa"].min()), float(sel[f"{site}_kpa"].max())
        assert m[f"{site}_min_kpa"] == pytest.approx(lo) and m[f"{site}_max_kpa"] == pytest.approx(hi)
        assert f"{site} min [kPa]" in table and f"{lo:.2f}" in table and f"{site} outside band [s]" in table
    fig = plot_run(traj, band_kpa=(730.0, 830.0), model=plant_model())
    labels = {ln.get_label() for ax in fig.axes for ln in ax.get_lines()}
    assert {"p1", "p2", "run (mean)"} <= labels
