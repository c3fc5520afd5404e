"""Scenario files (TOML) → frozen dataclasses, and from them a ready-to-run plant, controller and reference.

Schema (every key optional unless marked; units in the names)::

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

    [sensors]                          # imperfect readings (models.twosite.sensors names)
    seed = 0                           # the same seed gives the same run bit for bit
    [sensors.p1_kpa]                   # per signal, all optional (the signal's unit):
    std = 1.0                          #   noise σ; rel_std = 0.005 (σ relative to the reading);
                                       #   bias = 0.1; quantum = 0.1 (quantization step)

    [disturbances]                     # changes of the true plant's parameters during the run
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
                                       #   shared data directory (cosim.signals.shared_data_dir())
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
    type = "feedforward"               # a name in controllers.registry.REGISTRY
    # … every other key is the controller's setting, validated by its factory

    [supervisor]                       # the safety supervisor (cosim.supervisor), on by default
    enabled = true
    pressure_margin_kpa = 15.0         # trip when the pressure leaves the band by more than this
    max_speed_dev_hz = 0.05            # trip on a generator speed deviation above this
    # … every field of cosim.supervisor.SupervisorSettings

    [figure]                           # optional: the paper's overlay figure of several runs
    title = "Fig. 6"
    [[figure.runs]]                    # one entry per run, in colour order (blue, green, orange, …)
    label = "without pressure constraint"
    set = ["constraints.pressure_band_kpa=false"]   # this scenario with overrides
    [[figure.runs]]
    label = "with pressure constraint" # no scenario and no set: the scenario itself
    # scenario = "fig5.toml"           # or another scenario file (relative to this one)

Unknown keys and wrong types anywhere are collected and raised as one :class:`ScenarioError` that
lists every problem with its dotted path. Command-line overrides ``section.key=value`` (value in
TOML syntax; a bare word is a string) are applied before validation.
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

from controllers.registry import REGISTRY, make_controller
from cosim.fmu_plant import _MAPPABLE, FMUInterfaceError, FMUPlant
from cosim.master import MasterSettings, check_sampling_time
from cosim.signals import (
    SHARED_DATA_ENV,
    RegDReference,
    SignalError,
    clip_text,
    load_regd,
    require_duration,
    shared_data_dir,
)
from cosim.supervisor import Supervisor, SupervisorSettings
from fmus.build import DEFAULT_FMU3_PATH, DEFAULT_FMU_PATH
from models.contract import (
    AMPLITUDE_MW,
    NOMINAL_MW,
    PRESSURE_BAND_KPA,
    TS_S,
    Constraints,
    ControllerContext,
    SamplingTimeMismatch,
)
from models.twosite.equations import NX
from models.twosite.equilibrium import equilibrium_heat_flow_mjps, max_stable_rk4_step_s
from models.twosite.params import TwoSiteParams
from models.twosite.plant import DEFAULT_SUBSTEP_S, PythonPlant

__all__ = ["ScenarioError", "Scenario", "FigureSpec", "FigureRun", "PlantSpec", "SignalSpec", "RunSpec",
           "ControllerSpec",
           "load_scenario", "parse_scenario", "apply_overrides", "resolve", "prepare", "Prepared",
           "REPO", "DEFAULT_FMU", "default_scenario_path", "scenarios_dir", "find_scenario"]

REPO = Path(__file__).resolve().parents[1]
#: the package's own plant FMUs (FMI 2.0, 3.0), built on demand (in fmus/ of a checkout, else in the
#: user cache)
DEFAULT_FMU = DEFAULT_FMU_PATH
DEFAULT_FMU3 = DEFAULT_FMU3_PATH  # the same plant as an FMI 3.0 FMU
#: how scenario files name them (``plant.fmu = "fmus/TwoSiteDHC.fmu"``), wherever they are built
_NAMED_FMUS = {REPO / "fmus" / DEFAULT_FMU.name: DEFAULT_FMU, REPO / "fmus" / DEFAULT_FMU3.name: DEFAULT_FMU3,
               DEFAULT_FMU: DEFAULT_FMU, DEFAULT_FMU3: DEFAULT_FMU3}
_NOTHING = object()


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
    """``[sensors]``: ``seed`` and per-signal noise (name -> cosim.sensors.SignalNoise)."""

    seed: int = 0
    noise: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class DisturbancesSpec:
    """``[disturbances]``: ``events`` (cosim.sensors.ParamEvent) and ``profiles``
    (cosim.sensors.ParamProfile)."""

    events: tuple = ()
    profiles: tuple = ()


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
    supervisor: Any = None     # cosim.supervisor.SupervisorSettings (None: the defaults)

    def plant_params(self):
        """The true plant's ``TwoSiteParams`` (defaults with the ``[plant.params]`` fields that are
        model parameters; FMU-only parameters do not enter the model)."""
        names = {f.name for f in fields(TwoSiteParams)}
        return TwoSiteParams(**{k: v for k, v in self.plant.params.items() if k in names})

    def model_params(self):
        """The controller's prediction model: the nominal ``TwoSiteParams`` (with the plant's
        friction law, a modelling choice) overridden by ``[model]``."""
        from models.twosite.params import TwoSiteParams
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
    def __init__(self) -> None:
        self.problems: list[str] = []

    def bad(self, path: str, msg: str) -> None:
        # bad values are echoed, never whole (a 100-MB string must not become the message)
        self.problems.append(f"{clip_text(path, 200)}: {clip_text(msg, 400)}")

    def table(self, raw: dict, path: str, key: str) -> dict:
        v = raw.get(key, {})
        if not isinstance(v, dict):
            self.bad(f"{path}{key}", f"must be a table, got {type(v).__name__} {v!r}")
            return {}
        return v

    def unknown(self, tbl: dict, path: str, known) -> None:
        for k in tbl:
            if k not in known:
                self.bad(f"{path}{k}", f"unknown key (known: {', '.join(sorted(known))})")

    def num(self, tbl, path, key, default, *, positive=False, allow_none=False):
        v = tbl.get(key, _NOTHING)
        if v is _NOTHING:
            return default
        if allow_none and v is None:
            return None
        if not _is_num(v):
            self.bad(f"{path}{key}", f"must be a finite number, got {v!r}")
            return default
        if positive and v <= 0:
            self.bad(f"{path}{key}", f"must be > 0, got {v!r}")
            return default
        return float(v)

    def string(self, tbl, path, key, default, choices=None):
        v = tbl.get(key, _NOTHING)
        if v is _NOTHING:
            return default
        if not isinstance(v, str):
            self.bad(f"{path}{key}", f"must be a string, got {v!r}")
            return default
        if choices is not None and v not in choices:
            self.bad(f"{path}{key}", f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
            return default
        return v

    def boolean(self, tbl, path, key, default):
        v = tbl.get(key, _NOTHING)
        if v is _NOTHING:
            return default
        if not isinstance(v, bool):
            self.bad(f"{path}{key}", f"must be true or false, got {v!r}")
            return default
        return v

    def pair(self, tbl, path, key, default):
        v = tbl.get(key, _NOTHING)
        if v is _NOTHING:
            return default
        if not (isinstance(v, list) and len(v) == 2 and all(_is_num(a) for a in v)):
            self.bad(f"{path}{key}", f"must be a list of 2 finite numbers, got {v!r}")
            return default
        return (float(v[0]), float(v[1]))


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


def parse_scenario(raw: dict, *, source: Path | None = None) -> Scenario:
    """Validate a scenario table (as read from TOML) into a :class:`Scenario`.

    Raises :class:`ScenarioError` listing every unknown key, wrong type, bad value and missing file.
    """
    chk = _Checker()
    base = source.parent if source is not None else None
    chk.unknown(raw, "", {"name", "description", "plant", "signal", "run", "constraints", "controller",
                         "figure", "model", "sensors", "disturbances", "supervisor"})
    name = chk.string(raw, "", "name", source.stem if source is not None else "scenario")
    description = chk.string(raw, "", "description", "")

    # [plant]
    pl = chk.table(raw, "", "plant")
    chk.unknown(pl, "plant.", {"kind", "fmu", "fallback", "substep_s", "initial_state", "params",
                               "variables", "allow_invalid_fmu"})
    kind = chk.string(pl, "plant.", "kind", "fmu", ("fmu", "python"))
    fmu = None
    if "fmu" in pl:
        v = chk.string(pl, "plant.", "fmu", None)
        if v is not None:
            p = Path(v).expanduser()
            cands = [p] if p.is_absolute() else ([base / p] if base else []) + [REPO / p]
            found = next((c for c in cands if c.is_file()), None)
            if found is not None:
                fmu = found.resolve()
            elif not p.is_absolute() and (REPO / p).resolve() in _NAMED_FMUS:
                fmu = _NAMED_FMUS[(REPO / p).resolve()]  # the repository's own FMUs: built on demand
            elif kind == "fmu":
                chk.bad("plant.fmu", f"FMU {v!r} not found (looked in {', '.join(map(str, cands))})")
    fallback = chk.boolean(pl, "plant.", "fallback", True)
    allow_invalid = chk.boolean(pl, "plant.", "allow_invalid_fmu", False)
    substep = chk.num(pl, "plant.", "substep_s", None, positive=True)
    init = pl.get("initial_state", "nominal")
    if init != "nominal" and not (isinstance(init, list) and len(init) == NX and all(_is_num(a) for a in init)):
        chk.bad("plant.initial_state", f"must be \"nominal\" or a list of {NX} finite numbers, got {init!r}")
        init = "nominal"
    init = tuple(float(a) for a in init) if isinstance(init, list) else init
    params = chk.table(pl, "plant.", "params")
    model_fields = {f.name for f in fields(TwoSiteParams)}
    model_kw = {}
    for k, v in params.items():
        if k == "friction_law":
            if not isinstance(v, str):
                chk.bad("plant.params.friction_law", f"must be a string, got {v!r}")
            else:
                model_kw[k] = v
        elif not _is_num(v):
            chk.bad(f"plant.params.{k}", f"must be a finite number, got {v!r}")
        elif k in model_fields:
            model_kw[k] = v
        elif kind == "python":
            chk.bad(f"plant.params.{k}", "unknown model parameter (the Python plant has the fields of "
                                         "models.twosite.params.TwoSiteParams)")
    try:
        TwoSiteParams(**model_kw)
    except ValueError as exc:
        chk.bad("plant.params", str(exc))
    variables = chk.table(pl, "plant.", "variables")
    for k, v in variables.items():
        if not isinstance(v, str) or not v:
            chk.bad(f"plant.variables.{k}", f"must be an FMU variable name (string), got {v!r}")
        elif k not in _MAPPABLE and k not in params:
            chk.bad(f"plant.variables.{k}", "not a plant interface name (u1, u2, y1_mw, y2_mjps, "
                                            "pressure_kpa, a state name, or a parameter)")
    plant = PlantSpec(kind=kind, fmu=fmu, fallback=fallback, substep_s=substep, initial_state=init,
                      allow_invalid_fmu=allow_invalid,
                      params=MappingProxyType(dict(params)), variables=MappingProxyType(dict(variables)))

    # [signal]
    sg = chk.table(raw, "", "signal")
    chk.unknown(sg, "signal.", {"file", "column", "nominal_mw", "amplitude_mw", "start_offset_s",
                                "y2_ref_mjps"})
    sfile = chk.string(sg, "signal.", "file", "regd_paper_40min_2s.csv")
    spath = _resolve_file(sfile, base, [shared_data_dir()], "signal file", chk, "signal.file") if sfile else None
    signal = SignalSpec(
        file=spath if spath is not None else Path(sfile or ""),
        column=chk.string(sg, "signal.", "column", "regd"),
        nominal_mw=chk.num(sg, "signal.", "nominal_mw", NOMINAL_MW),
        amplitude_mw=chk.num(sg, "signal.", "amplitude_mw", AMPLITUDE_MW),
        start_offset_s=chk.num(sg, "signal.", "start_offset_s", 0.0),
        y2_ref_mjps=chk.num(sg, "signal.", "y2_ref_mjps", None),
    )
    if signal.start_offset_s < 0:
        chk.bad("signal.start_offset_s", f"must be >= 0, got {signal.start_offset_s!r}")

    # [run]
    rn = chk.table(raw, "", "run")
    chk.unknown(rn, "run.", {"ts_s", "t_start_s", "duration_s", "deadline_s", "output_dir", "clip_inputs"})
    n_before = len(chk.problems)
    ts = chk.num(rn, "run.", "ts_s", TS_S, positive=True)
    ts_ok = len(chk.problems) == n_before  # no whole-steps check against a rejected ts_s
    n_before = len(chk.problems)
    t_start = chk.num(rn, "run.", "t_start_s", -180.0)
    times_ok = ts_ok and len(chk.problems) == n_before  # no step-count check against rejected times
    duration = chk.num(rn, "run.", "duration_s", None)
    if duration is not None and times_ok:
        span = (duration - t_start) / ts
        if span < 1.0 - 1e-9:
            chk.bad("run.duration_s", f"the run ends at t = duration_s = {duration:g} s, counted from t = 0; "
                                      f"it must be at least one step after run.t_start_s = {t_start:g} s")
        elif abs(span - round(span)) > 1e-9 * max(1.0, span):
            chk.bad("run.duration_s", f"{duration:g} s − t_start_s ({t_start:g} s) is not a whole number of "
                                      f"steps of ts_s = {ts:g} s")
    run = RunSpec(ts_s=ts, t_start_s=t_start, duration_s=duration,
                  deadline_s=chk.num(rn, "run.", "deadline_s", None, positive=True),
                  output_dir=Path(chk.string(rn, "run.", "output_dir", "runs")).expanduser(),
                  clip_inputs=chk.boolean(rn, "run.", "clip_inputs", True))

    # [constraints]
    cn = chk.table(raw, "", "constraints")
    chk.unknown(cn, "constraints.", {"pressure_band_kpa", "u_min", "u_max"})
    band: Any = PRESSURE_BAND_KPA
    if "pressure_band_kpa" in cn:
        v = cn["pressure_band_kpa"]
        if v is False:
            band = None
        else:
            band = chk.pair(cn, "constraints.", "pressure_band_kpa", PRESSURE_BAND_KPA)
            if v is not True and band[0] >= band[1] and isinstance(v, list):
                chk.bad("constraints.pressure_band_kpa", f"low must be < high, got {v!r}")
            if v is True:
                chk.bad("constraints.pressure_band_kpa", "must be [low, high] or false, got true")
    u_min = chk.pair(cn, "constraints.", "u_min", (0.0, 0.0))
    u_max = chk.pair(cn, "constraints.", "u_max", (1.0, 1.0))
    if any(a > b for a, b in zip(u_min, u_max)):
        chk.bad("constraints", f"u_min {list(u_min)} exceeds u_max {list(u_max)}")
    constraints = Constraints(pressure_band_kpa=band, u_min=u_min, u_max=u_max)

    # [controller]
    known = ", ".join(sorted(REGISTRY))
    ct = raw.get("controller", _NOTHING)
    ctype: Any = ""
    if ct is _NOTHING:
        chk.bad("controller", f"missing section (needs at least type = one of {known})")
        ct = {}
    elif not isinstance(ct, dict):
        chk.bad("controller", f"must be a table, got {ct!r}")
        ct = {}
    else:
        ctype = ct.get("type", _NOTHING)
        if ctype is _NOTHING:
            chk.bad("controller.type", f"missing (one of {known})")
            ctype = ""
        elif not isinstance(ctype, str) or ctype not in REGISTRY:
            chk.bad("controller.type", f"unknown controller {ctype!r} (one of {known})")
    controller = ControllerSpec(type=ctype if isinstance(ctype, str) else "",
                                settings=MappingProxyType({k: v for k, v in ct.items() if k != "type"}))

    figure = _parse_figure(raw, chk, base)
    model = _parse_model(raw, chk, model_fields)
    sensors = _parse_sensors(raw, chk)
    disturbances = _parse_disturbances(raw, chk, base, model_fields)
    supervisor = _parse_supervisor(raw, chk)

    if chk.problems:
        raise ScenarioError(str(source) if source else "scenario", chk.problems)
    return Scenario(name=name, description=description, plant=plant, signal=signal, run=run,
                    constraints=constraints, controller=controller, source=source, figure=figure,
                    model=model, sensors=sensors, disturbances=disturbances,
                    supervisor=supervisor)


def _parse_model(raw: dict, chk: _Checker, model_fields) -> Mapping[str, Any]:
    from models.twosite.params import TwoSiteParams

    md = chk.table(raw, "", "model")
    kw = {}
    for k, v in md.items():
        if k not in model_fields:
            chk.bad(f"model.{k}", "unknown model parameter (the fields of "
                                  "models.twosite.params.TwoSiteParams)")
        elif k == "friction_law":
            if isinstance(v, str):
                kw[k] = v
            else:
                chk.bad("model.friction_law", f"must be a string, got {v!r}")
        elif not _is_num(v):
            chk.bad(f"model.{k}", f"must be a finite number, got {v!r}")
        else:
            kw[k] = float(v)
    try:
        TwoSiteParams(**kw)
    except ValueError as exc:
        chk.bad("model", str(exc))
    return MappingProxyType(kw)


def _parse_sensors(raw: dict, chk: _Checker) -> SensorsSpec:
    from cosim.sensors import SignalNoise
    from models.twosite.sensors import UNITS

    sn = chk.table(raw, "", "sensors")
    seed = sn.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        chk.bad("sensors.seed", f"must be a non-negative integer, got {seed!r}")
        seed = 0
    noise = {}
    for name, tbl in sn.items():
        if name == "seed":
            continue
        path = f"sensors.{name}"
        if name not in UNITS:
            chk.bad(path, f"unknown signal (known: {', '.join(UNITS)})")
            continue
        if not isinstance(tbl, dict):
            chk.bad(path, f"must be a table (std, rel_std, bias, quantum), got {tbl!r}")
            continue
        chk.unknown(tbl, path + ".", {"std", "rel_std", "bias", "quantum"})
        vals = {}
        for k in ("std", "rel_std", "bias", "quantum"):
            v = chk.num(tbl, path + ".", k, 0.0)
            if k != "bias" and v < 0:
                chk.bad(f"{path}.{k}", f"must be >= 0, got {v!r}")
                v = 0.0
            vals[k] = v
        noise[name] = SignalNoise(**vals)
    return SensorsSpec(seed=int(seed), noise=MappingProxyType(noise))


def _parse_disturbances(raw: dict, chk: _Checker, base: Path | None, model_fields) -> DisturbancesSpec:
    from cosim.sensors import ParamEvent, ParamProfile

    ds = chk.table(raw, "", "disturbances")
    chk.unknown(ds, "disturbances.", {"events", "profiles"})
    events, profiles = [], []
    for key in ("events", "profiles"):
        entries = ds.get(key, [])
        if not (isinstance(entries, list) and all(isinstance(e, dict) for e in entries)):
            chk.bad(f"disturbances.{key}", f"must be an array of tables ([[disturbances.{key}]])")
            continue
        for i, e in enumerate(entries):
            path = f"disturbances.{key}[{i}]."
            param = chk.string(e, path, "param", None)
            if param is None:
                chk.bad(path + "param", "missing (a TwoSiteParams field, e.g. Q_L2)")
            elif param not in model_fields or param == "friction_law":
                chk.bad(path + "param", f"unknown model parameter {param!r}")
                param = None
            if key == "events":
                chk.unknown(e, path, {"param", "t_s", "value", "delta", "scale", "ramp_s"})
                t = chk.num(e, path, "t_s", None)
                if t is None:
                    chk.bad(path + "t_s", "missing (run time of the change [s])")
                given = [k for k in ("value", "delta", "scale") if k in e]
                if len(given) != 1:
                    chk.bad(path.rstrip("."), f"needs exactly one of value, delta, scale (got {given or 'none'})")
                vals = {k: chk.num(e, path, k, None) for k in given}
                ramp = chk.num(e, path, "ramp_s", 0.0)
                if ramp < 0:
                    chk.bad(path + "ramp_s", f"must be >= 0, got {ramp!r}")
                if param is not None and t is not None and len(given) == 1:
                    events.append(ParamEvent(param=param, t_s=t, ramp_s=max(ramp, 0.0), **vals))
            else:
                chk.unknown(e, path, {"param", "file", "column", "time_column"})
                f = chk.string(e, path, "file", None)
                col = chk.string(e, path, "column", None)
                tcol = chk.string(e, path, "time_column", "t_s")
                if f is None or col is None:
                    chk.bad(path.rstrip("."), "needs file and column")
                    continue
                fp = _resolve_file(f, base, [], "profile file", chk, path + "file")
                if fp is not None and param is not None:
                    try:
                        profiles.append(ParamProfile.from_csv(param, fp, col, tcol))
                    except (OSError, ValueError) as exc:
                        chk.bad(path + "file", str(exc))
    return DisturbancesSpec(events=tuple(events), profiles=tuple(profiles))


def _parse_supervisor(raw: dict, chk: _Checker):
    sv = chk.table(raw, "", "supervisor")
    known = {f.name for f in fields(SupervisorSettings)}
    chk.unknown(sv, "supervisor.", known)
    try:
        return SupervisorSettings(**{k: v for k, v in sv.items() if k in known})
    except ValueError as exc:
        for part in str(exc).split(": ", 1)[-1].split("; "):
            chk.bad("supervisor." + part.split("=", 1)[0], part)
        return SupervisorSettings()


def _parse_figure(raw: dict, chk: _Checker, base: Path | None) -> FigureSpec | None:
    """``[figure]`` with ``title`` and ``[[figure.runs]]`` entries ``label``, ``scenario``, ``set``."""
    fg = raw.get("figure", _NOTHING)
    if fg is _NOTHING:
        return None
    if not isinstance(fg, dict):
        chk.bad("figure", f"must be a table, got {fg!r}")
        return None
    chk.unknown(fg, "figure.", {"title", "runs"})
    title = chk.string(fg, "figure.", "title", None)
    entries = fg.get("runs", [])
    if not (isinstance(entries, list) and entries and all(isinstance(e, dict) for e in entries)):
        chk.bad("figure.runs", "must be a non-empty array of tables ([[figure.runs]])")
        return None
    runs = []
    for i, e in enumerate(entries):
        path = f"figure.runs[{i}]."
        chk.unknown(e, path, {"label", "scenario", "set"})
        label = chk.string(e, path, "label", None)
        if label is None:
            chk.bad(f"{path}label", "missing (the legend text of this run)")
            label = f"run {i + 1}"
        sc_path = None
        if "scenario" in e:
            if isinstance(e["scenario"], str):
                sc_path = _resolve_file(e["scenario"], base, [scenarios_dir()], "scenario", chk,
                                        f"{path}scenario")
            else:
                chk.bad(f"{path}scenario", f"must be a file name, got {e['scenario']!r}")
        sets = e.get("set", [])
        if not (isinstance(sets, list) and all(isinstance(x, str) and "=" in x for x in sets)):
            chk.bad(f"{path}set", f"must be a list of \"key=value\" strings, got {sets!r}")
            sets = []
        runs.append(FigureRun(label=label, scenario=sc_path, overrides=tuple(sets)))
    labels = [r.label for r in runs]
    if len(set(labels)) != len(labels):
        chk.bad("figure.runs", f"labels must differ, got {labels}")
    if sum(r.is_main for r in runs) > 1:
        chk.bad("figure.runs", "at most one entry may be the scenario itself (no scenario, no set)")
    return FigureSpec(title=title, runs=tuple(runs))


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
        "disturbances": {"events": [vars(e) for e in scenario.disturbances.events],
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
    """Everything ``cosim.master.run`` needs, built from a scenario, and the scenario resolved once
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
    supervisor: Any = None   # cosim.supervisor.Supervisor, or None when disabled


def _build_plant(sc: Scenario, kind: str, problems: list[str], notes: list[str]):
    params = sc.plant_params()
    info: dict[str, Any] = {"kind": kind}
    if kind == "fmu":
        path = sc.plant.fmu or DEFAULT_FMU
        if path in (DEFAULT_FMU, DEFAULT_FMU3):
            try:
                from fmus.build import ensure_fmu
            except ImportError:
                ensure_fmu = None
            reason = "no C compiler to build it"
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    version = {"fmi_version": 3} if path == DEFAULT_FMU3 else {}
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
    from cosim.sensors import PlantEvents, SensorModel
    sensors = SensorModel(dict(sc.sensors.noise), sc.sensors.seed) if sc.sensors.noise else None
    d = sc.disturbances
    events = None
    if d.events or d.profiles:
        truth = sc.plant_params()
        events = PlantEvents({n: getattr(truth, n) for n in {e.param for e in d.events}
                              | {p.param for p in d.profiles}}, d.events, d.profiles)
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
    from controllers.estimation.twosite import DEFAULT_NOISE_STD
    from models.twosite.equilibrium import equilibrium
    from models.twosite.sensors import SIGNAL_NAMES, measured_signals_function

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
