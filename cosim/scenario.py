"""Scenario files (TOML) → frozen dataclasses (:class:`Scenario`); :mod:`districtfr.cosim.prepare` makes
a ready-to-run plant, controller, estimator and reference of one.

An example (every key optional unless marked; units in the names; the full key table of the
default plant, generated from the one declaration of the schema, :func:`scenario_schema`, follows)::

    name = "open_loop"                 # default: the file's stem
    description = "…"
    base = "fig6.toml"                 # optional: start from another scenario file (relative to this
                                       #   one, else a shipped scenario); this file's keys win

    [plant]
    model = "twosite"                  # the plant's description: a name in districtfr.models.PLANTS,
                                       #   or "module:attribute" of a plant package of your own
    kind = "fmu"                       # "fmu" | "python"
    fmu = "fmus/TwoSiteDHC.fmu"        # relative to the scenario file, else to the repository;
                                       #   "fmus/TwoSiteDHC-fmi3.fmu": the plant as FMI 3.0 (built too)
    fallback = true                    # no C compiler to build the default FMU → Python plant + warning
    substep_s = 0.01                   # integrator sub-step [s]; default: the plant's own (0.01 s)
    allow_invalid_fmu = false          # load an FMU that fmpy's validation finds problems in
    initial_state = "nominal"          # or one number per state (the model's order and units)
    [plant.params]                     # overrides of the plant's parameters (physical units),
    Q_L2 = 5.5                         #   for an FMU also any other Real parameter of it
    [plant.variables]                  # FMU variable names: interface name = "name in the FMU"
    u1 = "fuel_ref_gt1"

    [model]                            # the controller's prediction-model parameters; default: the
    Q_L2 = 5.0                         #   nominal parameters (with the plant's modelling choices,
                                       #   e.g. friction_law), NOT [plant.params]: the plant's
                                       #   parameters are the truth, unknown to the controller

    [sensors]                          # imperfect readings (the plant description's reading names)
    seed = 0                           # the same seed gives the same run bit for bit
    [sensors.p1_kpa]                   # per signal, all optional (the signal's unit):
    std = 1.0                          #   noise σ; rel_std = 0.005 (σ relative to the reading);
                                       #   bias = 0.1; quantum = 0.1 (quantization step)
    fault_t_s = 600.0                  #   a fault from this run time (to fault_end_s): fault_bias = 3.0,
    fault_stuck = true                 #   fault_drift_per_s, fault_stuck, fault_dropout (NaN),
                                       #   fault_spike = 1e6 every fault_spike_every_s = 60

    [disturbances]                     # changes of the true plant's parameters during the run
    told = false                       # true: the controller's model takes each change too (a reference)
    [[disturbances.events]]            # a step (or a ramp over ramp_s) at run time t_s
    param = "Q_L2"                     #   any numeric parameter of the plant (heat demands Q_L1, …)
    t_s = 1200.0
    scale = 1.1                        #   exactly one of value / delta / scale
    ramp_s = 0.0
    [[disturbances.profiles]]          # a time profile from a CSV (sample and hold)
    param = "Q_L1"
    file = "heat_site1.csv"            #   relative to the scenario file
    column = "Q_L1_mjps"
    time_column = "t_s"                #   run time [s]

    [signal]
    market = "pjm_regd"                # the regulation market (districtfr.cosim.market.base.MARKETS)
    file = "regd_paper_40min_2s.csv"   # relative to the scenario file, the repository, or the
                                       #   shared data directory (districtfr.core.paths.shared_data_dir())
    column = "regd"                    # default: the market's
    nominal_mw = 5.0                   # y1_ref = nominal_mw + amplitude_mw·signal
    amplitude_mw = 2.0
    start_offset_s = 0.0               # signal time at run time 0
    y2_ref_mjps = 1.69                 # a set-point output's reference; default: the model's
                                       #   steady value at nominal power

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
    pressure_band_kpa = [730.0, 830.0] # or false (no pressure constraint); default: the plant's band
    u_min = [0.0, 0.0]                 # default: the plant's input range
    u_max = [1.0, 1.0]

    [controller]                       # required
    type = "feedforward"               # a name in districtfr.controllers.registry.REGISTRY
    # … every other key is the controller's setting, validated by its settings class

    [supervisor]                       # the safety supervisor (districtfr.cosim.loop.supervisor), on by default
    enabled = true
    pressure_margin_kpa = 15.0         # trip when the pressure leaves the band by more than this
    max_speed_dev_hz = 0.05            # (the plant's own keys: its description's safety_fields)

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
applied before validation, after the ``base`` files are merged in.

Keys (``controller.*`` beyond ``type``: see the controller's module, e.g. :mod:`districtfr.controllers.ltv_mpc`):

"""
from __future__ import annotations

