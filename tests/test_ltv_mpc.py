"""Unit tests of the LTV-MPC: inner loop and discretization, sensitivities, the QP, the step.

Oracles are independent of the code under test: binomial expansions for the pole polynomials,
A⁻¹(F − I)B for the ZOH input matrix, the LQR gain for the unconstrained first move, central finite
differences of the nonlinear stage map, an adaptive high-accuracy integrator for the nominal,
a fresh problem and CVXPY's standard solve path (Clarabel) for the re-solve, independently
computed reference sensitivities at the nominal point.
"""
from __future__ import annotations

from math import comb

import casadi as ca
import cvxpy as cp
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings, ReplicationOptions, from_settings
from districtfr.controllers.ltv_mpc.controller import reference_trajectory
from districtfr.controllers.ltv_mpc.linearize import HorizonLinearizer
from districtfr.controllers.ltv_mpc.problem import MPCProblem, QPSettings, StageData
from districtfr.controllers.ltv_mpc.transform import (
    dare,
    inner_loop_symbols,
    outer_model,
    phi_jacobian_function,
    selection_matrix,
)
from districtfr.core.contract import Constraints, ControllerContext, SolveStatus
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PythonPlant
from tests import helpers
from tests.doubles import inject

TS = 2.0
P0 = TwoSiteParams()
PV = np.asarray(P0.vector())
Y2 = 1.6866666666666668


def measurement(x, k=0, t=0.0, params=P0):
    from districtfr.models.twosite.equations import outputs_function
    y = np.asarray(outputs_function()(x, params.vector())[1]).ravel()
    return helpers.measurement(k, t, x, y[0], y[1], y[2])


def preview(y1_mw, n=6, t=0.0):
    y1 = np.broadcast_to(np.asarray(y1_mw, float), (n,)).copy()
    return helpers.preview(t, TS, y1, np.full(n, Y2), (y1 - 5.0) / 2.0)


# --------------------------------------------------------------------------- inner loop, F, G, P
def test_inner_loop_gains_are_the_pole_polynomials():
    """(s+5)⁵ and (s+1)⁴ expanded by the binomial theorem (exact integers)."""
    om = outer_model(TS)
    ce = [comb(5, j) * 5.0 ** (5 - j) for j in range(5)]      # c_j of s^j
    ch = [comb(4, j) * 1.0 for j in range(4)]
    np.testing.assert_array_equal(om.gains, np.r_[ce, ch])
    # v is a set-point: unit DC gain from v to (ξ₁, ξ₆) and zero to the derivatives
    dc = -np.linalg.solve(om.A_z, om.B_z)
    E = np.zeros((9, 2))
    E[0, 0] = E[5, 1] = 1.0
    np.testing.assert_allclose(dc, E, atol=1e-12)


def test_zoh_and_dare():
    """G = A⁻¹(e^{ATs} − I)B (A_z is invertible), and P_z satisfies the Riccati equation."""
    om = outer_model(TS)
    np.testing.assert_allclose(om.F, scipy.linalg.expm(om.A_z * TS), rtol=1e-12, atol=1e-14)
    G_ref = np.linalg.solve(om.A_z, (om.F - np.eye(9)) @ om.B_z)
    np.testing.assert_allclose(om.G, G_ref, rtol=1e-9, atol=1e-12)
    Q, R = np.diag([10, 1, 1, 1, 1, 10, 1, 1, 1.0]), 0.01 * np.eye(2)
    P = dare(om.F, om.G, Q, R)
    F, G = om.F, om.G
    res = F.T @ P @ F - F.T @ P @ G @ np.linalg.solve(R + G.T @ P @ G, G.T @ P @ F) + Q - P
    # relative to ‖P‖: the DARE solver's backward error is a few eps·cond
    assert np.max(np.abs(res)) <= 1e-9 * np.max(np.abs(P))


def test_inner_law_makes_outputs_follow_the_linear_chain():
    """ż along the closed-loop field equals A_z z + B_z v (the point of the inner loop), exactly."""
    s = inner_loop_symbols()
    om = outer_model(TS)
    zdot = ca.Function("zdot", [s.x, s.v, s.p, s.c], [ca.jtimes(s.z, s.x, s.xdot_cl), s.z])
    rng = np.random.default_rng(1)
    x0 = equilibrium()[0]
    for _ in range(3):
        x = x0 + 0.05 * rng.standard_normal(13)
        v = np.array([1.0, Y2]) + 0.1 * rng.standard_normal(2)
        zd_, z = (np.asarray(a).ravel() for a in zdot(x, v, PV, om.gains))
        ref = om.A_z @ z + om.B_z @ v
        # terms up to c₀·ξ ≈ 3e3: round-off relative to that scale
        np.testing.assert_allclose(zd_, ref, rtol=1e-9, atol=1e-9 * 3125)


