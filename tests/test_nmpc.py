"""The NMPC baseline (controllers/nmpc.py) in short closed loops with the Python plant.

Scenario of every run (the paper's figure settings): start at t = −180 s at the nominal equilibrium, power
reference held at 1.0 p.u. until t = 0, then y1_ref = 5 + 2·regd MW from the paper's RegD signal;
y2_ref = Y2. Runs end at t = +180 s (180 steps of 2 s), so 90 steps follow the RegD signal.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from districtfr.controllers.feedforward import FeedForward
from districtfr.controllers.nmpc import FIG5_Q_DIAG, NMPC, from_settings, reference_trajectory, terminal_weight
from districtfr.controllers.tracking import outer_model
from districtfr.core.contract import Constraints, ControllerContext, SolveStatus
from districtfr.models.twosite.equations import outputs_function
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PythonPlant
from tests.golden import shared_data_dir
from tests.helpers import measurement, preview

pytestmark = pytest.mark.slow

TS = 2.0
T0 = -180.0
N_STEPS = 180
Y2 = 1.6866666666666668
#: the Figs. 4–5 settings (scenarios/fig5.toml): Q_z = diag(500,1,1,1,1,500,1,1,1), R = I
FIG5 = {"Q_z": list(FIG5_Q_DIAG), "R": 1.0}
#: intersample resolution of the plant trajectory used for the band check [s]
FINE_DT = 0.2


@functools.lru_cache(maxsize=None)
def _regd() -> np.ndarray:
    data = np.loadtxt(shared_data_dir() / "regd_paper_40min_2s.csv", delimiter=",", skiprows=1)
    assert np.allclose(np.diff(data[:, 0]), TS)
    return data[:, 1]


def _regd_at(t: float) -> float:
    """Sample-and-hold RegD: 0 before t = 0 (reference held at nominal), last sample held at the end."""
    k = int(np.floor(t / TS + 1e-9))
    r = _regd()
    return 0.0 if k < 0 else float(r[min(k, r.size - 1)])


def _ctx(band=None, u_max=(1.0, 1.0)) -> ControllerContext:
    return ControllerContext(params=TwoSiteParams(), ts_s=TS,
                             constraints=Constraints(pressure_band_kpa=band, u_max=u_max))


def closed_loop(ctrl, n_steps: int = N_STEPS) -> dict:
    """Run ``ctrl`` on the Python plant; arrays at the sampling instants t_1..t_n and intersample.

    The plant is advanced in FINE_DT chunks with u held: the same RK4 sub-steps (0.01 s) as one
    2-s step, so the trajectory is identical and the pressure is also seen between samples.
    """
    plant = PythonPlant(t0_s=T0)
    rec = {k: [] for k in ("t", "y1", "y1_ref", "y2", "p", "u", "dec", "meas", "prev", "p_fine", "x")}
    for k in range(n_steps):
        t = T0 + k * TS
        o = plant.outputs()
        m = measurement(k, t, plant.x, o["y1_mw"], o["y2_mjps"], o["pressure_kpa"])
        if k == 0:
            ctrl.reset(m)
        n = ctrl.preview_length
        r = np.array([_regd_at(t + i * TS) for i in range(n)])
        pv = preview(t, TS, 5.0 + 2.0 * r, np.full(n, Y2), r)
        dec = ctrl.decide(m, pv)
        for _ in range(int(round(TS / FINE_DT))):
            plant.step(dec.u, FINE_DT)
            rec["p_fine"].append(plant.outputs()["pressure_kpa"])
        o = plant.outputs()
        rec["t"].append(t + TS)
        rec["y1"].append(o["y1_mw"])
        rec["y1_ref"].append(5.0 + 2.0 * _regd_at(t + TS))
        rec["y2"].append(o["y2_mjps"])
        rec["p"].append(o["pressure_kpa"])
        rec["u"].append(np.array(dec.u))
        rec["x"].append(plant.x)
        rec["dec"].append(dec)
        rec["meas"].append(m)
        rec["prev"].append(pv)
    out = {k: (np.array(v) if k not in ("dec", "meas", "prev") else v) for k, v in rec.items()}
    out["regd_mask"] = out["t"] > 0.0
    return out


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def _y1_rms(run) -> float:
    m = run["regd_mask"]
    return _rms(run["y1"][m] - run["y1_ref"][m])


def _timing(label: str, run) -> None:
    ts = np.array([d.info["t_solve_s"] for d in run["dec"]]) * 1e3
    it = np.array([d.info["ipopt_iter"] for d in run["dec"]])
    print(f"\n[nmpc timing] {label}: solve median {np.median(ts):.1f} ms, p99 "
          f"{np.percentile(ts, 99):.1f} ms, max {ts.max():.1f} ms; IPOPT iterations median "
          f"{np.median(it):.0f}, max {it.max()}")


# ---- runs shared by several tests (each is a few seconds) ----------------------------------------

@pytest.fixture(scope="module")
def fig5_run():
    """The Figs. 4–5 setting: Q = diag(500,1,1,1,1,500,1,1,1), R = I, no band, u1 ≤ 1."""
    run = closed_loop(from_settings(FIG5, _ctx()))
    _timing("Fig. 5 weights, no band", run)
    return run


@pytest.fixture(scope="module")
def ff_run():
    return closed_loop(FeedForward())


@pytest.fixture(scope="module")
def band_run():
    """A narrow band 779–781 kPa and u1 ≤ 0.53, both of which the unconstrained run violates."""
    ctrl = from_settings(FIG5, _ctx(band=(779.0, 781.0), u_max=(0.53, 1.0)))
    run = closed_loop(ctrl)
    run["ctrl"] = ctrl
    _timing("band 779-781 kPa, u1 <= 0.53", run)
    return run


# ---- settings ------------------------------------------------------------------------------------

def test_unknown_and_bad_settings_are_all_listed():
    with pytest.raises(ValueError) as exc:
        from_settings({"horizn": 5, "Q": [1] * 9, "R": [1.0, 2.0, 3.0], "compile": "maybe",
                       "max_iter": 0}, _ctx())
    msg = str(exc.value)
    assert "Q: unknown key" in msg and "horizn: unknown key" in msg     # every unknown key,
    assert msg.index("Q: unknown key") < msg.index("horizn: unknown key")   # sorted
    for word in ("R: ", "compile: ", "max_iter: "):   # and every bad value, in the same error
        assert word in msg, word
    assert "Q_z" in msg and "penalty_per_kpa" in msg   # the known keys are named too


def test_settings_are_applied():
    c = from_settings({"horizon": 3, "n_substeps": 15, "Q_z": [10, 1, 1, 1, 1, 10, 1, 1, 1],
                       "R": [0.01, 0.02], "penalty_per_kpa": 70.0}, _ctx(band=(730.0, 830.0)))
    assert isinstance(c, NMPC)
    assert c.settings.horizon == 3 and c.settings.n_substeps == 15 and c.settings.rho == 70.0
    assert c.settings.R == (0.01, 0.02) and c.band == (730.0, 830.0)
    assert from_settings({"R": 1.0}, _ctx()).settings.R == (1.0, 1.0)
    # default penalty: 10 × the largest state weight per kPa (the recommended range is 5–10 × max diag Q)
    assert from_settings(FIG5, _ctx()).settings.rho == 10.0 * max(FIG5_Q_DIAG)


# ---- pieces shared with the proposed controller -------------------------------------------------

def test_terminal_weight_solves_the_dare_of_the_inner_chain():
    """The shared terminal weight against the DARE residual and the chain's analytic properties."""
    om = outer_model(TS)
    A, B = om.A_z, om.B_z
    eig = np.sort_complex(np.linalg.eigvals(A))
    assert np.allclose(np.sort(eig.real), [-5] * 5 + [-1] * 4, atol=2e-2)  # repeated poles: O(eps^(1/5))
    assert np.allclose(A @ np.linalg.solve(A, -B), -B)  # z = (v1, 0.., v2, 0..) is an equilibrium
    z_eq = np.zeros(9)
    z_eq[0], z_eq[5] = 0.3, -0.7
    assert np.allclose(A @ z_eq + B @ np.array([0.3, -0.7]), 0.0)
    q, r = np.array(FIG5_Q_DIAG), np.ones(2)
    P = terminal_weight(q, r, TS)
    F, G = om.F, om.G
    Q, R = np.diag(q), np.diag(r)
    K = np.linalg.solve(R + G.T @ P @ G, G.T @ P @ F)
    resid = F.T @ P @ F - P - F.T @ P @ G @ K + Q
    assert np.max(np.abs(resid)) < 1e-8 * np.max(np.abs(P))
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_reference_construction():
    s = 1.0 + 0.01 * np.arange(6) ** 3       # cubic: Δ³ = 6·0.01, Δ⁴ = 0 where no padding enters
    zd, vd = reference_trajectory(s, np.full(6, Y2), 5, TS, (5, 4))
    assert zd.shape == (6, 9) and vd.shape == (5, 2)
    assert np.allclose(zd[:, 0], s)
    # i = 0: s_0..s_4 are all genuine samples
    assert np.isclose(zd[0, 1], (s[1] - s[0]) / TS)
    assert np.isclose(zd[0, 3], 0.06 / TS**3)
    assert np.isclose(zd[0, 4], 0.0, atol=1e-12)
    # i = 5 sees only padding (s_5 repeated): all differences vanish
    assert np.allclose(zd[5, 1:5], 0.0)
    assert np.allclose(zd[:, 5], Y2) and np.allclose(zd[:, 6:], 0.0)
    assert np.allclose(vd, np.column_stack([s, np.full(6, Y2)])[:5])


