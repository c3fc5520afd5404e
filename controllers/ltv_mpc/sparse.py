"""The full (uncondensed) QP from the data map, solved by a sparse interior-point / ALM solver.

``qp_path = "sparse"``, ``qp_solver`` one of :data:`SPARSE_SOLVERS` (default ``clarabel``: the most
accurate of them here): the QP exactly as OSQP sees it
on the direct path (:mod:`.datamap`: ``min ½xᵀPx + qᵀx  s.t.  A_eq x = b, A_in x ≤ u_in`` over all
148 variables for the Fig. 6 problem), handed to PIQP, Clarabel, QPALM or ProxSuite (sparse
ProxQP). Kept one setting away for comparison (``cosim bench qp`` measures them); the condensed path
(:mod:`.condensed`) is faster on this problem. A failed solve is repeated on the direct OSQP path.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .backends import Backend, RawSolution, require_solver
from .solvers import SPARSE_SOLVERS

#: interior-point / ALM tolerances tight enough for a polished-OSQP-like plan (≈ 1e-7 in v)
TOL = 1e-10


class SparseBackend(Backend):
    """The full QP on ``problem.settings.qp_solver`` (module docstring)."""

    name = "sparse"
    retry_on_direct = True

    def __init__(self, problem: Any) -> None:
        super().__init__(problem)
        st = problem.settings
        solver = st.qp_solver or "clarabel"
        if solver not in SPARSE_SOLVERS:
            raise ValueError(f"qp_solver on the sparse path must be one of {tuple(SPARSE_SOLVERS)}, "
                             f"got {solver!r}")
        require_solver(solver, f"qp_solver {solver!r}")
        self.solver = solver
        self.name = f"sparse/{self.solver}"
        dm = problem.datamap
        l0 = dm.d[dm.nq + dm.nA:dm.nq + dm.nA + dm.m]
        self.eq = np.flatnonzero(np.isfinite(l0))
        self.ineq = np.flatnonzero(~np.isfinite(l0))
        self.P = dm.Pt          # upper triangle
        self.P_sym = dm.P_full.tocsc()
        self._state = None

    def _solve(self, q, A, l, u):
        """(x or None, accurate, status, iterations) with ``A`` csc (m, n)."""
        eq, ineq, n = self.eq, self.ineq, A.shape[1]
        Aeq, beq, G, h = A[eq], u[eq], A[ineq], u[ineq]
        if self.solver == "piqp":
            import piqp
            s = piqp.SparseSolver()
            s.settings.eps_abs = s.settings.eps_rel = TOL
            s.setup(self.P_sym, q, Aeq.tocsc(), beq, G.tocsc(), np.full(len(h), -np.inf), h,
                    np.full(n, -np.inf), np.full(n, np.inf))
            st = s.solve()
            return (np.array(s.result.x) if st == piqp.PIQP_SOLVED else None, True, f"piqp {st}",
                    int(s.result.info.iter))
        if self.solver == "clarabel":
            import clarabel
            cs = clarabel.DefaultSettings()
            cs.verbose = False
            cs.tol_gap_abs = cs.tol_gap_rel = cs.tol_feas = TOL
            sol = clarabel.DefaultSolver(self.P, q, sp.vstack([Aeq, G]).tocsc(), np.concatenate([beq, h]),
                                         [clarabel.ZeroConeT(len(eq)), clarabel.NonnegativeConeT(len(h))],
                                         cs).solve()
            ok = str(sol.status) == "Solved"
            return (np.array(sol.x) if ok else None, True, f"clarabel {sol.status}", int(sol.iterations))
        if self.solver == "qpalm":
            import qpalm
            data = qpalm.Data(n, A.shape[0])
            data.Q, data.q, data.A = self.P_sym, q, A.tocsc()
            data.bmin, data.bmax = np.maximum(l, -1e20), np.minimum(u, 1e20)
            s = qpalm.Settings()
            s.eps_abs = s.eps_rel = TOL
            s.verbose = 0
            solver = qpalm.Solver(data, s)
            if self._state is not None:
                solver.warm_start(*self._state)
            solver.solve()
            info = solver.info
            ok = info.status_val == 1   # QPALM_SOLVED
            if ok:
                self._state = (np.array(solver.solution.x), np.array(solver.solution.y))
            return (np.array(solver.solution.x) if ok else None, True, f"qpalm {info.status}",
                    int(info.iter))
        import proxsuite

        from districtfr.core.native import quiet_exit_leak_reports
        quiet_exit_leak_reports()
        qp = proxsuite.proxqp.sparse.QP(n, len(eq), len(h))
        qp.settings.eps_abs, qp.settings.eps_rel = TOL, 0.0
        qp.init(self.P_sym, q, Aeq.tocsc(), beq, G.tocsc(), np.full(len(h), -1e20), h)
        qp.solve()
        ok = qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        return (np.array(qp.results.x) if ok else None, True, f"proxsuite {qp.results.info.status}",
                int(qp.results.info.iter))

    def solve(self) -> RawSolution:
        p = self.problem
        dm = p.datamap
        t0 = time.perf_counter()
        q, Ax, l, u = dm.data(p.data)
        A = sp.csc_matrix((Ax, dm.A_indices, dm.A_indptr), shape=dm.A_shape)
        t1 = time.perf_counter()
        x, accurate, status, iters = self._solve(q, A, l, u)
        t2 = time.perf_counter()
        if x is None or not np.all(np.isfinite(x)):
            return RawSolution(False, False, None, status, iters, np.nan, t1 - t0, t2 - t1, 0.0)
        plan = p.plan_from_x(x)
        t3 = time.perf_counter()
        return RawSolution(True, accurate, plan, status, iters, dm.objective(x, q), t1 - t0, t2 - t1,
                           t3 - t2)

