"""What stands between the plant and the controller in a real site: imperfect instruments, and a
plant whose parameters change during the run.

* :class:`SensorModel` — per-signal noise (absolute σ in the signal's unit, or relative to the
  reading), bias and quantization, from a seed: step k draws from ``numpy.random.default_rng((seed,
  k))``, so the same seed gives the same readings bit for bit, also across a pause and resume. And
  sensor *faults* from a start time ``fault_t_s`` to ``fault_end_s``: a bias step, a drift, a stuck
  reading (the last good value held), a dropout (no reading: NaN) and spikes.
* :class:`PlantEvents` — parameter changes of the true plant at given times: steps (``value``,
  ``delta`` or ``scale``), ramps (``ramp_s``) and time profiles read from a CSV; heat-demand changes
  (``Q_L1``, ``Q_L2``) are the common case. The plant must offer ``set_params(**changes)``.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True)
class SignalNoise:
    """One signal's imperfection: reading = round((v + bias + std·n + rel_std·|v|·n) / quantum)·quantum
    (n ~ N(0, 1), one draw per signal and step; ``quantum`` 0 = none). Units: the signal's."""

    std: float = 0.0
    rel_std: float = 0.0
    bias: float = 0.0
    quantum: float = 0.0
    #: the fault, active for fault_t_s <= t < fault_end_s (run time [s]):
    fault_t_s: float | None = None
    fault_end_s: float | None = None
    fault_bias: float = 0.0            # a step of this size [the signal's unit]
    fault_drift_per_s: float = 0.0     # plus a ramp from fault_t_s [unit/s]
    fault_stuck: bool = False          # the reading freezes at its last value before fault_t_s
    fault_dropout: bool = False        # no reading at all (NaN)
    fault_spike: float = 0.0           # a spike of this size every fault_spike_every_s
    fault_spike_every_s: float = 60.0

    @property
    def has_fault(self) -> bool:
        return self.fault_t_s is not None and bool(
            self.fault_bias or self.fault_drift_per_s or self.fault_stuck or self.fault_dropout or self.fault_spike)

    def sigma_at(self, value: float) -> float:
        """Total noise σ at a reading of ``value`` (quantization as a uniform error q/√12)."""
        return math.sqrt(self.std ** 2 + (self.rel_std * abs(value)) ** 2 + self.quantum ** 2 / 12.0)


class SensorModel:
    """Imperfect readings: ``read(signals, k)`` returns a new mapping (signals without an entry
    pass through unchanged). ``noise`` maps a signal name to :class:`SignalNoise`."""

    def __init__(self, noise: Mapping[str, SignalNoise], seed: int = 0) -> None:
        self.noise = dict(sorted(noise.items()))
        self.seed = int(seed)
        self._names = list(self.noise)
        self._last: dict[str, float] = {}      # each signal's last reading (what a stuck one holds)

    def read(self, signals: Mapping[str, float], k: int, t_s: float | None = None) -> dict[str, float]:
        """The readings at step ``k`` (run time ``t_s`` [s], needed for faults)."""
        out = dict(signals)
        if not self._names:
            return out
        draws = np.random.default_rng((self.seed, int(k) & 0x7FFFFFFF)).standard_normal(len(self._names))
        for name, n in zip(self._names, draws):
            if name not in out:
                continue
            sn = self.noise[name]
            v = float(out[name])
            r = v + sn.bias + (sn.std + sn.rel_std * abs(v)) * float(n)
            if sn.quantum > 0:
                r = round(r / sn.quantum) * sn.quantum
            if (t_s is not None and sn.fault_t_s is not None and sn.fault_t_s <= t_s
                    and (sn.fault_end_s is None or t_s < sn.fault_end_s)):
                r = self._faulty(name, sn, r, t_s)
            else:
                self._last[name] = r
            out[name] = r
        return out

    def _faulty(self, name: str, sn: SignalNoise, r: float, t_s: float) -> float:
        if sn.fault_dropout:
            return math.nan
        if sn.fault_stuck:
            return self._last.get(name, r)
        dt = t_s - sn.fault_t_s
        r += sn.fault_bias + sn.fault_drift_per_s * dt
        if sn.fault_spike and sn.fault_spike_every_s > 0:
            # one sample every period carries the spike (the first at the fault's start)
            if (dt % sn.fault_spike_every_s) < 1e-9 or sn.fault_spike_every_s - (dt % sn.fault_spike_every_s) < 1e-9:
                r += sn.fault_spike
        return r

    def describe(self) -> dict[str, Any]:
        return {"seed": self.seed, **{k: vars(v) for k, v in self.noise.items()}}


