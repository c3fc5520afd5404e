"""Communication time from an integer step count (FMPy's habit: ``t = t0 + k·dt``, never ``t += dt``)."""
from __future__ import annotations

__all__ = ["StepClock"]


class StepClock:
    """Communication time t = t_seg + k·dt from an integer step count while dt stays the same.

    A running sum would drift off the grid for steps like 0.1 s; a new step length starts a new
    segment at the current time. Shared by the Python plant and the FMU plant."""

    __slots__ = ("t_s", "_t_seg", "_k", "_dt")

    def __init__(self, t0_s: float = 0.0) -> None:
        self.reset(t0_s)

    def reset(self, t_s: float) -> None:
        self.t_s = self._t_seg = float(t_s)
        self._k, self._dt = 0, None

    def advance(self, dt_s: float) -> float:
        """The time after one more step of ``dt_s`` [s]."""
        if dt_s != self._dt:
            self._t_seg, self._k, self._dt = self.t_s, 0, dt_s
        self._k += 1
        self.t_s = self._t_seg + self._k * dt_s
        return self.t_s
