"""Scenario files (TOML) → frozen dataclasses, and from them a ready-to-run plant, controller and reference.

An example (every key optional unless marked; units in the names; the full key table, generated from
the one declaration of the schema, :data:`SCENARIO_SCHEMA`, follows)::

    name = "open_loop"                 # default: the file's stem
    description = "…"

    [plant]
    kind = "fmu"                       # "fmu" | "python"
    fmu = "fmus/TwoSiteDHC.fmu"        # relative to the scenario file, else to the repository;
                                       #   "fmus/TwoSiteDHC-fmi3.fmu": the plant as FMI 3.0 (built too)
    fallback = true                    # no C compiler to build the default FMU → Python plant + warning
    substep_s = 0.01                   # integrator sub-step [s]; default: the plant's own (0.01 s)
    allow_invalid_fmu = false          # load an FMU that fmpy's validation finds problems in
    initial_state = "nominal"          # or 13 numbers (normalized states, model order)
    [plant.params]                     # overrides of TwoSiteParams fields (physical units),
    Q_L2 = 5.5                         #   for an FMU also any other Real parameter of it
    [plant.variables]                  # FMU variable names: interface name = "name in the FMU"
    u1 = "fuel_ref_gt1"

    [model]                            # the controller's prediction-model parameters (TwoSiteParams
    Q_L2 = 5.0                         #   fields); default: the nominal parameters (TwoSiteParams()
                                       #   with the plant's friction_law), NOT [plant.params]: the
                                       #   plant's parameters are the truth, unknown to the controller

    [sensors]                          # imperfect readings (districtfr.models.twosite.sensors names)
    seed = 0                           # the same seed gives the same run bit for bit
    [sensors.p1_kpa]                   # per signal, all optional (the signal's unit):
    std = 1.0                          #   noise σ; rel_std = 0.005 (σ relative to the reading);
                                       #   bias = 0.1; quantum = 0.1 (quantization step)

    [disturbances]                     # changes of the true plant's parameters during the run
    [disturbances]
    told = false                       # true: the controller's model takes each change too (a reference)
    [[disturbances.events]]            # a step (or a ramp over ramp_s) at run time t_s
    param = "Q_L2"                     #   any TwoSiteParams field (heat demands Q_L1, Q_L2, …)
    t_s = 1200.0
    scale = 1.1                        #   exactly one of value / delta / scale
    ramp_s = 0.0
    [[disturbances.profiles]]          # a time profile from a CSV (sample and hold)
    param = "Q_L1"
    file = "heat_site1.csv"            #   relative to the scenario file
    column = "Q_L1_mjps"
    time_column = "t_s"                #   run time [s]

    [signal]
    file = "regd_paper_40min_2s.csv"   # relative to the scenario file, the repository, or the
                                       #   shared data directory (districtfr.cosim.market.pjm.shared_data_dir())
    column = "regd"
    nominal_mw = 5.0                   # y1_ref = nominal_mw + amplitude_mw·regd
    amplitude_mw = 2.0
    start_offset_s = 0.0               # signal time at run time 0
    y2_ref_mjps = 1.69                 # default: y2 of the model's equilibrium at nominal power

    [run]
    ts_s = 2.0                         # sampling period Ts [s]
    t_start_s = -180.0                 # first step: a lead-in at the nominal reference while t < 0
    duration_s = 2400.0                # the run ends at t = duration_s, counted from t = 0 (the
                                       #   signal's start), the lead-in on top: (2400 + 180)/2 =
                                       #   1,290 steps; default: until the signal's last sample
    deadline_s = 2.0                   # decision budget [s]; default Ts
    output_dir = "runs"                # run directories go here (relative to the working directory)
    clip_inputs = true                 # saturate the applied input to [u_min, u_max]

    [constraints]
    pressure_band_kpa = [730.0, 830.0] # or false (no pressure constraint)
    u_min = [0.0, 0.0]
    u_max = [1.0, 1.0]

    [controller]                       # required
    type = "feedforward"               # a name in districtfr.controllers.registry.REGISTRY
    # … every other key is the controller's setting, validated by its factory

    [supervisor]                       # the safety supervisor (districtfr.cosim.loop.supervisor), on by default
    enabled = true
    pressure_margin_kpa = 15.0         # trip when the pressure leaves the band by more than this
    max_speed_dev_hz = 0.05            # trip on a generator speed deviation above this
    # … every field of districtfr.cosim.loop.supervisor.SupervisorSettings

    [figure]                           # optional: the paper's overlay figure of several runs
    title = "Fig. 6"
    [[figure.runs]]                    # one entry per run, in colour order (blue, green, orange, …)
    label = "without pressure constraint"
    set = ["constraints.pressure_band_kpa=false"]   # this scenario with overrides
    [[figure.runs]]
    label = "with pressure constraint" # no scenario and no set: the scenario itself
    # scenario = "fig5.toml"           # or another scenario file (relative to this one)

Unknown keys and wrong types anywhere, the controller's settings included, are collected in one
pass and raised as one :class:`ScenarioError` that lists every problem with its dotted path.
Command-line overrides ``section.key=value`` (value in TOML syntax; a bare word is a string) are
applied before validation.

Keys (``controller.*`` beyond ``type``: see the controller's module, e.g. :mod:`districtfr.controllers.ltv_mpc`):

"""
from __future__ import annotations

import math
import tomllib
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from districtfr.controllers.registry import REGISTRY, make_controller, settings_class
from districtfr.core.contract import (
    AMPLITUDE_MW,
    NOMINAL_MW,
    PRESSURE_BAND_KPA,
    TS_S,
    Constraints,
    ControllerContext,
    SamplingTimeMismatch,
)
from districtfr.core.paths import REPO
from districtfr.core.schema import REQUIRED, Field, Section, parse_settings
from districtfr.cosim.loop.master import MasterSettings, check_sampling_time
from districtfr.cosim.loop.supervisor import Supervisor, SupervisorSettings
from districtfr.cosim.market.pjm import (
    SHARED_DATA_ENV,
    RegDReference,
    SignalError,
    clip_text,
    load_regd,
    require_duration,
    shared_data_dir,
)
from districtfr.cosim.plants.fmu import _MAPPABLE, FMUInterfaceError, FMUPlant
from districtfr.fmus.build import DEFAULT_FMU3_PATH, DEFAULT_FMU_PATH, MEASURED_FMU_PATH
from districtfr.models.twosite.equations import NX
from districtfr.models.twosite.equilibrium import equilibrium_heat_flow_mjps, max_stable_rk4_step_s
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import DEFAULT_SUBSTEP_S, PythonPlant

