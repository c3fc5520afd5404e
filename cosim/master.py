"""The co-simulation master: the only code that sequences measure → decide → apply → advance → record.

One step k (sampling instant ``t_k = t0 + k·Ts`` from the integer k, never an accumulated sum):

1. **measure**: the plant's full state x(t_k) (13,) and outputs → :class:`~models.contract.Measurement`;
2. **decide**: ``controller.decide(measurement, preview)`` with the reference preview of
   ``controller.preview_length`` samples at t_k, t_k + Ts, … (wall time measured; a decision
   slower than the deadline — default Ts — is counted and flagged, never aborted);
3. **apply**: the decision's u, saturated to [u_min, u_max] if the settings say so, held over
   [t_k, t_{k+1}] (zero-order hold);
4. **advance**: ``plant.step(u, Ts)``;
5. **record**: one row for step k — the measurement at t_k, the reference at t_k, the input applied
   over [t_k, t_{k+1}], the decision's status, solve time and info entries.

Pause/resume: :func:`run` returns a :class:`Checkpoint` (state before the first step not run);
``run(…, start=checkpoint)`` continues from it. A controller with memory (e.g. an MPC's previous
plan) resumes exactly if it offers ``get_state() -> object`` and ``set_state(object)`` (optional,
duck-typed; the checkpoint then carries that object); otherwise it is ``reset`` at the resume.

Row k is recorded only after the plant has completed step k, so a recording with K rows holds
exactly the completed steps 0…K−1, and the plant is then at t_K.

Reference (see :class:`RegDReference`): ``y1_ref = nominal + amplitude·regd`` [MW]. During the warm-up
(t < 0; the paper starts at t = −180 s) the reference is held at nominal (regd = 0); run time 0 is
signal time ``start_offset_s``; past the end of the signal its last sample is held (the paper's
authors fall back to nominal instead; holding avoids an artificial step when a preview reaches
past the data).
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cosim.signals import power_reference_mw
from models.contract import Controller, Decision, Measurement, Plant, Preview, SolveStatus
from models.twosite.equations import NX, STATE_NAMES

__all__ = [
    "MasterSettings",
    "Checkpoint",
    "RunResult",
    "StepTiming",
    "RegDReference",
    "ReferenceSource",
    "ControllerError",
    "trajectory_columns",
    "run",
    "run_scenario",
    "OK_STATUSES",
]

#: ``status`` column values (SolveStatus names) that count as a successful decision in the metrics
OK_STATUSES = tuple(s.name for s in SolveStatus if not s.is_fallback)

_BASE_COLUMNS = ("k", "t_s", "regd", "y1_ref_mw", "y1_mw", "y2_ref_mjps", "y2_mjps", "pressure_kpa",
                 "u1", "u2", "u1_cmd", "u2_cmd", "status", "solve_time_s", "decide_time_s",
                 "deadline_missed")
INFO_PREFIX = "info_"


def trajectory_columns(info_keys=()) -> list[str]:
    """Column order of a recorded trajectory.

    ``k`` step index; ``t_s`` = t_k [s]; ``regd`` [-]; references and measured outputs at t_k
    (``*_mw`` MW, ``*_mjps`` MJ/s, ``pressure_kpa`` kPa); ``u1``, ``u2`` the input applied over
    [t_k, t_{k+1}] and ``u1_cmd``, ``u2_cmd`` the controller's value before saturation; ``status`` the
    :class:`~models.contract.SolveStatus` name; ``solve_time_s`` as the controller reported it;
    ``decide_time_s`` the wall time of ``decide`` measured by the master [s]; ``deadline_missed``;
    the 13 states at t_k under their model names; then ``info_<key>`` for each decision info entry.
    """
    return list(_BASE_COLUMNS) + list(STATE_NAMES) + [INFO_PREFIX + k for k in info_keys]


class ControllerError(RuntimeError):
    """The controller returned something the plant cannot be given (wrong shape, non-finite u)."""


class ReferenceSource(Protocol):
    """What the master needs from a reference: values on the step grid."""

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(regd [-], y1_ref [MW], y2_ref [MJ/s]) at the times ``t_s`` (n,) [s], each (n,)."""


