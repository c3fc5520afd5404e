"""The one symbolic definition of the two-site plant: ẋ = f(x) + g₁(x)u₁ + g₂(x)u₂, y = h(x).

Everything that needs the equations — the Python plant, the C code inside the FMU, the controller's
Lie derivatives and linearizations, the NMPC baseline — gets them from :func:`symbolic_model`.
The equations are those of paper Eq. (1), with each header's safety valve added (a relief heat flow
above its set pressure, exactly 0 below it, so every result inside the band is the paper's); the physical parameters
enter as a symbolic vector ``p`` (order: :func:`districtfr.models.twosite.params.numeric_names`), so the
generated C code keeps every parameter settable at run time.

State order (all normalized, time in s)::

    x1 V1, x2 Pg1, x3 Pgg1      GT1 valve, fuel flow, fuel after compressor-discharge lag [p.u. fuel]
    x4 V2, x5 Pg2, x6 Pgg2      GT2 likewise
    x7 δ1, x8 ω1, x9 δ2, x10 ω2  rotor angles [rad] and scaled speed deviations ω = t_e·dδ/dt
    x11 p̃1, x12 p̃2             site pressures, (p − p_origin)/p_r
    x13 U                       steam velocity in the pipe, v/w_r

Outputs (scaled): y1 = P_e∞ [p.u. of P_base], y2 = Q_n [units of Q_r], y3 = (p̃1 + p̃2)/2.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca

from .params import Derived, numeric_names

NX, NU, NY = 13, 2, 3
STATE_NAMES = ("V1", "Pg1", "Pgg1", "V2", "Pg2", "Pgg2",
               "delta1", "omega1", "delta2", "omega2", "p1", "p2", "U")
STATE_DESCRIPTIONS = (
    "GT1 valve-positioner output [p.u. fuel]",
    "GT1 fuel flow out of the fuel system [p.u. fuel]",
    "GT1 fuel signal after the compressor-discharge lag [p.u. fuel]",
    "GT2 valve-positioner output [p.u. fuel]",
    "GT2 fuel flow out of the fuel system [p.u. fuel]",
    "GT2 fuel signal after the compressor-discharge lag [p.u. fuel]",
    "rotor angle of generator 1 against the infinite bus [rad]",
    "scaled speed deviation of generator 1 (t_e*d(delta1)/dt)",
    "rotor angle of generator 2 against the infinite bus [rad]",
    "scaled speed deviation of generator 2 (t_e*d(delta2)/dt)",
    "steam pressure at site 1, scaled (p - p_origin)/p_r",
    "steam pressure at site 2, scaled (p - p_origin)/p_r",
    "steam velocity in the pipe, scaled v/w_r",
)
INPUT_NAMES = ("u1", "u2")
#: the integrator's sub-step [s] of the Python plant and of the FMU's co-simulation step
DEFAULT_SUBSTEP_S = 0.01
#: most RK4 sub-steps in one communication step (the FMU enforces the same bound); more is a
#: mistyped sub-step (1e-9 s), not a finer simulation
MAX_SUBSTEPS = 10_000_000


@dataclass(frozen=True)
class SymbolicModel:
    """CasADi SX expressions of the model. Shapes: x (13,1), u (2,1), p (n_p,1).

    ``f`` (13,1) is the drift, ``G`` (13,2) the input matrix [g₁ g₂], ``h`` (3,1) the scaled outputs,
    ``y_phys`` (3,1) the outputs in MW, MJ/s and kPa.
    """

    x: ca.SX
    u: ca.SX
    p: ca.SX
    f: ca.SX
    G: ca.SX
    h: ca.SX
    y_phys: ca.SX

    @property
    def xdot(self) -> ca.SX:
        return self.f + ca.mtimes(self.G, self.u)


@functools.lru_cache(maxsize=None)
def symbolic_model() -> SymbolicModel:
    """Build the symbolic model once (cached)."""
    names = numeric_names()
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", len(names))
    P = {n: p[i] for i, n in enumerate(names)}
    D = Derived(P)

    V1, Pg1, Pgg1, V2, Pg2, Pgg2, d1, w1, d2, w2, p1, p2, U = (x[i] for i in range(NX))

    # Mechanical power [p.u. of P_base] and heat to the boilers [units of Q_r]; the heat comes
    # from P_g (fuel flow), not P_gg, as in the authors' model.
    Pm1 = P["k_e1"] * (Pgg1 - P["alpha1"]) / (1 - P["alpha1"])
    Pm2 = P["k_e2"] * (Pgg2 - P["alpha2"]) / (1 - P["alpha2"])
    Q1 = D.q_h1 * (Pg1 + P["beta1"]) / (1 + P["beta1"])
    Q2 = D.q_h2 * (Pg2 + P["beta2"]) / (1 + P["beta2"])

    pe10 = P["E1"] * P["E0"] * P["B10"] * ca.sin(d1)
    pe20 = P["E2"] * P["E0"] * P["B20"] * ca.sin(d2)
    pe12 = P["E1"] * P["E2"] * P["B12"] * ca.sin(d1 - d2)

    # Friction: the authors' U*U, or the physical U*|U| (friction_abs = 1); blended algebraically
    # so one expression (and one generated C function) serves both.
    s = P["friction_abs"]
    friction = D.k_F * U * ((1 - s) * U + s * ca.fabs(U))
    qn = D.k_Q * U
    # safety valves: heat vented above the set pressure [units of Q_r]; exactly 0 below it
    relief1 = P["k_relief"] * ca.fmax(0, D.p_origin + D.p_r * p1 - P["p_relief"]) / P["Q_r"]
    relief2 = P["k_relief"] * ca.fmax(0, D.p_origin + D.p_r * p2 - P["p_relief"]) / P["Q_r"]

    f = ca.vertcat(
        (-V1 + P["alpha1"]) / P["t_v1"],
        (V1 - Pg1) / P["t_f1"],
        (Pg1 - Pgg1) / P["t_cd1"],
        (-V2 + P["alpha2"]) / P["t_v2"],
        (V2 - Pg2) / P["t_f2"],
        (Pg2 - Pgg2) / P["t_cd2"],
        w1 / P["t_e1"],
        (Pm1 - P["D_a1"] * w1 - pe10 - pe12) / P["t_e1"],
        w2 / P["t_e2"],
        (Pm2 - P["D_a2"] * w2 - pe20 + pe12) / P["t_e2"],
        (Q1 - D.q_L1 - qn - relief1) / D.t_h1,
        (Q2 - D.q_L2 + qn - relief2) / D.t_h2,
        ((p1 - p2) - friction) / D.t_h3,
    )
    G = ca.SX.zeros(NX, NU)
    G[0, 0] = (1 - P["alpha1"]) / P["t_v1"]
    G[3, 1] = (1 - P["alpha2"]) / P["t_v2"]

    y1 = pe10 + pe20
    y2 = qn
    y3 = (p1 + p2) / 2
    h = ca.vertcat(y1, y2, y3)
    y_phys = ca.vertcat(y1 * P["P_base"] / 1e6, y2 * D.q_unit_mjps,
                        (D.p_origin + D.p_r * y3) / 1e3)
    return SymbolicModel(x=x, u=u, p=p, f=f, G=G, h=h, y_phys=y_phys)


@functools.lru_cache(maxsize=None)
def rhs_function() -> ca.Function:
    """``twosite_rhs(x[13], u[2], p[n_p]) -> xdot[13]``."""
    m = symbolic_model()
    return ca.Function("twosite_rhs", [m.x, m.u, m.p], [m.xdot], ["x", "u", "p"], ["xdot"])


@functools.lru_cache(maxsize=None)
def outputs_function() -> ca.Function:
    """``twosite_outputs(x, p) -> (y[3] scaled, y_phys[3] = (MW, MJ/s, kPa))``."""
    m = symbolic_model()
    return ca.Function("twosite_outputs", [m.x, m.p], [m.h, m.y_phys],
                       ["x", "p"], ["y", "y_phys"])


def rk4_expr(fun: ca.Function, x: ca.SX | ca.MX, u, p, h):
    """One classical Runge-Kutta step of ``fun(x, u, p)`` with step ``h`` (4th order)."""
    k1 = fun(x, u, p)
    k2 = fun(x + (h / 2) * k1, u, p)
    k3 = fun(x + (h / 2) * k2, u, p)
    k4 = fun(x + h * k3, u, p)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


@functools.lru_cache(maxsize=None)
def rk4_step_function() -> ca.Function:
    """``twosite_rk4(x, u, p, h) -> x_next``: one RK4 sub-step; the FMU loops over this in C."""
    m = symbolic_model()
    h = ca.SX.sym("h")
    xn = rk4_expr(rhs_function(), m.x, m.u, m.p, h)
    return ca.Function("twosite_rk4", [m.x, m.u, m.p, h], [xn], ["x", "u", "p", "h"], ["x_next"])


@functools.lru_cache(maxsize=32)
def zoh_step_function(n_sub: int) -> ca.Function:
    """``twosite_zoh(x, u, p, dt) -> x(dt)``: ``n_sub`` RK4 sub-steps of ``dt/n_sub``, u held.

    Exactly the arithmetic of ``n_sub`` successive :func:`rk4_step_function` calls (the FMU's
    loop), compiled into one function so that a 2-s step costs one call from Python.
    """
    m = symbolic_model()
    dt = ca.MX.sym("dt")
    x = ca.MX.sym("x", NX)
    u = ca.MX.sym("u", NU)
    p = ca.MX.sym("p", m.p.shape[0])
    step = rk4_step_function()
    h = dt / n_sub
    xk = x
    for _ in range(n_sub):
        xk = step(xk, u, p, h)
    return ca.Function(f"twosite_zoh{n_sub}", [x, u, p, dt], [xk], ["x", "u", "p", "dt"],
                       ["x_next"]).expand()
