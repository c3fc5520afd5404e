"""Pure-Python two-site plant: fixed-step RK4 over one communication step, input held (ZOH).

Accuracy (measured by ``tests/test_plant.py`` on the authors' 2,580-s open-loop run): with the
default sub-step of 0.01 s the global error is about 2e-8 in the worst state (halving the sub-step
changes the trajectory by 1.8e-8; successive halvings shrink the change 16-fold, RK4's order 4),
far below the 1.3e-6 to which the model reproduces the authors' Simulink trajectory
(``cosim bench plant`` times the 2,580-s run). The sub-step must also stay below the RK4
stability limit of the fastest modes (−20 1/s: h < 0.139 s).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .equations import NU, NX, STATE_NAMES, outputs_function, zoh_step_function
from .equilibrium import equilibrium
from .params import TwoSiteParams

DEFAULT_SUBSTEP_S = 0.01
#: most RK4 sub-steps in one communication step (the FMU enforces the same bound); more is a
#: mistyped sub-step (1e-9 s), not a finer simulation
MAX_SUBSTEPS = 10_000_000
#: sub-step counts up to this are one unrolled, expanded function (fastest); larger ones loop
_UNROLL_MAX = 2_000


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


@dataclass(frozen=True)
class PlantState:
    """A snapshot for pause/resume: time [s] and the 13 states (normalized units)."""

    t_s: float
    x: np.ndarray


def substeps(dt_s: float, substep_s: float) -> int:
    """Number of RK4 sub-steps for a communication step: the smallest n with dt/n ≤ substep.

    Raises ValueError beyond :data:`MAX_SUBSTEPS` (naming both numbers)."""
    n = math.ceil(dt_s / substep_s - 1e-9)
    if not n <= MAX_SUBSTEPS:
        raise ValueError(f"substep_s={substep_s!r} s would take {n:.3g} RK4 sub-steps for a step of "
                         f"{dt_s!r} s (at most {MAX_SUBSTEPS:,}); use a larger sub-step")
    return max(1, n)


class PythonPlant:
    """The plant behind the same protocol as the FMU plant (``districtfr.core.contract.Plant``).

    ``step(u, dt_s)`` advances ``dt_s`` seconds with ``u`` held; ``outputs()`` gives y1 [MW],
    y2 [MJ/s] and the mean pressure [kPa]. ``get_state``/``set_state`` pause and resume exactly.
    """

    name = "python"

    def __init__(self, params: TwoSiteParams | None = None, *, x0=None, t0_s: float = 0.0,
                 substep_s: float = DEFAULT_SUBSTEP_S) -> None:
        self.params = params if params is not None else TwoSiteParams()
        if not (isinstance(substep_s, (int, float)) and math.isfinite(substep_s) and substep_s > 0):
            raise ValueError(f"substep_s={substep_s!r} must be a positive number of seconds")
        self.substep_s = float(substep_s)
        self._p = np.array(self.params.vector())
        self._outputs = outputs_function()
        self.reset(x0, t0_s)

    def reset(self, x0=None, t0_s: float = 0.0) -> None:
        """Start at ``x0`` (default: the nominal equilibrium) at time ``t0_s``."""
        x = equilibrium(P=self.params)[0] if x0 is None else np.array(x0, dtype=float).ravel()
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            raise ValueError(f"initial state must be {NX} finite numbers, got {x!r}")
        self._x = x
        self._clock = StepClock(t0_s)

    @property
    def t_s(self) -> float:
        return self._clock.t_s

    @property
    def x(self) -> np.ndarray:
        return self._x.copy()

    def step(self, u, dt_s: float) -> np.ndarray:
        """Advance by ``dt_s`` [s] with inputs ``u`` (2,) held; returns the new state (13,)."""
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"step size dt_s={dt_s!r} must be a positive number of seconds")
        u = np.asarray(u, dtype=float).ravel()
        if u.shape != (NU,):
            raise ValueError(f"input must have {NU} entries, got {u!r}")
        if not np.all(np.isfinite(u)):
            bad = ", ".join(f"u{i + 1}={float(v)!r}" for i, v in enumerate(u) if not math.isfinite(v))
            raise ValueError(f"non-finite plant input: {bad}")
        n = substeps(dt_s, self.substep_s)
        step = zoh_step_function(n) if n <= _UNROLL_MAX else _looped_zoh(n)
        x = np.asarray(step(self._x, u, self._p, dt_s)).ravel()
        if not np.all(np.isfinite(x)):
            bad = ", ".join(STATE_NAMES[i] for i in np.flatnonzero(~np.isfinite(x)))
            raise FloatingPointError(f"plant state turned non-finite at t={self._clock.t_s + dt_s:g} s: {bad}")
        self._x = x
        self._clock.advance(dt_s)
        return x.copy()

    def outputs(self) -> dict[str, float]:
        """y1_mw, y2_mjps, pressure_kpa (physical) and y1_pu, y2, y3 (scaled) at the current state."""
        y, yp = self._outputs(self._x, self._p)
        y, yp = np.asarray(y).ravel(), np.asarray(yp).ravel()
        return {"y1_mw": yp[0], "y2_mjps": yp[1], "pressure_kpa": yp[2],
                "y1_pu": y[0], "y2": y[1], "y3": y[2]}

    def set_params(self, **changes) -> None:
        """Change physical parameters from now on (a disturbance: a heat-demand step, a new
        friction factor…); names and values as in :class:`TwoSiteParams`."""
        self.params = self.params.replace(**changes)
        self._p = np.array(self.params.vector())

    def get_state(self) -> PlantState:
        return PlantState(self._clock.t_s, self._x.copy())

    def set_state(self, state: PlantState) -> None:
        self._clock.reset(state.t_s)
        self._x = np.array(state.x, dtype=float)

    def close(self) -> None:
        """Nothing to release (the protocol's lifecycle end)."""


@functools.lru_cache(maxsize=8)
def _looped_zoh(n_sub: int):
    """``n_sub`` RK4 sub-steps as a loop (CasADi fold) instead of an unrolled graph; same arithmetic."""
    import casadi as ca

    from .equations import rk4_step_function
    step = rk4_step_function()
    x, u = ca.MX.sym("x", NX), ca.MX.sym("u", NU)
    p, dt = ca.MX.sym("p", step.size1_in(2)), ca.MX.sym("dt")
    # fold maps the non-accumulated inputs per iteration; CasADi repeats a single column
    return ca.Function(f"twosite_zoh_loop{n_sub}", [x, u, p, dt],
                       [step.fold(n_sub)(x, u, p, dt / n_sub)])


def simulate_inputs(u_seq, dt_s: float, x0=None, params: TwoSiteParams | None = None,
                    substep_s: float = DEFAULT_SUBSTEP_S) -> np.ndarray:
    """States at the communication instants (n+1, 13) for inputs ``u_seq`` (n, 2) held per step."""
    plant = PythonPlant(params, x0=x0, substep_s=substep_s)
    out = [plant.x]
    for u in np.asarray(u_seq, dtype=float):
        out.append(plant.step(u, dt_s))
    return np.array(out)
