"""Formulation terms: the cost and constraint pieces of both MPCs, one type, looked up by name.

A :class:`Term` is a named piece of the optimal-control problem. The proposed LTV-MPC's QP is the
list of its terms — built-in ``tracking``, ``terminal``, ``input``, ``input_limits``,
``pressure_band``, then the user's — on top of the prediction model (initial conditions and dynamics,
which are not terms). The built-in terms are made exactly like user terms (:func:`make_term`).

A term carries up to two builders:

* ``qp(m)`` for the LTV-MPC: ``m`` is :class:`districtfr.controllers.ltv_mpc.problem.MPCVariables` (CVXPY
  variables ``v`` (N,2), ``z`` (N+1,9), ``w`` (N+1,4), the physical expressions ``y1_mw``, ``y2_mjps``,
  ``pressure_kpa`` over l = 1…N, the Parameters ``m.params``); it returns :class:`TermParts`
  (a scalar CVXPY cost, CVXPY constraints, named Parameters of its own). The problem must stay DPP:
  Parameters only in affine positions, quadratic costs as ``cp.sum_squares`` of constant factors
  times affine expressions.
* ``nlp(m)`` for the NMPC baseline: ``m`` is :class:`NLPVariables` (CasADi expressions per predicted
  stage); it returns :class:`TermParts` with a CasADi cost and rows ``(expression, lower, upper)``.
  ``None`` where the term has no meaning for the NMPC (it then refuses the term by name).

Per-step values without a rebuild: a term's own Parameters (``TermParts.parameters``) are registered
under ``"<term>.<name>"``; :meth:`districtfr.controllers.ltv_mpc.problem.MPCProblem.set_parameter` writes a new
value, which the next solve uses on every solving path (the data map is affine in every Parameter).
A term whose rows depend on the operating point returns ``TermParts.per_step``: the LTV-MPC calls it
with each step's nominal trajectory and writes the values it returns (``MPCProblem.term_step``).

Registry: ``register_term("name")`` on a factory ``f(**settings) -> Term``;
``make_term("name", {settings})`` builds one (unknown names and bad settings are a
:class:`ValueError` naming them), :func:`term_names` lists the registered names. Scenario files can
then name terms with their settings.
"""
from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import cvxpy as cp
import numpy as np


@dataclass
class TermParts:
    """What a builder contributes: ``cost`` a scalar expression or None; ``constraints`` CVXPY
    constraints (QP) or ``(expr, lower, upper)`` rows (NLP); ``parameters`` the term's own CVXPY
    Parameters by short name; ``residual`` an optional fast check of a plan against this step's data,
    ``residual(plan, data, tol_abs, tol_rel) -> worst`` in units of the tolerance (≤ 1 accepts), used
    by the plan verification instead of CVXPY's ``violation()`` of ``constraints``; ``variables``
    auxiliary CVXPY variables the term adds (e.g. a slack), by name; ``per_step`` an optional
    ``per_step(lin) -> {name: value}`` the LTV-MPC calls every step with that step's nominal
    (:class:`districtfr.controllers.ltv_mpc.linearize.Linearization`: ``z`` (N+1, 9), ``w`` (N+1, 4) along the
    horizon, ``V`` the plan it was computed for) before it sets the data: new values of the term's
    own ``parameters`` by short name, for a term that is itself linearized along the nominal
    (successive linearization, like the prediction model)."""

    cost: Any = None
    constraints: list = field(default_factory=list)
    parameters: dict[str, Any] = field(default_factory=dict)
    residual: Callable[..., float] | None = None
    variables: dict[str, Any] = field(default_factory=dict)
    per_step: Callable[[Any], Mapping[str, Any]] | None = None


@dataclass(frozen=True)
class Term:
    """One named piece of the formulation. ``name`` is unique within a problem; ``qp``/``nlp`` the
    builders (module docstring); ``settings`` what it was made with (for records and lookup);
    ``builtin`` marks the controller's own terms (tracking, terminal, input, limits, band)."""

    name: str
    qp: Callable[[Any], TermParts] | None = None
    nlp: Callable[[Any], TermParts] | None = None
    settings: Mapping[str, Any] = field(default_factory=dict)
    builtin: bool = False


