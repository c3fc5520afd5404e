"""State and disturbance estimation: what the controller knows of the plant from its measurements.

* :class:`~districtfr.controllers.estimation.twosite.TwoSiteEKF` — extended Kalman filter on the symbolic
  model, augmented with parameter-offset disturbances (offset-free control), observability checked
  when it is built;
* :class:`~districtfr.controllers.estimation.twosite.PerfectEstimator` — the paper's full-state assumption
  (reads the plant's internal state), explicit and labelled;
* :mod:`~districtfr.controllers.estimation.kalman` — the generic EKF on compiled CasADi functions;
* :mod:`~districtfr.controllers.estimation.observability` — the Hautus detectability test.
"""
from .kalman import ExtendedKalmanFilter
from .observability import hautus
from .twosite import (
                      DEFAULT_DISTURBANCES,
                      DEFAULT_SENSORS,
                      DISTURBANCE_CHOICES,
                      Estimate,
                      ObservabilityError,
                      PerfectEstimator,
                      TwoSiteEKF,
)

ESTIMATORS = ("perfect", "ekf")

__all__ = ["ExtendedKalmanFilter", "hautus", "TwoSiteEKF", "PerfectEstimator", "Estimate",
           "ObservabilityError", "DEFAULT_DISTURBANCES", "DEFAULT_SENSORS", "DISTURBANCE_CHOICES",
           "ESTIMATORS"]
