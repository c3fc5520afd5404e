"""The QP's data as an affine function of its Parameter values (CVXPY's DPP map, tabulated once).

Under DPP, the data CVXPY hands a QP solver — q, the entries of A, l, u of

    min ½xᵀPx + qᵀx  s.t.  l ≤ Ax ≤ u       (x: all of CVXPY's variables, its auxiliaries included)

— is affine in the stacked Parameter values θ. Probing CVXPY's own map at θ = 0 and at the unit
vectors gives it exactly; with it one step's data costs one sparse product (≈ 0.25 ms instead of
≈ 1.5 ms through ``get_problem_data``/``unpack_results``), A keeps one fixed sparsity pattern
(structural zeros stored, so a solver's matrix update never changes length), and the variables are
read from their columns of the solution vector. P must not depend on a Parameter (it is constant).

Every solving path that does not go through ``problem.solve`` reads the QP from here, so any term
(built-in or the user's, with its own Parameters) reaches every such path without further code.

Tabulating probes CVXPY once per Parameter entry (≈ 400 calls, ≈ 2 s for the N = 5 problem). The map
is kept on disk (``districtfr.core.cache``, kind ``datamap``: private, hash-recorded, atomic), keyed by
the problem's full QP data at two random Parameter values (which every probe-built map needs anyway
for A's pattern); a copy is used only if it reproduces the data at both of them (to 1e-9 of their
scale), so a later build of the same problem costs the two probes.
"""
from __future__ import annotations

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from ..tracking import NV, NW, NZ


def cvxpy_osqp_data(problem: cp.Problem):
    """OSQP-form data (P upper triangle, q, A, l, u, CVXPY's parameter program) at the current values."""
    data, chain, inv = problem.get_problem_data(cp.OSQP, enforce_dpp=True)
    A = sp.vstack([data["A"], data["F"]]).tocsc()
    u = np.concatenate((data["b"], data["G"]))
    l = np.concatenate([data["b"], -np.inf * np.ones(data["G"].shape)])
    Pt = sp.triu(data["P"], format="csc")
    return Pt, np.asarray(data["q"], float), A, l, u, data[cp.settings.PARAM_PROB]


