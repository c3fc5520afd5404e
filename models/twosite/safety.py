"""What the safety supervisor knows of the two-site plant: its safe region and its safe law.

The supervisor (:mod:`districtfr.cosim.loop.supervisor`) is generic; this module is the plant's part
of it (:class:`districtfr.core.plant.Safety`). The plant is outside its safe region on

* **loss of synchronism**: a generator's rotor angle beyond the static stability limit π/2 (the
  synchronizing power ∝ cos δ of its tie vanishes there) or its speed deviation beyond
  ``max_speed_dev_hz`` (scaled speed ω = t_e·dδ/dt, so f_dev = ω / (2π·t_e) [Hz]);
* **pressure far outside the band**: mean pressure below ``band[0] − pressure_margin_kpa`` or above
  ``band[1] + pressure_margin_kpa``;
* **steam-flow reversal**: the inter-site heat flow y2 against its nominal direction by more than
  ``reversal_tol_mjps``.

The **recovery region** is smaller: the pressure within the band shrunk by ``recover_margin_kpa``,
speed deviations below half the trip limit, rotor angles below the limit, y2 in its nominal direction.

The **safe law** (:class:`SafeLaw`) has two parts. While both generators are in step it is
u = u_eq − K·(x − x_eq), saturated to the input limits, with K the discrete LQR gain of the model
linearized at its nominal equilibrium (x_eq, u_eq) and discretized (ZOH) at Ts; the weights follow
Bryson's rule from the supervisor's own limits (each state weighted by 1/(its admissible deviation)²),
so nothing is hand tuned. The mean pressure is an integrator of the model under held inputs (the heat
balance does not depend on the pressure level), so the open-loop law would hold a pressure outside the
band there; the LQR brings it back.

Far from the nominal equilibrium the linearization says nothing about the plant: with a generator
slipping poles on a tie too weak for its power, or a reference beyond the district's capacity, the LQR
saturated both fuel valves open and the pressure rose without bound (0.66 kPa/s, measured). So while a
generator is off synchronous speed by more than the trip limit, once a site's pressure is more than
``margin_kpa`` outside the band (the supervisor's trip margin) and until every site is
``recover_margin_kpa`` back inside it, the law is the **heat balance** of each site, exact for any
electrical state: the fuel that makes each boiler's heat
equal its demand plus (site 1) or minus (site 2) the measured pipe flow, and moves both header
pressures alike so that their mean returns to the band's middle at the rate 1/``pressure_time_constant_s``
(the pipe's pressure drop between the sites is left as the flow sets it: pulling each site to the
middle would stop the flow), Q_i = q_L,i ± k_Q·U − t_h,i·(p̄ − p_mid)/τ, inverted through the turbine's static fuel map
(V = α + (1 − α)·u at rest, Q = q_h·(P_g + β)/(1 + β)). The electrical side is left to the grid:
with the mechanical power back near its balance, a slipping rotor is pulled back into step by the
tie (or, on a tie too weak to carry it, keeps slipping with the pressure held).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from districtfr.core.contract import TS_S
from districtfr.core.schema import Field

from .equations import NU, NX, rhs_function
from .equilibrium import equilibrium, equilibrium_heat_flow_mjps
from .params import TwoSiteParams, derived
from .sensors import state_from_readings

__all__ = ["SAFETY_FIELDS", "SafeLaw", "TwoSiteSafety"]

# state indices of districtfr.models.twosite.equations.STATE_NAMES
_DELTA, _OMEGA, _P, _U = (6, 8), (7, 9), (10, 11), 12

#: the supervisor settings this plant adds to the generic ones (``[supervisor]`` keys)
SAFETY_FIELDS = (
    Field("max_angle_rad", "float", math.pi / 2, unit="rad", min=0.0, min_exclusive=True, max=math.pi,
          doc="trip on a rotor angle beyond this (loss of synchronism)"),
    Field("max_speed_dev_hz", "float", 0.05, unit="Hz", min=0.0,
          doc="trip on a generator speed deviation above this"),
    Field("reversal_tol_mjps", "float", 0.05, unit="MJ/s", min=0.0,
          doc="trip on a steam-flow reversal beyond this"),
)
_DEFAULTS = {f.name: f.default for f in SAFETY_FIELDS}


def speed_dev_hz(x, params) -> np.ndarray:
    """Each generator's speed deviation [Hz] at state ``x``: f_dev = |ω| / (2π·t_e) (ω = t_e·dδ/dt)."""
    x = np.asarray(x, float)
    return np.abs(x[list(_OMEGA)]) / (2 * math.pi * np.array([params.t_e1, params.t_e2]))


