"""The estimator under sensor faults: readings it cannot believe are left out, a faulty sensor is
isolated (offsets only it revealed frozen), a filter that cannot go on fails loudly and the
supervisor trips. The faults are scenario inputs ([sensors.<name>] fault_*)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from districtfr.controllers.estimation.health import EstimatorHealth, HealthSettings
from districtfr.cosim.loop.recording import load_run
from districtfr.cosim.loop.sensors import SensorModel, SignalNoise
from districtfr.cosim.runs import run_scenario
from districtfr.cosim.scenario import load_scenario

BASE = ["controller.estimator=ekf", "plant.kind=python", "run.duration_s=900",
        "sensors.p1_kpa.std=1.0", "sensors.p2_kpa.std=1.0"]


def test_sensor_faults_as_scenario_inputs():
    sm = SensorModel({"a": SignalNoise(fault_t_s=10.0, fault_bias=3.0, fault_drift_per_s=0.5),
                      "b": SignalNoise(fault_t_s=10.0, fault_stuck=True),
                      "c": SignalNoise(fault_t_s=10.0, fault_end_s=14.0, fault_dropout=True),
                      "d": SignalNoise(fault_t_s=10.0, fault_spike=100.0, fault_spike_every_s=4.0)})
    rows = [sm.read({"a": 1.0, "b": float(k), "c": 5.0, "d": 0.0}, k, 2.0 * k) for k in range(10)]
    a, b, c, d = (np.array([r[n] for r in rows]) for n in "abcd")
    assert list(a[:5]) == [1.0] * 5 and a[5] == 4.0 and a[6] == pytest.approx(5.0) and a[9] == pytest.approx(8.0)
    assert list(b[:5]) == [0, 1, 2, 3, 4] and list(b[5:]) == [4.0] * 5          # frozen at its last value
    assert np.isnan(c[5]) and np.isnan(c[6]) and list(c[7:]) == [5.0] * 3      # t = 10, 12 out; 14 back
    assert list(d) == [0.0] * 5 + [100.0, 0.0, 100.0, 0.0, 100.0]
    with pytest.raises(Exception, match="fault_spike_every_s"):
        load_scenario("fig6.toml", ["sensors.p1_kpa.fault_spike_every_s=0"])


def _health(m=3, **kw):
    return EstimatorHealth(tuple(f"s{i}" for i in range(m)), np.full(m, 0.1), HealthSettings(**kw))


def test_the_gate_and_isolation_after_consecutive_rejections():
    h = _health(isolate_after=3)
    z = np.array([0.5, 20.0, 1.0])
    rej, zz = h.gate(z * 0.1, np.full(3, 0.01))
    assert list(rej) == [False, True, False] and zz == pytest.approx(z)
    spared = []
    for k in range(3):
        h.after_step(k, 2.0 * k, np.array([1.0 + k, 9.0, 2.0 - k]), rej, z,
                     lambda d: spared.append(d.copy()) or None)
    assert list(h.isolated) == [False, True, False] and h.failed is None
    assert [e.kind for e in h.events] == ["rejected", "isolated"] and h.events[-1].sensor == "s1"
    # a sensor that cannot be spared fails the estimator instead
    h2 = _health(isolate_after=1)
    h2.after_step(0, 0.0, np.array([1.0, 9.0, 2.0]), rej, z, lambda d: "s0 alone tells nothing")
    assert h2.failed == "s1: rejected on 1 consecutive steps (a bias, a drift or a wrong reading); " \
                        "without it s0 alone tells nothing" and not h2.isolated.any()


def test_stuck_needs_the_plant_to_move_and_resets_fail_when_repeated():
    h = _health(stuck_steps=4, stuck_move_sigma=5.0)
    never = np.zeros(3, bool)
    for k in range(8):   # the plant at rest: every reading constant, nothing is stuck
        h.after_step(k, 2.0 * k, np.array([1.0, 2.0, 3.0]), never, np.zeros(3), lambda d: None)
    assert not h.isolated.any()
    for k in range(8, 16):   # s0, s1 repeat while s2 moves by far more than 5 σ, the filter agreeing
        h.after_step(k, 2.0 * k, np.array([1.0, 2.0, 3.0 + (k - 8)]), never, np.zeros(3), lambda d: None)
    assert not h.isolated.any()   # (a valve at its limit: the filter expects the repeats)
    for k in range(16, 24):   # now the filter comes to disagree with s0 and s1 (4 σ): stuck
        h.after_step(k, 2.0 * k, np.array([1.0, 2.0, 3.0 + (k - 8)]), never,
                     np.array([4.0, 4.0, 0.0]) * (k == 20), lambda d: None)
    assert list(h.isolated) == [True, True, False]
    assert "stuck" in h.events[0].cause and "s2" in h.events[0].cause
    r = _health(max_resets=2, reset_window_steps=10)
    for k in (0, 3, 6):
        r.note_reset(k, 2.0 * k, "non-finite estimate")
    assert r.failed and "3 re-initializations" in r.failed
    assert r.diverged(np.array([np.nan]), np.eye(1), np.ones(1)) == "non-finite estimate"
    assert r.diverged(np.zeros(1), np.eye(1) * 1e9, np.ones(1)).startswith("variance")


def _run(tmp_path, name, *sets):
    sc = dataclasses.replace(load_scenario("fig6.toml", [*BASE, *sets]), figure=None)
    res = run_scenario(sc, run_dir=tmp_path / name, figures=False)
    traj, meta = load_run(tmp_path / name)
    text = ("info_est_event", "info_est_isolated", "info_est_failed")   # text columns (empty: NaN)
    est = traj[[c for c in traj if c.startswith("info_est_") and c not in text
                and traj[c].dtype.kind == "f"]].to_numpy()
    return res, traj, meta, int((~np.isfinite(est)).any(axis=1).sum())


@pytest.mark.slow
def test_a_wild_a_stuck_and_a_dropped_pressure_sensor_keep_the_estimate_and_the_score(tmp_path):
    """1e6-kPa readings on p1 every step, p1 stuck, p1 missing — each from t = 300 s: no
    non-finite estimate, the sensor isolated within 120 s (or, missing, left out), the run
    complete and PJM within 0.03 of the fault-free run. Without both pressures the plant cannot be
    estimated: the estimator fails and the supervisor trips (exit 3's status)."""
    ok, _, _, nf = _run(tmp_path, "ok")
    assert nf == 0 and ok.status == "complete"
    for name, fault in (("wild", ["sensors.p1_kpa.fault_spike=1e6", "sensors.p1_kpa.fault_spike_every_s=2"]),
                        ("stuck", ["sensors.p1_kpa.fault_stuck=true"]),
                        ("dropout", ["sensors.p1_kpa.fault_dropout=true"])):
        res, traj, meta, nf = _run(tmp_path, name, "sensors.p1_kpa.fault_t_s=300", *fault)
        assert nf == 0, name
        assert res.status == "complete", (name, res.status)
        assert abs(res.metrics["pjm_composite"] - ok.metrics["pjm_composite"]) <= 0.03, name
        events = meta["estimator"]["events"]
        first = next(e for e in events if e["kind"] in ("isolated", "missing"))
        assert first["sensor"] == "p1_kpa" and 300.0 <= first["t_s"] <= 420.0, (name, first)
        if name != "dropout":
            assert meta["estimator"]["isolated"] == ["p1_kpa"]
        assert traj["info_est_event"].astype(str).str.contains("p1_kpa").any()
    res, traj, meta, nf = _run(tmp_path, "blind", "sensors.p1_kpa.fault_t_s=300", "sensors.p1_kpa.fault_dropout=true",
                               "sensors.p2_kpa.fault_t_s=300", "sensors.p2_kpa.fault_dropout=true")
    assert nf == 0
    assert res.status.startswith("tripped") and "estimator failed" in res.status
    assert meta["supervisor"]["tripped_at_end"] and meta["estimator"]["failed"]


@pytest.mark.slow
def test_an_untold_heat_demand_step_is_a_change_of_the_plant_not_a_sensor_fault(tmp_path):
    """Site 2's heat demand drops 20 % at t = 1,200 s, untold, with the matrix's sensor noise (Fig. 6
    case, 40 min). The pipe's steam velocity moves first, far beyond the gate of a filter that
    expects no change; rejecting it ten times isolated the one sensor that told the truth, froze the
    offsets and failed the estimator (83 nominal restarts, PJM 0.648 against 0.800 for the controller
    told the step). Widened, the filter's covariance explains the readings: nothing is isolated,
    nothing fails, and the score is at least the told controller's less 0.03."""
    from districtfr.cosim.runs import run_scenario
    from districtfr.cosim.scenario import load_scenario
    from districtfr.cosim.studies import robustness as rb
    from districtfr.models.twosite.params import TwoSiteParams

    case = rb.cases(1200.0, TwoSiteParams())["Q_L2 step -20% untold, noise"]
    res = {}
    for est in ("ekf", "known"):
        sc = load_scenario("fig6", rb.cell_overrides(est, case, "python"))
        res[est] = run_scenario(sc, run_dir=tmp_path / est, figures=False)
    ekf = res["ekf"]
    assert ekf.status == "complete", ekf.status
    tr = ekf.trajectory()
    assert not tr["info_est_failed"].astype(bool).any()
    assert not tr["info_est_isolated"].astype(object).map(lambda v: isinstance(v, str) and v != "").any()
    assert (tr["reason"] != "nominal_restart").all()
    assert "doubt" in " ".join(v for v in tr["info_est_event"].astype(object) if isinstance(v, str))
    assert ekf.metrics["pjm_composite"] >= res["known"].metrics["pjm_composite"] - 0.03