class DataMap:
    """The tabulated map θ ↦ (q, A values, l, u) of ``problem`` (built once, :meth:`__init__`).

    ``own`` maps the names of the problem's built-in Parameters (those filled from
    :class:`~districtfr.controllers.ltv_mpc.problem.StageData` by :meth:`fill`) to the Parameters; any other
    Parameter (a term's own) contributes its current ``value`` at every :meth:`fill`.

    Attributes: ``theta`` the θ buffer (reused every step); ``Pt`` P's upper triangle (csc, int32
    indices), ``P_full`` the symmetric P (csr); ``A_indices``, ``A_indptr``, ``A_shape`` the fixed
    pattern of A (csc); ``n`` variables, ``m`` rows, ``nq``, ``nA``; ``var_cols`` each CVXPY variable's
    first column in x (CVXPY stacks variables column-major); ``FG`` the (N, 4, 15) view of this
    step's [F_z,l F_w,l G_w,l].
    """

    def __init__(self, problem: cp.Problem, own: dict[str, cp.Parameter], n_stages: int) -> None:
        self.problem, self.N = problem, int(n_stages)
        params = problem.parameters()
        saved = [p.value for p in params]
        sizes = [int(np.prod(p.shape)) for p in params]
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        names = {id(p): name for name, p in own.items()}
        theta_names = [names.get(id(p)) for p in params]
        n_theta = int(offs[-1])
        rng = np.random.default_rng(0)

        def assign(theta):
            for p, a, b in zip(params, offs[:-1], offs[1:]):
                p.value = theta[a:b].reshape(p.shape) if p.shape else float(theta[a])

        # sparsity pattern of A: union over two generic (random) parameter values
        pats, probes = [], []
        for _ in range(2):
            theta_r = rng.standard_normal(n_theta)
            assign(theta_r)
            Pt, q, A, l, u, prog = cvxpy_osqp_data(problem)
            pats.append(sp.csc_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape))
            probes.append((theta_r, Pt, q, A.tocsc(), l, u))
        pattern = (pats[0] + pats[1]).tocsc()
        pattern.sort_indices()
        m, n = pattern.shape
        index = -np.ones((m, n), dtype=np.int64)
        rows = pattern.indices
        cols = np.repeat(np.arange(n), np.diff(pattern.indptr))
        index[rows, cols] = np.arange(pattern.nnz)

        def on_pattern(A):
            A = A.tocoo()
            k = index[A.row, A.col]
            if np.any(k < 0):
                raise RuntimeError("CVXPY's constraint matrix left its generic sparsity pattern")
            out = np.zeros(pattern.nnz)
            np.add.at(out, k, A.data)
            return out

        def vector(theta):
            assign(theta)
            Pt, q, A, l, u, prog = cvxpy_osqp_data(problem)
            return Pt, np.concatenate([q, on_pattern(A), l, u]), prog

        # the probes at the random values key the on-disk copy of the map (and check it)
        key = _map_key(probes, pattern, sizes, [(v.name(), v.shape, int(prog.var_id_to_col[v.id]))
                                               for v in problem.variables() if v.id in prog.var_id_to_col])
        cached = _load_map(key, pattern, probes, on_pattern)
        if cached is not None and _same_csc(probes[0][1], probes[1][1]):
            Pt0, d0, M = probes[0][1], cached[0], cached[1]
        else:
            Pt0, d0, prog0 = vector(np.zeros(n_theta))
            cols_ = []
            for i in range(n_theta):
                e = np.zeros(n_theta)
                e[i] = 1.0
                Pt, di, _ = vector(e)
                if Pt.nnz != Pt0.nnz or np.max(np.abs(Pt.data - Pt0.data), initial=0.0) > 0:
                    raise RuntimeError("the QP's Hessian depends on a Parameter (not supported)")
                with np.errstate(invalid="ignore"):
                    col = np.where(np.isfinite(d0), di - d0, 0.0)
                cols_.append(sp.csc_matrix(col.reshape(-1, 1)))
            M = sp.hstack(cols_).tocsr() if cols_ else sp.csr_matrix((len(d0), 0))
            _store_map(key, d0, M)
        #: whether the map came from the on-disk cache (checked against this problem's probes)
        self.from_cache = cached is not None and _same_csc(probes[0][1], probes[1][1])
        for p, v in zip(params, saved):
            p.value = v
        # θ buffer with a view per Parameter (C order, as CVXPY ravels values); see fill
        self.theta = np.zeros(n_theta)
        self.own_views, self.ext_views = [], []
        self.FG = None
        for p, name, a, b in zip(params, theta_names, offs[:-1], offs[1:]):
            shape = (self.N, NW, NZ + NW + NV) if name == "FG" else p.shape
            view = self.theta[a:b].reshape(shape)
            if name is not None:
                self.own_views.append((name, view))
            else:
                self.ext_views.append((p, view))
            if name == "FG":
                self.FG = view
        self.theta_offsets = {(names.get(id(p)) or p.name()): (int(a), int(b))
                              for p, a, b in zip(params, offs[:-1], offs[1:])}
        self.filled_for = None
        self.M = M
        self.d = d0
        self.nq, self.nA = len(probes[0][2]), pattern.nnz
        self.Pt = sp.csc_matrix((Pt0.data, Pt0.indices.astype(np.int32), Pt0.indptr.astype(np.int32)),
                                shape=Pt0.shape)
        # the whole symmetric P (OSQP takes its upper triangle), for the objective value
        self.P_full = (self.Pt + self.Pt.T - sp.diags(self.Pt.diagonal())).tocsr()
        self.A_indices = pattern.indices.astype(np.int32)
        self.A_indptr = pattern.indptr.astype(np.int32)
        self.A_shape = pattern.shape
        self.m, self.n = pattern.shape
        self.var_cols = {}
        for var in problem.variables():
            if var.id not in prog.var_id_to_col:
                raise RuntimeError(f"variable {var.name()} was substituted by CVXPY; "
                                   "use constraints instead of variable attributes")
            self.var_cols[var.id] = int(prog.var_id_to_col[var.id])

    def slice_of(self, var: cp.Variable) -> tuple[int, int, tuple]:
        """(first column, end column, shape) of ``var`` in the solution vector."""
        a = self.var_cols[var.id]
        return a, a + var.size, var.shape

    def fill(self, d) -> np.ndarray:
        """θ (the Parameter values stacked in CVXPY's order, each raveled in C order) from the
        :class:`~districtfr.controllers.ltv_mpc.problem.StageData` ``d``; other Parameters (terms') contribute
        their current values. Shapes are checked here, as CVXPY's value setter would.

        θ is written in place into one buffer (its slices are views shaped like the Parameters, ``FG``
        as (N, 4, 15) so F_z, F_w, G_w are copied in without building the stacked matrix first); the
        buffer is reused by the next step, so the returned array is only valid until then.
        """
        N = self.N
        for name, view in self.own_views:
            if name == "FG":
                for key, arr, a, b in (("Fz", d.Fz, 0, NZ), ("Fw", d.Fw, NZ, NZ + NW),
                                       ("Gw", d.Gw, NZ + NW, NZ + NW + NV)):
                    if getattr(arr, "shape", None) != (N, NW, b - a) and np.shape(arr) != (N, NW, b - a):
                        raise ValueError(f"StageData.{key} has shape {np.shape(arr)}, "
                                         f"the QP's Parameter {(N, NW, b - a)}")
                    view[:, :, a:b] = arr
                continue
            val = getattr(d, name)
            if getattr(val, "shape", None) != view.shape and np.shape(val) != view.shape:
                raise ValueError(f"StageData.{name} has shape {np.shape(val)}, "
                                 f"the QP's Parameter {view.shape}")
            view[...] = val
        for p, view in self.ext_views:
            if p.value is None:
                raise ValueError(f"Parameter {p.name()} of a term has no value")
            view[...] = np.reshape(p.value, view.shape)
        self.filled_for = d
        return self.theta

    def stage_FG(self, d) -> np.ndarray:
        """[F_z,l F_w,l G_w,l] (N, 4, 15) of ``d`` (from θ, filled if not yet for ``d``)."""
        if self.filled_for is not d:
            self.fill(d)
        return self.FG

    def data(self, d):
        """(q, A's values on the fixed pattern, l, u) at ``d``'s θ: one sparse product."""
        vec = self.d + self.M @ self.fill(d)
        nq, nA, m = self.nq, self.nA, self.m
        return vec[:nq], vec[nq:nq + nA], vec[nq + nA:nq + nA + m], vec[nq + nA + m:]

    def objective(self, x: np.ndarray, q: np.ndarray) -> float:
        """½xᵀPx + qᵀx over all of CVXPY's variables (its auxiliaries included), i.e. the cost
        without CVXPY's constant offset, which the built-in terms do not have: it equals
        ``problem.value``, what the CVXPY path reports."""
        return float(0.5 * x @ (self.P_full @ x) + q @ x)


