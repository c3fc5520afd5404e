"""The safety supervisor: between the controller's decision and the plant (measure → decide →
supervise → apply), independent of the controller.

It watches the plant's state — or, for a plant that exposes only measured signals, the state its
readings imply (no filter, no controller in between) — at every step and *trips* when the plant
leaves its safe region:

* **loss of synchronism**: a generator's rotor angle beyond the static stability limit π/2 (the
  synchronizing power ∝ cos δ of its tie vanishes there) or its speed deviation beyond
  ``max_speed_dev_hz`` (scaled speed ω = t_e·dδ/dt, so f_dev = ω / (2π·t_e) [Hz]);
* **pressure far outside the band**: mean pressure below ``band[0] − pressure_margin_kpa`` or above
  ``band[1] + pressure_margin_kpa``;
* **steam-flow reversal**: the inter-site heat flow y2 against its nominal direction by more than
  ``reversal_tol_mjps``;
* **input chattering**: at least ``chatter_flips`` reversals of an applied input, each a jump of
  more than ``chatter_jump`` of the input range, within the last ``chatter_window`` steps.

On a trip the plant is handed to the **safe law** (:class:`SafeLaw`): u = u_eq − K·(x − x_eq),
saturated to the input limits, with K the discrete LQR gain of the model linearized at its nominal
equilibrium (x_eq, u_eq) and discretized (ZOH) at Ts; the weights follow Bryson's rule from the
supervisor's own limits (each state weighted by 1/(its admissible deviation)²), so nothing is hand
tuned. The mean pressure is an integrator of the model under held inputs (the heat balance does not
depend on the pressure level), so the open-loop law would hold a pressure outside the band there;
the LQR brings it back.

**Recovery** (with hysteresis): the controller keeps deciding while tripped (its plans are not
applied); control returns to it when, for ``recover_steps`` consecutive steps, the plant is inside
the recovery region — pressure within the band shrunk by ``recover_margin_kpa``, speed deviations
below half the trip limit, rotor angles below the limit — and the controller's decision was not a
fallback and its commands (not applied) did not chatter.

Every trip and recovery is an event (:attr:`Supervisor.events`) and is written into the trajectory
(columns ``safe_mode`` and ``supervisor_event``) and the run's metadata (``supervisor``); a
controller whose fallback rate over the last ``fallback_window`` steps passes ``fallback_rate`` is
an event as well (once per crossing). A run that tripped ends with status ``"tripped …"`` and the
command exits with :data:`EXIT_TRIPPED`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from districtfr.core.contract import PRESSURE_BAND_KPA, TS_S

__all__ = ["SupervisorSettings", "SafeLaw", "Supervisor", "EXIT_TRIPPED", "SAFE_MODE_COLUMNS"]

#: exit code of ``cosim run`` for a run during which the supervisor tripped at least once
EXIT_TRIPPED = 3

#: trajectory columns written by the master for the supervisor
SAFE_MODE_COLUMNS = ("safe_mode", "supervisor_event")

# state indices of districtfr.models.twosite.equations.STATE_NAMES
_DELTA, _OMEGA, _P, _U = (6, 8), (7, 9), (10, 11), 12


@dataclass(frozen=True)
class SupervisorSettings:
    """Limits of the supervisor (units in the names); see the module docstring."""

    enabled: bool = True
    pressure_margin_kpa: float = 15.0
    max_angle_rad: float = math.pi / 2
    max_speed_dev_hz: float = 0.05
    reversal_tol_mjps: float = 0.05
    chatter_jump: float = 0.25
    chatter_flips: int = 3
    chatter_window: int = 10
    recover_margin_kpa: float = 5.0
    recover_steps: int = 5
    fallback_rate: float = 0.2
    fallback_window: int = 50

    def __post_init__(self) -> None:
        bad = []
        for name in ("pressure_margin_kpa", "max_speed_dev_hz", "reversal_tol_mjps",
                     "recover_margin_kpa"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                bad.append(f"{name}={v!r} must be a finite number >= 0")
        for name, lo, hi in (("max_angle_rad", 0.0, math.pi), ("chatter_jump", 0.0, 1.0),
                             ("fallback_rate", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo < v <= hi):
                bad.append(f"{name}={v!r} must be a number in ({lo:g}, {hi:g}]")
        for name in ("chatter_flips", "chatter_window", "recover_steps", "fallback_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad.append(f"{name}={v!r} must be an integer >= 1")
        if not isinstance(self.enabled, bool):
            bad.append(f"enabled={self.enabled!r} must be true or false")
        if bad:
            raise ValueError("invalid supervisor settings: " + "; ".join(bad))


class SafeLaw:
    """u = sat(u_eq − K·(x − x_eq)): the LQR state feedback of the model linearized at its nominal
    equilibrium, discretized at ``ts_s`` (zero-order hold, as the master applies inputs).

    Rotor-angle errors are wrapped to (−π, π] (the dynamics are 2π-periodic in δ, so a slipped pole
    is re-synchronized to the nearest equivalent equilibrium). Bryson weights: Q = diag(1/Δx²) with
    Δx the admissible deviations (pressure: half the band; angles: the stability limit minus the
    equilibrium angle; speeds: the trip limit; fuel states: the full input range; pipe velocity: its
    equilibrium value, i.e. no reversal), R = diag(1/Δu²) with Δu the input ranges.
    ``gain`` K (2, 13), ``closed_loop_radius`` the spectral radius of A_d − B_d·K (< 1).
    """

    def __init__(self, params=None, *, ts_s: float = TS_S, band_kpa=PRESSURE_BAND_KPA, u_min=(0.0, 0.0),
                 u_max=(1.0, 1.0), settings: SupervisorSettings = SupervisorSettings()) -> None:
        import casadi as ca
        import scipy.linalg

        from districtfr.models.twosite.equations import rhs_function
        from districtfr.models.twosite.equilibrium import equilibrium
        from districtfr.models.twosite.params import TwoSiteParams, derived

        self.params = params if params is not None else TwoSiteParams()
        D = derived(self.params)
        self.u_min, self.u_max = np.asarray(u_min, float), np.asarray(u_max, float)
        lo, hi = band_kpa if band_kpa is not None else PRESSURE_BAND_KPA
        mid_kpa = 0.5 * (lo + hi)
        self.x_eq, self.u_eq = (np.asarray(a, float) for a in equilibrium(mean_pressure_kpa=mid_kpa,
                                                                         P=self.params))
        f = rhs_function()
        x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 2)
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
            dx[i] = max(settings.max_angle_rad - abs(self.x_eq[i]), 1e-3)
        for i, te in zip(_OMEGA, (self.params.t_e1, self.params.t_e2)):
            dx[i] = 2 * math.pi * te * settings.max_speed_dev_hz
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
        w_lim = np.array([2 * math.pi * te * 0.5 * settings.max_speed_dev_hz
                          for te in (self.params.t_e1, self.params.t_e2)])
        with np.errstate(divide="ignore"):
            d_lim = 0.5 * (settings.max_angle_rad - np.abs(self.x_eq[list(_DELTA)]))
            # ½: the linear response underestimates the angle excursion on the sine characteristic
            # near π/2 (measured: with the full limit, synchronism lost from 100 kPa below the band)
            self.max_pressure_error = 0.5 * float(min(np.min(headroom / du_peak), np.min(w_lim / w_peak),
                                                np.min(d_lim / d_peak)))
        self.max_pressure_error_kpa = self.max_pressure_error * D.p_r / 1e3


    def __call__(self, x) -> np.ndarray:
        e = np.asarray(x, float) - self.x_eq
        for i in _DELTA:
            e[i] = (e[i] + math.pi) % (2 * math.pi) - math.pi
        mean = 0.5 * (e[_P[0]] + e[_P[1]])
        lim = self.max_pressure_error
        if abs(mean) > lim:
            e[list(_P)] -= mean - math.copysign(lim, mean)
        return np.clip(self.u_eq - self.gain @ e, self.u_min, self.u_max)


@dataclass
class _Event:
    k: int
    t_s: float
    kind: str          # "trip" | "recovery" | "fallback_rate"
    reason: str


@dataclass
class Supervisor:
    """Watches each step, trips to :class:`SafeLaw`, recovers with hysteresis (module docstring).

    ``band_kpa`` the pressure band the plant must hold (lo, hi) [kPa], or None (no pressure trip;
    a run without a pressure constraint is scored, not supervised, on it); ``y2_nominal_mjps`` the
    nominal inter-site heat flow (its sign is the flow direction). :meth:`supervise` is called
    once per step by the master and returns the input to apply and the step's event text.
    """

    safe_law: SafeLaw
    band_kpa: tuple[float, float] | None = PRESSURE_BAND_KPA
    y2_nominal_mjps: float = 1.687
    settings: SupervisorSettings = field(default_factory=SupervisorSettings)
    t_e: tuple[float, float] = (0.23, 0.23)
    events: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.reset()

    @classmethod
    def for_model(cls, params=None, *, ts_s: float = TS_S, band_kpa=PRESSURE_BAND_KPA, u_min=(0.0, 0.0),
                  u_max=(1.0, 1.0), settings: SupervisorSettings = SupervisorSettings()) -> "Supervisor":
        from districtfr.models.twosite.equilibrium import equilibrium_heat_flow_mjps
        from districtfr.models.twosite.params import TwoSiteParams

        params = params if params is not None else TwoSiteParams()
        band = tuple(band_kpa) if band_kpa is not None else None
        law = SafeLaw(params, ts_s=ts_s, band_kpa=band, u_min=u_min, u_max=u_max, settings=settings)
        return cls(safe_law=law, band_kpa=band, y2_nominal_mjps=equilibrium_heat_flow_mjps(1.0, params),
                   settings=settings, t_e=(params.t_e1, params.t_e2))

    def reset(self) -> None:
        self._x_missing = None
        self.tripped = False
        self.events = []
        self._u_hist: list[np.ndarray] = []      # applied inputs
        self._cmd_hist: list[np.ndarray] = []    # the controller's inputs, applied or not
        self._fb_hist: list[bool] = []
        self._fb_high = False
        self._calm = 0
        self.n_trips = self.n_recoveries = self.n_safe_steps = 0

    # ------------------------------------------------------------------ checks
    def state(self, m) -> np.ndarray | None:
        """The state (13,) the supervisor acts on: the plant's own (``m.x``), else — a plant that
        exposes only measured signals — the static reconstruction from its readings
        (:func:`districtfr.models.twosite.sensors.state_from_readings`: measured speeds, valve and fuel
        positions, pressures and steam velocity; rotor angles from the electrical powers, which
        only the stable branch explains, so there the speed limit is what detects a slipping
        pole), else None."""
        if m.x is not None:
            return np.asarray(m.x, float)
        sig = getattr(m, "signals", None)
        if not sig:
            return None
        from districtfr.models.twosite.equilibrium import equilibrium
        from districtfr.models.twosite.sensors import state_from_readings
        if self._x_missing is None:     # what a missing reading stands for: solved once
            self._x_missing = np.asarray(equilibrium(P=self.safe_law.params)[0], float)
        return state_from_readings(sig, self.safe_law.params, default=self._x_missing)

    def trip_reason(self, m, x=None) -> str | None:
        """Why the plant at measurement ``m`` is outside its safe region, or None; ``x`` the state
        of :meth:`state` when the caller has it already."""
        s = self.settings
        x = self.state(m) if x is None else x
        x = np.full(13, 0.0) if x is None else x        # neither state nor readings: outputs only
        for i, (di, wi) in enumerate(zip(_DELTA, _OMEGA)):
            f_hz = abs(x[wi]) / (2 * math.pi * self.t_e[i])
            if not math.isfinite(f_hz) or f_hz > s.max_speed_dev_hz:
                return (f"loss of synchronism: generator {i + 1} speed deviation {f_hz:.3g} Hz > "
                        f"{s.max_speed_dev_hz:g} Hz")
            if not math.isfinite(x[di]) or abs(x[di]) > s.max_angle_rad:
                return (f"loss of synchronism: generator {i + 1} rotor angle {x[di]:.3g} rad beyond "
                        f"{s.max_angle_rad:.3g} rad")
        p = float(m.pressure_kpa)
        lo, hi = self.band_kpa or (-math.inf, math.inf)
        if not math.isfinite(p) or p < lo - s.pressure_margin_kpa or p > hi + s.pressure_margin_kpa:
            return (f"pressure {p:.1f} kPa far outside the band {lo:g}–{hi:g} kPa "
                    f"(margin {s.pressure_margin_kpa:g} kPa)")
        y2 = float(m.y2_mjps)
        if not math.isfinite(y2) or y2 * math.copysign(1.0, self.y2_nominal_mjps) < -s.reversal_tol_mjps:
            return f"steam-flow reversal: inter-site heat flow {y2:.3g} MJ/s"
        return None

    def _chattering(self, history, u_range: np.ndarray) -> str | None:
        s = self.settings
        hist = history[-(s.chatter_window + 1):]
        if len(hist) < 3:
            return None
        d = np.diff(np.array(hist), axis=0)                    # (n, 2)
        for j in range(d.shape[1]):
            big = d[:, j][np.abs(d[:, j]) > s.chatter_jump * u_range[j]]
            flips = int(np.sum(np.sign(big[1:]) != np.sign(big[:-1]))) if len(big) > 1 else 0
            if flips >= s.chatter_flips:
                return (f"input chattering: u{j + 1} reversed {flips} times by more than "
                        f"{s.chatter_jump:g} of its range in {len(d)} steps")
        return None

    def _recovery_ok(self, m, x) -> bool:
        s = self.settings
        x = np.full(13, 0.0) if x is None else x
        lo, hi = self.band_kpa or (-math.inf, math.inf)
        p = float(m.pressure_kpa)
        if not (lo + s.recover_margin_kpa <= p <= hi - s.recover_margin_kpa):
            return False
        for i, (di, wi) in enumerate(zip(_DELTA, _OMEGA)):
            if abs(x[wi]) / (2 * math.pi * self.t_e[i]) > 0.5 * s.max_speed_dev_hz:
                return False
            if abs(x[di]) > s.max_angle_rad:
                return False
        return float(m.y2_mjps) * math.copysign(1.0, self.y2_nominal_mjps) > 0

    # ------------------------------------------------------------------ the step
    def supervise(self, m, u_cmd, is_fallback: bool) -> tuple[np.ndarray, str]:
        """The input to apply at this step and the event text ("" if none).

        ``m`` the measurement at t_k (``x``, ``pressure_kpa``, ``y2_mjps``); ``u_cmd`` (2,) the
        controller's input as the master would apply it; ``is_fallback`` the decision's status."""
        s = self.settings
        u_cmd = np.asarray(u_cmd, float)
        law = self.safe_law
        u_range = law.u_max - law.u_min
        notes = []
        self._fb_hist.append(bool(is_fallback))
        window = self._fb_hist[-s.fallback_window:]
        if len(window) >= min(s.fallback_window, 10):
            rate = sum(window) / len(window)
            if rate > s.fallback_rate and not self._fb_high:
                self._fb_high = True
                notes.append(self._event(m, "fallback_rate",
                                         f"controller fallback rate {rate:.0%} over the last {len(window)} "
                                         f"steps passed {s.fallback_rate:.0%}"))
            elif rate <= s.fallback_rate and self._fb_high:
                self._fb_high = False
        self._cmd_hist = self._cmd_hist[-s.chatter_window:] + [u_cmd]
        # once a step: for a plant without exposed state a reconstruction (an angle solve) each
        x = self.state(m)
        if not self.tripped:
            self._u_hist.append(u_cmd)
            reason = self.trip_reason(m, x) or self._chattering(self._u_hist, u_range)
            if reason is not None:
                self.tripped = True
                self.n_trips += 1
                self._calm = 0
                notes.append(self._event(m, "trip", reason))
        else:
            # sane: no fallback, and the commands it would have applied do not chatter either
            sane = (not is_fallback and self._recovery_ok(m, x)
                    and self._chattering(self._cmd_hist, u_range) is None)
            self._calm = self._calm + 1 if sane else 0
            if self._calm >= s.recover_steps:
                self.tripped = False
                self.n_recoveries += 1
                self._u_hist = [u_cmd]
                notes.append(self._event(m, "recovery",
                                         f"plant back in the recovery region and {s.recover_steps} sane "
                                         f"controller decisions: control handed back"))
        if self.tripped:
            self.n_safe_steps += 1
            # a plant exposing only measured signals: the law on the state its readings imply
            u = law(x) if x is not None else np.clip(law.u_eq, law.u_min, law.u_max)
            self._u_hist.append(u)
        else:
            u = u_cmd
        self._u_hist = self._u_hist[-(s.chatter_window + 1):]
        return u, "; ".join(notes)

    def _event(self, m, kind: str, reason: str) -> str:
        self.events.append(_Event(int(m.k), float(m.t_s), kind, reason))
        return f"{kind}: {reason}"

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict:
        """What the run's metadata records (``supervisor``)."""
        return {"settings": asdict(self.settings),
                "band_kpa": list(self.band_kpa) if self.band_kpa else None,
                "safe_law": {"type": "LQR at the nominal equilibrium (Bryson weights)",
                             "closed_loop_spectral_radius": self.safe_law.closed_loop_radius},
                "trips": self.n_trips, "recoveries": self.n_recoveries,
                "safe_steps": self.n_safe_steps, "tripped_at_end": self.tripped,
                "events": [asdict(e) for e in self.events]}

    def status_suffix(self) -> str | None:
        """None if the run never tripped; else the text the run's status carries."""
        if not self.n_trips:
            return None
        first = next(e for e in self.events if e.kind == "trip")
        end = "still on the safe law at the end" if self.tripped else "control handed back"
        return (f"{self.n_trips} trip(s), the first at step {first.k} ({first.reason}); "
                f"{self.n_safe_steps} steps on the safe law; {end}")
