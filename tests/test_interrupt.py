"""Ctrl-C on a running NMPC scenario: CasADi discards the KeyboardInterrupt raised inside IPOPT's
iterations, so the loop has to notice the signal itself. A real SIGINT is sent to a real
``cosim run`` process once it has recorded a few steps."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow

# An interactive shell gives the command the default SIGINT handler; a test runner started in the
# background may have SIGINT ignored, which the child would inherit, so the child sets it back.
_CHILD = """
import signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)
from districtfr.cosim.cli.main import main
raise SystemExit(main(sys.argv[1:]))
"""


def _rows(path: Path) -> int:
    try:
        with open(path, newline="") as fh:
            return max(0, sum(1 for _ in fh) - 1)
    except FileNotFoundError:
        return 0


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_stops_an_nmpc_run_within_one_step(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", _CHILD, "run", str(ROOT / "scenarios" / "fig4_nmpc.toml"), "--plant",
           "python", "--main-only", "--no-figures", "--quiet", "--set", "run.duration_s=420", "--out", str(out)]
    n_steps = 300
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COSIM_TRACEBACK": ""})
    try:
        deadline = time.monotonic() + 120.0
        while _rows(out / "trajectory.csv") < 5:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run recorded no steps in 120 s"
            time.sleep(0.05)
        seen = _rows(out / "trajectory.csv")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (stdout, stderr)
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["status"].startswith("interrupted at step"), meta["status"]
    assert "KeyboardInterrupt" in meta["status"]
    with open(out / "trajectory.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    # Stopped within one step of the signal (a step or two may have completed between reading the
    # file and the signal's delivery), far from the run's end.
    assert seen <= len(rows) <= seen + 3 < n_steps
    assert int(meta["status"].split()[3].rstrip(":")) == len(rows)
    # The interrupted solve is not recorded as a fallback decision.
    assert {r["status"] for r in rows} == {"OK"}
    assert "interrupted" in stderr


class _Swallowing:
    """A controller whose 'solver' catches the KeyboardInterrupt of a SIGINT that arrives during
    its decision and returns normally, as CasADi does inside IPOPT."""

    name = "swallowing"
    preview_length = 1

    def __init__(self, at_step: int) -> None:
        self.at_step = at_step

    def reset(self, measurement) -> None: ...

    def decide(self, m, pv):
        from districtfr.core.contract import Decision, SolveStatus
        if m.k == self.at_step:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.5)   # the handler runs here and raises KeyboardInterrupt …
            except KeyboardInterrupt:
                pass              # … which the 'solver' discards
        return Decision(u=[0.5, 0.42], status=SolveStatus.OK, solve_time_s=1e-4)


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_a_swallowed_interrupt_stops_the_loop_before_the_decision_is_applied():
    import numpy as np

    from districtfr.cosim.loop.master import MasterSettings, run
    from districtfr.cosim.market.signal import MarketSignal
    from districtfr.models.twosite.plant import PythonPlant

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        from tests.helpers import paper_reference

        sig = MarketSignal(t_s=np.arange(40) * 2.0, values=np.zeros(40), dt_s=2.0, source="zeros")
        ref = paper_reference(sig, y2_ref_mjps=1.7)
        with pytest.raises(KeyboardInterrupt) as info:
            run(PythonPlant(), _Swallowing(at_step=4), ref, MasterSettings(n_steps=20, t0_s=0.0))
        assert "steps 0…3 are recorded" in " ".join(info.value.__notes__)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    finally:
        signal.signal(signal.SIGINT, previous)