# ----------------------------------------------------------------------------- on-disk copy
#: cache subdirectory of the tabulated maps (``districtfr.core.cache``: private, hash-recorded)
CACHE_KIND = "datamap"


def _map_key(probes, pattern, sizes, variables) -> str:
    """sha256 of what the map is a function of, as seen from outside: CVXPY's version, the
    Parameter sizes, the variables' names, shapes and columns, A's pattern, and the full QP data at
    the two random Parameter values (every constant of the problem shows in them)."""
    import hashlib

    h = hashlib.sha256()
    h.update(f"datamap-1 cvxpy {cp.__version__} sizes {list(sizes)} vars {variables}".encode())
    h.update(np.asarray(pattern.indices, np.int64).tobytes() + np.asarray(pattern.indptr, np.int64).tobytes())
    h.update(repr(pattern.shape).encode())
    for theta, Pt, q, A, l, u in probes:
        for a in (theta, Pt.data, Pt.indices, Pt.indptr, q, A.data, A.indices, A.indptr, l, u):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _same_csc(a, b) -> bool:
    return (a.shape == b.shape and np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
            and np.array_equal(a.data, b.data))


def _cache_name(key: str) -> str:
    return f"datamap_{key[:32]}.npz"


def _load_map(key, pattern, probes, on_pattern):
    """(d, M) from the on-disk copy for ``key``, if there is one and it reproduces both probes
    (to 1e-9 of their scale, infinities in the same places); else None."""
    import warnings

    from districtfr.core.cache import CacheError, load_data

    try:
        path = load_data(CACHE_KIND, _cache_name(key))
    except (CacheError, OSError):
        return None     # an untrusted or unusable cache directory: tabulate afresh
    if path is None:
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            d = np.array(z["d"], dtype=float)
            M = sp.csr_matrix((z["M_data"], z["M_indices"], z["M_indptr"]), shape=tuple(z["M_shape"]))
    except Exception:   # an unreadable entry is rebuilt (and overwritten)
        return None
    ok = M.shape[0] == len(d)
    for theta, _Pt, q, A, l, u in probes if ok else ():
        want = np.concatenate([q, on_pattern(A), l, u])
        if M.shape != (len(want), len(theta)):
            ok = False
            break
        with np.errstate(invalid="ignore"):
            got = d + M @ theta
        fin = np.isfinite(want)
        if not np.array_equal(fin, np.isfinite(d)) or np.any(want[~fin] != d[~fin]):
            ok = False
            break
        scale = 1.0 + np.max(np.abs(want[fin]), initial=0.0)
        if np.max(np.abs(got[fin] - want[fin]), initial=0.0) > 1e-9 * scale:
            ok = False
            break
    if not ok:
        warnings.warn(f"QP data map cache: {path.name} does not reproduce this problem's data; "
                      "tabulating it again", RuntimeWarning, stacklevel=3)
        return None
    return d, M


def _store_map(key, d, M) -> None:
    from districtfr.core.cache import CacheError, store_data

    M = sp.csr_matrix(M)

    def write(fh):
        np.savez(fh, d=d, M_data=M.data, M_indices=M.indices, M_indptr=M.indptr,
                 M_shape=np.array(M.shape, dtype=np.int64))
    try:
        store_data(CACHE_KIND, _cache_name(key), write)
    except (CacheError, OSError):   # (the cache is an optimization: never an error)
        pass
