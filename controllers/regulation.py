"""Formulation terms for regulation on real days (registered names for scenario files).

Why these exist (measured on the real 24-h RegD days): the paper's
formulation keeps the inter-site heat flow y2 tight, so the only store is the network's steam, and on a
day that is not energy-neutral the pressure rides a band edge. The two units' power-to-heat ratios
differ (k_e1 = 1.5, k_e2 = 0.6 p.u.), so moving fuel between them changes power at nearly constant total
heat: with a low y2 tracking weight, y2 becomes a second store. What that costs: y2 swings (it must not
reverse, and the pipe has a capacity) and the mean-pressure band no longer bounds each site's pressure.
The terms below put both back as constraints:

* ``site_pressure_band`` — each site's pressure in the band (soft, exact L1 penalty, like the mean's);
* ``heat_flow_range`` — y2 in [min, max] (no reversal; the pipe's capacity), hard;
* ``pressure_keep_out`` — a soft quadratic zone inside each edge of the band (optional);
* ``pressure_recentering`` — a quadratic pull of the mean pressure to a centre (optional).

**Site pressures in the QP.** The QP's coordinates are ξ (z, 9) and w = (P_gg1, ω1, δ1, p̃1 + p̃2)
(:mod:`districtfr.models.twosite.structure`); the pressure difference is not one of them but follows exactly from
the pipe's momentum equation t_h3·U̇ = (p̃1 − p̃2) − k_F·U² with y2 = k_Q·U (scaled), i.e.

    Δ = p̃1 − p̃2 = k_F·(z₅/k_Q)² + t_h3·z₆/k_Q,      p̃1 = (w₄ + Δ)/2,  p̃2 = (w₄ − Δ)/2,

z₅ = y2 and z₆ = ẏ2 in the QP's scaled units: each site's pressure is an exact function of the
predicted (z, w), nonlinear only through z₅². Δ is convex in y2, so its tangent at any ȳ is below it
(k_F·(2ȳz₅ − ȳ²)/k_Q², exact at ȳ, short by k_F·(z₅ − ȳ)²/k_Q²). By default (``linearization =
"nominal"``) ȳ_l is the nominal y2 of stage l (the trajectory the prediction model is linearized
along, i.e. the previous plan shifted): successive linearization like everything else in the QP,
exact to first order; the rows p1 ≤ hi, p2 ≥ lo (where a large Δ is the danger) may add the margin
k_F·r²/k_Q² to Δ (``radius_mjps`` = r: the secant of Δ over [ȳ − r, ȳ + r], an upper bound while the
plan's y2 stays within r of the nominal). ``linearization = "secant"`` uses the one secant over the
whole y2 range [a, b] (an upper bound for any y2 in it, too high by up to k_F·(b − a)²/(4k_Q²) at
mid-range) and the tangent at mid-range. Every row is linear, so the QP stays a QP and DPP.
"""
from __future__ import annotations

import cvxpy as cp
import numpy as np

from districtfr.controllers.terms import Term, TermParts, register_term
from districtfr.models.twosite.plant import PLANT

__all__ = ["site_pressure_band", "heat_flow_range", "pressure_keep_out", "pressure_recentering"]

#: the paper's supply-agreement band [kPa] (its one owner is districtfr.core.contract), the default of every
#: band setting here
DEFAULT_BAND_KPA = PLANT.operating_point.band_kpa


def _band(band_kpa) -> tuple[float, float]:
    lo, hi = (float(v) for v in (band_kpa if band_kpa is not None else DEFAULT_BAND_KPA))
    if not lo < hi:
        raise ValueError(f"band_kpa needs lo < hi, got {[lo, hi]}")
    return lo, hi


