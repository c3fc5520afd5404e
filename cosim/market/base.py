"""The market seam: what a regulation market is to the rest of the project, and the markets by name.

A market (:class:`Market`) loads its signal, scores a run's response to it and settles the credits it
earns; the loop's reference is the same for every market (:class:`RegulationReference`: the power
output follows ``nominal + amplitude · signal``, the set-point outputs their constants). A scenario
names its market as ``[signal] market = "pjm_regd"`` (a key of :data:`MARKETS`) or by an import
path of its own (``"my_package.my_market:MARKET"``); a new market is one module and one line here.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from districtfr.cosim.market.signal import MarketSignal

__all__ = ["Market", "MARKETS", "DEFAULT_MARKET", "market", "RegulationReference"]

MARKETS = {
    "pjm_regd": "districtfr.cosim.market.pjm:MARKET",
}
DEFAULT_MARKET = "pjm_regd"


@runtime_checkable
class Market(Protocol):
    """A regulation market.

    ``name`` the registry name; ``key`` the prefix of its metrics (``pjm`` → ``pjm_composite``);
    ``signal_column`` the default column of its signal files; ``score_keys`` the metric names of
    :meth:`score` (without the prefix), ``qualifying_score`` the composite it requires."""

    name: str
    key: str
    signal_column: str
    score_keys: tuple[str, ...]
    qualifying_score: float

    def load_signal(self, path, *, column: str | None = None) -> MarketSignal:
        """The signal of a file (errors name the file and line)."""

    def score(self, signal: np.ndarray, response: np.ndarray, dt_s: float, *, t0_s: float = 0.0) -> dict:
        """The performance score of a normalized ``response`` to ``signal`` (same grid of step
        ``dt_s``): at least the :attr:`score_keys`, ``n_windows``, and per-hour ``hour_start_s`` and
        ``hourly_composite``. ValueError when the data are too short to score."""

    def settle(self, capacity_mw: float, hourly_score, prices, *, hours=None, **assumptions) -> dict:
        """The credits [$] of ``capacity_mw`` offered over hours with these scores and ``prices``:
        at least ``total_usd`` and ``unpriced_hours``."""

    def load_prices(self, path) -> Any:
        """The price table of a file (errors name the file and line)."""


def market(name: str = DEFAULT_MARKET) -> Market:
    """The market named ``name`` (a key of :data:`MARKETS`, or ``"module:attribute"``)."""
    ref = MARKETS.get(name, name)
    mod, sep, attr = str(ref).partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"unknown market {name!r} (one of {', '.join(sorted(MARKETS))}, or \"module:attribute\")")
    try:
        return getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"market {name!r}: {exc}") from None


@dataclass(frozen=True)
class RegulationReference:
    """The references of a regulation run, for any market and plant.

    ``signal(t) = 0`` for t < 0 (warm-up, reference held at nominal), else the signal's sample-and-hold
    value at signal time ``signal.t_s[0] + start_offset_s + t`` (last sample held past the end: the
    paper's authors fall back to nominal instead; holding avoids an artificial step when a preview
    reaches past the data). ``power_output`` follows ``nominal_mw + amplitude_mw · signal`` [MW];
    every output of ``setpoints`` (name → value in its unit) is held constant. ``power_limits_mw``
    (low, high) caps the power reference there (what the plant can deliver: the market's request
    beyond it is still what the score judges, from the signal).
    """

    signal: MarketSignal
    power_output: str
    nominal_mw: float
    amplitude_mw: float
    setpoints: Mapping[str, float] = field(default_factory=dict)
    start_offset_s: float = 0.0
    power_limits_mw: tuple[float, float] | None = None

    def requested_mw(self, t_s) -> np.ndarray:
        """The market's power request ``nominal_mw + amplitude_mw · signal`` [MW] at run times ``t_s``,
        before any cap."""
        return self.nominal_mw + self.amplitude_mw * self.signal_at(t_s)

    @property
    def names(self) -> tuple[str, ...]:
        """The outputs this reference gives values for: the power output, then the set-points."""
        return (self.power_output, *self.setpoints)

    def signal_at(self, t_s) -> np.ndarray:
        """The normalized signal [-] at run times ``t_s`` (0 before run time 0)."""
        t = np.asarray(t_s, dtype=float)
        inside = self.signal.value_at(float(self.signal.t_s[0]) + self.start_offset_s + t)
        return np.where(t < 0.0, 0.0, np.asarray(inside, dtype=float))

    def sample(self, t_s) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """(signal [-], {output: reference}) at run times ``t_s`` (n,) [s]."""
        s = self.signal_at(t_s)
        power = self.nominal_mw + self.amplitude_mw * s
        if self.power_limits_mw is not None:
            power = np.clip(power, *self.power_limits_mw)
        refs = {self.power_output: power}
        for name, value in self.setpoints.items():
            refs[name] = np.full(s.shape, float(value))
        return s, refs
