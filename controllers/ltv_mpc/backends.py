"""Solver back-ends of the LTV-MPC QP, behind one interface (:class:`Backend`).

A back-end solves the problem an :class:`~districtfr.controllers.ltv_mpc.problem.MPCProblem` holds at this
step's data and returns a :class:`RawSolution` in the formulation's variables; the problem then
verifies the plan (:mod:`.verify`) the same way for every back-end and decides ok / stale / failed.

* ``"direct"`` (:class:`OSQPDirect`): OSQP driven on the tabulated data map (:mod:`.datamap`). It
  owns the OSQP instance: q, l and u are always updated together, A keeps one sparsity pattern, every
  vector's length is checked before it is handed over (OSQP 1.x accepts a wrong length without an
  error and keeps its old data), and every return code is looked at (OSQP's stale-data failure, see
  :meth:`OSQPDirect._update`).
* ``"cvxpy"`` (:class:`CVXPYSolve`): the plain CVXPY route, ``problem.solve(solver=cp.OSQP,
  warm_start=True, enforce_dpp=True, **osqp settings)``. CVXPY's warm re-solve can hand OSQP partial
  or differently-sized updates that OSQP silently ignores; this path cannot
  prevent that, only detect it (the verification).

The paths by name are one explicit map, :mod:`.solvers` (no path registers itself on import).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from districtfr.core.errors import DistrictfrError

from .verify import Plan


class QPDataLengthError(DistrictfrError, RuntimeError):
    """A vector handed to OSQP does not have the length of the problem it was set up with.

    OSQP 1.x does not reject such an update: ``update_data_mat`` returns an error code and
    ``update_data_vec`` none at all, both keep the old data and the next solve reports "solved".
    The data map is fixed when the problem is built, so a mismatch is a defect of the code, not of
    a step's data: it is raised, never turned into a fallback that would repeat on every step.
    """


@dataclass
class RawSolution:
    """A back-end's answer before verification. ``usable`` the solver returned a finite solution;
    ``accurate`` it met its full tolerance (False: "solved inaccurate"); ``plan`` in the
    formulation's variables (slack clipped at 0) or None; ``solver_status`` the solver's own word;
    ``objective`` the cost as ``problem.value`` reports it; timings [s]: update = data to the solver,
    solve = the solver call, unpack = reading the solution back."""

    usable: bool
    accurate: bool
    plan: Plan | None
    solver_status: str
    iterations: int
    objective: float
    t_update_s: float
    t_solve_s: float
    t_unpack_s: float


class Backend:
    """Interface: ``name``; ``solve() -> RawSolution`` at the problem's current data.

    ``problem`` is the :class:`~districtfr.controllers.ltv_mpc.problem.MPCProblem` the back-end solves (its
    ``datamap``, ``data``, ``settings``, ``plan_from_x``; not imported here: the problem owns its
    back-ends)."""

    name = "?"
    #: a failed solve is repeated on the direct OSQP path (the fast paths; the two OSQP paths
    #: report their failure to the controller, which applies its fallback plan)
    retry_on_direct = False

    def __init__(self, problem: Any) -> None:
        self.problem = problem

    def solve(self) -> RawSolution:   # pragma: no cover - interface
        raise NotImplementedError


def require_solver(module: str, what: str) -> None:
    """Import ``module`` or raise a ValueError saying how to install it (the ``[solvers]`` extra)."""
    import importlib
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"{what} needs the Python package {module!r}, which is not installed "
                         f"(pip install 'districtfr[solvers]'): {exc}") from None


def _failed(status: str, iterations: int, t_update: float, t_solve: float, t_unpack: float = 0.0):
    return RawSolution(False, False, None, status, iterations, np.nan, t_update, t_solve, t_unpack)


class OSQPDirect(Backend):
    """OSQP on the tabulated data map (module docstring)."""

    name = "direct"

    def __init__(self, problem: Any) -> None:
        super().__init__(problem)
        self._osqp = None
        self.n_setups = 0
        self.n_update_refusals = 0
        self.osqp_settings = problem.settings.osqp

    def _data_now(self):
        p = self.problem
        return p.datamap.data(p.data)

    def _check_lengths(self, q, Ax, l, u) -> None:
        """Raise :class:`QPDataLengthError` unless every vector fits the problem OSQP was set up with
        (checked before every setup and update: OSQP itself keeps its old data silently)."""
        dm = self.problem.datamap
        for name, vec, want in (("q", q, dm.n), ("A values", Ax, dm.nA), ("l", l, dm.m), ("u", u, dm.m)):
            if np.shape(vec) != (want,):
                raise QPDataLengthError(f"OSQP {name}: shape {np.shape(vec)}, the problem has ({want},)")

    def _setup(self, q, Ax, l, u) -> None:
        import osqp
        self._check_lengths(q, Ax, l, u)
        dm = self.problem.datamap
        A = sp.csc_matrix((Ax, dm.A_indices, dm.A_indptr), shape=dm.A_shape)
        solver = osqp.OSQP()
        solver.setup(dm.Pt, q, A, l, u, **self.osqp_settings)
        self._osqp = solver
        self.n_setups += 1

    def _update(self, q, Ax, l, u) -> bool:
        """Update q, l, u together and A's values; False if OSQP refused anything.

        Always passing l with u avoids OSQP comparing a new u with its stored *scaled* l (the
        stale-data failure); the return codes are checked where the wrapper exposes them.
        """
        self._check_lengths(q, Ax, l, u)
        big = 1e30   # OSQP_INFTY
        l, u = np.maximum(l, -big), np.minimum(u, big)
        inner = getattr(self._osqp, "_solver", None)
        if inner is None:   # no access to return codes: public path (verification still guards)
            self._osqp.update(q=q, l=l, u=u, Ax=Ax)
            return True
        if inner.update_data_vec(q=q, l=l, u=u) != 0:
            return False
        return inner.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None) == 0

    def solve(self) -> RawSolution:
        p = self.problem
        t0 = time.perf_counter()
        q, Ax, l, u = self._data_now()
        t1 = time.perf_counter()
        if self._osqp is None:
            self._setup(q, Ax, l, u)
        elif not self._update(q, Ax, l, u):
            self.n_update_refusals += 1
            self._setup(q, Ax, l, u)
        res = self._osqp.solve(raise_error=False)
        t2 = time.perf_counter()
        ostatus = str(getattr(res.info, "status", ""))
        status_val = int(res.info.status_val)
        iters = int(res.info.iter)
        x = None if res.x is None else np.asarray(res.x)
        # OSQP ≥ 1: 1 solved, 2 solved inaccurate; anything else has no usable solution
        if status_val not in (1, 2) or x is None or not np.all(np.isfinite(x)):
            return _failed(ostatus, iters, t1 - t0, t2 - t1)
        plan = p.plan_from_x(x)
        t3 = time.perf_counter()
        return RawSolution(True, status_val == 1, plan, ostatus, iters, p.datamap.objective(x, q),
                           t1 - t0, t2 - t1, t3 - t2)


class CVXPYSolve(Backend):
    """``problem.solve`` through CVXPY's OSQP interface, warm-started, DPP enforced.

    Timings: update = writing the Parameters + CVXPY's compilation (Parameter values → OSQP data);
    solve = CVXPY's solver call (OSQP and its interface); unpack = the rest of ``solve()``
    (unpacking the solution).
    """

    name = "cvxpy"

    def solve(self) -> RawSolution:
        p = self.problem
        t0 = time.perf_counter()
        p.write_params(clear_solution=True)
        opts = dict(p.settings.osqp)
        t1 = time.perf_counter()
        prob = p.cvxpy_problem
        try:
            prob.solve(solver=cp.OSQP, warm_start=True, enforce_dpp=True, **opts)
            cv_status = prob.status
        except cp.error.SolverError:
            cv_status = "solver_error"
        t2 = time.perf_counter()
        t_compile = float(prob.compilation_time or 0.0)
        t_solver = float(getattr(prob, "_solve_time", None) or 0.0)
        stats = prob.solver_stats
        iters = int(getattr(stats, "num_iters", 0) or 0) if stats is not None else 0
        raw = getattr(stats, "extra_stats", None) if stats is not None else None
        ostatus = str(getattr(getattr(raw, "info", None), "status", cv_status))
        V = p.variables_raw
        t_upd, t_unp = t1 - t0 + t_compile, t2 - t1 - t_compile - t_solver
        if cv_status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or V.v.value is None or not all(
                np.all(np.isfinite(var.value)) for var in prob.variables()):
            return _failed(ostatus, iters, t_upd, t_solver, t_unp)
        v, z, w = (np.array(a.value) for a in (V.v, V.z, V.w))
        s = None if V.slack is None else np.maximum(V.slack.value, 0.0)
        t3 = time.perf_counter()
        return RawSolution(True, cv_status == cp.OPTIMAL, Plan(v, z, w, s), ostatus, iters,
                           float(prob.value), t_upd, t_solver, t_unp + (t3 - t2))