@register_term("site_pressure_band")
def site_pressure_band(penalty_per_kpa: float = 100.0, band_kpa=None, y2_range_mjps=(0.3, 3.5),
                       linearization: str = "nominal", radius_mjps: float = 0.0,
                       params=None) -> Term:
    """Each site's pressure p1, p2 [kPa] in ``band_kpa`` (default 730–830) at l = 1…N, soft with
    slacks s1, s2 ≥ 0 [kPa] and the exact penalty ``penalty_per_kpa``·Σ(s1 + s2) (exact: above the
    largest multiplier the band holds whenever it can). Δ = p̃1 − p̃2 (module docstring) is
    linearized along the nominal (``linearization = "nominal"``, its Parameters ``slope`` = 2ȳ and
    ``ybar_sq`` = ȳ² (N,) in scaled units set every step) with the margin of ``radius_mjps`` [MJ/s]
    on the upper rows, or bounded by the secant over ``y2_range_mjps`` [MJ/s] (``"secant"``; give
    the ``heat_flow_range`` limits); ``params`` the model
    (:class:`districtfr.models.twosite.params.TwoSiteParams`, given by the controller's factory).
    NMPC: the same band as hard rows on the predicted states p̃1, p̃2."""
    from districtfr.models.twosite.params import TwoSiteParams, derived

    lo, hi = _band(band_kpa)
    rho = float(penalty_per_kpa)
    if not rho > 0:
        raise ValueError(f"site_pressure_band: penalty_per_kpa must be > 0, got {penalty_per_kpa!r}")
    ylo, yhi = (float(v) for v in y2_range_mjps)
    if not 0 <= ylo < yhi:
        raise ValueError(f"site_pressure_band: y2_range_mjps needs 0 <= lo < hi, got {[ylo, yhi]}")
    if linearization not in ("nominal", "secant"):
        raise ValueError(f"site_pressure_band: linearization must be 'nominal' or 'secant', "
                         f"got {linearization!r}")
    r_mjps = float(radius_mjps)
    if not (r_mjps >= 0 and r_mjps < float("inf")):
        raise ValueError(f"site_pressure_band: radius_mjps must be >= 0 and finite, got {radius_mjps!r}")
    P = params if params is not None else TwoSiteParams()
    D = derived(P)
    lo_s, hi_s = ((v * 1e3 - D.p_origin) / D.p_r for v in (lo, hi))   # band in scaled pressure
    kappa = 1e3 / D.p_r                                                   # scaled units per kPa
    a, b = ylo / D.q_unit_mjps, yhi / D.q_unit_mjps                      # in z₅ units
    c = 0.5 * (a + b)
    r = r_mjps / D.q_unit_mjps
    kF, kQ, th3 = D.k_F, D.k_Q, D.t_h3

    def rows(m, d_lo, d_hi):
        N = m.n_stages
        w4 = m.w[1:, 3]
        s = cp.Variable((N, 2), name="site_slack_kpa")
        return s, [s >= 0,
                   (w4 + d_hi) / 2 <= hi_s + kappa * s[:, 0], (w4 + d_lo) / 2 >= lo_s - kappa * s[:, 0],
                   (w4 - d_lo) / 2 <= hi_s + kappa * s[:, 1], (w4 - d_hi) / 2 >= lo_s - kappa * s[:, 1]]

    def qp_secant(m):
        z5, z6 = m.z[1:, 5], m.z[1:, 6]
        d_hi = kF * ((a + b) * z5 - a * b) / kQ**2 + th3 * z6 / kQ       # ≥ Δ for y2 in [a, b]
        d_lo = kF * (2 * c * z5 - c * c) / kQ**2 + th3 * z6 / kQ         # ≤ Δ everywhere
        s, cons = rows(m, d_lo, d_hi)
        return TermParts(cost=rho * cp.sum(s), constraints=cons, variables={"slack": s})

    def qp_nominal(m):
        N = m.n_stages
        z5, z6 = m.z[1:, 5], m.z[1:, 6]
        yn = np.full(N, c)      # until the first step's nominal arrives
        slope = cp.Parameter(N, name="site_pressure_band.slope", value=2 * yn)
        ybar_sq = cp.Parameter(N, name="site_pressure_band.ybar_sq", value=yn**2)
        d_lo = kF * (cp.multiply(slope, z5) - ybar_sq) / kQ**2 + th3 * z6 / kQ   # tangent at ȳ ≤ Δ
        d_hi = d_lo + kF * r * r / kQ**2                                            # secant on ȳ ± r
        s, cons = rows(m, d_lo, d_hi)

        def per_step(lin):
            y = lin.z[1:, 5]
            return {"slope": 2.0 * y, "ybar_sq": y * y}

        return TermParts(cost=rho * cp.sum(s), constraints=cons, variables={"slack": s},
                         parameters={"slope": slope, "ybar_sq": ybar_sq}, per_step=per_step)

    def nlp(m):
        return TermParts(constraints=[(x[i], lo_s, hi_s) for x in m.x for i in (10, 11)])

    return Term("site_pressure_band", qp=qp_nominal if linearization == "nominal" else qp_secant, nlp=nlp,
                settings={"penalty_per_kpa": rho, "band_kpa": [lo, hi], "y2_range_mjps": [ylo, yhi],
                          "linearization": linearization, "radius_mjps": r_mjps})


@register_term("heat_flow_range")
def heat_flow_range(min_mjps: float = 0.3, max_mjps: float = 3.5) -> Term:
    """y2[k+l|k] in [``min_mjps``, ``max_mjps``] [MJ/s] for l = 1…N, hard: the floor keeps the steam
    flowing from site 1 to site 2 (no reversal, no stagnation), the ceiling is the pipe's capacity.

    The range holds for y2's set-point v2 of each stage too (the inner loop gives v unit DC gain, and
    with its real poles y2 approaches a set-point without overshoot). Bounding only the sampled
    prediction let a plan command y2 through the floor within a stage and catch it at the next
    sample: with y2 at its floor the set-point then swung between ≈ 0 and 0.33 MJ/s every step and
    both fuel valves chattered (``regulation_day_keep_out``, 07-16, t = 1,200–1,500 s: 113 reversals
    of u2 in 10 min, y2 down to 0.1476 MJ/s; with the set-point bounded: none, y2 ≥ 0.1500); the same
    cycle at the ceiling (07-17, y2 at 3.0 MJ/s near t = 36,000 s, u2 ± 0.015: 118 reversals in 10
    min) is gone with the set-point's ceiling (6)."""
    lo, hi = float(min_mjps), float(max_mjps)
    if not lo < hi:
        raise ValueError(f"heat_flow_range: needs min_mjps < max_mjps, got {[lo, hi]}")

    def qp(m):
        v2 = m.units.q_unit_mjps * m.v[:, 1]
        return TermParts(constraints=[m.y2_mjps >= lo, m.y2_mjps <= hi, v2 >= lo, v2 <= hi])

    def nlp(m):
        return TermParts(constraints=[(y, lo, hi) for y in m.y2_mjps])

    return Term("heat_flow_range", qp=qp, nlp=nlp, settings={"min_mjps": lo, "max_mjps": hi})


