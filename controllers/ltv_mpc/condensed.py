"""The condensed QP: the predicted states eliminated, solved by a dense solver (DAQP by default).

Fed from the tabulated data map (:mod:`.datamap`) of the one CVXPY problem, so every term —
built-in or the user's — is condensed without code of its own:

* the QP in CVXPY's form is ``min ½xᵀPx + qᵀx  s.t.  A_eq x = b,  A_in x ≤ u_in`` with x every
  variable (v, z, w, the band slack, the auxiliaries ``sum_squares`` adds) and (q, A, b, u) affine in
  the Parameter values θ;
* the **independent** variables y are the set-points v and every variable that appears in no
  equality row (the band slack, a term's own slack); all others are **dependent**. The equality
  rows must determine the dependent variables (as many rows as dependent variables, a regular
  block); their block-triangular order is found once from the sparsity (for this problem every
  block is 1×1: z and w follow the prediction stage by stage), so the elimination
  x_D = A_D⁻¹ (b − A_I y) is a symbolic forward substitution. Rows whose coefficients do not depend
  on θ (z's dynamics, the cost's auxiliary definitions) fold into constants when the condensing
  function is built; only θ-dependent rows (w's LTV dynamics, a term's Parameters) cost work per step;
* with x = T y + t: H = TᵀPT (constant here: P weights only z, v and the auxiliaries, which do not
  depend on θ), f = Tᵀ(Pt + q), C = A_in T, b_C = u_in − A_in t — for the Fig. 6 problem 15
  variables (10 set-points, 5 slacks) and 35 rows (20 half-plane, 10 band, 5 slack ≥ 0) instead of
  148 variables and 168 rows.

The condensing function is one CasADi function of θ, generated as C and compiled once (cached like
the linearization), evaluated on preallocated buffers (:class:`Condenser`).

The slack has no quadratic cost (an exact L1 penalty): H is only positive semidefinite. DAQP then
runs with automatic proximal regularization (``eps_prox = -1``: it regularizes only when its
Cholesky factorization meets a zero pivot, and iterates the proximal point to the exact optimum),
which keeps the L1 weight exactly as written.

Back-ends (``qp_path = "condensed"``, ``qp_solver`` one of :data:`CONDENSED_SOLVERS`): ``daqp``
(dual active set, warm-started with the previous active set; the default), ``proxsuite`` (dense
ProxQP, warm-started from the previous primal-dual solution), ``piqp`` (dense interior point),
``clarabel`` (interior point, the condensed QP as sparse data), ``osqp`` (ADMM with polishing on the
condensed QP, warm-started). A failed solve falls back to the direct OSQP path (the problem does
that, :class:`~districtfr.controllers.ltv_mpc.problem.MPCProblem`), and is recorded.
"""
from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from districtfr.core.errors import InputError
from districtfr.core.native import BufferFunction, compile_function

from .backends import Backend, RawSolution, require_solver
from .solvers import CONDENSED_SOLVERS, resolve

#: dense solvers of the condensed QP selectable by ``qp_solver``

#: DAQP settings: automatic proximal regularization for the slack's zero curvature; its default
#: primal/dual tolerances (1e-6 / 1e-12) are on the active-set logic, the solution of the final
#: active set is exact to round-off
DAQP_SETTINGS = {"eps_prox": -1, "iter_limit": 1000}


class CondensingError(InputError):
    """The problem cannot be condensed: its equality rows do not determine the dependent variables
    (the message says how many rows and variables there are)."""


