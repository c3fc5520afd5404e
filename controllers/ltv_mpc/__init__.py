"""The proposed controller: feedback linearization + successive linearization + CVXPY LTV-MPC.

Modules: :mod:`.transform` (Φ, inner loop; F, G and the DARE from :mod:`controllers.tracking`),
:mod:`.linearize` (nominal and sensitivities, one compiled CasADi function), :mod:`.problem` (the QP:
the prediction model plus named terms, :mod:`controllers.terms`, built once, DPP), :mod:`.datamap`
(the QP data as an affine map of the Parameters), :mod:`.backends` (solving paths), :mod:`.verify`
(plan verification), :mod:`.controller` (the step), :mod:`.extensions` (formulation experiments).

Scenario factory :func:`from_settings` (registry name ``ltv_mpc``). Settings (all optional):

=====================================  ============================================================
``horizon``                            N (5)
``Q_z``, ``R``                         diagonal weights on z = ξ (9) and on v (2, or one number)
``poles_e``, ``poles_h``               inner-loop poles [1/s] (5 × −5, 4 × −1)
``substep_s``                          RK4 step of the prediction [s] (0.05)
``sens_substep_s``                     RK4 step of its sensitivities [s] (default: ``substep_s``)
``pressure_band_kpa``                  [lo, hi], or false for none (default: the context's band)
``backoff_kpa``                        tightening of the band on the prediction [kPa] (0)
``penalty_per_kpa``                    ρ of the soft band (10·max diag Q_z)
``u_min``, ``u_max``                   input limits (default: the context's)
``authors_input_weight_sign``          replication options (off; see
``authors_open_chain_sensitivities``   :class:`~controllers.ltv_mpc.controller.ReplicationOptions`)
``authors_hard_constraints``
``authors_upper_limits_only``
``authors_all``                        all four at once: the authors' controller
``y2_min_mjps``                        minimum inter-site heat flow [MJ/s] (the worked extension)
``det_min``                            regularity threshold on |det A| (1 % of the nominal value)
``osqp``                               table of OSQP settings (eps_abs, eps_rel, max_iter, …)
``compiled``                           compile the linearization to C (true)
``applied_input``                      "sampled" (the inner law at t_k, the paper's) or "stage_average"
                                       (its mean over the step along the predicted closed loop)
``terms``                              formulation terms, ``[[controller.terms]]`` tables: ``name`` (a
                                       registered term, :func:`controllers.terms.term_names`) or
                                       ``import`` ("module:factory", a user's own) + its settings;
                                       see :func:`controllers.regulation.scenario_terms`
``qp_path``                            "condensed" (default: predicted states eliminated, a dense
                                       solver), "direct" (OSQP on the tabulated DPP data map),
                                       "cvxpy" (``problem.solve``) or "sparse" (the full QP, a sparse
                                       solver); see :mod:`.problem`, :mod:`.condensed`, :mod:`.sparse`
``qp_solver``                          the condensed path's solver: "daqp" (default), "proxsuite",
                                       "piqp", "clarabel", "osqp"; the sparse path's (the full QP):
                                       "clarabel" (default), "piqp", "qpalm", "proxsuite"
``estimator``                          "perfect" (reads the plant's internal state: the paper's
                                       assumption, default) or "ekf" (estimates state and
                                       disturbances from the physical readings)
``estimator_settings``                 table for the EKF: ``sensors`` (signal names), ``disturbances``
                                       (parameter names: Q_L1, Q_L2, k_h1, k_h2, k_e1, k_e2, lam),
                                       ``noise_std`` (signal -> σ in its unit), ``process_std``
                                       (disturbance -> random-walk σ per Ts), ``state_std``
``backoff_sigma``                      band tightening in σ of the estimated mean pressure (3 with
                                       the EKF, 0 otherwise), added to ``backoff_kpa``
``offset_free``                        estimated parameters into the prediction and the y2 target
                                       (true; EKF only)
``nominal_y1_pu``                      power [p.u.] at which the y2 target sits on the estimated
                                       equilibrium line (1.0)
=====================================  ============================================================
"""
from __future__ import annotations

from typing import Any