# --------------------------------------------------------------------------- sensitivities
def _phi_inverse(target, x_guess):
    """x with Φ(x) = target, by Newton's method from a nearby x (T = ∂Φ/∂x regular there)."""
    dphi = phi_jacobian_function()
    x = np.array(x_guess, float)
    for _ in range(30):
        z, w, T = dphi(x, PV)
        r = np.r_[np.asarray(z).ravel(), np.asarray(w).ravel()] - target
        if np.max(np.abs(r)) < 1e-13 * max(1.0, np.max(np.abs(target))):
            break
        x = x - np.linalg.solve(np.asarray(T), r)
    return x


def _transient_point():
    """A state in a transient: the nominal point after 6 s of a u1 step, and a non-constant plan."""
    plant = PythonPlant()
    x_eq, u_eq = equilibrium()
    for _ in range(3):
        plant.step(u_eq + np.array([0.08, -0.03]), TS)
    V = np.array([[1.05, 1.6], [1.08, 1.65], [1.1, 1.7], [1.1, 1.7], [1.12, 1.72]])
    return plant.x, V


def test_sensitivities_match_central_differences_of_the_stage_map():
    """F_z, F_w, G_w of each stage vs central differences of Ψ(z, w, v) = S·x(Ts) from x = Φ⁻¹(z, w).

    The sensitivities are exact derivatives of the same RK4 map, so the difference is the finite-
    difference error: O(h²)·|Ψ'''| + eps/h ≈ 1e-7 with h = 1e-4 (scaled by each coordinate's size);
    tolerance 1e-5 of each matrix's largest entry.
    """
    om = outer_model(TS)
    x0, V = _transient_point()
    lin = HorizonLinearizer(5, TS, PV, om.gains)
    L = lin(x0, V)
    assert L.finite
    S = selection_matrix()
    step = HorizonLinearizer(1, TS, PV, om.gains)   # the stage map for one stage

    def psi(zw, v, x_guess):
        x = _phi_inverse(zw, x_guess)
        return S @ step(x, v.reshape(1, 2)).X[1]

    for l in (0, 3):
        zw0 = np.r_[L.z[l], L.w[l]]
        scale = np.maximum(np.abs(zw0), 1e-2)
        J = np.zeros((4, 15))
        for i in range(13):
            h = 1e-4 * scale[i]
            e = np.zeros(13)
            e[i] = h
            J[:, i] = (psi(zw0 + e, L.V[l], L.X[l]) - psi(zw0 - e, L.V[l], L.X[l])) / (2 * h)
        for j in range(2):
            h = 1e-4
            e = np.zeros(2)
            e[j] = h
            J[:, 13 + j] = (psi(zw0, L.V[l] + e, L.X[l]) - psi(zw0, L.V[l] - e, L.X[l])) / (2 * h)
        ours = np.concatenate([L.Fz[l], L.Fw[l], L.Gw[l]], axis=1)
        err = np.max(np.abs(ours - J)) / np.max(np.abs(J))
        assert err < 1e-6, f"stage {l}: relative difference {err:.2e}"


def test_sensitivities_at_the_nominal_point_match_the_reference():
    """G_w's w₄ row at the nominal equilibrium with v = v_d: (0.320, −0.087) correct, (0.049, −0.556)
    with the authors' open-chain variational equation (reference values printed to 3 decimals → tol 1e-3)."""
    om = outer_model(TS)
    x0 = equilibrium()[0]
    V = np.tile([1.0, Y2], (5, 1))
    right = HorizonLinearizer(5, TS, PV, om.gains)(x0, V)
    theirs = HorizonLinearizer(5, TS, PV, om.gains, authors_open_chain=True)(x0, V)
    np.testing.assert_allclose(right.Gw[0][3], [0.320, -0.087], atol=1e-3)
    np.testing.assert_allclose(theirs.Gw[0][3], [0.049, -0.556], atol=1e-3)
    # the defect is in the z-sensitivities only: F_w is the same
    np.testing.assert_allclose(theirs.Fw[0], right.Fw[0], atol=1e-12)


