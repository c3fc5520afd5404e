"""The LTV-MPC quadratic program (paper Eq. (14)): the prediction model plus a list of named terms.

Decision variables (shapes; units are the model's scaled units unless named):

* ``v`` (N, 2) set-points v̂[k+l|k], l = 0…N−1 (y1 in p.u. of P_base, y2 in units of Q_r);
* ``z`` (N+1, 9) predicted ξ, ``w`` (N+1, 4) predicted internal state;
* ``slack`` (N,) pressure-band violation [kPa] at l = 1…N (made by the soft ``pressure_band`` term).

Problem (paper Eq. (9) and (14), with corrections of the authors' formulation, e.g. the softened band;
see ``soft_band`` and ``authors_input_weight_sign`` of :class:`QPSettings`)::

    min  Σ_{l=1}^{N−1} ‖z_l − z_d,l‖²_{Q_z} + ‖z_N − z_d,N‖²_{P_z} + Σ_{l=0}^{N−1} ‖v_l − v_d,l‖²_R + ρ Σ_l s_l
    s.t. z_0 = z_k, w_0 = w_k,
         z_{l+1} = F z_l + G v_l                                 (Eq. (6a))
         w_{l+1} = F_z,l z_l + F_w,l w_l + G_w,l v_l + w̃_{l+1}     (Eq. (14d))
         a_j·ξ₁,l + b_j·y2_MJ/s(ξ₆,l) ≤ c_j, every input-limit half-plane j, l = 1…N   (Eq. (14e))
         w4_lo − κ s_l ≤ w_4,l ≤ w4_hi + κ s_l,  s_l ≥ 0, l = 1…N  (Eq. (14f), softened)

The prediction model (the first three rows) is the problem's own; everything else is a **term**
(:mod:`districtfr.controllers.terms`), in this order: ``tracking``, ``terminal``, ``input`` (the three cost sums),
``input_limits`` (Eq. (14e)), ``pressure_band`` (Eq. (14f) with ρ Σ s_l), then the user's terms — the
``extra_constraints`` and ``extra_cost`` hooks (callables receiving :class:`MPCVariables`, e.g.
``extra_constraints=[lambda m: [m.y2_mjps >= 1.0]]``) and ``terms`` (:class:`districtfr.controllers.terms.Term`,
e.g. ``make_term("min_heat_flow", {"floor_mjps": 1.0})``). Terms may create their own Parameters
(updated per step with :meth:`MPCProblem.set_parameter`); the problem must stay DPP (checked when it
is built). The l = 0 state term of the paper's sum is a constant and is left out. κ converts kPa to
w4 units, ρ is the L1 exact-penalty weight per kPa. Costs are ``sum_squares`` of constant factors
times affine expressions of Parameters (DPP fast path; ``quad_form`` with Parameters silently leaves it).

Solving paths (``QPSettings.qp_path``): back-ends behind one interface (:mod:`.backends`), one
formulation — ``"condensed"`` (default: the predicted states eliminated, DAQP with a warm active
set, :mod:`.condensed`; a failed solve is repeated on the direct path and recorded), ``"direct"``
(OSQP on the tabulated DPP data map, :mod:`.datamap`), ``"cvxpy"`` (``problem.solve``) and
``"sparse"`` (the full QP on a sparse solver, :mod:`.sparse`). On every path the returned plan is
verified against this step's
numbers (:mod:`.verify`) before it is used; a plan that fails is reported ``stale`` and the
controller falls back.

The CVXPY Parameters and Variables are written lazily: the direct path needs neither (CVXPY
validates every value it is given, ≈ 70 µs an assignment, more than OSQP's solve), so this step's
numbers and the solution are written into them when :attr:`MPCProblem.problem`,
:attr:`~MPCProblem.vars` or :attr:`~MPCProblem.params` is read, and before constraints of terms
without their own residual are verified. ``MPCProblem.problem`` stays an ordinary CVXPY problem
(``problem.solve(...)`` works on it, e.g. as a cross-check).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import cvxpy as cp
import numpy as np

from districtfr.controllers.terms import Term, TermParts, as_terms, make_term
from districtfr.controllers.tracking import NV, NW, NZ, default_penalty_per_kpa  # noqa: F401  (re-export)

from .backends import OSQPDirect, QPDataLengthError  # noqa: F401  (re-export)
from .datamap import DataMap
from .solvers import QP_PATHS, resolve
from .verify import Plan, PlanVerifier

#: the selectable solving paths of :class:`MPCProblem` (one CVXPY formulation)

CostTerm = Callable[["MPCVariables"], cp.Expression]
ConstraintTerm = Callable[["MPCVariables"], Sequence[cp.Constraint]]


@dataclass(frozen=True)
class Units:
    """Conversions between the QP's scaled units and physical ones.

    ``q_unit_mjps`` MJ/s per scaled heat-flow unit (Q_r / 1e6); ``base_mw`` MW per p.u.;
    ``p_r_pa`` Pa per scaled pressure unit; ``p_origin_pa`` pressure at scaled 0 [Pa].
    """

    q_unit_mjps: float
    base_mw: float
    p_r_pa: float
    p_origin_pa: float

    def w4_of_kpa(self, kpa):
        """w4 = p̃₁ + p̃₂ = 2·(mean pressure − origin)/p_r for a mean pressure in kPa."""
        return 2.0 * (np.asarray(kpa) * 1e3 - self.p_origin_pa) / self.p_r_pa

    def kpa_of_w4(self, w4):
        return (self.p_origin_pa + self.p_r_pa * np.asarray(w4) / 2.0) / 1e3

    @property
    def w4_per_kpa(self) -> float:
        return 2.0e3 / self.p_r_pa


@dataclass
class MPCVariables:
    """What a term's QP builder sees. Variables: ``v`` (N,2), ``z`` (N+1,9), ``w`` (N+1,4),
    ``slack`` (N,) [kPa] or None (set by the soft ``pressure_band`` term). Expressions over the
    predicted instants l = 1…N: ``y1_pu``, ``y1_mw``, ``y2_mjps``, ``pressure_kpa`` (N,). ``params``
    maps names to the problem's Parameters (``z0``, ``w0``, ``zd`` (N+1,9), ``vd`` (N,2), ``FG``
    (4N, 15) = [F_z,l F_w,l G_w,l] stacked over l, ``wt`` (N,4), ``w4_band`` (2,) = (lo, hi) in w4
    units). ``parts`` the :class:`districtfr.controllers.terms.TermParts` of the terms built so far, by name.
    """

    v: cp.Variable
    z: cp.Variable
    w: cp.Variable
    slack: cp.Variable | None
    y1_pu: cp.Expression
    y1_mw: cp.Expression
    y2_mjps: cp.Expression
    pressure_kpa: cp.Expression
    params: dict[str, cp.Parameter]
    n_stages: int
    ts_s: float
    units: Units
    parts: dict[str, TermParts] = field(default_factory=dict)


@dataclass
class QPSettings:
    """Options of :class:`MPCProblem` (all keyword; the defaults are the paper's, corrected as in the module docstring).

    ``Q_z`` (9,) and ``R`` (2,) diagonal weights; ``P_z`` (9,9) the terminal weight (DARE);
    ``halfplanes`` input-limit half-planes (:class:`districtfr.models.twosite.equilibrium.HalfPlane`, y1 in p.u.,
    y2 in MJ/s); ``parametric_limits`` makes their coefficients Parameters (see
    :func:`districtfr.controllers.terms.input_limits`); ``pressure_band`` True to include the band rows;
    ``soft_band`` False for the authors' hard band; ``penalty_per_kpa`` ρ (None:
    :func:`~districtfr.controllers.tracking.default_penalty_per_kpa`); ``authors_input_weight_sign`` replaces
    ‖v − v_d‖²_R by ‖v + v_d‖²_R (their +2·v_dᵀR̄ linear term; equal up to a constant);
    ``extra_cost``, ``extra_constraints`` hook callables, ``terms`` user terms (after the hooks).
    """

    Q_z: np.ndarray
    R: np.ndarray
    P_z: np.ndarray
    halfplanes: Sequence[Any] = ()
    parametric_limits: bool = False
    pressure_band: bool = True
    soft_band: bool = True
    penalty_per_kpa: float | None = None
    authors_input_weight_sign: bool = False
    extra_cost: Sequence[CostTerm | Term] = ()
    extra_constraints: Sequence[ConstraintTerm | Term] = ()
    terms: Sequence[Term] = ()
    #: OSQP settings, the same on both paths. Measured on the Fig. 6 and Fig. 5 runs (each step's
    #: data replayed through both settings, interleaved, N = 5): a rho adaptation tolerance of 2
    #: (OSQP's default 5) lets rho follow the band's activation changes, so the 1 % of steps that
    #: needed 750–1,075 ADMM iterations need ≤ 250–475 (p99 solve 2.8 → 1.6 ms, max 5.4 → 2.7 ms),
    #: with the median (50 iterations) and the polished plans unchanged (identical to the last bit).
    #: Polishing stays on: it costs ≈ 0.1–0.15 ms a solve, and without it the plan moves by up to
    #: 6e-6 (scaled units) on these runs and 1.2e-5 MJ/s in the first move near the nominal point,
    #: above the 1e-6 the LQR-oracle tests hold the QP to (``polishing=false`` is a valid choice
    #: where that accuracy is not needed; both paths then still agree to ≈ 2e-9).
    #: ρ is re-adapted when the residuals' ratio passes 5 (OSQP's own default): the tighter 2 saved
    #: ADMM iterations on the band's activation steps but never converged (20,000 iterations) once
    #: heat_flow_range bounded y2's set-point from above while that bound was inactive.
    osqp: dict = field(default_factory=lambda: dict(eps_abs=1e-7, eps_rel=1e-7, max_iter=20000,
                                                    polishing=True, adaptive_rho_tolerance=5.0,
                                                    verbose=False))
    #: verification: a residual above verify_abs + verify_rel·|scale| rejects the plan
    verify_abs: float = 1e-4
    verify_rel: float = 1e-4
    #: the solving path (:data:`QP_PATHS`); on ``"condensed"`` the dense solver ``qp_solver``
    #: (:data:`~districtfr.controllers.ltv_mpc.condensed.CONDENSED_SOLVERS`) with ``solver_settings`` (its own
    #: options, None: the module's defaults), the condensing compiled to C (``compiled_condensing``)
    qp_path: str = "condensed"
    qp_solver: str | None = None          # None: the path's default (daqp / clarabel)
    solver_settings: dict | None = None
    compiled_condensing: bool = True
    #: a failed solve on the condensed path is repeated on the direct OSQP path (recorded in
    #: ``QPResult.fallback_from`` and ``MPCProblem.n_backend_fallbacks``)
    fallback_to_direct: bool = True


def builtin_terms(st: QPSettings) -> list[Term]:
    """The controller's own terms from its settings: tracking, terminal, input, input limits and
    (with a band) the pressure band, each made through the term registry like a user's."""
    terms = [make_term("tracking", {"Q_z": st.Q_z}), make_term("terminal", {"P_z": st.P_z}),
             make_term("input", {"R": st.R, "authors_sign": st.authors_input_weight_sign}),
             make_term("input_limits", {"halfplanes": st.halfplanes, "parametric": st.parametric_limits})]
    if st.pressure_band:
        rho = (default_penalty_per_kpa(st.Q_z) if st.penalty_per_kpa is None else st.penalty_per_kpa)
        terms.append(make_term("pressure_band", {"penalty_per_kpa": rho, "soft": st.soft_band}))
    return terms


