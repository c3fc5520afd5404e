"""The plant as an FMI 2.0 co-simulation FMU driven through fmpy (``models.contract.Plant``).

Any FMI 2.0 CS FMU whose variables can be mapped onto the plant interface works:

=====================  ===========  =========================================================
interface name         causality    meaning
=====================  ===========  =========================================================
``u1``, ``u2``         input        normalized fuel references [-]
``y1_mw``              output       electric power into the infinite bus [MW]
``y2_mjps``            output       heat flow site 1 → site 2 [MJ/s]
``pressure_kpa``       output       mean steam pressure [kPa]
13 state names         output/local ``models.twosite.equations.STATE_NAMES`` (normalized units)
=====================  ===========  =========================================================

``variable_map`` maps interface names (and parameter names) to the FMU's own variable names, e.g.
``{"u1": "fuel_ref_gt1", "y1_mw": "P_grid"}``; names not in the map are looked up as they are.
:func:`check_interface` verifies every required variable at load time and raises one
:class:`FMUInterfaceError` that lists *all* missing or mis-declared variables.

Lifecycle, always in this order (FMI 2.0 §4.2.4)::

    instantiate → setupExperiment(t0) → set parameters and state start values
    → enterInitializationMode → exitInitializationMode → (set inputs → doStep)… → terminate → freeInstance

:meth:`FMUPlant.reset` walks it again (terminate → free → instantiate …) so a reset plant is a
fresh instance, not one patched in place. Inputs are held over a communication step (zero-order
hold): ``step(u, dt)`` sets the inputs, then calls ``doStep(t, dt)``. Communication times come
from an integer step count, ``t = t_seg + k·dt`` (a new segment starts whenever ``dt`` changes),
never from repeated addition.
"""
from __future__ import annotations

import ctypes
import itertools
import os
import zipfile
import math
import re
import shutil
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from models.twosite.equations import NX, STATE_NAMES
from models.twosite.params import TwoSiteParams, numeric_names
from models.twosite.plant import StepClock

from cosim.fmu_archive import FMUArchiveError, entry_problem, safe_extract, verify_checksums

__all__ = [
    "FMUInterfaceError",
    "FMUStepError",
    "FMUInterface",
    "FMUPlant",
    "FMUPlantState",
    "check_interface",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "REQUIRED_NAMES",
]

INPUT_NAMES = ("u1", "u2")
OUTPUT_NAMES = ("y1_mw", "y2_mjps", "pressure_kpa")
REQUIRED_NAMES = INPUT_NAMES + OUTPUT_NAMES + tuple(STATE_NAMES)
SUBSTEP_NAME = "substep_s"
_PARAM_FIELDS = frozenset(numeric_names()[:-1]) | {"friction_law"}
# Names a variable map may translate besides the required ones: the model's parameters.
_MAPPABLE = frozenset(REQUIRED_NAMES) | frozenset(numeric_names()) | {SUBSTEP_NAME}


# Log categories of FMU status messages, as the FMI standard names them (FMI 2.0 §2.2.4).
_STATUS_CATEGORIES = ("logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal")

# FMU log messages. The FMI logger is variadic, which ctypes cannot receive; fmpy's native proxy
# (fmpy.logging.addLoggerProxy) formats the message and forwards it to ONE process-wide Python
# logger — the one registered last. A per-instance Python logger would leave that global pointing
# at freed memory once the instance is gone (and the next FMU message anywhere in the process
# crashes it). So there is one logger for the life of the process; it routes each message to its
# plant through the instance's componentEnvironment id, and prints messages of other FMUs as
# fmpy's default logger does.
_ENV_IDS = itertools.count(1)
_PLANTS: dict[int, "weakref.ref[FMUPlant]"] = {}
_DISPATCH = None


def _route(env, instance, status, category, message) -> None:
    ref = _PLANTS.get(int(env or 0))
    plant = ref() if ref is not None else None
    if plant is None:
        from fmpy.fmi1 import printLogMessage
        printLogMessage(env, instance, status, category, message)
    else:
        plant._on_log(status, category, message)


def _dispatch_logger():
    global _DISPATCH
    if _DISPATCH is None:
        from fmpy.fmi2 import fmi2CallbackLoggerTYPE
        _DISPATCH = fmi2CallbackLoggerTYPE(_route)  # module-level: never freed
    return _DISPATCH