# ---- closed loop ---------------------------------------------------------------------------------

def test_all_solves_succeed_and_warm_up_is_an_equilibrium(fig5_run):
    assert all(d.status is SolveStatus.OK for d in fig5_run["dec"])
    # reference held at 1.0 from the nominal equilibrium: until the preview reaches t = 0 the
    # NMPC must not move the plant (afterwards it anticipates the RegD signal, as it should)
    pre = np.array([m.t_s + (len(p.y1_mw) - 1) * TS < 0.0
                    for m, p in zip(fig5_run["meas"], fig5_run["prev"])])
    assert pre.sum() > 80
    assert np.max(np.abs(fig5_run["y1"][pre] - 5.0)) < 1e-4
    assert np.max(np.abs(fig5_run["y2"][pre] - Y2)) < 1e-4


def test_tracking_fig5_weights(fig5_run, ff_run):
    """With the Figs. 4–5 cost, y1 and y2 together beat the feed-forward law, y1 beats holding u.

    The NMPC's position weights are 500 on y1 [p.u.] and 500 on y2 [MJ/s], so the yardstick is the
    realized Σ 500·(e1² + e2²); the feed-forward law tracks y1 but leaves y2 unregulated. On y1 alone
    the NMPC with this cost is *not* better than the feed-forward law (the unit weights on y1's 2nd–4th
    derivatives penalize exciting the plant's lightly damped 0.95-Hz swing mode, so it moves u gently);
    it must still remove most of the reference's deviation from nominal, which holding u would leave.
    """
    m = fig5_run["regd_mask"]

    def weighted(run):
        e1 = (run["y1"][m] - run["y1_ref"][m]) / 5.0
        e2 = run["y2"][m] - Y2
        return float(np.mean(500.0 * (e1**2 + e2**2)))

    nmpc_y1, ff_y1 = _y1_rms(fig5_run), _y1_rms(ff_run)
    hold_y1 = _rms(fig5_run["y1_ref"][m] - 5.0)
    print(f"\n[nmpc tracking] Fig. 5 weights: y1 RMS {nmpc_y1:.4f} MW (feed-forward {ff_y1:.4f}, "
          f"hold {hold_y1:.4f}); y2 dev RMS {_rms(fig5_run['y2'][m] - Y2):.4f} MJ/s "
          f"(feed-forward {_rms(ff_run['y2'][m] - Y2):.4f}); weighted {weighted(fig5_run):.4g} "
          f"(feed-forward {weighted(ff_run):.4g})")
    assert weighted(fig5_run) < weighted(ff_run)
    assert nmpc_y1 < 0.5 * hold_y1