def test_nominal_equals_an_accurate_integration_and_the_ltv_prediction_reproduces_it():
    """(a) The RK4 nominal vs an adaptive RK45 at rtol 1e-12 of the same closed-loop field: the expected
    error is ≈ 3e-5 per 2-s stage for RK4 at 0.05 s (the 0.95-Hz mode; measured 1.6e-5 after 5
    stages here, 16× less at half the step) → tolerance 1e-4 in x over 5 stages.
    (b) Along the accurate solution ξ(x(t)) is exactly the linear chain z_{l+1} = F z_l + G v_l
    (the inner loop's purpose; measured 1e-10) → 1e-8.
    (c) The predicted w of the LTV model driven by the nominal plan (z through F, G) equals the
    integrated w̄: it differs only through F_z times the RK4 error in ξ̄ (≤ 7e-4 in ξ₅, whose
    sensitivity is small) → tolerance 1e-4."""
    s = inner_loop_symbols()
    om = outer_model(TS)
    fcl = ca.Function("fcl", [s.x, s.v, s.p, s.c], [s.xdot_cl])
    dphi = phi_jacobian_function()
    x0, V = _transient_point()
    L = HorizonLinearizer(5, TS, PV, om.gains)(x0, V)
    x, z = x0.copy(), L.z[0].copy()
    for l in range(5):
        sol = solve_ivp(lambda t, y, v=V[l]: np.asarray(fcl(y, v, PV, om.gains)).ravel(), (0, TS), x,
                        method="RK45", rtol=1e-12, atol=1e-13)
        x = sol.y[:, -1]
        z = om.F @ z + om.G @ V[l]
        assert np.max(np.abs(x - L.X[l + 1])) < 1e-4, f"stage {l}"
        np.testing.assert_allclose(np.asarray(dphi(x, PV)[0]).ravel(), z, atol=1e-8)
    z, w = L.z[0].copy(), L.w[0].copy()
    for l in range(5):
        w = L.Fz[l] @ z + L.Fw[l] @ w + L.Gw[l] @ V[l] + L.w_tilde[l]
        z = om.F @ z + om.G @ V[l]
        np.testing.assert_allclose(w, L.w[l + 1], atol=1e-4)


# --------------------------------------------------------------------------- the QP
def _qp(Q_z=(10, 1, 1, 1, 1, 10, 1, 1, 1), R=(0.01, 0.01), band=False, halfplanes=(), **kw):
    om = outer_model(TS)
    c = LTVMPC(settings=LTVMPCSettings(pressure_band_kpa=None))
    Qz, Rv = np.asarray(Q_z, float), np.asarray(R, float)
    st = QPSettings(Q_z=Qz, R=Rv, P_z=dare(om.F, om.G, np.diag(Qz), np.diag(Rv)),
                    halfplanes=halfplanes, pressure_band=band, **kw)
    return MPCProblem(5, TS, om.F, om.G, c.units, st), om, st


def _random_data(rng, s1=1.05):
    zd, vd = reference_trajectory(np.full(6, s1), np.full(6, Y2), 5, TS, (5, 4))
    return StageData(z0=zd[0] + 0.05 * rng.standard_normal(9), w0=rng.standard_normal(4) * 0.1,
                     zd=zd, vd=vd, Fz=0.1 * rng.standard_normal((5, 4, 9)),
                     Fw=np.eye(4) + 0.1 * rng.standard_normal((5, 4, 4)),
                     Gw=0.1 * rng.standard_normal((5, 4, 2)), wt=0.01 * rng.standard_normal((5, 4)),
                     w4_band=(-5.0, 5.0))


def test_unconstrained_first_move_equals_lqr():
    """Without band and input limits w does not enter the cost, so with the DARE terminal weight the
    first move is the infinite-horizon LQR law v₀ = v_d − K(z₀ − z_d) for a steady reference.
    OSQP at eps 1e-7: tolerance 1e-6 in v (polished solutions measured at 4e-15)."""
    rng = np.random.default_rng(2)
    qp, om, st = _qp()
    K = np.linalg.solve(np.diag(st.R) + om.G.T @ st.P_z @ om.G, om.G.T @ st.P_z @ om.F)
    for _ in range(3):
        d = _random_data(rng)
        qp.set_data(d)
        r = qp.solve()
        assert r.ok
        np.testing.assert_allclose(r.v[0], d.vd[0] - K @ (d.z0 - d.zd[0]), atol=1e-6)


