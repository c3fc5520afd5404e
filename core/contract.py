"""The contract between the master loop, plants and controllers (below all three: it imports only
numpy and the model's parameters).

Conventions (written once, used everywhere):

* time in seconds; the master's k-th sampling instant is ``t_k = t0 + k·Ts`` from an integer k;
* states are the 13 normalized states of ``districtfr.models.twosite.equations`` (shape (13,)), inputs u (2,);
* physical signals carry their unit in the name: ``y1_mw``, ``y2_mjps``, ``pressure_kpa``;
* a controller never raises for a failed solve: it returns a :class:`Decision` whose ``status``
  says what happened and whose ``u`` is the fallback it chose.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from districtfr.models.twosite.params import TwoSiteParams

# The study's run-wide values, each defined once here; scenario defaults, controller defaults, the
# master, scoring and figures all read them from here. (The power base is a model parameter:
# ``TwoSiteParams.P_base``, read as ``params.base_mw``.)

#: sampling period Ts of the master and of every controller [s] (paper Sec. IV)
TS_S = 2.0
#: the pressure band promised to the customers (supply agreement, paper Sec. IV-A) [kPa]
PRESSURE_BAND_KPA = (730.0, 830.0)
#: Y1_nom, the nominal electric output around which regulation is offered [MW]
NOMINAL_MW = 5.0
#: Y1_AS, the regulation capability sold: regd = ±1 ↔ ±2 MW [MW]
AMPLITUDE_MW = 2.0


@dataclass(frozen=True)
class Measurement:
    """What the controller sees at t_k.

    ``signals`` the sensor readings in physical units, name -> value (``districtfr.models.twosite.sensors``:
    powers [MW], speeds [Hz], valve/fuel [p.u.], pressures [kPa], steam velocity [m/s], and the
    inputs ``u1``, ``u2`` applied over the previous step; noise, bias and quantization of the
    scenario's ``[sensors]`` included). This is what an estimator reads.
    ``x`` (13,) the plant's internal normalized state (normalized by the *plant's* parameters), or
    None when the plant exposes only measured signals: only the ``perfect`` estimator (the paper's
    full-state assumption) reads it. ``y1_mw``, ``y2_mjps``, ``pressure_kpa`` the plant's true
    outputs (what the run records and scores).
    """

    k: int
    t_s: float
    x: np.ndarray | None   # (13,) normalized states, or None
    y1_mw: float
    y2_mjps: float
    pressure_kpa: float
    signals: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Preview:
    """Reference preview from t_k: samples at t_k, t_k + dt, … (``n`` samples).

    ``dt_s`` [s] is the spacing of the samples (the run's Ts); a controller built for another Ts
    refuses the preview (:func:`check_preview_spacing`). ``y1_mw`` (n,) is the power reference;
    ``y2_mjps`` (n,) the inter-site heat-flow reference. ``regd`` (n,) is the normalized RegD value
    behind ``y1_mw`` (0 during the warm-up).
    """

    t_s: float
    dt_s: float
    y1_mw: np.ndarray
    y2_mjps: np.ndarray
    regd: np.ndarray


class SamplingTimeMismatch(ValueError):
    """A controller built for one sampling period asked to run at another."""


def same_sampling_time(a_s: float, b_s: float) -> bool:
    """Whether two sampling periods [s] are the same (to float round-off: 1e-9 relative)."""
    return abs(float(a_s) - float(b_s)) <= 1e-9 * max(abs(float(a_s)), abs(float(b_s)))


def check_preview_spacing(controller_ts_s: float, preview: Preview, name: str) -> None:
    """Raise :class:`SamplingTimeMismatch` naming both values if ``preview.dt_s`` is not the
    controller's Ts (a controller driven outside the master, which checks once before the run)."""
    if not same_sampling_time(controller_ts_s, preview.dt_s):
        raise SamplingTimeMismatch(f"controller {name!r} was built for Ts = {controller_ts_s:g} s, "
                                   f"the preview is sampled every {preview.dt_s:g} s")


class SolveStatus(enum.Enum):
    """Outcome of one controller decision; the value is the message a user reads."""

    OK = "solved"
    OK_INACCURATE = "solved to reduced accuracy"
    FALLBACK_SOLVER_FAILED = "solver failed: applied the shifted previous plan"
    FALLBACK_STALE = "solution failed verification against this step's data: applied the shifted previous plan"
    FALLBACK_NOMINAL_RESTART = "nominal trajectory diverged: restarted from the measured state"
    FALLBACK_NOMINAL_IRREGULAR = ("nominal trajectory irregular even from the measured state: "
                                  "applied the reference set-points, no QP solved")
    FALLBACK_INPUT_NONFINITE = "the control law gave a non-finite input: held the previous input"
    OPEN_LOOP = "open-loop law (no optimization)"

    @property
    def is_fallback(self) -> bool:
        return self.name.startswith("FALLBACK")


@dataclass
class Decision:
    """The controller's answer at t_k: the input to hold over [t_k, t_k+1] and what it cost.

    ``info`` holds scalar diagnostics (floats/ints/bools/str) that the master records as columns,
    e.g. ``{"slack_kpa": 0.0, "min_abs_det_A": 3.2e5, "t_lin_s": 0.002}``.
    """

    u: np.ndarray
    status: SolveStatus = SolveStatus.OK
    solve_time_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Plant(Protocol):
    """A plant the master can drive (the FMU through fmpy, or the Python model).

    A plant that exposes no internal state (an FMU with only inputs and measured outputs) returns
    None from ``x`` and ``step`` and offers ``measured_signals() -> {name: value}`` (the readings,
    ``districtfr.models.twosite.sensors`` names and units); one that exposes its state may return None from
    ``measured_signals`` (or lack it): its readings are then computed from the state with its own
    parameters. Optional: ``description`` (inputs, measured outputs, units, exposed states) and
    ``set_params(**changes)`` (parameter changes during a run)."""

    name: str

    def reset(self, x0: np.ndarray | None = None, t0_s: float = 0.0) -> None: ...

    def step(self, u: np.ndarray, dt_s: float) -> np.ndarray | None:
        """Advance ``dt_s`` with ``u`` held; return the state after the step (13,), or None."""

    @property
    def x(self) -> np.ndarray | None: ...

    @property
    def t_s(self) -> float: ...

    def outputs(self) -> dict[str, float]:
        """At least ``y1_mw``, ``y2_mjps``, ``pressure_kpa``."""

    def get_state(self) -> Any: ...

    def set_state(self, state: Any) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Controller(Protocol):
    """Decides u from a measurement and a reference preview, every Ts seconds.

    Optional ``reads_state`` (default True when absent): whether ``decide`` reads
    ``Measurement.x``; a controller that says False runs a plant that exposes no state."""

    name: str
    #: how many preview samples (including t_k) the controller wants
    preview_length: int
    #: the sampling period Ts [s] the controller was built for (its discretization, its preview
    #: spacing); None for a memoryless law that works at any Ts. The master refuses to run a
    #: controller whose ``ts_s`` differs from the run's.
    ts_s: float | None

    def reset(self, measurement: Measurement) -> None:
        """Called once before the first decision (warm-ups, compilation)."""

    def decide(self, measurement: Measurement, preview: Preview) -> Decision: ...


@dataclass(frozen=True)
class Constraints:
    """Operating limits shared by controllers and metrics.

    ``pressure_band_kpa`` is (low, high) or None (no pressure constraint); inputs are bounded by
    ``u_min`` ≤ u ≤ ``u_max`` (normalized fuel references).
    """

    pressure_band_kpa: tuple[float, float] | None = PRESSURE_BAND_KPA
    u_min: tuple[float, float] = (0.0, 0.0)
    u_max: tuple[float, float] = (1.0, 1.0)


@dataclass(frozen=True)
class ControllerContext:
    """What a controller factory receives besides its own settings.

    ``params`` is the prediction model's ``TwoSiteParams`` (by default the plant's), ``ts_s`` the
    sampling period [s] (the run's: the master refuses a controller built for another), ``base_mw``
    the power base [MW] (None: ``params.base_mw``). The heat-flow set-point reaches the controller
    with every :class:`Preview`.
    """

    params: Any
    ts_s: float = TS_S
    constraints: Constraints = Constraints()
    base_mw: float | None = None

    def __post_init__(self) -> None:
        if self.base_mw is None:
            base = getattr(self.params, "base_mw", None)
            if base is None:
                base = TwoSiteParams().base_mw
            object.__setattr__(self, "base_mw", float(base))
