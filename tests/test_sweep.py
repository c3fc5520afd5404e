"""Sweeps on Dask: study validation, case identity, failure rows, resume after a kill, an external cluster.

Cases are tiny (10–20 steps of the Fig. 6 scenario) so that the Dask start-up dominates.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from districtfr.core.paths import REPO
from districtfr.cosim.scenario import load_scenario
from districtfr.cosim.studies.sweep import StudyError, case_id, load_study, parse_study, read_results, run_sweep

PY = sys.executable
COSIM = [PY, "-m", "districtfr.cosim.cli"]
SHORT = ["run.t_start_s=0", "run.duration_s=20"]


def _study(tmp_path: Path, text: str, name="study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_validation_lists_every_bad_axis_and_key_with_its_path(tmp_path):
    p = _study(tmp_path, """
base = "fig6.toml"
colour = "blue"
[grid]
"signal.amplitdue_mw" = [1.0, 2.0]
"signal.amplitude_mw" = [1.0, "x"]
"run.duration_s.deep" = [1]
plant.params.Q_L2 = [-1.0, 5.0]
[[cases]]
"constraints.u_max" = [1.0]
""")
    with pytest.raises(StudyError) as ei:
        load_study(p)
    probs = ei.value.problems
    text = "\n".join(probs)
    assert any(q.startswith("colour: unknown key") for q in probs)
    # an unknown key is reported once for the axis, whatever its value
    assert sum("signal.amplitdue_mw" in q for q in probs) == 1
    assert "grid.signal.amplitdue_mw: signal.amplitdue_mw: unknown key" in text
    # a bad value names the axis and the value that causes it, not the good ones
    assert 'grid.signal.amplitude_mw = "x": signal.amplitude_mw: must be a finite number' in text
    assert "grid.run.duration_s.deep: run.duration_s is not a table" in text
    assert "grid.plant.params.Q_L2 = -1.0: plant.params:" in text
    assert "cases[0].constraints.u_max = [1.0]: constraints.u_max: must be a list of 2" in text
    assert len(probs) == 6, text


def test_validation_of_the_study_table_itself(tmp_path):
    with pytest.raises(StudyError) as ei:
        parse_study({"grid": {"signal.amplitude_mw": []}, "set": "x"}, source=tmp_path / "s.toml")
    text = "\n".join(ei.value.problems)
    assert "base: missing" in text and "grid.signal.amplitude_mw: must be a non-empty list" in text
    assert "set: must be a list" in text
    with pytest.raises(StudyError, match="not found"):
        parse_study({"base": "no_such_scenario.toml"})


def test_case_identity_is_the_resolved_scenario(tmp_path):
    base = REPO / "scenarios" / "fig6.toml"
    a = load_scenario(base)
    assert case_id(a) == case_id(load_scenario(base, ["name=other", "description=text"]))
    # a value equal to the default resolves to the same scenario (2 == 2.0 == fig6's amplitude)
    assert case_id(a) == case_id(load_scenario(base, ["signal.amplitude_mw=2"]))
    assert case_id(a) != case_id(load_scenario(base, ["signal.amplitude_mw=2.5"]))
    assert case_id(a) != case_id(load_scenario(base, ["plant.params.Q_L2=5.0"]))
    assert len(case_id(a)) == 16 and int(case_id(a), 16) >= 0
    # the grid keeps one case per distinct resolved scenario, in order
    p = _study(tmp_path, """
base = "fig6.toml"
[grid]
"signal.amplitude_mw" = [2, 2.0, 3.0]
""")
    st = load_study(p)
    assert [c.overrides["signal.amplitude_mw"] for c in st.cases] == [2, 3.0]
    assert [c.index for c in st.cases] == [0, 1]
    assert [c.sources for c in st.cases] == [(0, 1), (2,)]     # the grid points each case stands for


@pytest.mark.slow
def test_failed_case_is_a_row_and_the_sweep_goes_on_then_resume_skips_finished(tmp_path):
    # the 40-min signal has 2,400 s: a 3,000-s case fails when its worker loads the signal
    p = _study(tmp_path, f"""
