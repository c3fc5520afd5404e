"""A plant as an FMI 2.0 or 3.0 co-simulation FMU driven through fmpy (``districtfr.core.contract.Plant``).

Any FMI 2.0 or 3.0 CS FMU whose variables can be mapped onto the interface of a plant description
(:class:`districtfr.core.plant.PlantModel`, ``model``) works:

========================  ===========  ==============================================================
interface name            causality    meaning
========================  ===========  ==============================================================
the model's inputs        input        e.g. the two-site plant's fuel references ``u1``, ``u2`` [-]
its interface outputs     output       what the FMU computes itself (``model.interface_outputs``; the
                                       two-site plant's ``y1_mw``, ``y2_mjps``, ``pressure_kpa``)
its states                output       optional: none of them, or all (outputs or locals)
its readings              output       optional: the measured signals (two-site: ``pe1_mw``,
                                       ``f1_dev_hz``, ``p1_kpa``, ``steam_velocity_mps``, … in their
                                       units)
========================  ===========  ==============================================================

**What the plant exposes** (:attr:`FMUPlant.description`). An FMU that declares the states as
outputs (``fmus/TwoSiteDHC.fmu``) exposes its state: :attr:`FMUPlant.x` is the state and the
readings are computed from it with the plant's parameters, as for the Python plant. An FMU that
declares none of them as outputs exposes only its inputs and measured outputs
(``cosim fmu build --measured-only`` → ``fmus/TwoSiteDHCMeasured.fmu``, or any FMU with that
interface): :attr:`FMUPlant.x` is None and :meth:`FMUPlant.measured_signals` reads the measured
outputs; only a controller behind an estimator can run it. An FMU that declares some of them as
outputs, or whose variable map names a state, is read as exposing its state: then all are needed
(as outputs or locals) and each missing one is named. Start values: where all state names exist as
continuous variables that accept a start value (FMI: ``initial`` exact/approx, outputs or locals),
the initial state is set by name before initialization, as for the full FMU; otherwise the FMU
starts from its own start values and an explicit ``x0`` is refused.

``variable_map`` maps interface names (and parameter names) to the FMU's own variable names, e.g.
``{"u1": "fuel_ref_gt1", "y1_mw": "P_grid"}``; names not in the map are looked up as they are.
:func:`check_interface` verifies every required variable at load time — name, type (Real /
Float64), causality and unit (:func:`interface_names` ``.units``; a compatible unit is converted,
e.g. W read as MW × 1e-6, another quantity or a missing unit is refused) — and raises one
:class:`FMUInterfaceError` that lists *all* problems. Before that, the archive's entry names are
checked and fmpy's validation runs (an invalid FMU is refused unless ``allow_invalid``); before any
native code is loaded, it is extracted within limits and its recorded binary hash verified
(:mod:`districtfr.cosim.plants.archive`).

The FMI calls themselves are :class:`~districtfr.cosim.plants.fmi.FMUInstance` (any CS FMU).
:meth:`FMUPlant.reset` walks the lifecycle again (terminate → free → instantiate …) so a reset
plant is a fresh instance, not one patched in place. Inputs are held over a communication step
(zero-order hold): ``step(u, dt)`` sets the inputs, then calls ``doStep(t, dt)``. Communication
times come from an integer step count, ``t = t_seg + k·dt`` (a new segment starts whenever ``dt``
changes), never from repeated addition.
"""
from __future__ import annotations

import ctypes
import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from districtfr.core.clock import StepClock
from districtfr.core.schema import is_finite_number
from districtfr.core.units import SI_BASE, UNITS
from districtfr.cosim.plants.fmi import FMUInstance, FMUInterfaceError, FMUStepError, extract_checked, read_checked

__all__ = [
    "FMUInterfaceError",
    "FMUStepError",
    "FMUInterface",
    "FMUInstance",
    "FMUPlant",
    "FMUPlantState",
    "PlantDescription",
    "InterfaceNames",
    "check_interface",
    "interface_names",
    "SUBSTEP_NAME",
]

SUBSTEP_NAME = "substep_s"


