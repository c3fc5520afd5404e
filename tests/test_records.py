"""Fault injection on run records: concurrent runs, kills, signals, a full disk, hostile paths."""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from districtfr.controllers.feedforward import FeedForward
from districtfr.core.paths import shared_data_dir
from districtfr.cosim.cli.main import main
from districtfr.cosim.loop.master import MasterSettings, run, trajectory_columns
from districtfr.cosim.loop.recording import RecordingError, RunDirError, RunRecorder, load_run
from districtfr.cosim.market.pjm import load_regd
from districtfr.models.twosite.plant import PLANT
from tests.helpers import paper_reference

REPO = Path(__file__).resolve().parents[1]
OPEN_LOOP = str(REPO / "scenarios" / "open_loop.toml")
DAY = str(REPO / "scenarios" / "open_loop_day.toml")
PY = [sys.executable]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _reference():
    return paper_reference(load_regd(shared_data_dir() / "regd_paper_40min_2s.csv"))


def _run_into(out: Path, n: int = 6, **kw):
    from districtfr.models.twosite.plant import PythonPlant
    rec = RunRecorder(out, metadata={"scenario": {"name": "t", "run": {"n": n}}}, **kw)
    return rec, run(PythonPlant(), FeedForward(), _reference(), MasterSettings(n_steps=n), rec)


def _cosim(*args, **kw):
    return subprocess.Popen([*PY, "-m", "districtfr.cosim.cli", *args], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=kw.get("cwd", REPO))


# ------------------------------------------------------------------------------------ one directory


def test_a_second_recorder_on_a_claimed_directory_is_refused(tmp_path):
    first = RunRecorder(tmp_path / "run")
    with pytest.raises(RunDirError, match="claimed by another run"):
        RunRecorder(tmp_path / "run")
    first._release()   # a claim released (the process ended) still refuses: the claim file stays
    with pytest.raises(RunDirError, match="claimed by another run"):
        RunRecorder(tmp_path / "run")


def test_concurrent_runs_on_one_directory_one_refused_no_data_mixed(tmp_path):
    out = tmp_path / "run"
    common = [OPEN_LOOP, "--plant", "python", "--quiet", "--no-figures", "--out", str(out)]
    a = _cosim("run", *common, "--set", "run.duration_s=40", "--set", "signal.amplitude_mw=1.0")
    b = _cosim("run", *common, "--set", "run.duration_s=40", "--set", "signal.amplitude_mw=2.0")
    (_, ea), (_, eb) = a.communicate(timeout=300), b.communicate(timeout=300)
    assert sorted([a.returncode, b.returncode]) == [0, 2], (ea, eb)
    loser = ea if a.returncode == 2 else eb
    assert str(out) in loser and ("claimed by another run" in loser or "already holds a run" in loser)
    traj, meta = load_run(out)
    amp = meta["scenario"]["signal"]["amplitude_mw"]
    n = meta["n_steps"]
    assert meta["status"] == "complete" and len(traj) == meta["steps_completed"] == n > 0
    assert list(traj["k"]) == list(range(n))
    # every row is the winner's: its reference is nominal + its own amplitude · regd
    assert np.allclose(traj["y1_ref_mw"], 5.0 + amp * traj["signal"])


# ------------------------------------------------------------------------------------------- kills


KILL_IN_PARQUET = r"""
import os, signal, sys
sys.path.insert(0, {repo!r})
import pandas as pd
from tests.test_records import _run_into
from pathlib import Path

def torn(self, fh, **kw):
    fh.write(b"PAR1" + b"\0" * 100)      # half a file, then the process dies
    fh.flush()
    os.kill(os.getpid(), signal.SIGKILL)
pd.DataFrame.to_parquet = torn
_run_into(Path({out!r}), n=8)
"""