import copy
import functools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from districtfr.controllers.registry import REGISTRY, known_controller, settings_class
from districtfr.core.contract import TS_S, Constraints
from districtfr.core.errors import InputError, clip_text
from districtfr.core.paths import REPO, SHARED_DATA_ENV, shared_data_dir
from districtfr.core.plant import reference_name
from districtfr.core.schema import REQUIRED, Field, Section, is_finite_number, parse_settings
from districtfr.cosim.loop.supervisor import SUPERVISOR_FIELDS, SupervisorSettings
from districtfr.cosim.market.base import DEFAULT_MARKET, MARKETS, market
from districtfr.cosim.plants.fmu import interface_names
from districtfr.fmus.build import fmu_path
from districtfr.models import DEFAULT_PLANT, PLANTS, plant_model

__all__ = ["ScenarioError", "Scenario", "FigureSpec", "FigureRun", "PlantSpec", "SignalSpec", "RunSpec",
           "ControllerSpec", "load_scenario", "parse_scenario", "apply_overrides", "resolve",
           "scenario_schema", "SCENARIO_SCHEMA", "named_fmus", "default_fmu", "default_scenario_path", "scenarios_dir",
           "find_scenario", "MAX_BASE_DEPTH"]

#: how many ``base`` files deep a scenario may reach (a longer chain is a cycle or a mistake)
MAX_BASE_DEPTH = 8


class ScenarioError(InputError):
    """A scenario that cannot run; ``problems`` lists each one (dotted path: what is wrong)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        super().__init__(f"{source}: {len(problems)} problem(s):\n  - " + "\n  - ".join(problems),
                         problems=problems, source=str(source))


# --------------------------------------------------------------------------------------------------
# the plant's FMUs: how scenario files name them, wherever they are built
# --------------------------------------------------------------------------------------------------


def named_fmus(model) -> dict[Path, tuple[bool, int]]:
    """The FMUs of a plant description that the project builds on demand, by path: (measured only,
    FMI version) — ``fmus/<id>.fmu``, ``fmus/<id>-fmi3.fmu`` and ``fmus/<id>Measured.fmu`` for the
    description's ``fmu_identifier`` (the two-site plant's ``TwoSiteDHC``); empty for a plant
    without one."""
    ident = getattr(model, "fmu_identifier", None)
    if not ident:
        return {}
    return {fmu_path(ident, 2): (False, 2), fmu_path(ident, 3): (False, 3),
            fmu_path(ident + "Measured", 2): (True, 2)}


def default_fmu(model) -> Path | None:
    """The plant's own FMU (FMI 2.0, its states exposed), or None for a plant without one."""
    ident = getattr(model, "fmu_identifier", None)
    return fmu_path(ident, 2) if ident else None