@dataclass
class NLPVariables:
    """What an NMPC term sees (CasADi SX, the baseline's multiple-shooting NLP). Lists over the
    predicted stages l = 1…N: ``x`` states (13,), ``xi`` ξ(x_l) (9,), ``y1_mw``, ``y2_mjps``,
    ``pressure_kpa`` scalars; over l = 0…N−1: ``u`` inputs (2,), ``v_equiv`` M u_l + c (2,) (the
    quasi-steady set-point, the NMPC's stand-in for v); ``x0`` the measured state; ``zd`` (N+1)
    and ``vd`` (N) the reference rows (CasADi parameters, scaled units); ``n_stages``, ``ts_s``."""

    x0: Any
    x: list
    u: list
    xi: list
    v_equiv: list
    y1_mw: list
    y2_mjps: list
    pressure_kpa: list
    zd: list
    vd: list
    n_stages: int
    ts_s: float


# ------------------------------------------------------------------------------- registry
_REGISTRY: dict[str, Callable[..., Term]] = {}


def register_term(name: str):
    """Decorator: register ``factory(**settings) -> Term`` under ``name`` (for :func:`make_term`)."""
    def deco(factory):
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise ValueError(f"a term named {name!r} is already registered")
        _REGISTRY[name] = factory
        return factory
    return deco


def term_names() -> list[str]:
    """The registered term names, sorted."""
    return sorted(_REGISTRY)


def make_term(name: str, settings: Mapping[str, Any] | None = None) -> Term:
    """The term registered as ``name`` made with ``settings`` (keyword arguments of its factory).

    Raises ValueError naming an unknown term (with the known ones) or every unknown / missing setting.
    """
    settings = dict(settings or {})
    if name not in _REGISTRY:
        raise ValueError(f"unknown term {name!r} (known: {', '.join(term_names())})")
    factory = _REGISTRY[name]
    sig = inspect.signature(factory)
    params = sig.parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(settings) - set(params))
        missing = sorted(k for k, p in params.items() if p.default is p.empty
                         and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and k not in settings)
        problems = ([f"unknown setting(s) {', '.join(unknown)} (known: {', '.join(params)})"] if unknown
                    else []) + ([f"missing setting(s) {', '.join(missing)}"] if missing else [])
        if problems:
            raise ValueError(f"term {name!r}: " + "; ".join(problems))
    return factory(**settings)


# ------------------------------------------------------------------------------- adapters
def cost_term(fn: Callable[[Any], Any], name: str | None = None) -> Term:
    """A QP term from a cost callable ``fn(m) -> scalar CVXPY expression`` (the ``extra_cost`` hook)."""
    return Term(name or f"cost:{getattr(fn, '__name__', 'fn')}", qp=lambda m: TermParts(cost=fn(m)))


def constraint_term(fn: Callable[[Any], Sequence[Any]], name: str | None = None) -> Term:
    """A QP term from ``fn(m) -> list of CVXPY constraints`` (the ``extra_constraints`` hook)."""
    return Term(name or f"constraints:{getattr(fn, '__name__', 'fn')}",
                qp=lambda m: TermParts(constraints=list(fn(m))))


def as_terms(items: Sequence[Any], kind: str) -> list[Term]:
    """Terms from a mix of :class:`Term` objects and hook callables; ``kind`` "cost" or "constraints"
    says what a bare callable returns. Unnamed callables get the name ``<kind>:<function>#<i>``."""
    out = []
    for i, it in enumerate(items):
        if isinstance(it, Term):
            out.append(it)
        elif callable(it):
            base = getattr(it, "__name__", "fn")
            mk = cost_term if kind == "cost" else constraint_term
            out.append(mk(it, f"{kind}:{base}#{i}"))
        else:
            raise TypeError(f"a {kind} term must be a Term or a callable, got {it!r}")
    return out


# ------------------------------------------------------------------------------- built-in QP terms
def _diag_factor(weights) -> np.ndarray:
    return np.diag(np.sqrt(np.asarray(weights, dtype=float)))


@register_term("tracking")
def tracking(Q_z) -> Term:
    """Σ_{l=1}^{N−1} ‖z_l − z_d,l‖²_{Q_z} (paper Eq. (9); the l = 0 term is a constant). ``Q_z`` (9,)
    the diagonal weight on ξ. NMPC: the same sum on ξ(x_l)."""
    Lq = _diag_factor(Q_z)
    sq = np.sqrt(np.asarray(Q_z, dtype=float))

    def qp(m):
        N = m.n_stages
        return TermParts(cost=cp.sum_squares((m.z[1:N] - m.params["zd"][1:N]) @ Lq.T))

    def nlp(m):
        import casadi as ca
        return TermParts(cost=sum(ca.sumsqr(sq * (m.xi[l] - m.zd[l + 1])) for l in range(m.n_stages - 1)))

    return Term("tracking", qp=qp, nlp=nlp, settings={"Q_z": list(map(float, Q_z))}, builtin=True)