@dataclass(frozen=True)
class RegDReference:
    """The power reference from a RegD signal and a constant heat-flow set-point.

    ``regd(t) = 0`` for t < 0 (warm-up, reference held at nominal), else the signal's sample-and-hold
    value at signal time ``signal.t_s[0] + start_offset_s + t`` (last sample held past the end).
    ``y1_ref = nominal_mw + amplitude_mw·regd`` [MW]; ``y2_ref = y2_ref_mjps`` [MJ/s], by default
    y2 on the default model's equilibrium line at the nominal power.
    """

    signal: Any  # cosim.signals.RegDSignal
    nominal_mw: float = 5.0
    amplitude_mw: float = 2.0
    y2_ref_mjps: float | None = None
    start_offset_s: float = 0.0

    def __post_init__(self) -> None:
        if self.y2_ref_mjps is None:
            from models.twosite.equilibrium import equilibrium_heat_flow_mjps
            from models.twosite.params import TwoSiteParams
            base_mw = TwoSiteParams().base_mw
            object.__setattr__(self, "y2_ref_mjps", equilibrium_heat_flow_mjps(self.nominal_mw / base_mw))

    def sample(self, t_s):
        t = np.asarray(t_s, dtype=float)
        inside = self.signal.value_at(float(self.signal.t_s[0]) + self.start_offset_s + t)
        regd = np.where(t < 0.0, 0.0, np.asarray(inside, dtype=float))
        return (regd, np.asarray(power_reference_mw(regd, self.nominal_mw, self.amplitude_mw)),
                np.full(t.shape, float(self.y2_ref_mjps)))


@dataclass(frozen=True, kw_only=True)
class MasterSettings:
    """How the master runs.

    ``n_steps`` total steps of the run (the last decision at t_{n−1}, the run ends at t_n);
    ``ts_s`` sampling period Ts [s]; ``t0_s`` time of step 0 [s]; ``deadline_s`` budget of one
    decision [s] (``None`` = Ts); ``x0`` initial state (13,) or ``None`` (the plant's default, its
    nominal equilibrium); ``u_min``/``u_max`` (2,) saturation of the applied input, ``None`` = apply
    the decision as it is; ``stop_after`` pause after this many steps in total (``None`` = run to
    ``n_steps``).
    """

    n_steps: int
    ts_s: float = 2.0
    t0_s: float = -180.0
    deadline_s: float | None = None
    x0: Any = None
    u_min: tuple[float, float] | None = (0.0, 0.0)
    u_max: tuple[float, float] | None = (1.0, 1.0)
    stop_after: int | None = None

    def __post_init__(self) -> None:
        bad = []
        if isinstance(self.n_steps, bool) or not isinstance(self.n_steps, (int, np.integer)) or self.n_steps < 1:
            bad.append(f"n_steps={self.n_steps!r} must be a positive integer")
        if not (_finite(self.ts_s) and self.ts_s > 0):
            bad.append(f"ts_s={self.ts_s!r} must be a positive number of seconds")
        if not _finite(self.t0_s):
            bad.append(f"t0_s={self.t0_s!r} must be a finite number of seconds")
        if self.deadline_s is not None and not (_finite(self.deadline_s) and self.deadline_s > 0):
            bad.append(f"deadline_s={self.deadline_s!r} must be a positive number of seconds or None")
        if (self.u_min is None) != (self.u_max is None):
            bad.append("u_min and u_max must both be given or both be None")
        if self.stop_after is not None and not (isinstance(self.stop_after, (int, np.integer))
                                                 and self.stop_after >= 0):
            bad.append(f"stop_after={self.stop_after!r} must be a non-negative integer or None")
        if bad:
            raise ValueError("invalid master settings: " + "; ".join(bad))

    @property
    def budget_s(self) -> float:
        return float(self.ts_s if self.deadline_s is None else self.deadline_s)

    def t_at(self, k: int) -> float:
        """t_k = t0 + k·Ts [s]."""
        return self.t0_s + k * self.ts_s


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Checkpoint:
    """Where to resume: before step ``k`` at ``t_s`` = t_k [s] with plant state ``x`` (13,).

    ``plant_state`` (``plant.get_state()``) and ``controller_state`` (``controller.get_state()``,
    only for controllers that have one) make an in-process resume exact; a checkpoint read from a
    recording has only ``x`` (the plant is then re-initialized there, the controller reset).
    """

    k: int
    t_s: float
    x: np.ndarray
    plant_state: Any = None
    controller_state: Any = None


