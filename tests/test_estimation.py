"""The estimator core: EKF against the DARE oracle, observability check, convergence on the plant."""
import casadi as ca
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from districtfr.controllers.estimation import ExtendedKalmanFilter, ObservabilityError, PerfectEstimator, TwoSiteEKF
from districtfr.controllers.estimation.twosite import DEFAULT_SENSORS
from districtfr.models.twosite.equations import STATE_NAMES
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams, numeric_names
from districtfr.models.twosite.plant import PythonPlant
from districtfr.models.twosite.sensors import SIGNAL_NAMES, measured_signals_function


class _M:
    def __init__(self, signals, x=None):
        self.signals, self.x = signals, x


def test_ekf_on_a_linear_plant_is_the_steady_state_kalman_filter_of_the_dare():
    rng = np.random.default_rng(3)
    n, m, nu = 4, 2, 1
    A = np.array([[0.9, 0.2, 0.0, 0.0], [0.0, 0.8, 0.1, 0.0], [0.0, 0.0, 0.7, 0.3], [0.1, 0.0, 0.0, 0.95]])
    B = rng.normal(size=(n, nu))
    C = rng.normal(size=(m, n))
    Q = np.diag([0.01, 0.02, 0.015, 0.03])
    R = np.diag([0.1, 0.2])
    x, u, th = ca.SX.sym("x", n), ca.SX.sym("u", nu), ca.SX.sym("th", 1)
    f = ca.Function("lin_f", [x, u, th], [ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)])
    h = ca.Function("lin_h", [x, th], [ca.mtimes(ca.DM(C), x)])
    kf = ExtendedKalmanFilter(f, 1, h, [0.0], Q, R, np.zeros(n), np.eye(n), compiled=False)
    P_pred = solve_discrete_are(A.T, C.T, Q, R)              # a-priori steady-state covariance
    K = P_pred @ C.T @ np.linalg.inv(C @ P_pred @ C.T + R)
    xt = rng.normal(size=n)
    x_ss = uk_prev = None
    for k in range(400):
        uk = rng.normal(size=nu)
        y = C @ xt + rng.multivariate_normal(np.zeros(m), R)
        kf.step(uk_prev if k else uk, y)
        if k == 300:                          # from here the steady-state filter runs beside it
            x_ss = kf.x.copy()
        elif k > 300:
            xp = A @ x_ss + B @ uk_prev
            x_ss = xp + K @ (y - C @ xp)
            assert np.allclose(kf.x, x_ss, atol=1e-10)
        uk_prev = uk
        xt = A @ xt + B @ uk + rng.multivariate_normal(np.zeros(n), Q)
    P_post = (np.eye(n) - K @ C) @ P_pred
    assert np.allclose(kf.P, P_post, atol=1e-10)


def test_observability_check_names_what_cannot_be_estimated():
    no_pressure = tuple(s for s in DEFAULT_SENSORS if s not in ("p1_kpa", "p2_kpa"))
    with pytest.raises(ObservabilityError) as e:
        TwoSiteEKF(sensors=no_pressure, compiled=False)
    msg = str(e.value)
    assert "cannot be estimated: Q_L1, Q_L2, lam" in msg and "p1, p2" in msg
    with pytest.raises(ObservabilityError, match="cannot be estimated: Q_L2, k_h2;?"):
        TwoSiteEKF(disturbances=("Q_L2", "k_h2"), compiled=False)
    with pytest.raises(ValueError, match="listed twice among disturbances and gains: k_h2"):
        TwoSiteEKF(disturbances=("Q_L2", "k_h2"), gains=("k_h2",), compiled=False)
    total_only = ("y1_mw",) + tuple(s for s in DEFAULT_SENSORS if s not in ("pe1_mw", "pe2_mw"))
    with pytest.raises(ObservabilityError, match="cannot be estimated: k_e1, k_e2"):
        TwoSiteEKF(sensors=total_only, compiled=False)
    no_flow = tuple(s for s in DEFAULT_SENSORS if s != "steam_velocity_mps")
    with pytest.raises(ObservabilityError, match="lam"):
        TwoSiteEKF(sensors=no_flow, compiled=False)
    # the default instrument set estimates the default disturbances, and a k_h per site instead of Q_L
    ekf = TwoSiteEKF(compiled=False)
    assert ekf.detectability.ok and ekf.identifiability.ok
    alt = TwoSiteEKF(disturbances=("k_h1", "Q_L2", "k_e1", "k_e2", "lam"), compiled=False)
    assert alt.detectability.ok and alt.gains == ("e1", "e2")
    # a boiler gain beside its site's heat demand: aliased at rest, told apart while regulating
    both = TwoSiteEKF(gains=("k_h1", "k_h2", "e1", "e2"), compiled=False)
    assert both.detectability.ok and both.identifiability.ok