@register_term("terminal")
def terminal(P_z) -> Term:
    """‖z_N − z_d,N‖²_{P_z}, ``P_z`` (9,9) the DARE terminal weight
    (:func:`districtfr.controllers.tracking.terminal_weight`)."""
    P = np.asarray(P_z, dtype=float)
    Lp = np.linalg.cholesky(P).T   # Lpᵀ Lp = P_z

    def qp(m):
        N = m.n_stages
        return TermParts(cost=cp.sum_squares((m.z[N] - m.params["zd"][N]) @ Lp.T))

    def nlp(m):
        import casadi as ca
        e = m.xi[-1] - m.zd[m.n_stages]
        return TermParts(cost=ca.bilin(ca.DM(P), e, e))

    return Term("terminal", qp=qp, nlp=nlp, settings={"P_z": P.tolist()}, builtin=True)


@register_term("input")
def input_weight(R, authors_sign: bool = False) -> Term:
    """Σ_{l=0}^{N−1} ‖v_l − v_d,l‖²_R, ``R`` (2,) diagonal; ``authors_sign`` the authors' ‖v + v_d‖²_R
    (their +2·v_dᵀR̄ linear term). NMPC: on the quasi-steady set-point M u_l + c."""
    Lr = _diag_factor(R)
    sr = np.sqrt(np.asarray(R, dtype=float))
    sign = -1.0 if authors_sign else 1.0

    def qp(m):
        return TermParts(cost=cp.sum_squares((m.v - sign * m.params["vd"]) @ Lr.T))

    def nlp(m):
        import casadi as ca
        return TermParts(cost=sum(ca.sumsqr(sr * (m.v_equiv[l] - sign * m.vd[l]))
                                  for l in range(m.n_stages)))

    return Term("input", qp=qp, nlp=nlp, settings={"R": list(map(float, R)), "authors_sign": authors_sign},
                builtin=True)


@register_term("input_limits")
def input_limits(halfplanes, parametric: bool = False) -> Term:
    """The input limits mapped to half-planes a·y1[p.u.] + b·y2[MJ/s] ≤ c at l = 1…N (paper Eq. (14e);
    ``halfplanes`` :class:`districtfr.models.twosite.equilibrium.HalfPlane` objects; exact lines, hard).

    ``parametric``: the rows' coefficients and right-hand sides become this term's Parameters
    ``coef`` (n, 2) (in the QP's units: a, b·q_unit) and ``rhs`` (n,), updated per step with
    ``MPCProblem.set_parameter("input_limits.coef" / ".rhs", …)`` (e.g. from an estimated model);
    otherwise they are constants. NMPC: not a term there (it bounds u directly).
    """
    hps = list(halfplanes)

    def qp(m):
        from districtfr.controllers.tracking import NZ
        rows = np.array([[h.a, h.b * m.units.q_unit_mjps] for h in hps]).reshape(-1, 2)
        rhs = np.array([h.c for h in hps], dtype=float)
        if not len(hps):
            return TermParts()
        N = m.n_stages
        y = m.z[1:, [0, NZ - 4]]
        params = {}
        if parametric:
            coef_p = cp.Parameter((len(hps), 2), name="input_limits.coef", value=rows)
            rhs_p = cp.Parameter(len(hps), name="input_limits.rhs", value=rhs)
            params = {"coef": coef_p, "rhs": rhs_p}
            cons = [y @ coef_p.T <= np.ones((N, 1)) @ cp.reshape(rhs_p, (1, len(hps)), order="C")]
        else:
            cons = [y @ rows.T <= np.tile(rhs, (N, 1))]

        def residual(plan, data, ta, tr):
            # on plain floats: for the few (N × rows) entries a numpy expression costs more in calls
            # (7.5 µs) than the arithmetic; NaN anywhere gives NaN (never accepted)
            A = params["coef"].value if parametric else rows
            c = params["rhs"].value if parametric else rhs
            lines = [(float(a), float(b), float(ci), ta + tr * abs(float(ci)))
                     for (a, b), ci in zip(np.asarray(A).tolist(), np.asarray(c).tolist())]
            worst = 0.0
            for z1, z6 in plan.z[1:, 0:NZ - 3:NZ - 4].tolist():      # (ξ₁, ξ₆) at l = 1…N
                for a, b, ci, tol in lines:
                    g = (a * z1 + b * z6 - ci) / tol
                    if not g <= worst:
                        if g != g:
                            return math.nan
                        worst = g
            return worst

        return TermParts(constraints=cons, parameters=params, residual=residual)

    return Term("input_limits", qp=qp, settings={"halfplanes": [h.label for h in hps],
                                                 "parametric": parametric}, builtin=True)