@dataclass(frozen=True)
class InterfaceNames:
    """The names (and units) an FMU of one plant description maps onto: ``inputs``, ``outputs``
    (what the FMU must compute itself), ``states``, ``measured`` (the readings it may output),
    ``parameters`` (the model functions' parameter names, e.g. ``friction_abs``), ``fields`` (the
    fields of the model's parameter object, e.g. ``friction_law``), ``units`` name -> unit of every
    interface name, ``mappable`` the names a variable map may translate."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    states: tuple[str, ...]
    measured: tuple[str, ...]
    parameters: tuple[str, ...]
    fields: frozenset[str]
    units: Mapping[str, str]
    mappable: frozenset[str]

    @property
    def required(self) -> tuple[str, ...]:
        """What every FMU of the plant must have (the states and further readings are optional)."""
        return self.inputs + self.outputs


@functools.lru_cache(maxsize=16)
def interface_names(model) -> InterfaceNames:
    """The :class:`InterfaceNames` of a plant description (computed once per description)."""
    inputs = tuple(v.name for v in model.inputs)
    outputs = tuple(getattr(model, "interface_outputs", None) or (v.name for v in model.outputs))
    states = tuple(v.name for v in model.states)
    measured = tuple(v.name for v in model.readings)
    parameters = tuple(model.parameter_values(model.make_params()))
    fields_ = frozenset(f.name for f in model.parameter_fields)
    units = {v.name: v.unit for v in model.inputs}
    units.update({v.name: v.unit for v in model.outputs})
    units.update({v.name: v.unit for v in model.states})
    units.update({v.name: v.unit for v in model.readings})
    units.update({f.name: f.unit for f in model.parameter_fields if f.unit})
    units[SUBSTEP_NAME] = "s"
    mappable = (frozenset(inputs + outputs + states + measured + parameters) | {SUBSTEP_NAME})
    return InterfaceNames(inputs, outputs, states, measured, parameters, fields_, units, mappable)


@dataclass(frozen=True)
class FMUInterface:
    """The resolved interface: interface name → (FMU variable name, value reference).

    ``inputs``, ``outputs``, ``states`` (all exposed as outputs, or none) in interface order;
    ``measured`` the measured signals the FMU outputs as (interface name, value reference), in the
    description's order of readings; ``parameters`` for every requested parameter;
    ``state_starts`` the state variables whose start values can be set before initialization
    (FMI 2.0: ``initial`` is ``exact`` or ``approx``; outputs or locals), or none;
    ``states_settable`` = bool(``state_starts``).
    """

    inputs: tuple[tuple[str, int], ...]
    outputs: tuple[tuple[str, int], ...]
    states: tuple[tuple[str, int], ...]
    parameters: Mapping[str, tuple[str, int]]
    states_settable: bool
    can_get_set_state: bool
    can_serialize_state: bool
    model_identifier: str
    guid: str
    fmi_version: int = 2
    #: interface value = FMU value × scale (unit conversion, e.g. 1e-3 for an output in W read as
    #: kW), in the order of ``inputs``, ``outputs``, ``states`` and by parameter name
    input_scales: tuple[float, ...] = ()
    output_scales: tuple[float, ...] = ()
    state_scales: tuple[float, ...] = ()
    parameter_scales: Mapping[str, float] = field(default_factory=dict)
    measured: tuple[tuple[str, int], ...] = ()
    measured_scales: tuple[float, ...] = ()
    state_starts: tuple[tuple[str, int], ...] = ()

    @property
    def exposes_state(self) -> bool:
        return bool(self.states)


@dataclass(frozen=True)
class PlantDescription:
    """What a plant offers the loop: ``inputs`` and ``outputs`` (the measured signals it reads
    out, interface names), ``units`` name -> unit, ``states`` the state names it exposes (empty:
    none, the plant is known only through its measurements)."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    units: Mapping[str, str]
    states: tuple[str, ...] = ()

    @property
    def exposes_state(self) -> bool:
        return bool(self.states)




def _unit_table(model_description) -> dict[str, tuple[tuple[float, ...], float, float]]:
    """unit name → (SI exponents, factor, offset) from the FMU's <UnitDefinitions>."""
    out = {}
    for u in getattr(model_description, "unitDefinitions", None) or []:
        b = u.baseUnit
        if b is not None:
            out[u.name] = (tuple(float(getattr(b, k, 0) or 0) for k in SI_BASE),
                           float(b.factor if b.factor is not None else 1.0),
                           float(b.offset if b.offset is not None else 0.0))
    return out


