"""The two-site plant: its description (``PLANT``, :class:`districtfr.core.plant.PlantModel`: what the
loop, the recorder, the scenario parser, the FMU adapter, the supervisor and the metrics know of it)
and its simulation in Python (:class:`PythonPlant`: fixed-step RK4 over one communication step,
input held).

Accuracy of the Python plant (measured by ``tests/test_plant.py`` on the authors' 2,580-s open-loop
run): with the default sub-step of 0.01 s the global error is about 2e-8 in the worst state (halving the
sub-step changes the trajectory by 1.8e-8; successive halvings shrink the change 16-fold, RK4's order
4), far below the 1.3e-6 to which the model reproduces the authors' Simulink trajectory
(``cosim bench plant`` times the 2,580-s run). The sub-step must also stay below the RK4 stability
limit of the fastest modes (−20 1/s: h < 0.139 s).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from districtfr.core.clock import StepClock
from districtfr.core.contract import Constraints
from districtfr.core.model import Var
from districtfr.core.plant import OperatingPoint, Roles
from districtfr.core.schema import Field

from .equations import (
    DEFAULT_SUBSTEP_S,
    INPUT_NAMES,
    MAX_SUBSTEPS,
    NU,
    NX,
    STATE_DESCRIPTIONS,
    STATE_NAMES,
    outputs_function,
    zoh_step_function,
)
from .equilibrium import equilibrium
from .params import FRICTION_LAWS, TwoSiteParams, numeric_names
from .safety import SAFETY_FIELDS
from .sensors import INPUT_SIGNALS, MEASURED_SIGNALS

#: sub-step counts up to this are one unrolled, expanded function (fastest); larger ones loop
_UNROLL_MAX = 2_000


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

    @property
    def model(self) -> "TwoSitePlant":
        """The plant's description (``PLANT``)."""
        return PLANT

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


def _parameter_fields() -> tuple[Field, ...]:
    """One field per TwoSiteParams field (unit, positivity and doc from its own declaration); the
    default is None (not given: the model's own value)."""
    out = []
    for f in fields(TwoSiteParams):
        if f.name == "friction_law":
            out.append(Field(f.name, "str", None, choices=FRICTION_LAWS,
                             doc=f.metadata["description"] + " (default: the plant's)"))
        else:
            positive = f.metadata["positive"]
            out.append(Field(f.name, "float", None, unit=f.metadata["unit"], min=0.0 if positive else None,
                             min_exclusive=positive, doc=f"{f.metadata['description']} (default {f.default:g})"))
    return tuple(out)


