"""Test doubles: faults injected from outside the code under test (no test hooks in the solvers).

* :class:`FaultyBackend` — stands in for an LTV-MPC QP back-end for one solve: ``"solver_failure"``
  answers as a solver that stopped without a usable solution; ``"stale"`` hands back the previous
  step's solution, as a back-end that did not take this step's data would (the plan verification
  must refuse it).
"""
from __future__ import annotations

import numpy as np

from districtfr.controllers.ltv_mpc.backends import RawSolution

__all__ = ["FaultyBackend", "inject"]


class FaultyBackend:
    """Wraps the problem's back-end; the next ``solve`` misbehaves as ``mode`` says, then the real
    back-end is put back (it keeps its name and whether its failures are retried on the direct path)."""

    def __init__(self, problem, mode: str) -> None:
        if mode not in ("solver_failure", "stale"):
            raise ValueError(f"unknown fault {mode!r}")
        self.problem, self.inner, self.mode = problem, problem.backend, mode
        self.name = self.inner.name
        self.retry_on_direct = self.inner.retry_on_direct
        self._last: RawSolution | None = None

    def remember(self) -> None:
        """Solve once for real and keep the answer (what a stale back-end would hand back next)."""
        self._last = self.inner.solve()

    def solve(self) -> RawSolution:
        self.problem.backend = self.inner          # one solve only
        if self.mode == "solver_failure":
            return RawSolution(False, False, None, "stopped (injected fault)", 1, np.nan, 0.0, 0.0, 0.0)
        if self._last is None:
            raise RuntimeError("a stale back-end needs a previous solution: call remember() first")
        return self._last


def inject(problem, mode: str) -> FaultyBackend:
    """Make the next solve of ``problem`` (an ``MPCProblem``, e.g. ``controller.qp``) fail as ``mode``
    says. For ``"stale"`` the back-end's answer to the *current* data is kept now, to be handed back
    at the next solve (after the caller has moved on to the next step's data)."""
    faulty = FaultyBackend(problem, mode)
    if mode == "stale":
        faulty.remember()
    problem.backend = faulty
    return faulty