# --------------------------------------------------------------------------------------------------
# the parsed scenario
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlantSpec:
    """``model`` the plant description's name; ``kind`` "fmu"/"python"; ``fmu`` resolved path or None
    (the plant's default FMU); ``params`` / ``variables`` read-only mappings; ``initial_state``
    "nominal" or one float per state."""

    model: str = DEFAULT_PLANT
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
    """The market and its signal: ``file`` resolved path; ``column`` None = the market's own;
    ``references`` the set-point outputs' references as given (output name → value, None = the
    model's steady value at nominal power)."""

    file: Path
    market: str = DEFAULT_MARKET
    column: str | None = None
    nominal_mw: float = 5.0
    amplitude_mw: float = 2.0
    start_offset_s: float = 0.0
    references: Mapping[str, float | None] = field(default_factory=lambda: MappingProxyType({}))
    cap_at_angle_deg: float = 60.0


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
    """``type`` (registry name or ``"module:factory"``) and its ``settings`` (read-only mapping,
    validated against its settings class)."""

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

    @property
    def plant_model(self):
        """The plant's description (:class:`districtfr.core.plant.PlantModel`)."""
        return plant_model(self.plant.model)

    @property
    def market(self):
        """The regulation market (:class:`districtfr.cosim.market.base.Market`)."""
        return market(self.signal.market)

    def plant_params(self):
        """The true plant's parameters (defaults with the ``[plant.params]`` entries that are model
        parameters; FMU-only parameters do not enter the model)."""
        pm = self.plant_model
        names = {f.name for f in pm.parameter_fields}
        return pm.make_params(**{k: v for k, v in self.plant.params.items() if k in names})

    def model_params(self):
        """The controller's prediction model: the nominal parameters, with the plant's modelling
        choices (the description's ``modelling_choices``, e.g. the two-site plant's friction law),
        overridden by ``[model]``."""
        pm = self.plant_model
        kw = {k: self.plant.params[k] for k in getattr(pm, "modelling_choices", ()) if k in self.plant.params}
        kw.update(self.model)
        return pm.make_params(**kw)

    def setpoints(self) -> dict[str, float]:
        """Each set-point output's reference: given, or the model's steady value at nominal power."""
        pm = self.plant_model
        given = self.signal.references
        out = {}
        for name in pm.roles.setpoints:
            v = given.get(name)
            out[name] = float(v) if v is not None else float(pm.setpoint(name, self.model_params(),
                                                                         self.signal.nominal_mw))
        return out

    def controller_settings(self) -> dict:
        """The controller's settings as plain dicts and lists (what its factory takes)."""
        return _plain(self.controller.settings)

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
# key table, the parser and the documentation test all read it. Some sections depend on the plant:
# its parameters, readings, states, input count, set-point outputs and safety settings.
# --------------------------------------------------------------------------------------------------


def _param_value(v) -> str | None:
    return None if is_finite_number(v) or isinstance(v, str) else f"must be a finite number, got {v!r}"


def _variable_name(v) -> str | None:
    return None if isinstance(v, str) and v else f"must be an FMU variable name (string), got {v!r}"


def overrides_problem(v) -> str | None:
    """A schema ``check``: a list of "key=value" strings (scenario overrides), else what is wrong."""
    if isinstance(v, list) and all(isinstance(x, str) and "=" in x for x in v):
        return None
    return f"must be a list of \"key=value\" strings, got {v!r}"


def _known_plant(v) -> str | None:
    try:
        plant_model(v)
    except ValueError as exc:
        return str(exc)
    return None


def market_problem(v) -> str | None:
    """A schema ``check``: a registered market's name, else what is wrong."""
    try:
        market(v)
    except ValueError as exc:
        return str(exc)
    return None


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
    if u_min is not None and u_max is not None and any(a > b for a, b in zip(u_min, u_max)):
        return [f"{path.rstrip('.')}: u_min {list(u_min)} exceeds u_max {list(u_max)}"]
    return []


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

FIGURE = Section("figure", (
    Field("title", "str", None, doc="title of the paper's overlay figure"),
), sections=(
    Section("runs", (
        Field("label", "str", REQUIRED, doc="the legend text of this run"),
        Field("scenario", "str", None, doc="another scenario file (relative to this one); default: this scenario"),
        Field("set", "any", (), check=overrides_problem, doc="overrides \"key=value\" of that scenario"),
    ), array=True, doc="one entry per run, in colour order (blue, green, orange, …)"),
), doc="optional: the paper's overlay figure of several runs")


