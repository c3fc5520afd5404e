"""The co-simulation master: the only code that sequences
measure → estimate → decide → supervise → apply → advance → record.

One step k (sampling instant ``t_k = t0 + k·Ts`` from the integer k, never an accumulated sum):

1. **measure**: the plant's state x(t_k) (if it exposes one), its outputs and its readings →
   :class:`~districtfr.core.contract.Measurement` (the readings through the sensor model, if any);
2. **estimate** (optional, an :class:`~districtfr.core.contract.Estimator`): the estimate of the state
   from the readings and the input applied over the last step; the controller then sees it as
   ``Measurement.x`` (and the whole estimate as ``Measurement.estimate``);
3. **decide**: ``controller.decide(measurement, preview)`` with the reference preview of
   ``controller.preview_length`` samples at t_k, t_k + Ts, … (wall time measured; a decision
   slower than the deadline — default Ts — is counted and flagged, never aborted);
4. **supervise** (optional, :class:`districtfr.cosim.loop.supervisor.Supervisor`): independent of the
   controller, it checks the measurement and the decision and, when the plant leaves its safe
   region, applies its safe law instead until control can be handed back;
5. **apply**: the decision's u, saturated to [u_min, u_max] if the settings say so, held over
   [t_k, t_{k+1}] (zero-order hold);
6. **advance**: ``plant.step(u, Ts)``;
7. **record**: one row for step k — the measurement at t_k, the reference at t_k, the input applied
   over [t_k, t_{k+1}], the decision's status, reason, solve time and info entries.

The plant's names come from its description (``plant.model``, a
:class:`~districtfr.core.plant.PlantModel`): the recorded outputs, inputs and states; the reference's
from the reference source (``names``: the outputs it gives references for).

Pause/resume: :func:`run` returns a :class:`Checkpoint` (state before the first step not run);
``run(…, start=checkpoint)`` continues from it. A controller with memory (e.g. an MPC's previous
plan) resumes exactly if it offers ``get_state() -> object`` and ``set_state(object)`` (optional,
duck-typed; the checkpoint then carries that object); otherwise it is ``reset`` at the resume.

Row k is recorded only after the plant has completed step k, so a recording with K rows holds
exactly the completed steps 0…K−1, and the plant is then at t_K.
"""
from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol

import numpy as np
import pandas as pd

from districtfr.core.contract import (
    TS_S,
    Controller,
    Decision,
    Measurement,
    Plant,
    Preview,
    SamplingTimeMismatch,
    SolveStatus,
    same_sampling_time,
)
from districtfr.core.errors import DistrictfrError
from districtfr.core.plant import reference_name, stem_unit
from districtfr.core.schema import is_finite_number

__all__ = [
    "MasterSettings",
    "Checkpoint",
    "RunResult",
    "StepTiming",
    "ReferenceSource",
    "MemoryRecorder",
    "ControllerError",
    "trajectory_columns",
    "run",
    "check_sampling_time",
    "OK_STATUSES",
]

#: ``status`` column values (SolveStatus names) that count as a successful decision in the metrics
OK_STATUSES = tuple(s.name for s in SolveStatus if not s.is_fallback)

INFO_PREFIX = "info_"
#: column prefix of the sensor readings handed to the controller
MEAS_PREFIX = "meas_"
#: the columns after the inputs, for any plant
_STEP_COLUMNS = ("status", "reason", "solve_time_s", "decide_time_s", "deadline_missed", "safe_mode",
                 "supervisor_event")


def plant_readings(plant) -> dict[str, float]:
    """The exact readings of ``plant`` at its current time, name -> value (physical units).

    A plant that measures for itself (an FMU exposing only its measured outputs) provides
    ``measured_signals() -> mapping``; otherwise (no such method, or it returns None: a plant that
    exposes its state) they are computed from the plant's state with the plant's *own* parameters by
    its description (``plant.model.read``), i.e. what its instruments would read. A plant with
    neither gives no readings (an empty mapping)."""
    read = getattr(plant, "measured_signals", None)
    if callable(read):
        sig = read()
        if sig is not None:
            return dict(sig)
    model, params, x = getattr(plant, "model", None), getattr(plant, "params", None), plant.x
    if model is None or params is None or x is None:
        return {}
    return model.read(x, params)


