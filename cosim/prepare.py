"""From a :class:`~districtfr.cosim.scenario.Scenario` to the objects of a run: the plant (an FMU, or
the model's Python plant), the controller and its estimator stage, the market's reference, the master
settings, the sensors, the plant's events and the supervisor (:func:`prepare`).

Every problem found — a signal file unusable or too short for the run, controller settings the
factory rejects, an FMU that does not fit the plant's interface, a controller that needs a state the
plant does not expose — is collected into one :class:`~districtfr.cosim.scenario.ScenarioError`
before anything runs.
"""
from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from districtfr.controllers.registry import make_controller, make_estimator
from districtfr.core.contract import ControllerContext, SamplingTimeMismatch
from districtfr.cosim.loop.master import MasterSettings, check_sampling_time, run
from districtfr.cosim.loop.sensors import PlantEvents, SensorModel
from districtfr.cosim.loop.supervisor import Supervisor, SupervisorSettings
from districtfr.cosim.market.base import RegulationReference
from districtfr.cosim.market.signal import SignalError, require_duration
from districtfr.cosim.plants.fmu import FMUInterfaceError, FMUPlant
from districtfr.cosim.scenario import Scenario, ScenarioError, default_fmu, named_fmus, resolve
from districtfr.fmus import build as fmu_build

__all__ = ["Prepared", "prepare", "sensor_noise_at_nominal"]


@dataclass
class Prepared:
    """Everything ``districtfr.cosim.loop.master.run`` needs, built from a scenario, and the scenario
    resolved once (``resolved``: :func:`~districtfr.cosim.scenario.resolve`'s dict, what the run's
    metadata stores and scoring and figures use)."""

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
    estimator: Any = None    # the loop's estimator stage, or None (the controller reads the state)

    def run(self, recorder=None, **kw):
        """:func:`districtfr.cosim.loop.master.run` with every stage this scenario asked for (sensors,
        plant events, supervisor, estimator); ``kw`` the rest of ``run``'s keywords (``progress``,
        ``start``, ``stop``). The caller closes :attr:`plant`."""
        return run(self.plant, self.controller, self.reference, self.settings, recorder,
                   sensors=self.sensors, events=self.events, supervisor=self.supervisor,
                   estimator=self.estimator, **kw)