@functools.lru_cache(maxsize=16)
def scenario_schema(model) -> Section:
    """The scenario file's schema for the plant described by ``model`` (its parameter fields, its
    readings, its states and inputs, its set-point outputs and its safety settings)."""
    nx, nu = len(model.states), len(model.inputs)
    op = model.operating_point
    params = tuple(f for f in model.parameter_fields)
    numeric = {f.name for f in params if f.kind == "float"}

    def initial_state(v) -> str | None:
        if v == "nominal" or (isinstance(v, list) and len(v) == nx and all(is_finite_number(a) for a in v)):
            return None
        return f"must be \"nominal\" or a list of {nx} finite numbers, got {v!r}"

    def model_parameter(v) -> str | None:
        return None if v in numeric else f"unknown model parameter {v!r}"

    fmu_doc = "FMU file, relative to the scenario file, else to the repository"
    ident = getattr(model, "fmu_identifier", None)
    if ident:
        fmu_doc += (f" (default: fmus/{ident}.fmu, built on demand; fmus/{ident}-fmi3.fmu: the plant as "
                    f"FMI 3.0, built too; fmus/{ident}Measured.fmu: inputs and measured outputs only, no "
                    f"state, built too)")
    plant = Section("plant", (
        Field("model", "str", DEFAULT_PLANT, check=_known_plant,
              doc="the plant's description: " + ", ".join(sorted(PLANTS)) + ", or \"module:attribute\""),
        Field("kind", "str", "fmu", choices=("fmu", "python"), doc="the FMU through fmpy, or the Python model"),
        Field("fmu", "str", None, doc=fmu_doc),
        Field("fallback", "bool", True, doc="no C compiler to build the default FMU: the Python plant and a warning"),
        Field("allow_invalid_fmu", "bool", False, doc="load an FMU that fmpy's validation finds problems in"),
        Field("substep_s", "float", None, unit="s", min=0.0, min_exclusive=True,
              doc="integrator sub-step (default: the plant's own)"),
        Field("initial_state", "any", "nominal", check=initial_state,
              doc=f"\"nominal\", or {nx} numbers (the model's states, in order)"),
    ), sections=(
        Section("params", extra=Field("", "any", check=_param_value),
                doc="overrides of the plant's parameters (physical units); for an FMU also any other Real parameter"),
        Section("variables", extra=Field("", "any", check=_variable_name),
                doc="FMU variable names: interface name = \"name in the FMU\""),
    ), doc="the plant")
    setpoints = tuple(Field(reference_name(name), "float", None, unit=_unit(model, name),
                            doc=f"reference of {name} (default: the model's steady value at nominal power)")
                      for name in model.roles.setpoints)
    signal = Section("signal", (
        Field("market", "str", DEFAULT_MARKET, check=market_problem,
              doc="the regulation market: " + ", ".join(sorted(MARKETS)) + ", or \"module:attribute\""),
        Field("file", "str", "regd_paper_40min_2s.csv",
              doc="signal file, relative to the scenario file, the repository or the shared data directory"),
        Field("column", "str", None, doc="the signal's column (default: the market's, regd for PJM)"),
        Field("nominal_mw", "float", op.nominal_mw, unit="MW",
              doc="power reference = nominal_mw + amplitude_mw·signal"),
        Field("amplitude_mw", "float", op.amplitude_mw, unit="MW", doc="the regulation capability sold"),
        Field("start_offset_s", "float", 0.0, unit="s", min=0.0, doc="signal time at run time 0"),
        Field("cap_at_angle_deg", "float", 60.0, unit="deg", min=0.0, min_exclusive=True, max=90.0,
              doc="the controller's power reference is capped at what the plant delivers in steady state "
                  "with every rotor angle within this (90: the static stability limit itself)"),
        *setpoints,
    ), doc="the market's signal and the references")
    band_doc = ("[low, high], or false (no pressure constraint)" if op.band_kpa is None else
                f"[low, high], or false (no pressure constraint); default: the plant's {op.band_kpa[0]:g}–"
                f"{op.band_kpa[1]:g} kPa")
    constraints = Section("constraints", (
        Field("pressure_band_kpa", "floats", op.band_kpa, length=2, nullable=True, increasing=True,
              unit="kPa", doc=band_doc),
        Field("u_min", "floats", tuple(v.min for v in model.inputs), length=nu,
              doc="lower input limits (default: the plant's input range)"),
        Field("u_max", "floats", tuple(v.max for v in model.inputs), length=nu, doc="upper input limits"),
    ), checks=(_inputs_ordered,), doc="operating limits")
    controller = Section("controller", (
        Field("type", "str", REQUIRED, check=known_controller,
              doc="a name in districtfr.controllers.registry.REGISTRY (" + ", ".join(sorted(REGISTRY))
                  + ") or \"module:factory\""),
    ), extra=True, required=True,
        doc="needs at least type = one of " + ", ".join(sorted(REGISTRY)) + "; every other key is the "
            "controller's setting, validated against its settings class "
            "(districtfr.controllers.registry.settings_class)")
    model_section = Section("model", params,
                            doc="the controller's prediction model: the plant's parameters (default: the nominal "
                                "ones with the plant's modelling choices), NOT [plant.params] (the truth)")
    units = {v.name: v.unit for v in (*model.readings, *model.inputs)}
    sensors = Section("sensors", (
        Field("seed", "int", 0, min=0, doc="the same seed gives the same run bit for bit"),
    ), sections=tuple(Section(name, (
        Field("std", "float", 0.0, unit=unit, min=0.0, doc="noise σ"),
        Field("rel_std", "float", 0.0, unit="1", min=0.0, doc="noise σ relative to the reading"),
        Field("bias", "float", 0.0, unit=unit, doc="constant offset"),
        Field("quantum", "float", 0.0, unit=unit, min=0.0, doc="quantization step (0: none)"),
        Field("fault_t_s", "float", None, nullable=True, unit="s", doc="a fault starts at this run time"),
        Field("fault_end_s", "float", None, nullable=True, unit="s", doc="… and ends here (default: never)"),
        Field("fault_bias", "float", 0.0, unit=unit, doc="fault: a step of this size"),
        Field("fault_drift_per_s", "float", 0.0, unit=f"{unit}/s", doc="fault: a ramp"),
        Field("fault_stuck", "bool", False, doc="fault: the reading freezes at its last value"),
        Field("fault_dropout", "bool", False, doc="fault: no reading (NaN)"),
        Field("fault_spike", "float", 0.0, unit=unit, doc="fault: a spike of this size every fault_spike_every_s"),
        Field("fault_spike_every_s", "float", 60.0, unit="s", min=0.0, min_exclusive=True),
    ), doc=f"the readings of {name}") for name, unit in units.items()),
        doc="imperfect readings (the plant's reading names), per signal")
    disturbances = Section("disturbances", (
        Field("told", "bool", False, doc="the controller's model takes each change when the plant does: a "
                                         "perfect-model reference (a real controller is not told)"),
    ), sections=(
        Section("events", (
            Field("param", "str", REQUIRED, check=model_parameter, doc="a numeric plant parameter, e.g. Q_L2"),
            Field("t_s", "float", REQUIRED, unit="s", doc="run time of the change"),
            Field("value", "float", None, doc="the new value (exactly one of value, delta, scale)"),
            Field("delta", "float", None, doc="added to the value"),
            Field("scale", "float", None, doc="multiplies the value"),
            Field("ramp_s", "float", 0.0, unit="s", min=0.0, doc="a ramp over this long (0: a step)"),
        ), array=True, doc="a step (or a ramp) of a true plant parameter"),
        Section("profiles", (
            Field("param", "str", REQUIRED, check=model_parameter, doc="a numeric plant parameter, e.g. Q_L1"),
            Field("file", "str", REQUIRED, doc="CSV file, relative to the scenario file"),
            Field("column", "str", REQUIRED, doc="the parameter's column"),
            Field("time_column", "str", "t_s", doc="the run time's column [s]"),
        ), array=True, doc="a time profile of a true plant parameter from a CSV (sample and hold)"),
    ), doc="changes of the true plant's parameters during the run")
    supervisor = Section("supervisor", SUPERVISOR_FIELDS + tuple(model.safety_fields),
                         doc="the safety supervisor (districtfr.cosim.loop.supervisor), on by default")
    return Section("", (
        Field("name", "str", None, doc="default: the file's stem"),
        Field("description", "str", "", doc="free text"),
        Field("base", "str", None, doc="another scenario file this one starts from (relative to this one, else a "
                                       "shipped scenario by name); this file's keys win"),
    ), sections=(plant, signal, RUN, constraints, controller, FIGURE, model_section, sensors, disturbances,
                 supervisor))