@dataclass
class StageData:
    """This step's numbers (the QP's Parameter values). Shapes: ``z0`` (9,), ``w0`` (4,), ``zd``
    (N+1, 9), ``vd`` (N, 2), ``Fz`` (N,4,9), ``Fw`` (N,4,4), ``Gw`` (N,4,2), ``wt`` (N,4) (w̃_{l+1});
    ``w4_band`` (lo, hi) in w4 units (ignored without a band)."""

    z0: np.ndarray
    w0: np.ndarray
    zd: np.ndarray
    vd: np.ndarray
    Fz: np.ndarray
    Fw: np.ndarray
    Gw: np.ndarray
    wt: np.ndarray
    w4_band: tuple[float, float] = (-1e3, 1e3)


@dataclass
class QPResult:
    """Outcome of one solve. ``ok`` solved and verified; ``status`` 'solved' / 'solved inaccurate' /
    'solver_failed' / 'stale'; plan ``v`` (N,2), ``z``, ``w``, ``slack_kpa`` (N,) or None;
    ``residual`` the largest verification residual (scaled); ``objective`` the cost value (all
    paths report ``problem.value``'s number); ``backend`` the path that produced it; timings [s]."""

    ok: bool
    status: str
    v: np.ndarray | None
    z: np.ndarray | None
    w: np.ndarray | None
    slack_kpa: np.ndarray | None
    residual: float
    osqp_status: str
    iterations: int
    objective: float
    t_update_s: float
    t_solve_s: float
    t_unpack_s: float
    backend: str = ""
    #: the failed path's status when this result comes from the direct-OSQP fallback, else ""
    fallback_from: str = ""