@dataclass
class StepTiming:
    """Wall times per executed step [s], shape (n,): ``decide_s`` (controller.decide),
    ``plant_s`` (plant.step plus reading its state and outputs for the measurement), ``total_s``
    (the whole step, recording and progress included)."""

    decide_s: np.ndarray
    plant_s: np.ndarray
    total_s: np.ndarray

    @property
    def master_s(self) -> np.ndarray:
        """What the master itself spends per step [s]: total − plant − decide."""
        return self.total_s - self.plant_s - self.decide_s


@dataclass
class RunResult:
    """Outcome of :func:`run`.

    ``status``: ``"complete"`` or ``"paused at step k"`` (an interrupted run raises; its record
    says ``"interrupted at step k: reason"``);
    ``k_start``/``k_end``: steps executed were k_start … k_end − 1; ``checkpoint``: resume point
    (before step k_end); ``deadline_misses`` in this call; ``recorder`` holds the trajectory.
    """

    status: str
    k_start: int
    k_end: int
    n_steps: int
    checkpoint: Checkpoint | None
    deadline_misses: int
    timing: StepTiming
    recorder: Any = None
    run_dir: Path | None = None
    metrics: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return self.status == "complete"

    def trajectory(self):
        """The recorded trajectory as a pandas DataFrame (columns :func:`trajectory_columns`)."""
        return self.recorder.trajectory()


class _NullProgress:
    def start(self, **kw) -> None: ...
    def update(self, *a) -> None: ...
    def finish(self, status: str) -> None: ...


