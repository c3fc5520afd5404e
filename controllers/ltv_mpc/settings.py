"""The LTV-MPC's scenario settings, declared once (:mod:`districtfr.core.schema`): kind, default, unit, doc.

``[controller] type = "ltv_mpc"`` tables are validated against :class:`LTVMPCSettings` (in the same
pass as the rest of the scenario); :meth:`LTVMPCSettings.build` makes the controller. Python users may
keep calling :class:`~districtfr.controllers.ltv_mpc.controller.LTVMPC` with keyword arguments.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from districtfr.core.schema import array_of_tables, parse_settings, setting, settings_section

from .condensed import CONDENSED_SOLVERS
from .controller import DEFAULT_Q_Z, DEFAULT_R, LTVMPC, MAX_HORIZON, ReplicationOptions
from .extensions import min_heat_flow
from .linearize import DEFAULT_SENS_SUBSTEP_S, DEFAULT_SUBSTEP_S
from .problem import QP_PATHS
from .sparse import SPARSE_SOLVERS
from .transform import APPLIED_INPUTS, DEFAULT_POLES_E, DEFAULT_POLES_H

__all__ = ["LTVMPCSettings", "FROM_CONTEXT"]

#: default of a setting taken from the scenario's ``[constraints]`` (the controller context)
FROM_CONTEXT = "[constraints]"

_AUTHORS_KEYS = {"authors_input_weight_sign": "input_weight_sign",
                 "authors_open_chain_sensitivities": "open_chain_sensitivities",
                 "authors_hard_constraints": "hard_constraints",
                 "authors_upper_limits_only": "upper_limits_only"}


#: the keys of ``estimator_settings`` (the EKF's table)
ESTIMATOR_KEYS = ("disturbances", "gains", "gain_settle_s", "noise_std", "process_std", "prior_std",
                  "sensors", "state_std")


def _authors_consistent(values: dict, path: str) -> list[str]:
    if values.get("authors_all") and any(values.get(k) is False for k in _AUTHORS_KEYS):
        return [f"{path}authors_all: true contradicts an authors_* = false"]
    return []


def _estimator_needs_ekf(values: dict, path: str) -> list[str]:
    if values.get("estimator_settings") and values.get("estimator") != "ekf":
        return [f"{path}estimator_settings: need estimator = \"ekf\""]
    return []


def _horizon_bound(h: int) -> str | None:
    """The horizon bound :data:`~.controller.MAX_HORIZON` (building the QP grows with N)."""
    if not 1 <= h <= MAX_HORIZON:
        return f"horizon must be in 1…{MAX_HORIZON}, got {h}"
    return None


def _osqp_check(opts: dict) -> str | None:
    """The OSQP settings table (:func:`~.osqp_settings.osqp_problems`: names, kinds and ranges)."""
    from .osqp_settings import osqp_problems
    problems = osqp_problems(opts)
    return "; ".join(problems) if problems else None


def _is_positive(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


def _estimator_settings_check(es: dict) -> str | None:
    """The EKF's table: its keys (:data:`ESTIMATOR_KEYS`), names lists and positive σ tables."""
    out = []
    for k in sorted(set(es) - set(ESTIMATOR_KEYS)):
        out.append(f"estimator_settings.{k}: unknown key (known: {', '.join(ESTIMATOR_KEYS)})")
    for k in ("sensors", "disturbances", "gains"):
        if k in es and not (isinstance(es[k], list) and all(isinstance(a, str) for a in es[k])):
            out.append(f"estimator_settings.{k} must be a list of names, got {es[k]!r}")
    for k in ("noise_std", "process_std", "prior_std"):
        if k in es and not (isinstance(es[k], dict) and all(_is_positive(v) for v in es[k].values())):
            out.append(f"estimator_settings.{k} must be a table of positive numbers, got {es[k]!r}")
    return "; ".join(out) if out else None