class TwoSitePlant:
    """The paper's two-site benchmark: two gas-turbine CHP sites, a distribution line and a steam pipe
    between them, both tied to an infinite bus; 13 states, 2 inputs (the fuel references)."""

    name = "twosite"
    description = "two CHP sites (gas turbine, generator, boiler), a line and a steam pipe, an infinite bus"
    states = tuple(Var(n, "rad" if "[rad]" in d else "1", d) for n, d in zip(STATE_NAMES, STATE_DESCRIPTIONS))
    inputs = tuple(Var(n, "1", f"normalized fuel reference of GT{i + 1}", min=0.0, max=1.0)
                   for i, n in enumerate(INPUT_NAMES))
    outputs = (Var("y1_mw", "MW", "active power into the infinite bus (the paper's y1)"),
               Var("y2_mjps", "MJ/s", "heat transfer rate site 1 -> site 2 through the pipe (the paper's y2)"),
               Var("pressure_kpa", "kPa", "mean steam pressure (p1 + p2)/2 (the model's y3)"),
               Var("p1_kpa", "kPa", "steam pressure at site 1"),
               Var("p2_kpa", "kPa", "steam pressure at site 2"))
    #: the outputs an FMU of this plant computes itself (the others are read from its readings)
    interface_outputs = ("y1_mw", "y2_mjps", "pressure_kpa")
    readings = tuple(Var(s.name, s.unit, s.description) for s in MEASURED_SIGNALS)
    input_readings = tuple(Var(s.name, s.unit, s.description) for s in INPUT_SIGNALS)
    roles = Roles(power="y1_mw", setpoints=("y2_mjps",), bands=("pressure_kpa",), sites=("p1_kpa", "p2_kpa"),
                  flows=("y2_mjps",))
    #: axis labels of the run figures (the paper's symbols)
    plot_labels = {"y1_mw": "$y_1$ [MW]", "y2_mjps": "$y_2$ [MJ/s]", "pressure_kpa": "pressure [kPa]"}
    #: the paper's operating point: 5 MW nominal, ±2 MW of regulation, the 730–830 kPa supply band
    operating_point = OperatingPoint(nominal_mw=5.0, amplitude_mw=2.0, band_kpa=(730.0, 830.0))
    parameter_fields = _parameter_fields()
    safety_fields = SAFETY_FIELDS
    #: parameter fields that are modelling choices: the controller's model takes the plant's
    modelling_choices = ("friction_law",)
    #: the identifier of the plant's FMUs (fmus/TwoSiteDHC.fmu, …-fmi3.fmu, TwoSiteDHCMeasured.fmu)
    fmu_identifier = "TwoSiteDHC"

    @property
    def default_constraints(self) -> Constraints:
        """The operating limits of the paper: its supply band and the full input range."""
        return Constraints(self.operating_point.band_kpa, tuple(v.min for v in self.inputs),
                           tuple(v.max for v in self.inputs))

    def make_params(self, **values) -> TwoSiteParams:
        return TwoSiteParams(**values)

    def parameter_values(self, params: TwoSiteParams) -> dict[str, float]:
        return dict(zip(numeric_names(), params.vector()))

    def nominal(self, params: TwoSiteParams) -> tuple[np.ndarray, np.ndarray]:
        return equilibrium(P=params)

    def setpoint(self, output: str, params: TwoSiteParams, power_mw: float) -> float:
        """y2 on the equilibrium line of ``params`` at ``power_mw`` (1.687 MJ/s at 5 MW)."""
        if output != "y2_mjps":
            raise ValueError(f"{output!r} is not a set-point output of the two-site plant (y2_mjps)")
        from .equilibrium import equilibrium_heat_flow_mjps
        return equilibrium_heat_flow_mjps(power_mw / params.base_mw, params)

    def read(self, x, params: TwoSiteParams) -> dict[str, float]:
        from .sensors import _params_vector, _reader
        return _reader()(x, _params_vector(params))

    def state_from_readings(self, readings: Mapping[str, float], params: TwoSiteParams, default=None):
        from .sensors import state_from_readings
        return state_from_readings(readings, params, default=default)

    def python_plant(self, params: TwoSiteParams, *, substep_s: float | None = None) -> "PythonPlant":
        return PythonPlant(params, substep_s=DEFAULT_SUBSTEP_S if substep_s is None else substep_s)

    default_substep_s = DEFAULT_SUBSTEP_S

    def max_substep_s(self, params: TwoSiteParams) -> float:
        from .equilibrium import max_stable_rk4_step_s
        return max_stable_rk4_step_s(params)

    def fmu_spec(self, *, measured_only: bool = False):
        from .fmu import model
        return model(measured_only=measured_only)

    def safety(self, params, *, ts_s: float, band_kpa, u_min, u_max, settings: Mapping[str, Any]):
        from .safety import TwoSiteSafety
        return TwoSiteSafety(params, ts_s=ts_s, band_kpa=band_kpa, u_min=u_min, u_max=u_max, settings=settings)

    def deliverable_power_mw(self, params: TwoSiteParams, max_angle_rad: float) -> tuple[float, float]:
        """(low, high) [MW] of the power into the grid the district can hold in steady state with
        both rotor angles within ``max_angle_rad`` of the bus. In steady state each generator's
        electrical output equals its turbine's mechanical power (at most k_e,i at full fuel), and
        the grid receives their sum P_e10 + P_e20 (the tie's flow P_e12 cancels); the high end is
        the largest such sum over the angles (a two-variable maximization, solved once), the low
        end 0 (no-load fuel gives no mechanical power)."""
        import scipy.optimize

        lim = min(float(max_angle_rad), math.pi / 2)
        a = params.E1 * params.E0 * params.B10
        b = params.E2 * params.E0 * params.B20
        c = params.E1 * params.E2 * params.B12
        grid = lambda d: a * math.sin(d[0]) + b * math.sin(d[1])              # noqa: E731
        cons = [{"type": "ineq", "fun": lambda d: params.k_e1 - a * math.sin(d[0]) - c * math.sin(d[0] - d[1])},
                {"type": "ineq", "fun": lambda d: params.k_e2 - b * math.sin(d[1]) + c * math.sin(d[0] - d[1])}]
        best = 0.0
        for start in ((0.5 * lim, 0.5 * lim), (lim, 0.2 * lim), (0.2 * lim, lim)):
            r = scipy.optimize.minimize(lambda d: -grid(d), start, method="SLSQP", constraints=cons,
                                        bounds=[(-lim, lim), (-lim, lim)], options={"ftol": 1e-12})
            if r.success and all(g["fun"](r.x) >= -1e-9 for g in cons):
                best = max(best, grid(r.x))
        return 0.0, float(best * params.base_mw)

    def relief_set_kpa(self, params: TwoSiteParams) -> float | None:
        """The headers' safety-valve set pressure [kPa], or None for a plant without valves
        (``k_relief`` = 0, the paper's): above it a site vents heat (:mod:`.equations`)."""
        return float(params.p_relief) / 1e3 if params.k_relief > 0 else None

    def portrait_guides(self, params: TwoSiteParams, u_min, u_max) -> dict:
        """What the (y1 [MW], y2 [MJ/s]) portrait of a run draws beside it (paper Fig. 9): the
        equilibrium line, the input-limit lines for quasi-steady flows (each ``(a, b, c, label)``:
        a·y1 + b·y2 = c) and the points A (the nominal equilibrium) and, for a reduced limit
        u1_max < 1, B (where it meets the equilibrium line, when a synchronous equilibrium exists)."""
        from .equations import outputs_function
        from .equilibrium import equilibrium, equilibrium_at_input, equilibrium_line, input_limit_halfplanes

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
        return {"equilibrium_line": (eq.a, eq.b, eq.c, eq.label),
                "input_limit_lines": [(h.a, h.b, h.c, h.label) for h in lines], "points": points}

    def __repr__(self) -> str:
        return "districtfr.models.twosite.PLANT"


PLANT = TwoSitePlant()
