"""Verification of a returned plan against this step's numbers, whichever path solved the QP.

A solver can report "solved" for data it never used (OSQP's stale-data failure), and a new
back-end can be wrong in ways its own status does not show. So every plan is checked against
*this step's* data before it is used: initial conditions, both dynamics, and every term's constraints
(a term's own fast ``residual`` where it has one, CVXPY's ``violation()`` otherwise). The result is
the largest residual in units of its tolerance; ≤ 1 accepts the plan.
Tolerance: ``tol_abs + tol_rel·scale`` with scale the magnitude of the terms in that row (OSQP stops
at eps_abs + eps_rel·scale).

The dynamics residual runs as one compiled CasADi function on preallocated buffers (≈ 3 µs a plan
instead of ≈ 13 µs of numpy; one build per horizon, cached like the linearization), with the numpy
version where no C compiler is available; both give the same residual up to round-off.
"""
from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple, Sequence

import numpy as np

from districtfr.core.native import BufferFunction, compile_function

from ..tracking import NV, NW, NZ


class Plan(NamedTuple):
    """A QP solution in the formulation's variables: ``v`` (N,2), ``z`` (N+1,9), ``w`` (N+1,4),
    ``slack_kpa`` (N,) or None."""

    v: np.ndarray
    z: np.ndarray
    w: np.ndarray
    slack_kpa: np.ndarray | None


@functools.lru_cache(maxsize=None)
def dynamics_residual_function(n_stages: int, compiled: bool = True):
    """``(z, w, v, FG, z0, w0, wt, F, G, tol) -> (worst, total)``: :meth:`PlanVerifier.dynamics` as
    one CasADi function (every array input flattened in C order: z (N+1, 9), w (N+1, 4), v (N, 2),
    FG (N, 4, 15), wt (N, 4), F (9, 9), G (9, 2); tol = (tol_abs, tol_rel)). ``total`` is the sum of
    the scaled residuals: NaN if any is, which the maximum (C's fmax) would hide. Compiled to C
    (cached) unless ``compiled`` is False or no compiler is found."""
    import casadi as ca

    N = int(n_stages)
    nzw = NZ + NW
    z, w, v = ca.SX.sym("z", (N + 1) * NZ), ca.SX.sym("w", (N + 1) * NW), ca.SX.sym("v", N * NV)
    FG = ca.SX.sym("FG", N * NW * (nzw + NV))
    z0, w0, wt = ca.SX.sym("z0", NZ), ca.SX.sym("w0", NW), ca.SX.sym("wt", N * NW)
    F, G, tol = ca.SX.sym("F", NZ * NZ), ca.SX.sym("G", NZ * NV), ca.SX.sym("tol", 2)
    ta, tr = tol[0], tol[1]
    # C-order inputs as CasADi's column-major matrices: column l is stage l
    Z, W, V = ca.reshape(z, NZ, N + 1), ca.reshape(w, NW, N + 1), ca.reshape(v, NV, N)
    Fm, Gm, WT = ca.reshape(F, NZ, NZ).T, ca.reshape(G, NV, NZ).T, ca.reshape(wt, NW, N)
    p0 = ca.vertcat(z0, w0)
    res = [ca.fabs(ca.vertcat(Z[:, 0], W[:, 0]) - p0) / (ta + tr * ca.fabs(p0))]
    Pz = ca.mtimes(Fm, Z[:, :N]) + ca.mtimes(Gm, V)
    res.append(ca.vec(ca.fabs(Z[:, 1:] - Pz) / (ta + tr * (ca.fabs(Pz) + ca.fabs(Z[:, 1:])))))
    for l in range(N):
        B = ca.reshape(FG[NW * (nzw + NV) * l:NW * (nzw + NV) * (l + 1)], nzw + NV, NW).T
        pw = ca.mtimes(B, ca.vertcat(Z[:, l], W[:, l], V[:, l])) + WT[:, l]
        a = W[:, l + 1]
        res.append(ca.fabs(a - pw) / (ta + tr * (ca.fabs(pw) + ca.fabs(a))))
    r = ca.vertcat(*res)
    worst, total = ca.mmax(r), ca.sum1(r)
    fun = ca.Function(f"ltv_verify_dynamics_n{N}", [z, w, v, FG, z0, w0, wt, F, G, tol],
                      [worst, total])
    if compiled:
        fun = compile_function(fun, kind="ltv_mpc")
    return fun