def test_controller_first_move_equals_lqr_near_the_nominal_point():
    """Through the whole controller: near the nominal point no half-plane binds and, without a band,
    w is irrelevant; the QP's first move must be the LQR move (v₁ in p.u., v₂ in MJ/s; 1e-6)."""
    c = LTVMPC(settings=LTVMPCSettings(pressure_band_kpa=None))
    rng = np.random.default_rng(3)
    x = equilibrium()[0] + 0.002 * rng.standard_normal(13)
    c.reset(measurement(x))
    pv = preview(5.2)
    d = c.decide(measurement(x), pv)
    assert d.status is SolveStatus.OK
    zd, vd = c.references(pv)
    z0 = np.asarray(phi_jacobian_function()(x, PV)[0]).ravel()
    K = np.linalg.solve(np.diag(c.R) + c.outer.G.T @ c.P_z @ c.outer.G, c.outer.G.T @ c.P_z @ c.outer.F)
    v = vd[0] - K @ (z0 - zd[0])
    np.testing.assert_allclose([d.info["v1_pu"], d.info["v2_mjps"]], v, atol=1e-6)
    # applied input: the inner law at the sampled state with v[k|k], saturated
    np.testing.assert_allclose(d.u, np.clip(c.inner_law(x, v), 0, 1), atol=1e-5)


def test_resolve_with_new_parameters_equals_a_fresh_problem_and_cvxpy_standard_path():
    """Solve, then re-solve with new values; compare to a problem built from scratch with them and to
    CVXPY's own solve (Clarabel, interior point, an independent solver): plans agree to 1e-5
    (both solvers at ≤ 1e-7 tolerances; the QP is well conditioned in v; measured 1e-15 against the
    fresh problem, 5e-11 against Clarabel)."""
    rng = np.random.default_rng(4)
    from districtfr.models.twosite.equilibrium import input_limit_halfplanes
    hps = input_limit_halfplanes((0, 0), (0.6, 1.0))
    qp, _, _ = _qp(band=True, halfplanes=hps)
    qp.set_data(_random_data(rng, 1.2))
    assert qp.solve().ok
    d2 = _random_data(rng, 1.3)
    qp.set_data(d2)
    r2 = qp.solve()
    fresh, _, _ = _qp(band=True, halfplanes=hps)
    fresh.set_data(d2)
    r3 = fresh.solve()
    assert r2.ok and r3.ok
    np.testing.assert_allclose(r2.v, r3.v, atol=1e-5)
    fresh.problem.solve(solver=cp.CLARABEL)
    np.testing.assert_allclose(r2.v, fresh.vars.v.value, atol=1e-5)
    assert qp.problem.is_dpp()


def test_soft_band_equals_hard_band_when_feasible():
    """The L1 penalty ρ = 10·max Q_z per kPa is exact: where the hard QP is feasible its plan and the
    soft one coincide (slack 0). Tolerance 1e-5 (solver accuracy)."""
    rng = np.random.default_rng(5)
    soft, _, _ = _qp(band=True, penalty_per_kpa=100.0)
    hard, _, _ = _qp(band=True, soft_band=False)
    d = _random_data(rng, 1.3)
    # a band that binds (the free prediction crosses it) but stays reachable
    soft.set_data(d)
    free = soft.solve().w[1:, 3]
    d.w4_band = (float(np.min(free) - 1.0), float(np.max(free) - 0.3 * np.ptp(free) - 1e-3))
    for qp in (soft, hard):
        qp.set_data(d)
    rs, rh = soft.solve(), hard.solve()
    assert rs.ok and rh.ok
    assert np.max(rs.slack_kpa) < 1e-6
    assert np.max(rh.w[1:, 3]) > d.w4_band[1] - 1e-6      # the band really binds
    np.testing.assert_allclose(rs.v, rh.v, atol=1e-5)