def test_kill_during_the_parquet_write_leaves_a_loadable_run(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([*PY, "-c", KILL_IN_PARQUET.format(repo=str(REPO), out=str(out))], env=ENV,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "trajectory.parquet").exists()   # the torn file never took the real name
    traj, meta = load_run(out)
    assert len(traj) == 8 and list(traj["k"]) == list(range(8))
    assert meta["trajectory_source"].startswith("trajectory.csv")


def test_an_unreadable_parquet_falls_back_to_the_csv_and_says_so(tmp_path):
    out = tmp_path / "run"
    _run_into(out, n=5)
    (out / "trajectory.parquet").write_bytes(b"PAR1 torn")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        traj, meta = load_run(out)
    assert len(traj) == 5 and "unreadable" in meta["trajectory_source"]
    (out / "trajectory.parquet").unlink()
    with pytest.warns(RuntimeWarning, match="no trajectory.parquet"):
        assert len(load_run(out)[0]) == 5


def _wait_rows(out: Path, n: int, proc, timeout: float = 120.0) -> None:
    t_end = time.monotonic() + timeout
    csv = out / "trajectory.csv"
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"run ended early: {proc.communicate()}")
        if csv.exists() and csv.read_text().count("\n") > n:
            return
        time.sleep(0.05)
    raise AssertionError("run did not record steps in time")


@pytest.mark.parametrize("signals,code", [((signal.SIGTERM,), 143), ((signal.SIGINT, signal.SIGINT), 130)])
def test_sigterm_and_a_double_ctrl_c_finish_the_record(tmp_path, signals, code):
    out = tmp_path / "run"
    proc = _cosim("run", DAY, "--plant", "python", "--quiet", "--no-figures", "--out", str(out))
    _wait_rows(out, 20, proc)
    for s in signals:
        proc.send_signal(s)
        time.sleep(0.01)
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"still running 120 s after {signals}: {proc.communicate()[1][-2000:]}") from None
    assert proc.returncode == code, err
    assert "Traceback" not in err
    traj, meta = load_run(out)
    assert meta["status"].startswith(f"interrupted at step {len(traj)}")
    assert meta["steps_completed"] == len(traj) >= 20
    assert meta["trajectory_source"] == "trajectory.parquet"


# --------------------------------------------------------------------------------------- full disk


class _FullDisk:
    """A CSV writer on a disk that fills up after ``n_ok`` rows (the row partly written)."""

    def __init__(self, inner, fh, n_ok):
        self.inner, self.fh, self.n_ok = inner, fh, n_ok

    def writerow(self, row):
        if self.n_ok == 0:
            self.fh.write("0,1.5,")          # half a line reaches the disk
            self.fh.flush()
            raise OSError(errno.ENOSPC, "No space left on device")
        self.n_ok -= 1
        return self.inner.writerow(row)


def test_a_full_disk_reports_the_steps_on_disk_and_keeps_metadata_consistent(tmp_path, monkeypatch):
    from districtfr.models.twosite.plant import PythonPlant
    out = tmp_path / "run"
    rec = RunRecorder(out)
    begin = rec.begin

    def begin_then_fill(*a, **kw):
        cols = begin(*a, **kw)
        rec._writer = _FullDisk(rec._writer, rec._fh, 4)
        return cols
    monkeypatch.setattr(rec, "begin", begin_then_fill)
    with pytest.raises(RecordingError, match="the disk is full; 4 steps are on disk"):
        run(PythonPlant(), FeedForward(), _reference(), MasterSettings(n_steps=10), rec)
    traj, meta = load_run(out)
    assert len(traj) == meta["steps_completed"] == 4
    assert meta["status"] == "failed: disk full after 4 steps"
    assert meta["interruption"].startswith("interrupted at step") and "disk is full" in meta["interruption"]
    assert meta["resume"] is None and "4 steps on disk" in meta["disk_error"]


