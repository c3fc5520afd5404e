"""What a real two-site plant measures, in physical units, as functions of the model's state.

The instrument set of a real site (``MEASURED_SIGNALS``): the power into the grid and each
generator's electrical power, each generator's speed (as a frequency deviation), each gas
turbine's valve position and fuel flow, both site pressures, the pipe's steam velocity, plus the
derived heat flow and mean pressure the operator also reads. Not measured: the fuel signals after the
compressor-discharge lag (x3, x6) and the rotor angles (δ1, δ2).

:func:`measured_signals_function` is ``(x[13], p[n_p]) -> y[n_s]`` in that order: a plant evaluates
it with its *own* (true) parameters to produce readings; an estimator evaluates it with its model's
parameters to predict them. The applied inputs ``u1``, ``u2`` are measured too, but they are the
plant's inputs, not a function of the state.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca

from .equations import symbolic_model
from .params import Derived, numeric_names


@dataclass(frozen=True)
class Signal:
    """One measured signal: ``name`` (the key everywhere), ``unit``, ``description``."""

    name: str
    unit: str
    description: str


#: the default instrument set, in the order of :func:`measured_signals_function`'s output
MEASURED_SIGNALS: tuple[Signal, ...] = (
    Signal("y1_mw", "MW", "active power into the infinite bus"),
    Signal("y2_mjps", "MJ/s", "heat transfer rate site 1 -> site 2 through the pipe"),
    Signal("pressure_kpa", "kPa", "mean steam pressure (p1 + p2)/2"),
    Signal("pe1_mw", "MW", "generator 1 electrical power"),
    Signal("pe2_mw", "MW", "generator 2 electrical power"),
    Signal("f1_dev_hz", "Hz", "generator 1 speed deviation as a frequency, d(delta1)/dt / 2pi"),
    Signal("f2_dev_hz", "Hz", "generator 2 speed deviation as a frequency, d(delta2)/dt / 2pi"),
    Signal("valve1_pu", "1", "GT1 valve position (positioner output)"),
    Signal("valve2_pu", "1", "GT2 valve position (positioner output)"),
    Signal("fuel1_pu", "1", "GT1 fuel flow out of the fuel system"),
    Signal("fuel2_pu", "1", "GT2 fuel flow out of the fuel system"),
    Signal("p1_kpa", "kPa", "steam pressure at site 1"),
    Signal("p2_kpa", "kPa", "steam pressure at site 2"),
    Signal("steam_velocity_mps", "m/s", "steam velocity in the pipe"),
)
SIGNAL_NAMES = tuple(s.name for s in MEASURED_SIGNALS)
#: the applied inputs, measured as well (read back from the actuators)
INPUT_SIGNALS = (Signal("u1", "1", "GT1 fuel reference applied over the last step"),
                 Signal("u2", "1", "GT2 fuel reference applied over the last step"))
UNITS = {s.name: s.unit for s in MEASURED_SIGNALS + INPUT_SIGNALS}


def signal_expressions(x, p) -> ca.SX:
    """The measured signals (n_s,) as CasADi expressions of state ``x`` (13) and parameters ``p``."""
    P = {n: p[i] for i, n in enumerate(numeric_names())}
    D = Derived(P)
    d1, d2 = x[6], x[8]
    pe10 = P["E1"] * P["E0"] * P["B10"] * ca.sin(d1)
    pe20 = P["E2"] * P["E0"] * P["B20"] * ca.sin(d2)
    pe12 = P["E1"] * P["E2"] * P["B12"] * ca.sin(d1 - d2)
    mw = P["P_base"] / 1e6
    kpa = lambda ps: (D.p_origin + D.p_r * ps) / 1e3  # noqa: E731
    return ca.vertcat(
        # y1 as the model's output y_phys rounds it (× P_base, then / 1e6): the plant's recorded
        # output and the reading of it are then the same number, whichever FMU produced it
        (pe10 + pe20) * P["P_base"] / 1e6,
        D.k_Q * x[12] * D.q_unit_mjps,
        kpa((x[10] + x[11]) / 2),
        (pe10 + pe12) * mw,
        (pe20 - pe12) * mw,
        x[7] / (2 * math.pi * P["t_e1"]),
        x[9] / (2 * math.pi * P["t_e2"]),
        x[0], x[3], x[1], x[4],
        kpa(x[10]), kpa(x[11]),
        D.w_r * x[12],
    )


@functools.lru_cache(maxsize=None)
def measured_signals_function() -> ca.Function:
    """``twosite_sensors(x[13], p[n_p]) -> y[n_s]`` (order :data:`SIGNAL_NAMES`)."""
    m = symbolic_model()
    return ca.Function("twosite_sensors", [m.x, m.p], [signal_expressions(m.x, m.p)],
                       ["x", "p"], ["y"])


class _Reader:
    """:func:`measured_signals_function` on numpy buffers (a few µs a call)."""

    def __init__(self) -> None:
        from districtfr.core.native import BufferFunction

        self._f = BufferFunction(measured_signals_function())
        self.x, self.p = self._f.inputs

    def __call__(self, x, p) -> dict[str, float]:
        self.x[:] = x
        self.p[:] = p
        self._f.call()
        return dict(zip(SIGNAL_NAMES, self._f.outputs[0].tolist()))


@functools.lru_cache(maxsize=1)
def _reader() -> _Reader:
    return _Reader()


def plant_readings(plant) -> dict[str, float]:
    """The exact readings of ``plant`` at its current time, name -> value (physical units).

    A plant that measures for itself (an FMU exposing only its measured outputs) provides
    ``measured_signals() -> mapping``; otherwise (no such method, or it returns None: a plant that
    exposes its state) they are computed from the plant's internal state with the plant's *own*
    parameters (``plant.params``), i.e. what its instruments would read. A plant with neither gives
    no readings (an empty mapping)."""
    read = getattr(plant, "measured_signals", None)
    if callable(read):
        sig = read()
        if sig is not None:
            return dict(sig)
    params = getattr(plant, "params", None)
    if params is None or not hasattr(params, "vector") or plant.x is None:
        return {}
    return _reader()(plant.x, _params_vector(params))


_last_params: list = [None, None]   # (frozen parameter object, its vector)


def _params_vector(params):
    """``params.vector()``, kept for the last parameter object if its class is a frozen dataclass
    (as :class:`~districtfr.models.twosite.params.TwoSiteParams` is): building it costs ≈ 5 µs, a tenth of a
    plant step, and such parameters change only by replacing the object."""
    import numpy as np

    if _last_params[0] is params:
        return _last_params[1]
    vec = np.asarray(params.vector(), dtype=float)
    dc = getattr(type(params), "__dataclass_params__", None)
    if dc is not None and dc.frozen:
        _last_params[0], _last_params[1] = params, vec
    return vec


def state_from_readings(signals, params=None, default=None):
    """The state (13,) that the readings ``signals`` (name -> value in the units of
    :data:`UNITS`) imply in the units of ``params`` (a TwoSiteParams; default nominal), assuming a
    steady plant for what is not measured: the compressor-discharge lags equal the fuel flows, the
    rotor angles are the stable solution for the two electrical powers; a missing or non-finite
    reading takes the value of ``default`` (13,), by default the nominal equilibrium of ``params``
    (a caller reconstructing every step passes it once computed). A static reconstruction, no
    filter: the EKF starts from it and the safety supervisor acts on it for a plant that exposes no
    state."""
    import numpy as np

    from .equilibrium import _solve_angles, equilibrium
    from .params import TwoSiteParams, derived

    P = params if params is not None else TwoSiteParams()
    D = derived(P)
    x = np.array(equilibrium(P=P)[0] if default is None else default, dtype=float)

    def get(name):
        v = signals.get(name, math.nan)
        return float(v) if v is not None and math.isfinite(float(v)) else None

    for i, site in ((0, "1"), (3, "2")):
        v, f = get("valve" + site + "_pu"), get("fuel" + site + "_pu")
        if v is not None:
            x[i] = v
        if f is not None:
            x[i + 1] = x[i + 2] = f
    for i, site, te in ((7, "1", P.t_e1), (9, "2", P.t_e2)):
        f = get(f"f{site}_dev_hz")
        if f is not None:
            x[i] = f * 2 * math.pi * te
    for i, name in ((10, "p1_kpa"), (11, "p2_kpa")):
        p = get(name)
        if p is not None:
            x[i] = (p * 1e3 - D.p_origin) / D.p_r
    v = get("steam_velocity_mps")
    if v is not None:
        x[12] = v / D.w_r
    pe1, pe2 = get("pe1_mw"), get("pe2_mw")
    if pe1 is not None and pe2 is not None:
        try:
            x[6], x[8] = _solve_angles(pe1 / P.base_mw, pe2 / P.base_mw, P, guess=(x[6], x[8]))
        except ValueError:      # readings without a synchronous solution: keep the nominal angles
            pass
    return x
