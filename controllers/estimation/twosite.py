"""State and disturbance estimation for the two-site plant from its measured signals.

The estimator's model is the one symbolic model (``districtfr.models.twosite.equations``) with the controller's
parameters θ, augmented with disturbance states d that are *offsets of physical parameters*:
θ_eff = θ + E·d. They are of two kinds, both random walks:

* **offsets** (``disturbances``, default ΔQ_L1, ΔQ_L2 [MJ/s], Δk_e1, Δk_e2, Δλ): estimable with the
  plant at rest; they make the control offset-free;
* **gains** (``gains``, default the storage coefficients Δe1, Δe2 [J/Pa]; the boiler gains Δk_h1,
  Δk_h2 may be chosen too): they set how far the pressures move for the fuel and flow swings of
  regulation, and show only while the plant regulates (a storage coefficient multiplies dp/dt,
  which is zero at rest; at rest a boiler gain aliases with the heat demand at its site). With them
  the prediction model learns the storage of the true plant — and, through the ratio k_h/e that the
  fuel swings see, most of a boiler-gain error — so the band binds as often as on a model that knows
  the plant. They are held for :data:`DEFAULT_GAIN_SETTLE_S` after a reset.

The plant state follows RK4 at ``substep_s`` with the input held over Ts (the controller's
prediction discretization). The readings are the physical signals of ``districtfr.models.twosite.sensors``
(powers [MW], speeds [Hz], valve and fuel [p.u.], pressures [kPa], steam velocity [m/s]) predicted
with θ_eff, so every normalization uses the estimator's own model, never the plant's.

Because the disturbances are parameter offsets, ``Estimate.params_vector`` (θ_eff) can be written
straight into the controller's prediction model: the offset-free mechanism.

Which disturbances can be estimated depends on the sensors: with the default instrument set the
five offsets are detectable at rest; a heat demand Q_L and a boiler gain k_h at the same site alias
at rest (only one of them per site among the offsets), total power alone cannot separate the turbine
gains, and the friction offset needs both p2 and the steam-flow meter.
:meth:`TwoSiteEKF.check_observability` (run when the filter is built) applies the Hautus test to the
model augmented with the offsets, linearized at the nominal equilibrium and sampling period, and the
information test of ``observability.excited_identifiability`` to the model augmented with offsets
and gains along a regulating trajectory; it names what cannot be estimated.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import casadi as ca
import numpy as np

from districtfr.core.contract import TS_S
from districtfr.core.errors import InputError
from districtfr.models.twosite.equations import NX, STATE_NAMES, rhs_function, rk4_expr
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams, derived, numeric_names
from districtfr.models.twosite.sensors import SIGNAL_NAMES, UNITS, signal_expressions, state_from_readings

from .health import EstimatorHealth, HealthSettings
from .kalman import ExtendedKalmanFilter
from .observability import excited_identifiability, hautus

#: disturbance states that can be chosen: parameter name -> (unit, random-walk σ per Ts, prior σ =
#: the plausible error the observability tests judge on).
#: Defaults from the tuning that worked on this plant.
DISTURBANCE_CHOICES: dict[str, tuple[str, float, float]] = {
    "Q_L1": ("MJ/s", 0.01, 0.5),
    "Q_L2": ("MJ/s", 0.01, 0.5),
    "k_h1": ("MJ/s", 0.01, 0.6),
    "k_h2": ("MJ/s", 0.01, 0.6),
    "k_e1": ("1", 0.003, 0.15),
    "k_e2": ("1", 0.003, 0.06),
    "lam": ("1", 5e-4, 0.005),
    "e1": ("J/Pa", 5.0, 800.0),
    "e2": ("J/Pa", 5.0, 800.0),
}
DEFAULT_DISTURBANCES = ("Q_L1", "Q_L2", "k_e1", "k_e2", "lam")
#: the gains estimated while the plant regulates (module docstring); a name listed among the
#: offsets is left out of the default
DEFAULT_GAINS = ("e1", "e2")
#: the excitation of the identifiability test: ``EXCITATION_STEPS`` samples of both valve commands
#: swinging by ``EXCITATION_PU`` about the equilibrium, sines of the periods
#: ``EXCITATION_PERIODS_S`` (u1, u2; the swings of regulation)
EXCITATION_STEPS = 90
EXCITATION_PU = 0.05
EXCITATION_PERIODS_S = (30.0, 46.0)
#: the gains are held for this long after a reset [s] (their prior σ scaled by GAIN_HOLD) and then
#: given their prior: while the state and the offsets converge (≈ 1–2 min from readings far from
#: the model's equilibrium) the model's dp/dt is not zero, and a free storage coefficient takes up
#: that transient as if the plant moved (−45 % in 6 steps with 1-kPa pressure noise, the plant at
#: rest). Measured on the all-+ robustness cell (40 min): held 0 / 30 / 60 / 120 s → PJM 0.72 /
#: 0.871 / 0.882 / 0.884 against 0.901 for the controller that knows the plant.
DEFAULT_GAIN_SETTLE_S = 120.0
GAIN_HOLD = 1e-3
#: the estimator's default readings (y1 and the derived heat flow / mean pressure add nothing)
DEFAULT_SENSORS = ("pe1_mw", "pe2_mw", "f1_dev_hz", "f2_dev_hz", "valve1_pu", "valve2_pu",
                   "fuel1_pu", "fuel2_pu", "p1_kpa", "p2_kpa", "steam_velocity_mps")
#: measurement-noise σ the filter assumes per signal, in the signal's unit
DEFAULT_NOISE_STD: dict[str, float] = {
    "y1_mw": 0.01, "pe1_mw": 0.01, "pe2_mw": 0.01,
    "f1_dev_hz": 1e-3, "f2_dev_hz": 1e-3,
    "valve1_pu": 0.003, "valve2_pu": 0.003, "fuel1_pu": 0.003, "fuel2_pu": 0.003,
    "p1_kpa": 0.2, "p2_kpa": 0.2, "pressure_kpa": 0.2,
    "steam_velocity_mps": 0.075, "y2_mjps": 0.02,
}
#: process-noise σ per Ts on the normalized plant states (unmodelled dynamics)
DEFAULT_STATE_STD = 1e-4

#: the steam network's states, whose covariance the doubt test widens with the offsets
_NETWORK_STATES = ("p1", "p2", "U")


class ObservabilityError(InputError):
    """The chosen disturbances cannot all be estimated from the chosen sensors."""


@dataclass
class Estimate:
    """The estimator's answer at t_k.

    ``x`` (13,) normalized states in the estimator's model; ``d`` disturbance name -> value (the
    parameter offset, in the parameter's unit); ``params_vector`` (n_p,) θ + E·d;
    ``sigma_pressure_kpa`` the standard deviation of the mean-pressure estimate [kPa];
    ``info`` scalar diagnostics to record (x̂, d̂, covariance diagonal, innovations)."""

    x: np.ndarray
    d: dict[str, float] = field(default_factory=dict)
    params_vector: np.ndarray | None = None
    sigma_pressure_kpa: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


class PerfectEstimator:
    """The paper's full-state assumption: the plant's internal state, read directly.

    Labelled as such in every record. It needs a plant that exposes its 13 normalized states
    (normalized by the *plant's* parameters: with a mismatched model they are not the controller's
    units), and it estimates no disturbance."""

    name = "perfect"

    def __init__(self, params: TwoSiteParams | None = None) -> None:
        self.params = params if params is not None else TwoSiteParams()
        self._p = np.asarray(self.params.vector(), dtype=float)

    info_keys = ("estimator",)

    #: the plant's own state is what it reads: a plant that exposes none cannot run behind it
    reads_state = True

    def reset(self, measurement=None) -> None:
        pass

    def update(self, measurement, u_prev=None) -> Estimate:
        x = getattr(measurement, "x", None)
        if x is None:
            raise ValueError("estimator 'perfect' needs the plant's internal state, and this plant "
                             "exposes only measured signals: use estimator = \"ekf\"")
        return Estimate(x=np.asarray(x, dtype=float), params_vector=self._p,
                        info={"estimator": self.name})


def _augmented_functions(disturbances: tuple[str, ...], sensors: tuple[str, ...], substep_s: float):
    """(f_sub(xa, u, θ), h(xa, θ)) of the augmented model (CasADi SX functions)."""
    names = numeric_names()
    n_p, nd = len(names), len(disturbances)
    E = np.zeros((n_p, nd))
    for j, dn in enumerate(disturbances):
        E[names.index(dn), j] = 1.0
    xa = ca.SX.sym("xa", NX + nd)
    u = ca.SX.sym("u", 2)
    th = ca.SX.sym("th", n_p)
    x, d = xa[:NX], xa[NX:]
    p_eff = th + ca.mtimes(ca.DM(E), d) if nd else th
    x_next = rk4_expr(rhs_function(), x, u, p_eff, substep_s)
    f_sub = ca.Function("twosite_aug_rk4", [xa, u, th], [ca.vertcat(x_next, d)])
    y_all = signal_expressions(x, p_eff)
    idx = [SIGNAL_NAMES.index(s) for s in sensors]
    h = ca.Function("twosite_aug_sensors", [xa, th], [ca.vertcat(*[y_all[i] for i in idx])])
    return f_sub, h, E


class TwoSiteEKF:
    """EKF of the two-site plant, augmented with parameter-offset disturbances (module docstring).

    ``params`` the estimator's model (the controller's); ``ts_s`` the sampling period;
    ``disturbances`` names of :data:`DISTURBANCE_CHOICES` estimated as offsets, ``gains`` as gains
    (module docstring; default :data:`DEFAULT_GAINS` less the offsets); ``sensors`` names of
    ``districtfr.models.twosite.sensors.SIGNAL_NAMES`` the filter reads; ``noise_std`` per-signal σ overrides
    (the unit of the signal); ``process_std`` per-disturbance random-walk σ overrides (per Ts);
    ``state_std`` process σ on the normalized states; ``substep_s`` the RK4 step;
    ``prior_std`` per-disturbance prior σ overrides; ``gain_settle_s`` how long the gains are held
    after a reset (:data:`DEFAULT_GAIN_SETTLE_S`); ``check``: run
    :meth:`check_observability` now (raises :class:`ObservabilityError`).
    """

    name = "ekf"
    reads_state = False

    def __init__(self, params: TwoSiteParams | None = None, ts_s: float = TS_S, *,
                 disturbances=DEFAULT_DISTURBANCES, gains=None, sensors=DEFAULT_SENSORS,
                 noise_std: Mapping[str, float] | None = None,
                 process_std: Mapping[str, float] | None = None,
                 prior_std: Mapping[str, float] | None = None,
                 state_std: float = DEFAULT_STATE_STD, substep_s: float = 0.05,
                 gain_settle_s: float = DEFAULT_GAIN_SETTLE_S,
                 health: HealthSettings | None = None,
                 compiled: bool = True, check: bool = True) -> None:
        self.params = params if params is not None else TwoSiteParams()
        self.ts_s = float(ts_s)
        self.disturbances = tuple(disturbances)
        self.gains = (tuple(g for g in DEFAULT_GAINS if g not in self.disturbances) if gains is None
                      else tuple(gains))
        #: every estimated parameter offset, in the augmented state's order: offsets, then gains
        self.estimated = self.disturbances + self.gains
        self.sensors = tuple(sensors)
        bad = [f"disturbance {d!r} (choose from {', '.join(DISTURBANCE_CHOICES)})"
               for d in self.estimated if d not in DISTURBANCE_CHOICES]
        bad += [f"sensor {s!r} (choose from {', '.join(SIGNAL_NAMES)})"
                for s in self.sensors if s not in SIGNAL_NAMES]
        if len(set(self.estimated)) != len(self.estimated):
            twice = sorted({d for d in self.estimated if self.estimated.count(d) > 1})
            bad.append(f"listed twice among disturbances and gains: {', '.join(twice)}")
        noise = dict(DEFAULT_NOISE_STD)
        noise.update(noise_std or {})
        rw = {k: v[1] for k, v in DISTURBANCE_CHOICES.items()}
        rw.update(process_std or {})
        prior = {k: v[2] for k, v in DISTURBANCE_CHOICES.items()}
        prior.update(prior_std or {})
        bad += [f"noise_std.{k} = {v!r} must be a positive number"
                for k, v in noise.items() if not (isinstance(v, (int, float)) and v > 0)]
        if bad:
            raise ValueError("estimator settings: " + "; ".join(bad))
        n_sub = max(1, int(round(self.ts_s / float(substep_s))))
        self.substep_s = self.ts_s / n_sub
        f_sub, h, self.E = _augmented_functions(self.estimated, self.sensors, self.substep_s)
        nd = len(self.estimated)
        self.noise_std = np.array([noise[s] for s in self.sensors])
        q = np.concatenate([np.full(NX, float(state_std)), [rw[d] for d in self.estimated]])
        self.prior_std = np.concatenate([np.full(NX, 1e-3), [prior[d] for d in self.estimated]])
        # the tests judge on the table's plausible errors, whatever prior the filter starts from
        self._check_scale = np.concatenate([np.full(NX, 1e-3), [DISTURBANCE_CHOICES[d][2]
                                                                for d in self.estimated]])
        self._theta = np.asarray(self.params.vector(), dtype=float)
        if not (isinstance(gain_settle_s, (int, float)) and gain_settle_s >= 0):
            raise ValueError(f"estimator settings: gain_settle_s = {gain_settle_s!r} must be >= 0")
        self._gain_idx = np.arange(NX + len(self.disturbances), NX + nd)
        self._settle_steps = int(math.ceil(float(gain_settle_s) / self.ts_s - 1e-9))
        self._steps = 0
        x0 = np.concatenate([equilibrium(P=self.params)[0], np.zeros(nd)])
        self._q_full = np.diag(q ** 2)
        self.kf = ExtendedKalmanFilter(f_sub, n_sub, h, self._theta, self._q_full,
                                       np.diag(self.noise_std ** 2), x0, self._prior_cov(),
                                       compiled=compiled, name=f"twosite_ekf_{n_sub}_{nd}_{len(self.sensors)}")
        D = derived(self.params)
        # mean pressure [kPa] = p_origin/1e3 + c·(x11 + x12)
        self._c_mean = D.p_r / 1e3 / 2.0
        self._i_p = (STATE_NAMES.index("p1"), STATE_NAMES.index("p2"))
        self.names = list(STATE_NAMES) + [f"d_{d}" for d in self.estimated]
        self._k_est = tuple(f"est_{n}" for n in self.names)
        self._k_var = tuple(f"est_var_{n}" for n in self.names)
        self._k_innov = tuple(f"innov_{s}" for s in self.sensors)
        self.info_keys = ["estimator", "est_sigma_pressure_kpa", "est_event", "est_isolated", "est_failed",
                          *self._k_est, *self._k_var, *self._k_innov]
        self.detectability = None
        self.identifiability = None
        self.health = EstimatorHealth(self.sensors, self.noise_std, health or HealthSettings())
        self._prior_var = self.prior_std ** 2
        self._obs_cache: dict = {}
        self._since_reset = 0
        self._eq_jac = None
        #: offsets no longer estimated (only an isolated sensor revealed them), held at their value
        self.frozen: frozenset = frozenset()
        if check:
            self.check_observability()

    def check_observability(self, u=None):
        """Both tests of the module docstring; raises :class:`ObservabilityError` naming every
        disturbance (and state) that cannot be estimated.

        1. At rest: the Hautus test of the model augmented with the offsets (gains held at the
           model's value) at the nominal equilibrium and Ts.
        2. While regulating: :func:`~.observability.excited_identifiability` of the model
           augmented with offsets and gains, linearized along :data:`EXCITATION_STEPS` samples of
           both valve commands swinging by :data:`EXCITATION_PU` (two sines) from the equilibrium:
           a direction of the parameters the window's information does not see names the
           parameters in it. Run only when there are gains (and the first test passed)."""
        x_eq, u_eq = equilibrium(P=self.params)
        u_eq = np.asarray(u_eq if u is None else u, dtype=float)
        xa = np.concatenate([x_eq, np.zeros(len(self.estimated))])
        _, A, C = self.kf.jacobians(xa, u_eq)
        n_rest = NX + len(self.disturbances)
        Cw = C / self.noise_std[:, None]
        det = hautus(A[:n_rest, :n_rest], Cw[:, :n_rest], self.names[:n_rest],
                     scale=self._check_scale[:n_rest])
        self.detectability = det
        problems = []
        if not det.ok:
            dist = [n[2:] for n in det.unobservable if n.startswith("d_")]
            states = [n for n in det.unobservable if not n.startswith("d_")]
            if dist:
                problems.append("these disturbances cannot be estimated: " + ", ".join(dist))
            if states:
                problems.append("these states take part in an unobservable mode: " + ", ".join(states))
        if self.gains and det.ok:
            A_seq, C_seq = [], []
            x = xa
            for k in range(EXCITATION_STEPS):
                uk = u_eq + EXCITATION_PU * np.sin(2 * np.pi * k * self.ts_s / np.array(EXCITATION_PERIODS_S))
                x_next, A_k, C_k = self.kf.jacobians(x, uk)
                A_seq.append(A_k)
                C_seq.append(C_k / self.noise_std[:, None])
                x = x_next
            ident = excited_identifiability(A_seq, C_seq, self.names, self.names[NX:],
                                            scale=self._check_scale)
            self.identifiability = ident
            if not ident.ok:
                problems.append("these parameters cannot be told apart even while the plant "
                                f"regulates ({EXCITATION_STEPS} samples of both valve commands "
                                f"swinging by {EXCITATION_PU} p.u.): "
                                + ", ".join(n[2:] for n in ident.unidentified))
        if problems:
            raise ObservabilityError(
                f"with the sensors {', '.join(self.sensors)}, the disturbances "
                f"{', '.join(self.disturbances) or '(none)'} and the gains "
                f"{', '.join(self.gains) or '(none)'}: " + "; ".join(problems)
                + ". Add a sensor (each generator's power separates the turbine gains; p2 and the "
                "steam-flow meter the pipe friction; the pressures the heat balance, the boiler "
                "gains and the storage) or drop a disturbance (a heat demand and a boiler gain at "
                "one site alias at rest: keep one among the disturbances, the other as a gain).")
        return det

    # ----------------------------------------------------------------- estimator protocol
    def reset(self, measurement=None, x0=None) -> None:
        """Prior: ``x0``, else the state the readings of ``measurement`` imply (see
        :meth:`state_from_readings`), else the model's nominal equilibrium; zero disturbances."""
        if x0 is not None:
            x = np.asarray(x0, dtype=float)
        elif measurement is not None and getattr(measurement, "signals", None):
            x = self.state_from_readings(measurement.signals)
        else:
            x = equilibrium(P=self.params)[0]
        self.kf.reset(np.concatenate([x, np.zeros(len(self.estimated))]), self._prior_cov())
        self._steps = 0
        self._since_reset = 0
        self.health.reset()
        if getattr(self, "frozen", None):
            self.frozen = frozenset()
            self.kf.Q = self._q_full

    def prior_state(self) -> np.ndarray:
        """The state (13,) the filter holds now (after :meth:`reset`: its prior)."""
        return self.kf.x[:NX].copy()

    def _prior_cov(self) -> np.ndarray:
        """The prior covariance at a reset: the gains held (σ·GAIN_HOLD) unless they settle at once."""
        sd = self.prior_std.copy()
        if self._settle_steps > 0:
            sd[self._gain_idx] *= GAIN_HOLD
        return np.diag(sd ** 2)

    def _release_gains(self) -> None:
        """The gains' prior, now that the state has settled: their covariance block set to the
        prior, uncorrelated with the rest (the estimate learned nothing about them while held)."""
        g = self._gain_idx
        P = self.kf.P.copy()
        P[g, :] = 0.0
        P[:, g] = 0.0
        P[g, g] = self.prior_std[g] ** 2
        self.kf.P = P

    def state_from_readings(self, signals: Mapping[str, float]) -> np.ndarray:
        """The state (13,) the readings imply in the model's units
        (:func:`districtfr.models.twosite.sensors.state_from_readings` with the estimator's parameters).
        Starting the filter there instead of at the model's nominal point spares its first steps
        the whole plant-model difference (a large mismatch otherwise shows as a first estimate far
        off)."""
        return state_from_readings(signals, self.params)

    def readings(self, signals: Mapping[str, float]) -> np.ndarray:
        """The filter's reading vector from a mapping signal name -> value (missing: NaN)."""
        return np.array([float(signals.get(s, math.nan)) for s in self.sensors])

    def _detect(self, dropped: np.ndarray, frozen: frozenset) -> "Any":
        """The Hautus test of :meth:`check_observability` with the sensors ``dropped`` (m,) bool
        left out and the offsets ``frozen`` held as known parameters (cached per case)."""
        key = (np.asarray(dropped, bool).tobytes(), frozen)
        if key not in self._obs_cache:
            if self._eq_jac is None:
                x_eq, u_eq = equilibrium(P=self.params)
                xa = np.concatenate([x_eq, np.zeros(len(self.estimated))])
                self._eq_jac = self.kf.jacobians(xa, np.asarray(u_eq, float))[1:]
            A, C = self._eq_jac
            n = NX + len(self.disturbances)
            cols = [i for i in range(n) if self.names[i][2:] not in frozen or i < NX]
            keep = ~np.asarray(dropped, bool)
            Cw = (C / self.noise_std[:, None])[keep]
            self._obs_cache[key] = hautus(A[np.ix_(cols, cols)], Cw[:, cols], [self.names[i] for i in cols],
                                          scale=self._check_scale[cols])
        return self._obs_cache[key]

    def spare(self, dropped: np.ndarray) -> str | None:
        """Go on without the sensors ``dropped`` (m,) bool: None if the rest still tell every plant
        state — offsets that only the dropped sensors revealed are then **frozen** at their current
        estimate (no longer estimated; said in the returned text's absence by :attr:`frozen`) — else
        why not."""
        if np.all(dropped):
            return "no sensor left"
        det = self._detect(dropped, self.frozen)
        if det.ok:
            return None
        # an offset in an unobservable mode aliases with a state: held known, the state may show
        freeze = self.frozen | frozenset(n[2:] for n in det.unobservable if n.startswith("d_"))
        det2 = self._detect(dropped, freeze) if freeze != self.frozen else det
        if not det2.ok:
            return ("the remaining sensors cannot tell the plant states "
                    f"{', '.join(n for n in det2.unobservable if not n.startswith('d_')) or '(offsets)'}")
        self._freeze(freeze - self.frozen)
        return None

    def _widened(self, P: np.ndarray) -> np.ndarray:
        """``P`` with the rows and columns of the steam network's states (p1, p2, U) and of the
        offsets scaled by √``doubt_factor`` (their variances × ``doubt_factor``): what an untold
        change of heat demand, storage or friction makes uncertain; the electrical and fuel states,
        measured directly, are left as they are (widening them too jolted the estimate and the
        controller into a pole slip). Frozen offsets stay frozen (zero rows)."""
        idx = np.r_[[STATE_NAMES.index(n) for n in _NETWORK_STATES], NX:P.shape[0]]
        s = np.ones(P.shape[0])
        s[idx] = math.sqrt(float(self.health.settings.doubt_factor))
        return P * np.outer(s, s)

    def _freeze(self, names) -> None:
        """Hold the offsets ``names`` at their current estimate: no process noise, no covariance."""
        idx = [NX + self.estimated.index(n) for n in names]
        Q = self.kf.Q.copy()
        P = self.kf.P.copy()
        for i in idx:
            Q[i, :] = Q[:, i] = 0.0
            P[i, :] = P[:, i] = 0.0
            P[i, i] = 1e-18
        self.kf.Q, self.kf.P = Q, P
        self.frozen = self.frozen | frozenset(names)
        self.health.step_notes.append(f"frozen offsets {', '.join(sorted(names))} at their estimates")

    def update(self, measurement, u_prev) -> Estimate:
        """Predict over the last step with ``u_prev`` (the input applied over it) and correct with
        ``measurement.signals`` (physical units), under the health checks of
        :mod:`~districtfr.controllers.estimation.health`: readings beyond the gate are left out of
        this step, isolated sensors out of every step, a diverged filter is re-initialized from the
        readings."""
        kf, health = self.kf, self.health
        health.step_notes = []
        k, t = int(getattr(measurement, "k", self._steps)), float(getattr(measurement, "t_s", math.nan))
        u = np.asarray(u_prev, dtype=float)
        y = self.readings(measurement.signals)
        y[health.isolated] = math.nan
        x0, P0, first = kf.x.copy(), kf.P.copy(), kf.first
        ks = kf.step(u, y)
        rejected, z = health.gate(ks.innovation, ks.innovation_var, self._since_reset)
        kd = None
        if rejected.any() and health.persistent(rejected) and not health.isolated.any():
            # a disagreement that persists: first the filter's own doubt, do the readings fit a
            # widened covariance of the steam network and the offsets? Not once a sensor is
            # dropped: the filter then has no redundancy left to tell a change of the plant from
            # its own missing reading (allowed, a stuck p1's run slipped a pole at t = 600 s)
            kf.x, kf.P, kf.first = x0, self._widened(P0), first
            kd = kf.step(u, y)
            doubt_rejected, _ = health.gate(kd.innovation, kd.innovation_var, self._since_reset)
        if kd is not None and not doubt_rejected.any():
            # the readings are used, by the filter's own gain (the widened step only judged them:
            # applied, its jump jolted the controller)
            kf.x, kf.P, kf.first = x0, P0, first
            ks = kf.step(u, y)
            health.event(k, t, "doubt", "", "readings beyond the gate ("
                         + ", ".join(s for s, r in zip(self.sensors, rejected) if r)
                         + ") fit an estimate widened ×" + f"{health.settings.doubt_factor:g}: a change "
                         "of the plant, not a fault; used")
            rejected = doubt_rejected
        elif rejected.any():   # the step again without the readings it cannot believe
            kf.x, kf.P, kf.first = x0, P0, first
            y_used = y.copy()
            y_used[rejected] = math.nan
            ks = kf.step(u, y_used)
        # a sensor isolated now is left out from the next step on
        health.after_step(k, t, y, rejected, z, self.spare)
        why = health.diverged(kf.x, kf.P, self._prior_var)
        if why is not None:
            good = {n: v for n, v, iso in zip(self.sensors, y, health.isolated) if not iso and math.isfinite(v)}
            try:
                x = self.state_from_readings({**measurement.signals, **good})
            except Exception:   # noqa: BLE001 — readings that imply no state: the nominal point
                x = None
            if x is None or not np.all(np.isfinite(x)):
                x = equilibrium(P=self.params)[0]
            kf.reset(np.concatenate([x, np.zeros(len(self.estimated))]), self._prior_cov())
            kf.first = False
            self._steps = 0
            health.note_reset(k, t, why)
            ks = type(ks)(kf.x.copy(), ks.innovation, ks.innovation_var, np.diag(kf.P).copy())
        self._steps += 1
        self._since_reset = 0 if why is not None else self._since_reset + 1
        if self._steps == self._settle_steps and self._gain_idx.size:
            self._release_gains()
        return self._estimate(ks)

    @property
    def failed(self) -> str | None:
        """Why the estimator cannot be trusted any more (:class:`EstimatorHealth`), or None."""
        return self.health.failed

    def summary(self) -> dict:
        """What the run's metadata records of the estimator (``estimator``): its health events."""
        return {"name": self.name, "sensors": list(self.sensors), "frozen_offsets": sorted(self.frozen),
                **self.health.summary()}

    def _estimate(self, ks) -> Estimate:
        xa = ks.x
        nd = len(self.estimated)
        d = dict(zip(self.estimated, xa[NX:].tolist()))
        p = self._theta + self.E @ xa[NX:] if nd else self._theta.copy()
        i, j = self._i_p
        P = self.kf.P
        var_mean = float(P[i, i] + P[j, j] + 2 * P[i, j])
        sigma = self._c_mean * math.sqrt(max(var_mean, 0.0))
        h = self.health
        info: dict[str, Any] = {"estimator": self.name, "est_sigma_pressure_kpa": sigma,
                                "est_event": "; ".join(h.step_notes),
                                "est_isolated": ",".join(s for s, i in zip(self.sensors, h.isolated) if i),
                                "est_failed": h.failed is not None}
        info.update(zip(self._k_est, xa.tolist()))
        info.update(zip(self._k_var, ks.P_diag.tolist()))
        info.update(zip(self._k_innov, ks.innovation.tolist()))
        return Estimate(x=xa[:NX].copy(), d=d, params_vector=p, sigma_pressure_kpa=sigma, info=info)


def sensor_units(sensors=DEFAULT_SENSORS) -> dict[str, str]:
    """Unit of each named signal."""
    return {s: UNITS[s] for s in sensors}
