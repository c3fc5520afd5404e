"""The estimator's own health: bad readings rejected, faulty sensors isolated, a diverged filter
restarted — and said, every time.

A Kalman filter trusts its readings and its model. When either is wrong beyond what its noise
covariances allow, it fails quietly: a 1e6-kPa reading drags the estimate to NaN, a biased or stuck
sensor is taken for a change of the plant. :class:`EstimatorHealth` watches each step's normalized
innovations z_i = ν_i / √S_ii (what the filter expected of each reading):

* **gate** — a reading with |z_i| > ``gate_sigma`` is not used this step (the step is redone
  without it): a spike or a wild value never reaches the estimate. Faults are taken one or two at a
  time: with more than ``gate_max`` readings beyond the gate at once the estimate is off, not the
  sensors, and all are used; no gating during the first ``warmup_steps`` after a (re)start. Once a
  reading has been rejected on ``doubt_after`` consecutive steps the filter asks whether *it* is off
  instead: the step is redone with the covariance of the steam network's states and of the offsets
  widened ``doubt_factor`` times; if every reading is then within the gate, a change of the plant the
  filter was not told of (an untold heat-demand step moves the pipe's steam velocity first) explains
  them, and they are used ("doubt" event) — otherwise the readings beyond the gate are left out as
  before (a 1e6-kPa value or a spike is far beyond even the widened gate). Only while no sensor is
  isolated: without redundancy the filter cannot tell a change of the plant from its missing reading;
* **isolate** — a sensor rejected on ``isolate_after`` consecutive steps, or **stuck** (its reading
  repeated exactly for ``stuck_steps`` steps while another sensor's reading moved by more than
  ``stuck_move_sigma`` of that sensor's noise σ — the plant is not at rest — and the filter came to
  disagree with it, by more than ``stuck_z`` of its innovation's σ at some step of the run: a valve
  at its limit reads the same value exactly, and rightly, as the filter expects), or **missing** (no
  reading) for ``isolate_after`` steps, is dropped from the filter for the rest of the run if the
  remaining sensors can still tell the plant (the filter's ``spare``, which may freeze offsets only
  that sensor revealed); otherwise the estimator is **failed**;
* **guard** — an estimate or covariance that is not finite, a negative variance or one beyond
  ``var_max_factor`` times its prior: the filter is re-initialized from the readings; more than
  ``max_resets`` re-initializations within ``reset_window_steps`` steps fail the estimator.

A failed estimator cannot be trusted to control on: the loop's supervisor trips to the plant's safe
law (:meth:`districtfr.cosim.loop.supervisor.Supervisor.hold`). Every rejection, isolation,
re-initialization and failure is an event with its step, time, sensor and cause.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["HealthSettings", "EstimatorHealth", "HealthEvent"]


@dataclass(frozen=True)
class HealthSettings:
    gate_sigma: float = 8.0
    #: at most this many readings are gated in one step: more beyond the gate at once means the
    #: estimate is off (a start far from the plant, an untold change), not the sensors (single faults)
    gate_max: int = 2
    #: no gating for this many steps after a (re-)initialization, while the filter converges
    warmup_steps: int = 15
    isolate_after: int = 10
    stuck_steps: int = 15
    stuck_move_sigma: float = 5.0
    #: a repeated reading is stuck only if the filter disagreed with it by more than this at some
    #: step of the run (|innovation| / its σ): a noise-free reading the filter predicts exactly (a
    #: valve at its limit, |z| ≈ 1e-8) stays far below it, a frozen sensor on a moving plant passes
    #: it within a few steps (3 σ delayed a stuck p1's isolation by 14 s, enough to slip a pole)
    stuck_z: float = 1.0
    #: the pre-step covariance is widened this many times to test "the estimate is off, not the
    #: reading" (σ × 10) once a reading has been rejected on ``doubt_after`` consecutive steps
    doubt_factor: float = 100.0
    doubt_after: int = 3
    var_max_factor: float = 1e8
    max_resets: int = 3
    reset_window_steps: int = 300


@dataclass
class HealthEvent:
    k: int
    t_s: float
    kind: str        # "rejected" | "doubt" | "isolated" | "missing" | "reset" | "failed"
    sensor: str
    cause: str


@dataclass
class EstimatorHealth:
    """Per-sensor bookkeeping of the checks in the module docstring; ``sensors`` the filter's
    reading names, ``noise_std`` (m,) their assumed σ."""

    sensors: tuple[str, ...]
    noise_std: np.ndarray
    settings: HealthSettings = field(default_factory=HealthSettings)
    events: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.m = len(self.sensors)
        self.reset()

    def reset(self) -> None:
        self.isolated = np.zeros(self.m, dtype=bool)
        self.failed: str | None = None
        self._rejected_run = np.zeros(self.m, dtype=int)
        self._missing_run = np.zeros(self.m, dtype=int)
        self._stuck_run = np.zeros(self.m, dtype=int)
        self._prev_y = np.full(self.m, np.nan)
        self._resets: list[int] = []
        self._missing_said = np.zeros(self.m, dtype=bool)
        self._hist: list[np.ndarray] = []
        self._z_hist: list[np.ndarray] = []
        self.events = []
        self.step_notes: list[str] = []

    def event(self, k, t_s, kind, sensor, cause) -> None:
        self.events.append(HealthEvent(int(k), float(t_s), kind, sensor, cause))
        self.step_notes.append(f"{kind} {sensor}: {cause}" if sensor else f"{kind}: {cause}")

    def gate(self, innovation: np.ndarray, s_diag: np.ndarray,
             steps_since_reset: int = 10**9) -> tuple[np.ndarray, np.ndarray]:
        """(the readings to drop this step (m,) bool, |z| (m,)): finite and beyond ``gate_sigma``,
        unless the filter is still warming up or more than ``gate_max`` readings are beyond it at once."""
        s = self.settings
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.abs(innovation) / np.sqrt(s_diag)
        out = np.isfinite(innovation) & ~(z <= s.gate_sigma)
        if steps_since_reset < s.warmup_steps or out.sum() > s.gate_max:
            out[:] = False
        return out, z

    def persistent(self, rejected: np.ndarray) -> bool:
        """Whether a reading rejected now was rejected on the ``doubt_after`` − 1 steps before (a
        single outlier is left out; a disagreement that persists asks whether the plant changed)."""
        return bool(np.any(rejected & (self._rejected_run >= self.settings.doubt_after - 1)))

    def after_step(self, k: int, t_s: float, y: np.ndarray, rejected: np.ndarray,
                   innovation_z: np.ndarray, spare) -> list[int]:
        """Update the counters with step k's readings ``y`` (m,) and the ones ``rejected`` by the
        gate; returns the sensors isolated now (already marked), failing the estimator where one
        cannot be spared. ``spare(dropped (m,) bool)`` is the filter's: None if it can go on
        without those sensors, else why not. Runs every step: vector counters, and a loop over
        sensors only where a counter has reached its limit."""
        s = self.settings
        live = ~self.isolated
        finite = np.isfinite(y)
        missing = ~finite & live
        self._missing_run = np.where(missing, self._missing_run + 1, 0)
        self._rejected_run = np.where(rejected & live, self._rejected_run + 1, 0)
        self._stuck_run = np.where(finite & (y == self._prev_y), self._stuck_run + 1, 0)
        self._prev_y = y.copy()
        self._hist.append(self._prev_y)
        self._z_hist.append(np.asarray(innovation_z, float))
        if len(self._hist) > s.stuck_steps + 1:
            del self._hist[0]
            del self._z_hist[0]
        for i in np.flatnonzero(self._rejected_run == 1):
            self.event(k, t_s, "rejected", self.sensors[i],
                       f"reading {y[i]:.6g} is {innovation_z[i]:.1f} σ from the filter's prediction")
        stuck = live & (self._stuck_run >= s.stuck_steps)
        span = None
        if stuck.any():   # repeats are a fault only while another reading moves (not at rest)
            span = self._span()
            movers = live & (span / self.noise_std > s.stuck_move_sigma)
            stuck &= (movers.sum() - movers) > 0
            # and the filter came to disagree with it (NaN: no innovation, no disagreement)
            stuck &= np.fmax.reduce(np.array(self._z_hist), axis=0) > s.stuck_z
        due = stuck | (live & ((self._rejected_run >= s.isolate_after) | (self._missing_run >= s.isolate_after)))
        newly: list[int] = []
        for i in np.flatnonzero(due):
            cause = None
            if self._rejected_run[i] >= s.isolate_after:
                cause = (f"rejected on {self._rejected_run[i]} consecutive steps (a bias, a drift or a "
                         f"wrong reading)")
            elif stuck[i] and (moved := self._others_moved(i, span)):
                cause = (f"the same reading {y[i]:.6g} for {self._stuck_run[i] + 1} steps while "
                         f"{moved} moved (stuck)")
            elif self._missing_run[i] >= s.isolate_after:
                if not self._missing_said[i]:
                    self._missing_said[i] = True
                    self.event(k, t_s, "missing", self.sensors[i],
                               f"no reading for {self._missing_run[i]} steps (dropout)")
                    why = spare(self.isolated | missing)
                    if why is not None:
                        self._fail(k, t_s, self.sensors[i], f"without its readings {why}")
                continue
            if cause is None:
                continue
            why = spare(self.isolated | (np.arange(self.m) == i))
            if why is None:
                self.isolated[i] = True
                newly.append(int(i))
                self.event(k, t_s, "isolated", self.sensors[i], cause + "; dropped from the filter")
            else:
                self._fail(k, t_s, self.sensors[i], f"{cause}; without it {why}")
        if not missing.any():
            self._missing_said[:] = False
        return newly

    def _others_moved(self, i: int, span: np.ndarray) -> str | None:
        """A sensor other than ``i`` whose reading moved by more than ``stuck_move_sigma`` of its σ
        over the stuck run (``span`` (m,): each reading's range over it; the plant is not at rest,
        so an exact repeat is a frozen sensor): the one that moved most, in its σ."""
        ratio = span / self.noise_std
        ok = ~self.isolated & (ratio > self.settings.stuck_move_sigma)   # NaN: not moved
        ok[i] = False
        if not ok.any():
            return None
        j = int(np.argmax(np.where(ok, ratio, -np.inf)))
        return f"{self.sensors[j]} ({span[j]:.3g})"

    def _span(self) -> np.ndarray:
        """Each reading's range over the last ``stuck_steps`` + 1 steps, missing readings ignored
        (fmax/fmin skip NaN; a sensor with none at all gives NaN, which moved nowhere)."""
        h = np.array(self._hist)
        return np.fmax.reduce(h, axis=0) - np.fmin.reduce(h, axis=0)

    def diverged(self, x: np.ndarray, P: np.ndarray, prior_var: np.ndarray) -> str | None:
        """Why the filter's state is unusable, or None."""
        d = P.diagonal()
        # every step: one sum catches any NaN or inf, two reductions the variances' bounds
        if math.isfinite(float(x.sum() + P.sum())) and d.min() >= 0.0 and \
                (d <= self.settings.var_max_factor * prior_var).all():
            return None
        if not np.all(np.isfinite(x)):
            return "non-finite estimate"
        d = np.diag(P)
        if not np.all(np.isfinite(P)):
            return "non-finite covariance"
        if np.any(d < 0):
            return "negative variance"
        over = d > self.settings.var_max_factor * prior_var
        if np.any(over):
            return f"variance {float(np.max(d / prior_var)):.3g} × its prior"
        return None

    def note_reset(self, k: int, t_s: float, cause: str) -> None:
        s = self.settings
        self._resets = [r for r in self._resets if k - r < s.reset_window_steps] + [int(k)]
        self.event(k, t_s, "reset", "", f"{cause}: re-initialized from the readings")
        if len(self._resets) > s.max_resets:
            self._fail(k, t_s, "", f"{len(self._resets)} re-initializations within "
                                   f"{s.reset_window_steps} steps")

    def _fail(self, k, t_s, sensor, cause) -> None:
        if self.failed is None:
            self.failed = f"{sensor + ': ' if sensor else ''}{cause}"
            self.event(k, t_s, "failed", sensor, cause)

    def summary(self) -> dict:
        return {"settings": asdict(self.settings), "failed": self.failed,
                "isolated": [s for s, i in zip(self.sensors, self.isolated) if i],
                "events": [asdict(e) for e in self.events]}