def test_gains_need_the_plant_to_move(monkeypatch):
    """At rest a storage coefficient multiplies dp/dt = 0 and a boiler gain aliases with its site's
    heat demand (∂f/∂k_h ∝ ∂f/∂Q_L): with no excitation the information test must name exactly
    these, and with the regulation-like swing it must pass."""
    import districtfr.controllers.estimation.twosite as ts
    gains = ("k_h1", "k_h2", "e1", "e2")
    monkeypatch.setattr(ts, "EXCITATION_PU", 0.0)
    with pytest.raises(ObservabilityError, match="regulates") as e:
        TwoSiteEKF(gains=gains, compiled=False)
    assert str(e.value).split("p.u.): ")[1].startswith("Q_L1, Q_L2, k_h1, k_h2, e1, e2.")
    with pytest.raises(ObservabilityError, match=r"p\.u\.\): e1, e2\."):
        TwoSiteEKF(compiled=False)
    monkeypatch.setattr(ts, "EXCITATION_PU", 0.05)
    ident = TwoSiteEKF(gains=gains, compiled=False).identifiability
    assert ident.ok and ident.least_learned > 0.1
    assert all(ident.ratio[f"d_{g}"] < 0.7 for g in gains)


def test_noise_free_estimate_converges_to_the_true_state_and_disturbances():
    truth = TwoSiteParams(Q_L2=5.5, k_e1=1.65, lam=0.018)
    plant = PythonPlant(truth)
    plant.reset(None, 0.0)
    est = TwoSiteEKF(gains=())       # the offsets alone: at rest they are the exact parameter errors
    est.reset()
    sens = measured_signals_function()
    u0 = equilibrium(y1_pu=1.05, P=truth)[1]
    u_prev = u0
    for k in range(150):
        x_true = plant.x
        e = est.update(_M(dict(zip(SIGNAL_NAMES, np.asarray(sens(x_true, truth.vector())).ravel()))), u_prev)
        u_prev = u0 if k < 60 else u0 * 1.02        # a step mid-way: the estimate follows the transient
        plant.step(u_prev, 2.0)
    assert np.max(np.abs(e.x - x_true)) < 1e-6, dict(zip(STATE_NAMES, e.x - x_true))
    assert e.d["Q_L2"] == pytest.approx(0.5, abs=1e-5)
    assert e.d["k_e1"] == pytest.approx(0.15, abs=1e-6)
    assert e.d["lam"] == pytest.approx(0.002, abs=1e-6)
    assert abs(e.d["Q_L1"]) < 1e-5 and abs(e.d["k_e2"]) < 1e-6
    assert 0 < e.sigma_pressure_kpa < 0.2
    assert len(e.info) == len(est.info_keys) and set(e.info) == set(est.info_keys)


def test_storage_gains_converge_to_the_true_plant_while_it_regulates():
    """Storage +20 % at site 1 and −20 % at site 2, heat demand +10 % at site 2; both valve commands
    swing as in regulation (the gains are held for the first 2 min). The default gains are the two
    storage coefficients: after 20 min each is within 3 % of its true error, the heat-demand offset
    within 1 %, and the state tracked; at rest (no swing) the storage would not move."""
    P0 = TwoSiteParams()
    truth = TwoSiteParams(Q_L2=5.5, e1=1.2 * P0.e1, e2=0.8 * P0.e2)
    sens = measured_signals_function()
    for swing in (0.05, 0.0):
        plant = PythonPlant(truth)
        plant.reset(None, 0.0)

        def reading(plant=plant):
            return _M(dict(zip(SIGNAL_NAMES, np.asarray(sens(plant.x, truth.vector())).ravel())))

        est = TwoSiteEKF()
        assert est.gains == ("e1", "e2")
        est.reset(reading())
        u0 = equilibrium(P=truth)[1]
        u_prev = u0
        for k in range(600):
            m, x_true = reading(), plant.x
            e = est.update(m, u_prev)
            u_prev = u0 + swing * np.sin(2 * np.pi * 2.0 * k / np.array([30.0, 46.0]))
            plant.step(u_prev, 2.0)
        if swing:
            assert e.d["e1"] == pytest.approx(0.2 * P0.e1, rel=0.03)
            assert e.d["e2"] == pytest.approx(-0.2 * P0.e2, rel=0.03)
            assert e.d["Q_L2"] == pytest.approx(0.5, rel=0.01)
            assert np.max(np.abs(e.x - x_true)) < 1e-3
            assert e.params_vector[numeric_names().index("e1")] == pytest.approx(truth.e1, rel=0.01)
        else:
            assert abs(e.d["e1"]) < 1e-3 * P0.e1 and abs(e.d["e2"]) < 1e-3 * P0.e2
            assert e.d["Q_L2"] == pytest.approx(0.5, rel=0.01)