@dataclass(frozen=True)
class LTVMPCSettings:
    """Settings of the proposed LTV-MPC (``[controller] type = "ltv_mpc"``)."""

    horizon: int = setting(5, "int", check=_horizon_bound,
                           doc=f"N, prediction stages of Ts (1…{MAX_HORIZON})")
    Q_z: tuple = setting(DEFAULT_Q_Z, "floats", length=9, min=0.0, doc="diagonal weight on z = ξ")
    R: tuple = setting(DEFAULT_R, "floats", length=(1, 2), scalar=True, min=0.0, min_exclusive=True,
                       doc="diagonal weight on v (one number: both)")
    poles_e: tuple = setting(DEFAULT_POLES_E, "floats", scalar=True, unit="1/s",
                             doc="inner-loop poles of the y1 chain")
    poles_h: tuple = setting(DEFAULT_POLES_H, "floats", scalar=True, unit="1/s",
                             doc="inner-loop poles of the y2 chain")
    substep_s: float = setting(DEFAULT_SUBSTEP_S, "float", unit="s", min=0.0, min_exclusive=True,
                               doc="RK4 step of the prediction")
    sens_substep_s: float | None = setting(DEFAULT_SENS_SUBSTEP_S, "float", unit="s", min=0.0,
                                           min_exclusive=True, doc="RK4 step of its sensitivities")
    pressure_band_kpa: tuple | None | str = setting(
        FROM_CONTEXT, "floats", length=2, nullable=True, increasing=True, unit="kPa",
        doc="[lo, hi] enforced on the prediction, or false for none (default: the context's band)")
    backoff_kpa: float = setting(0.0, "float", unit="kPa", min=0.0, doc="tightening of the band on the prediction")
    penalty_per_kpa: float | None = setting(None, "float", unit="1/kPa", min=0.0, min_exclusive=True,
                                            doc="ρ of the soft band (default 10·max diag Q_z)")
    u_min: tuple | str = setting(FROM_CONTEXT, "floats", length=2, doc="lower input limits (default: the context's)")
    u_max: tuple | str = setting(FROM_CONTEXT, "floats", length=2, doc="upper input limits (default: the context's)")
    authors_input_weight_sign: bool | None = setting(None, "bool", doc="replication option (ReplicationOptions)")
    authors_open_chain_sensitivities: bool | None = setting(None, "bool", doc="replication option")
    authors_hard_constraints: bool | None = setting(None, "bool", doc="replication option")
    authors_upper_limits_only: bool | None = setting(None, "bool", doc="replication option")
    authors_all: bool = setting(False, "bool", doc="all four replication options: the authors' controller")
    y2_min_mjps: float | None = setting(None, "float", unit="MJ/s",
                                        doc="minimum inter-site heat flow (the worked extension)")
    det_min: float | None = setting(None, "float", min=0.0,
                                    doc="regularity threshold on |det A| (default 1 % of the nominal value)")
    osqp: dict | None = setting(None, "table", check=_osqp_check,
                                doc="OSQP settings (eps_abs, eps_rel, max_iter, …; names and ranges checked)")
    compiled: bool = setting(True, "bool", doc="compile the linearization to C")
    applied_input: str = setting("sampled", "str", choices=APPLIED_INPUTS,
                                 doc="the inner law at t_k (the paper's) or its mean over the step")
    qp_path: str = setting("condensed", "str", choices=QP_PATHS,
                           doc="condensed: predicted states eliminated, a dense solver; direct: OSQP on the "
                               "tabulated DPP data map; cvxpy: problem.solve; sparse: the full QP, a sparse solver")
    qp_solver: str | None = setting(None, "str", choices=(*CONDENSED_SOLVERS, *SPARSE_SOLVERS),
                                    doc="the condensed path's solver (default daqp) or the sparse path's "
                                        "(default clarabel)")
    terms: tuple | None = setting(None, "any", check=array_of_tables,
                                  doc="formulation terms, [[controller.terms]] tables: name (a registered "
                                      "term) or import (\"module:factory\") + its settings; see "
                                      "districtfr.controllers.regulation.scenario_terms")
    estimator: str = setting("perfect", "str", choices=("perfect", "ekf"),
                             doc="perfect: reads the plant's internal state (the paper's assumption); ekf: "
                                 "estimates state and disturbances from the physical readings")
    estimator_settings: dict | None = setting(
        None, "table", check=_estimator_settings_check,
        doc="table for the EKF (estimator = \"ekf\"): sensors (signal names), disturbances (offsets "
            "estimable at rest, parameter names: Q_L1, Q_L2, k_h1, k_h2, k_e1, k_e2, lam), gains (estimated "
            "while the plant regulates, default e1, e2), noise_std (signal -> σ in its unit), process_std "
            "(disturbance -> random-walk σ per Ts), prior_std (disturbance -> prior σ), gain_settle_s "
            "(gains held after a reset [s]), state_std")
    backoff_sigma: float | None = setting(None, "float", unit="σ", min=0.0,
                                          doc="band tightening in σ of the estimated mean pressure, added to "
                                              "backoff_kpa (default 3 with the EKF, 0 otherwise)")
    offset_free: bool = setting(True, "bool", doc="estimated parameters into the prediction and the y2 target "
                                                  "(EKF only)")
    nominal_y1_pu: float = setting(1.0, "float", unit="p.u.",
                                   doc="power at which the y2 target sits on the estimated equilibrium line")

    schema_checks = (_authors_consistent, _estimator_needs_ekf)

    @classmethod
    def section(cls):
        """The schema of these settings (:class:`districtfr.core.schema.Section`)."""
        return settings_section(cls)

    @classmethod
    def parse(cls, raw, path: str = "", problems: list[str] | None = None):
        """``(settings, problems)``: every problem of ``raw`` listed with ``path`` + key."""
        return parse_settings(cls, raw, path, problems)

    def replication(self) -> ReplicationOptions:
        if self.authors_all:
            return ReplicationOptions.all()
        return ReplicationOptions(**{f: bool(getattr(self, k)) for k, f in _AUTHORS_KEYS.items()})

    def build(self, ctx) -> LTVMPC:
        """The controller for the context ``ctx`` (model, Ts, constraints, power base)."""
        c = ctx.constraints
        band = c.pressure_band_kpa if self.pressure_band_kpa == FROM_CONTEXT else self.pressure_band_kpa
        R = self.R[0] if len(self.R) == 1 else list(self.R)
        terms = [min_heat_flow(self.y2_min_mjps)] if self.y2_min_mjps is not None else []
        if self.terms is not None:
            from districtfr.controllers.regulation import scenario_terms
            named, problems = scenario_terms(list(self.terms), params=ctx.params,
                                             band_kpa=band if band is not None else c.pressure_band_kpa)
            if problems:
                raise ValueError("invalid ltv_mpc settings: " + "; ".join(problems))
            terms += named
        return LTVMPC(ctx.params, ts_s=ctx.ts_s, horizon=self.horizon, Q_z=list(self.Q_z), R=R,
                      poles_e=self.poles_e, poles_h=self.poles_h,
                      pressure_band_kpa=None if band is None else list(band),
                      backoff_kpa=self.backoff_kpa, penalty_per_kpa=self.penalty_per_kpa,
                      u_min=list(c.u_min if self.u_min == FROM_CONTEXT else self.u_min),
                      u_max=list(c.u_max if self.u_max == FROM_CONTEXT else self.u_max),
                      replication=self.replication(), terms=terms, substep_s=self.substep_s,
                      sens_substep_s=self.sens_substep_s,
                      det_min=self.det_min, osqp=self.osqp, compiled=self.compiled,
                      base_mw=ctx.base_mw, qp_path=self.qp_path, qp_solver=self.qp_solver,
                      applied_input=self.applied_input, **self._estimator_kw())

    def _estimator_kw(self) -> dict:
        kw = {"backoff_sigma": self.backoff_sigma, "nominal_y1_pu": self.nominal_y1_pu}
        if self.estimator == "ekf":
            est = dict(self.estimator_settings or {})
            for k in ("sensors", "disturbances", "gains"):
                if k in est:
                    est[k] = tuple(est[k])
            kw.update(estimator="ekf", estimator_settings=est, offset_free=self.offset_free)
        return kw