@dataclass(frozen=True)
class ParamEvent:
    """``param`` changes at ``t_s`` [s] to ``value``, or by ``delta``, or by the factor ``scale``
    (exactly one), linearly over ``ramp_s`` [s] (0: a step)."""

    param: str
    t_s: float
    value: float | None = None
    delta: float | None = None
    scale: float | None = None
    ramp_s: float = 0.0

    def target(self, base: float) -> float:
        if self.value is not None:
            return float(self.value)
        if self.delta is not None:
            return base + float(self.delta)
        return base * float(self.scale)


@dataclass(frozen=True)
class ParamProfile:
    """``param`` follows the CSV time profile (``t`` [s, run time], ``value``) sampled and held;
    before the first sample the base value stands."""

    param: str
    t: np.ndarray
    value: np.ndarray

    @classmethod
    def from_csv(cls, param: str, path: Path, column: str, time_column: str = "t_s") -> "ParamProfile":
        """Read ``time_column`` and ``column`` of a CSV with a header; errors name file and line."""
        ts, vs = [], []
        with open(path, newline="", encoding="utf-8") as fh:
            rd = csv.DictReader(fh)
            if rd.fieldnames is None or time_column not in rd.fieldnames or column not in rd.fieldnames:
                raise ValueError(f"{path}:1: need columns {time_column!r} and {column!r}, "
                                 f"found {rd.fieldnames}")
            for i, row in enumerate(rd, start=2):
                try:
                    t, v = float(row[time_column]), float(row[column])
                except (TypeError, ValueError):
                    raise ValueError(f"{path}:{i}: not a number in {time_column!r}/{column!r}: {row}") from None
                if not (math.isfinite(t) and math.isfinite(v)) or (ts and t <= ts[-1]):
                    raise ValueError(f"{path}:{i}: times must be finite and increasing, values finite")
                ts.append(t)
                vs.append(v)
        if not ts:
            raise ValueError(f"{path}: no samples")
        return cls(param, np.array(ts), np.array(vs))


class PlantEvents:
    """The true plant's parameters as functions of time; ``apply(plant, k, t_k)`` sets those that
    differ from what the plant has now (``plant.set_params``). ``base`` the parameters at the start
    (name -> value)."""

    def __init__(self, base: Mapping[str, float], events=(), profiles=(), tell=None) -> None:
        #: ``tell(changed)`` is called with every change the plant takes (``[disturbances] told``)
        self.tell = tell
        self.base = {k: float(v) for k, v in base.items()}
        self.events = sorted(events, key=lambda e: e.t_s)
        self.profiles = list(profiles)
        self.params = sorted({e.param for e in self.events} | {p.param for p in self.profiles})
        self._now: dict[str, float] = {}

    def values_at(self, t_s: float) -> dict[str, float]:
        out = {}
        for name in self.params:
            v = self.base[name]
            for p in self.profiles:
                if p.param == name:
                    i = int(np.searchsorted(p.t, t_s, side="right")) - 1
                    if i >= 0:
                        v = float(p.value[i])
            for e in self.events:
                if e.param != name or t_s < e.t_s:
                    continue
                tgt = e.target(v)
                if e.ramp_s > 0 and t_s < e.t_s + e.ramp_s:
                    v = v + (tgt - v) * (t_s - e.t_s) / e.ramp_s
                else:
                    v = tgt
            out[name] = v
        return out

    def apply(self, plant, k: int, t_k: float) -> None:
        vals = self.values_at(t_k)
        changed = {n: v for n, v in vals.items() if self._now.get(n) != v}
        if changed:
            plant.set_params(**changed)
            if self.tell is not None:
                self.tell(dict(changed))
            self._now.update(changed)
