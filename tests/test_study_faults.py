"""Studies under faults and bad input: each case a careful user or an attacker tried.

A folder held by one study at a time; journal files that count only for their own case; nothing
that waits for ever; every bad option or file exit 2 before anything is created; integrity checks
without loopholes. Cases are tiny (10 steps of the Fig. 6 scenario).
"""
from __future__ import annotations

import hashlib
import http.server
import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from districtfr.core.errors import InputError
from districtfr.core.lock import FolderBusyError, FolderLock
from districtfr.core.paths import REPO
from districtfr.cosim.cli.main import main
from districtfr.cosim.market.pjm import load_prices
from districtfr.cosim.studies import sweep as sw
from districtfr.cosim.studies.sweep import (
    NoWorkersError,
    StudyError,
    check_case_file,
    load_study,
    probe_scheduler,
    read_results,
    run_sweep,
)

PY = sys.executable
SHORT = ["run.t_start_s=0", "run.duration_s=20"]


def _study(tmp_path: Path, body: str = "", name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'base = "fig6.toml"\nset = {SHORT!r}\n' + body)
    return p


def _hold(folder: Path, what: str = "sweep") -> subprocess.Popen:
    """Another process holding ``folder`` as a study does (FolderLock), until killed."""
    code = (f"import sys, time; from districtfr.core.lock import FolderLock; "
            f"lk = FolderLock({str(folder)!r}, {what!r}).acquire(); print('held', flush=True); time.sleep(600)")
    proc = subprocess.Popen([PY, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


# ------------------------------------------------------------------------------ one study a folder


def test_a_second_study_on_a_held_folder_is_refused_naming_the_holder_and_touches_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    holder = _hold(out)
    try:
        before = sorted(p.name for p in out.iterdir())
        p = _study(tmp_path, '[grid]\n"signal.amplitude_mw" = [1.0, 2.0]\n')
        rc = main(["sweep", str(p), "--out", str(out), "--workers", "1", "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2, err
        assert f"in use by another sweep (sweep: pid {holder.pid} on " in err and "--out" in err
        assert sorted(p.name for p in out.iterdir()) == before            # nothing written
        with pytest.raises(FolderBusyError):
            FolderLock(out, "capacity study").acquire()
    finally:
        holder.kill()
        holder.wait()
    # the operating system drops the lock with its holder (kill -9 included): free again
    with FolderLock(out, "sweep") as lock:
        assert lock.held


def test_capacity_and_robustness_hold_their_folders_too(tmp_path, capsys):
    out = tmp_path / "cap"
    holder = _hold(out, "capacity study")
    try:
        cap = tmp_path / "c.toml"
        cap.write_text('days = ["regd_paper_40min_2s.csv"]\nset = ["run.duration_s=20"]\n'
                       '[[formulations]]\nlabel = "paper"\nscenario = "fig6.toml"\n')
        assert main(["capacity", str(cap), "--out", str(out), "--workers", "1", "--quiet"]) == 2
        assert "in use by another capacity study" in capsys.readouterr().err
        rb = tmp_path / "rb"
        holder2 = _hold(rb, "robustness matrix")
        try:
            assert main(["robustness", "--case", "nominal", "--estimators", "known", "--out", str(rb)]) == 2
            assert "in use by another robustness matrix" in capsys.readouterr().err
        finally:
            holder2.kill()
            holder2.wait()
    finally:
        holder.kill()
        holder.wait()


# --------------------------------------------------------------------------- a journal that counts


@pytest.mark.slow
def test_resume_after_swapped_and_foreign_case_files_reruns_them_and_keeps_each_case_once(tmp_path, capsys):
    """Case files renamed into each other's place, and one holding a run of another scenario
    under its case's name, do not count: the resumed sweep runs those cases again and
    results.parquet holds every case exactly once, each row its own."""
    p = _study(tmp_path, '[grid]\n"signal.amplitude_mw" = [1.0, 2.0, 3.0]\n')
    st = load_study(p)
    out = tmp_path / "out"
    first = run_sweep(st, out, workers=1)
    assert len(first.ran) == 3 and not first.rejected
    a, b, c = (out / "cases" / f"{case.id}.parquet" for case in st.cases)
    row_c = pd.read_parquet(c)
    # swap a and b; c gets a row claiming to be c but carrying another scenario
    tmp = a.with_suffix(".tmp")
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)
    text = json.loads(row_c["scenario_resolved"].iloc[0])
    text["signal"]["amplitude_mw"] = 9.0
    row_c["scenario_resolved"] = json.dumps(text, sort_keys=True, separators=(",", ":"))
    row_c.to_parquet(c, index=False)
    assert "holds the row of case" in check_case_file(a, st.cases[0])[1]
    assert "does not match its hash" in check_case_file(c, st.cases[2])[1]
    rc = main(["sweep", str(p), "--out", str(out), "--workers", "1", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert captured.err.count("did not count") == 3
    df = pd.read_parquet(out / "results.parquet")
    assert sorted(df["case_id"]) == sorted(case.id for case in st.cases)          # each once
    assert dict(zip(df["case_id"], df["signal.amplitude_mw"])) == {
        case.id: case.overrides["signal.amplitude_mw"] for case in st.cases}        # each its own
    for case in st.cases:
        assert check_case_file(out / "cases" / f"{case.id}.parquet", case)[1] is None


def test_report_names_every_rejected_case_file_and_exits_2(tmp_path, capsys):
    d = tmp_path / "sw"
    (d / "cases").mkdir(parents=True)
    text = json.dumps({"signal": {"amplitude_mw": 1.0}})
    sha = hashlib.sha256(text.encode()).hexdigest()
    good = {"case_id": sha[:16], "case_index": 0, "status": "complete", "pjm_composite": 0.9,
            "overrides": json.dumps({"signal.amplitude_mw": 1.0}), "signal.amplitude_mw": 1.0,
            "scenario_sha256": sha, "scenario_resolved": text}
    pd.DataFrame([good]).to_parquet(d / "cases" / f"{sha[:16]}.parquet")
    (d / "cases" / "0123456789abcdef.parquet").write_bytes(b"PAR1 not really")
    pd.DataFrame([good, good]).to_parquet(d / "cases" / "fedcba9876543210.parquet")
    rc = main(["report", str(d), "--no-figures"])
    cap = capsys.readouterr()
    assert rc == 2
    assert "0123456789abcdef.parquet: unreadable" in cap.err
    assert "fedcba9876543210.parquet: holds 2 rows instead of one" in cap.err
    assert "2 case file(s) rejected" in cap.err and "0.9" in cap.out      # the verified row is shown
    assert read_results(d).attrs["rejected"].keys() == {"0123456789abcdef.parquet", "fedcba9876543210.parquet"}


# ------------------------------------------------------------------------------ nothing waits forever


@pytest.fixture
def http_port():
    """A port where an HTTP server listens (what a Dask dashboard is), not a Dask scheduler."""
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield srv.server_address[1]
    srv.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_scheduler_addresses_are_probed_with_a_timeout_and_named(http_port, monkeypatch):
    monkeypatch.setattr(sw, "PROBE_TIMEOUT_S", 1.0)
    t0 = time.monotonic()
    with pytest.raises(InputError, match="not a Dask scheduler"):
        probe_scheduler(f"tcp://127.0.0.1:{http_port}")
    assert time.monotonic() - t0 < 10
    with pytest.raises(InputError, match="cannot connect"):
        probe_scheduler(f"tcp://127.0.0.1:{_free_port()}")
    for garbage in ("tcp://", "nonsense://x:1", "tcp://127.0.0.1:notaport"):
        with pytest.raises(InputError, match="--scheduler"):
            probe_scheduler(garbage)
    with pytest.raises(InputError, match="missing port"):
        probe_scheduler("tcp://127.0.0.1")


def test_a_bad_scheduler_is_exit_2_before_the_output_folder_exists(tmp_path, http_port, monkeypatch, capsys):
    monkeypatch.setattr(sw, "PROBE_TIMEOUT_S", 1.0)
    p = _study(tmp_path)
    for addr in (f"tcp://127.0.0.1:{http_port}", f"tcp://127.0.0.1:{_free_port()}", "garbage:::"):
        out = tmp_path / "never"
        assert main(["sweep", str(p), "--scheduler", addr, "--out", str(out), "--quiet"]) == 2
        assert "--scheduler" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("argv", [
    ["sweep", "STUDY", "--workers", "-1"], ["sweep", "STUDY", "--workers", "0"],
    ["capacity", "CAP", "--workers", "-2"], ["robustness", "--workers", "-3"],
])
def test_worker_counts_below_one_are_exit_2_and_create_nothing(tmp_path, argv, capsys):
    study = _study(tmp_path)
    cap = tmp_path / "c.toml"
    cap.write_text('days = ["regd_paper_40min_2s.csv"]\n[[formulations]]\nlabel = "p"\nscenario = "fig6.toml"\n')
    out = tmp_path / "out"
    argv = [{"STUDY": str(study), "CAP": str(cap)}.get(a, a) for a in argv] + ["--out", str(out)]
    assert main(argv) == 2
    assert "--workers: must be a whole number of at least 1" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_a_cluster_without_live_workers_ends_the_sweep_with_a_resumable_journal(tmp_path):
    """No worker for longer than the timeout (here: a scheduler whose workers are all gone):
    NoWorkersError (exit 1 in the CLI) within a few seconds, the folder held no longer, and the
    same study runs to its end on a cluster that has workers."""
    from distributed import Client, LocalCluster

    p = _study(tmp_path, '[grid]\n"signal.amplitude_mw" = [1.0, 2.0]\n')
    st = load_study(p)
    out = tmp_path / "out"
    with LocalCluster(n_workers=0, processes=True, dashboard_address=":0") as cluster, Client(cluster) as client:
        t0 = time.monotonic()
        with pytest.raises(NoWorkersError, match="no live worker for 2 s"):
            run_sweep(st, out, client=client, no_worker_timeout_s=2.0)
        assert time.monotonic() - t0 < 60
        # the CLI says so with exit 1, through the scheduler's address
        proc = subprocess.run([PY, "-m", "districtfr.cosim.cli", "sweep", str(p), "--scheduler",
                               cluster.scheduler_address, "--out", str(out), "--no-worker-timeout", "2",
                               "--quiet"], capture_output=True, text=True, timeout=300, cwd=str(REPO))
        assert proc.returncode == 1, proc.stderr[-2000:]
        assert "no live worker for 2 s" in proc.stderr and "rerun the same command" in proc.stderr
    assert (out / "cases").is_dir()
    with FolderLock(out):   # released
        pass
    res = run_sweep(st, out, workers=1)
    assert sorted(res.ran) == sorted(c.id for c in st.cases) and not res.failed


@pytest.mark.slow
def test_the_guarded_run_child_ends_with_its_killed_parent(tmp_path):
    """kill -9 of the visible `cosim run` process: the child running the loop sees its parent gone,
    ends as if terminated (the completed steps kept, metadata "interrupted") and frees its run
    directory, instead of running on in the background."""
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k != "COSIM_NO_GUARD"}
    parent = subprocess.Popen([PY, "-m", "districtfr.cosim.cli", "run", "fig6.toml", "--quiet", "--no-figures",
                               "--main-only", "--plant", "python", "--out", str(out)],
                              cwd=str(REPO), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        csv = out / "trajectory.csv"
        if csv.is_file() and csv.read_text().count("\n") > 5:
            break
        time.sleep(0.2)
    else:
        parent.kill()
        pytest.fail("the run did not start")
    from districtfr.cosim.loop.recording import CLAIM_NAME
    claim = out / CLAIM_NAME
    child_pid = int(claim.read_text().split()[1])
    assert child_pid != parent.pid
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        os.kill(child_pid, signal.SIGKILL)
        pytest.fail("the child kept running after its parent was killed")
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["status"].startswith("interrupted at step")


# ---------------------------------------------------------------------------- every input validated


@pytest.mark.parametrize("name", ["../../ESCAPE", "/tmp/absolute", "a/b", ".hidden", ""])
def test_a_study_name_is_a_plain_name_never_a_path(tmp_path, name, capsys):
    p = _study(tmp_path, f"name = {json.dumps(name)}\n")
    assert main(["sweep", str(p), "--check"]) == 2
    assert "name: must be a plain name" in capsys.readouterr().err
    cap = tmp_path / "c.toml"
    cap.write_text(f'name = {json.dumps(name)}\ndays = ["regd_paper_40min_2s.csv"]\n'
                   '[[formulations]]\nlabel = "p"\nscenario = "fig6.toml"\n')
    assert main(["capacity", str(cap), "--workers", "1"]) == 2
    assert "name: must be a plain name" in capsys.readouterr().err
    assert not (tmp_path.parent.parent / "ESCAPE").exists()


def test_study_size_is_limited_before_anything_is_expanded(tmp_path, capsys):
    grid = '[grid]\n"signal.amplitude_mw" = [' + ", ".join(str(1 + i / 100) for i in range(100)) + ']\n' \
           '"plant.params.Q_L2" = [' + ", ".join(str(4 + i / 100) for i in range(100)) + ']\n'
    p = _study(tmp_path, grid)
    t0 = time.monotonic()
    assert main(["sweep", str(p), "--check"]) == 2
    assert time.monotonic() - t0 < 5           # counted, not expanded (10,000 cases)
    assert "expands to 10,000 cases, more than max_cases = 1,000" in capsys.readouterr().err
    small = _study(tmp_path, 'max_cases = 2\n[grid]\n"signal.amplitude_mw" = [1.0, 2.0, 3.0]\n', "small.toml")
    assert main(["sweep", str(small), "--check"]) == 2
    assert main(["sweep", str(small), "--check", "--max-cases", "3"]) == 0
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * 1_100_000 + "\n" + small.read_text())
    with pytest.raises(StudyError, match="larger than the 1,000,000"):
        load_study(big)


PRICE_HEADER = "hour,capability_usd_per_mwh,performance_usd_per_mwh,mileage_ratio\n"


@pytest.mark.parametrize("rows, message", [
    ("0,inf,2,3\n", "line 2: capability_usd_per_mwh 'inf' is not a finite number"),
    ("0,10,nan,3\n", "line 2: performance_usd_per_mwh 'nan' is not a finite number"),
    ("0,1e308,2,3\n", "line 2: capability_usd_per_mwh 1e+308 is beyond"),
    ("0,-5,2,3\n", "line 2: capability_usd_per_mwh -5 is negative"),
    ("0,10,2,-1\n", "line 2: mileage_ratio -1 is negative"),
    ("0.7,10,2,3\n", "line 2: hour '0.7' is not a whole hour 0–23"),
    ("-1,10,2,3\n", "line 2: hour '-1' is not a whole hour"),
    ("99,10,2,3\n", "line 2: hour '99' is not a whole hour"),
    ("", "no price row below the header"),
    ("0,10,2,3\n0.5,1,1,1\n", "line 3: hour '0.5' is not a whole hour"),
    ("0,10,2,3\n1,1,1,1\n0,2,2,2\n", "line 4: hour 0 already given on line 2"),
    ("0,ten,2,3\n", "line 2: capability_usd_per_mwh 'ten' is not a number"),
])
def test_bad_price_files_name_the_line(tmp_path, rows, message):
    p = tmp_path / "prices.csv"
    p.write_text(PRICE_HEADER + rows)
    with pytest.raises(ValueError) as ei:
        load_prices(p)
    assert message in str(ei.value)


def test_a_bad_price_file_is_exit_2_and_a_good_one_keeps_its_hours(tmp_path, capsys):
    p = tmp_path / "prices.csv"
    p.write_text(PRICE_HEADER + "0,10,2,3\n3.0,5,1,2\n")
    prices = load_prices(p)
    assert list(prices.index) == [0, 3] and prices.loc[3, "capability_usd_per_mwh"] == 5
    (tmp_path / "bad.csv").write_text(PRICE_HEADER + "0,10,2,3\n0.5,1,1,1\n")
    cap = tmp_path / "c.toml"
    cap.write_text('days = ["regd_paper_40min_2s.csv"]\nprices = "bad.csv"\n'
                   '[[formulations]]\nlabel = "p"\nscenario = "fig6.toml"\n')
    out = tmp_path / "out"
    assert main(["capacity", str(cap), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "prices:" in err and "line 3: hour '0.5'" in err and "Traceback" not in err
    assert not out.exists()


def test_bad_output_folders_are_exit_2(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["robustness", "--case", "nominal", "--out", str(afile)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    p = _study(tmp_path)
    assert main(["sweep", str(p), "--out", str(afile / "sub"), "--workers", "1", "--quiet"]) == 2
    assert "not a folder" in capsys.readouterr().err
    if os.geteuid() != 0:   # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert main(["sweep", str(p), "--out", str(ro / "x"), "--workers", "1", "--quiet"]) == 2


def test_journal_only_without_a_journal_is_exit_2_not_zero_megawatts(tmp_path, capsys):
    cap = tmp_path / "c.toml"
    cap.write_text('days = ["regd_paper_40min_2s.csv"]\n[[formulations]]\nlabel = "p"\nscenario = "fig6.toml"\n')
    assert main(["capacity", str(cap), "--journal-only", "--out", str(tmp_path / "none")]) == 2
    assert "no journalled run" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


# ------------------------------------------------------------------------------- integrity, no gaps


def test_a_cache_root_others_may_write_to_is_refused(tmp_path, monkeypatch):
    from districtfr.core import cache

    root = tmp_path / "shared"
    root.mkdir()
    root.chmod(0o777)
    monkeypatch.setenv("DISTRICTFR_CACHE", str(root))
    with pytest.raises(cache.CacheError, match="writable by others"):
        cache._private_dir(cache.cache_dir("ltv_mpc"))
    root.chmod(0o700)
    cache._private_dir(cache.cache_dir("ltv_mpc"))
    assert stat.S_IMODE((root / "districtfr").stat().st_mode) == 0o700


def test_a_full_disk_mid_sweep_keeps_the_journal_readable(tmp_path, monkeypatch):
    """A case row that cannot be written (ENOSPC while writing its file) leaves no half file that
    would count: the journal holds the cases written before it, each verified."""
    import errno

    from districtfr.cosim.studies.sweep import _write_row, parse_study

    st = parse_study({"base": "fig6.toml", "set": SHORT, "grid": {"signal.amplitude_mw": [1.0, 2.0]}})
    out = tmp_path / "out"
    (out / "cases").mkdir(parents=True)
    row = {"case_id": st.cases[0].id, "case_index": 0, "status": "complete", "overrides": "{}"}
    _write_row(out, row, st.cases[0])
    real = pd.DataFrame.to_parquet

    def full(self, path, *a, **kw):
        real(self, path, *a, **kw)
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    with pytest.raises(OSError):
        _write_row(out, {**row, "case_id": st.cases[1].id, "case_index": 1}, st.cases[1])
    monkeypatch.undo()
    assert sorted(p.name for p in (out / "cases").iterdir()) == [f"{st.cases[0].id}.parquet"]
    df = read_results(out, st.cases)
    assert list(df["case_id"]) == [st.cases[0].id] and not df.attrs["rejected"]


def test_the_lock_file_is_never_followed_through_a_symlink(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    target = tmp_path / "victim.txt"
    target.write_text("keep")
    (out / ".lock").symlink_to(target)
    with pytest.raises(InputError, match="symlink"):
        FolderLock(out).acquire()
    assert target.read_text() == "keep"
    shutil.rmtree(out)
