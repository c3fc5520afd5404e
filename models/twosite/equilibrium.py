"""Equilibria and quasi-steady flows of the two-site plant.

Quasi-steady flows (used for the equilibrium line and the controller's input-limit half-planes):
with the gas-turbine lags settled, P_g,i = P_gg,i = α_i + (1 − α_i)u_i, so

* y1 = Σ P_m,i = k_e1·u1 + k_e2·u2 (lossless network: at ω = 0 the line terms cancel),
* y2 = k_Q·U with U from d(p̃1 − p̃2)/dt = 0:
  k_Q·U·(1/t_h1 + 1/t_h2) = (Q1 − Q_L1)/t_h1 − (Q2 − Q_L2)/t_h2.

Both are affine in u: (y1, y2) = M·u + c (:func:`steady_output_map`). The mean pressure is constant
only on the heat balance Q1 + Q2 = Q_L1 + Q_L2 (:func:`equilibrium_line`); there the whole state is an
equilibrium whose mean pressure is free (:func:`equilibrium`).
Units here: y1 in p.u. of P_base, y2 in MJ/s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import fsolve

from .equations import NX, rhs_function
from .params import TwoSiteParams, derived


@dataclass(frozen=True)
class HalfPlane:
    """a·y1 + b·y2 ≤ c (y1 in p.u., y2 in MJ/s), with the input limit it comes from.

    ``upper_limit`` is True for a limit u_i ≤ u_max,i (False for a lower limit or another line)."""

    a: float
    b: float
    c: float
    label: str
    upper_limit: bool = False

    def scaled_to_mw(self, base_mw: float) -> "HalfPlane":
        """The same half-plane with y1 in MW."""
        return HalfPlane(self.a / base_mw, self.b, self.c, self.label, self.upper_limit)


def _heat_gains(P: TwoSiteParams):
    """Q_i = q0_i + q1_i·u_i in MJ/s (heat to the boilers at steady fuel flow)."""
    D = derived(P)
    q = D.q_unit_mjps
    out = []
    for i in (1, 2):
        a, b, kh = getattr(P, f"alpha{i}"), getattr(P, f"beta{i}"), getattr(D, f"q_h{i}")
        out.append((q * kh * (a + b) / (1 + b), q * kh * (1 - a) / (1 + b)))
    return out


def _steady_map_entries(P):
    """(M, c) of :func:`steady_output_map` as nested lists of plain arithmetic, so that the same
    formulas serve numbers and CasADi symbols (:func:`steady_targets_function`)."""
    D = derived(P)
    (q01, q11), (q02, q12) = _heat_gains(P)
    w1, w2 = 1.0 / D.t_h1, 1.0 / D.t_h2
    s = w1 + w2
    return ([[P.k_e1, P.k_e2], [w1 * q11 / s, -w2 * q12 / s]],
            [0.0, (w1 * (q01 - P.Q_L1) - w2 * (q02 - P.Q_L2)) / s])


def steady_output_map(P: TwoSiteParams = TwoSiteParams()) -> tuple[np.ndarray, np.ndarray]:
    """(M, c) with (y1 [p.u.], y2 [MJ/s]) = M @ u + c for quasi-steady flows."""
    M, c = _steady_map_entries(P)
    return np.array(M), np.array(c)


def equilibrium_heat_flow_mjps(y1_pu: float = 1.0, P: TwoSiteParams = TwoSiteParams()) -> float:
    """y2 [MJ/s] on the equilibrium line at power y1 [p.u.]: 1.686667 MJ/s at the nominal 5 MW."""
    line = equilibrium_line(P)
    return float(line.c - line.a * y1_pu)


def steady_inputs(y1_pu: float, y2_mjps: float, P: TwoSiteParams = TwoSiteParams()) -> np.ndarray:
    """Inputs u whose quasi-steady flows are (y1, y2): the inverse of :func:`steady_output_map`."""
    M, c = steady_output_map(P)
    return np.linalg.solve(M, np.array([y1_pu, y2_mjps]) - c)


def equilibrium_line(P: TwoSiteParams = TwoSiteParams()) -> HalfPlane:
    """The line a·y1 + b·y2 = c on which equilibria exist (heat balance), normalized to b = 1."""
    (q01, q11), (q02, q12) = _heat_gains(P)
    # heat balance in u: q11 u1 + q12 u2 = Q_L1 + Q_L2 − q01 − q02; map to y through M⁻¹.
    M, c = steady_output_map(P)
    row = np.array([q11, q12]) @ np.linalg.inv(M)
    rhs = P.Q_L1 + P.Q_L2 - q01 - q02 + row @ c
    return HalfPlane(row[0] / row[1], 1.0, rhs / row[1], "equilibrium line")


def input_limit_halfplanes(u_min=(0.0, 0.0), u_max=(1.0, 1.0),
                           P: TwoSiteParams = TwoSiteParams()) -> list[HalfPlane]:
    """Each input limit u_i ≤ u_max,i and u_i ≥ u_min,i as a half-plane a·y1 + b·y2 ≤ c.

    Exact for quasi-steady flows (paper Sec. IV-D): u = M⁻¹((y1, y2) − c) is affine in y.
    Rows are scaled so that |b| = 1 where b ≠ 0 (otherwise |a| = 1).
    """
    M, c = steady_output_map(P)
    Minv = np.linalg.inv(M)
    out = []
    for i in range(2):
        for sense, lim in ((1.0, u_max[i]), (-1.0, u_min[i])):
            row = sense * Minv[i]
            rhs = sense * lim + row @ c
            scale = abs(row[1]) if abs(row[1]) > 1e-12 else abs(row[0])
            op = "<=" if sense > 0 else ">="
            out.append(HalfPlane(row[0] / scale, row[1] / scale, rhs / scale, f"u{i + 1} {op} {lim:g}",
                                 upper_limit=sense > 0))
    return out


def steady_targets_function(u_min=(0.0, 0.0), u_max=(1.0, 1.0), y1_pu: float = 1.0):
    """CasADi ``twosite_steady_targets(p[n_p]) -> (y2 [MJ/s], ab (4, 2), c (4,))``: what
    :func:`equilibrium_heat_flow_mjps` (y2 on the equilibrium line at ``y1_pu``) and
    :func:`input_limit_halfplanes` (rows a·y1 + b·y2 ≤ c, same order and scaling) compute, as one
    function of the parameter vector (``TwoSiteParams.vector()`` order) — for a controller that
    re-evaluates them at an estimated model every step. Same formulas, written on symbols (the
    2×2 inverse by its adjugate); a singular map gives inf/NaN, not an exception."""
    from types import SimpleNamespace

    import casadi as ca

    from .params import numeric_names

    p = ca.SX.sym("p", len(numeric_names()))
    P = SimpleNamespace(**{n: p[i] for i, n in enumerate(numeric_names())})
    (q01, q11), (q02, q12) = _heat_gains(P)
    M, c = _steady_map_entries(P)
    det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
    Minv = [[M[1][1] / det, -M[0][1] / det], [-M[1][0] / det, M[0][0] / det]]
    row = [q11 * Minv[0][0] + q12 * Minv[1][0], q11 * Minv[0][1] + q12 * Minv[1][1]]
    rhs = P.Q_L1 + P.Q_L2 - q01 - q02 + (row[0] * c[0] + row[1] * c[1])
    y2 = rhs / row[1] - (row[0] / row[1]) * y1_pu
    ab, cc = [], []
    for i in range(2):
        for sense, lim in ((1.0, float(u_max[i])), (-1.0, float(u_min[i]))):
            r = [sense * Minv[i][0], sense * Minv[i][1]]
            rh = sense * lim + (r[0] * c[0] + r[1] * c[1])
            scale = ca.if_else(ca.fabs(r[1]) > 1e-12, ca.fabs(r[1]), ca.fabs(r[0]))
            ab.append(ca.horzcat(r[0] / scale, r[1] / scale))
            cc.append(rh / scale)
    return ca.Function("twosite_steady_targets", [p], [y2, ca.densify(ca.vertcat(*ab)), ca.vertcat(*cc)],
                       ["p"], ["y2_mjps", "ab", "c"])


def _solve_angles(Pm1: float, Pm2: float, P: TwoSiteParams, guess=(0.6, 0.4)) -> np.ndarray:
    """Rotor angles (δ1, δ2) [rad] of the synchronous equilibrium for mechanical powers P_m,i."""
    a10, a20, a12 = P.E1 * P.E0 * P.B10, P.E2 * P.E0 * P.B20, P.E1 * P.E2 * P.B12

    def res(d):
        return [Pm1 - a10 * np.sin(d[0]) - a12 * np.sin(d[0] - d[1]),
                Pm2 - a20 * np.sin(d[1]) + a12 * np.sin(d[0] - d[1])]

    def jac(d):
        c12 = a12 * np.cos(d[0] - d[1])
        return [[-a10 * np.cos(d[0]) - c12, c12], [c12, -a20 * np.cos(d[1]) - c12]]

    sol, info, ier, msg = fsolve(res, guess, fprime=jac, full_output=True, xtol=1e-13)
    # judge by the residual: fsolve reports "no further improvement" once it is at round-off
    if max(abs(np.asarray(res(sol)))) > 1e-12:
        raise ValueError(f"no synchronous equilibrium for P_m = ({Pm1:.4f}, {Pm2:.4f}) p.u.: {msg}")
    return sol


def state_at_inputs(u, mean_pressure_kpa: float = 780.0,
                    P: TwoSiteParams = TwoSiteParams()) -> np.ndarray:
    """The state x (13,) at inputs u whose flows are quasi-steady, with the given mean pressure.

    Every derivative but the mean pressure's vanishes; the mean pressure also stays constant only
    if u lies on the heat balance (see :func:`equilibrium`).
    """
    D = derived(P)
    u = np.asarray(u, dtype=float)
    Pg = np.array([P.alpha1 + (1 - P.alpha1) * u[0], P.alpha2 + (1 - P.alpha2) * u[1]])
    M, c = steady_output_map(P)
    _, y2 = M @ u + c
    U = y2 / (D.k_Q * D.q_unit_mjps)
    dp = D.k_F * U * (abs(U) if P.friction_law == "physical" else U)
    R = (mean_pressure_kpa * 1e3 - P.p_origin) / D.p_r
    delta = _solve_angles(P.k_e1 * u[0], P.k_e2 * u[1], P)
    x = np.zeros(NX)
    x[0:3] = Pg[0]
    x[3:6] = Pg[1]
    x[6], x[8] = delta
    x[10], x[11] = R + dp / 2, R - dp / 2
    x[12] = U
    return x


def equilibrium(y1_pu: float = 1.0, mean_pressure_kpa: float = 780.0,
                P: TwoSiteParams = TwoSiteParams()) -> tuple[np.ndarray, np.ndarray]:
    """(x, u) of the equilibrium with power y1 [p.u.] on the equilibrium line at the given pressure.

    The default is the paper's nominal point (5.0 MW, 1.687 MJ/s, 780 kPa).
    """
    line = equilibrium_line(P)
    y2 = line.c - line.a * y1_pu
    u = steady_inputs(y1_pu, y2, P)
    return state_at_inputs(u, mean_pressure_kpa, P), u


def equilibrium_at_input(u1: float, mean_pressure_kpa: float = 780.0,
                         P: TwoSiteParams = TwoSiteParams()) -> tuple[np.ndarray, np.ndarray]:
    """The equilibrium with GT1's input fixed at u1 (e.g. the paper's point B at u1 = 0.6)."""
    (q01, q11), (q02, q12) = _heat_gains(P)
    u2 = (P.Q_L1 + P.Q_L2 - q01 - q02 - q11 * u1) / q12
    u = np.array([u1, u2])
    return state_at_inputs(u, mean_pressure_kpa, P), u


def residual(x, u, P: TwoSiteParams = TwoSiteParams()) -> np.ndarray:
    """ẋ at (x, u): zero at an equilibrium."""
    return np.asarray(rhs_function()(x, u, P.vector())).ravel()


#: the RK4 stability boundary on the negative real axis, |h·λ| ≤ 2.785 (on the imaginary axis 2.828)
RK4_STABILITY_RADIUS = 2.785


def max_stable_rk4_step_s(P: TwoSiteParams = TwoSiteParams()) -> float:
    """The largest RK4 step [s] that is stable for the model linearized at its nominal equilibrium:
    ``RK4_STABILITY_RADIUS / max |λ(∂f/∂x)|`` (0.139 s for the default model: its fastest modes are
    the fuel-system lags at −20 1/s). A larger step makes the integrator diverge."""
    import casadi as ca

    x0, u0 = equilibrium(P=P)
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", 2)
    jac = ca.Function("stable_step_jacobian", [xs, us], [ca.jacobian(rhs_function()(xs, us, P.vector()), xs)])
    lam = np.linalg.eigvals(np.asarray(jac(x0, u0), dtype=float))
    return float(RK4_STABILITY_RADIUS / np.max(np.abs(lam)))