from .condensed import CONDENSED_SOLVERS
from .controller import DEFAULT_Q_Z, DEFAULT_R, LTVMPC, ReplicationOptions
from .extensions import input_rate_penalty, min_heat_flow
from .problem import QP_PATHS
from .sparse import SPARSE_SOLVERS
from .transform import APPLIED_INPUTS

__all__ = ["LTVMPC", "ReplicationOptions", "from_settings", "min_heat_flow", "input_rate_penalty"]

_AUTHORS_KEYS = {"authors_input_weight_sign": "input_weight_sign",
                 "authors_open_chain_sensitivities": "open_chain_sensitivities",
                 "authors_hard_constraints": "hard_constraints",
                 "authors_upper_limits_only": "upper_limits_only"}
_KNOWN = {"horizon", "Q_z", "R", "poles_e", "poles_h", "substep_s", "sens_substep_s",
          "pressure_band_kpa",
          "backoff_kpa", "penalty_per_kpa", "u_min", "u_max", "authors_all", "y2_min_mjps",
          "det_min", "osqp", "compiled", "qp_path", "qp_solver", "applied_input", "terms",
          "estimator", "estimator_settings", "backoff_sigma", "offset_free", "nominal_y1_pu",
          *_AUTHORS_KEYS}
_ESTIMATOR_KEYS = {"sensors", "disturbances", "noise_std", "process_std", "state_std"}


def _numbers(value, n: int | None, key: str, problems: list[str]):
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        problems.append(f"{key} must be a list of numbers, got {value!r}")
        return None
    if n is not None and len(value) != n:
        problems.append(f"{key} needs {n} numbers, got {len(value)}")
        return None
    return [float(v) for v in value]