def test_tracking_beats_feedforward_with_position_weights(ff_run):
    """Without the weights on y1's 2nd–4th derivatives the NMPC must beat the feed-forward law on y1.

    The feed-forward law's error is essentially the one-sample lag of the reference (it reacts to
    r_k only during [t_k, t_k+1]); the NMPC sees r_{k+1} in its preview and has the exact model, so
    half the feed-forward RMS is a conservative requirement.
    """
    run = closed_loop(from_settings({"Q_z": [500, 1, 0, 0, 0, 500, 1, 0, 0], "R": 1.0}, _ctx()))
    nmpc_y1, ff_y1 = _y1_rms(run), _y1_rms(ff_run)
    m = run["regd_mask"]
    ff_lag = _rms(ff_run["y1"][m][1:] - ff_run["y1_ref"][m][:-1])
    print(f"\n[nmpc tracking] position weights: y1 RMS {nmpc_y1:.4f} MW, feed-forward {ff_y1:.4f} MW "
          f"(feed-forward against the previous sample: {ff_lag:.4f} MW)")
    assert ff_lag < 0.5 * ff_y1          # the premise: the feed-forward error is mostly lag
    assert nmpc_y1 < 0.5 * ff_y1
    assert all(d.status is SolveStatus.OK for d in run["dec"])


