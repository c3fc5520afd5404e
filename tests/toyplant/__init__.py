"""A toy plant package, not the two-site one: one steam drum fired by one input.

It exists to show that the house takes any plant: the loop, the recorder, the scenario parser,
the supervisor, the metrics, the figures and the CLI read everything they need from :data:`PLANT`
(a :class:`districtfr.core.plant.PlantModel`), and nothing outside this package names it. A
scenario selects it by import path, ``[plant] model = "tests.toyplant:PLANT"``, and its controller
by ``[controller] type = "tests.toyplant:from_settings"``.

Physics (one state, exact in closed form, so a test can check the recorded run against it): the
drum pressure p [kPa] rises with the firing rate ``fuel`` ∈ [0, 1] and falls with the steam drawn
by the customers, ``dp/dt = gain_kpa_per_s · (fuel − load)``; the generator's power is
``power_mw = p_max_mw · fuel``. At ``fuel = load`` the pressure holds.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from districtfr.core.contract import Decision, Measurement, Preview, SolveStatus
from districtfr.core.model import Var
from districtfr.core.plant import OperatingPoint, Roles
from districtfr.core.schema import Field, parse_settings, setting

__all__ = ["PLANT", "ToyParams", "ToyPlant", "ToyFeedForward", "from_settings", "SETTINGS"]

NOMINAL_KPA = 780.0


@dataclass(frozen=True)
class ToyParams:
    """``p_max_mw`` power at full firing [MW]; ``gain_kpa_per_s`` pressure rate per unit of
    firing above the load [kPa/s]; ``load`` the customers' steam draw as a firing rate [-]."""

    p_max_mw: float = 10.0
    gain_kpa_per_s: float = 0.5
    load: float = 0.5

    def __post_init__(self) -> None:
        bad = [f"{f.name}={getattr(self, f.name)!r}" for f in dataclasses.fields(self)
               if not (isinstance(getattr(self, f.name), (int, float)) and math.isfinite(getattr(self, f.name))
                       and getattr(self, f.name) > 0)]
        if bad:
            raise ValueError("toy plant parameters must be positive numbers: " + ", ".join(bad))

    @property
    def base_mw(self) -> float:
        return self.p_max_mw


class ToyPlant:
    """The drum integrated exactly over each step (the input held)."""

    name = "python"

    def __init__(self, params: ToyParams | None = None) -> None:
        self.params = params or ToyParams()
        self.reset()

    @property
    def model(self):
        return PLANT

    def reset(self, x0=None, t0_s: float = 0.0) -> None:
        self._p = NOMINAL_KPA if x0 is None else float(np.asarray(x0, float).ravel()[0])
        self._t = float(t0_s)
        self._fuel = self.params.load

    @property
    def x(self) -> np.ndarray:
        return np.array([self._p])

    @property
    def t_s(self) -> float:
        return self._t

    def step(self, u, dt_s: float) -> np.ndarray:
        self._fuel = float(np.asarray(u, float).ravel()[0])
        self._p += self.params.gain_kpa_per_s * (self._fuel - self.params.load) * dt_s
        self._t += dt_s
        return self.x

    def outputs(self) -> dict[str, float]:
        return {"power_mw": self.params.p_max_mw * self._fuel, "drum_kpa": self._p}

    def set_params(self, **changes) -> None:
        self.params = dataclasses.replace(self.params, **changes)

    def get_state(self):
        return (self._t, self._p, self._fuel)

    def set_state(self, state) -> None:
        self._t, self._p, self._fuel = state

    def close(self) -> None:
        pass


