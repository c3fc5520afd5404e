"""The plant description: one object per model package that says what the plant is (do-mpc's
``Model``), so that the loop, the recorder, the scenario parser, the FMU adapter, the supervisor and
the metrics read a plant's names, units and behaviour from it instead of knowing the plant.

A model package exports one object satisfying :class:`PlantModel` (``districtfr.models.twosite:PLANT``);
``districtfr.models.plant_model(name)`` finds it by name or import path.

Names follow the project's convention: a physical signal carries its unit in its name
(``y1_mw``, ``pressure_kpa``); the part before the first ``_`` is its *stem* (``y1``, ``pressure``),
from which the recorder and the metrics derive their column and key names
(:func:`reference_name`, :func:`stem_unit`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from districtfr.core.model import ModelSpec, Var

__all__ = ["Roles", "OperatingPoint", "PlantModel", "Safety", "reference_name", "stem_unit"]


def stem_unit(name: str) -> tuple[str, str]:
    """``"y1_mw"`` → ``("y1", "mw")``; a name without a unit part → ``(name, "")``."""
    stem, _, unit = name.partition("_")
    return stem, unit


def reference_name(output: str) -> str:
    """The recorded reference of an output: ``"y1_mw"`` → ``"y1_ref_mw"``."""
    stem, unit = stem_unit(output)
    return f"{stem}_ref_{unit}" if unit else f"{stem}_ref"


@dataclass(frozen=True)
class Roles:
    """What each output means to the loop and the metrics (names of :attr:`PlantModel.outputs`).

    ``power`` the power into the grid: the market's reference is for it (tracking error metrics);
    ``setpoints`` outputs held at a constant reference (deviation metrics); ``bands`` outputs held in
    the supply band (range, time outside, excursion); ``sites`` each site's band output (the same
    metrics per site); ``flows`` outputs whose sign must not reverse (reversal time)."""

    power: str
    setpoints: tuple[str, ...] = ()
    bands: tuple[str, ...] = ()
    sites: tuple[str, ...] = ()
    flows: tuple[str, ...] = ()


@dataclass(frozen=True)
class OperatingPoint:
    """The defaults a scenario starts from: ``nominal_mw`` the power around which regulation is
    offered, ``amplitude_mw`` the regulation offered, ``band_kpa`` the supply band promised to the
    customers (None: the plant promises none)."""

    nominal_mw: float
    amplitude_mw: float
    band_kpa: tuple[float, float] | None


@runtime_checkable
class Safety(Protocol):
    """What the supervisor needs of a plant to watch it (built by :meth:`PlantModel.safety`).

    ``state(m)`` the state it judges (the plant's, or the one its readings imply; None if neither);
    ``trip_reason(m, x)`` why measurement ``m`` is outside the safe region, or None;
    ``recovery_ok(m, x)`` whether it is back inside the (smaller) recovery region;
    ``safe_input(x)`` the safe law's input (nu,); ``summary()`` what the run's metadata records."""

    def state(self, m) -> np.ndarray | None: ...

    def trip_reason(self, m, x) -> str | None: ...

    def recovery_ok(self, m, x) -> bool: ...

    def safe_input(self, x) -> np.ndarray: ...

    def summary(self) -> dict: ...


@runtime_checkable
class PlantModel(Protocol):
    """A plant, described once (module docstring). Attributes:

    ``name`` the registry name; ``description`` one line; ``states``, ``inputs``, ``outputs``,
    ``readings`` the variables with units (:class:`~districtfr.core.model.Var`; inputs carry the
    actuators' range as ``min``/``max``; ``outputs`` are what a run records and scores, ``readings``
    what the plant's instruments measure, the applied inputs not included); ``roles``
    (:class:`Roles`); ``operating_point`` (:class:`OperatingPoint`); ``parameter_fields`` the
    schema of its parameters (:class:`~districtfr.core.schema.Field`, physical units) and
    ``safety_fields`` the supervisor settings it adds.
    """

    name: str
    description: str
    states: tuple[Var, ...]
    inputs: tuple[Var, ...]
    outputs: tuple[Var, ...]
    readings: tuple[Var, ...]
    roles: Roles
    operating_point: OperatingPoint
    parameter_fields: tuple
    safety_fields: tuple

    def make_params(self, **values) -> Any:
        """The parameter object (defaults overridden by ``values``); ValueError naming every bad one."""

    def parameter_values(self, params) -> dict[str, float]:
        """Every numeric model parameter by its FMU name (the model functions' parameter vector)."""

    def nominal(self, params) -> tuple[np.ndarray, np.ndarray]:
        """(x (nx,), u (nu,)) of the nominal operating point of ``params``."""

    def setpoint(self, output: str, params, power_mw: float) -> float:
        """The default reference of a set-point output at steady power ``power_mw``."""

    def read(self, x, params) -> dict[str, float]:
        """The exact readings at state ``x`` with the plant's own ``params`` (physical units)."""

    def state_from_readings(self, readings: Mapping[str, float], params, default=None) -> np.ndarray:
        """The state the readings imply (a static reconstruction; ``default`` for what is missing)."""

    def python_plant(self, params, *, substep_s: float | None = None):
        """The plant integrated in Python (:class:`~districtfr.core.contract.Plant`)."""

    def max_substep_s(self, params) -> float:
        """The largest integrator sub-step [s] that stays stable."""

    def fmu_spec(self, *, measured_only: bool = False) -> ModelSpec:
        """The model as the FMU builder exports it (states exposed, or only measured outputs)."""

    def safety(self, params, *, ts_s: float, band_kpa, u_min, u_max, settings: Mapping[str, Any]) -> Safety:
        """The supervisor's view of this plant (:class:`Safety`)."""