def test_input_box_holds_exactly_and_is_active(band_run):
    u = band_run["u"]
    assert np.all(u >= 0.0) and np.all(u[:, 0] <= 0.53) and np.all(u[:, 1] <= 1.0)
    # the limit was actually reached (an interior-point solution sits within ~1e-8 of it)
    assert np.sum(u[:, 0] >= 0.53 - 1e-6) >= 3


def test_pressure_band_holds_on_the_plant(band_run, fig5_run):
    """The band is imposed on the prediction at the sampling instants, with an L1-penalized slack.

    At the sampling instants the plant differs from the prediction only by the integrator (RK4 at
    0.1 s against the plant's 0.01 s); the tolerance is that one-step prediction error, measured
    here from the plan, plus the slack the solver reported. Between the samples the band is not
    imposed; the pressure moves at most ≈ 0.13 kPa/s, so a 2-s step can leave the band only by a
    few hundredths of a kPa — 0.05 kPa is required.
    """
    lo, hi = 779.0, 781.0
    # the constraint matters: the unconstrained run leaves this band by more than 1 kPa
    assert fig5_run["p"].min() < lo - 1.0 or fig5_run["p"].max() > hi + 1.0
    ctrl = band_run["ctrl"]
    slack = max(d.info["slack_kpa"] for d in band_run["dec"])
    assert slack < 1e-6    # the band is feasible here, so the exact penalty leaves no slack
    # one-step prediction error of the pressure: plan's x_1 against the plant after the step
    pk = np.array(band_run["p"])
    err = []
    for k, d in enumerate(band_run["dec"]):
        x1 = np.asarray(ctrl.F(band_run["meas"][k].x, d.u)).ravel()
        err.append(abs(float(np.asarray(outputs_function()(x1, ctrl._p)[1])[2, 0]) - pk[k]))
    tol = max(err) + slack
    print(f"\n[nmpc band] plant pressure {pk.min():.4f}..{pk.max():.4f} kPa at samples, "
          f"{band_run['p_fine'].min():.4f}..{band_run['p_fine'].max():.4f} between; "
          f"one-step prediction error {max(err):.2e} kPa; slack {slack:.1e} kPa")
    assert max(err) < 1e-3
    assert pk.min() >= lo - tol and pk.max() <= hi + tol
    assert band_run["p_fine"].min() >= lo - 0.05 and band_run["p_fine"].max() <= hi + 0.05
    assert np.sum(np.isclose(pk, lo, atol=1e-3) | np.isclose(pk, hi, atol=1e-3)) >= 5  # active


def test_warm_start_reduces_iterations(fig5_run):
    """Re-solve some RegD steps of the run cold (fresh controller, no previous plan): the warm-started
    solves of the run must need fewer IPOPT iterations and give the same input."""
    cold = from_settings(FIG5, _ctx())
    ks = [k for k in range(len(fig5_run["dec"])) if fig5_run["t"][k] > 0][::9]
    warm_it, cold_it = [], []
    for k in ks:
        cold.reset(fig5_run["meas"][k])
        d = cold.decide(fig5_run["meas"][k], fig5_run["prev"][k])
        assert d.info["warm"] is False and fig5_run["dec"][k].info["warm"] is True
        cold_it.append(d.info["ipopt_iter"])
        warm_it.append(fig5_run["dec"][k].info["ipopt_iter"])
        assert np.allclose(d.u, fig5_run["dec"][k].u, atol=1e-6)
    print(f"\n[nmpc warm start] iterations warm {warm_it} against cold {cold_it}")
    assert np.mean(warm_it) < np.mean(cold_it)
    assert fig5_run["dec"][0].info["warm"] is False