def _build_plant(sc: Scenario, kind: str, problems: list[str], notes: list[str]):
    model = sc.plant_model
    params = sc.plant_params()
    info: dict[str, Any] = {"kind": kind}
    if kind == "fmu":
        path = sc.plant.fmu or default_fmu(model)
        own = named_fmus(model)
        if path is None:
            problems.append(f"plant.fmu: the plant model {model.name!r} has no FMU of its own: name one")
            return None, info
        if path in own:
            measured_only, version = own[path]
            reason = "no C compiler to build it"
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    built = fmu_build.ensure_fmu(model.fmu_spec(measured_only=measured_only), path,
                                                 fmi_version=version)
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
            try:
                # parameters that change during the run need their value references now
                moving = {e.param for e in sc.disturbances.events} | {p.param for p in sc.disturbances.profiles}
                overrides = {n: getattr(params, n) for n in moving}
                overrides.update(sc.plant.params)
                plant = FMUPlant(model, path, params_overrides=overrides,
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
    plant = model.python_plant(params, substep_s=sc.plant.substep_s)
    # (a plant integrated exactly has no sub-step to record)
    info["substep_s"] = getattr(plant, "substep_s", None)
    return plant, info


def sensor_noise_at_nominal(sc: Scenario, params) -> dict[str, float]:
    """σ of each reading the scenario's ``[sensors]`` make noisy, at the nominal reading of the
    controller's model ``params`` (what an estimator takes as its noise model)."""
    if not sc.sensors.noise:
        return {}
    model = sc.plant_model
    nominal = model.read(model.nominal(params)[0], params)
    return {name: sn.sigma_at(nominal[name]) for name, sn in sc.sensors.noise.items() if name in nominal}


def _offer_check(model, sc: Scenario, reference: RegulationReference, settings: MasterSettings):
    """The offer against what the district can deliver (``model.deliverable_power_mw`` of the
    controller's model, rotor angles within ``signal.cap_at_angle_deg``): the controller's power
    reference is capped there, so a request beyond it is not chased into a pole slip. Returns the
    reference (capped where the plant has such a limit) and a note naming how often the request
    passes the limit, or None."""
    fn = getattr(model, "deliverable_power_mw", None)
    if fn is None:
        return reference, None
    import dataclasses
    import math

    lo, hi = fn(sc.model_params(), math.radians(sc.signal.cap_at_angle_deg))
    capped = dataclasses.replace(reference, power_limits_mw=(lo, hi))
    t = settings.t0_s + settings.ts_s * np.arange(settings.n_steps, dtype=float)
    req = reference.requested_mw(t)
    over = (req > hi) | (req < lo)
    if not over.any():
        return capped, None
    k = int(np.argmax(over))
    return capped, (f"offer beyond what the district delivers: the power request reaches "
                    f"{req.min():.2f}–{req.max():.2f} MW, the plant holds {lo:.2f}–{hi:.2f} MW in steady state "
                    f"with rotor angles within {sc.signal.cap_at_angle_deg:g}°; the controller's reference is "
                    f"capped there on {int(over.sum())} of {len(t)} steps (first at t = {t[k]:g} s); the score "
                    f"still judges the full request")


def prepare(sc: Scenario, *, plant_kind: str | None = None) -> Prepared:
    """Load the signal, build plant, controller and estimator, the reference and the master settings.

    Every problem found is collected into one :class:`~districtfr.cosim.scenario.ScenarioError`
    (module docstring). The caller closes ``prepared.plant``.
    """
    problems: list[str] = []
    notes: list[str] = []
    model, mk = sc.plant_model, sc.market
    if plant_kind is not None and plant_kind not in ("fmu", "python"):
        problems.append(f"plant kind {plant_kind!r}: must be 'fmu' or 'python'")
        plant_kind = None
    signal = None
    try:
        signal = mk.load_signal(sc.signal.file, column=sc.signal.column)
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
        h_max = model.max_substep_s(params)
        if sc.plant.substep_s > h_max:
            problems.append(f"plant.substep_s: {sc.plant.substep_s:g} s exceeds the model's stable RK4 "
                            f"step {h_max:.3g} s (the plant's integrator would diverge)")
    c = sc.constraints.for_inputs(model.inputs)
    controller = estimator = None
    if params is not None:
        ctx = ControllerContext(params=params, ts_s=sc.run.ts_s, constraints=c,
                                base_mw=getattr(params, "base_mw", None),
                                sensor_noise=sensor_noise_at_nominal(sc, params))
        settings = sc.controller_settings()
        try:
            controller = make_controller(sc.controller.type, settings, ctx)
            check_sampling_time(controller, sc.run.ts_s)
            estimator = make_estimator(sc.controller.type, settings, ctx)
        except SamplingTimeMismatch as exc:
            problems.append(f"controller: {exc} (run.ts_s)")
        except (ValueError, TypeError, KeyError) as exc:
            problems.append(f"controller: {exc}")
        except ImportError as exc:
            problems.append(f"controller.type: {sc.controller.type!r} is not available ({exc})")
    # built even when other problems were found, so that its own problems join the same list
    plant, info = _build_plant(sc, plant_kind or sc.plant.kind, problems, notes)
    reads_state = (getattr(estimator, "reads_state", True) if estimator is not None
                   else getattr(controller, "reads_state", True))
    if plant is not None and controller is not None and plant.x is None and reads_state:
        # checked here, not at the first step: the run would otherwise fail after warm-up
        est = getattr(estimator, "name", None)
        what = (f'controller.estimator = "{est}" reads the plant\'s internal state' if est else
                f"controller {sc.controller.type!r} reads the plant's internal state")
        problems.append(f"{what}, and the plant {info.get('fmu', info.get('kind'))} exposes no state "
                        f"(only its inputs and measured outputs): use controller.estimator = \"ekf\", "
                        f"or a plant that exposes its {len(model.states)} states")
    if problems:
        if plant is not None:
            plant.close()
        raise ScenarioError(str(sc.source) if sc.source else sc.name, problems)
    x0 = None if sc.plant.initial_state == "nominal" else tuple(sc.plant.initial_state)
    settings = MasterSettings(n_steps=n_steps, ts_s=sc.run.ts_s, t0_s=sc.run.t_start_s,
                              deadline_s=sc.run.deadline_s, x0=x0, u_min=c.u_min, u_max=c.u_max,
                              clip_inputs=sc.run.clip_inputs)
    reference = RegulationReference(signal, model.roles.power, nominal_mw=sc.signal.nominal_mw,
                                    amplitude_mw=sc.signal.amplitude_mw, setpoints=sc.setpoints(),
                                    start_offset_s=sc.signal.start_offset_s)
    reference, offer_note = _offer_check(model, sc, reference, settings)
    if offer_note:
        notes.append(offer_note)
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
    supervisor = (Supervisor.for_plant(model, params, ts_s=sc.run.ts_s, band_kpa=c.pressure_band_kpa,
                                       u_min=c.u_min, u_max=c.u_max, settings=sv)
                  if sv.enabled else None)
    return Prepared(plant=plant, controller=controller, reference=reference, settings=settings,
                    plant_info=info, warnings=notes, resolved=resolve(sc), sensors=sensors,
                    events=events, supervisor=supervisor, estimator=estimator)

