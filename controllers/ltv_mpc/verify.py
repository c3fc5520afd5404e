"""Verification of a returned plan against this step's numbers, whichever path solved the QP.

A solver can report "solved" for data it never used (OSQP's stale-data failure, spec "Tool
pitfalls"), and a new back-end can be wrong in ways its own status does not show. So every plan is
checked against *this step's* data before it is used: initial conditions, both dynamics, and every
term's constraints (a term's own fast ``residual`` where it has one, CVXPY's ``violation()``
otherwise). The result is the largest residual in units of its tolerance; ≤ 1 accepts the plan.
Tolerance: ``tol_abs + tol_rel·scale`` with scale the magnitude of the terms in that row (OSQP stops
at eps_abs + eps_rel·scale).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..tracking import NV, NW, NZ


class Plan(NamedTuple):
    """A QP solution in the formulation's variables: ``v`` (N,2), ``z`` (N+1,9), ``w`` (N+1,4),
    ``slack_kpa`` (N,) or None."""

    v: np.ndarray
    z: np.ndarray
    w: np.ndarray
    slack_kpa: np.ndarray | None


class PlanVerifier:
    """Residuals of a plan for the QP with outer model (F (9,9), G (9,2)) over N stages."""

    def __init__(self, n_stages: int, F: np.ndarray, G: np.ndarray, tol_abs: float, tol_rel: float) -> None:
        N = int(n_stages)
        self.tol_abs, self.tol_rel = float(tol_abs), float(tol_rel)
        # the stage matrices [[F 0 G] [F_z,l F_w,l G_w,l]] (the F_z… rows per step)
        self._B = np.zeros((N, NZ + NW, NZ + NW + NV))
        self._B[:, :NZ, :NZ] = F
        self._B[:, :NZ, NZ + NW:] = G
        self._P = np.zeros((N + 1, NZ + NW))

    def dynamics(self, plan: Plan, data, FG: np.ndarray) -> float:
        """Initial conditions and both dynamics in one (N+1, 13) residual over (z, w): row 0 against
        (z0, w0), row l+1 against B_l (z_l, w_l, v_l) + (0, w̃_{l+1}) with
        B_l = [[F 0 G] [F_z,l F_w,l G_w,l]] (``FG`` (N, 4, 15)); the scale of row 0 is |(z0, w0)|,
        of the others |(z, w)_{l+1}| + |prediction|."""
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
        (:class:`controllers.terms.TermParts`). ``sync`` writes the plan into the CVXPY variables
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