def run(plant: Plant, controller: Controller, signal_source: ReferenceSource, settings: MasterSettings,
        recorder=None, *, progress=None, start: Checkpoint | None = None) -> RunResult:
    """Run the closed loop from step 0 (or from ``start``) to ``settings.n_steps`` (or ``stop_after``).

    Parameters
    ----------
    plant : ``models.contract.Plant``. Reset here to ``settings.x0`` at t0 (or to the checkpoint).
    controller : ``models.contract.Controller``. ``reset(measurement)`` is called before the first
        decision, and on a resume whose checkpoint carries no controller state (else ``set_state``).
        An optional ``info_keys`` attribute names decision-info keys in advance (column order).
    signal_source : :class:`ReferenceSource` (e.g. :class:`RegDReference`).
    settings : :class:`MasterSettings`.
    recorder : ``cosim.recording.RunRecorder`` (or anything with ``begin``/``record``/
        ``extend_columns``/``finish``); ``None`` keeps the trajectory in memory.
    progress : object with ``start(**info)``, ``update(k, t_s, y1_mw, y1_ref_mw, pressure_kpa,
        decide_s, deadline_missed)`` (``decide_s`` the wall time of ``decide`` as the master
        measured it), ``finish(status)`` (see ``cosim.progress``), optional.
    start : :class:`Checkpoint` to resume from (its ``k`` must be < ``n_steps``).

    Returns
    -------
    RunResult

    Raises
    ------
    Whatever the plant or controller raised (also ``KeyboardInterrupt``), after the recorder has been
    finished with status ``"interrupted at step k: …"``: every completed step is on disk.
    :class:`ControllerError` for a decision whose u is not 2 finite numbers.
    """
    if recorder is None:
        from cosim.recording import RunRecorder
        recorder = RunRecorder(None)
    progress = progress or _NullProgress()
    n, ts = int(settings.n_steps), float(settings.ts_s)
    k0 = 0 if start is None else int(start.k)
    k_stop = n if settings.stop_after is None else min(n, int(settings.stop_after))
    if not 0 <= k0 <= n:
        raise ValueError(f"checkpoint step {k0} is outside the run's 0…{n} steps")

    # The whole reference on the step grid, computed once: a preview is then a slice (no per-step
    # signal look-ups), and the arrays are read-only so a controller cannot alter later references.
    L = max(1, int(getattr(controller, "preview_length", 1)))
    t_grid = settings.t0_s + ts * np.arange(n + L, dtype=float)
    regd, y1_ref, y2_ref = (np.array(a, dtype=float) for a in signal_source.sample(t_grid))
    for a in (t_grid, regd, y1_ref, y2_ref):
        a.setflags(write=False)

    t_first = settings.t_at(k0)
    if start is None:
        plant.reset(settings.x0, settings.t0_s)
    elif start.plant_state is not None:
        plant.set_state(start.plant_state)
    else:
        plant.reset(np.asarray(start.x, dtype=float), t_first)
    if abs(plant.t_s - t_first) > 1e-9 * max(1.0, abs(t_first)):
        raise ValueError(f"plant is at t = {plant.t_s:g} s, the run starts at t = {t_first:g} s")

    def measure(k: int, t_k: float) -> Measurement:
        out = plant.outputs()
        return Measurement(k=k, t_s=t_k, x=plant.x, y1_mw=float(out["y1_mw"]),
                           y2_mjps=float(out["y2_mjps"]), pressure_kpa=float(out["pressure_kpa"]))

    m = measure(k0, t_first)
    if start is not None and start.controller_state is not None and callable(getattr(controller, "set_state", None)):
        controller.set_state(start.controller_state)
    else:
        controller.reset(m)

    declared = list(getattr(controller, "info_keys", ()) or ())
    columns = recorder.begin(trajectory_columns(declared), start_k=k0)
    # the recorder may keep info columns of an earlier part of a resumed run: follow its order
    n_fixed = len(_BASE_COLUMNS) + NX
    info_keys = [c[len(INFO_PREFIX):] for c in columns[n_fixed:]]
    known_info = set(info_keys)
    n_exec = max(0, k_stop - k0)
    t_dec = np.zeros(n_exec)
    t_pl = np.zeros(n_exec)
    t_tot = np.zeros(n_exec)
    clip = settings.u_min is not None
    if clip:
        lo1, lo2 = (float(v) for v in settings.u_min)
        hi1, hi2 = (float(v) for v in settings.u_max)
    budget = settings.budget_s
    progress.start(n_steps=n, k_start=k0, k_stop=k_stop, t0_s=settings.t0_s, ts_s=ts)
    misses = 0
    k = k_done = k0         # k_done: steps whose rows are recorded (the plant is at t_{k_done})
    advancing = False       # between plant.step and the recorded row: the state is t_{k+1}'s
    perf = time.perf_counter
    t0, ts_f = settings.t0_s, ts
    try:
        for k in range(k0, k_stop):
            tic = perf()
            t_k = t0 + k * ts_f
            if k != k0:
                m = measure(k, t_k)
            t_meas = perf() - tic  # reading the plant's state and outputs counts as plant time
            pv = Preview(t_s=t_k, dt_s=ts_f, y1_mw=y1_ref[k:k + L], y2_mjps=y2_ref[k:k + L],
                         regd=regd[k:k + L])
            d0 = perf()
            decision: Decision = controller.decide(m, pv)
            d1 = perf()
            u = np.asarray(decision.u, dtype=float).reshape(-1)
            if u.shape != (2,) or not (math.isfinite(u[0]) and math.isfinite(u[1])):
                raise ControllerError(f"step {k} (t = {t_k:g} s): controller {controller.name!r} "
                                      f"returned u = {decision.u!r}; need 2 finite numbers")
                # (the controller contract: a failed solve returns a fallback u, never NaN)
            c1, c2 = float(u[0]), float(u[1])
            a1, a2 = (min(max(c1, lo1), hi1), min(max(c2, lo2), hi2)) if clip else (c1, c2)
            advancing = True
            p0 = perf()
            plant.step(np.array((a1, a2)), ts_f)
            p1 = perf()
            dt_dec = d1 - d0
            missed = dt_dec > budget
            misses += missed
            info = decision.info
            if info and not known_info.issuperset(info):
                new = [key for key in info if key not in known_info]
                info_keys += new
                known_info.update(new)
                recorder.extend_columns([INFO_PREFIX + key for key in new])
            status = decision.status
            row = [k, t_k, regd[k], y1_ref[k], m.y1_mw, y2_ref[k], m.y2_mjps, m.pressure_kpa,
                   a1, a2, c1, c2, status.name if isinstance(status, SolveStatus) else str(status),
                   float(decision.solve_time_s), dt_dec, missed]
            row += m.x.tolist()
            if info_keys:
                row += [_cell(info.get(key)) for key in info_keys]
            recorder.record(row)
            k_done, advancing = k + 1, False
            progress.update(k, t_k, m.y1_mw, y1_ref[k], m.pressure_kpa, dt_dec, missed)
            i = k - k0
            t_dec[i] = dt_dec
            t_pl[i] = (p1 - p0) + t_meas
            t_tot[i] = perf() - tic
        k = k_stop
    except BaseException as exc:
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        status_text = f"interrupted at step {k_done}: {reason}"
        # The plant is at t_{k_done} unless the exception came between its step and the row.
        cp = None
        if not advancing:
            try:
                cp = _checkpoint(plant, controller, k_done, settings.t_at(k_done))
            except Exception:   # a resume point is a bonus; the recorded steps must be finished
                cp = None
        recorder.finish(status_text, resume=cp)
        progress.finish(status_text)
        where = f" in {recorder.run_dir}" if getattr(recorder, "run_dir", None) else ""
        exc.add_note(f"run {status_text.split(':')[0]}; steps {k0}…{k_done - 1} are recorded{where}")
        raise
    status_text = "complete" if k_stop == n else f"paused at step {k_stop}"
    cp = _checkpoint(plant, controller, k_stop, settings.t_at(k_stop))
    recorder.finish(status_text, resume=cp)
    progress.finish(status_text)
    return RunResult(status=status_text, k_start=k0, k_end=k_stop, n_steps=n, checkpoint=cp,
                     deadline_misses=misses, timing=StepTiming(t_dec, t_pl, t_tot),
                     recorder=recorder, run_dir=getattr(recorder, "run_dir", None))