base = "fig6.toml"
set = {SHORT[:1]!r}
[grid]
"run.duration_s" = [20.0, 3000.0, 16.0]
""")
    st = load_study(p)
    out = tmp_path / "out"
    res = run_sweep(st, out, workers=1)
    df = res.results
    assert len(df) == 3 and sorted(res.ran) == sorted(c.id for c in st.cases)
    bad = df[df["run.duration_s"] == 3000.0].iloc[0]
    assert bad["status"] == "failed" and "signal" in bad["error"] and bad["case_id"] in res.failed
    good = df[df["status"] == "complete"]
    assert len(good) == 2 and good["n_samples"].tolist() == [10, 8]
    assert good["worker"].str.startswith("tcp://").all() and (good["wall_s"] > 0).all()
    assert good["error"].isna().all()
    on_disk = pd.read_parquet(out / "results.parquet")
    assert on_disk["case_id"].tolist() == df["case_id"].tolist()
    # restarted with retry_failed: the finished cases are skipped, only the failed one runs again
    retry = run_sweep(st, out, workers=1, retry_failed=True)
    assert retry.ran == [bad["case_id"]] and len(retry.skipped) == 2


@pytest.mark.slow
def test_sweep_killed_part_way_resumes_with_only_the_unfinished_cases(tmp_path):
    p = _study(tmp_path, f"""
base = "fig6.toml"
set = {SHORT!r}
[grid]
"signal.amplitude_mw" = [1.0, 1.5, 2.0, 2.5]
""")
    out = tmp_path / "out"
    cmd = [*COSIM, "sweep", str(p), "--workers", "1", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    cases = out / "cases"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list(cases.glob("*.parquet"))) < 1:
            assert proc.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)   # the sweep and its local cluster, at once
        proc.wait(timeout=30)
    before = {f.name: f.stat().st_mtime_ns for f in cases.glob("*.parquet")}
    assert 1 <= len(before) < 4
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"{4 - len(before)} case(s) run, {len(before)} already finished, 0 failed" in r.stdout
    after = {f.name: f.stat().st_mtime_ns for f in cases.glob("*.parquet")}
    assert len(after) == 4
    assert all(after[k] == v for k, v in before.items())   # finished rows were not rerun
    df = read_results(out)
    assert sorted(df["signal.amplitude_mw"]) == [1.0, 1.5, 2.0, 2.5]
    assert (df["status"] == "complete").all()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_sweep_on_a_separately_started_scheduler_and_worker(tmp_path):
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    dask = [PY, "-m", "distributed.cli.dask_scheduler"]
    worker_cmd = [PY, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1", "--nworkers", "1",
                  "--no-dashboard", "--name", "w-test"]
    sched = subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    worker = None
    try:
        worker = subprocess.Popen(worker_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  start_new_session=True, cwd=tmp_path)
        from distributed import Client
        with Client(addr, timeout=60) as c:
            c.wait_for_workers(1, timeout=60)
        p = _study(tmp_path, f"""
base = "fig6.toml"
set = {SHORT!r}
[grid]
"signal.amplitude_mw" = [1.0, 2.0]
""")
        res = run_sweep(load_study(p), tmp_path / "out", scheduler=addr)
        df = res.results
        assert (df["status"] == "complete").all() and len(df) == 2 and res.workers == 1
        assert df["worker"].nunique() == 1 and df["worker"].iloc[0].startswith("tcp://127.0.0.1:")
        # amplitude scales the reference excursion: the errors differ between the two cases
        assert df["y1_err_rms_mw"].iloc[0] != df["y1_err_rms_mw"].iloc[1]
    finally:
        for proc in (worker, sched):
            if proc is not None:
                proc.send_signal(signal.SIGTERM)
        for proc in (worker, sched):
            if proc is not None:
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=10)


def test_cli_check_and_bad_study_exit_2(tmp_path):
    p = _study(tmp_path, """
base = "fig6.toml"
[grid]
"signal.nope" = [1]
""")
    r = subprocess.run([*COSIM, "sweep", str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "grid.signal.nope: signal.nope: unknown key" in r.stderr
    assert "Traceback" not in r.stderr
    ok = _study(tmp_path, """