class SafeLaw:
    """u = sat(u_eq − K·(x − x_eq)): the LQR state feedback of the model linearized at its nominal
    equilibrium, discretized at ``ts_s`` (zero-order hold, as the master applies inputs).

    Rotor-angle errors are wrapped to (−π, π] (the dynamics are 2π-periodic in δ, so a slipped pole
    is re-synchronized to the nearest equivalent equilibrium). Bryson weights: Q = diag(1/Δx²) with
    Δx the admissible deviations (pressure: half the band; angles: the stability limit minus the
    equilibrium angle; speeds: the trip limit; fuel states: the full input range; pipe velocity: its
    equilibrium value, i.e. no reversal), R = diag(1/Δu²) with Δu the input ranges.
    ``gain`` K (2, 13), ``closed_loop_radius`` the spectral radius of A_d − B_d·K (< 1).
    Far outside the band (``margin_kpa``, back at ``recover_margin_kpa`` inside) each site's heat
    balance instead (:meth:`heat_balance`, module docstring); the law keeps that mode between calls.
    """

    def __init__(self, params=None, *, ts_s: float = TS_S, band_kpa=(730.0, 830.0), u_min=(0.0, 0.0),
                 u_max=(1.0, 1.0), max_angle_rad: float = math.pi / 2, max_speed_dev_hz: float = 0.05,
                 margin_kpa: float = 15.0, recover_margin_kpa: float = 5.0) -> None:
        import casadi as ca
        import scipy.linalg

        self.params = params if params is not None else TwoSiteParams()
        D = derived(self.params)
        self._derived = D
        self._band = (float(band_kpa[0]), float(band_kpa[1]))
        self._margin_kpa, self._recover_kpa = float(margin_kpa), float(recover_margin_kpa)
        self._balancing = False
        self._max_speed_dev_hz = float(max_speed_dev_hz)
        #: steps on which the heat-balance law acted
        self.n_balance_steps = 0
        self.u_min, self.u_max = np.asarray(u_min, float), np.asarray(u_max, float)
        lo, hi = band_kpa
        mid_kpa = 0.5 * (lo + hi)
        self._p_mid = (mid_kpa * 1e3 - D.p_origin) / D.p_r
        self.x_eq, self.u_eq = (np.asarray(a, float) for a in equilibrium(mean_pressure_kpa=mid_kpa,
                                                                         P=self.params))
        f = rhs_function()
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        xdot = f(x, u, self.params.vector())
        jac = ca.Function("safe_law_linearization", [x, u], [ca.jacobian(xdot, x), ca.jacobian(xdot, u)])
        A, B = (np.asarray(m, float) for m in jac(self.x_eq, self.u_eq))
        # ZOH: expm([[A B] [0 0]]·Ts)
        n, m = A.shape[0], B.shape[1]
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:] = A, B
        E = scipy.linalg.expm(M * float(ts_s))
        Ad, Bd = E[:n, :n], E[:n, n:]
        dx = np.ones(n)
        dx[[0, 1, 2, 3, 4, 5]] = 1.0                         # fuel states: the input range
        for i in _DELTA:
            dx[i] = max(max_angle_rad - abs(self.x_eq[i]), 1e-3)
        for i, te in zip(_OMEGA, (self.params.t_e1, self.params.t_e2)):
            dx[i] = 2 * math.pi * te * max_speed_dev_hz
        dx[list(_P)] = 0.5 * (hi - lo) * 1e3 / D.p_r
        dx[_U] = max(abs(self.x_eq[_U]), 1e-3)
        Q = np.diag(1.0 / dx**2)
        R = np.diag(1.0 / np.maximum(self.u_max - self.u_min, 1e-6) ** 2)
        P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
        self.gain = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        self.A_d, self.B_d, self.Q, self.R = Ad, Bd, Q, R
        self.closed_loop_radius = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ self.gain))))
        # The mean pressure error the law acts on is limited (a reference governor): far from the
        # band the full error asks for a fuel swing whose electromechanical transient takes the
        # rotors out of synchronism (measured: from 40 kPa below the band). The limit is the
        # largest error whose *linear* closed-loop response, with that error held (as it is while
        # the limit is active), keeps the inputs inside their limits,
        # the speed deviations within half the trip limit and the rotor angles within half their
        # distance to the stability limit.
        e = np.zeros(n)
        e[list(_P)] = 1.0
        du_peak = np.zeros(m)
        w_peak = np.zeros(2)
        d_peak = np.zeros(2)
        Acl = Ad - Bd @ self.gain
        for _ in range(2000):
            du_peak = np.maximum(du_peak, np.abs(self.gain @ e))
            w_peak = np.maximum(w_peak, np.abs(e[list(_OMEGA)]))
            d_peak = np.maximum(d_peak, np.abs(e[list(_DELTA)]))
            e = Acl @ e
            e[list(_P)] += 1.0 - 0.5 * (e[_P[0]] + e[_P[1]])   # the error held at its limit
        headroom = np.minimum(self.u_eq - self.u_min, self.u_max - self.u_eq)
        w_lim = np.array([2 * math.pi * te * 0.5 * max_speed_dev_hz
                          for te in (self.params.t_e1, self.params.t_e2)])
        with np.errstate(divide="ignore"):
            d_lim = 0.5 * (max_angle_rad - np.abs(self.x_eq[list(_DELTA)]))
            # ½: the linear response underestimates the angle excursion on the sine characteristic
            # near π/2 (measured: with the full limit, synchronism lost from 100 kPa below the band)
            self.max_pressure_error = 0.5 * float(min(np.min(headroom / du_peak), np.min(w_lim / w_peak),
                                                np.min(d_lim / d_peak)))
        self.max_pressure_error_kpa = self.max_pressure_error * D.p_r / 1e3

    #: time constant of the heat-balance law's pressure return [s] (slow against the fuel lags,
    #: ≈ 0.5 s, so that their transient does not matter; fast against the minutes the band spans)
    pressure_time_constant_s = 60.0

    def balancing(self, x) -> bool:
        """Whether the heat-balance law acts at state ``x``: while a generator is off synchronous
        speed by more than the trip limit, with hysteresis on the site pressures (in beyond
        ``margin_kpa`` outside the band, out ``recover_margin_kpa`` inside it). With the generators
        in step the LQR acts, whose limited pressure error keeps them in step (the heat balance's
        faster fuel swing slipped a pole from 690 kPa, measured)."""
        x = np.asarray(x, float)
        p = (self._derived.p_origin + self._derived.p_r * x[list(_P)]) / 1e3
        lo, hi = self._band
        slipping = bool(np.any(speed_dev_hz(x, self.params) > self._max_speed_dev_hz))
        if not np.all(np.isfinite(p)):
            self._balancing = True
        elif self._balancing:
            self._balancing = slipping and not bool(np.all((p >= lo + self._recover_kpa)
                                                           & (p <= hi - self._recover_kpa)))
        else:
            self._balancing = slipping and bool(np.any((p < lo - self._margin_kpa) | (p > hi + self._margin_kpa)))
        return self._balancing

    def reset(self) -> None:
        self._balancing = False

    def heat_balance(self, x) -> np.ndarray:
        """The fuel of each site that balances its heat demand and the pipe flow and returns the mean
        header pressure to the band's middle (module docstring), saturated to the input limits."""
        x = np.asarray(x, float)
        P, D = self.params, self._derived
        qn = D.k_Q * x[_U]
        tau = self.pressure_time_constant_s
        err = 0.5 * (x[_P[0]] + x[_P[1]]) - self._p_mid
        u = np.empty(2)
        for i, (q_l, q_h, t_h, alpha, beta, sign) in enumerate((
                (D.q_L1, D.q_h1, D.t_h1, P.alpha1, P.beta1, 1.0),
                (D.q_L2, D.q_h2, D.t_h2, P.alpha2, P.beta2, -1.0))):
            q = q_l + sign * qn - t_h * err / tau
            pg = q * (1 + beta) / q_h - beta
            u[i] = (pg - alpha) / (1 - alpha)
        if not np.all(np.isfinite(u)):
            return self.u_eq.copy()
        return np.clip(u, self.u_min, self.u_max)

    def __call__(self, x) -> np.ndarray:
        if self.balancing(x):
            self.n_balance_steps += 1
            return self.heat_balance(x)
        e = np.asarray(x, float) - self.x_eq
        for i in _DELTA:
            e[i] = (e[i] + math.pi) % (2 * math.pi) - math.pi
        mean = 0.5 * (e[_P[0]] + e[_P[1]])
        lim = self.max_pressure_error
        if abs(mean) > lim:
            e[list(_P)] -= mean - math.copysign(lim, mean)
        return np.clip(self.u_eq - self.gain @ e, self.u_min, self.u_max)