class Condenser:
    """The condensing map θ ↦ (f, C, b_C[, H]) and the expansion y ↦ x of ``problem``'s QP.

    Attributes: ``n_y`` condensed variables, ``m_in`` condensed rows, ``cols_y`` their columns in x,
    ``H`` (n_y, n_y) (constant if ``H_constant``, else this step's), ``compiled`` whether the
    function runs as generated C. After :meth:`__call__`: ``f``, ``C`` (m_in, n_y), ``bC``,
    ``T`` (n, n_y), ``t`` (n,) (views of the output buffers, valid until the next call).
    """

    def __init__(self, problem: Any, compiled: bool = True) -> None:
        dm = problem.datamap
        self.problem, self.dm = problem, dm
        n, m, nq, nA = dm.n, dm.m, dm.nq, dm.nA
        l0 = dm.d[nq + nA:nq + nA + m]
        eq = np.isfinite(l0)           # CVXPY's OSQP form: equality rows have l = u, the others l = -inf
        pattern = sp.csc_matrix((np.ones(nA), dm.A_indices, dm.A_indptr), shape=dm.A_shape)
        in_eq = np.asarray(abs(pattern[eq]).sum(axis=0)).ravel() > 0
        a, b, _ = problem._plan_slices["v"]
        indep = set(range(a, b)) | set(np.flatnonzero(~in_eq).tolist())
        cols_y = sorted(indep)
        cols_d = [j for j in range(n) if j not in indep]
        eq_rows, in_rows = np.flatnonzero(eq).tolist(), np.flatnonzero(~eq).tolist()
        if len(cols_d) != len(eq_rows):
            raise CondensingError(f"cannot condense: {len(eq_rows)} equality rows for {len(cols_d)} "
                                  "dependent variables (a term's equality constraints must define "
                                  "its variables)")
        self.cols_y, self.n_y = cols_y, len(cols_y)

        th = ca.SX.sym("theta", dm.theta.size)
        vec = ca.DM(dm.d) + ca.mtimes(ca.DM(sp.csc_matrix(dm.M)), th)
        q, Ax, u = vec[:nq], vec[nq:nq + nA], vec[nq + nA + m:]
        A = ca.SX(ca.Sparsity(m, n, dm.A_indptr.tolist(), dm.A_indices.tolist()), Ax)
        A_D, A_I, b_eq = A[eq_rows, cols_d], A[eq_rows, cols_y], u[eq_rows]
        if ca.sprank(A_D.sparsity()) < len(cols_d):
            raise CondensingError("cannot condense: the equality rows are structurally singular in the "
                                  "dependent variables")
        # symbolic sparse solve (block-triangular order; here a forward substitution)
        X = ca.solve(A_D, ca.horzcat(-A_I, b_eq))
        T, t = ca.SX(n, self.n_y), ca.SX(n, 1)
        for k, j in enumerate(cols_y):
            T[j, k] = 1.0
        T[cols_d, :] = X[:, :self.n_y]
        t[cols_d] = X[:, self.n_y]
        P = ca.DM(sp.csc_matrix(dm.P_full))
        H = ca.mtimes([T.T, P, T])
        f = ca.mtimes(T.T, ca.mtimes(P, t) + q)
        A_in = A[in_rows, :]
        C = ca.mtimes(A_in, T)
        bC = u[in_rows] - ca.mtimes(A_in, t)
        keep = [i for i in range(len(in_rows)) if C[i, :].nnz() > 0]
        if len(keep) < len(in_rows):
            raise CondensingError("cannot condense: an inequality row involves only dependent "
                                  "variables that the equalities fix (it cannot be acted on)")
        self.m_in = len(in_rows)
        self.H_constant = bool(H.is_constant())
        # the cost's constant in y: ½tᵀPt + qᵀt, so that ½yᵀHy + fᵀy + c0 is the cost as
        # problem.value reports it
        c0 = 0.5 * ca.mtimes([t.T, P, t]) + ca.mtimes(q.T, t)
        outs = [ca.densify(f), ca.densify(C), ca.densify(bC), ca.densify(T), ca.densify(t),
                ca.densify(c0)]
        if self.H_constant:
            self.H = np.array(ca.DM(H), dtype=float)
        else:
            self.H = None
            outs.append(ca.densify(H))
        fun = ca.Function("ltv_condense", [th], outs)
        self.compiled = False
        if compiled:
            cf = compile_function(fun, kind="ltv_mpc")
            self.compiled = cf is not fun
            fun = cf
        self._call = BufferFunction(fun)
        self._theta = self._call.inputs[0]
        o = self._call.outputs
        ny, mi = self.n_y, self.m_in
        # CasADi stores dense outputs column-major
        self.f, self.bC, self.t, self._c0 = o[0], o[2], o[4], o[5]
        self.C = o[1].reshape((ny, mi)).T
        self.T = o[3].reshape((ny, n)).T
        self._H_out = o[6].reshape((ny, ny)).T if not self.H_constant else None

    def __call__(self, theta: np.ndarray) -> None:
        self._theta[:] = theta
        self._call.call()
        if self._H_out is not None:
            self.H = self._H_out

    def objective(self, y: np.ndarray) -> float:
        """½yᵀHy + fᵀy + c0: the cost at x = T y + t, as ``problem.value`` reports it."""
        return float(0.5 * y @ (self.H @ y) + self.f @ y + self._c0[0])

    def expand(self, y: np.ndarray) -> np.ndarray:
        """x = T y + t (all of the data map's variables)."""
        return self.T @ y + self.t