def test_halfplanes_use_the_heat_flow_unit():
    """With Q_r = 2 MJ/s the QP's y2 is in units of 2 MJ/s: the row coefficient of ξ₆ doubles."""
    c1 = LTVMPC()
    c2 = LTVMPC(TwoSiteParams(Q_r=2e6))
    assert c2.units.q_unit_mjps == 2.0
    np.testing.assert_allclose(c2.qp.hp_rows[:, 1], 2.0 * c1.qp.hp_rows[:, 1], rtol=1e-12)
    np.testing.assert_allclose(c2.qp.hp_rows[:, 0], c1.qp.hp_rows[:, 0], rtol=1e-12)


def test_authors_options_change_the_formulation():
    """Upper limits only: 2 half-planes instead of 4; hard band: no slack; sign: the input term
    becomes ‖v + v_d‖²."""
    a = LTVMPC(settings=LTVMPCSettings(authors_all=True))
    assert len(a.halfplanes) == 2 and all("<=" in h.label for h in a.halfplanes)
    assert a.qp.vars.slack is None
    assert len(LTVMPC().halfplanes) == 4


# --------------------------------------------------------------------------- the step
def _closed_loop(c, x0, n, y1_mw=5.0, plant_params=P0):
    plant = PythonPlant(plant_params, x0=x0)
    c.reset(measurement(plant.x, params=plant_params))
    out = []
    for k in range(n):
        m = measurement(plant.x, k, 2.0 * k, plant_params)
        d = c.decide(m, preview(y1_mw))
        out.append((m, d))
        plant.step(d.u, TS)
    return plant, out


def _no_failed_solve(out):
    # a restarted nominal is a valid decision; a failed or stale solve is not
    return all(d.reason not in ("solver_failed", "stale") for _, d in out)


def test_start_outside_the_band_recovers_with_slacks_reported():
    """3 kPa below the band (expected: the hard QP is then infeasible for 3 steps, the soft one recovers
    in 4): the run continues, slacks are reported, the pressure returns into the band (measured:
    inside after 5 steps; 15 allowed)."""
    x0 = equilibrium(mean_pressure_kpa=727.0)[0]
    c = LTVMPC()
    plant, out = _closed_loop(c, x0, 15)
    assert _no_failed_solve(out)
    assert out[0][1].info["slack_kpa"] > 0.5
    assert out[-1][0].pressure_kpa >= 730.0
    # the hard (authors') QP cannot: it fails and falls back, and says so
    h = LTVMPC(settings=LTVMPCSettings(authors_hard_constraints=True))
    _, outh = _closed_loop(h, x0, 3)
    assert outh[0][1].status is SolveStatus.FALLBACK
    assert outh[0][1].info["fallbacks"] == 1


def test_too_narrow_band_runs_with_slacks():
    """A 0.5-kPa band that model error makes impossible to hold: the plant's site-2 heat demand is
    0.3 MJ/s above the prediction model's, so the mean pressure drifts ≈ 0.08 kPa per step against
    the prediction. The run must go on without failed solves; every decision reports its slack; the
    prediction keeps the band up to that slack (1e-6: solver accuracy) while the plant leaves it
    (measured 0.13 kPa below) — plant violations and QP slacks are different numbers."""
    lo, hi = 779.75, 780.25
    c = LTVMPC(settings=LTVMPCSettings(pressure_band_kpa=(lo, hi)))
    plant_params = P0.replace(Q_L2=5.3)
    _, out = _closed_loop(c, equilibrium()[0], 40, y1_mw=5.0, plant_params=plant_params)
    assert _no_failed_solve(out)
    for _, d in out:
        assert np.isfinite(d.info["slack_kpa"]) and d.info["slack_kpa"] >= 0.0
        assert d.info["pred_pressure_min_kpa"] >= lo - d.info["slack_kpa"] - 1e-6
    assert min(m.pressure_kpa for m, _ in out) < lo - 0.02