class PlanVerifier:
    """Residuals of a plan for the QP with outer model (F (9,9), G (9,2)) over N stages.

    ``compiled``: the dynamics residual through :func:`dynamics_residual_function` (generated C on
    buffers); False keeps it in numpy (:meth:`dynamics_numpy`)."""

    def __init__(self, n_stages: int, F: np.ndarray, G: np.ndarray, tol_abs: float, tol_rel: float,
                 compiled: bool = True) -> None:
        N = int(n_stages)
        self.N = N
        self.tol_abs, self.tol_rel = float(tol_abs), float(tol_rel)
        # the stage matrices [[F 0 G] [F_z,l F_w,l G_w,l]] (the F_z… rows per step)
        self._B = np.zeros((N, NZ + NW, NZ + NW + NV))
        self._B[:, :NZ, :NZ] = F
        self._B[:, :NZ, NZ + NW:] = G
        self._P = np.zeros((N + 1, NZ + NW))
        self._fun = None
        if compiled:   # (without a C compiler the same function runs in CasADi's virtual machine)
            self._setup_buffers(dynamics_residual_function(N, True), F, G)

    def _setup_buffers(self, fun, F, G) -> None:
        N = self.N
        self._fun = fun
        self._in = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        # views shaped like the arrays they receive (C order, as the function reads them)
        self._z, self._w = self._in[0].reshape(N + 1, NZ), self._in[1].reshape(N + 1, NW)
        self._v, self._FG = self._in[2].reshape(N, NV), self._in[3].reshape(N, NW, NZ + NW + NV)
        self._z0, self._w0, self._wt = self._in[4], self._in[5], self._in[6].reshape(N, NW)
        self._in[7][:] = np.asarray(F, dtype=float).ravel()
        self._in[8][:] = np.asarray(G, dtype=float).ravel()
        self._in[9][:] = (self.tol_abs, self.tol_rel)
        self._res = np.zeros(2)
        self._native = BufferFunction(fun, self._in, [self._res[:1], self._res[1:]])

    def dynamics(self, plan: Plan, data, FG: np.ndarray) -> float:
        """Initial conditions and both dynamics in one (N+1, 13) residual over (z, w): row 0 against
        (z0, w0), row l+1 against B_l (z_l, w_l, v_l) + (0, w̃_{l+1}) with
        B_l = [[F 0 G] [F_z,l F_w,l G_w,l]] (``FG`` (N, 4, 15)); the scale of row 0 is |(z0, w0)|,
        of the others |(z, w)_{l+1}| + |prediction|. NaN anywhere gives NaN (never accepted)."""
        if self._fun is None:
            return self.dynamics_numpy(plan, data, FG)
        self._z[...] = plan.z
        self._w[...] = plan.w
        self._v[...] = plan.v
        self._FG[...] = FG
        self._z0[:] = data.z0
        self._w0[:] = data.w0
        self._wt[...] = data.wt
        self._native.call()
        worst, total = self._res
        return float(worst) if math.isfinite(total) else math.nan

    def dynamics_numpy(self, plan: Plan, data, FG: np.ndarray) -> float:
        """:meth:`dynamics` in numpy (the reference of the compiled version)."""
        ta, tr = self.tol_abs, self.tol_rel
        z, w, v = (np.asarray(a, dtype=float) for a in (plan.z, plan.w, plan.v))
        zw = np.concatenate((z, w), axis=1)
        B, P = self._B, self._P
        B[:, NZ:, :] = FG
        P[0, :NZ], P[0, NZ:] = data.z0, data.w0
        np.matmul(B, np.concatenate((zw[:-1], v), axis=1)[:, :, None], out=P[1:, :, None])
        P[1:, NZ:] += data.wt
        S = np.abs(P)
        S[1:] += np.abs(zw[1:])
        return float((np.abs(zw - P) / (ta + tr * S)).max())

    def __call__(self, plan: Plan, data, FG: np.ndarray, parts: Sequence,
                 sync: Callable[[], None]) -> float:
        """The worst residual over the dynamics and every term in ``parts``
        (:class:`districtfr.controllers.terms.TermParts`). ``sync`` writes the plan into the CVXPY variables
        (called once, only if a term without its own residual has constraints)."""
        ta, tr = self.tol_abs, self.tol_rel
        worst = self.dynamics(plan, data, FG)
        synced = False
        for p in parts:
            if p.residual is not None:
                worst = max(worst, p.residual(plan, data, ta, tr))
            elif p.constraints:
                if not synced:
                    sync()
                    synced = True
                for c in p.constraints:
                    viol = c.violation()
                    worst = max(worst, float(np.max(viol)) / ta if np.size(viol) else 0.0)
        return worst