@register_term("pressure_keep_out")
def pressure_keep_out(margin_kpa: float = 25.0, weight: float = 1e-2, band_kpa=None) -> Term:
    """weight·Σ_l d_l², d_l ≥ 0 the mean pressure's depth [kPa] inside the zone ``margin_kpa`` from
    either edge of ``band_kpa``: a soft keep-out zone that leaves the middle of the band free."""
    lo, hi = _band(band_kpa)
    d, w = float(margin_kpa), float(weight)
    if not (0 < d < (hi - lo) / 2 and w >= 0):
        raise ValueError(f"pressure_keep_out: needs 0 < margin_kpa < half the band and weight >= 0, "
                         f"got {d}, {w}")

    def qp(m):
        depth = cp.Variable(m.n_stages, name="keep_out_kpa")
        p = m.pressure_kpa
        return TermParts(cost=w * cp.sum_squares(depth),
                         constraints=[depth >= 0, depth >= p - (hi - d), depth >= (lo + d) - p],
                         variables={"depth": depth})

    return Term("pressure_keep_out", qp=qp, settings={"margin_kpa": d, "weight": w, "band_kpa": [lo, hi]})


@register_term("pressure_recentering")
def pressure_recentering(weight: float = 3e-3, center_kpa: float | None = None, band_kpa=None) -> Term:
    """weight·Σ_l (p_l − center)² [per kPa²] on the mean pressure (center default: the band's middle)."""
    lo, hi = _band(band_kpa)
    c = 0.5 * (lo + hi) if center_kpa is None else float(center_kpa)
    w = float(weight)
    if w < 0:
        raise ValueError("pressure_recentering: the weight must be non-negative")

    def qp(m):
        return TermParts(cost=w * cp.sum_squares(m.pressure_kpa - c))

    def nlp(m):
        return TermParts(cost=w * sum((p - c) ** 2 for p in m.pressure_kpa))

    return Term("pressure_recentering", qp=qp, nlp=nlp, settings={"weight": w, "center_kpa": c})


def scenario_terms(entries, *, params=None, band_kpa=None) -> tuple[list[Term], list[str]]:
    """Terms from a scenario's ``[[controller.terms]]`` tables, and the problems found.

    Each entry: ``name`` a registered term (:func:`districtfr.controllers.terms.term_names`) or ``import``
    "package.module:factory" (a user's own factory returning a :class:`Term`), plus the factory's
    settings. A factory that declares ``params`` / ``band_kpa`` gets the controller's model and
    pressure band unless the entry sets them. Problems name the entry (``terms[i]``)."""
    import importlib
    import inspect

    from districtfr.controllers.terms import make_term, term_names

    terms, problems = [], []
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        return [], [f"terms must be an array of tables ([[controller.terms]]), got {entries!r}"]
    for i, e in enumerate(entries):
        e = dict(e)
        where = f"terms[{i}]"
        name, path = e.pop("name", None), e.pop("import", None)
        if (name is None) == (path is None):
            problems.append(f"{where}: give either name = one of {', '.join(term_names())} "
                            f"or import = \"module:factory\"")
            continue
        if path is not None:
            mod, _, attr = str(path).partition(":")
            try:
                factory = getattr(importlib.import_module(mod), attr) if attr else None
            except (ImportError, AttributeError) as exc:
                problems.append(f"{where}.import: cannot import {path!r} ({exc})")
                continue
            if not callable(factory):
                problems.append(f"{where}.import: {path!r} is not a \"module:factory\" callable")
                continue
        else:
            factory = None
            if name not in term_names():
                problems.append(f"{where}.name: unknown term {name!r} (known: {', '.join(term_names())})")
                continue
        try:
            sig = inspect.signature(factory if factory is not None else _registered(name)).parameters
        except (TypeError, ValueError):
            sig = {}
        if "params" in sig and "params" not in e:
            e["params"] = params
        if "band_kpa" in sig and "band_kpa" not in e and band_kpa is not None:
            e["band_kpa"] = list(band_kpa)
        try:
            term = make_term(name, e) if factory is None else factory(**e)
        except (TypeError, ValueError) as exc:
            problems.append(f"{where}: {exc}")
            continue
        if not isinstance(term, Term):
            problems.append(f"{where}: the factory returned {type(term).__name__}, not a Term")
            continue
        terms.append(term)
    names = [t.name for t in terms]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        problems.append(f"terms: names must be unique, {', '.join(dup)} appear twice")
    return terms, problems


def _registered(name):
    from districtfr.controllers import terms as _t
    return _t._REGISTRY[name]