def from_settings(settings: dict[str, Any], ctx) -> LTVMPC:
    """Build the controller from a scenario's ``[controller]`` table and the context.

    Unknown keys and wrong types raise one :class:`ValueError` listing every problem.
    """
    problems: list[str] = []
    unknown = sorted(set(settings) - _KNOWN)
    if unknown:
        problems.append(f"unknown ltv_mpc setting(s): {', '.join(unknown)} "
                        f"(known: {', '.join(sorted(_KNOWN))})")
    kw: dict[str, Any] = {}
    for key in ("authors_all", "compiled", "offset_free", *_AUTHORS_KEYS):
        if key in settings and not isinstance(settings[key], bool):
            problems.append(f"{key} must be true or false, got {settings[key]!r}")
    if "horizon" in settings:
        h = settings["horizon"]
        if not isinstance(h, int) or isinstance(h, bool) or h < 1:
            problems.append(f"horizon must be a positive integer, got {h!r}")
        else:
            kw["horizon"] = h
    for key, n in (("Q_z", 9), ("R", None), ("poles_e", None), ("poles_h", None),
                   ("u_min", 2), ("u_max", 2)):
        if key in settings:
            vals = _numbers(settings[key], n, key, problems)
            if vals is not None:
                kw[key] = vals[0] if key == "R" and len(vals) == 1 else vals
    if "R" in kw and isinstance(kw["R"], list) and len(kw["R"]) not in (1, 2):
        problems.append(f"R needs 1 or 2 numbers (one weight per set-point), got {len(kw['R'])}")
    if "estimator" in settings and settings["estimator"] not in ("perfect", "ekf"):
        problems.append(f"estimator must be 'perfect' or 'ekf', got {settings['estimator']!r}")
    es = settings.get("estimator_settings", {})
    if not isinstance(es, dict):
        problems.append(f"estimator_settings must be a table, got {es!r}")
    else:
        for k in sorted(set(es) - _ESTIMATOR_KEYS):
            problems.append(f"estimator_settings.{k}: unknown key (known: {', '.join(sorted(_ESTIMATOR_KEYS))})")
        for k in ("sensors", "disturbances"):
            if k in es and not (isinstance(es[k], list) and all(isinstance(a, str) for a in es[k])):
                problems.append(f"estimator_settings.{k} must be a list of names, got {es[k]!r}")
        for k in ("noise_std", "process_std"):
            if k in es and not (isinstance(es[k], dict) and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in es[k].values())):
                problems.append(f"estimator_settings.{k} must be a table of positive numbers, got {es[k]!r}")
        if es and settings.get("estimator", "perfect") != "ekf":
            problems.append("estimator_settings need estimator = \"ekf\"")
    for key in ("substep_s", "sens_substep_s", "backoff_kpa", "penalty_per_kpa", "det_min",
                "y2_min_mjps", "backoff_sigma", "nominal_y1_pu"):
        if key in settings:
            v = settings[key]
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                problems.append(f"{key} must be a number, got {v!r}")
            elif key in ("substep_s", "sens_substep_s", "penalty_per_kpa") and v <= 0:
                problems.append(f"{key} must be > 0, got {v!r}")
            elif key in ("backoff_kpa", "det_min", "backoff_sigma") and v < 0:
                problems.append(f"{key} must be >= 0, got {v!r}")
    band = settings.get("pressure_band_kpa", ctx.constraints.pressure_band_kpa)
    if band is False or band is None or band == "none":
        band = None
    else:
        band = _numbers(band, 2, "pressure_band_kpa", problems)
        if band is not None and not band[0] < band[1]:
            problems.append(f"pressure_band_kpa needs lo < hi, got {band}")
    if "qp_path" in settings and settings["qp_path"] not in QP_PATHS:
        problems.append(f"qp_path must be one of {', '.join(map(repr, QP_PATHS))}, "
                        f"got {settings['qp_path']!r}")
    if "qp_solver" in settings and settings["qp_solver"] not in (*CONDENSED_SOLVERS, *SPARSE_SOLVERS):
        problems.append(f"qp_solver must be one of {', '.join(map(repr, CONDENSED_SOLVERS))} "
                        f"(condensed) or {', '.join(map(repr, SPARSE_SOLVERS))} (sparse), "
                        f"got {settings['qp_solver']!r}")
    if "applied_input" in settings and settings["applied_input"] not in APPLIED_INPUTS:
        problems.append(f"applied_input must be one of {', '.join(map(repr, APPLIED_INPUTS))}, "
                        f"got {settings['applied_input']!r}")
    if "osqp" in settings and not isinstance(settings["osqp"], dict):
        problems.append(f"osqp must be a table of OSQP settings, got {settings['osqp']!r}")
    named_terms = []
    if "terms" in settings:
        from controllers.regulation import scenario_terms
        named_terms, term_problems = scenario_terms(
            settings["terms"], params=ctx.params,
            band_kpa=band if band is not None else ctx.constraints.pressure_band_kpa)
        problems += term_problems
    if problems:
        raise ValueError("invalid ltv_mpc settings: " + "; ".join(problems))

    rep = ReplicationOptions.all() if settings.get("authors_all", False) else ReplicationOptions(
        **{field: bool(settings.get(key, False)) for key, field in _AUTHORS_KEYS.items()})
    if settings.get("authors_all", False) and any(settings.get(k) is False for k in _AUTHORS_KEYS):
        raise ValueError("invalid ltv_mpc settings: authors_all = true contradicts an authors_* = false")
    extra = []
    if "y2_min_mjps" in settings:
        extra.append(min_heat_flow(float(settings["y2_min_mjps"])))
    extra += named_terms
    kw.setdefault("u_min", list(ctx.constraints.u_min))
    kw.setdefault("u_max", list(ctx.constraints.u_max))
    kw.setdefault("Q_z", list(DEFAULT_Q_Z))
    kw.setdefault("R", list(DEFAULT_R))
    for key in ("substep_s", "sens_substep_s", "backoff_kpa", "penalty_per_kpa", "det_min",
                "backoff_sigma", "nominal_y1_pu"):
        if key in settings:
            kw[key] = float(settings[key])
    if settings.get("estimator", "perfect") == "ekf":
        kw["estimator"] = "ekf"
        est = dict(settings.get("estimator_settings", {}))
        for k in ("sensors", "disturbances"):
            if k in est:
                est[k] = tuple(est[k])
        kw["estimator_settings"] = est
        kw["offset_free"] = bool(settings.get("offset_free", True))
    return LTVMPC(ctx.params, ts_s=ctx.ts_s, pressure_band_kpa=band, replication=rep,
                  terms=extra, osqp=settings.get("osqp"),
                  compiled=settings.get("compiled", True), base_mw=ctx.base_mw,
                  qp_path=settings.get("qp_path", "condensed"),
                  qp_solver=settings.get("qp_solver"),
                  applied_input=settings.get("applied_input", "sampled"), **kw)