def trajectory_columns(model, reference_names=(), info_keys=()) -> list[str]:
    """Column order of a recorded trajectory of a plant described by ``model``.

    ``k`` step index; ``t_s`` = t_k [s]; ``signal`` the market's normalized signal [-]; each output of
    the description at t_k (its unit in its name; physical, the plant's truth), preceded by its
    reference (:func:`~districtfr.core.plant.reference_name`: ``y1_ref_mw`` before ``y1_mw``) where
    ``reference_names`` has one; the inputs applied over [t_k, t_{k+1}] (``u1``, ``u2``, …) and the
    controller's values before saturation (``u1_cmd``, …); ``status`` the
    :class:`~districtfr.core.contract.SolveStatus` name and ``reason`` the controller's; ``solve_time_s``
    as the controller reported it; ``decide_time_s`` the wall time of ``decide`` measured by the master
    [s]; ``deadline_missed``; ``safe_mode`` whether the supervisor's safe law, not the controller, gave
    the applied input and ``supervisor_event`` its trip/recovery/fallback-rate event at that step
    ("" if none); the states at t_k under their model names; then ``info_<key>`` for each decision
    info entry; then, with a sensor model (noise, bias, quantization), ``meas_<signal>`` for each
    reading the controller received (added at the first step; without one the readings are exact
    functions of the recorded state and not repeated).
    """
    refs = set(reference_names)
    cols = ["k", "t_s", "signal"]
    for v in model.outputs:
        if v.name in refs:
            cols.append(reference_name(v.name))
        cols.append(v.name)
    names = [v.name for v in model.inputs]
    cols += names + [n + "_cmd" for n in names] + list(_STEP_COLUMNS)
    cols += [v.name for v in model.states] + [INFO_PREFIX + k for k in info_keys]
    return cols


class ControllerError(DistrictfrError, RuntimeError):
    """The controller returned something the plant cannot be given (wrong shape, non-finite u)."""


