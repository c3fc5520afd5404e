"""The master loop: FMU ≡ Python plant, the step/time alignment, pause/resume, interruption, recording.

Independent oracle for the alignment: a direct ``PythonPlant`` integration of the inputs the
controller returned (no master involved).
"""
from __future__ import annotations

import json
import time

import numpy as np
import pandas as pd
import pytest

from districtfr.controllers.feedforward import FeedForward
from districtfr.core.contract import Decision, SamplingTimeMismatch, SolveStatus
from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import (
    Checkpoint,
    ControllerError,
    MasterSettings,
    check_sampling_time,
    run,
    trajectory_columns,
)
from districtfr.cosim.loop.recording import _EXACT_FLOATS, RunDirError, RunRecorder, load_run, resume_point
from districtfr.cosim.market.signal import MarketSignal
from districtfr.cosim.prepare import prepare
from districtfr.cosim.runs import run_scenario
from districtfr.cosim.scenario import load_scenario
from districtfr.models.twosite import PLANT
from districtfr.models.twosite.equations import STATE_NAMES
from districtfr.models.twosite.plant import PythonPlant
from tests.helpers import measurement, paper_reference, preview

OPEN_LOOP = REPO / "scenarios" / "open_loop.toml"
# columns that are wall-clock measurements, not results
TIMING = ("solve_time_s", "decide_time_s", "deadline_missed")


def numeric_result_columns(df: pd.DataFrame) -> list[str]:
    return [c for c in df.columns if c not in TIMING and c != "status" and df[c].dtype.kind in "fi"]


def ramp_signal(n=50, dt=2.0) -> MarketSignal:
    """A short synthetic RegD signal: regd[i] = (i mod 20)/20 − 0.5, distinct at every sample."""
    return MarketSignal(t_s=np.arange(n) * dt, values=(np.arange(n) % 20) / 20 - 0.5, dt_s=dt, source="ramp")


class TraceController:
    """Records what it saw; returns u_k = a deterministic, step-varying input."""

    name = "trace"

    def __init__(self, preview_length=4, raise_at=None, exc=KeyboardInterrupt):
        self.preview_length = preview_length
        self.seen = []
        self.raise_at, self.exc = raise_at, exc
        self.resets = 0

    @staticmethod
    def u_of(k: int) -> np.ndarray:
        return np.array([0.5 + 0.2 * np.sin(0.7 * k), 0.42 + 0.05 * np.cos(1.3 * k)])

    def reset(self, measurement):
        self.resets += 1

    def decide(self, m, pv):
        if self.raise_at is not None and m.k == self.raise_at:
            raise self.exc("stop here")
        self.seen.append((m, pv))
        return Decision(u=self.u_of(m.k), status=SolveStatus.OK, solve_time_s=1e-4,
                        info={"k_seen": m.k, "note": f"step {m.k}"})


def settings(n=30, **kw):
    return MasterSettings(n_steps=n, ts_s=2.0, t0_s=-10.0, **kw)


def reference():
    return paper_reference(ramp_signal(), y2_ref_mjps=1.7)


# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def open_loop_runs(tmp_path_factory):
    """The open-loop scenario through the FMU and through the Python plant (full 2,580 s)."""
    sc = load_scenario(OPEN_LOOP)
    out = {}
    for kind in ("fmu", "python"):
        d = tmp_path_factory.mktemp(kind) / "run"
        res = run_scenario(sc, run_dir=d, plant_kind=kind, figures=(kind == "fmu"))
        out[kind] = (res, *load_run(d))
    return out


def test_open_loop_fmu_equals_python_plant(open_loop_runs):
    """Through the FMU and through the Python plant: the same trajectory to ≤ 1e-9 (same RK4 and
    sub-step in both; 1e-9 is the acceptance bound)."""
    (rf, tf, mf), (rp, tp, mp) = open_loop_runs["fmu"], open_loop_runs["python"]
    assert mf["plant"]["kind"] == "fmu" and mp["plant"]["kind"] == "python"
    assert rf.status == rp.status == "complete"
    assert len(tf) == len(tp) == 1290
    cols = numeric_result_columns(tf)
    assert set(STATE_NAMES) <= set(cols) and {"y1_mw", "y2_mjps", "pressure_kpa", "u1", "u2"} <= set(cols)
    diff = np.abs(tf[cols].to_numpy() - tp[cols].to_numpy()).max()
    assert diff <= 1e-9
    # the run actually moved (not a trivially equal constant trajectory)
    assert tf["pressure_kpa"].max() - tf["pressure_kpa"].min() > 50.0