class TwoSiteSafety:
    """The two-site plant's :class:`~districtfr.core.plant.Safety` (module docstring).

    ``settings``: the supervisor's settings by name (``pressure_margin_kpa``, ``recover_margin_kpa``
    and :data:`SAFETY_FIELDS`; missing ones take their defaults); ``band_kpa`` (lo, hi) or None (no
    pressure trip: a run without a pressure constraint is scored, not supervised, on it)."""

    def __init__(self, params=None, *, ts_s: float = TS_S, band_kpa=(730.0, 830.0), u_min=(0.0, 0.0),
                 u_max=(1.0, 1.0), settings: Mapping[str, Any] | None = None) -> None:
        s = {**_DEFAULTS, "pressure_margin_kpa": 15.0, "recover_margin_kpa": 5.0, **(settings or {})}
        self.params = params if params is not None else TwoSiteParams()
        self.band_kpa = tuple(band_kpa) if band_kpa is not None else None
        self.margin_kpa, self.recover_margin_kpa = float(s["pressure_margin_kpa"]), float(s["recover_margin_kpa"])
        self.max_angle_rad, self.max_speed_dev_hz = float(s["max_angle_rad"]), float(s["max_speed_dev_hz"])
        self.reversal_tol_mjps = float(s["reversal_tol_mjps"])
        self.law = SafeLaw(self.params, ts_s=ts_s, band_kpa=self.band_kpa or (730.0, 830.0), u_min=u_min,
                           u_max=u_max, max_angle_rad=self.max_angle_rad, max_speed_dev_hz=self.max_speed_dev_hz,
                           margin_kpa=self.margin_kpa, recover_margin_kpa=self.recover_margin_kpa)
        self.y2_nominal_mjps = equilibrium_heat_flow_mjps(1.0, self.params)
        self._x_missing = None

    def state(self, m) -> np.ndarray | None:
        """The state (13,) judged: the plant's own (``m.x``), else — a plant that exposes only
        measured signals — the static reconstruction from its readings
        (:func:`~districtfr.models.twosite.sensors.state_from_readings`: measured speeds, valve and
        fuel positions, pressures and steam velocity; rotor angles from the electrical powers, which
        only the stable branch explains, so there the speed limit is what detects a slipping pole),
        else None."""
        if m.x is not None:
            return np.asarray(m.x, float)
        sig = getattr(m, "signals", None)
        if not sig:
            return None
        if self._x_missing is None:     # what a missing reading stands for: solved once
            self._x_missing = np.asarray(equilibrium(P=self.params)[0], float)
        return state_from_readings(sig, self.params, default=self._x_missing)

    def trip_reason(self, m, x) -> str | None:
        x = np.full(NX, 0.0) if x is None else x        # neither state nor readings: outputs only
        f = speed_dev_hz(x, self.params)
        for i, di in enumerate(_DELTA):
            f_hz = float(f[i])
            if not math.isfinite(f_hz) or f_hz > self.max_speed_dev_hz:
                return (f"loss of synchronism: generator {i + 1} speed deviation {f_hz:.3g} Hz > "
                        f"{self.max_speed_dev_hz:g} Hz")
            if not math.isfinite(x[di]) or abs(x[di]) > self.max_angle_rad:
                return (f"loss of synchronism: generator {i + 1} rotor angle {x[di]:.3g} rad beyond "
                        f"{self.max_angle_rad:.3g} rad")
        p = float(m.pressure_kpa)
        lo, hi = self.band_kpa or (-math.inf, math.inf)
        if not math.isfinite(p) or p < lo - self.margin_kpa or p > hi + self.margin_kpa:
            return (f"pressure {p:.1f} kPa far outside the band {lo:g}–{hi:g} kPa "
                    f"(margin {self.margin_kpa:g} kPa)")
        y2 = float(m.y2_mjps)
        if not math.isfinite(y2) or y2 * math.copysign(1.0, self.y2_nominal_mjps) < -self.reversal_tol_mjps:
            return f"steam-flow reversal: inter-site heat flow {y2:.3g} MJ/s"
        return None

    def recovery_ok(self, m, x) -> bool:
        x = np.full(NX, 0.0) if x is None else x
        lo, hi = self.band_kpa or (-math.inf, math.inf)
        p = float(m.pressure_kpa)
        if not (lo + self.recover_margin_kpa <= p <= hi - self.recover_margin_kpa):
            return False
        f = speed_dev_hz(x, self.params)
        for i, di in enumerate(_DELTA):
            if f[i] > 0.5 * self.max_speed_dev_hz:
                return False
            if abs(x[di]) > self.max_angle_rad:
                return False
        return float(m.y2_mjps) * math.copysign(1.0, self.y2_nominal_mjps) > 0

    def safe_input(self, x) -> np.ndarray:
        law = self.law
        return law(x) if x is not None else np.clip(law.u_eq, law.u_min, law.u_max)

    def summary(self) -> dict:
        return {"type": "LQR at the nominal equilibrium (Bryson weights); each site's heat balance "
                        "while a site pressure is beyond the trip margin",
                "closed_loop_spectral_radius": self.law.closed_loop_radius,
                "heat_balance_steps": self.law.n_balance_steps}