class ReferenceSource(Protocol):
    """What the master needs from a reference: values on the step grid.

    ``names`` the outputs it gives references for (in the plant description's names)."""

    names: tuple[str, ...]

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(signal [-], {output name: reference}) at the times ``t_s`` (n,) [s], each (n,)."""


@dataclass(frozen=True, kw_only=True)
class MasterSettings:
    """How the master runs.

    ``n_steps`` total steps of the run (the last decision at t_{n−1}, the run ends at t_n);
    ``ts_s`` sampling period Ts [s]; ``t0_s`` time of step 0 [s]; ``deadline_s`` budget of one
    decision [s] (``None`` = Ts); ``x0`` initial state (nx,) or ``None`` (the plant's default, its
    nominal equilibrium); ``u_min``/``u_max`` (nu,) saturation of the applied input (``None``: the
    plant description's input range), ``clip_inputs=False`` applies the decision as it is;
    ``stop_after`` pause after this many steps in total (``None`` = run to ``n_steps``).
    """

    n_steps: int
    ts_s: float = TS_S
    t0_s: float = -180.0
    deadline_s: float | None = None
    x0: Any = None
    u_min: tuple[float, ...] | None = None
    u_max: tuple[float, ...] | None = None
    stop_after: int | None = None
    clip_inputs: bool = True

    def __post_init__(self) -> None:
        bad = []
        if isinstance(self.n_steps, bool) or not isinstance(self.n_steps, (int, np.integer)) or self.n_steps < 1:
            bad.append(f"n_steps={self.n_steps!r} must be a positive integer")
        if not (is_finite_number(self.ts_s) and self.ts_s > 0):
            bad.append(f"ts_s={self.ts_s!r} must be a positive number of seconds")
        if not is_finite_number(self.t0_s):
            bad.append(f"t0_s={self.t0_s!r} must be a finite number of seconds")
        if self.deadline_s is not None and not (is_finite_number(self.deadline_s) and self.deadline_s > 0):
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


def typed_trajectory(df: pd.DataFrame) -> pd.DataFrame:
    """Column types of a trajectory: k int, status, reason and supervisor_event str, deadline_missed and
    safe_mode bool, the rest numeric where every value parses as a number (info columns may hold
    text)."""
    for c in df.columns:
        if c == "status":
            df[c] = df[c].astype(str)
        elif c in ("reason", "supervisor_event"):
            df[c] = df[c].astype(object).fillna("").astype(str)
        elif c in ("deadline_missed", "safe_mode"):
            df[c] = df[c].map(lambda v: v is True or str(v) == "True").astype(bool)
        elif c == "k":
            df[c] = pd.to_numeric(df[c]).astype("int64")
        elif df[c].dtype == object:
            conv = pd.to_numeric(df[c], errors="coerce")
            if conv.notna().sum() == df[c].notna().sum():
                df[c] = conv
    return df


class MemoryRecorder:
    """The recorder protocol of :func:`run`, keeping the trajectory in memory.

    ``begin(columns, start_k=…) -> columns`` opens the table (rows of steps ≥ ``start_k`` from an
    earlier call are dropped; columns only they had are kept and returned after ``columns``);
    ``record(row)`` appends one step, ``row`` a mapping column name → value (a column it lacks is
    left empty); ``extend_columns(names)`` adds columns (earlier rows get empty cells);
    ``finish(status, resume=checkpoint)``; ``trajectory()`` the DataFrame. ``metadata`` holds
    ``status`` and ``steps_completed``, plus the entries given here.
    """

    run_dir = None

    def __init__(self, *, metadata: dict | None = None) -> None:
        self.metadata: dict[str, Any] = {}
        self._extra = dict(metadata or {})
        self.columns: list[str] = []
        self._rows: list[list] = []
        self.n_rows = 0

    def begin(self, columns: list[str], *, start_k: int = 0) -> list[str]:
        old_cols, old_rows = self.columns, self._rows
        kept = [r for r in old_rows if r[0] < start_k] if start_k else []
        self.columns = list(columns) + [c for c in old_cols if c not in columns]
        idx = {c: i for i, c in enumerate(old_cols)}
        self._rows = [[r[idx[c]] if c in idx else None for c in self.columns] for r in kept]
        self.n_rows = len(self._rows)
        self.metadata.update(status="running", steps_completed=self.n_rows, **self._extra)
        return self.columns

    def record(self, row: Mapping[str, Any]) -> None:
        self._rows.append([row.get(c) for c in self.columns])
        self.n_rows += 1

    def extend_columns(self, names: list[str]) -> None:
        names = [n for n in names if n not in self.columns]
        self.columns += names
        for r in self._rows:
            r.extend([None] * len(names))

    def finish(self, status: str, *, resume: Checkpoint | None = None) -> None:
        self.metadata.update(status=status, steps_completed=self.n_rows, resume=resume_entry(resume))

    def trajectory(self) -> pd.DataFrame:
        return typed_trajectory(pd.DataFrame(self._rows, columns=self.columns))


def resume_entry(cp: Checkpoint | None) -> dict | None:
    """A checkpoint as metadata stores it: {k, t_s, x}."""
    if cp is None:
        return None
    x = None if cp.x is None else [float(v) for v in np.asarray(cp.x, dtype=float)]
    return {"k": int(cp.k), "t_s": float(cp.t_s), "x": x}   # x None: a plant that exposes no state


class _NullProgress:
    def start(self, **kw) -> None: ...
    def update(self, *a) -> None: ...
    def finish(self, status: str) -> None: ...


class _InterruptFlag:
    """Ctrl-C seen during the run, even where a C extension swallowed the KeyboardInterrupt.

    CasADi calls Python's signal check inside IPOPT's iterations and discards the KeyboardInterrupt
    that it raises, so an NMPC run would otherwise carry on to the end as "complete". While the loop
    runs (main thread only), SIGINT sets :attr:`seen` and then calls the previous handler (by default
    the one raising KeyboardInterrupt); the loop checks :attr:`seen` after each decision and after
    each step and raises KeyboardInterrupt itself, before the decision of an interrupted solve is
    applied. A SIGINT that is ignored or handled by the caller's own non-raising handler is left alone.
    """

    def __init__(self) -> None:
        self.seen = False
        self._previous = None
        self._installed = False

    def install(self) -> _InterruptFlag:
        if threading.current_thread() is threading.main_thread():
            previous = signal.getsignal(signal.SIGINT)
            if callable(previous):
                self._previous = previous
                signal.signal(signal.SIGINT, self._handle)
                self._installed = True
        return self

    def _handle(self, signum, frame) -> None:
        self.seen = True
        self._previous(signum, frame)

    def check(self, where: str) -> None:
        if self.seen:
            self.seen = False
            raise KeyboardInterrupt(f"Ctrl-C during {where}")

    def restore(self) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)


def run(plant: Plant, controller: Controller, signal_source: ReferenceSource, settings: MasterSettings,
        recorder=None, *, progress=None, start: Checkpoint | None = None, sensors=None,
        events=None, supervisor=None, stop=None, estimator=None) -> RunResult:
    """Run the closed loop from step 0 (or from ``start``) to ``settings.n_steps`` (or ``stop_after``).

    Parameters
    ----------
    plant : ``districtfr.core.contract.Plant`` (its ``model`` names what is recorded). Reset here to
        ``settings.x0`` at t0 (or to the checkpoint).
    controller : ``districtfr.core.contract.Controller``. ``reset(measurement)`` is called before the
        first decision, and on a resume whose checkpoint carries no controller state (else
        ``set_state``). An optional ``info_keys`` attribute names decision-info keys in advance
        (column order).
    signal_source : :class:`ReferenceSource` (e.g. a market's reference).
    settings : :class:`MasterSettings`.
    recorder : a :class:`MemoryRecorder` (the default, ``None``: the trajectory kept in memory), a
        ``districtfr.cosim.loop.recording.RunRecorder`` (a run directory), or anything with the same
        ``begin``/``record``/``extend_columns``/``finish`` methods.
    progress : object with ``start(**info)``, ``update(k, t_s, y1_mw, y1_ref_mw, pressure_kpa,
        decide_s, deadline_missed)`` (the power output, its reference and the first band output;
        ``decide_s`` the wall time of ``decide`` as the master measured it), ``finish(status)`` (see
        ``districtfr.cosim.loop.progress``), optional.
    start : :class:`Checkpoint` to resume from (its ``k`` must be < ``n_steps``).
    sensors : object with ``read(signals: dict, k) -> dict`` (noise, bias, quantization of the
        readings; ``districtfr.cosim.loop.sensors.SensorModel``), optional; without it the readings
        are exact.
    events : object with ``apply(plant, k, t_k)`` called before step k's measurement (changes of the
        plant's parameters at given times; ``districtfr.cosim.loop.sensors.PlantEvents``), optional.
    stop : callable or None, called before each step; it raises (e.g. ``KeyboardInterrupt``) to end
        the run there, recorded like any interruption. The command line's signal handlers use it so
        that SIGINT/SIGTERM stop the run at a step boundary, never inside a plant's or a solver's
        native code (an exception raised there can be swallowed or turned into a SystemError).
    supervisor : :class:`districtfr.cosim.loop.supervisor.Supervisor` or None. When it tripped during
        the run, the status is ``"tripped …"`` instead of ``"complete"`` and its events are in the
        metadata.
    estimator : a :class:`~districtfr.core.contract.Estimator`, or None: the one the controller's
        ``estimator_stage()`` builds, if it has that method, else none (the controller reads the
        plant's state). Its ``update`` gets the measurement and the input applied over the last step
        (the measured ``u1``, ``u2``, … readings; before the first step, the middle of the input
        range); its estimate's state is what the controller sees as ``Measurement.x``, its ``info``
        is recorded beside the decision's, and ``info_t_est_s`` is its wall time.

    Returns
    -------
    RunResult

    Raises
    ------
    Whatever the plant or controller raised (also ``KeyboardInterrupt``), after the recorder has been
    finished with status ``"interrupted at step k: …"``: every completed step is on disk.
    :class:`ControllerError` for a decision whose u is not nu finite numbers.
    :class:`~districtfr.core.contract.SamplingTimeMismatch` (before anything runs) for a controller whose
    ``ts_s`` is not the run's Ts.
    """
    check_sampling_time(controller, settings.ts_s)
    if estimator is None and callable(getattr(controller, "estimator_stage", None)):
        estimator = controller.estimator_stage()
    if recorder is None:
        recorder = MemoryRecorder()
    progress = progress or _NullProgress()
    model = plant.model
    n, ts = int(settings.n_steps), float(settings.ts_s)
    k0 = 0 if start is None else int(start.k)
    k_stop = n if settings.stop_after is None else min(n, int(settings.stop_after))
    if not 0 <= k0 <= n:
        raise ValueError(f"checkpoint step {k0} is outside the run's 0…{n} steps")

    input_names = tuple(v.name for v in model.inputs)
    nu = len(input_names)
    state_names = tuple(v.name for v in model.states)
    output_names = tuple(v.name for v in model.outputs)
    ref_names = tuple(signal_source.names)
    power = model.roles.power
    band = model.roles.bands[0] if model.roles.bands else None

    # The whole reference on the step grid, computed once: a preview is then a slice (no per-step
    # signal look-ups), and the arrays are read-only so a controller cannot alter later references.
    L = max(1, int(getattr(controller, "preview_length", 1)))
    t_grid = settings.t0_s + ts * np.arange(n + L, dtype=float)
    sig_grid, ref_grid = signal_source.sample(t_grid)
    sig_grid = np.array(sig_grid, dtype=float)
    ref_grid = {name: np.array(ref_grid[name], dtype=float) for name in ref_names}
    for a in (t_grid, sig_grid, *ref_grid.values()):
        a.setflags(write=False)
    ref_cols = [(reference_name(name), ref_grid[name]) for name in ref_names]
    ref_power = ref_grid.get(power)

    t_first = settings.t_at(k0)
    if start is None:
        plant.reset(settings.x0, settings.t0_s)
    elif start.plant_state is not None:
        plant.set_state(start.plant_state)
    elif start.x is None or not np.all(np.isfinite(np.asarray(start.x, dtype=float))):
        raise ValueError(f"cannot resume at step {start.k}: the plant exposes no state and the "
                         f"checkpoint holds no plant snapshot; run the scenario again from the start")
    else:
        plant.reset(np.asarray(start.x, dtype=float), t_first)
    if abs(plant.t_s - t_first) > 1e-9 * max(1.0, abs(t_first)):
        raise ValueError(f"plant is at t = {plant.t_s:g} s, the run starts at t = {t_first:g} s")

    clip = settings.clip_inputs
    lo = np.array(settings.u_min if settings.u_min is not None else [v.min for v in model.inputs], float)
    hi = np.array(settings.u_max if settings.u_max is not None else [v.max for v in model.inputs], float)
    u_applied = [math.nan] * nu          # the input applied over the previous step (none yet)
    u_before_first = 0.5 * (lo + hi)     # what the estimator's first prediction assumes was applied

    def measure(k: int, t_k: float) -> Measurement:
        out = plant.outputs()
        sig = plant_readings(plant)
        outputs = {name: float(out[name]) if name in out else float(sig[name]) for name in output_names}
        for name, u in zip(input_names, u_applied):
            sig[name] = u
        if sensors is not None:
            sig = sensors.read(sig, k, t_k)
        return Measurement(k=k, t_s=t_k, x=plant.x, outputs=outputs, signals=sig)

    def estimate(m: Measurement) -> tuple[Measurement, Any, float]:
        """The estimator stage: (the measurement the controller sees, the estimate, its wall time)."""
        e0 = time.perf_counter()
        sig = m.signals
        u_prev = np.array([sig.get(name, math.nan) for name in input_names], dtype=float)
        if not np.all(np.isfinite(u_prev)):
            u_prev = u_before_first if m.k == k0 and start is None else np.array(u_applied, dtype=float)
        est = estimator.update(m, u_prev)
        return (Measurement(k=m.k, t_s=m.t_s, x=np.asarray(est.x, dtype=float), outputs=m.outputs,
                            signals=m.signals, estimate=est), est, time.perf_counter() - e0)

    if events is not None:
        events.apply(plant, k0, t_first)
    m = measure(k0, t_first)
    if estimator is not None:
        estimator.reset(m)
    if start is not None and start.controller_state is not None and callable(getattr(controller, "set_state", None)):
        controller.set_state(start.controller_state)
    else:
        controller.reset(m if estimator is None else _prior(m, estimator))
    if supervisor is not None:
        supervisor.reset()

    declared = list(getattr(controller, "info_keys", ()) or ())
    if estimator is not None:
        declared += [key for key in ("t_est_s", *estimator.info_keys) if key not in declared]
    columns = recorder.begin(trajectory_columns(model, ref_names, declared), start_k=k0)
    # the recorder may keep info columns of an earlier part of a resumed run: record them too
    info_keys = [c[len(INFO_PREFIX):] for c in columns if c.startswith(INFO_PREFIX)]
    known_info = set(info_keys)
    known_meas = {c for c in columns if c.startswith(MEAS_PREFIX)}
    n_exec = max(0, k_stop - k0)
    t_dec = np.zeros(n_exec)
    t_pl = np.zeros(n_exec)
    t_tot = np.zeros(n_exec)
    lo_l, hi_l = lo.tolist(), hi.tolist()
    cmd_names = [name + "_cmd" for name in input_names]
    budget = settings.budget_s
    units = {v.name: v.unit for v in model.outputs}
    progress.start(n_steps=n, k_start=k0, k_stop=k_stop, t0_s=settings.t0_s, ts_s=ts,
                   power=(stem_unit(power)[0], units[power]),
                   band=(stem_unit(band)[0], units[band]) if band is not None else ("-", ""))
    misses = 0
    k = k_done = k0         # k_done: steps whose rows are recorded (the plant is at t_{k_done})
    advancing = False       # between plant.step and the recorded row: the state is t_{k+1}'s
    perf = time.perf_counter
    t0, ts_f = settings.t0_s, ts
    nan = math.nan
    interrupt = _InterruptFlag().install()
    try:
        for k in range(k0, k_stop):
            if stop is not None:
                stop()
            tic = perf()
            t_k = t0 + k * ts_f
            if k != k0:
                if events is not None:
                    events.apply(plant, k, t_k)
                m = measure(k, t_k)
            t_meas = perf() - tic  # reading the plant's state and outputs counts as plant time
            est_info, t_est = None, 0.0
            if estimator is not None:
                m_ctrl, est, t_est = estimate(m)
                est_info = est.info
            else:
                m_ctrl = m
            pv = Preview(t_s=t_k, dt_s=ts_f, signal=sig_grid[k:k + L],
                         references={name: a[k:k + L] for name, a in ref_grid.items()})
            d0 = perf()
            decision: Decision = controller.decide(m_ctrl, pv)
            d1 = perf()
            interrupt.check("the controller's decision")  # its solver may have swallowed it
            u = np.asarray(decision.u, dtype=float).reshape(-1)
            if u.shape != (nu,) or not math.isfinite(float(u.sum())):
                raise ControllerError(f"step {k} (t = {t_k:g} s): controller {controller.name!r} "
                                      f"returned u = {decision.u!r}; need {nu} finite numbers")
                # (the controller contract: a failed solve returns a fallback u, never NaN)
            cmd = u.tolist()
            applied = [min(max(c, a), b) for c, a, b in zip(cmd, lo_l, hi_l)] if clip else list(cmd)
            status = decision.status
            safe, event = False, ""
            if supervisor is not None:
                fb = status.is_fallback if isinstance(status, SolveStatus) else str(status).startswith("FALLBACK")
                held = ""
                failed = getattr(estimator, "failed", None) if estimator is not None else None
                if failed:   # an estimate that cannot be trusted: the safe law, until the end
                    held = supervisor.hold(m, f"estimator failed: {failed}")
                sv_u, event = supervisor.supervise(m, applied, fb)
                event = "; ".join(e for e in (held, event) if e)
                applied = [float(v) for v in sv_u]
                safe = supervisor.tripped
            advancing = True
            p0 = perf()
            plant.step(np.array(applied), ts_f)
            u_applied[:] = applied
            p1 = perf()
            dt_dec = d1 - d0
            missed = dt_dec > budget
            misses += missed
            info = decision.info
            if est_info is not None:
                info = {**info, "t_est_s": t_est, **est_info}
            if info and not known_info.issuperset(info):
                new = [key for key in info if key not in known_info]
                info_keys += new
                known_info.update(new)
                recorder.extend_columns([INFO_PREFIX + key for key in new])
            row = {"k": k, "t_s": t_k, "signal": sig_grid[k], **m.outputs,
                   "status": status.name if isinstance(status, SolveStatus) else str(status),
                   "reason": decision.reason,
                   "solve_time_s": float(decision.solve_time_s), "decide_time_s": dt_dec,
                   "deadline_missed": missed, "safe_mode": safe, "supervisor_event": event}
            for col, a in ref_cols:
                row[col] = a[k]
            row.update(zip(input_names, applied))
            row.update(zip(cmd_names, cmd))
            if m.x is not None:   # a plant exposing only measured signals has no state columns to fill
                row.update(zip(state_names, m.x.tolist()))
            if sensors is not None and m.signals:   # the imperfect readings the controller got
                new = [MEAS_PREFIX + name for name in m.signals if MEAS_PREFIX + name not in known_meas]
                if new:
                    known_meas.update(new)
                    recorder.extend_columns(new)
                for name, v in m.signals.items():
                    row[MEAS_PREFIX + name] = float(v)
            for key in info_keys:
                row[INFO_PREFIX + key] = _cell(info.get(key))
            recorder.record(row)
            k_done, advancing = k + 1, False
            progress.update(k, t_k, m.outputs[power], ref_power[k] if ref_power is not None else nan,
                            m.outputs[band] if band is not None else nan, dt_dec, missed)
            i = k - k0
            t_dec[i] = dt_dec
            t_pl[i] = (p1 - p0) + t_meas
            t_tot[i] = perf() - tic
            interrupt.check(f"step {k}")
        k = k_stop
    except BaseException as exc:
        interrupt.restore()
        _supervisor_metadata(recorder, supervisor, estimator)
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
    interrupt.restore()
    status_text = "complete" if k_stop == n else f"paused at step {k_stop}"
    tripped = supervisor.status_suffix() if supervisor is not None else None
    if tripped:   # a run whose plant left its safe region is not "complete" (see districtfr.cosim.loop.supervisor)
        status_text = f"tripped: {tripped}" if k_stop == n else f"{status_text}, tripped: {tripped}"
    _supervisor_metadata(recorder, supervisor, estimator)
    cp = _checkpoint(plant, controller, k_stop, settings.t_at(k_stop))
    recorder.finish(status_text, resume=cp)
    progress.finish(status_text)
    return RunResult(status=status_text, k_start=k0, k_end=k_stop, n_steps=n, checkpoint=cp,
                     deadline_misses=misses, timing=StepTiming(t_dec, t_pl, t_tot),
                     recorder=recorder, run_dir=getattr(recorder, "run_dir", None))


def _prior(m: Measurement, estimator) -> Measurement:
    """The first measurement as a controller warming up after an estimator's reset sees it: the state
    the estimator starts from (its prior), where it can say (``prior_state()``)."""
    x = estimator.prior_state() if callable(getattr(estimator, "prior_state", None)) else m.x
    return Measurement(k=m.k, t_s=m.t_s, x=None if x is None else np.asarray(x, dtype=float),
                       outputs=m.outputs, signals=m.signals)


def _supervisor_metadata(recorder, supervisor, estimator=None) -> None:
    if not isinstance(getattr(recorder, "metadata", None), dict):
        return
    if supervisor is not None:
        recorder.metadata["supervisor"] = supervisor.summary()
    if callable(getattr(estimator, "summary", None)):
        recorder.metadata["estimator"] = estimator.summary()


def check_sampling_time(controller, ts_s: float) -> None:
    """Refuse a controller built for another sampling period than the run's ``ts_s`` [s]: its
    discretization and preview would silently be wrong for the whole run. ``controller.ts_s`` None
    (or absent) means a memoryless law that works at any Ts."""
    c_ts = getattr(controller, "ts_s", None)
    if c_ts is not None and not same_sampling_time(c_ts, ts_s):
        raise SamplingTimeMismatch(f"controller {getattr(controller, 'name', '?')!r} was built for "
                                   f"Ts = {float(c_ts):g} s, the run samples every {float(ts_s):g} s")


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
