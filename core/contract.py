"""The contract between the master loop, plants, estimators and controllers (below all of them: it
imports only numpy and the project's errors; a plant's names and sizes come from its description,
:class:`districtfr.core.plant.PlantModel`).

Conventions (written once, used everywhere):

* time in seconds; the master's k-th sampling instant is ``t_k = t0 + k·Ts`` from an integer k;
* states x (nx,) and inputs u (nu,) in the plant description's order and units;
* physical signals carry their unit in the name: ``y1_mw``, ``y2_mjps``, ``pressure_kpa``;
* a controller never raises for a failed solve: it returns a :class:`Decision` whose ``status``
  says what happened (``reason`` why, in the controller's own words) and whose ``u`` is the
  fallback it chose.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from districtfr.core.errors import InputError

#: sampling period Ts of the master and of every controller [s] (PJM's RegD signal; paper Sec. IV)
TS_S = 2.0


class _Named:
    """Values by name as attributes (``m.y1_mw`` for ``m.outputs["y1_mw"]``): the plant's names are
    the description's, not fields of the contract."""

    _lookup = ""

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        table = self.__dict__.get(self._lookup)
        if table is not None and name in table:
            return table[name]
        raise AttributeError(f"{type(self).__name__} has no field or {self._lookup[:-1]} {name!r}")


@dataclass(frozen=True)
class Measurement(_Named):
    """What the estimator and the controller see at t_k.

    ``x`` (nx,) the plant's internal state (in the plant's own units), or None when the plant
    exposes only measured signals; after an estimator stage, the estimate of it. ``outputs`` the
    plant's true outputs by name (what the run records and scores; also ``m.y1_mw``).
    ``signals`` the sensor readings in physical units, name -> value (the plant description's
    readings, and the inputs ``u1``, ``u2``, … applied over the previous step; noise, bias and
    quantization of the scenario's ``[sensors]`` included): what an estimator reads. ``estimate``
    the estimator stage's answer (None without one).
    """

    _lookup = "outputs"

    k: int
    t_s: float
    x: np.ndarray | None
    outputs: Mapping[str, float] = field(default_factory=dict)
    signals: Mapping[str, float] = field(default_factory=dict)
    estimate: Any = None


@dataclass(frozen=True)
class Preview(_Named):
    """Reference preview from t_k: samples at t_k, t_k + dt, … (``n`` samples).

    ``dt_s`` [s] is the spacing of the samples (the run's Ts); a controller built for another Ts
    refuses the preview (:func:`check_preview_spacing`). ``signal`` (n,) the market's normalized
    signal behind the power reference (0 during the warm-up); ``references`` output name -> (n,)
    reference (also ``pv.y1_mw``).
    """

    _lookup = "references"

    t_s: float
    dt_s: float
    signal: np.ndarray
    references: Mapping[str, np.ndarray] = field(default_factory=dict)


class SamplingTimeMismatch(InputError):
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
    """Outcome of one decision (the value is what a user reads); why, in the controller's words, is
    :attr:`Decision.reason`."""

    OK = "solved"
    OK_INACCURATE = "solved to reduced accuracy"
    FALLBACK = "fallback: no usable solution this step"
    OPEN_LOOP = "open-loop law (no optimization)"

    @property
    def is_fallback(self) -> bool:
        return self is SolveStatus.FALLBACK


@dataclass
class Decision:
    """The controller's answer at t_k: the input to hold over [t_k, t_k+1] and what it cost.

    ``reason`` a short phrase of the controller's own (``"solver_failed"``, ``"nominal_restart"``…;
    the controller documents its reasons), recorded beside the status; ``info`` scalar diagnostics
    (floats/ints/bools/str) that the master records as columns, e.g. ``{"slack_kpa": 0.0}``.
    """

    u: np.ndarray
    status: SolveStatus = SolveStatus.OK
    solve_time_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    reason: str = ""