def _unit(model, output: str) -> str:
    return next((v.unit for v in model.outputs if v.name == output), "")


#: the schema of a scenario of the default plant (the key table below)
SCENARIO_SCHEMA = scenario_schema(plant_model(DEFAULT_PLANT))
if __doc__ is not None:   # the key table, from the schema (python -OO strips docstrings)
    __doc__ += SCENARIO_SCHEMA.doc_table() + "\n"


def _plant_of(raw: Mapping) -> tuple[Any, str | None]:
    """(the plant description the scenario names, the problem naming it or None)."""
    pl = raw.get("plant") if isinstance(raw.get("plant"), Mapping) else {}
    name = pl.get("model", DEFAULT_PLANT)
    if not isinstance(name, str):
        return plant_model(DEFAULT_PLANT), f"plant.model: must be a string, got {name!r}"
    try:
        return plant_model(name), None
    except ValueError as exc:
        return plant_model(DEFAULT_PLANT), f"plant.model: {exc}"


def parse_scenario(raw: dict, *, source: Path | None = None) -> Scenario:
    """Validate a scenario table (as read from TOML, ``base`` files merged) into a :class:`Scenario`.

    One pass over the plant's :func:`scenario_schema` and the controller's settings class: raises
    :class:`ScenarioError` listing every unknown key, wrong type, bad value and missing file.
    """
    chk = _Checker()
    base = source.parent if source is not None else None
    if isinstance(raw.get("base"), str):   # (a file's bases are merged when it is read)
        raw = merge_tables(read_with_bases(_base_path(raw["base"], source)), {k: v for k, v in raw.items()
                                                                             if k != "base"})
    model, bad_model = _plant_of(raw)
    found: list[str] = []
    v = scenario_schema(model).parse(raw, "", found)
    chk.take([q for q in found if not (bad_model and q.startswith("plant.model:"))])
    if bad_model:
        chk.bad(*bad_model.split(": ", 1))
    name = v["name"] if v["name"] is not None else (source.stem if source is not None else "scenario")

    # [plant]: what depends on other keys (the kind, the scenario's directory)
    pl, raw_pl = v["plant"], raw.get("plant") if isinstance(raw.get("plant"), dict) else {}
    kind = pl["kind"]
    fmu = None
    named = {REPO / "fmus" / p.name: p for p in named_fmus(model)} | {p: p for p in named_fmus(model)}
    if pl["fmu"] is not None:
        p = Path(pl["fmu"]).expanduser()
        cands = [p] if p.is_absolute() else ([base / p] if base else []) + [REPO / p]
        hit = next((c for c in cands if c.is_file()), None)
        if hit is not None:
            fmu = hit.resolve()
        elif (p if p.is_absolute() else REPO / p).resolve() in named:
            # the repository's own FMUs (by relative or absolute path): built on demand
            fmu = named[(p if p.is_absolute() else REPO / p).resolve()]
        elif kind == "fmu":
            chk.bad("plant.fmu", f"FMU {pl['fmu']!r} not found (looked in {', '.join(map(str, cands))})")
    init = pl["initial_state"]
    init = tuple(float(a) for a in init) if isinstance(init, list) else init
    params = pl["params"]
    fields_by_name = {f.name: f for f in model.parameter_fields}
    model_kw = {}
    for k, val in params.items():
        f = fields_by_name.get(k)
        if f is not None and f.kind == "str":
            if not isinstance(val, str):
                chk.bad(f"plant.params.{k}", f"must be a string, got {val!r}")
            else:
                model_kw[k] = val
        elif not is_finite_number(val):
            chk.bad(f"plant.params.{k}", f"must be a finite number, got {val!r}")
        elif f is not None:
            model_kw[k] = val
        elif kind == "python":
            chk.bad(f"plant.params.{k}", f"unknown model parameter (the Python plant has the parameters of "
                                         f"the plant model {model.name!r})")
    try:
        model.make_params(**model_kw)
    except ValueError as exc:
        chk.bad("plant.params", str(exc))
    raw_params = raw_pl.get("params") if isinstance(raw_pl.get("params"), dict) else {}
    mappable = interface_names(model).mappable
    for k in pl["variables"]:
        if k not in mappable and k not in raw_params:
            chk.bad(f"plant.variables.{k}", "not a plant interface name (an input, an output, a state, a "
                                            "measured signal, or a parameter)")
    plant = PlantSpec(model=pl["model"] if not bad_model else DEFAULT_PLANT, kind=kind, fmu=fmu,
                      fallback=pl["fallback"], substep_s=pl["substep_s"], initial_state=init,
                      allow_invalid_fmu=pl["allow_invalid_fmu"], params=MappingProxyType(dict(params)),
                      variables=MappingProxyType(dict(pl["variables"])))

    # [signal]
    sg = v["signal"]
    sfile = sg["file"]
    spath = _resolve_file(sfile, base, [shared_data_dir()], "signal file", chk, "signal.file") if sfile else None
    refs = {name: sg[reference_name(name)] for name in model.roles.setpoints}
    signal = SignalSpec(file=spath if spath is not None else Path(sfile or ""), market=sg["market"],
                        column=sg["column"], nominal_mw=sg["nominal_mw"], amplitude_mw=sg["amplitude_mw"],
                        start_offset_s=sg["start_offset_s"], references=MappingProxyType(refs),
                        cap_at_angle_deg=sg["cap_at_angle_deg"])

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
    if ctype and known_controller(ctype) is None:
        try:
            cls = settings_class(ctype)
        except (ImportError, ValueError) as exc:
            chk.bad("controller.type", f"{ctype!r} is not available ({exc})")
            cls = None
        if cls is not None:
            found = []
            parse_settings(cls, settings, "controller.", found)
            chk.take(found)
    controller = ControllerSpec(type=ctype, settings=MappingProxyType(settings))

    figure = _parse_figure(v["figure"], chk, base) if "figure" in raw else None
    model_overrides = _parse_model(model, v["model"], chk)
    sensors = _parse_sensors(v["sensors"], raw.get("sensors"))
    disturbances = _parse_disturbances(v["disturbances"], raw.get("disturbances"), chk, base)
    supervisor = SupervisorSettings.from_dict(v["supervisor"])

    if chk.problems:
        raise ScenarioError(str(source) if source else "scenario", chk.problems)
    return Scenario(name=name, description=v["description"], plant=plant, signal=signal, run=run,
                    constraints=constraints, controller=controller, source=source, figure=figure,
                    model=model_overrides, sensors=sensors, disturbances=disturbances,
                    supervisor=supervisor)