def _known_unit(name: str | None, fmu_units) -> tuple[tuple[float, ...], float, float] | None:
    if name is None or name == "":
        return None
    if name in fmu_units:
        return fmu_units[name]
    if name in UNITS:
        d = UNITS[name]
        return tuple(float(d.get(k, 0)) for k in SI_BASE), float(d.get("factor", 1.0)), 0.0
    return None


def _unit_scale(unit: str | None, expected: str | None, fmu_units) -> tuple[float, str | None]:
    """(scale, problem): interface value = FMU value × scale; problem None when compatible."""
    if expected is None:
        return 1.0, None
    exp = _known_unit(expected, {})
    dimensionless = exp is not None and not any(exp[0])
    if not unit:
        if dimensionless:
            return 1.0, None
        return 1.0, f"declares no unit; need {expected}"
    got = _known_unit(unit, fmu_units)
    if got is None or exp is None:
        if unit == expected:
            return 1.0, None
        return 1.0, f"unit {unit!r} has no definition this check knows; need {expected}"
    if got[0] != exp[0]:
        return 1.0, f"unit {unit!r} is not compatible with {expected} (a different quantity)"
    if got[2] != exp[2]:
        return 1.0, f"unit {unit!r} has an offset against {expected}; affine units are not converted"
    return got[1] / exp[1], None


def _by_name(model_description) -> dict[str, Any]:
    return {v.name: v for v in model_description.modelVariables}