# ---------------------------------------------------------------------------------- solvers
class _DenseSolver:
    """One dense QP solver on min ½yᵀHy + fᵀy s.t. C y ≤ b (warm-started where it allows)."""

    name = "?"

    def __init__(self, settings: dict) -> None:
        self.settings = dict(settings)

    def solve(self, H, f, C, b) -> tuple[np.ndarray | None, bool, str, int]:  # pragma: no cover
        """(y or None, accurate, status text, iterations)."""
        raise NotImplementedError


class _DAQP(_DenseSolver):
    name = "daqp"

    def __init__(self, settings):
        super().__init__({**DAQP_SETTINGS, **settings})
        self._model = None
        self._blower = None

    def solve(self, H, f, C, b):
        import daqp
        if self._model is None:
            self._model = daqp.Model()
            self._blower = np.full(b.shape, -1e30)
            flag, _ = self._model.setup(np.ascontiguousarray(H), f.copy(), np.ascontiguousarray(C),
                                        b.copy(), self._blower)
            if flag < 0:
                self._model = None
                return None, False, f"daqp setup exitflag {flag}", 0
            self._model.settings = self.settings
        else:
            # H stays (constant); the active set of the previous solve is the warm start
            flag = self._model.update(f=f, A=np.ascontiguousarray(C), bupper=b)
            if flag < 0:
                self._model = None
                return None, False, f"daqp update exitflag {flag}", 0
        y, _, flag, info = self._model.solve()
        iters = int(info.get("iterations", 0))
        if flag < 1:
            self._model = None   # set up anew next time (no warm start from a failed state)
            return None, False, f"daqp exitflag {flag}", iters
        return np.array(y), flag == 1, "daqp optimal" if flag == 1 else f"daqp exitflag {flag}", iters


class _ProxSuite(_DenseSolver):
    name = "proxsuite"

    def __init__(self, settings):
        super().__init__({"eps_abs": 1e-10, "eps_rel": 0.0, **settings})
        self._qp = None

    def solve(self, H, f, C, b):
        import proxsuite

        from districtfr.core.native import quiet_exit_leak_reports
        quiet_exit_leak_reports()
        ny, m = H.shape[0], C.shape[0]
        lo = np.full(m, -1e20)
        if self._qp is None:
            self._qp = proxsuite.proxqp.dense.QP(ny, 0, m)
            self._qp.settings.eps_abs = self.settings["eps_abs"]
            self._qp.settings.eps_rel = self.settings["eps_rel"]
            self._qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp.init(H, f, None, None, C, lo, b)
        else:
            self._qp.update(H=None, g=f, A=None, b=None, C=C, l=lo, u=b)
        self._qp.solve()
        info = self._qp.results.info
        ok = info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        if not ok:
            self._qp = None
            return None, False, f"proxsuite {info.status}", int(info.iter)
        return np.array(self._qp.results.x), True, "proxsuite solved", int(info.iter)


class _PIQP(_DenseSolver):
    name = "piqp"

    def __init__(self, settings):
        super().__init__({"eps_abs": 1e-10, "eps_rel": 1e-10, **settings})
        self._s = None

    def solve(self, H, f, C, b):
        import piqp
        ny = H.shape[0]
        s = piqp.DenseSolver()
        s.settings.eps_abs, s.settings.eps_rel = self.settings["eps_abs"], self.settings["eps_rel"]
        s.setup(H, f, None, None, C, np.full(C.shape[0], -np.inf), b, np.full(ny, -np.inf),
                np.full(ny, np.inf))
        st = s.solve()
        ok = st == piqp.PIQP_SOLVED
        if not ok:
            return None, False, f"piqp {st}", int(s.result.info.iter)
        return np.array(s.result.x), True, "piqp solved", int(s.result.info.iter)


