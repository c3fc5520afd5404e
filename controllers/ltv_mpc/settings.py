"""The LTV-MPC's settings, declared once (:mod:`districtfr.core.schema`): kind, default, unit, doc.

``[controller] type = "ltv_mpc"`` tables are validated against :class:`LTVMPCSettings` (in the same
pass as the rest of the scenario), and so is a settings object made in Python (its ``__post_init__``);
the controller takes it whole: ``LTVMPC(params, ts_s, settings)``.
"""
from __future__ import annotations

from dataclasses import dataclass

from districtfr.controllers.estimation import EstimatorChoice
from districtfr.controllers.tracking import DEFAULT_Q_Z, DEFAULT_R
from districtfr.core.schema import array_of_tables, parse_settings, setting, settings_section, validate_settings

from .linearize import DEFAULT_SENS_SUBSTEP_S, DEFAULT_SUBSTEP_S
from .solvers import CONDENSED_SOLVERS, QP_PATHS, SPARSE_SOLVERS
from .transform import APPLIED_INPUTS, DEFAULT_POLES_E, DEFAULT_POLES_H

__all__ = ["LTVMPCSettings", "ReplicationOptions", "FROM_CONTEXT", "MAX_HORIZON"]

#: default of a setting taken from the scenario's ``[constraints]`` (the controller context)
FROM_CONTEXT = "[constraints]"

#: the longest horizon accepted: building the QP grows with N (measured on this project's 2-core
#: machine: N = 20 41 s, N = 50 108 s, N = 100 267 s; N = 2000 did not finish in 300 s)
MAX_HORIZON = 100

_AUTHORS_KEYS = {"authors_input_weight_sign": "input_weight_sign",
                 "authors_open_chain_sensitivities": "open_chain_sensitivities",
                 "authors_hard_constraints": "hard_constraints",
                 "authors_upper_limits_only": "upper_limits_only"}


@dataclass(frozen=True)
class ReplicationOptions:
    """The paper authors' defects, each off by default (the project's documentation of the
    controller names them).

    ``input_weight_sign``: +2·v_dᵀR̄ linear term (biases v toward −v_d); ``open_chain_sensitivities``:
    F_z, G_w from the open integrator chains; ``hard_constraints``: hard pressure band, no
    infeasibility handling; ``upper_limits_only``: only u ≤ u_max mapped to (y1, y2).
    """

    input_weight_sign: bool = False
    open_chain_sensitivities: bool = False
    hard_constraints: bool = False
    upper_limits_only: bool = False

    @classmethod
    def all(cls) -> "ReplicationOptions":
        return cls(True, True, True, True)


def _authors_consistent(values: dict, path: str) -> list[str]:
    if values.get("authors_all") and any(values.get(k) is False for k in _AUTHORS_KEYS):
        return [f"{path}authors_all: true contradicts an authors_* = false"]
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


@dataclass(frozen=True)
class LTVMPCSettings(EstimatorChoice):
    """Settings of the proposed LTV-MPC (``[controller] type = "ltv_mpc"``). Every field has its
    scenario key's name; ``pressure_band_kpa``, ``u_min`` and ``u_max`` default to the context's
    limits (:data:`FROM_CONTEXT`)."""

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
    backoff_sigma: float | None = setting(None, "float", unit="σ", min=0.0,
                                          doc="band tightening in σ of the estimated mean pressure, added to "
                                              "backoff_kpa (default 3 with the EKF, 0 otherwise)")
    offset_free: bool = setting(True, "bool", doc="estimated parameters into the prediction and the y2 target "
                                                  "(EKF only)")
    nominal_y1_pu: float = setting(1.0, "float", unit="p.u.",
                                   doc="power at which the y2 target sits on the estimated equilibrium line")

    schema_checks = (_authors_consistent, *EstimatorChoice.schema_checks)

    def __post_init__(self) -> None:
        validate_settings(self)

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

    def estimator_stage(self, ctx, **kw):
        """The estimator stage (:func:`~districtfr.controllers.estimation.make_estimator`), its RK4
        step the prediction's and compiled as the prediction is."""
        return super().estimator_stage(ctx, substep_s=self.substep_s, compiled=self.compiled)