def check_interface(model_description, model, variable_map: Mapping[str, str] | None = None, *,
                    parameters: tuple[str, ...] | list[str] = (), path: str = "FMU") -> FMUInterface:
    """Check ``model_description`` (from ``fmpy.read_model_description``) against the interface of
    the plant description ``model`` (:func:`interface_names`).

    Parameters
    ----------
    model_description : fmpy ModelDescription
    model : the plant description (:class:`districtfr.core.plant.PlantModel`)
    variable_map : mapping interface name → FMU variable name, optional
        Keys must be interface names (inputs, outputs, states, measured signals), model parameter
        names or ``substep_s``. Naming a state requires all of them (outputs or locals).
    parameters : names (interface spelling) of parameters that will be set; each must be a Real
        variable with causality ``parameter``.
    path : used in the error message.

    Returns
    -------
    FMUInterface

    Raises
    ------
    FMUInterfaceError
        Listing every problem: not FMI 2.0, no co-simulation interface, unknown map keys, map targets
        that do not exist, missing variables (a state missing where others are present), wrong
        type (not Real), wrong causality, incompatible unit.
    """
    names = interface_names(model)
    vmap = dict(variable_map or {})
    problems: list[str] = []
    version = str(model_description.fmiVersion)
    if version not in ("2.0", "3.0"):
        problems.append(f"fmiVersion is {model_description.fmiVersion!r}; need '2.0' or '3.0'")
    real = "Float64" if version == "3.0" else "Real"
    units = _unit_table(model_description)
    scales: dict[str, float] = {}
    cs = model_description.coSimulation
    if cs is None:
        problems.append("no <CoSimulation> element: the FMU does not support co-simulation")
    for key in sorted(set(vmap) - names.mappable - set(parameters)):
        problems.append(f"variable map key {key!r} is not a plant interface name "
                        f"(inputs {names.inputs}, outputs {names.outputs}, the {len(names.states)} "
                        f"states, a measured signal, or a parameter)")
    for key, target in sorted(vmap.items()):
        if not isinstance(target, str) or not target:
            problems.append(f"variable map {key!r} → {target!r}: the target must be a variable name")
    variables = _by_name(model_description)

    def resolve(name: str, allowed: tuple[str, ...], what: str) -> tuple[str, int] | None:
        fmu_name = vmap.get(name, name)
        shown = name if fmu_name == name else f"{name} (mapped to {fmu_name!r})"
        v = variables.get(fmu_name) if isinstance(fmu_name, str) else None
        if v is None:
            problems.append(f"{what} {shown}: missing (no variable named {fmu_name!r})")
            return None
        ok = True
        if v.type != real:
            problems.append(f"{what} {shown}: type is {v.type}, need {real}")
            ok = False
        if v.causality not in allowed:
            problems.append(f"{what} {shown}: causality is {v.causality!r}, need "
                            + " or ".join(repr(a) for a in allowed))
            ok = False
        unit = v.unit or (v.declaredType.unit if getattr(v, "declaredType", None) is not None else None)
        scale, why = _unit_scale(unit, names.units.get(name), units)
        if why:
            problems.append(f"{what} {shown}: {why}")
            ok = False
        scales[name] = scale
        return (fmu_name, int(v.valueReference)) if ok else None

    def var(name: str):
        v = variables.get(vmap.get(name, name))
        return v if v is not None and isinstance(vmap.get(name, name), str) else None

    inputs = [resolve(n, ("input",), "input") for n in names.inputs]
    outputs = [resolve(n, ("output",), "output") for n in names.outputs]
    # The state is exposed when the FMU declares it as outputs (all of them) or the map names it; an FMU
    # with none of them as outputs exposes only its measured signals (the measured-only plant).
    as_output = [n for n in names.states if (v := var(n)) is not None and v.causality == "output"]
    if as_output or any(n in vmap for n in names.states):
        states = [resolve(n, ("output", "local"), "state") for n in names.states]
    else:
        states = []
    out_by_name = dict(zip(names.outputs, outputs))
    measured = [(n, out_by_name[n] if n in out_by_name else resolve(n, ("output",), "measured output"))
                for n in names.measured
                if n in names.outputs or ((v := var(n)) is not None and v.causality == "output")]
    params = {n: resolve(n, ("parameter",), "parameter") for n in parameters}
    if problems:
        raise FMUInterfaceError(path, problems)

    def settable(name: str) -> bool:
        v = var(name)
        return (v is not None and v.type == real and v.causality in ("output", "local")
                and v.variability == "continuous" and v.initial in ("exact", "approx"))

    starts = ([(vmap.get(n, n), int(var(n).valueReference)) for n in names.states]
              if all(settable(n) for n in names.states) else [])
    for n in names.states:   # start values of locals: interface value = FMU value × scale
        if starts and n not in scales:
            v = var(n)
            unit = v.unit or (v.declaredType.unit if getattr(v, "declaredType", None) is not None else None)
            scales[n] = _unit_scale(unit, names.units.get(n), units)[0]

    return FMUInterface(
        inputs=tuple(inputs), outputs=tuple(outputs), states=tuple(states),
        parameters=dict(params),
        states_settable=bool(starts),
        state_starts=tuple(starts),
        measured=tuple((n, m[1]) for n, m in measured),
        measured_scales=tuple(scales[n] for n, _ in measured),
        can_get_set_state=bool(cs.canGetAndSetFMUstate),
        can_serialize_state=bool(cs.canSerializeFMUstate),
        model_identifier=cs.modelIdentifier, guid=model_description.guid,
        fmi_version=3 if version == "3.0" else 2,
        input_scales=tuple(scales[n] for n in names.inputs),
        output_scales=tuple(scales[n] for n in names.outputs),
        state_scales=tuple(scales.get(n, 1.0) for n in names.states),
        parameter_scales={n: scales[n] for n in parameters},
    )


@dataclass(frozen=True)
class FMUPlantState:
    """A snapshot for pause/resume: time [s], the 13 states (None for a plant that exposes no
    state) and, where the FMU can serialize its state, the serialized FMU state (bytes; exact,
    including any internal variables)."""

    t_s: float
    x: np.ndarray | None
    serialized: bytes | None = field(default=None, repr=False)


def _split_overrides(model, overrides: Mapping[str, Any]) -> tuple[Any, dict[str, float], list[str]]:
    """(model parameters, values to set by interface parameter name, problems).

    Fields of the model's parameter object define the parameters (``model.make_params``); every
    parameter value they give or change is set in the FMU under its FMU name (the two-site plant's
    ``friction_law`` becomes ``friction_abs``); any other name is an FMU parameter set as given."""
    names = interface_names(model)
    model_kw = {k: v for k, v in overrides.items() if k in names.fields}
    extra = {k: v for k, v in overrides.items() if k not in names.fields}
    problems: list[str] = []
    try:
        params = model.make_params(**model_kw)
    except (TypeError, ValueError) as exc:
        problems.append(str(exc))
        params = model.make_params()
    default = model.parameter_values(model.make_params())
    to_set = {n: v for n, v in model.parameter_values(params).items() if n in model_kw or v != default[n]}
    for k, v in extra.items():
        if not is_finite_number(v):
            problems.append(f"parameter {k}={v!r} must be a finite number")
        else:
            to_set[k] = v
    return params, {k: float(v) for k, v in to_set.items()}, problems


