"""State and disturbance estimation: what the controller knows of the plant from its measurements.

An estimator is a stage of the loop (measure → estimate → decide,
:class:`districtfr.core.contract.Estimator`): any controller whose settings carry the
:class:`EstimatorChoice` fields gets one (:func:`make_estimator`), so the proposed LTV-MPC, the NMPC
and the do-mpc peer all run on measured signals.

* :class:`~districtfr.controllers.estimation.twosite.TwoSiteEKF` — extended Kalman filter on the
  symbolic model, augmented with parameter-offset disturbances (offset-free control), observability
  checked when it is built;
* :class:`~districtfr.controllers.estimation.twosite.PerfectEstimator` — the paper's full-state
  assumption (reads the plant's internal state), explicit and labelled;
* :mod:`~districtfr.controllers.estimation.kalman` — the generic EKF on compiled CasADi functions;
* :mod:`~districtfr.controllers.estimation.observability` — the Hautus detectability test.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from districtfr.core.schema import is_finite_number, setting

from .kalman import ExtendedKalmanFilter
from .observability import hautus
from .twosite import (
    DEFAULT_DISTURBANCES,
    DEFAULT_NOISE_STD,
    DEFAULT_SENSORS,
    DISTURBANCE_CHOICES,
    Estimate,
    ObservabilityError,
    PerfectEstimator,
    TwoSiteEKF,
)

ESTIMATORS = ("perfect", "ekf")
#: the keys of ``estimator_settings`` (the EKF's table)
ESTIMATOR_KEYS = ("disturbances", "gains", "gain_settle_s", "noise_std", "process_std", "prior_std",
                  "sensors", "state_std")
#: the EKF's RK4 step [s] when the controller has no prediction step of its own
DEFAULT_EKF_SUBSTEP_S = 0.05

__all__ = ["ExtendedKalmanFilter", "hautus", "TwoSiteEKF", "PerfectEstimator", "Estimate",
           "ObservabilityError", "DEFAULT_DISTURBANCES", "DEFAULT_SENSORS", "DISTURBANCE_CHOICES",
           "ESTIMATORS", "ESTIMATOR_KEYS", "EstimatorChoice", "OwnEstimatorStage", "make_estimator"]


def _is_positive(v) -> bool:
    return is_finite_number(v) and v > 0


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


def _estimator_needs_ekf(values: dict, path: str) -> list[str]:
    if values.get("estimator_settings") and values.get("estimator") != "ekf":
        return [f"{path}estimator_settings: need estimator = \"ekf\""]
    return []


@dataclass(frozen=True)
class EstimatorChoice:
    """The settings of a controller's estimator stage, declared once for every controller that has
    one (its settings class derives from this)."""

    estimator: str = setting("perfect", "str", choices=ESTIMATORS,
                             doc="perfect: reads the plant's internal state (the paper's assumption); ekf: "
                                 "estimates state and disturbances from the physical readings")
    estimator_settings: dict | None = setting(
        None, "table", check=_estimator_settings_check,
        doc="table for the EKF (estimator = \"ekf\"): sensors (signal names), disturbances (offsets "
            "estimable at rest, parameter names: Q_L1, Q_L2, k_h1, k_h2, k_e1, k_e2, lam), gains (estimated "
            "while the plant regulates, default e1, e2), noise_std (signal -> σ in its unit), process_std "
            "(disturbance -> random-walk σ per Ts), prior_std (disturbance -> prior σ), gain_settle_s "
            "(gains held after a reset [s]), state_std")

    schema_checks = (_estimator_needs_ekf,)

    def estimator_stage(self, ctx, *, substep_s: float = DEFAULT_EKF_SUBSTEP_S, compiled: bool = True):
        """The estimator stage these settings ask for (:func:`make_estimator`); a controller with a
        prediction of its own passes its RK4 step, so that estimate and prediction integrate alike."""
        return make_estimator(self.estimator, self.estimator_settings, ctx, substep_s=substep_s,
                              compiled=compiled)


class OwnEstimatorStage:
    """For a controller with ``params``, ``ts_s`` and ``settings`` (an :class:`EstimatorChoice`):
    :meth:`estimator_stage`, the stage its settings ask for, built for its own prediction model. The
    master runs it in front of the controller when the caller names no estimator, so that
    ``run(plant, LTVMPC(settings=LTVMPCSettings(estimator="ekf")), ...)`` does estimate."""

    def estimator_stage(self):
        from districtfr.core.contract import ControllerContext
        return self.settings.estimator_stage(ControllerContext(params=self.params, ts_s=self.ts_s))


def make_estimator(kind: str, settings: Mapping[str, Any] | None, ctx, *,
                   substep_s: float = DEFAULT_EKF_SUBSTEP_S, compiled: bool = True):
    """The estimator stage ``kind`` ("perfect" or "ekf") with its ``settings`` (the EKF's keywords,
    :data:`ESTIMATOR_KEYS`) for the controller context ``ctx``.

    The EKF is told the scenario's declared sensor noise (``ctx.sensor_noise``: σ at the nominal
    readings), never below its own default σ of that signal, for every signal whose ``noise_std``
    the settings do not give themselves."""
    if kind not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {kind!r}")
    if kind == "perfect":
        if settings:
            raise ValueError("estimator_settings are for estimator = \"ekf\"")
        return PerfectEstimator(ctx.params)
    kw = dict(settings or {})
    for k in ("sensors", "disturbances", "gains"):
        if k in kw:
            kw[k] = tuple(kw[k])
    if ctx.sensor_noise:
        given = dict(kw.get("noise_std", {}))
        for name, sigma in ctx.sensor_noise.items():
            if name not in given and math.isfinite(sigma) and sigma > 0:
                given[name] = max(sigma, DEFAULT_NOISE_STD.get(name, 0.0))
        kw["noise_std"] = given
    kw.setdefault("substep_s", substep_s)
    return TwoSiteEKF(ctx.params, ctx.ts_s, compiled=compiled, **kw)