def test_forced_solver_failure_and_stale_solution_take_the_fallback():
    """A solver stopped after one iteration, and a solve on the previous step's data (OSQP's
    stale-data failure, reproduced by skipping the update), must each apply the shifted previous plan
    and be recorded in the decision. (On the direct path; the condensed path's failure is repeated
    on the direct path first, tests/test_condensed.py.)"""
    c = LTVMPC(settings=LTVMPCSettings(qp_path="direct"))
    x = equilibrium()[0]
    c.reset(measurement(x))
    d0 = c.decide(measurement(x), preview(5.0))
    plan0 = c._plan.copy()
    inject(c.qp, "solver_failure")
    d1 = c.decide(measurement(x, 1, 2.0), preview(6.0))
    assert d1.status is SolveStatus.FALLBACK and d1.reason == "solver_failed"
    np.testing.assert_allclose(c._plan, np.vstack([plan0[1:], plan0[-1:]]))
    assert d1.info["fallbacks"] == 1
    d2 = c.decide(measurement(x, 2, 4.0), preview(6.0))        # recovers
    assert d2.status is SolveStatus.OK
    plan2 = c._plan.copy()
    inject(c.qp, "stale")
    d3 = c.decide(measurement(x, 3, 6.0), preview(4.0))        # new data, solver kept the old
    assert d3.status is SolveStatus.FALLBACK and d3.reason == "stale"
    assert d3.info["qp_residual"] > 1.0
    np.testing.assert_allclose(c._plan, np.vstack([plan2[1:], plan2[-1:]]))
    assert d0.status is SolveStatus.OK


def test_divergent_nominal_restarts_from_the_measured_state():
    """An absurd previous plan makes the nominal diverge: restarted from x_k with v_d and counted."""
    c = LTVMPC()
    x = equilibrium()[0]
    c.reset(measurement(x))
    c.decide(measurement(x), preview(5.0))
    c._plan = np.full((5, 2), 1e6)
    d = c.decide(measurement(x, 1, 2.0), preview(5.0))
    assert d.info["nominal_restart"] and d.info["nominal_restarts"] == 1
    assert d.status is SolveStatus.FALLBACK and d.reason == "nominal_restart"
    assert np.all((d.u >= 0) & (d.u <= 1))
    assert d.info["min_abs_det_A"] > 1e5


def test_decision_info_has_the_diagnostics():
    c = LTVMPC()
    x = equilibrium()[0]
    c.reset(measurement(x))
    d = c.decide(measurement(x), preview(5.5))
    for key in ("t_lin_s", "t_qp_update_s", "t_solve_s", "t_overhead_s", "slack_kpa", "min_abs_det_A",
                "nominal_restarts", "qp_status", "pred_pressure_kpa"):
        assert key in d.info
    assert d.info["qp_status"] == "solved"
    # warm start: the decision at the nominal point predicts the nominal pressure, 780 kPa
    assert abs(d.info["pred_pressure_kpa"] - 780.0) < 1.0


# --------------------------------------------------------------------------- factory
def test_from_settings_validates_and_builds():
    ctx = ControllerContext(params=P0, constraints=Constraints((730.0, 830.0), u_max=(0.6, 1.0)))
    c = from_settings({"Q_z": [100, 1, 1, 1, 1, 10, 100, 100, 100], "R": 0.01,
                       "authors_input_weight_sign": True}, ctx)
    assert c.replication.input_weight_sign and not c.replication.hard_constraints
    assert c.u_max[0] == 0.6 and c.band_kpa == (730.0, 830.0)
    assert c.penalty_per_kpa == 1000.0
    with pytest.raises(ValueError) as e:
        from_settings({"Qz": [1], "horizon": 0, "R": "x", "authors_hard_constraints": 1}, ctx)
    msg = str(e.value)
    for word in ("Qz", "horizon", "R: must", "authors_hard_constraints"):
        assert word in msg
    c2 = from_settings({"pressure_band_kpa": False, "y2_min_mjps": 1.2, "authors_all": True}, ctx)
    assert c2.band_kpa is None and c2.replication == ReplicationOptions.all()
    assert len(c2.qp.extra_constraints) == 1


def test_extension_hook_min_heat_flow_binds():
    """The worked extension y2 ≥ floor holds on the whole prediction (tolerance: solver accuracy)."""
    from districtfr.controllers.ltv_mpc import min_heat_flow
    floor = 1.75        # above the set-point 1.6867, so that it must bind
    c = LTVMPC(extra_constraints=[min_heat_flow(floor)])
    x = equilibrium()[0]
    c.reset(measurement(x))
    d = c.decide(measurement(x), preview(5.5))
    assert d.status is SolveStatus.OK
    assert np.min(c.qp.vars.y2_mjps.value) >= floor - 1e-6
    free = LTVMPC()
    free.reset(measurement(x))
    free.decide(measurement(x), preview(5.5))
    assert np.min(free.qp.vars.y2_mjps.value) < floor - 0.01