def _parse_model(model, md: dict, chk: _Checker) -> Mapping[str, Any]:
    """``[model]`` (already checked against the schema): the given fields, checked together."""
    kw = {k: val for k, val in md.items() if val is not None}
    try:
        model.make_params(**kw)
    except ValueError as exc:
        chk.bad("model", str(exc))
    return MappingProxyType(kw)


def _parse_sensors(sn: dict, raw_sn) -> SensorsSpec:
    """``[sensors]`` (already checked against the schema): a noise model for the signals given."""
    from districtfr.cosim.loop.sensors import SignalNoise

    given = raw_sn if isinstance(raw_sn, dict) else {}
    noise = {name: SignalNoise(**sn[name]) for name in given
             if name != "seed" and isinstance(sn.get(name), dict) and isinstance(given[name], dict)}
    return SensorsSpec(seed=int(sn["seed"]), noise=MappingProxyType(noise))


def _parse_disturbances(ds: dict, raw_ds, chk: _Checker, base: Path | None) -> DisturbancesSpec:
    """``[disturbances]`` (already checked against the schema): one change per event, the profile
    files read."""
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


def _parse_figure(fg: dict, chk: _Checker, base: Path | None) -> FigureSpec | None:
    """``[figure]`` (already checked against the schema): the files resolved, the labels distinct."""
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