class _Clarabel(_DenseSolver):
    name = "clarabel"

    def __init__(self, settings):
        super().__init__({"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, **settings})

    def solve(self, H, f, C, b):
        import clarabel
        st = clarabel.DefaultSettings()
        st.verbose = False
        for k, v in self.settings.items():
            setattr(st, k, v)
        sol = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(H)).tocsc(), f, sp.csc_matrix(C), b,
                                     [clarabel.NonnegativeConeT(C.shape[0])], st).solve()
        ok = str(sol.status) == "Solved"
        if not ok:
            return None, False, f"clarabel {sol.status}", int(sol.iterations)
        return np.array(sol.x), True, "clarabel solved", int(sol.iterations)


class _OSQPCondensed(_DenseSolver):
    name = "osqp"

    def __init__(self, settings):
        super().__init__({"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 20000, "polishing": True,
                          "adaptive_rho_tolerance": 2.0, "verbose": False, **settings})
        self._s = None
        self._pat = None

    def solve(self, H, f, C, b):
        import osqp
        m = C.shape[0]
        lo = np.full(m, -1e30)
        Cs = sp.csc_matrix(np.where(self._pat, C, 0.0)) if self._pat is not None else None
        if self._s is None or Cs is None or Cs.nnz != self._nnz:
            self._pat = C != 0
            Cs = sp.csc_matrix(C)
            self._nnz = Cs.nnz
            self._s = osqp.OSQP()
            self._s.setup(sp.triu(sp.csc_matrix(H)).tocsc(), f, Cs, lo, b, **self.settings)
        else:
            self._s.update(q=f, l=lo, u=b, Ax=Cs.data)
        res = self._s.solve(raise_error=False)
        sv = int(res.info.status_val)
        if sv not in (1, 2) or res.x is None or not np.all(np.isfinite(res.x)):
            return None, False, f"osqp {res.info.status}", int(res.info.iter)
        return np.array(res.x), sv == 1, f"osqp {res.info.status}", int(res.info.iter)


class CondensedBackend(Backend):
    """The condensed QP solved by ``problem.settings.qp_solver`` (module docstring)."""

    name = "condensed"
    retry_on_direct = True

    def __init__(self, problem: Any) -> None:
        super().__init__(problem)
        st = problem.settings
        solver = st.qp_solver or "daqp"
        if solver not in CONDENSED_SOLVERS:
            raise ValueError(f"qp_solver on the condensed path must be one of {tuple(CONDENSED_SOLVERS)}, "
                             f"got {solver!r}")
        require_solver(solver, f"qp_solver {solver!r}")
        self.condenser = Condenser(problem, compiled=st.compiled_condensing)
        self.solver = resolve(CONDENSED_SOLVERS[solver])(dict(st.solver_settings or {}))
        self.name = f"condensed/{solver}"

    def solve(self) -> RawSolution:
        p, cd = self.problem, self.condenser
        t0 = time.perf_counter()
        cd(p.datamap.fill(p.data))
        t1 = time.perf_counter()
        if cd.m_in:
            y, accurate, status, iters = self.solver.solve(cd.H, cd.f, cd.C, cd.bC)
        else:   # no inequality rows left (no band, no limits): H y = −f (H > 0 then: R > 0)
            try:
                y, accurate, status, iters = -np.linalg.solve(cd.H, cd.f), True, "unconstrained", 0
            except np.linalg.LinAlgError as exc:
                y, accurate, status, iters = None, False, f"unconstrained: {exc}", 0
        t2 = time.perf_counter()
        if y is None or not np.all(np.isfinite(y)):
            return RawSolution(False, False, None, status, iters, np.nan, t1 - t0, t2 - t1, 0.0)
        x = cd.expand(y)
        plan = p.plan_from_x(x)
        obj = cd.objective(y)
        t3 = time.perf_counter()
        return RawSolution(True, accurate, plan, status, iters, obj, t1 - t0, t2 - t1, t3 - t2)