base = "fig6.toml"
[grid]
"signal.amplitude_mw" = [1.0, 2.0]
""", name="ok.toml")
    r = subprocess.run([*COSIM, "sweep", str(ok), "--check"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "2 case(s)" in r.stdout


def test_readme_study_example_is_valid():
    import re
    import tomllib
    text = (REPO / "README.md").read_text(encoding="utf-8")
    block = next(b for b in re.findall(r"```toml\n(.*?)```", text, flags=re.S) if b.startswith("base ="))
    st = parse_study(tomllib.loads(block), source=REPO / "README_study.toml")
    assert len(st.cases) == 2 * 3 * 2 and set(st.axes) == {"signal.amplitude_mw", "plant.params.Q_L2",
                                                            "signal.file"}


def test_early_stop_rules_end_a_case_at_the_first_check_that_breaks_one_and_cancel_marks(tmp_path):
    """A case with stop rules ends at the first checked step (every 3rd, from t = 0) whose site
    pressure, as the full run recorded it, is beyond the band tolerance; its row is kept only by a
    sweep with the same rules; a case whose cancel file exists ends at once without a result."""
    from districtfr.cosim.studies.sweep import CANCELLED, STOPPED, finished_ids, run_case
    from districtfr.models.twosite.params import TwoSiteParams, derived

    st = parse_study({"name": "s", "base": "fig6.toml", "set": ["run.t_start_s=-10", "run.duration_s=60"]})
    c = st.cases[0]
    pay = {"raw": c.raw, "source": str(c.scenario.source), "id": c.id, "index": 0, "overrides": {}}
    full = run_case({**pay, "run_dir": str(tmp_path / "full")})
    assert full["status"] == "complete" and full["loop_s"] > 0 and full["prepare_s"] > 0
    traj = pd.read_parquet(next((tmp_path / "full").glob("trajectory*.parquet")))
    d = derived(TwoSiteParams())
    p1, p2 = ((d.p_origin + d.p_r * traj[s].to_numpy()) / 1e3 for s in ("p1", "p2"))
    hi = float(p1[traj["t_s"] >= 0].mean())       # p1 crosses this during the run
    tol = 0.01
    k = traj["k"].to_numpy()
    hit = (traj["t_s"].to_numpy() >= 0) & (k % 3 == 0) & (np.maximum(p1, p2) - hi > tol)
    assert hit.any() and not hit[:1].any()
    t_ref = float(traj["t_s"].to_numpy()[hit][0])
    rules = {"band_kpa": [700.0, hi], "tolerance_kpa": tol, "every_steps": 3}
    r = run_case({**pay, "run_dir": None, "stop_rules": rules})
    assert r["status"].startswith(f"{STOPPED}: p") and r["status"].endswith(f"at t = {t_ref:.0f} s")
    assert "pjm_composite" not in r
    # journalled: it counts as finished for the same rules only
    from districtfr.cosim.studies.sweep import _write_row
    (tmp_path / "sw" / "cases").mkdir(parents=True)
    _write_row(tmp_path / "sw", r, c)
    assert finished_ids(tmp_path / "sw", [c], False, rules) == {c.id}
    assert finished_ids(tmp_path / "sw", [c], False, {**rules, "tolerance_kpa": 0.5}) == set()
    assert finished_ids(tmp_path / "sw", [c], False, None) == set()
    mark = tmp_path / "cancel-me"
    mark.touch()
    r = run_case({**pay, "run_dir": None, "cancel_path": str(mark)})
    assert r["status"] == CANCELLED


def test_a_case_whose_plant_left_its_safe_region_is_tripped_not_complete(tmp_path):
    # the same start as the supervisor's CLI test: both site pressures moved so that the mean is
    # 725.2 kPa, 19.8 kPa below the band (beyond the supervisor's 15-kPa margin): `cosim run` exits
    # tripped there, and a sweep case of the same scenario must say so too
    from districtfr.models.twosite.equilibrium import equilibrium
    from districtfr.models.twosite.params import TwoSiteParams, derived

    P = TwoSiteParams()
    D = derived(P)
    x = np.asarray(equilibrium(P=P)[0], float).copy()
    shift = (725.2e3 - D.p_origin) / D.p_r - 0.5 * (x[10] + x[11])
    x[10] += shift
    x[11] += shift
    x0 = ", ".join(repr(float(v)) for v in x)
    (tmp_path / "off.toml").write_text(
        f'name = "off"\n[plant]\nkind = "python"\ninitial_state = [{x0}]\n'
        '[signal]\nfile = "regd_paper_40min_2s.csv"\n[run]\nt_start_s = 0.0\nduration_s = 20.0\n'
        '[controller]\ntype = "ltv_mpc"\n')
    p = _study(tmp_path, 'base = "off.toml"\n[grid]\n"signal.amplitude_mw" = [2.0]\n')
    res = run_sweep(load_study(p), tmp_path / "out", workers=1)
    row = res.results.iloc[0]
    assert row["status"].startswith("tripped:"), row["status"]
    assert "safe law" in row["status"]