def test_a_disk_too_full_for_a_new_file_still_gets_the_final_status(tmp_path, monkeypatch):
    """With no room for a new metadata file the final status goes into the old one's blocks."""
    from districtfr.cosim.loop import recording
    from districtfr.models.twosite.plant import PythonPlant
    out = tmp_path / "run"
    rec = RunRecorder(out)
    begin = rec.begin

    def begin_then_fill(*a, **kw):
        cols = begin(*a, **kw)
        rec._writer = _FullDisk(rec._writer, rec._fh, 3)

        def no_new_file(path, obj, **kw):
            raise OSError(errno.ENOSPC, "No space left on device")
        monkeypatch.setattr(recording, "_write_json", no_new_file)
        return cols
    monkeypatch.setattr(rec, "begin", begin_then_fill)
    with pytest.raises(RecordingError, match="3 steps are on disk"):
        run(PythonPlant(), FeedForward(), _reference(), MasterSettings(n_steps=10), rec)
    monkeypatch.undo()
    traj, meta = load_run(out)
    assert len(traj) == meta["steps_completed"] == 3
    assert meta["status"] == "failed: disk full after 3 steps" and meta["ended"]


# ----------------------------------------------------------------------------------- hostile paths


@pytest.mark.parametrize("name", ["../../escaped", "/tmp/absolute-escape", "..", "a/../../b"])
def test_scenario_names_cannot_leave_the_output_directory(tmp_path, name, capsys):
    work = tmp_path / "w"
    (work / "out").mkdir(parents=True)
    sc = work / "s.toml"
    sc.write_text(f'name = {json.dumps(name)}\n[plant]\nkind = "python"\n[signal]\nfile = "regd_paper_40min_2s.csv"\n'
                  f'[run]\nduration_s = 4.0\noutput_dir = {json.dumps(str(work / "out"))}\n'
                  '[supervisor]\nenabled = false\n[controller]\ntype = "feedforward"\n')
    before = set(tmp_path.rglob("*"))
    assert main(["run", str(sc), "--quiet", "--no-figures"]) == 0
    new = set(tmp_path.rglob("*")) - before
    assert new and all((work / "out") in p.parents for p in new), sorted(map(str, new))
    assert not Path("/tmp/absolute-escape").exists() or name != "/tmp/absolute-escape"


def test_symlinks_planted_in_the_run_directory_are_not_followed(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    for name in ("metadata.json.tmp", "trajectory.csv.tmp", "trajectory.parquet.tmp", "metadata.json",
                 "trajectory.parquet"):
        (out / name).symlink_to(victim)
    with pytest.raises(RunDirError, match="already holds a run"):
        RunRecorder(out)          # a metadata.json (even a link) is a run: not overwritten
    (out / "metadata.json").unlink()
    rec, res = _run_into(out, n=3)
    assert victim.read_text() == "keep me"
    assert not (out / "trajectory.parquet").is_symlink() and len(load_run(out)[0]) == 3


def test_a_symlinked_claim_is_refused(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / ".run-claim").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(RunDirError, match="claimed|symlink"):
        RunRecorder(out)
    assert not (tmp_path / "elsewhere").exists()


def test_output_folder_that_is_a_file_is_exit_2(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["run", OPEN_LOOP, "--plant", "python", "--set", "run.duration_s=4", "--out", str(f / "run")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["run", OPEN_LOOP, "--plant", "python", "--set", "run.duration_s=4", "--out", str(f)]) == 2
    assert str(f) in capsys.readouterr().err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_output_folder_is_exit_2(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    assert main(["run", OPEN_LOOP, "--plant", "python", "--set", "run.duration_s=4", "--out", str(ro / "run")]) == 2
    assert "permission denied" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- resume


def test_resume_refuses_a_different_scenario(tmp_path):
    out = tmp_path / "run"
    rec = RunRecorder(out, metadata={"scenario": {"signal": {"amplitude_mw": 2.0}}})
    rec.begin(trajectory_columns(PLANT), start_k=0)
    rec.record({"k": 0})
    rec.finish("paused at step 1")
    other = RunRecorder(out, metadata={"scenario": {"signal": {"amplitude_mw": 1.0}}}, resume=True)
    with pytest.raises(RunDirError, match=r"scenario differs.*signal\.amplitude_mw"):
        other.begin(trajectory_columns(PLANT), start_k=1)
    same = RunRecorder(out, metadata={"scenario": {"signal": {"amplitude_mw": 2.0}}}, resume=True)
    same.begin(trajectory_columns(PLANT), start_k=1)
    same.finish("complete")