def _add_proxy(callbacks) -> None:
    try:
        from fmpy.logging import addLoggerProxy
    except Exception:  # no native proxy on this platform: messages arrive unformatted
        return
    addLoggerProxy(ctypes.byref(callbacks))


def _load_problem(plant: "FMUPlant", exc: Exception) -> str:
    """One line naming the binary, what went wrong loading it, and what to do."""
    import fmpy
    binary = (f"binaries/{fmpy.platform}/{plant.interface.model_identifier}"
              f"{fmpy.sharedLibraryExtension}")
    present = Path(plant._unzipdir or "", binary).is_file()
    if not present:
        found = sorted(p.name for p in Path(plant._unzipdir or "", "binaries").glob("*"))
        return (f"no binary for this platform: {binary} is missing (binaries for: "
                f"{', '.join(found) or 'none'}); build the FMU for {fmpy.platform} (fmpy compile, "
                f"or cosim fmu build for the plant)")
    return (f"the binary {binary} cannot be loaded ({exc}); it is corrupt, truncated or built "
            f"for another platform: rebuild the FMU for {fmpy.platform}")


class FMUInterfaceError(ValueError):
    """The FMU cannot serve as the plant; the message lists every problem found, one per line."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = list(problems)
        super().__init__(f"{path}: FMU does not fit the plant interface "
                         f"({len(problems)} problem(s)):\n  - " + "\n  - ".join(problems))


class FMUStepError(RuntimeError):
    """An FMI call failed during the run (e.g. ``fmi2DoStep`` returned fmi2Error on a NaN input)."""


@dataclass(frozen=True)
class FMUInterface:
    """The resolved interface: interface name → (FMU variable name, value reference).

    ``inputs`` (2), ``outputs`` (3), ``states`` (13) in interface order; ``parameters`` for every
    requested parameter; ``states_settable`` says whether all 13 state variables accept a start
    value before initialization (FMI 2.0: ``initial`` is ``exact`` or ``approx``).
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


def _by_name(model_description) -> dict[str, Any]:
    return {v.name: v for v in model_description.modelVariables}


def check_interface(model_description, variable_map: Mapping[str, str] | None = None, *,
                    parameters: tuple[str, ...] | list[str] = (), path: str = "FMU") -> FMUInterface:
    """Check ``model_description`` (from ``fmpy.read_model_description``) against the plant interface.

    Parameters
    ----------
    model_description : fmpy ModelDescription
    variable_map : mapping interface name → FMU variable name, optional
        Keys must be interface names (inputs, outputs, the 13 states), model parameter names
        (``models.twosite.params.numeric_names()``) or ``substep_s``.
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
        that do not exist, missing variables, wrong type (not Real), wrong causality.
    """
    vmap = dict(variable_map or {})
    problems: list[str] = []
    if str(model_description.fmiVersion) != "2.0":
        problems.append(f"fmiVersion is {model_description.fmiVersion!r}; need '2.0'")
    cs = model_description.coSimulation
    if cs is None:
        problems.append("no <CoSimulation> element: the FMU does not support co-simulation")
    for key in sorted(set(vmap) - _MAPPABLE - set(parameters)):
        problems.append(f"variable map key {key!r} is not a plant interface name "
                        f"(inputs {INPUT_NAMES}, outputs {OUTPUT_NAMES}, the 13 states, or a parameter)")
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
        if v.type != "Real":
            problems.append(f"{what} {shown}: type is {v.type}, need Real")
            ok = False
        if v.causality not in allowed:
            problems.append(f"{what} {shown}: causality is {v.causality!r}, need "
                            + " or ".join(repr(a) for a in allowed))
            ok = False
        return (fmu_name, int(v.valueReference)) if ok else None

    inputs = [resolve(n, ("input",), "input") for n in INPUT_NAMES]
    outputs = [resolve(n, ("output",), "output") for n in OUTPUT_NAMES]
    states = [resolve(n, ("output", "local"), "state") for n in STATE_NAMES]
    params = {n: resolve(n, ("parameter",), "parameter") for n in parameters}
    if problems:
        raise FMUInterfaceError(path, problems)

    def settable(name: str) -> bool:
        v = variables[vmap.get(name, name)]
        return v.variability == "continuous" and v.initial in ("exact", "approx")

    return FMUInterface(
        inputs=tuple(inputs), outputs=tuple(outputs), states=tuple(states),
        parameters=dict(params),
        states_settable=all(settable(n) for n in STATE_NAMES),
        can_get_set_state=bool(cs.canGetAndSetFMUstate),
        can_serialize_state=bool(cs.canSerializeFMUstate),
        model_identifier=cs.modelIdentifier, guid=model_description.guid,
    )