def test_failed_solve_applies_the_shifted_plan(fig5_run):
    """A non-finite measurement makes IPOPT fail: the shifted previous plan's first input is applied."""
    ctrl = from_settings(FIG5, _ctx())
    ctrl.reset(fig5_run["meas"][0])
    for k in range(3):
        ctrl.decide(fig5_run["meas"][100 + k], fig5_run["prev"][100 + k])
    expected = ctrl._plan.w.reshape(-1, ctrl.block_w)[1, :2].copy()
    m = fig5_run["meas"][103]
    x = m.x.copy()
    x[12] = np.nan
    bad = measurement(m.k, m.t_s, x, m.y1_mw, m.y2_mjps, m.pressure_kpa)
    d = ctrl.decide(bad, fig5_run["prev"][103])
    assert d.status is SolveStatus.FALLBACK
    assert np.array_equal(d.u, expected)
    # the plan keeps shifting: a second failure applies the next stage of the same plan
    expected2 = ctrl._plan.w.reshape(-1, ctrl.block_w)[1, :2].copy()
    d2 = ctrl.decide(bad, fig5_run["prev"][104])
    assert d2.status is SolveStatus.FALLBACK and np.array_equal(d2.u, expected2)
    # and a good measurement recovers
    assert ctrl.decide(fig5_run["meas"][105], fig5_run["prev"][105]).status is SolveStatus.OK


def test_state_round_trip_resumes_the_same_decision(fig5_run):
    """get_state/set_state (the master's resumable runs) continue with the same warm start."""
    a = from_settings(FIG5, _ctx())
    a.reset(fig5_run["meas"][0])
    for k in range(120, 123):
        a.decide(fig5_run["meas"][k], fig5_run["prev"][k])
    b = from_settings(FIG5, _ctx())
    b.set_state(a.get_state())
    da = a.decide(fig5_run["meas"][123], fig5_run["prev"][123])
    db = b.decide(fig5_run["meas"][123], fig5_run["prev"][123])
    assert db.info["warm"] and np.array_equal(da.u, db.u)
    assert da.info["ipopt_iter"] == db.info["ipopt_iter"]


def test_fig4_scenario_builds_the_nmpc_with_the_fig5_settings():
    from pathlib import Path

    from districtfr.cosim.prepare import prepare
    from districtfr.cosim.scenario import load_scenario
    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "fig4_nmpc.toml")
    assert sc.controller.type == "nmpc"
    assert sc.constraints.pressure_band_kpa is None and tuple(sc.constraints.u_max) == (1.0, 1.0)
    fig5 = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "fig5.toml")
    for key in ("horizon", "Q_z", "R"):   # the same cost as the proposed controller's Fig. 5 run
        assert sc.controller.settings[key] == fig5.controller.settings[key]
    ctrl = prepare(sc, plant_kind="python").controller
    assert isinstance(ctrl, NMPC) and ctrl.band is None
    assert ctrl.settings.Q_z == FIG5_Q_DIAG and ctrl.settings.R == (1.0, 1.0)


def test_unstable_prediction_step_is_refused():
    with pytest.raises(ValueError, match="n_substeps=10"):
        from_settings({"n_substeps": 10}, _ctx())   # h = 0.2 s > 0.139 s: RK4 unstable at −20 1/s
    from_settings({"n_substeps": 15}, _ctx())       # the stability minimum (h = 2/15 s) is accepted


def test_compiled_nlp_gives_the_same_decisions(fig5_run, tmp_path, monkeypatch):
    """compile=true builds the NLP functions into a cached shared library; decisions are unchanged.

    A short horizon keeps the C small, and -O0 keeps the build short: this checks the mechanism
    (generation, build, cache, loading), not the speed-up.
    """
    import shutil as _sh

    import districtfr.controllers.nmpc as nmpc_mod
    if _sh.which("gcc") is None and _sh.which("cc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))  # the first place cache_dir looks
    monkeypatch.setattr(nmpc_mod, "COMPILE_FLAGS", ("-O0",))
    settings = dict(FIG5, horizon=1, n_substeps=15)
    comp = from_settings(dict(settings, compile=True), _ctx(band=(779.0, 781.0)))
    vm = from_settings(settings, _ctx(band=(779.0, 781.0)))
    for c in (comp, vm):
        c.reset(fig5_run["meas"][100])
    assert comp.compiled and not vm.compiled
    assert len(list((tmp_path / "districtfr" / "nmpc").glob("nmpc_nlp_*.so"))) == 1
    for k in range(100, 104):
        a = comp.decide(fig5_run["meas"][k], fig5_run["prev"][k])
        b = vm.decide(fig5_run["meas"][k], fig5_run["prev"][k])
        assert a.status is SolveStatus.OK and b.status is SolveStatus.OK
        assert np.allclose(a.u, b.u, atol=1e-9) and a.info["ipopt_iter"] == b.info["ipopt_iter"]