__all__ = ["ScenarioError", "Scenario", "FigureSpec", "FigureRun", "PlantSpec", "SignalSpec", "RunSpec",
           "ControllerSpec",
           "load_scenario", "parse_scenario", "apply_overrides", "resolve", "prepare", "Prepared",
           "REPO", "DEFAULT_FMU", "default_scenario_path", "scenarios_dir", "find_scenario"]

#: the package's own plant FMUs (FMI 2.0, 3.0), built on demand (in fmus/ of a checkout, else in the
#: user cache)
DEFAULT_FMU = DEFAULT_FMU_PATH
DEFAULT_FMU3 = DEFAULT_FMU3_PATH  # the same plant as an FMI 3.0 FMU
#: the same plant exposing only its inputs and measured outputs (no state: estimator = "ekf")
MEASURED_FMU = MEASURED_FMU_PATH
#: how scenario files name them (``plant.fmu = "fmus/TwoSiteDHC.fmu"``), wherever they are built
_NAMED_FMUS = {REPO / "fmus" / f.name: f for f in (DEFAULT_FMU, DEFAULT_FMU3, MEASURED_FMU)} | {
    f: f for f in (DEFAULT_FMU, DEFAULT_FMU3, MEASURED_FMU)}


class ScenarioError(ValueError):
    """A scenario that cannot run; ``problems`` lists each one (dotted path: what is wrong)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        super().__init__(f"{source}: {len(problems)} problem(s):\n  - " + "\n  - ".join(problems))


@dataclass(frozen=True)
class PlantSpec:
    """``kind`` "fmu"/"python"; ``fmu`` resolved path or None (the repository's default FMU);
    ``params`` / ``variables`` read-only mappings; ``initial_state`` "nominal" or 13 floats."""

    kind: str = "fmu"
    fmu: Path | None = None
    fallback: bool = True
    substep_s: float | None = None
    initial_state: Any = "nominal"
    allow_invalid_fmu: bool = False
    params: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    variables: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class SignalSpec:
    """RegD reference: ``file`` resolved path; ``y2_ref_mjps`` None = the model's nominal y2."""

    file: Path
    column: str = "regd"
    nominal_mw: float = NOMINAL_MW
    amplitude_mw: float = AMPLITUDE_MW
    start_offset_s: float = 0.0
    y2_ref_mjps: float | None = None


@dataclass(frozen=True)
class RunSpec:
    """Timing. Steps at t_k = ``t_start_s`` + k·``ts_s`` [s]; the run ends at t = ``duration_s``,
    counted from t = 0 (signal time ``start_offset_s``), so a negative ``t_start_s`` adds its lead-in
    on top: (``duration_s`` − ``t_start_s``)/Ts steps. ``duration_s`` None = until the signal's last
    sample; ``deadline_s`` None = Ts."""

    ts_s: float = TS_S
    t_start_s: float = -180.0
    duration_s: float | None = None
    deadline_s: float | None = None
    output_dir: Path = Path("runs")
    clip_inputs: bool = True


@dataclass(frozen=True)
class ControllerSpec:
    """``type`` (registry name) and its ``settings`` (read-only mapping, validated by the factory)."""

    type: str
    settings: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class FigureRun:
    """One run of a paper-style overlay figure: ``scenario`` (None: the scenario itself) with ``overrides``."""

    label: str
    scenario: Path | None = None
    overrides: tuple[str, ...] = ()

    @property
    def is_main(self) -> bool:
        return self.scenario is None and not self.overrides


@dataclass(frozen=True)
class FigureSpec:
    """``[figure]``: the runs overlaid in the paper's figure, in colour order (blue, green, orange…)."""

    title: str | None
    runs: tuple[FigureRun, ...]


@dataclass(frozen=True)
class SensorsSpec:
    """``[sensors]``: ``seed`` and per-signal noise (name -> districtfr.cosim.loop.sensors.SignalNoise)."""

    seed: int = 0
    noise: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class DisturbancesSpec:
    """``[disturbances]``: ``events`` (districtfr.cosim.loop.sensors.ParamEvent) and ``profiles``
    (districtfr.cosim.loop.sensors.ParamProfile)."""

    events: tuple = ()
    profiles: tuple = ()
    told: bool = False


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    plant: PlantSpec
    signal: SignalSpec
    run: RunSpec
    constraints: Constraints
    controller: ControllerSpec
    source: Path | None = None
    figure: FigureSpec | None = None
    model: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    sensors: SensorsSpec = SensorsSpec()
    disturbances: DisturbancesSpec = DisturbancesSpec()
    supervisor: Any = None     # districtfr.cosim.loop.supervisor.SupervisorSettings (None: the defaults)

    def plant_params(self):
        """The true plant's ``TwoSiteParams`` (defaults with the ``[plant.params]`` fields that are
        model parameters; FMU-only parameters do not enter the model)."""
        names = {f.name for f in fields(TwoSiteParams)}
        return TwoSiteParams(**{k: v for k, v in self.plant.params.items() if k in names})

    def model_params(self):
        """The controller's prediction model: the nominal ``TwoSiteParams`` (with the plant's
        friction law, a modelling choice) overridden by ``[model]``."""
        from districtfr.models.twosite.params import TwoSiteParams
        kw = {"friction_law": self.plant.params.get("friction_law", "authors")}
        kw.update(self.model)
        return TwoSiteParams(**kw)

    def y2_ref_mjps(self) -> float:
        """The heat-flow reference [MJ/s]: given, or y2 on the model's equilibrium line at nominal power."""
        if self.signal.y2_ref_mjps is not None:
            return float(self.signal.y2_ref_mjps)
        P = self.model_params()
        return equilibrium_heat_flow_mjps(self.signal.nominal_mw / P.base_mw, P)

    def n_steps(self, signal=None) -> int:
        """Steps of the run: from ``t_start_s`` to ``duration_s`` (a whole number of steps), or up to
        the signal's last sample."""
        ts = self.run.ts_s
        if self.run.duration_s is not None:
            return int(round((self.run.duration_s - self.run.t_start_s) / ts))
        if signal is None:
            raise ValueError("duration_s not given: the signal is needed to count the steps")
        # last run time whose sample exists: signal time t_last ↔ run time t_last − t_first − offset
        t_end = float(signal.t_s[-1] - signal.t_s[0]) - self.signal.start_offset_s + signal.dt_s
        return int(math.floor((t_end - self.run.t_start_s) / ts + 1e-9))


# --------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class _Checker:
    """The problems found so far, each ``"dotted.path: message"``."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def bad(self, path: str, msg: str) -> None:
        # bad values are echoed, never whole (a 100-MB string must not become the message)
        self.problems.append(f"{clip_text(path, 200)}: {clip_text(msg, 400)}")

    def take(self, problems: list[str]) -> None:
        """Problems ``"path: message"`` found by the schema, clipped as :meth:`bad` does."""
        for q in problems:
            path, _, msg = q.partition(": ")
            self.bad(path, msg)


def _resolve_file(value: str, base: Path | None, extra: list[Path], what: str,
                  chk: _Checker, path: str) -> Path | None:
    p = Path(value).expanduser()
    if p.is_absolute():
        if p.is_file():
            return p
        chk.bad(path, f"{what} {str(p)!r} not found")
        return None
    places = ([base] if base is not None else []) + [REPO] + extra
    for d in places:
        if (d / p).is_file():
            return (d / p).resolve()
    hint = ""
    if shared_data_dir() in extra:
        hint = (f" (the shared data directory is ${SHARED_DATA_ENV} if set, else ../shared/data beside "
                f"the checkout: set {SHARED_DATA_ENV} to the folder holding the RegD CSV files)")
    chk.bad(path, f"{what} {value!r} not found in " + ", ".join(str(d) for d in places) + hint)
    return None


# --------------------------------------------------------------------------------------------------
# the schema: every key declared once (kind, default, unit, bounds, doc); the module docstring's
# key table, the parser and the documentation test all read it
# --------------------------------------------------------------------------------------------------


def _initial_state(v) -> str | None:
    if v == "nominal" or (isinstance(v, list) and len(v) == NX and all(_is_num(a) for a in v)):
        return None
    return f"must be \"nominal\" or a list of {NX} finite numbers, got {v!r}"


def _param_value(v) -> str | None:
    return None if _is_num(v) or isinstance(v, str) else f"must be a finite number, got {v!r}"


def _variable_name(v) -> str | None:
    return None if isinstance(v, str) and v else f"must be an FMU variable name (string), got {v!r}"


def _overrides_list(v) -> str | None:
    if isinstance(v, list) and all(isinstance(x, str) and "=" in x for x in v):
        return None
    return f"must be a list of \"key=value\" strings, got {v!r}"


def _known_controller(v) -> str | None:
    # looked up when validating, not when importing: a registry entry added at run time counts
    if v in REGISTRY:
        return None
    return f"unknown controller {v!r} (one of {', '.join(sorted(REGISTRY))})"


def _whole_steps(values: dict, path: str) -> list[str]:
    # the run ends at t = duration_s counted from t = 0; its steps start at t_start_s
    ts, t_start, duration = values["ts_s"], values["t_start_s"], values["duration_s"]
    if duration is None:
        return []
    span = (duration - t_start) / ts
    if span < 1.0 - 1e-9:
        return [f"{path}duration_s: the run ends at t = duration_s = {duration:g} s, counted from t = 0; "
                f"it must be at least one step after run.t_start_s = {t_start:g} s"]
    if abs(span - round(span)) > 1e-9 * max(1.0, span):
        return [f"{path}duration_s: {duration:g} s − t_start_s ({t_start:g} s) is not a whole number of "
                f"steps of ts_s = {ts:g} s"]
    return []


def _inputs_ordered(values: dict, path: str) -> list[str]:
    u_min, u_max = values["u_min"], values["u_max"]
    if any(a > b for a, b in zip(u_min, u_max)):
        return [f"{path.rstrip('.')}: u_min {list(u_min)} exceeds u_max {list(u_max)}"]
    return []


PLANT = Section("plant", (
    Field("kind", "str", "fmu", choices=("fmu", "python"), doc="the FMU through fmpy, or the Python model"),
    Field("fmu", "str", None, doc="FMU file, relative to the scenario file, else to the repository "
                                  "(default: fmus/TwoSiteDHC.fmu, built on demand; "
                                  "fmus/TwoSiteDHC-fmi3.fmu: the plant as FMI 3.0, built too; "
                                  "fmus/TwoSiteDHCMeasured.fmu: inputs and measured outputs only, "
                                  "no state, built too)"),
    Field("fallback", "bool", True, doc="no C compiler to build the default FMU: the Python plant and a warning"),
    Field("allow_invalid_fmu", "bool", False, doc="load an FMU that fmpy's validation finds problems in"),
    Field("substep_s", "float", None, unit="s", min=0.0, min_exclusive=True,
          doc="integrator sub-step (default: the plant's own, 0.01 s)"),
    Field("initial_state", "any", "nominal", check=_initial_state,
          doc="\"nominal\", or 13 numbers (normalized states, model order)"),
), sections=(
    Section("params", extra=Field("", "any", check=_param_value),
            doc="overrides of TwoSiteParams fields (physical units); for an FMU also any other Real parameter"),
    Section("variables", extra=Field("", "any", check=_variable_name),
            doc="FMU variable names: interface name = \"name in the FMU\""),
), doc="the plant")

SIGNAL = Section("signal", (
    Field("file", "str", "regd_paper_40min_2s.csv",
          doc="RegD file, relative to the scenario file, the repository or the shared data directory"),
    Field("column", "str", "regd", doc="the signal's column"),
    Field("nominal_mw", "float", NOMINAL_MW, unit="MW", doc="y1_ref = nominal_mw + amplitude_mw·regd"),
    Field("amplitude_mw", "float", AMPLITUDE_MW, unit="MW", doc="the regulation capability sold"),
    Field("start_offset_s", "float", 0.0, unit="s", min=0.0, doc="signal time at run time 0"),
    Field("y2_ref_mjps", "float", None, unit="MJ/s",
          doc="heat-flow reference (default: y2 of the model's equilibrium at nominal power)"),
), doc="the RegD reference")

RUN = Section("run", (
    Field("ts_s", "float", TS_S, unit="s", min=0.0, min_exclusive=True, doc="sampling period Ts"),
    Field("t_start_s", "float", -180.0, unit="s", doc="first step: a lead-in at the nominal reference while t < 0"),
    Field("duration_s", "float", None, unit="s",
          doc="the run ends at t = duration_s, counted from t = 0, the lead-in on top "
              "(default: until the signal's last sample is used)"),
    Field("deadline_s", "float", None, unit="s", min=0.0, min_exclusive=True, doc="decision budget (default: Ts)"),
    Field("output_dir", "str", "runs", doc="run directories go here (relative to the working directory)"),
    Field("clip_inputs", "bool", True, doc="saturate the applied input to [u_min, u_max]"),
), checks=(_whole_steps,), doc="timing")

CONSTRAINTS = Section("constraints", (
    Field("pressure_band_kpa", "floats", PRESSURE_BAND_KPA, length=2, nullable=True, increasing=True,
          unit="kPa", doc="[low, high], or false (no pressure constraint)"),
    Field("u_min", "floats", (0.0, 0.0), length=2, doc="lower input limits (normalized fuel references)"),
    Field("u_max", "floats", (1.0, 1.0), length=2, doc="upper input limits"),
), checks=(_inputs_ordered,), doc="operating limits")

CONTROLLER = Section("controller", (
    Field("type", "str", REQUIRED, check=_known_controller,
          doc="a name in districtfr.controllers.registry.REGISTRY (" + ", ".join(sorted(REGISTRY)) + ")"),
), extra=True, required=True,
    doc="needs at least type = one of " + ", ".join(sorted(REGISTRY)) + "; every other key is the "
        "controller's setting, validated against its settings class (districtfr.controllers.registry.settings_class)")

FIGURE = Section("figure", (
    Field("title", "str", None, doc="title of the paper's overlay figure"),
), sections=(
    Section("runs", (
        Field("label", "str", REQUIRED, doc="the legend text of this run"),
        Field("scenario", "str", None, doc="another scenario file (relative to this one); default: this scenario"),
        Field("set", "any", (), check=_overrides_list, doc="overrides \"key=value\" of that scenario"),
    ), array=True, doc="one entry per run, in colour order (blue, green, orange, …)"),
), doc="optional: the paper's overlay figure of several runs")

#: the scenario file's schema: add a section to ``SECTIONS`` (and read it in :func:`parse_scenario`)
def _model_fields() -> tuple[Field, ...]:
    """One field per TwoSiteParams field (unit, positivity and doc from its own declaration)."""
    from districtfr.models.twosite.params import FRICTION_LAWS, TwoSiteParams
    out = []
    for f in fields(TwoSiteParams):
        if f.name == "friction_law":
            out.append(Field(f.name, "str", None, choices=FRICTION_LAWS,
                             doc=f.metadata["description"] + " (default: the plant's)"))
        else:
            positive = f.metadata["positive"]
            out.append(Field(f.name, "float", None, unit=f.metadata["unit"], min=0.0 if positive else None,
                             min_exclusive=positive, doc=f"{f.metadata['description']} (default {f.default:g})"))
    return tuple(out)


def _model_parameter(v) -> str | None:
    from districtfr.models.twosite.params import TwoSiteParams
    if v in {f.name for f in fields(TwoSiteParams)} and v != "friction_law":
        return None
    return f"unknown model parameter {v!r}"


def _sensor_sections() -> tuple[Section, ...]:
    from districtfr.models.twosite.sensors import UNITS
    return tuple(Section(name, (
        Field("std", "float", 0.0, unit=unit, min=0.0, doc="noise σ"),
        Field("rel_std", "float", 0.0, unit="1", min=0.0, doc="noise σ relative to the reading"),
        Field("bias", "float", 0.0, unit=unit, doc="constant offset"),
        Field("quantum", "float", 0.0, unit=unit, min=0.0, doc="quantization step (0: none)"),
    ), doc=f"the readings of {name}") for name, unit in UNITS.items())


_INT_MIN_1 = ("chatter_flips", "chatter_window", "recover_steps", "fallback_window")


def _supervisor_fields() -> tuple[Field, ...]:
    d = SupervisorSettings
    return (
        Field("enabled", "bool", d.enabled, doc="the supervisor on"),
        Field("pressure_margin_kpa", "float", d.pressure_margin_kpa, unit="kPa", min=0.0,
              doc="trip when the pressure leaves the band by more than this"),
        Field("max_angle_rad", "float", d.max_angle_rad, unit="rad", min=0.0, min_exclusive=True, max=math.pi,
              doc="trip on a rotor angle beyond this (loss of synchronism)"),
        Field("max_speed_dev_hz", "float", d.max_speed_dev_hz, unit="Hz", min=0.0,
              doc="trip on a generator speed deviation above this"),
        Field("reversal_tol_mjps", "float", d.reversal_tol_mjps, unit="MJ/s", min=0.0,
              doc="trip on a steam-flow reversal beyond this"),
        Field("chatter_jump", "float", d.chatter_jump, unit="1", min=0.0, min_exclusive=True, max=1.0,
              doc="an input move at least this large counts towards chattering"),
        Field("chatter_flips", "int", d.chatter_flips, min=1, doc="direction flips that trip for chattering"),
        Field("chatter_window", "int", d.chatter_window, min=1, doc="steps over which flips are counted"),
        Field("recover_margin_kpa", "float", d.recover_margin_kpa, unit="kPa", min=0.0,
              doc="recovery: the pressure this far inside the band"),
        Field("recover_steps", "int", d.recover_steps, min=1, doc="recovery: steps inside before handing back"),
        Field("fallback_rate", "float", d.fallback_rate, unit="1", min=0.0, min_exclusive=True, max=1.0,
              doc="fraction of fallback steps in fallback_window that trips"),
        Field("fallback_window", "int", d.fallback_window, min=1, doc="steps over which fallbacks are counted"),
    )


MODEL = Section("model", _model_fields(),
                doc="the controller's prediction model: TwoSiteParams fields (default: the nominal parameters "
                    "with the plant's friction_law), NOT [plant.params] (the truth)")
SENSORS = Section("sensors", (
    Field("seed", "int", 0, min=0, doc="the same seed gives the same run bit for bit"),
), sections=_sensor_sections(), doc="imperfect readings (districtfr.models.twosite.sensors names), per signal")
DISTURBANCES = Section("disturbances", (
    Field("told", "bool", False, doc="the controller's model takes each change when the plant does: a "
                                     "perfect-model reference (a real controller is not told)"),
), sections=(
    Section("events", (
        Field("param", "str", REQUIRED, check=_model_parameter, doc="a TwoSiteParams field, e.g. Q_L2"),
        Field("t_s", "float", REQUIRED, unit="s", doc="run time of the change"),
        Field("value", "float", None, doc="the new value (exactly one of value, delta, scale)"),
        Field("delta", "float", None, doc="added to the value"),
        Field("scale", "float", None, doc="multiplies the value"),
        Field("ramp_s", "float", 0.0, unit="s", min=0.0, doc="a ramp over this long (0: a step)"),
    ), array=True, doc="a step (or a ramp) of a true plant parameter"),
    Section("profiles", (
        Field("param", "str", REQUIRED, check=_model_parameter, doc="a TwoSiteParams field, e.g. Q_L1"),
        Field("file", "str", REQUIRED, doc="CSV file, relative to the scenario file"),
        Field("column", "str", REQUIRED, doc="the parameter's column"),
        Field("time_column", "str", "t_s", doc="the run time's column [s]"),
    ), array=True, doc="a time profile of a true plant parameter from a CSV (sample and hold)"),
), doc="changes of the true plant's parameters during the run")
SUPERVISOR = Section("supervisor", _supervisor_fields(),
                     doc="the safety supervisor (districtfr.cosim.loop.supervisor.SupervisorSettings), on by default")
SECTIONS = (PLANT, SIGNAL, RUN, CONSTRAINTS, CONTROLLER, FIGURE, MODEL, SENSORS, DISTURBANCES, SUPERVISOR)
SCENARIO_SCHEMA = Section("", (
    Field("name", "str", None, doc="default: the file's stem"),
    Field("description", "str", "", doc="free text"),
), sections=SECTIONS)
if __doc__ is not None:   # the key table, from the schema (python -OO strips docstrings)
    __doc__ += SCENARIO_SCHEMA.doc_table() + "\n"


def parse_scenario(raw: dict, *, source: Path | None = None) -> Scenario:
    """Validate a scenario table (as read from TOML) into a :class:`Scenario`.

    One pass over :data:`SCENARIO_SCHEMA` and the controller's settings class: raises
    :class:`ScenarioError` listing every unknown key, wrong type, bad value and missing file.
    """
    chk = _Checker()
    base = source.parent if source is not None else None
    found: list[str] = []
    v = SCENARIO_SCHEMA.parse(raw, "", found)
    chk.take(found)
    name = v["name"] if v["name"] is not None else (source.stem if source is not None else "scenario")

    # [plant]: what depends on other keys (the kind, the scenario's directory)
    pl, raw_pl = v["plant"], raw.get("plant") if isinstance(raw.get("plant"), dict) else {}
    kind = pl["kind"]
    fmu = None
    if pl["fmu"] is not None:
        p = Path(pl["fmu"]).expanduser()
        cands = [p] if p.is_absolute() else ([base / p] if base else []) + [REPO / p]
        found = next((c for c in cands if c.is_file()), None)
        if found is not None:
            fmu = found.resolve()
        elif not p.is_absolute() and (REPO / p).resolve() in _NAMED_FMUS:
            fmu = _NAMED_FMUS[(REPO / p).resolve()]  # the repository's own FMUs: built on demand
        elif kind == "fmu":
            chk.bad("plant.fmu", f"FMU {pl['fmu']!r} not found (looked in {', '.join(map(str, cands))})")
    init = pl["initial_state"]
    init = tuple(float(a) for a in init) if isinstance(init, list) else init
    params = pl["params"]
    model_fields = {f.name for f in fields(TwoSiteParams)}
    model_kw = {}
    for k, val in params.items():
        if k == "friction_law":
            if not isinstance(val, str):
                chk.bad("plant.params.friction_law", f"must be a string, got {val!r}")
            else:
                model_kw[k] = val
        elif not _is_num(val):
            chk.bad(f"plant.params.{k}", f"must be a finite number, got {val!r}")
        elif k in model_fields:
            model_kw[k] = val
        elif kind == "python":
            chk.bad(f"plant.params.{k}", "unknown model parameter (the Python plant has the fields of "
                                         "districtfr.models.twosite.params.TwoSiteParams)")
    try:
        TwoSiteParams(**model_kw)
    except ValueError as exc:
        chk.bad("plant.params", str(exc))
    raw_params = raw_pl.get("params") if isinstance(raw_pl.get("params"), dict) else {}
    for k in pl["variables"]:
        if k not in _MAPPABLE and k not in raw_params:
            chk.bad(f"plant.variables.{k}", "not a plant interface name (u1, u2, y1_mw, y2_mjps, "
                                            "pressure_kpa, a state name, or a parameter)")
    plant = PlantSpec(kind=kind, fmu=fmu, fallback=pl["fallback"], substep_s=pl["substep_s"],
                      initial_state=init, allow_invalid_fmu=pl["allow_invalid_fmu"],
                      params=MappingProxyType(dict(params)), variables=MappingProxyType(dict(pl["variables"])))

    # [signal]
    sg = v["signal"]
    sfile = sg["file"]
    spath = _resolve_file(sfile, base, [shared_data_dir()], "signal file", chk, "signal.file") if sfile else None
    signal = SignalSpec(file=spath if spath is not None else Path(sfile or ""), column=sg["column"],
                        nominal_mw=sg["nominal_mw"], amplitude_mw=sg["amplitude_mw"],
                        start_offset_s=sg["start_offset_s"], y2_ref_mjps=sg["y2_ref_mjps"])

    rn = v["run"]
    run = RunSpec(ts_s=rn["ts_s"], t_start_s=rn["t_start_s"], duration_s=rn["duration_s"],
                  deadline_s=rn["deadline_s"], output_dir=Path(rn["output_dir"]).expanduser(),
                  clip_inputs=rn["clip_inputs"])
    cn = v["constraints"]
    constraints = Constraints(pressure_band_kpa=cn["pressure_band_kpa"], u_min=cn["u_min"], u_max=cn["u_max"])

    # [controller]: its settings through the controller's own schema, in this same pass
    ct = v["controller"]
    ctype = ct.get("type") or ""
    settings = {k: val for k, val in ct.items() if k != "type"}
    if ctype in REGISTRY:
        try:
            cls = settings_class(ctype)
        except ImportError as exc:
            chk.bad("controller.type", f"{ctype!r} is not available ({exc})")
            cls = None
        if cls is not None:
            found = []
            parse_settings(cls, settings, "controller.", found)
            chk.take(found)
    controller = ControllerSpec(type=ctype, settings=MappingProxyType(settings))

    figure = _parse_figure(v["figure"], chk, base) if "figure" in raw else None
    model = _parse_model(v["model"], chk)
    sensors = _parse_sensors(v["sensors"], raw.get("sensors"))
    disturbances = _parse_disturbances(v["disturbances"], raw.get("disturbances"), chk, base)
    supervisor = _parse_supervisor(v["supervisor"], chk)

    if chk.problems:
        raise ScenarioError(str(source) if source else "scenario", chk.problems)
    return Scenario(name=name, description=v["description"], plant=plant, signal=signal, run=run,
                    constraints=constraints, controller=controller, source=source, figure=figure,
                    model=model, sensors=sensors, disturbances=disturbances,
                    supervisor=supervisor)


def _parse_model(md: dict, chk: _Checker) -> Mapping[str, Any]:
    """``[model]`` (already checked against :data:`MODEL`): the given fields, checked together."""
    from districtfr.models.twosite.params import TwoSiteParams

    kw = {k: val for k, val in md.items() if val is not None}
    try:
        TwoSiteParams(**kw)
    except ValueError as exc:
        chk.bad("model", str(exc))
    return MappingProxyType(kw)


def _parse_sensors(sn: dict, raw_sn) -> SensorsSpec:
    """``[sensors]`` (already checked against :data:`SENSORS`): a noise model for the signals given."""
    from districtfr.cosim.loop.sensors import SignalNoise

    given = raw_sn if isinstance(raw_sn, dict) else {}
    noise = {name: SignalNoise(**sn[name]) for name in given
             if name != "seed" and isinstance(sn.get(name), dict) and isinstance(given[name], dict)}
    return SensorsSpec(seed=int(sn["seed"]), noise=MappingProxyType(noise))


def _parse_disturbances(ds: dict, raw_ds, chk: _Checker, base: Path | None) -> DisturbancesSpec:
    """``[disturbances]`` (already checked against :data:`DISTURBANCES`): one change per event, the
    profile files read."""
    from districtfr.cosim.loop.sensors import ParamEvent, ParamProfile

    raw_events = raw_ds.get("events") if isinstance(raw_ds, dict) else None
    raw_events = raw_events if isinstance(raw_events, list) else []
    events, profiles = [], []
    for i, e in enumerate(ds["events"]):
        path = f"disturbances.events[{i}]"
        raw_e = raw_events[i] if i < len(raw_events) and isinstance(raw_events[i], dict) else {}
        given = [k for k in ("value", "delta", "scale") if k in raw_e]
        if len(given) != 1:
            chk.bad(path, f"needs exactly one of value, delta, scale (got {given or 'none'})")
        elif e["param"] is not None and e["t_s"] is not None and e[given[0]] is not None:
            events.append(ParamEvent(param=e["param"], t_s=e["t_s"], ramp_s=e["ramp_s"],
                                     **{given[0]: e[given[0]]}))
    for i, e in enumerate(ds["profiles"]):
        path = f"disturbances.profiles[{i}]."
        if e["file"] is None or e["column"] is None:
            continue
        fp = _resolve_file(e["file"], base, [], "profile file", chk, path + "file")
        if fp is not None and e["param"] is not None:
            try:
                profiles.append(ParamProfile.from_csv(e["param"], fp, e["column"], e["time_column"]))
            except (OSError, ValueError) as exc:
                chk.bad(path + "file", str(exc))
    return DisturbancesSpec(events=tuple(events), profiles=tuple(profiles), told=bool(ds["told"]))


def _parse_supervisor(sv: dict, chk: _Checker):
    """``[supervisor]`` (already checked against :data:`SUPERVISOR`) as SupervisorSettings."""
    try:
        return SupervisorSettings(**sv)
    except ValueError as exc:
        for part in str(exc).split(": ", 1)[-1].split("; "):
            chk.bad("supervisor." + part.split("=", 1)[0], part)
        return SupervisorSettings()


def _parse_figure(fg: dict, chk: _Checker, base: Path | None) -> FigureSpec | None:
    """``[figure]`` (already checked against :data:`FIGURE`): the files resolved, the labels distinct."""
    entries = fg["runs"]
    if not entries:
        if not any(q.startswith("figure") for q in chk.problems):
            chk.bad("figure.runs", "must be a non-empty array of tables ([[figure.runs]])")
        return None
    runs = []
    for i, e in enumerate(entries):
        sc_path = None
        if e["scenario"] is not None:
            sc_path = _resolve_file(e["scenario"], base, [scenarios_dir()], "scenario", chk,
                                    f"figure.runs[{i}].scenario")
        runs.append(FigureRun(label=e["label"] if e["label"] is not None else f"run {i + 1}",
                              scenario=sc_path, overrides=tuple(e["set"])))
    labels = [r.label for r in runs]
    if len(set(labels)) != len(labels):
        chk.bad("figure.runs", f"labels must differ, got {labels}")
    if sum(r.is_main for r in runs) > 1:
        chk.bad("figure.runs", "at most one entry may be the scenario itself (no scenario, no set)")
    return FigureSpec(title=fg["title"], runs=tuple(runs))


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string (``--set controller.type=nmpc``)


def apply_overrides(raw: dict, overrides) -> tuple[dict, list[str]]:
    """Apply ``"a.b.c=value"`` overrides to a copy of ``raw``; returns (new dict, problems)."""
    import copy

    out = copy.deepcopy(raw)
    problems = []
    for item in overrides:
        if "=" not in item:
            problems.append(f"--set {item!r}: expected key=value, e.g. run.duration_s=600")
            continue
        key, text = item.split("=", 1)
        parts = [p.strip() for p in key.strip().split(".")]
        if not all(parts):
            problems.append(f"--set {item!r}: empty name in the dotted key {key!r}")
            continue
        node = out
        for i, p in enumerate(parts[:-1]):
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                problems.append(f"--set {item!r}: {'.'.join(parts[:i + 1])} is not a table")
                break
            node = nxt
        else:
            node[parts[-1]] = _parse_value(text.strip())
    return out, problems


def scenarios_dir() -> Path:
    """The directory of the scenario files that come with the package: ``scenarios/`` of a source
    checkout, else the copy an installed package carries (``<prefix>/share/districtfr/scenarios``)."""
    here = REPO / "scenarios"
    if here.is_dir():
        return here
    try:
        from importlib.metadata import PackageNotFoundError, files
        for f in files("districtfr") or ():
            if f.name == "fig6.toml" and f.parent.name == "scenarios":
                return Path(f.locate()).resolve().parent
    except PackageNotFoundError:
        pass
    return here


def find_scenario(path) -> Path:
    """``path`` if it is a file, else a bare name of a scenario that comes with the package
    (``cosim run fig8_u1limit.toml`` finds ``scenarios/fig8_u1limit.toml``; the suffix may be left
    out). Unchanged if neither exists (the caller reports it)."""
    p = Path(path).expanduser()
    if p.is_file() or p.is_absolute() or len(p.parts) != 1:
        return p
    for name in (p.name, p.name + ".toml"):
        if (scenarios_dir() / name).is_file():
            return scenarios_dir() / name
    return p


def load_scenario(path, overrides=()) -> Scenario:
    """Read a TOML scenario file, apply ``overrides`` ("section.key=value"), validate.

    Raises :class:`ScenarioError` (all problems at once), also for a missing file or bad TOML.
    """
    path = Path(path)
    if not path.is_file():
        shipped = sorted(q.name for q in scenarios_dir().glob("*.toml")) if scenarios_dir().is_dir() else []
        hint = f" (the scenarios that come with the package, in {scenarios_dir()}: {', '.join(shipped)})" \
            if shipped else ""
        raise ScenarioError(str(path), ["scenario file not found" + hint])
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), [f"not valid TOML: {clip_text(str(exc), 300)}"]) from None
    except UnicodeDecodeError as exc:
        line = path.read_bytes()[:exc.start].count(b"\n") + 1
        raise ScenarioError(str(path), [f"line {line}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} "
                                        f"at offset {exc.start}); TOML files are UTF-8"]) from None
    except IsADirectoryError:
        raise ScenarioError(str(path), ["is a directory, not a scenario file"]) from None
    except PermissionError:
        raise ScenarioError(str(path), ["cannot be read (permission denied)"]) from None
    raw, problems = apply_overrides(raw, overrides)
    try:
        sc = parse_scenario(raw, source=path.resolve())
    except ScenarioError as exc:
        raise ScenarioError(str(path), problems + exc.problems) from None
    if problems:
        raise ScenarioError(str(path), problems)
    return sc


def default_scenario_path() -> Path:
    """scenarios/fig6.toml (the paper's main case) if it exists, else scenarios/open_loop.toml."""
    fig6 = scenarios_dir() / "fig6.toml"
    return fig6 if fig6.is_file() else scenarios_dir() / "open_loop.toml"


def _supervisor_dict(scenario: Scenario) -> dict:
    from dataclasses import asdict
    return asdict(scenario.supervisor or SupervisorSettings())


def resolve(scenario: Scenario) -> dict:
    """The scenario with every default filled in, as a JSON-able dict (what metadata.json stores)."""
    return {
        "name": scenario.name,
        "description": scenario.description,
        "source": str(scenario.source) if scenario.source else None,
        "plant": {"kind": scenario.plant.kind,
                  "fmu": str(scenario.plant.fmu or DEFAULT_FMU),
                  "fallback": scenario.plant.fallback, "substep_s": scenario.plant.substep_s,
                  "allow_invalid_fmu": scenario.plant.allow_invalid_fmu,
                  "initial_state": (scenario.plant.initial_state if isinstance(scenario.plant.initial_state, str)
                                    else list(scenario.plant.initial_state)),
                  "params": dict(scenario.plant.params), "variables": dict(scenario.plant.variables)},
        "signal": {"file": str(scenario.signal.file), "column": scenario.signal.column,
                   "nominal_mw": scenario.signal.nominal_mw, "amplitude_mw": scenario.signal.amplitude_mw,
                   "start_offset_s": scenario.signal.start_offset_s,
                   "y2_ref_mjps": scenario.y2_ref_mjps()},
        "run": {"ts_s": scenario.run.ts_s, "t_start_s": scenario.run.t_start_s,
                "duration_s": scenario.run.duration_s,
                "deadline_s": scenario.run.deadline_s if scenario.run.deadline_s is not None else scenario.run.ts_s,
                "output_dir": str(scenario.run.output_dir), "clip_inputs": scenario.run.clip_inputs},
        "constraints": {"pressure_band_kpa": (list(scenario.constraints.pressure_band_kpa)
                                              if scenario.constraints.pressure_band_kpa else False),
                        "u_min": list(scenario.constraints.u_min), "u_max": list(scenario.constraints.u_max)},
        "controller": {"type": scenario.controller.type, **_plain(scenario.controller.settings)},
        "model": {k: v for k, v in vars(scenario.model_params()).items()},
        "sensors": {"seed": scenario.sensors.seed,
                    **{k: vars(v) for k, v in scenario.sensors.noise.items()}},
        "disturbances": {"told": scenario.disturbances.told,
                         "events": [vars(e) for e in scenario.disturbances.events],
                         "profiles": [{"param": p.param, "t_s": p.t.tolist(), "value": p.value.tolist()}
                                      for p in scenario.disturbances.profiles]},
        "supervisor": _supervisor_dict(scenario),
        "figure": (None if scenario.figure is None else
                   {"title": scenario.figure.title,
                    "runs": [{"label": r.label, "scenario": str(r.scenario) if r.scenario else None,
                              "set": list(r.overrides)} for r in scenario.figure.runs]}),
    }


def _plain(m):
    if isinstance(m, Mapping):
        return {k: _plain(v) for k, v in m.items()}
    if isinstance(m, (list, tuple)):
        return [_plain(v) for v in m]
    return m


# --------------------------------------------------------------------------------------------------
# from a scenario to objects
# --------------------------------------------------------------------------------------------------


@dataclass
class Prepared:
    """Everything ``districtfr.cosim.loop.master.run`` needs, built from a scenario, and the scenario resolved once
    (``resolved``: :func:`resolve`'s dict, what the run's metadata stores and scoring and figures use)."""

    plant: Any
    controller: Any
    reference: Any
    settings: Any
    plant_info: dict
    warnings: list[str]
    resolved: dict = field(default_factory=dict)
    sensors: Any = None
    events: Any = None
    supervisor: Any = None   # districtfr.cosim.loop.supervisor.Supervisor, or None when disabled


def _measured_spec():
    from districtfr.fmus.build import default_spec
    return default_spec(measured_only=True)


def _build_plant(sc: Scenario, kind: str, problems: list[str], notes: list[str]):
    params = sc.plant_params()
    info: dict[str, Any] = {"kind": kind}
    if kind == "fmu":
        path = sc.plant.fmu or DEFAULT_FMU
        if path in (DEFAULT_FMU, DEFAULT_FMU3, MEASURED_FMU):
            try:
                from districtfr.fmus.build import ensure_fmu
            except ImportError:
                ensure_fmu = None
            reason = "no C compiler to build it"
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    version = ({"fmi_version": 3} if path == DEFAULT_FMU3 else
                               {"spec": _measured_spec()} if path == MEASURED_FMU else {})
                    built = (ensure_fmu(path, **version)
                             if ensure_fmu is not None else (path if path.is_file() else None))
                except RuntimeError as exc:  # compilation failed
                    built, reason = None, str(exc)
            notes.extend(str(w.message) for w in caught)
            if built is None:
                if not sc.plant.fallback:
                    problems.append(f"plant: the FMU {path} is missing or stale and cannot be built "
                                    f"({reason}) and plant.fallback = false")
                    return None, info
                msg = (f"the FMU {path} is not available ({reason}): "
                       f"falling back to the Python plant")
                warnings.warn(msg, RuntimeWarning, stacklevel=3)
                notes.append(msg)
                kind = "python"
                info = {"kind": "python", "fallback_from": "fmu", "reason": msg}
            else:
                path = Path(built)
        if kind == "fmu":
            import hashlib
            try:
                # parameters that change during the run need their value references now
                moving = {e.param for e in sc.disturbances.events} | {p.param for p in sc.disturbances.profiles}
                overrides = {n: getattr(params, n) for n in moving}
                overrides.update(sc.plant.params)
                plant = FMUPlant(path, params_overrides=overrides,
                                 variable_map=dict(sc.plant.variables), substep_s=sc.plant.substep_s,
                                 allow_invalid=sc.plant.allow_invalid_fmu)
            except FMUInterfaceError as exc:
                problems.extend(f"plant: {p}" for p in exc.problems)
                return None, info
            except (OSError, ValueError) as exc:
                problems.append(f"plant: {exc}")
                return None, info
            info.update(fmu=str(path), sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
                        substep_s=sc.plant.substep_s)
            return plant, info
    plant = PythonPlant(params, substep_s=sc.plant.substep_s or DEFAULT_SUBSTEP_S)
    info["substep_s"] = plant.substep_s
    return plant, info


def prepare(sc: Scenario, *, plant_kind: str | None = None) -> Prepared:
    """Load the signal, build plant and controller, and the master settings.

    Every problem found (signal file unusable or too short for the run, controller settings the
    factory rejects, an FMU that does not fit the interface) is collected into one
    :class:`ScenarioError`. The caller closes ``prepared.plant``.
    """
    problems: list[str] = []
    notes: list[str] = []
    if plant_kind is not None and plant_kind not in ("fmu", "python"):
        problems.append(f"plant kind {plant_kind!r}: must be 'fmu' or 'python'")
        plant_kind = None
    signal = None
    try:
        signal = load_regd(sc.signal.file, column=sc.signal.column)
    except SignalError as exc:
        problems.append(f"signal.file: {exc}")
    n_steps = None
    if signal is not None or sc.run.duration_s is not None:
        n_steps = sc.n_steps(signal)
        if n_steps < 1:
            problems.append(f"run: no step to run (t_start_s = {sc.run.t_start_s:g} s, "
                            f"duration {n_steps * sc.run.ts_s:g} s)")
    if signal is not None and n_steps is not None and n_steps >= 1:
        # The last decision is at t_{n−1}; sample-and-hold makes the sample there hold until t_n.
        t_last_decision = sc.run.t_start_s + (n_steps - 1) * sc.run.ts_s
        if t_last_decision >= 0:
            try:
                require_duration(signal, float(signal.t_s[0]) + sc.signal.start_offset_s + t_last_decision)
            except SignalError as exc:
                problems.append(f"signal.file: {exc} (start_offset_s = {sc.signal.start_offset_s:g} s, "
                                f"last decision at run time {t_last_decision:g} s)")
    try:
        params = sc.model_params()
    except ValueError as exc:
        problems.append(f"plant.params: {exc}")
        params = None
    if params is not None and sc.plant.substep_s is not None:
        h_max = max_stable_rk4_step_s(params)
        if sc.plant.substep_s > h_max:
            problems.append(f"plant.substep_s: {sc.plant.substep_s:g} s exceeds the model's stable RK4 "
                            f"step {h_max:.3g} s (the plant's integrator would diverge)")
    controller = None
    if params is not None:
        ctx = ControllerContext(params=params, ts_s=sc.run.ts_s, constraints=sc.constraints,
                                base_mw=params.base_mw)
        try:
            controller = make_controller(sc.controller.type, _estimator_noise(sc, params), ctx)
            check_sampling_time(controller, sc.run.ts_s)
        except SamplingTimeMismatch as exc:
            problems.append(f"controller: {exc} (run.ts_s)")
        except (ValueError, TypeError, KeyError) as exc:
            problems.append(f"controller: {exc}")
        except ImportError as exc:
            problems.append(f"controller.type: {sc.controller.type!r} is not available ({exc})")
    # built even when other problems were found, so that its own problems join the same list
    plant, info = _build_plant(sc, plant_kind or sc.plant.kind, problems, notes)
    if plant is not None and controller is not None and plant.x is None \
            and getattr(controller, "reads_state", True):
        # checked here, not at the first step: the run would otherwise fail after warm-up
        est = getattr(getattr(controller, "estimator", None), "name", None)
        what = (f'controller.estimator = "{est}" reads the plant\'s internal state' if est else
                f"controller {sc.controller.type!r} reads the plant's internal state")
        problems.append(f"{what}, and the plant {info.get('fmu', info.get('kind'))} exposes no state "
                        f"(only its inputs and measured outputs): use controller.estimator = \"ekf\" "
                        f"(the LTV-MPC), or a plant that exposes its 13 states")
    if problems:
        if plant is not None:
            plant.close()
        raise ScenarioError(str(sc.source) if sc.source else sc.name, problems)
    x0 = None if sc.plant.initial_state == "nominal" else tuple(sc.plant.initial_state)
    c = sc.constraints
    settings = MasterSettings(n_steps=n_steps, ts_s=sc.run.ts_s, t0_s=sc.run.t_start_s,
                              deadline_s=sc.run.deadline_s, x0=x0,
                              u_min=c.u_min if sc.run.clip_inputs else None,
                              u_max=c.u_max if sc.run.clip_inputs else None)
    reference = RegDReference(signal, nominal_mw=sc.signal.nominal_mw, amplitude_mw=sc.signal.amplitude_mw,
                              y2_ref_mjps=sc.y2_ref_mjps(), start_offset_s=sc.signal.start_offset_s)
    from districtfr.cosim.loop.sensors import PlantEvents, SensorModel
    sensors = SensorModel(dict(sc.sensors.noise), sc.sensors.seed) if sc.sensors.noise else None
    d = sc.disturbances
    events = None
    if d.events or d.profiles:
        truth = sc.plant_params()
        tell = None
        if d.told:
            tell = getattr(controller, "set_model_params", None)
            if not callable(tell):
                raise ScenarioError(str(sc.source), [f"disturbances.told: controller type "
                                                     f"{sc.controller.type!r} cannot be told the "
                                                     "plant's changes (no set_model_params)"])
        events = PlantEvents({n: getattr(truth, n) for n in {e.param for e in d.events}
                              | {p.param for p in d.profiles}}, d.events, d.profiles, tell=tell)
    sv = sc.supervisor or SupervisorSettings()
    supervisor = (Supervisor.for_model(params, ts_s=sc.run.ts_s, band_kpa=c.pressure_band_kpa,
                                       u_min=c.u_min, u_max=c.u_max, settings=sv)
                  if sv.enabled else None)
    return Prepared(plant=plant, controller=controller, reference=reference, settings=settings,
                    plant_info=info, warnings=notes, resolved=resolve(sc), sensors=sensors,
                    events=events, supervisor=supervisor)


def _estimator_noise(sc: Scenario, params) -> dict:
    """The controller settings, with the EKF told the declared sensor noise (σ at the nominal
    readings, never below its own default) unless the settings name it themselves."""
    settings = _plain(sc.controller.settings)
    if settings.get("estimator") != "ekf" or not sc.sensors.noise:
        return settings
    from districtfr.controllers.estimation.twosite import DEFAULT_NOISE_STD
    from districtfr.models.twosite.equilibrium import equilibrium
    from districtfr.models.twosite.sensors import SIGNAL_NAMES, measured_signals_function

    nominal = dict(zip(SIGNAL_NAMES, np.asarray(
        measured_signals_function()(equilibrium(P=params)[0], params.vector())).ravel()))
    est = dict(settings.get("estimator_settings", {}))
    given = dict(est.get("noise_std", {}))
    for name, sn in sc.sensors.noise.items():
        if name in given or name not in nominal:
            continue
        sigma = sn.sigma_at(nominal[name])
        if sigma > 0:
            given[name] = max(sigma, DEFAULT_NOISE_STD.get(name, 0.0))
    est["noise_std"] = given
    settings["estimator_settings"] = est
    return settings