@dataclass(frozen=True)
class FMUPlantState:
    """A snapshot for pause/resume: time [s], the 13 states and, where the FMU can serialize its
    state, the serialized FMU state (bytes; exact, including any internal variables)."""

    t_s: float
    x: np.ndarray
    serialized: bytes | None = field(default=None, repr=False)


def _split_overrides(overrides: Mapping[str, Any]) -> tuple[TwoSiteParams, dict[str, float], list[str]]:
    """(model parameters, values to set by interface parameter name, problems)."""
    model_kw = {k: v for k, v in overrides.items() if k in _PARAM_FIELDS}
    extra = {k: v for k, v in overrides.items() if k not in _PARAM_FIELDS}
    problems: list[str] = []
    try:
        params = TwoSiteParams(**model_kw)
    except (TypeError, ValueError) as exc:
        problems.append(str(exc))
        params = TwoSiteParams()
    to_set: dict[str, float] = {}
    for k, v in model_kw.items():
        if k == "friction_law":
            to_set["friction_abs"] = 1.0 if v == "physical" else 0.0
        else:
            to_set[k] = v
    for k, v in extra.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            problems.append(f"parameter {k}={v!r} must be a finite number")
        else:
            to_set[k] = v
    return params, {k: float(v) for k, v in to_set.items()}, problems