def test_perfect_estimator_reads_the_internal_state_and_says_what_it_needs():
    x = equilibrium()[0]
    assert np.array_equal(PerfectEstimator().update(_M({}, x)).x, x)
    with pytest.raises(ValueError, match="exposes only measured signals"):
        PerfectEstimator().update(_M({}, None))


def test_prior_from_the_readings_is_the_state_at_an_equilibrium():
    P = TwoSiteParams(Q_L2=5.4)
    x, _ = equilibrium(y1_pu=1.1, mean_pressure_kpa=800.0, P=P)
    y = dict(zip(SIGNAL_NAMES, np.asarray(measured_signals_function()(x, P.vector())).ravel()))
    est = TwoSiteEKF(P, compiled=False, check=False)
    assert np.max(np.abs(est.state_from_readings(y) - x)) < 1e-9
    # a missing reading falls back to the nominal equilibrium's value for that state
    y.pop("p2_kpa")
    assert est.state_from_readings(y)[11] == pytest.approx(equilibrium(P=P)[0][11])


def test_one_call_step_equals_the_numpy_predict_and_correct_and_an_outage_drops_its_rows():
    """The generated one-call step (compiled C) against the filter's numpy path (predict, then
    correct: covariance algebra in numpy) on the nonlinear plant with noisy readings; a reading
    with a NaN entry takes the numpy path, which skips that row (its innovation stays NaN)."""
    rng = np.random.default_rng(5)
    truth = TwoSiteParams(Q_L2=5.5, k_e1=1.65)
    plant = PythonPlant(truth)
    fast, ref = TwoSiteEKF(), TwoSiteEKF()
    fast.reset()
    ref.reset()
    sens = measured_signals_function()
    u = equilibrium(P=truth)[1]
    for k in range(25):
        sig = dict(zip(SIGNAL_NAMES, np.asarray(sens(plant.x, truth.vector())).ravel()))
        y = fast.readings(sig) + rng.normal(size=len(fast.sensors)) * fast.noise_std
        a = fast.kf.step(u, y)
        if k:
            ref.kf.predict(u)
        b = ref.kf.correct(y)
        np.testing.assert_allclose(a.x, b.x, rtol=1e-11, atol=1e-9)   # storage offsets are O(100)
        np.testing.assert_allclose(fast.kf.P, ref.kf.P, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(a.innovation, b.innovation, rtol=0, atol=1e-9)
        u = np.clip(u + rng.normal(0, 0.02, 2), 0, 1)
        plant.step(u, 2.0)
    y[fast.sensors.index("p2_kpa")] = np.nan
    out = fast.kf.step(u, y)
    assert np.isnan(out.innovation[fast.sensors.index("p2_kpa")]) and np.all(np.isfinite(out.x))


def test_steady_targets_function_equals_the_numpy_equilibrium_line_and_half_planes():
    from districtfr.models.twosite.equilibrium import (
        equilibrium_heat_flow_mjps,
        input_limit_halfplanes,
        steady_targets_function,
    )
    f = steady_targets_function((0.05, 0.1), (0.95, 1.0), 1.1)
    for P in (TwoSiteParams(), TwoSiteParams(Q_L2=5.5, k_e1=1.35, k_h2=5.4, lam=0.02, d=0.16)):
        y2, ab, c = (np.asarray(v) for v in f(P.vector()))
        hp = input_limit_halfplanes((0.05, 0.1), (0.95, 1.0), P)
        assert y2.item() == pytest.approx(equilibrium_heat_flow_mjps(1.1, P), rel=1e-13)
        np.testing.assert_allclose(ab, [[h.a, h.b] for h in hp], rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(c.ravel(), [h.c for h in hp], rtol=1e-13, atol=1e-15)