# --------------------------------------------------------------------------------------------------
# files: overrides, base includes, lookup
# --------------------------------------------------------------------------------------------------


def _parse_value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string (``--set controller.type=nmpc``)


def apply_overrides(raw: dict, overrides) -> tuple[dict, list[str]]:
    """Apply ``"a.b.c=value"`` overrides to a copy of ``raw``; returns (new dict, problems)."""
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


def merge_tables(base: Mapping, over: Mapping) -> dict:
    """``over`` on top of ``base``: tables merge key by key, any other value (arrays of tables
    included) replaces the base's."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_tables(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_toml(path: Path) -> dict:
    """A TOML file's table; :class:`ScenarioError` naming the file for any reason it cannot be read."""
    if not path.is_file():
        shipped = sorted(q.name for q in scenarios_dir().glob("*.toml")) if scenarios_dir().is_dir() else []
        hint = f" (the scenarios that come with the package, in {scenarios_dir()}: {', '.join(shipped)})" \
            if shipped else ""
        raise ScenarioError(str(path), ["scenario file not found" + hint])
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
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


def read_with_bases(path: Path, _chain: tuple[Path, ...] = ()) -> dict:
    """The scenario table of ``path`` with its ``base`` files merged underneath (this file's keys
    win; ``base`` relative to this file, else a shipped scenario by name). A cycle or a chain deeper
    than :data:`MAX_BASE_DEPTH` is a :class:`ScenarioError`."""
    path = path.resolve()
    if path in _chain:
        raise ScenarioError(str(_chain[0]), ["base: the scenarios include each other ("
                                             + " → ".join(p.name for p in (*_chain, path)) + ")"])
    if len(_chain) >= MAX_BASE_DEPTH:
        raise ScenarioError(str(_chain[0]), [f"base: more than {MAX_BASE_DEPTH} files deep"])
    raw = _read_toml(path)
    ref = raw.pop("base", None)
    if ref is None:
        return raw
    return merge_tables(read_with_bases(_base_path(ref, path), (*_chain, path)), raw)