class FMUPlant:
    """An FMI 2.0 co-simulation FMU behind the ``models.contract.Plant`` protocol.

    Parameters
    ----------
    path : path of the ``.fmu`` file.
    params_overrides : mapping, optional
        Parameter values set before initialization. Fields of
        :class:`~models.twosite.params.TwoSiteParams` (``friction_law`` becomes ``friction_abs``)
        also define :attr:`params`, whose nominal equilibrium is the default initial state; any
        other name must be a Real parameter of the FMU (through ``variable_map``).
    variable_map : mapping interface name → FMU variable name, optional (see module docstring).
    substep_s : float, optional
        Internal integrator sub-step [s], set through the FMU's ``substep_s`` parameter; ``None``
        keeps the FMU's default.
    instance_name : FMI instance name (distinct names help reading FMU logs of several instances).
    x0, t0_s : initial state (13,) and time [s]; ``x0=None`` is the nominal equilibrium of
        :attr:`params` (as for ``PythonPlant``).

    Attributes
    ----------
    params : TwoSiteParams the model parameters the FMU was given (for controllers' prediction model).
    interface : FMUInterface the resolved value references.
    log : list[str] messages the FMU logged (most recent last; at most 1000 kept).
    """

    def __init__(self, path, *, params_overrides: Mapping[str, Any] | None = None,
                 variable_map: Mapping[str, str] | None = None, substep_s: float | None = None,
                 instance_name: str = "plant", x0=None, t0_s: float = 0.0) -> None:
        from fmpy import read_model_description

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: FMU file not found")
        self.name = f"fmu:{self.path.name}"
        overrides = dict(params_overrides or {})
        self.params, self._param_values, problems = _split_overrides(overrides)
        if substep_s is not None:
            if isinstance(substep_s, bool) or not isinstance(substep_s, (int, float)) \
                    or not math.isfinite(substep_s) or substep_s <= 0:
                problems.append(f"substep_s={substep_s!r} must be a positive number of seconds")
            else:
                self._param_values[SUBSTEP_NAME] = float(substep_s)
        try:
            with zipfile.ZipFile(self.path) as zf:
                bad = [p for p in map(entry_problem, zf.infolist()) if p]
        except (OSError, zipfile.BadZipFile) as exc:
            raise FMUInterfaceError(str(self.path), [f"{self.path}: cannot read the FMU: not a readable zip archive ({exc})"]) from None
        if bad:  # refused before fmpy reads anything from the archive
            raise FMUInterfaceError(str(self.path), [f"{self.path}: {p}" for p in bad])
        try:
            md = read_model_description(str(self.path))
        except Exception as exc:  # fmpy raises bare Exceptions for unreadable archives/XML
            raise FMUInterfaceError(str(self.path), [f"cannot read modelDescription.xml: {exc}"]) from None
        try:
            self.interface = check_interface(md, variable_map, parameters=tuple(self._param_values),
                                             path=str(self.path))
        except FMUInterfaceError as exc:
            raise FMUInterfaceError(str(self.path), problems + exc.problems) from None
        if problems:
            raise FMUInterfaceError(str(self.path), problems)
        self.model_description = md
        self._status_categories = [c.name for c in (md.logCategories or [])
                                   if c.name in _STATUS_CATEGORIES]
        self.instance_name = instance_name
        self.log: list[str] = []
        self._warned: set[str] = set()   # kinds of FMU warning already shown (see _on_log)
        # bounded, path-checked extraction and the recorded binary hashes, before any native code
        # of the archive is loaded
        self._unzipdir = None
        self._fmu = None
        self._instantiated = self._initialized = False
        try:
            self._unzipdir = safe_extract(self.path)
        except FMUArchiveError as exc:
            raise FMUInterfaceError(str(self.path), [f"{self.path}: {p}" for p in exc.problems]) from None
        broken = verify_checksums(self._unzipdir, str(self.path))
        if broken:
            self.close()
            raise FMUInterfaceError(str(self.path), broken)
        self._callbacks = self._make_callbacks()
        # Value-reference and value buffers built once: every step reuses them (no per-step
        # ctypes array construction).
        fmi2VR, fmi2Real = ctypes.c_uint, ctypes.c_double
        self._vr_in = (fmi2VR * 2)(*[vr for _, vr in self.interface.inputs])
        self._buf_in = (fmi2Real * 2)()
        read = [vr for _, vr in self.interface.states] + [vr for _, vr in self.interface.outputs]
        self._vr_read = (fmi2VR * len(read))(*read)
        self._buf_read = (fmi2Real * len(read))()
        self._vr_states = (fmi2VR * NX)(*[vr for _, vr in self.interface.states])
        self._x = np.zeros(NX)
        self._y = np.zeros(3)
        self._instantiated = False
        self._initialized = False
        try:
            self.reset(x0, t0_s)
        except BaseException:
            self.close()
            raise

    # -- lifecycle --------------------------------------------------------------------------------

    def _make_callbacks(self):
        from fmpy import calloc, free
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions)

        self._env_id = next(_ENV_IDS)
        _PLANTS[self._env_id] = weakref.ref(self)
        cb = fmi2CallbackFunctions()
        cb.logger = _dispatch_logger()
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        cb.componentEnvironment = ctypes.c_void_p(self._env_id)
        _add_proxy(cb)
        return cb

    def _on_log(self, status: int, category: bytes | None, message: bytes | None) -> None:
        labels = ["OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING"]
        label = labels[status] if 0 <= status < len(labels) else str(status)
        text = f"[{label}] {(category or b'').decode(errors='replace')}: " \
               f"{(message or b'').decode(errors='replace')}"
        self.log.append(text)
        del self.log[:-1000]
        if status == 1:  # warnings (e.g. an input outside its declared range) reach the user,
            # once per kind: the message carries the value, so Python would repeat it every step
            kind = re.sub(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", "#", text)
            if kind not in self._warned:
                self._warned.add(kind)
                warnings.warn(f"{self.path.name}: {text} (further warnings like it are only logged)",
                              RuntimeWarning, stacklevel=2)

    def _call(self, what: str, fn, *args):
        from fmpy.fmi1 import FMICallException
        try:
            return fn(*args)
        except FMICallException as exc:
            recent = "; ".join(self.log[-5:]) or "no message logged"
            raise FMUStepError(f"{self.path.name}: {what} failed ({exc}); FMU log: {recent}") from None

    def _free_instance(self) -> None:
        fmu = self._fmu
        if fmu is None or not self._instantiated:
            return
        if self._initialized:
            try:
                fmu.terminate()
            except Exception:
                pass  # an instance in error state may refuse to terminate; it is freed regardless
        # fmi2FreeInstance directly: fmpy's freeInstance() also unloads the library, and reset()
        # instantiates again from the same loaded library.
        fmu.fmi2FreeInstance(fmu.component)
        self._instantiated = self._initialized = False

    def reset(self, x0=None, t0_s: float = 0.0) -> None:
        """Start a fresh instance at state ``x0`` (13,) and time ``t0_s`` [s].

        ``x0=None``: the nominal equilibrium of :attr:`params`. Raises ``ValueError`` if ``x0`` is
        given (or needed) but the FMU's state variables accept no start values.
        """
        from fmpy.fmi2 import FMU2Slave
        from models.twosite.equilibrium import equilibrium

        if not (isinstance(t0_s, (int, float)) and math.isfinite(t0_s)):
            raise ValueError(f"t0_s={t0_s!r} must be a finite number of seconds")
        if x0 is None:
            x = equilibrium(P=self.params)[0] if self.interface.states_settable else None
        else:
            x = np.array(x0, dtype=float).ravel()
            if x.shape != (NX,) or not np.all(np.isfinite(x)):
                raise ValueError(f"initial state must be {NX} finite numbers, got {x0!r}")
            if not self.interface.states_settable:
                raise ValueError(f"{self.path.name}: the FMU's state variables accept no start "
                                 f"values (need initial='exact' or 'approx'), so x0 cannot be set")
        self._free_instance()
        if self._fmu is None:
            cwd = os.getcwd()
            try:
                self._fmu = FMU2Slave(guid=self.interface.guid, unzipDirectory=self._unzipdir,
                                      modelIdentifier=self.interface.model_identifier,
                                      instanceName=self.instance_name)
            except Exception as exc:  # fmpy: bare Exception (no binary, or dlopen failed)
                # fmpy changes into the binary's directory to load it and does not change back
                # when loading fails; that directory is about to be deleted
                os.chdir(cwd)
                raise FMUInterfaceError(str(self.path), [f"{self.path}: {_load_problem(self, exc)}"]) from None
        fmu = self._fmu
        # the proxy's single target may have been re-pointed by other fmpy users since: point it
        # back at the process-wide router before this instance can log anything
        self._callbacks.logger = _dispatch_logger()
        _add_proxy(self._callbacks)
        try:
            self._call("fmi2Instantiate", fmu.instantiate, False, self._callbacks, False)
        except Exception as exc:  # fmpy: "Failed to instantiate model" (NULL instance)
            recent = "; ".join(self.log[-3:]) or "the FMU logged no reason"
            raise FMUInterfaceError(str(self.path), [
                f"{self.path}: fmi2Instantiate returned no instance ({exc}; FMU log: {recent}); a GUID in "
                f"modelDescription.xml that differs from the binary's means the archive mixes "
                f"two builds: rebuild or re-export the FMU"]) from None
        self._instantiated = True
        if self._status_categories:
            # debug logging off except the status categories the FMU declares: its warnings (an
            # input outside its range) reach the user, its per-call chatter does not
            self._call("fmi2SetDebugLogging", fmu.setDebugLogging, True, self._status_categories)
        self._call("fmi2SetupExperiment", fmu.setupExperiment, None, float(t0_s))
        if self._param_values:
            names = list(self._param_values)
            self._call("fmi2SetReal(parameters)", fmu.setReal,
                       [self.interface.parameters[n][1] for n in names],
                       [self._param_values[n] for n in names])
        if x is not None:
            self._call("fmi2SetReal(state start values)", fmu.setReal,
                       list(self._vr_states), list(x))
        self._call("fmi2EnterInitializationMode", fmu.enterInitializationMode)
        self._call("fmi2ExitInitializationMode", fmu.exitInitializationMode)
        self._initialized = True
        self._clock = StepClock(t0_s)
        self._read()

    def close(self) -> None:
        """terminate → freeInstance, unload the library and delete the extracted files."""
        try:
            self._free_instance()
            if self._fmu is not None:
                self._fmu.freeLibrary()
        finally:
            self._fmu = None
            _PLANTS.pop(getattr(self, "_env_id", 0), None)
            if getattr(self, "_unzipdir", None):
                shutil.rmtree(self._unzipdir, ignore_errors=True)
                self._unzipdir = None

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
        fmu = self._fmu
        self._call("fmi2GetReal", fmu.fmi2GetReal, fmu.component, self._vr_read,
                   len(self._buf_read), self._buf_read)
        vals = np.frombuffer(self._buf_read, dtype=np.float64)
        self._x = vals[:NX].copy()
        self._y = vals[NX:].copy()

    def step(self, u, dt_s: float) -> np.ndarray:
        """Hold ``u`` (2,) over ``dt_s`` [s] (set inputs, then ``doStep``); return the new state (13,).

        Raises ``ValueError`` for a bad ``u``/``dt_s`` and :class:`FMUStepError` if the FMU reports
        an error (its last log messages are in the message).
        """
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"step size dt_s={dt_s!r} must be a positive number of seconds")
        u = np.asarray(u, dtype=float).ravel()
        if u.shape != (2,):
            raise ValueError(f"input must have 2 entries, got {u!r}")
        fmu = self._fmu
        if fmu is None:
            raise RuntimeError(f"{self.path.name}: the plant is closed")
        self._buf_in[0], self._buf_in[1] = u[0], u[1]
        self._call("fmi2SetReal(inputs)", fmu.fmi2SetReal, fmu.component, self._vr_in, 2, self._buf_in)
        t_now = self._clock.t_s
        self._call(f"fmi2DoStep at t={t_now:g} s", fmu.fmi2DoStep, fmu.component, t_now, float(dt_s), 1)
        self._clock.advance(float(dt_s))
        self._read()
        # one reduction instead of an element-wise test: the sum is finite iff every state is
        # (barring overflow of the sum, which the element-wise test below then sorts out)
        if not math.isfinite(float(self._x.sum())) and not np.all(np.isfinite(self._x)):
            bad = ", ".join(STATE_NAMES[i] for i in np.flatnonzero(~np.isfinite(self._x)))
            raise FloatingPointError(f"{self.path.name}: state turned non-finite at t={self._clock.t_s:g} s: {bad}")
        return self._x.copy()

    @property
    def x(self) -> np.ndarray:
        """The 13 states (normalized units), shape (13,)."""
        return self._x.copy()

    @property
    def t_s(self) -> float:
        """Current communication time [s]."""
        return self._clock.t_s

    def outputs(self) -> dict[str, float]:
        """``y1_mw`` [MW], ``y2_mjps`` [MJ/s], ``pressure_kpa`` [kPa] at the current time."""
        y = self._y
        return {"y1_mw": float(y[0]), "y2_mjps": float(y[1]), "pressure_kpa": float(y[2])}

    # -- pause / resume ---------------------------------------------------------------------------

    def get_state(self) -> FMUPlantState:
        """Snapshot of time, states and (if the FMU can serialize it) the complete FMU state."""
        blob = None
        fmu = self._fmu
        if self.interface.can_get_set_state and self.interface.can_serialize_state:
            st = self._call("fmi2GetFMUstate", fmu.getFMUstate)
            try:
                blob = self._call("fmi2SerializeFMUstate", fmu.serializeFMUstate, st)
            finally:
                fmu.freeFMUstate(st)
        return FMUPlantState(self._clock.t_s, self._x.copy(), blob)

    def set_state(self, state) -> None:
        """Restore a snapshot from :meth:`get_state` (or any object with ``t_s`` and ``x``).

        With a serialized FMU state this is ``fmi2DeSerializeFMUstate`` + ``fmi2SetFMUstate``;
        otherwise the instance is re-initialized with the states as start values.
        """
        blob = getattr(state, "serialized", None)
        if blob is not None and self.interface.can_get_set_state and self.interface.can_serialize_state:
            fmu = self._fmu
            st = self._call("fmi2DeSerializeFMUstate", fmu.deSerializeFMUstate, blob)
            try:
                self._call("fmi2SetFMUstate", fmu.setFMUstate, st)
            finally:
                fmu.freeFMUstate(st)
            self._clock.reset(state.t_s)
            self._read()
        else:
            self.reset(np.asarray(state.x, dtype=float), float(state.t_s))