def test_open_loop_record_reproduces_the_authors_inputs(open_loop_runs):
    """The recorded inputs are the authors' law on the held-then-RegD reference; t from −180 s."""
    from districtfr.core.paths import shared_data_dir
    from districtfr.cosim.market.pjm import load_regd

    _, traj, meta = open_loop_runs["fmu"]
    t = traj["t_s"].to_numpy()
    np.testing.assert_array_equal(t, -180.0 + 2.0 * np.arange(1290))
    regd = load_regd(shared_data_dir() / "regd_paper_40min_2s.csv").values
    expected = np.r_[np.zeros(90), regd[:1200]]
    np.testing.assert_array_equal(traj["signal"].to_numpy(), expected)
    np.testing.assert_allclose(traj["u1"], 0.499278 + 0.666 * 0.4 * expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(traj["u2"], 0.41847)
    assert (traj["status"] == "OPEN_LOOP").all()


def test_open_loop_run_directory(open_loop_runs):
    res, traj, meta = open_loop_runs["fmu"]
    d = res.run_dir
    for name in ("trajectory.csv", "trajectory.parquet", "metadata.json", "metrics.json",
                 "figures/run.png", "figures/run.pdf", "figures/portrait.png", "figures/portrait.pdf"):
        assert (d / name).is_file(), name
    assert meta["status"] == "complete" and meta["steps_completed"] == 1290
    assert meta["scenario"]["name"] == "open_loop" and meta["scenario"]["run"]["t_start_s"] == -180.0
    for pkg in ("districtfr", "numpy", "casadi", "cvxpy", "osqp", "fmpy", "python"):
        assert meta["versions"][pkg], pkg
    assert meta["git"] is None or len(meta["git"]["commit"]) == 40
    assert meta["plant"]["sha256"] and meta["started"] and meta["ended"]
    # CSV and Parquet hold the same table, values bit-identical
    csv = pd.read_csv(d / "trajectory.csv", **_EXACT_FLOATS)
    pq = pd.read_parquet(d / "trajectory.parquet")
    cols = numeric_result_columns(pq)
    np.testing.assert_array_equal(csv[cols].to_numpy(), pq[cols].to_numpy())
    m = json.loads((d / "metrics.json").read_text())
    assert m["n_samples"] == 1200  # t ≥ 0 only
    assert 0.0 < m["y1_err_rms_mw"] < 0.2 and m["pressure_outside_band_time_s"] > 0
    assert 0.9 < m["pjm_composite"] <= 1.0
    assert m["n_status_not_ok"] == 0  # the open-loop law is not a failed solve


def test_trace_measurement_at_tk_and_input_over_tk_tk1():
    """Step k's controller saw the state at t_k = t0 + k·Ts; its input was applied over
    [t_k, t_{k+1}]: the states it saw equal a direct integration of u_0 … u_{k−1}."""
    ctl = TraceController()
    res = run(PythonPlant(), ctl, reference(), settings(30))
    assert res.complete and len(ctl.seen) == 30
    direct = PythonPlant()
    direct.reset(None, -10.0)
    traj = res.trajectory()
    for k, (m, _pv) in enumerate(ctl.seen):
        assert m.k == k and m.t_s == -10.0 + 2.0 * k
        np.testing.assert_array_equal(m.x, direct.x)  # measurement at t_k: before u_k acted
        assert m.y1_mw == direct.outputs()["y1_mw"]
        row = traj.iloc[k]
        np.testing.assert_array_equal(row[list(STATE_NAMES)].to_numpy(float), direct.x)
        np.testing.assert_array_equal([row["u1"], row["u2"]], TraceController.u_of(k))
        direct.step(TraceController.u_of(k), 2.0)  # u_k over [t_k, t_k+1]
    np.testing.assert_array_equal(res.checkpoint.x, direct.x)  # the final state, at t_30
    assert res.checkpoint.t_s == -10.0 + 60.0


def test_trace_preview_warmup_and_hold_past_the_end():
    """Preview samples t_k + j·Ts: nominal during the warm-up (t < 0), then nominal + amplitude·regd,
    the last sample held past the end of the signal (50 samples, 0…98 s; the run reaches 110 s)."""
    ctl = TraceController(preview_length=4)
    sig = ramp_signal()
    run(PythonPlant(), ctl, reference(), settings(60))
    for m, pv in ctl.seen:
        assert pv.t_s == m.t_s and pv.dt_s == 2.0 and pv.y1_mw.shape == (4,)
        for j in range(4):
            t = m.t_s + 2.0 * j
            r = 0.0 if t < 0 else sig.values[min(int(round(t / 2.0)), 49)]
            assert pv.signal[j] == r
            assert pv.y1_mw[j] == 5.0 + 2.0 * r and pv.y2_mjps[j] == 1.7
        assert not pv.y1_mw.flags.writeable  # a controller cannot alter later references


def test_start_offset_shifts_the_signal():
    ctl = TraceController(preview_length=1)
    ref = paper_reference(ramp_signal(), start_offset_s=6.0)
    run(PythonPlant(), ctl, ref, MasterSettings(n_steps=5, t0_s=0.0))
    np.testing.assert_array_equal([pv.signal[0] for _, pv in ctl.seen], ramp_signal().values[3:8])


def test_decision_info_becomes_columns_even_when_a_key_appears_late(tmp_path):
    class LateInfo(TraceController):
        def decide(self, m, pv):
            d = super().decide(m, pv)
            if m.k >= 5:
                d.info["slack_kpa"] = 0.1 * m.k
            return d

    rec = RunRecorder(tmp_path / "run")
    run(PythonPlant(), LateInfo(), reference(), settings(10), rec)
    traj, meta = load_run(tmp_path / "run")
    assert list(traj.columns) == trajectory_columns(PLANT, ("y1_mw", "y2_mjps"), ["k_seen", "note", "slack_kpa"])
    np.testing.assert_array_equal(traj["info_k_seen"], np.arange(10))
    assert traj["info_note"].iloc[3] == "step 3"
    assert traj["info_slack_kpa"].iloc[:5].isna().all()
    np.testing.assert_allclose(traj["info_slack_kpa"].iloc[5:], 0.1 * np.arange(5, 10))


def test_deadline_misses_are_counted_and_flagged():
    class Slow(TraceController):
        def decide(self, m, pv):
            if m.k % 3 == 0:
                time.sleep(0.03)
            return super().decide(m, pv)

    res = run(PythonPlant(), Slow(), reference(), settings(9, deadline_s=0.02))
    traj = res.trajectory()
    np.testing.assert_array_equal(traj["deadline_missed"].to_numpy(), np.arange(9) % 3 == 0)
    assert res.deadline_misses == 3
    assert (traj.loc[traj["deadline_missed"], "decide_time_s"] > 0.02).all()


def test_inputs_are_saturated_and_the_command_recorded():
    class Wild(TraceController):
        def decide(self, m, pv):
            return Decision(u=np.array([1.5, -0.2]), status=SolveStatus.FALLBACK)

    traj = run(PythonPlant(), Wild(), reference(), settings(3)).trajectory()
    assert (traj["u1"] == 1.0).all() and (traj["u2"] == 0.0).all()
    assert (traj["u1_cmd"] == 1.5).all() and (traj["status"] == "FALLBACK").all()
    # without saturation the command is applied as it is
    traj = run(PythonPlant(), Wild(), reference(), settings(3, clip_inputs=False)).trajectory()
    assert (traj["u1"] == 1.5).all()


def test_non_finite_decision_stops_the_run_with_a_clear_error(tmp_path):
    class Broken(TraceController):
        def decide(self, m, pv):
            return Decision(u=np.array([np.nan, 0.4]) if m.k == 4 else self.u_of(m.k))

    with pytest.raises(ControllerError, match="step 4"):
        run(PythonPlant(), Broken(), reference(), settings(10), RunRecorder(tmp_path / "r"))
    traj, meta = load_run(tmp_path / "r")
    assert len(traj) == 4 and meta["status"].startswith("interrupted at step 4: ControllerError")


@pytest.mark.parametrize("plant_kind", ["python", "fmu"])
def test_pause_and_resume_in_process_equals_one_run(plant_kind, tmp_path):
    """Stop after 12 of 30 steps, resume from the checkpoint into the same recording: identical to
    one uninterrupted run (bit for bit: the checkpoint restores the exact plant state)."""
    def make():
        if plant_kind == "python":
            return PythonPlant()
        from districtfr.cosim.plants.fmu import FMUPlant
        from districtfr.fmus.build import ensure_fmu
        from tests.helpers import twosite_spec
        path = ensure_fmu(twosite_spec())
        if path is None:
            pytest.skip("no C compiler: no FMU")
        return FMUPlant(PLANT, path)

    whole = run(make(), TraceController(), reference(), settings(30)).trajectory()
    plant, ctl = make(), TraceController()
    rec = RunRecorder(tmp_path / "run")
    first = run(plant, ctl, reference(), settings(30, stop_after=12), rec)
    assert first.status == "paused at step 12" and first.checkpoint.k == 12
    assert load_run(tmp_path / "run")[1]["status"] == "paused at step 12"
    second = run(plant, ctl, reference(), settings(30), rec, start=first.checkpoint)
    assert second.complete and (second.k_start, second.k_end) == (12, 30)
    assert ctl.resets == 2  # no controller state in the checkpoint: reset at the resume
    traj, meta = load_run(tmp_path / "run")
    assert meta["status"] == "complete" and len(traj) == 30
    cols = numeric_result_columns(whole)
    np.testing.assert_array_equal(traj[cols].to_numpy(), whole[cols].to_numpy())


class Integrating(TraceController):
    """A controller with memory: its input depends on everything it saw (exposes get/set_state)."""

    def __init__(self, with_state=True):
        super().__init__()
        self.acc = 0.0
        if not with_state:
            self.get_state = self.set_state = None

    def reset(self, m):
        super().reset(m)
        self.acc = 0.0

    def decide(self, m, pv):
        self.acc += 0.01 * (pv.y1_mw[0] - m.y1_mw) + 0.003
        return Decision(u=np.array([0.45 + self.acc, 0.42]))

    def get_state(self):
        return self.acc

    def set_state(self, acc):
        self.acc = acc


def test_resume_restores_controller_state_from_the_checkpoint():
    """A fresh controller object resumed from a checkpoint continues exactly when the controller
    exposes get_state/set_state; reset instead (no state) it would not."""
    whole = run(PythonPlant(), Integrating(), reference(), settings(20)).trajectory()
    first = run(PythonPlant(), Integrating(), reference(), settings(20, stop_after=9))
    assert first.checkpoint.controller_state is not None
    fresh = Integrating()
    rest = run(PythonPlant(), fresh, reference(), settings(20), first.recorder, start=first.checkpoint)
    assert fresh.resets == 0
    cols = numeric_result_columns(whole)
    np.testing.assert_array_equal(rest.trajectory()[cols].to_numpy(), whole[cols].to_numpy())
    cold = Checkpoint(k=9, t_s=first.checkpoint.t_s, x=first.checkpoint.x)
    other = run(PythonPlant(), Integrating(), reference(), settings(20), start=cold).trajectory()
    assert np.abs(other["u1"].to_numpy() - whole["u1"].to_numpy()[9:]).max() > 1e-3


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_interrupted_run_keeps_every_completed_step_and_resumes_from_disk(exc, tmp_path):
    """A controller that raises at step 17: the record holds steps 0…16, readable as CSV and
    Parquet, says so in the metadata, and a fresh process can resume from it to the same result."""
    d = tmp_path / "run"
    with pytest.raises(exc) as info:
        run(PythonPlant(), TraceController(raise_at=17, exc=exc), reference(), settings(30), RunRecorder(d))
    assert any("steps 0…16 are recorded" in n for n in info.value.__notes__)
    traj, meta = load_run(d)
    assert len(traj) == 17 and list(traj["k"]) == list(range(17))
    assert meta["status"] == f"interrupted at step 17: {exc.__name__}: stop here"
    assert meta["steps_completed"] == 17 and meta["resume"]["k"] == 17
    assert len(pd.read_parquet(d / "trajectory.parquet")) == 17
    # resume from the recording (only the 13 states stored; the trace controller has no memory)
    cp = resume_point(d)
    assert (cp.k, cp.t_s) == (17, -10.0 + 34.0)
    run(PythonPlant(), TraceController(), reference(), settings(30), RunRecorder(d, resume=True), start=cp)
    traj, meta = load_run(d)
    whole = run(PythonPlant(), TraceController(), reference(), settings(30)).trajectory()
    cols = numeric_result_columns(whole)
    np.testing.assert_array_equal(traj[cols].to_numpy(), whole[cols].to_numpy())
    assert meta["status"] == "complete" and meta["resumed"][0]["at_step"] == 17


def test_resume_from_a_recorded_row_redoes_that_step(tmp_path):
    d = tmp_path / "run"
    run(PythonPlant(), TraceController(), reference(), settings(20), RunRecorder(d))
    cp = resume_point(d, k=8)
    assert cp.k == 8 and cp.plant_state is None
    run(PythonPlant(), TraceController(), reference(), settings(20), RunRecorder(d, resume=True), start=cp)
    traj, _ = load_run(d)
    whole = run(PythonPlant(), TraceController(), reference(), settings(20)).trajectory()
    cols = numeric_result_columns(whole)
    np.testing.assert_array_equal(traj[cols].to_numpy(), whole[cols].to_numpy())


def test_a_killed_writer_leaves_a_readable_csv(tmp_path):
    """A process killed mid-write leaves half a line and status "running": load_run reads every
    complete row from the CSV and reports the status as it is."""
    d = tmp_path / "run"
    rec = RunRecorder(d)
    run(PythonPlant(), TraceController(), reference(), settings(6), rec)
    (d / "trajectory.parquet").unlink()
    meta = json.loads((d / "metadata.json").read_text())
    meta["status"] = "running"
    (d / "metadata.json").write_text(json.dumps(meta))
    with open(d / "trajectory.csv", "a") as fh:
        fh.write("6,2.0,0.1,5.2,5.01")  # no newline: the kill came here
    traj, meta = load_run(d)
    assert len(traj) == 6 and meta["status"] == "running"
    assert traj["y1_mw"].notna().all()


def test_recorder_refuses_a_directory_holding_a_run(tmp_path):
    d = tmp_path / "run"
    run(PythonPlant(), TraceController(), reference(), settings(2), RunRecorder(d))
    with pytest.raises(RunDirError, match="already holds a run"):
        RunRecorder(d)


def test_settings_are_validated():
    with pytest.raises(ValueError) as exc:
        MasterSettings(n_steps=0, ts_s=-1.0, deadline_s=0.0, u_min=(0, 0), u_max=None)
    msg = str(exc.value)
    assert "n_steps" in msg and "ts_s" in msg and "deadline_s" in msg and "u_min and u_max" in msg


def test_time_comes_from_the_step_index_not_a_running_sum():
    """Ts = 0.1 s over 1000 steps: a running sum drifts (0.1 is not a binary fraction); t_k must
    equal t0 + k·Ts exactly."""
    ctl = TraceController(preview_length=1)
    run(PythonPlant(substep_s=0.1), ctl, reference(), MasterSettings(n_steps=1000, ts_s=0.1, t0_s=-3.0))
    t = np.array([m.t_s for m, _ in ctl.seen])
    np.testing.assert_array_equal(t, -3.0 + np.arange(1000) * 0.1)
    running = -3.0
    for _ in range(999):
        running += 0.1
    assert running != t[-1]  # the alternative really differs, so the check above has teeth


def test_scenario_overrides_reach_the_run(tmp_path):
    sc = load_scenario(OPEN_LOOP, ["run.duration_s=40", "plant.kind=python", "controller.gain=0.0",
                                   "run.t_start_s=0"])
    res = run_scenario(sc, run_dir=tmp_path / "r", figures=False)
    traj = res.trajectory()
    assert len(traj) == 20 and traj["t_s"].iloc[0] == 0.0
    assert (traj["u1"] == 0.499278).all()  # gain 0: the feed-forward term is off
    assert res.metadata["scenario"]["controller"]["gain"] == 0.0


def test_prepared_plant_matches_scenario_kind():
    sc = load_scenario(OPEN_LOOP)
    prep = prepare(sc, plant_kind="python")
    try:
        assert isinstance(prep.plant, PythonPlant) and prep.settings.n_steps == 1290
    finally:
        prep.plant.close()


def test_failure_between_plant_step_and_its_row_stores_no_wrong_resume_point(tmp_path):
    """A recorder that fails while writing row 3: the plant has already advanced to t_4, so a
    resume point "before step 3" with the plant's state would start the resumed run one step off.
    None is stored; resuming from the last recorded row (step 2, redone) reproduces the run."""
    d = tmp_path / "run"

    class FailingRecorder(RunRecorder):
        def record(self, row):
            if row["k"] == 3:
                raise OSError("disk full")
            super().record(row)

    with pytest.raises(OSError):
        run(PythonPlant(), TraceController(), reference(), settings(10), FailingRecorder(d))
    traj, meta = load_run(d)
    assert list(traj["k"]) == [0, 1, 2] and meta["steps_completed"] == 3
    assert meta["status"].startswith("interrupted at step 3") and not meta.get("resume")
    cp = resume_point(d)
    assert (cp.k, cp.t_s) == (2, -10.0 + 4.0)
    whole = run(PythonPlant(), TraceController(), reference(), settings(10)).trajectory()
    np.testing.assert_array_equal(cp.x, whole.loc[whole["k"] == 2, list(STATE_NAMES)].to_numpy()[0])


def test_a_controller_built_for_another_sampling_time_is_refused_before_anything_runs(tmp_path):
    """An NMPC discretized for Ts = 1 s in a run at Ts = 2 s would predict with the wrong model and
    read its preview at the wrong times for the whole run: the master refuses it, naming both
    periods, before resetting the plant or writing a row; at equal Ts the same controller is let in."""
    from districtfr.controllers.nmpc import NMPC

    ctrl = NMPC(ts_s=1.0)
    plant = PythonPlant()
    d = tmp_path / "run"
    with pytest.raises(SamplingTimeMismatch) as err:
        run(plant, ctrl, reference(), settings(3), RunRecorder(d))
    assert "Ts = 1 s" in str(err.value) and "every 2 s" in str(err.value) and "'nmpc'" in str(err.value)
    assert not (d / "trajectory.csv").exists() and plant.t_s == 0.0   # nothing recorded, plant untouched
    check_sampling_time(NMPC(ts_s=2.0), 2.0)                    # same period: accepted
    check_sampling_time(TraceController(), 0.5)                 # no ts_s: a law for any Ts
    run(PythonPlant(), FeedForward(), reference(), MasterSettings(n_steps=3, ts_s=1.0, t0_s=-10.0))


def test_a_preview_sampled_at_another_period_is_refused_by_the_controllers():
    """Driven outside the master, the MPCs check ``Preview.dt_s`` against the Ts they were built for."""
    from districtfr.controllers.nmpc import NMPC

    x = PythonPlant().x
    m = measurement(0, 0.0, x, 5.0, 1.7, 780.0)
    n = 6
    pv = preview(0.0, 1.0, np.full(n, 5.0), np.full(n, 1.7), np.zeros(n))
    with pytest.raises(SamplingTimeMismatch, match="Ts = 2 s, the preview is sampled every 1 s"):
        NMPC(ts_s=2.0).decide(m, pv)