def _base_path(ref, source: Path | None) -> Path:
    """The file a ``base`` names: relative to the scenario ``source``, else a shipped scenario."""
    where = str(source) if source is not None else "scenario"
    if not isinstance(ref, str) or not ref:
        raise ScenarioError(where, [f"base: must be a scenario file name, got {ref!r}"])
    cand = Path(ref).expanduser()
    if not cand.is_absolute() and source is not None:
        cand = Path(source).parent / cand
    if not cand.is_file():
        cand = find_scenario(ref)
    if not cand.is_file():
        raise ScenarioError(where, [f"base: scenario {ref!r} not found (looked beside the scenario and "
                                    f"among the shipped scenarios in {scenarios_dir()})"])
    return cand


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


def studies_dir() -> Path:
    """The study files that come with the package: ``studies/`` of a source checkout, else the
    installed copy (``<prefix>/share/districtfr/studies``, beside its scenarios)."""
    here = REPO / "studies"
    if here.is_dir():
        return here
    return scenarios_dir().parent / "studies"


def find_study(path) -> Path:
    """``path`` if it is a file, else a bare name of a study that comes with the package
    (``cosim capacity capability.toml``); unchanged if neither exists (the caller reports it)."""
    return _find_shipped(path, studies_dir())


def _find_shipped(path, folder: Path) -> Path:
    p = Path(path).expanduser()
    if p.is_file() or p.is_absolute() or len(p.parts) != 1:
        return p
    for name in (p.name, p.name + ".toml"):
        if (folder / name).is_file():
            return folder / name
    return p


def find_scenario(path) -> Path:
    """``path`` if it is a file, else a bare name of a scenario that comes with the package
    (``cosim run fig8_u1limit.toml`` finds ``scenarios/fig8_u1limit.toml``; the suffix may be left
    out). Unchanged if neither exists (the caller reports it)."""
    return _find_shipped(path, scenarios_dir())


def load_scenario(path, overrides=()) -> Scenario:
    """Read a TOML scenario file (a path, or the name of a shipped scenario: ``"fig6.toml"``,
    ``"fig6"``), merge its ``base`` files, apply ``overrides`` ("section.key=value"), validate.

    Raises :class:`ScenarioError` (all problems at once), also for a missing file or bad TOML.
    """
    path = find_scenario(path)
    raw = read_with_bases(Path(path))
    raw, problems = apply_overrides(raw, overrides)
    try:
        sc = parse_scenario(raw, source=Path(path).resolve())
    except ScenarioError as exc:
        raise ScenarioError(str(path), problems + exc.problems) from None
    if problems:
        raise ScenarioError(str(path), problems)
    return sc


def default_scenario_path() -> Path:
    """scenarios/fig6.toml (the paper's main case) if it exists, else scenarios/open_loop.toml."""
    fig6 = scenarios_dir() / "fig6.toml"
    return fig6 if fig6.is_file() else scenarios_dir() / "open_loop.toml"


# --------------------------------------------------------------------------------------------------
# the resolved scenario: every default filled in
# --------------------------------------------------------------------------------------------------


def resolve(scenario: Scenario) -> dict:
    """The scenario with every default filled in, as a JSON-able dict (what metadata.json stores)."""
    pm = scenario.plant_model
    fmu = scenario.plant.fmu or default_fmu(pm)
    mk = scenario.market
    setpoints = scenario.setpoints()
    return {
        "name": scenario.name,
        "description": scenario.description,
        "source": str(scenario.source) if scenario.source else None,
        "plant": {"model": scenario.plant.model, "kind": scenario.plant.kind,
                  "fmu": str(fmu) if fmu is not None else None,
                  "fallback": scenario.plant.fallback, "substep_s": scenario.plant.substep_s,
                  "allow_invalid_fmu": scenario.plant.allow_invalid_fmu,
                  "initial_state": (scenario.plant.initial_state if isinstance(scenario.plant.initial_state, str)
                                    else list(scenario.plant.initial_state)),
                  "params": dict(scenario.plant.params), "variables": dict(scenario.plant.variables)},
        "signal": {"market": scenario.signal.market, "file": str(scenario.signal.file),
                   "column": scenario.signal.column or mk.signal_column,
                   "nominal_mw": scenario.signal.nominal_mw, "amplitude_mw": scenario.signal.amplitude_mw,
                   "start_offset_s": scenario.signal.start_offset_s,
                   "cap_at_angle_deg": scenario.signal.cap_at_angle_deg,
                   **{reference_name(name): value for name, value in setpoints.items()}},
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
        "supervisor": (scenario.supervisor or SupervisorSettings()).as_dict(),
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