class MPCProblem:
    """The QP of paper Eq. (14), built once. ``set_data`` then ``solve`` every step.

    ``terms`` (the built problem's :class:`~districtfr.controllers.terms.Term` list, in order) and
    :meth:`term` / :meth:`parts` look them up by name; :meth:`set_parameter` updates a term's
    Parameter; ``backend`` solves (:mod:`.backends`).
    """

    def __init__(self, n_stages: int, ts_s: float, F: np.ndarray, G: np.ndarray, units: Units,
                 settings: QPSettings) -> None:
        N = self.N = int(n_stages)
        if settings.qp_path not in QP_PATHS:
            raise ValueError(f"qp_path must be one of {tuple(QP_PATHS)}, got {settings.qp_path!r}")
        self.qp_path = settings.qp_path
        self.F, self.G, self.units, self.settings = np.asarray(F), np.asarray(G), units, settings
        self.halfplanes = list(settings.halfplanes)
        # Half-plane rows in the QP's units: a·ξ₁ + (b·q_unit)·ξ₆ ≤ c (ξ₆ is y2 in units of Q_r)
        self.hp_rows = np.array([[h.a, h.b * units.q_unit_mjps] for h in self.halfplanes]).reshape(-1, 2)
        self.hp_rhs = np.array([h.c for h in self.halfplanes], dtype=float)

        v = cp.Variable((N, NV), name="v")
        z = cp.Variable((N + 1, NZ), name="z")
        w = cp.Variable((N + 1, NW), name="w")
        P = {"z0": cp.Parameter(NZ, name="z0"), "w0": cp.Parameter(NW, name="w0"),
             "zd": cp.Parameter((N + 1, NZ), name="zd"), "vd": cp.Parameter((N, NV), name="vd"),
             "wt": cp.Parameter((N, NW), name="wt"),
             "w4_band": cp.Parameter(2, name="w4_band"),
             # [F_z,l F_w,l G_w,l] of all stages stacked in one Parameter (N·4, 15): one value
             # assignment per step instead of 3N (each is validated by CVXPY)
             "FG": cp.Parameter((N * NW, NZ + NW + NV), name="FzFwGw")}
        self._params = P

        # the prediction model (not a term: every term is written on top of it)
        cons = [z[0] == P["z0"], w[0] == P["w0"],
                z[1:] == z[:-1] @ self.F.T + v @ self.G.T]
        for l in range(N):
            FG = P["FG"][NW * l:NW * (l + 1)]
            cons.append(w[l + 1] == FG[:, :NZ] @ z[l] + FG[:, NZ:NZ + NW] @ w[l]
                        + FG[:, NZ + NW:] @ v[l] + P["wt"][l])

        self._vars = MPCVariables(
            v=v, z=z, w=w, slack=None, y1_pu=z[1:, 0], y1_mw=units.base_mw * z[1:, 0],
            y2_mjps=units.q_unit_mjps * z[1:, NZ - 4],
            pressure_kpa=(units.p_origin_pa + units.p_r_pa * w[1:, 3] / 2.0) / 1e3,
            params=P, n_stages=N, ts_s=float(ts_s), units=units)

        self.terms: list[Term] = (builtin_terms(settings)
                                  + as_terms(settings.extra_constraints, "constraints")
                                  + as_terms(settings.extra_cost, "cost") + list(settings.terms))
        names = [t.name for t in self.terms]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"two terms share the name(s) {', '.join(dup)}: give each a unique name")
        cost = None
        self.term_parameters: dict[str, cp.Parameter] = {}
        for t in self.terms:
            if t.qp is None:
                raise ValueError(f"term {t.name!r} has no QP builder (it is for the NMPC only)")
            parts = t.qp(self._vars)
            self._vars.parts[t.name] = parts
            cons += list(parts.constraints)
            if parts.cost is not None:
                cost = parts.cost if cost is None else cost + parts.cost
            for pname, par in parts.parameters.items():
                self.term_parameters[f"{t.name}.{pname}"] = par
        #: (per_step, term name) of the terms linearized along the nominal
        self._per_step = [(self._vars.parts[t.name].per_step, t.name)
                          for t in self.terms if self._vars.parts[t.name].per_step is not None]
        #: the constraints of the user's terms (those not built in)
        self.extra_constraints: list[cp.Constraint] = [
            c for t in self.terms if not t.builtin for c in self._vars.parts[t.name].constraints]
        self._problem = cp.Problem(cp.Minimize(cost if cost is not None else 0), cons)
        if not self._problem.is_dpp():
            raise ValueError("the MPC problem (with its terms) is not DPP: write Parameters only "
                             "in affine positions and costs as sum_squares of constant factors")
        self.data: StageData | None = None
        # lazy writes into CVXPY (direct path): this step's data / solution not yet written
        self._params_pending = False
        self._x_pending: np.ndarray | None = None
        self.datamap = DataMap(self._problem, P, N)
        self._plan_slices = {name: self.datamap.slice_of(getattr(self._vars, name))
                             for name in ("v", "z", "w", "slack") if getattr(self._vars, name) is not None}
        self.verifier = PlanVerifier(N, self.F, self.G, settings.verify_abs, settings.verify_rel,
                                     compiled=settings.compiled_condensing)
        self.backend = resolve(QP_PATHS[self.qp_path])(self)
        self._fallback_backend = None
        self.n_backend_fallbacks = 0
        self._verify_parts = None

    # ------------------------------------------------------------------ terms
    def term(self, name: str) -> Term:
        """The term named ``name`` (KeyError listing the names if there is none)."""
        for t in self.terms:
            if t.name == name:
                return t
        raise KeyError(f"no term {name!r} (terms: {', '.join(t.name for t in self.terms)})")

    def parts(self, name: str) -> TermParts:
        """What term ``name`` contributed (its cost, constraints, Parameters, variables)."""
        self.term(name)
        return self._vars.parts[name]

    def set_parameter(self, name: str, value) -> None:
        """Set a term's Parameter ``"<term>.<name>"`` (e.g. ``"input_limits.rhs"``) for the next
        solves, on every path, without rebuilding anything. (The built-in stage data go through
        :meth:`set_data`.)"""
        if name not in self.term_parameters:
            raise KeyError(f"no term Parameter {name!r} (have: {', '.join(self.term_parameters) or 'none'})")
        par = self.term_parameters[name]
        if any(par.attributes.values()):
            par.value = value       # CVXPY validates the attribute (nonneg, PSD, …)
        else:
            # a plain Parameter: CVXPY's setter would only check the shape, at ~70 µs a call (the
            # EKF moves the half-planes every step)
            arr = np.array(value, dtype=float)
            if arr.shape != par.shape:
                raise ValueError(f"Invalid dimensions {arr.shape} for Parameter {name!r} value "
                                 f"(need {par.shape})")
            par.save_value(arr)
        self.datamap.filled_for = None

    def term_step(self, lin) -> None:
        """Give every term with a ``per_step`` (:class:`districtfr.controllers.terms.TermParts`) this step's
        nominal ``lin`` and write the Parameter values it returns (no-op without such terms)."""
        if not self._per_step:
            return
        for fn, term in self._per_step:
            for pname, value in fn(lin).items():
                self.set_parameter(f"{term}.{pname}", value)

    # ------------------------------------------------------------------ CVXPY objects
    @property
    def problem(self) -> cp.Problem:
        """The CVXPY problem, with this step's Parameter values (and the last solution) written."""
        self._sync()
        return self._problem

    @property
    def cvxpy_problem(self) -> cp.Problem:
        """The CVXPY problem as it is (no pending values written; for back-ends)."""
        return self._problem

    @property
    def vars(self) -> MPCVariables:
        """The variables and expressions, with the last solution written into the Variables."""
        self._sync()
        return self._vars

    @property
    def variables_raw(self) -> MPCVariables:
        """The variables without writing pending values (for back-ends)."""
        return self._vars

    @property
    def params(self) -> dict[str, cp.Parameter]:
        """The built-in Parameters, with this step's values written."""
        self._sync()
        return self._params

    def write_params(self, clear_solution: bool = False) -> None:
        """Write this step's data into the built-in Parameters (now); ``clear_solution`` also drops a
        solution not yet written into the Variables (a back-end that writes its own).

        The values are shape-checked and converted to float arrays by :meth:`DataMap.fill`, and
        stored with ``Parameter.save_value``: CVXPY's ``value`` setter would repeat those checks and
        then test the value against the Parameter's attributes (projection onto them and a comparison,
        ≈ 25 µs a Parameter, 7 a step); the built-in Parameters have none, so that test cannot
        fail. Each value is a copy (the θ buffer is reused by the next step).
        """
        self._params_pending = False
        if clear_solution:
            self._x_pending = None
        if self.data is None:
            return
        self.datamap.fill(self.data)
        P = self._params
        for name, view in self.datamap.own_views:
            p = P[name]
            p.save_value(np.array(view).reshape(p.shape))

    def _sync(self) -> None:
        """Write pending data into the Parameters and a pending solution into the Variables."""
        if self._params_pending and self.data is not None:
            self.write_params()
        if self._x_pending is not None:
            x, self._x_pending = self._x_pending, None
            for var in self._problem.variables():
                a = self.datamap.var_cols[var.id]
                var.value = x[a:a + var.size].reshape(var.shape, order="F") if var.shape else x[a]

    def plan_from_x(self, x: np.ndarray) -> Plan:
        """The plan in the formulation's variables from the full solution vector ``x`` of the data
        map's QP (written into the CVXPY Variables lazily)."""
        plan = {name: x[a:b].reshape(shape, order="F") for name, (a, b, shape) in self._plan_slices.items()}
        self._x_pending = x
        s = np.maximum(plan["slack"], 0.0) if "slack" in plan else None
        return Plan(plan["v"], plan["z"], plan["w"], s)

    # ------------------------------------------------------------------ data
    def set_data(self, d: StageData) -> float:
        """Take this step's numbers; returns the time taken [s].

        The Parameters are written lazily on the direct path (its solve reads ``d`` itself, see
        :meth:`DataMap.fill`) and in :meth:`solve` on the CVXPY path (that cost belongs to the path).
        """
        t0 = time.perf_counter()
        self.data = d
        self.datamap.filled_for = None
        self._params_pending = True
        self._x_pending = None
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ solve
    def solve(self) -> QPResult:
        """Solve with this step's data on the configured path and verify the plan against it."""
        if self.data is None:
            raise RuntimeError("MPCProblem.solve before set_data")
        raw = self.backend.solve()
        if raw.usable or not (self.backend.retry_on_direct and self.settings.fallback_to_direct):
            return self._result(raw, self.backend.name)
        # the fast path failed: the same QP on the direct OSQP path, recorded
        self.n_backend_fallbacks += 1
        if self._fallback_backend is None:
            self._fallback_backend = OSQPDirect(self)
        raw2 = self.backend_fallback_raw = self._fallback_backend.solve()
        raw2.t_update_s += raw.t_update_s
        raw2.t_solve_s += raw.t_solve_s
        raw2.t_unpack_s += raw.t_unpack_s
        res = self._result(raw2, "direct")
        res.fallback_from = f"{self.backend.name}: {raw.solver_status}"
        return res

    def _result(self, raw, backend: str) -> QPResult:
        if not raw.usable:
            return QPResult(False, "solver_failed", None, None, None, None, np.inf, raw.solver_status,
                            raw.iterations, np.nan, raw.t_update_s, raw.t_solve_s, raw.t_unpack_s, backend)
        t0 = time.perf_counter()
        resid = self._verify_plan(raw.plan)
        t_ver = time.perf_counter() - t0
        ok = resid <= 1.0
        status = ("solved" if raw.accurate else "solved inaccurate") if ok else "stale"
        p = raw.plan
        return QPResult(ok, status, p.v, p.z, p.w, p.slack_kpa, resid, raw.solver_status,
                        raw.iterations, raw.objective, raw.t_update_s, raw.t_solve_s,
                        raw.t_unpack_s + t_ver, backend)

    # ------------------------------------------------------------------ verification
    def verify(self, v, z, w, slack_kpa) -> float:
        """Largest residual of the plan against *this step's* data, in units of its tolerance
        (:class:`~districtfr.controllers.ltv_mpc.verify.PlanVerifier`: initial conditions, both dynamics and
        every term's constraints). A value ≤ 1 accepts the plan."""
        plan = Plan(np.asarray(v, dtype=float), np.asarray(z, dtype=float), np.asarray(w, dtype=float),
                    None if slack_kpa is None else np.asarray(slack_kpa, dtype=float))
        return self._verify_plan(plan)

    def _verify_plan(self, plan: Plan) -> float:
        """:meth:`verify` of a back-end's :class:`~districtfr.controllers.ltv_mpc.verify.Plan` (float arrays)."""
        if self._verify_parts is None:   # (the terms are fixed once the problem is built)
            self._verify_parts = [p for p in (self._vars.parts[t.name] for t in self.terms)
                                  if p.residual is not None or p.constraints]
        FG = self.datamap.stage_FG(self.data)
        return self.verifier(plan, self.data, FG, self._verify_parts, self._sync)