class FMUPlant:
    """An FMI 2.0 or 3.0 co-simulation FMU behind the ``districtfr.core.contract.Plant`` protocol.

    Parameters
    ----------
    model : the plant description whose interface the FMU has (:class:`districtfr.core.plant.PlantModel`).
    path : path of the ``.fmu`` file.
    params_overrides : mapping, optional
        Parameter values set before initialization. Fields of the model's parameter object (the
        two-site plant's ``friction_law`` becomes ``friction_abs``) also define :attr:`params`, whose
        nominal point is the default initial state; any other name must be a real (FMI 3: Float64)
        parameter of the FMU (through ``variable_map``).
    variable_map : mapping interface name → FMU variable name, optional (see module docstring).
    substep_s : float, optional
        Internal integrator sub-step [s], set through the FMU's ``substep_s`` parameter; ``None``
        keeps the FMU's default.
    instance_name : FMI instance name (distinct names help reading FMU logs of several instances).
    x0, t0_s : initial state (nx,) and time [s]; ``x0=None`` is the nominal point of :attr:`params`
        (as for the model's Python plant).
    allow_invalid : bool
        Load an FMU that ``fmpy``'s validation finds problems in (they are kept in
        :attr:`validation_problems`); by default such an FMU is refused with the problems listed.

    Attributes
    ----------
    params : the model parameters the FMU was given (the truth the run's readings are computed with).
    interface : FMUInterface the resolved value references, FMI version and unit scales.
    log : list[str] messages the FMU logged (most recent last; at most 1000 kept).
    validation_problems : list[str] what ``fmpy.validation.validate_fmu`` reported (empty if valid).
    instance : FMUInstance the FMI instance underneath.
    """

    def __init__(self, model, path, *, params_overrides: Mapping[str, Any] | None = None,
                 variable_map: Mapping[str, str] | None = None, substep_s: float | None = None,
                 instance_name: str = "plant", x0=None, t0_s: float = 0.0,
                 allow_invalid: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: FMU file not found")
        self.name = f"fmu:{self.path.name}"
        self.model = model
        self.instance = None
        overrides = dict(params_overrides or {})
        self.params, self._param_values, problems = _split_overrides(model, overrides)
        if substep_s is not None:
            if isinstance(substep_s, bool) or not isinstance(substep_s, (int, float)) \
                    or not math.isfinite(substep_s) or substep_s <= 0:
                problems.append(f"substep_s={substep_s!r} must be a positive number of seconds")
            else:
                self._param_values[SUBSTEP_NAME] = float(substep_s)
        md, invalid = read_checked(self.path)
        self.validation_problems = [p.removeprefix("fmpy validation: ") for p in invalid
                                    if p.startswith("fmpy validation: ")]
        if invalid and not allow_invalid:
            problems += invalid
        try:
            self.interface = check_interface(md, model, variable_map, parameters=tuple(self._param_values),
                                             path=str(self.path))
        except FMUInterfaceError as exc:
            raise FMUInterfaceError(str(self.path), problems + exc.problems) from None
        if problems:
            raise FMUInterfaceError(str(self.path), problems)
        self.model_description = md
        self.instance_name = instance_name
        self.instance = FMUInstance(self.path, md, extract_checked(self.path), instance_name=instance_name)
        # Value-reference and value buffers built once: every step reuses them (no per-step
        # ctypes array construction).
        vr_t, real_t = ctypes.c_uint, ctypes.c_double
        itf = self.interface
        names = interface_names(model)
        self._nu, self._ny, self._output_names = len(names.inputs), len(names.outputs), names.outputs
        self._vr_in = (vr_t * self._nu)(*[vr for _, vr in itf.inputs])
        self._buf_in = (real_t * self._nu)()
        # one read per step: the exposed states, the interface outputs and, for a plant that exposes
        # no state, its further measured outputs
        self._extra = () if itf.exposes_state else tuple(
            (i, n, vr) for i, (n, vr) in enumerate(itf.measured) if n not in names.outputs)
        read = ([vr for _, vr in itf.states] + [vr for _, vr in itf.outputs]
                + [vr for _, _, vr in self._extra])
        self._vr_read = (vr_t * len(read))(*read)
        self._buf_read = (real_t * len(read))()
        self._vr_states = [vr for _, vr in itf.state_starts]
        self._in_scale = np.array(itf.input_scales)
        self._read_scale = np.array((itf.state_scales if itf.exposes_state else ())
                                    + itf.output_scales
                                    + tuple(itf.measured_scales[i] for i, _, _ in self._extra))
        self._unit_free = bool(np.all(self._in_scale == 1.0) and np.all(self._read_scale == 1.0))
        self._nx = len(names.states) if itf.exposes_state else 0
        self._x = np.zeros(self._nx)
        self._y = np.zeros(self._ny)
        self._meas = np.zeros(len(self._extra))
        self._meas_names = tuple(n for _, n, _ in self._extra)
        self.description = PlantDescription(
            inputs=names.inputs,
            outputs=tuple(n for n, _ in itf.measured),
            units={n: names.units[n] for n in names.inputs + tuple(n for n, _ in itf.measured)},
            states=names.states if itf.exposes_state else ())
        try:
            self.reset(x0, t0_s)
        except BaseException:
            self.close()
            raise

    @property
    def log(self) -> list[str]:
        return self.instance.log if self.instance is not None else []

    # -- lifecycle --------------------------------------------------------------------------------

    def reset(self, x0=None, t0_s: float = 0.0) -> None:
        """Start a fresh instance at state ``x0`` (13,) and time ``t0_s`` [s].

        ``x0=None``: the nominal point of :attr:`params`. Raises ``ValueError`` if ``x0`` is
        given (or needed) but the FMU's state variables accept no start values.
        """
        if not (isinstance(t0_s, (int, float)) and math.isfinite(t0_s)):
            raise ValueError(f"t0_s={t0_s!r} must be a finite number of seconds")
        # (a plant exposing no state still takes start values where its state variables accept them)
        if x0 is None:
            x = np.asarray(self.model.nominal(self.params)[0], float) if self.interface.states_settable else None
        else:
            x = np.array(x0, dtype=float).ravel()
            nx = len(self.model.states)
            if x.shape != (nx,) or not np.all(np.isfinite(x)):
                raise ValueError(f"initial state must be {nx} finite numbers, got {x0!r}")
            if not self.interface.states_settable:
                raise ValueError(f"{self.path.name}: the FMU's state variables accept no start "
                                 f"values (need initial='exact' or 'approx'), so x0 cannot be set")
        if self.instance is None or self.instance.closed and self.instance.unzipdir is None:
            raise RuntimeError(f"{self.path.name}: the plant is closed")
        scale = self.interface.parameter_scales
        values = {self.interface.parameters[n][1]: v / scale.get(n, 1.0)
                  for n, v in self._param_values.items()}
        if x is not None:
            values.update(zip(self._vr_states, (x / np.array(self.interface.state_scales)).tolist()))
        self.instance.start(float(t0_s), values)
        self._clock = StepClock(t0_s)
        self._read()

    def close(self) -> None:
        """terminate → freeInstance, unload the library and delete the extracted files."""
        if self.instance is not None:
            self.instance.close()

    def __enter__(self) -> "FMUPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # -- stepping ---------------------------------------------------------------------------------

    def _read(self) -> None:
        self.instance.get_real(self._vr_read, self._buf_read)
        vals = np.frombuffer(self._buf_read, dtype=np.float64)
        if not self._unit_free:
            vals = vals * self._read_scale
        nx = self._nx
        self._x = vals[:nx].copy()
        self._y = vals[nx:nx + self._ny].copy()
        if self._extra:
            self._meas = vals[nx + self._ny:].copy()

    def step(self, u, dt_s: float) -> np.ndarray | None:
        """Hold ``u`` (nu,) over ``dt_s`` [s] (set inputs, then ``doStep``); return the new state (nx,)
        (None for a plant that exposes no state).

        Raises ``ValueError`` for a bad ``u``/``dt_s`` and :class:`FMUStepError` if the FMU reports
        an error (its last log messages are in the message).
        """
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"step size dt_s={dt_s!r} must be a positive number of seconds")
        u = np.asarray(u, dtype=float).ravel()
        if u.shape != (self._nu,):
            raise ValueError(f"input must have {self._nu} entries, got {u!r}")
        inst = self.instance
        if inst is None or inst.closed:
            raise RuntimeError(f"{self.path.name}: the plant is closed")
        self._buf_in[:] = (u if self._unit_free else u / self._in_scale).tolist()
        inst.set_real(self._vr_in, self._buf_in)
        inst.do_step(self._clock.t_s, float(dt_s))
        self._clock.advance(float(dt_s))
        self._read()
        # one reduction instead of an element-wise test: the sum is finite iff every state is
        # (barring overflow of the sum, which the element-wise test below then sorts out)
        if not self._nx:
            vals = np.concatenate([self._y, self._meas])
            if not math.isfinite(float(vals.sum())):
                names = self._output_names + self._meas_names
                bad = ", ".join(names[i] for i in np.flatnonzero(~np.isfinite(vals)))
                raise FloatingPointError(f"{self.path.name}: output turned non-finite at "
                                         f"t={self._clock.t_s:g} s: {bad}")
            return None
        if not math.isfinite(float(self._x.sum())) and not np.all(np.isfinite(self._x)):
            bad = ", ".join(self.model.states[i].name for i in np.flatnonzero(~np.isfinite(self._x)))
            raise FloatingPointError(f"{self.path.name}: state turned non-finite at t={self._clock.t_s:g} s: {bad}")
        return self._x.copy()

    @property
    def x(self) -> np.ndarray | None:
        """The states (the model's units), shape (nx,); None when the FMU exposes no state."""
        return self._x.copy() if self._nx else None

    def measured_signals(self) -> dict[str, float] | None:
        """The FMU's measured outputs, name -> value (physical units), for a plant that exposes no
        state; None for one that does (its readings are functions of the exposed state, computed
        with the plant's parameters by its description, as for the Python plant)."""
        if self._nx:
            return None
        out = dict(zip(self._output_names, self._y.tolist()))
        out.update(zip(self._meas_names, self._meas.tolist()))
        return {n: out[n] for n, _ in self.interface.measured}

    @property
    def t_s(self) -> float:
        """Current communication time [s]."""
        return self._clock.t_s

    def outputs(self) -> dict[str, float]:
        """The interface outputs (the two-site plant's ``y1_mw`` [MW], ``y2_mjps`` [MJ/s],
        ``pressure_kpa`` [kPa]) at the current time."""
        return dict(zip(self._output_names, self._y.tolist()))

    def set_params(self, **changes) -> None:
        """Change tunable parameters from now on (``fmi2SetReal`` between steps). Only parameters
        that were given at construction (``params_overrides``) have a value reference here."""
        missing = sorted(set(changes) - set(self.interface.parameters))
        if missing:
            raise ValueError(f"{self.path.name}: no parameter value reference for "
                             f"{', '.join(missing)} (give them in params_overrides)")
        names = list(changes)
        scale = self.interface.parameter_scales
        vrs = (ctypes.c_uint * len(names))(*[self.interface.parameters[n][1] for n in names])
        vals = (ctypes.c_double * len(names))(*[float(changes[n]) / scale.get(n, 1.0) for n in names])
        self.instance.set_real(vrs, vals, "parameters")
        self._param_values.update({n: float(changes[n]) for n in names})
        model = {n: v for n, v in changes.items() if n in interface_names(self.model).fields}
        if model:
            self.params = dataclasses.replace(self.params, **model)

    # -- pause / resume ---------------------------------------------------------------------------

    def get_state(self) -> FMUPlantState:
        """Snapshot of time, states and (if the FMU can serialize it) the complete FMU state."""
        return FMUPlantState(self._clock.t_s, self.x, self.instance.get_state())

    def set_state(self, state) -> None:
        """Restore a snapshot from :meth:`get_state` (or any object with ``t_s`` and ``x``).

        With a serialized FMU state this is deserialize + set-FMU-state; otherwise the instance is
        re-initialized with the states as start values.
        """
        blob = getattr(state, "serialized", None)
        if blob is not None and self.interface.can_get_set_state and self.interface.can_serialize_state:
            self.instance.set_state(blob)
            self._clock.reset(state.t_s)
            self._read()
        elif getattr(state, "x", None) is None:
            raise ValueError(f"{self.path.name}: no serialized FMU state to restore, and the plant "
                             f"exposes no state to re-initialize from")
        else:
            self.reset(np.asarray(state.x, dtype=float), float(state.t_s))
