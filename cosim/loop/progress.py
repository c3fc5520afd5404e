"""A progress line on stderr for ``cosim run``: simulated time and live metrics.

::

    fig6 [#########.........]  47%  t = 1032/2400 s | y1 RMS 0.153 MW | pressure 781.2 kPa | decide 0.02 ms …

The line starts with the run's ``label`` (e.g. the scenario name, or a figure run's label), so
that the progress of the several runs of a figure can be told apart. y1 RMS is the root-mean-square
error of the power output against its reference over the steps so far with t ≥ 0 (the warm-up is
excluded, as in ``districtfr.cosim.metrics``); during the lead-in (t < 0) the line says ``lead-in``
instead; then the band output's last value, the decision times, the number of late decisions and
the time left. The names (y1, pressure) are the plant description's power and band outputs. On a
terminal the line is redrawn at most every ``interval_s``; elsewhere (logs, CI) a line is printed
at every 10 % of the run. The per-step cost is a few arithmetic operations, so the bar does not
slow the run down.
"""
from __future__ import annotations

import math
import sys
import time

__all__ = ["ProgressBar"]


class ProgressBar:
    """Implements the master's progress protocol: ``start(**info)``, ``update(...)``, ``finish(status)``."""

    def __init__(self, stream=None, *, label: str | None = None, interval_s: float = 0.2, width: int = 20) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.interval_s = float(interval_s)
        self.width = int(width)
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def start(self, *, n_steps: int, k_start: int = 0, k_stop: int | None = None, t0_s: float = 0.0,
              ts_s: float = 1.0, power: tuple[str, str] = ("y1", "MW"), band: tuple[str, str] = ("p", "kPa"),
              **_: object) -> None:
        """``power``, ``band``: (short name, unit) of the power output and of the band output the
        line shows (the plant description's roles; the master passes them)."""
        self.n, self.k0 = int(n_steps), int(k_start)
        self.power_name, self.power_unit = power
        self.band_name, self.band_unit = band
        self.k_stop = int(k_stop if k_stop is not None else n_steps)
        self.t0, self.ts = float(t0_s), float(ts_s)
        self.sq, self.cnt = 0.0, 0
        self.dec_max, self.dec_last, self.late = 0.0, 0.0, 0
        self.p_last, self.t_last = math.nan, self.t0
        self.wall0 = self._next = time.perf_counter()
        self._next_decile = 1
        self._k = self.k0
        self._drawn = False

    def update(self, k, t_s, y1_mw, y1_ref_mw, pressure_kpa, decide_s, missed) -> None:
        if t_s >= 0.0:
            e = y1_mw - y1_ref_mw
            self.sq += e * e
            self.cnt += 1
        if decide_s > self.dec_max:
            self.dec_max = decide_s
        self.dec_last = decide_s
        self.late += bool(missed)
        self.p_last, self.t_last, self._k = pressure_kpa, t_s, k + 1
        now = time.perf_counter()
        if self.tty:
            if now >= self._next:
                self._next = now + self.interval_s
                self._draw(now, end="")
        else:
            done = (self._k - self.k0) / max(1, self.k_stop - self.k0)
            if done * 10 >= self._next_decile:
                self._next_decile = int(done * 10) + 1
                self._draw(now, end="\n")

    def line(self, now: float | None = None) -> str:
        """The current progress line (without carriage return)."""
        now = time.perf_counter() if now is None else now
        frac = self._k / max(1, self.n)
        fill = int(round(frac * self.width))
        name = self.power_name
        rms = (f"{name} RMS {math.sqrt(self.sq / self.cnt):.3f} {self.power_unit}" if self.cnt
               else f"{name} RMS - (lead-in)")
        t_end = self.t0 + self.n * self.ts
        done = self._k - self.k0
        left = (now - self.wall0) / done * (self.k_stop - self._k) if done else math.nan
        left = f"{left:.0f} s left" if math.isfinite(left) else "- s left"
        head = f"{self.label} " if self.label else ""
        return (f"{head}[{'#' * fill}{'.' * (self.width - fill)}] {frac * 100:3.0f}%  "
                f"t = {self.t_last + self.ts:.0f}/{t_end:.0f} s | {rms} | "
                f"{self.band_name} {self.p_last:.1f} {self.band_unit} | "
                f"decide {self.dec_last * 1e3:.2f} ms (max {self.dec_max * 1e3:.2f}) | "
                f"{self.late} late | {left}")

    def _draw(self, now: float, end: str) -> None:
        text = self.line(now)
        if self.tty:
            self.stream.write("\r" + text + "\x1b[K" + end)
        else:
            self.stream.write(text + end)
        self.stream.flush()
        self._drawn = True

    def finish(self, status: str) -> None:
        if self.tty:
            self._draw(time.perf_counter(), end="\n")
        elif not self._drawn or status != "complete":
            self._draw(time.perf_counter(), end="\n")
        if status != "complete":
            self.stream.write(f"{self.label + ': ' if self.label else ''}run {status}\n")
            self.stream.flush()