@register_term("pressure_band")
def pressure_band(penalty_per_kpa: float | None = None, soft: bool = True) -> Term:
    """The mean-pressure band on w4 at l = 1…N (paper Eq. (14f)) between this step's ``w4_band``
    Parameter (lo, hi) in w4 units; ``soft`` (default) with a slack s_l ≥ 0 [kPa] and the exact L1
    penalty ρ·Σ s_l, ρ = ``penalty_per_kpa`` [cost per kPa] (the fix for the hard band, which can
    leave the QP infeasible); hard otherwise (the authors'). The slack is the term's variable
    ``slack`` (``MPCVariables.slack``).
    NMPC: p_lo − σ_l ≤ p(x_l) ≤ p_hi + σ_l is built in there (its σ are NLP variables)."""
    if soft and (penalty_per_kpa is None or not penalty_per_kpa > 0):
        raise ValueError(f"pressure_band: a soft band needs penalty_per_kpa > 0, got {penalty_per_kpa!r}")

    def qp(m):
        N, kappa, band = m.n_stages, m.units.w4_per_kpa, m.params["w4_band"]
        w4 = m.w[1:, 3]
        if soft:
            # s ≥ 0 as a constraint, not a variable attribute: attributes make CVXPY substitute
            # the variable, and the data map reads variables at their own columns
            slack = cp.Variable(N, name="slack_kpa")
            m.slack = slack
            cons = [slack >= 0, w4 <= band[1] + kappa * slack, w4 >= band[0] - kappa * slack]
            cost = float(penalty_per_kpa) * cp.sum(slack)
        else:
            slack, cost = None, None
            cons = [w4 <= band[1], w4 >= band[0]]

        def residual(plan, data, ta, tr):
            # on plain floats (N entries; see input_limits); NaN anywhere gives NaN
            lo, hi = float(data.w4_band[0]), float(data.w4_band[1])
            w4 = plan.w[1:, 3].tolist()
            ks = ([0.0] * len(w4) if plan.slack_kpa is None
                  else [kappa * float(v) for v in np.asarray(plan.slack_kpa).tolist()])
            worst = 0.0
            for w, k in zip(w4, ks):
                above, below = w - hi - k, lo - k - w
                if above != above or below != below:
                    return math.nan
                g = (above if above >= below else below) / (ta + tr * (abs(w) + 1.0))
                if g > worst:
                    worst = g
            return worst

        return TermParts(cost=cost, constraints=cons, residual=residual,
                         variables={} if slack is None else {"slack": slack})

    return Term("pressure_band", qp=qp, settings={"penalty_per_kpa": penalty_per_kpa, "soft": soft},
                builtin=True)


# ------------------------------------------------------------------------------- user terms
@register_term("min_heat_flow")
def min_heat_flow(floor_mjps: float) -> Term:
    """y2[k+l|k] ≥ ``floor_mjps`` [MJ/s] for l = 1…N (hard; on the linear z-dynamics in the QP, on the
    nonlinear prediction in the NMPC). It can only conflict with the input-limit half-planes
    (:func:`districtfr.models.twosite.equilibrium.input_limit_halfplanes`): with u1 ≤ 0.6, for example,
    y2 ≤ 6.351 − 3.85·y1[p.u.], so a floor of 1.4 MJ/s caps y1 at 1.29 p.u. — choose the floor with
    the limits in view. (The paper names steam stagnation and water hammer as the risk of a small
    inter-site flow.)"""
    floor = float(floor_mjps)

    def qp(m):
        return TermParts(constraints=[m.y2_mjps >= floor])

    def nlp(m):
        return TermParts(constraints=[(y, floor, np.inf) for y in m.y2_mjps])

    return Term("min_heat_flow", qp=qp, nlp=nlp, settings={"floor_mjps": floor})


@register_term("input_rate_penalty")
def input_rate_penalty(weight: float) -> Term:
    """weight·Σ_l ‖v_{l+1} − v_l‖² (a smoother set-point sequence; NMPC: on M u + c)."""
    w = float(weight)
    if w < 0:
        raise ValueError("the rate weight must be non-negative")

    def qp(m):
        return TermParts(cost=w * cp.sum_squares(m.v[1:] - m.v[:-1]))

    def nlp(m):
        import casadi as ca
        return TermParts(cost=w * sum(ca.sumsqr(m.v_equiv[l + 1] - m.v_equiv[l])
                                      for l in range(m.n_stages - 1)))

    return Term("input_rate_penalty", qp=qp, nlp=nlp, settings={"weight": w})