class _DrumSafety:
    """Trips when the drum pressure leaves the band by more than the supervisor's margin; the safe
    law fires at the load (the pressure then holds); back in once inside by the recovery margin."""

    def __init__(self, params: ToyParams, band_kpa, settings: Mapping[str, Any]) -> None:
        self.params, self.band = params, band_kpa
        self.margin = float(settings["pressure_margin_kpa"])
        self.recover = float(settings["recover_margin_kpa"])

    def state(self, m):
        return m.x if m.x is not None else np.array([m.signals["drum_kpa"]])

    def trip_reason(self, m, x) -> str | None:
        if self.band is None:
            return None
        lo, hi = self.band
        p = float(x[0])
        if not lo - self.margin <= p <= hi + self.margin:
            return f"drum pressure {p:.1f} kPa outside {lo:g}–{hi:g} kPa by more than {self.margin:g} kPa"
        return None

    def recovery_ok(self, m, x) -> bool:
        lo, hi = self.band if self.band is not None else (-math.inf, math.inf)
        return lo + self.recover <= float(x[0]) <= hi - self.recover

    def safe_input(self, x) -> np.ndarray:
        return np.array([self.params.load])

    def summary(self) -> dict:
        return {"safe_law": "fire at the load", "band_kpa": self.band}


class _ToyDescription:
    name = "toy_drum"
    description = "one steam drum fired by one input (a test plant)"
    states = (Var("p", "kPa", "drum pressure"),)
    inputs = (Var("fuel", "1", "firing rate", min=0.0, max=1.0),)
    outputs = (Var("power_mw", "MW", "generator power"), Var("drum_kpa", "kPa", "drum pressure"))
    readings = (Var("drum_kpa", "kPa", "drum pressure gauge"),)
    roles = Roles(power="power_mw", bands=("drum_kpa",))
    operating_point = OperatingPoint(nominal_mw=5.0, amplitude_mw=1.0, band_kpa=(760.0, 800.0))
    parameter_fields = tuple(Field(f.name, "float", None, min=0.0, min_exclusive=True)
                             for f in dataclasses.fields(ToyParams))
    safety_fields = ()

    def make_params(self, **values) -> ToyParams:
        return ToyParams(**values)

    def parameter_values(self, params: ToyParams) -> dict[str, float]:
        return dataclasses.asdict(params)

    def nominal(self, params: ToyParams):
        return np.array([NOMINAL_KPA]), np.array([params.load])

    def setpoint(self, output: str, params, power_mw: float) -> float:
        raise ValueError(f"the toy plant has no set-point outputs ({output!r})")

    def read(self, x, params) -> dict[str, float]:
        return {"drum_kpa": float(x[0])}

    def state_from_readings(self, readings, params, default=None):
        return np.array([readings["drum_kpa"]])

    def python_plant(self, params, *, substep_s=None) -> ToyPlant:
        return ToyPlant(params)

    def max_substep_s(self, params) -> float:
        return math.inf

    def fmu_spec(self, *, measured_only: bool = False):
        raise NotImplementedError("the toy plant has no FMU")

    def safety(self, params, *, ts_s, band_kpa, u_min, u_max, settings):
        return _DrumSafety(params, band_kpa, settings)

    def __repr__(self) -> str:
        return "tests.toyplant:PLANT"


PLANT = _ToyDescription()


class ToyFeedForward:
    """fuel = power reference / p_max (open loop): the drum pressure integrates the reference's
    departures from the load."""

    name = "toy_feedforward"
    preview_length = 1
    ts_s = None
    reads_state = False

    def __init__(self, p_max_mw: float) -> None:
        self.p_max_mw = p_max_mw

    def reset(self, measurement: Measurement) -> None:
        pass

    def decide(self, measurement: Measurement, preview: Preview) -> Decision:
        t0 = time.perf_counter()
        u = np.array([preview.power_mw[0] / self.p_max_mw])
        return Decision(u=u, status=SolveStatus.OPEN_LOOP, solve_time_s=time.perf_counter() - t0,
                        info={"fuel_cmd": float(u[0])})


@dataclass(frozen=True)
class ToySettings:
    p_max_mw: float | None = setting(None, "float", min=0.0,
                                      doc="the law's power at full firing (default: the model's)")


SETTINGS = ToySettings


def from_settings(settings: dict, ctx) -> ToyFeedForward:
    st, problems = parse_settings(ToySettings, settings)
    if problems:
        raise ValueError("invalid toy settings: " + "; ".join(problems))
    return ToyFeedForward(st.p_max_mw if st.p_max_mw is not None else ctx.params.p_max_mw)
