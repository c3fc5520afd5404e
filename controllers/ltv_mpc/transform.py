"""Coordinates, inner loop and the linear outer model of the proposed controller (paper Sec. III-A/B).

* Φ: x ↦ (z, w), z = ξ = (ξ_e, ξ_h) ∈ R⁹ (Lie derivatives of y1 and y2, paper Eq. (4)), w ∈ R⁴ the
  internal state (x3, x8, x7, x11 + x12); from :func:`districtfr.models.twosite.structure.structure`.
* Inner loop:
  u = A(x)⁻¹ (−b(x) + s(z, v)) with s₁ = −Σ_j c_e,j (ξ_e,j+1 − δ_j0 v₁), s₂ likewise, where
  sʳ + c_{r−1}sʳ⁻¹ + … + c₀ is the characteristic polynomial of the chosen poles ((s+5)⁵ and (s+1)⁴
  by default). Then ż = A_z z + B_z v (paper Eq. (5a,b)) with A_z the block companion matrices and
  B_z = −A_z·[e₁ e₆], so v is a set-point for (y1, y2) with unit DC gain.
* ZOH discretization F = e^{A_z Ts}, G = ∫₀^Ts e^{A_z τ} B_z dτ (paper Eq. (7)–(8)) by one block
  matrix exponential, and the terminal weight P_z from the discrete algebraic Riccati equation.

Units: z and w are in the model's scaled units (y1 in p.u. of P_base, y2 in units of Q_r, w4 = twice
the scaled mean pressure); time in s.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from districtfr.models.twosite.equations import symbolic_model
from districtfr.models.twosite.structure import INTERNAL_STATE_SPEC, structure

from ..tracking import (  # noqa: F401
    DEFAULT_POLES_E,
    DEFAULT_POLES_H,
    NV,
    NW,
    NZ,
    OuterModel,
    char_poly_gains,
    companion,
    dare,
    outer_model,
    zoh,
)


def selection_matrix() -> np.ndarray:
    """S (4, 13) with w = S·x (w = (x3, x8, x7, x11 + x12), constant)."""
    S = np.zeros((NW, 13))
    for row, idx in enumerate(INTERNAL_STATE_SPEC):
        S[row, list(idx)] = 1.0
    return S


@dataclass(frozen=True)
class InnerLoopSymbols:
    """Symbolic inner loop. ``x`` (13), ``v`` (2), ``p`` (n_p), ``c`` (9) gains; ``sigma`` (2) s(z, v);
    ``u`` (2) the inner law; ``xdot_cl`` (13) the closed-loop vector field f + G·u;
    ``xdot_sigma`` (13) f + G·A⁻¹(−b + σ) with σ an independent symbol ``sig`` (2); ``detA`` det A(x)."""

    x: ca.SX
    v: ca.SX
    p: ca.SX
    c: ca.SX
    sig: ca.SX
    z: ca.SX
    w: ca.SX
    sigma: ca.SX
    u: ca.SX
    xdot_cl: ca.SX
    xdot_sigma: ca.SX
    detA: ca.SX


@functools.lru_cache(maxsize=None)
def inner_loop_symbols() -> InnerLoopSymbols:
    m, st = symbolic_model(), structure()
    r1, r2 = st.normal_form.relative_degree
    c = ca.SX.sym("c", r1 + r2)
    v = ca.SX.sym("v", NV)
    sig = ca.SX.sym("sig", NV)
    z, w = st.xi, st.w
    # s = −c·(ξ − v·e₁) per chain: the chain's output is pulled to v, its derivatives to 0
    s1 = -(ca.dot(c[:r1], z[:r1]) - c[0] * v[0])
    s2 = -(ca.dot(c[r1:], z[r1:]) - c[r1] * v[1])
    sigma = ca.vertcat(s1, s2)
    A, b = st.normal_form.A, st.normal_form.b
    u_of = lambda s: ca.solve(A, -b + s)  # noqa: E731  (2×2: explicit, cheap)
    u = u_of(sigma)
    xdot_cl = m.f + ca.mtimes(m.G, u)
    xdot_sigma = m.f + ca.mtimes(m.G, u_of(sig))
    detA = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return InnerLoopSymbols(m.x, v, m.p, c, sig, z, w, sigma, u, xdot_cl, xdot_sigma, detA)


@functools.lru_cache(maxsize=None)
def inner_law_function() -> ca.Function:
    """``inner_law(x, v, p, c) -> (u[2], z[9], w[4], detA)``: the applied law at a sampled state."""
    s = inner_loop_symbols()
    return ca.Function("ltv_inner_law", [s.x, s.v, s.p, s.c], [s.u, s.z, s.w, s.detA],
                       ["x", "v", "p", "c"], ["u", "z", "w", "detA"])


@functools.lru_cache(maxsize=None)
def phi_jacobian_function() -> ca.Function:
    """``dphi(x, p) -> (z, w, T)`` with T = ∂Φ/∂x (13, 13), rows (z, w)."""
    s = inner_loop_symbols()
    zw = ca.vertcat(s.z, s.w)
    return ca.Function("ltv_dphi", [s.x, s.p], [s.z, s.w, ca.jacobian(zw, s.x)],
                       ["x", "p"], ["z", "w", "T"])


#: how the applied input is formed from the plan's first set-point v[k|k] (held over the step)
APPLIED_INPUTS = ("sampled", "stage_average")


@functools.lru_cache(maxsize=None)
def stage_average_law_function(ts_s: float, substep_s: float) -> ca.Function:
    """``stage_average_law(x, v, p, c) -> u_mean[2]``: the mean over one step of the continuous inner law.

    From the sampled state x, the plant under the inner loop with set-point v is integrated over Ts
    by RK4 at the prediction's sub-step, together with q̇ = u (so ∫u dt gets RK4's quadrature), and
    u_mean = q(Ts)/Ts. Holding u_mean over the step reproduces the prediction's continuous inner loop
    far better than the law at the sampled instant (``"sampled"``, the paper's), whose held input
    lags the fast (s+5)⁵ chain (measured on the Fig. 5 case: y1 RMS error 0.086 → 0.019 MW).
    """
    s = inner_loop_symbols()
    # common subexpressions of field and law merged first (1008 → 556 instructions)
    fu = ca.cse(ca.vertcat(s.xdot_cl, s.u))
    cl = ca.Function("cl_field", [s.x, s.v, s.p, s.c], [fu[:13], fu[13:]])
    n_sub = max(1, math.ceil(ts_s / substep_s - 1e-9))
    h = ts_s / n_sub
    a = ca.SX.sym("a", 13 + NV)  # x and ∫u dt
    x = a[:13]
    k1, u1 = cl(x, s.v, s.p, s.c)
    k2, u2 = cl(x + h / 2 * k1, s.v, s.p, s.c)
    k3, u3 = cl(x + h / 2 * k2, s.v, s.p, s.c)
    k4, u4 = cl(x + h * k3, s.v, s.p, s.c)
    nxt = ca.vertcat(x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), a[13:] + h / 6 * (u1 + 2 * u2 + 2 * u3 + u4))
    sub = ca.Function("cl_aug_rk4", [a, s.v, s.p, s.c], [nxt])
    xm, vm = ca.MX.sym("x", 13), ca.MX.sym("v", NV)
    pm, cm = ca.MX.sym("p", s.p.shape[0]), ca.MX.sym("c", s.c.shape[0])
    aN = sub.fold(n_sub)(ca.vertcat(xm, ca.DM.zeros(NV, 1)), vm, pm, cm)
    return ca.Function("ltv_stage_average_law", [xm, vm, pm, cm], [aN[13:] / ts_s],
                       ["x", "v", "p", "c"], ["u_mean"])