def _cell(v):
    """A decision info value as a CSV cell: numbers and bools as they are, anything else as text."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return str(v)


def _checkpoint(plant, controller, k: int, t_k: float) -> Checkpoint:
    get = getattr(controller, "get_state", None)
    cstate = get() if callable(get) else None
    return Checkpoint(k=k, t_s=t_k, x=plant.x, plant_state=plant.get_state(), controller_state=cstate)


# --------------------------------------------------------------------------------------------------
# A scenario, end to end
# --------------------------------------------------------------------------------------------------


def run_scenario(scenario, *, run_dir=None, progress=None, plant_kind: str | None = None,
                 figures: bool = True, start: Checkpoint | None = None) -> RunResult:
    """Prepare, run, record, score and draw one scenario (what ``cosim run`` does).

    ``run_dir``: the run directory (must not hold a previous run; default
    ``<run.output_dir>/<name>-<UTC timestamp>``); ``plant_kind`` overrides ``plant.kind``;
    ``figures=False`` skips the figures. Writes trajectory.csv/.parquet, metadata.json,
    metrics.json and figures/ (see :mod:`cosim.recording`). On an exception the recording is
    finished as interrupted (every completed step kept) and the exception propagates.
    """
    from cosim.recording import RunRecorder, default_run_dir
    from cosim.scenario import prepare, resolve

    prep = prepare(scenario, plant_kind=plant_kind)
    try:
        out = Path(run_dir) if run_dir is not None else default_run_dir(scenario)
        meta = {"scenario": resolve(scenario), "plant": prep.plant_info,
                "controller": {"type": scenario.controller.type, "name": prep.controller.name},
                "n_steps": prep.settings.n_steps, "warnings": list(prep.warnings)}
        recorder = RunRecorder(out, metadata=meta, resume=start is not None)
        result = run(prep.plant, prep.controller, prep.reference, prep.settings, recorder,
                     progress=progress, start=start)
    finally:
        prep.plant.close()
    traj = recorder.trajectory()
    result.metrics = score(traj, scenario)
    recorder.write_metrics(result.metrics)
    if figures and recorder.run_dir is not None and len(traj):
        try:
            draw_figures(traj, recorder.run_dir / "figures", scenario)
        except Exception as exc:  # the recorded run stays valid; `cosim report` can redraw it
            msg = f"figures not drawn: {type(exc).__name__}: {exc}"
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            recorder.metadata.setdefault("warnings", []).append(msg)
    result.metadata = recorder.metadata
    return result


#: the supply-agreement pressure band of the paper (Sec. IV-A), scored even when not enforced
SCORED_BAND_KPA = (730.0, 830.0)


def score(traj, scenario=None, *, band_kpa=(730.0, 830.0), u_min=(0.0, 0.0), u_max=(1.0, 1.0),
          nominal_mw: float = 5.0, amplitude_mw: float = 2.0) -> dict:
    """Metrics of a trajectory (``cosim.metrics.compute_metrics`` over t ≥ 0, PJM score from the
    recorded ``regd``); limits and reference scale from ``scenario`` if given, else the keywords
    (``band_kpa=None``: no pressure band). A scenario whose controller does not enforce a band is
    still scored against :data:`SCORED_BAND_KPA`, the band promised to customers, so that runs with
    and without the constraint compare on one yardstick (paper Fig. 5 vs 6). An empty dict with a
    ``"note"`` if the run is too short (fewer than 2 samples at t ≥ 0)."""
    from cosim.metrics import compute_metrics

    if scenario is not None:
        c = scenario.constraints
        band_kpa, u_min, u_max = c.pressure_band_kpa or SCORED_BAND_KPA, c.u_min, c.u_max
        nominal_mw, amplitude_mw = scenario.signal.nominal_mw, scenario.signal.amplitude_mw
    band = tuple(band_kpa) if band_kpa is not None else (-math.inf, math.inf)
    try:
        return compute_metrics(traj, band_kpa=band, u_min=tuple(u_min), u_max=tuple(u_max), t_from_s=0.0,
                               regd=traj["regd"].to_numpy(dtype=float), amplitude_mw=amplitude_mw,
                               nominal_mw=nominal_mw, ok_status=OK_STATUSES)
    except (ValueError, KeyError) as exc:
        return {"note": f"no metrics: {exc}"}


def draw_figures(traj, fig_dir: Path, scenario=None, *, label: str | None = None, title: str | None = None,
                 band_kpa=(730.0, 830.0), u_min=(0.0, 0.0), u_max=(1.0, 1.0), params=None) -> list[Path]:
    """The run figure (outputs with references and the pressure band, inputs, solve times) and
    the (y1, y2) portrait with the equilibrium and input-limit lines (paper Fig. 9), PNG and PDF in
    ``fig_dir`` (``run.*``, ``portrait.*``). Limits and model from ``scenario`` if given, else the
    keywords (``params``: a TwoSiteParams, default the model's defaults)."""
    from cosim.plots import plot_run, save_figure

    if scenario is not None:
        band_kpa = scenario.constraints.pressure_band_kpa or SCORED_BAND_KPA
        u_min, u_max = scenario.constraints.u_min, scenario.constraints.u_max
        params = scenario.model_params()
        title = title or scenario.name
    written = list(save_figure(plot_run(traj, title=title, band_kpa=band_kpa, label=label),
                               Path(fig_dir) / "run"))
    written += save_figure(portrait({label or "run": traj}, u_min=u_min, u_max=u_max, params=params,
                                    title=title), Path(fig_dir) / "portrait")
    return written


def portrait(trajs: dict, *, u_min=(0.0, 0.0), u_max=(1.0, 1.0), params=None, title=None):
    """(y1 [MW], y2 [MJ/s]) portrait of ``trajs`` (label → trajectory) with the model's equilibrium
    line and the lines of the input limits for quasi-steady flows (paper Fig. 9).

    Marked points: A, the nominal equilibrium; B, where a reduced limit u1_max < 1 meets the
    equilibrium line (the paper's point B), when a synchronous equilibrium exists there.
    """
    from cosim.plots import plot_portrait
    from models.twosite.equations import outputs_function
    from models.twosite.equilibrium import (equilibrium, equilibrium_at_input, equilibrium_line,
                                            input_limit_halfplanes)
    from models.twosite.params import TwoSiteParams

    params = params if params is not None else TwoSiteParams()
    base_mw = params.base_mw
    eq = equilibrium_line(params).scaled_to_mw(base_mw)
    lines = [h.scaled_to_mw(base_mw) for h in input_limit_halfplanes(tuple(u_min), tuple(u_max), params)]

    def point(x):
        yp = np.asarray(outputs_function()(x, params.vector())[1]).ravel()
        return (float(yp[0]), float(yp[1]))

    points = {"A": point(equilibrium(P=params)[0])}
    if u_max[0] < 1.0:
        try:
            points["B"] = point(equilibrium_at_input(u_max[0], P=params)[0])
        except ValueError:  # no synchronous equilibrium at that input: no point B to mark
            pass
    return plot_portrait(trajs, equilibrium_line=(eq.a, eq.b, eq.c, eq.label),
                         input_limit_lines=[(h.a, h.b, h.c, h.label) for h in lines], title=title,
                         points=points)


#: override prefixes that a figure's other runs share with the main run (``--set run.duration_s=…``)
SHARED_OVERRIDE_PREFIXES = ("run.", "plant.", "signal.")


def run_figure(scenario, main: RunResult, *, overrides=(), progress_factory=None,
               plant_kind: str | None = None) -> dict:
    """Run the other runs of the scenario's ``[figure]`` and draw the paper's overlay figure.

    Each other run is recorded as a full run directory under ``<main run>/figure_runs/<label>/``.
    The command-line ``overrides`` apply to them too: all of them to a variant of this scenario (an
    entry with ``set`` only), those of the run, plant and signal sections to another scenario file,
    so a shortened main run is compared with equally short runs. Draws ``figures/paper.*`` (outputs,
    band, inputs) and ``figures/paper_portrait.*`` (the (y1, y2) portrait) in the main run directory.
    Returns label → run metrics.
    """
    import dataclasses
    import re

    from cosim.plots import plot_comparison, save_figure
    from cosim.recording import load_run
    from cosim.scenario import load_scenario

    spec = scenario.figure
    shared = [o for o in overrides if o.split("=", 1)[0].strip().startswith(SHARED_OVERRIDE_PREFIXES)]
    trajs, metrics = {}, {}
    for fr in spec.runs:
        if fr.is_main:
            trajs[fr.label] = load_run(main.run_dir)[0]
            metrics[fr.label] = main.metrics
            continue
        # a variant of this scenario takes every command-line override; another scenario file only
        # those of the run, plant and signal (its controller settings are its own)
        inherited = list(overrides) if fr.scenario is None else shared
        other = load_scenario(fr.scenario or scenario.source, [*inherited, *fr.overrides])
        other = dataclasses.replace(other, figure=None)
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", fr.label).strip("_") or "run"
        res = run_scenario(other, run_dir=main.run_dir / "figure_runs" / slug,
                           progress=progress_factory(fr.label) if progress_factory else None,
                           plant_kind=plant_kind, figures=False)
        trajs[fr.label] = load_run(res.run_dir)[0]
        metrics[fr.label] = res.metrics
    c = scenario.constraints
    title = spec.title or scenario.name
    fig_dir = main.run_dir / "figures"
    save_figure(plot_comparison(trajs, title=title, band_kpa=c.pressure_band_kpa or SCORED_BAND_KPA), fig_dir / "paper")
    save_figure(portrait(trajs, u_min=c.u_min, u_max=c.u_max, params=scenario.model_params(), title=title),
                fig_dir / "paper_portrait")
    return metrics


def settings_from_metadata(meta: dict) -> dict:
    """Keywords for :func:`score` / :func:`draw_figures` from a run's metadata (its resolved scenario)."""
    from models.twosite.params import TwoSiteParams
    from dataclasses import fields as _fields

    sc = meta.get("scenario") or {}
    cons, sig, pl = sc.get("constraints", {}), sc.get("signal", {}), sc.get("plant", {})
    band = cons.get("pressure_band_kpa") or SCORED_BAND_KPA
    names = {f.name for f in _fields(TwoSiteParams)}
    try:
        params = TwoSiteParams(**{k: v for k, v in (pl.get("params") or {}).items() if k in names})
    except (TypeError, ValueError) as exc:
        warnings.warn(f"the run's plant parameters are unusable ({exc}); figures use the default "
                      f"model's equilibrium and input-limit lines", RuntimeWarning, stacklevel=2)
        params = TwoSiteParams()
    return {"band_kpa": tuple(band), "u_min": tuple(cons.get("u_min", (0.0, 0.0))),
            "u_max": tuple(cons.get("u_max", (1.0, 1.0))), "nominal_mw": sig.get("nominal_mw", 5.0),
            "amplitude_mw": sig.get("amplitude_mw", 2.0), "params": params}