@runtime_checkable
class Plant(Protocol):
    """A plant the master can drive (the FMU through fmpy, or the Python model).

    ``model`` is the plant's description (:class:`districtfr.core.plant.PlantModel`: names, units,
    readings) and ``params`` its parameters (the truth). A plant that exposes no internal state (an
    FMU with only inputs and measured outputs) returns None from ``x`` and ``step`` and offers
    ``measured_signals() -> {name: value}`` (the readings, in the description's names and units); one
    that exposes its state may return None from ``measured_signals`` (or lack it): its readings are
    then computed from the state with its own parameters. Optional: ``description`` (what an FMU
    exposes) and ``set_params(**changes)`` (parameter changes during a run)."""

    name: str
    model: Any
    params: Any

    def reset(self, x0: np.ndarray | None = None, t0_s: float = 0.0) -> None: ...

    def step(self, u: np.ndarray, dt_s: float) -> np.ndarray | None:
        """Advance ``dt_s`` with ``u`` held; return the state after the step (nx,), or None."""

    @property
    def x(self) -> np.ndarray | None: ...

    @property
    def t_s(self) -> float: ...

    def outputs(self) -> dict[str, float]:
        """The description's outputs it computes itself, by name (the others are read from its readings)."""

    def get_state(self) -> Any: ...

    def set_state(self, state: Any) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Controller(Protocol):
    """Decides u from a measurement and a reference preview, every Ts seconds.

    Optional ``reads_state`` (default True when absent): whether ``decide`` reads
    ``Measurement.x``; a controller that says False runs a plant that exposes no state. Optional
    ``estimator_stage()``: the :class:`Estimator` the controller asks for, which the master runs in
    front of it when its caller names none."""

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


@runtime_checkable
class Estimator(Protocol):
    """A loop stage between the measurement and the controller: ``update(measurement, u_prev)``
    returns an estimate with at least ``x`` (the state the controller then sees as
    ``Measurement.x``) and ``info`` (scalars recorded as ``info_`` columns); ``u_prev`` is the input
    applied over the last step. ``reset(measurement)`` sets its prior before the first step."""

    name: str
    info_keys: tuple[str, ...]

    def reset(self, measurement: Measurement | None = None) -> None: ...

    def update(self, measurement: Measurement, u_prev: np.ndarray) -> Any: ...


@dataclass(frozen=True)
class Constraints:
    """Operating limits shared by controllers and metrics.

    ``pressure_band_kpa`` is (low, high) or None (no pressure constraint); inputs are bounded by
    ``u_min`` ≤ u ≤ ``u_max`` (one entry per input; None: the plant description's input range).
    """

    pressure_band_kpa: tuple[float, float] | None = None
    u_min: tuple[float, ...] | None = None
    u_max: tuple[float, ...] | None = None

    def for_inputs(self, inputs) -> "Constraints":
        """These limits with ``u_min``/``u_max`` taken from the plant's ``inputs`` (its description's
        :class:`~districtfr.core.model.Var` ranges) where they are None."""
        lo = self.u_min if self.u_min is not None else tuple(float(v.min) for v in inputs)
        hi = self.u_max if self.u_max is not None else tuple(float(v.max) for v in inputs)
        return Constraints(self.pressure_band_kpa, tuple(lo), tuple(hi))


@dataclass(frozen=True)
class ControllerContext:
    """What a controller factory receives besides its own settings.

    ``params`` the prediction model's parameters (by default the plant's nominal ones), ``ts_s`` the
    sampling period [s] (the run's: the master refuses a controller built for another),
    ``constraints`` the scenario's limits, ``base_mw`` the power base [MW] (None:
    ``params.base_mw``), ``sensor_noise`` reading name -> σ in its unit at the nominal point (what
    the scenario's ``[sensors]`` declare; an estimator takes it as its noise model). The heat-flow
    set-point reaches the controller with every :class:`Preview`.
    """

    params: Any
    ts_s: float = TS_S
    constraints: Constraints = Constraints()
    base_mw: float | None = None
    sensor_noise: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.base_mw is None:
            base = getattr(self.params, "base_mw", None)
            if base is not None:
                object.__setattr__(self, "base_mw", float(base))
