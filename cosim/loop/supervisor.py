"""The safety supervisor: between the controller's decision and the plant (measure → decide →
supervise → apply), independent of the controller.

It watches the plant at every step and *trips* when the plant leaves its safe region. What the safe
region is, what state it judges and what the safe law applies is the plant's
(:meth:`districtfr.core.plant.PlantModel.safety`, e.g. :mod:`districtfr.models.twosite.safety`: loss of
synchronism, the pressure far outside the band, steam-flow reversal; an LQR at the nominal
equilibrium). This module adds what holds for any plant:

* **input chattering**: at least ``chatter_flips`` reversals of an applied input, each a jump of
  more than ``chatter_jump`` of the input range, within the last ``chatter_window`` steps, trips;
* **recovery** with hysteresis: the controller keeps deciding while tripped (its plans are not
  applied); control returns to it when, for ``recover_steps`` consecutive steps, the plant is inside
  its recovery region and the controller's decision was not a fallback and its commands (not
  applied) did not chatter;
* a controller whose fallback rate over the last ``fallback_window`` steps passes
  ``fallback_rate`` is an event (once per crossing).

Every trip and recovery is an event (:attr:`Supervisor.events`), written into the trajectory
(columns ``safe_mode`` and ``supervisor_event``) and the run's metadata (``supervisor``). A run that
tripped ends with status ``"tripped …"`` and the command exits with :data:`EXIT_TRIPPED`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from districtfr.core.contract import TS_S
from districtfr.core.schema import Field, SchemaError, Section

__all__ = ["SupervisorSettings", "Supervisor", "EXIT_TRIPPED", "SAFE_MODE_COLUMNS", "SUPERVISOR_FIELDS"]

#: exit code of ``cosim run`` for a run during which the supervisor tripped at least once
EXIT_TRIPPED = 3

#: trajectory columns written by the master for the supervisor
SAFE_MODE_COLUMNS = ("safe_mode", "supervisor_event")

#: the supervisor's own settings, for any plant (a plant adds its own: ``PlantModel.safety_fields``)
SUPERVISOR_FIELDS = (
    Field("enabled", "bool", True, doc="the supervisor on"),
    Field("pressure_margin_kpa", "float", 15.0, unit="kPa", min=0.0,
          doc="trip when the pressure leaves the band by more than this"),
    Field("chatter_jump", "float", 0.25, unit="1", min=0.0, min_exclusive=True, max=1.0,
          doc="an input move at least this large counts towards chattering"),
    Field("chatter_flips", "int", 3, min=1, doc="direction flips that trip for chattering"),
    Field("chatter_window", "int", 10, min=1, doc="steps over which flips are counted"),
    Field("recover_margin_kpa", "float", 5.0, unit="kPa", min=0.0,
          doc="recovery: the pressure this far inside the band"),
    Field("recover_steps", "int", 5, min=1, doc="recovery: steps inside before handing back"),
    Field("fallback_rate", "float", 0.2, unit="1", min=0.0, min_exclusive=True, max=1.0,
          doc="fraction of fallback steps in fallback_window that trips"),
    Field("fallback_window", "int", 50, min=1, doc="steps over which fallbacks are counted"),
)


@dataclass(frozen=True)
class SupervisorSettings:
    """Limits of the supervisor (units in the names; :data:`SUPERVISOR_FIELDS`), and ``plant``
    the plant's own (its ``safety_fields`` by name; missing ones take their defaults). Checked
    when built: a :class:`~districtfr.core.schema.SchemaError` lists every bad value."""

    enabled: bool = True
    pressure_margin_kpa: float = 15.0
    chatter_jump: float = 0.25
    chatter_flips: int = 3
    chatter_window: int = 10
    recover_margin_kpa: float = 5.0
    recover_steps: int = 5
    fallback_rate: float = 0.2
    fallback_window: int = 50
    plant: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        problems: list[str] = []
        Section("supervisor", SUPERVISOR_FIELDS).parse(
            {f.name: getattr(self, f.name) for f in SUPERVISOR_FIELDS}, "", problems)
        if problems:
            raise SchemaError(problems, "supervisor settings")
        object.__setattr__(self, "plant", MappingProxyType(dict(self.plant)))

    def as_dict(self) -> dict:
        """Every setting by name, the plant's beside the generic ones (what a resolved scenario stores)."""
        out = {f.name: getattr(self, f.name) for f in SUPERVISOR_FIELDS}
        out.update(self.plant)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "SupervisorSettings":
        """The inverse of :meth:`as_dict`: generic keys as fields, the rest as the plant's."""
        own = {f.name for f in SUPERVISOR_FIELDS}
        return cls(**{k: v for k, v in values.items() if k in own},
                   plant={k: v for k, v in values.items() if k not in own})


@dataclass
class _Event:
    k: int
    t_s: float
    kind: str          # "trip" | "recovery" | "fallback_rate"
    reason: str


@dataclass
class Supervisor:
    """Watches each step, trips to the plant's safe law, recovers with hysteresis (module docstring).

    ``safety`` the plant's :class:`~districtfr.core.plant.Safety`; ``u_min``, ``u_max`` the input
    range (chattering is judged against it). :meth:`supervise` is called once per step by the master
    and returns the input to apply and the step's event text.
    """

    safety: Any
    u_min: tuple = (0.0, 0.0)
    u_max: tuple = (1.0, 1.0)
    settings: SupervisorSettings = field(default_factory=SupervisorSettings)
    events: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._u_range = np.asarray(self.u_max, float) - np.asarray(self.u_min, float)
        self.reset()

    @classmethod
    def for_plant(cls, model, params, *, ts_s: float = TS_S, band_kpa=None, u_min=None, u_max=None,
                  settings: SupervisorSettings | None = None) -> "Supervisor":
        """The supervisor of plant ``model`` (its description) with parameters ``params``."""
        settings = settings or SupervisorSettings()
        u_min = tuple(u_min) if u_min is not None else tuple(v.min for v in model.inputs)
        u_max = tuple(u_max) if u_max is not None else tuple(v.max for v in model.inputs)
        safety = model.safety(params, ts_s=ts_s, band_kpa=None if band_kpa is None else tuple(band_kpa),
                              u_min=u_min, u_max=u_max, settings=settings.as_dict())
        return cls(safety=safety, u_min=u_min, u_max=u_max, settings=settings)

    def state(self, m):
        """The state the plant's safety judges (the plant's own, or what its readings imply)."""
        return self.safety.state(m)

    def trip_reason(self, m, x=None) -> str | None:
        """Why the plant at measurement ``m`` is outside its safe region, or None."""
        return self.safety.trip_reason(m, self.state(m) if x is None else x)

    def safe_law(self, x) -> np.ndarray:
        """The safe law's input at state ``x``."""
        return self.safety.safe_input(x)

    def reset(self) -> None:
        self.tripped = False
        self.events = []
        self._u_hist: list[np.ndarray] = []      # applied inputs
        self._cmd_hist: list[np.ndarray] = []    # the controller's inputs, applied or not
        self._fb_hist: list[bool] = []
        self._fb_high = False
        self._calm = 0
        self._held: str | None = None
        self.n_trips = self.n_recoveries = self.n_safe_steps = 0

    def hold(self, m, reason: str) -> str:
        """Trip for a cause outside the plant that does not pass by itself (a failed estimator:
        the controller would act on an estimate that cannot be trusted), and stay on the safe law
        for the rest of the run. Returns the event text ("" if already held)."""
        if self._held is not None:
            return ""
        self._held = reason
        if self.tripped:
            return self._event(m, "hold", reason)
        self.tripped = True
        self.n_trips += 1
        self._calm = 0
        return self._event(m, "trip", reason)

    # ------------------------------------------------------------------ checks
    def _chattering(self, history, u_range: np.ndarray) -> str | None:
        s = self.settings
        hist = history[-(s.chatter_window + 1):]
        if len(hist) < 3:
            return None
        d = np.diff(np.array(hist), axis=0)                    # (n, nu)
        for j in range(d.shape[1]):
            big = d[:, j][np.abs(d[:, j]) > s.chatter_jump * u_range[j]]
            flips = int(np.sum(np.sign(big[1:]) != np.sign(big[:-1]))) if len(big) > 1 else 0
            if flips >= s.chatter_flips:
                return (f"input chattering: u{j + 1} reversed {flips} times by more than "
                        f"{s.chatter_jump:g} of its range in {len(d)} steps")
        return None

    # ------------------------------------------------------------------ the step
    def supervise(self, m, u_cmd, is_fallback: bool) -> tuple[np.ndarray, str]:
        """The input to apply at this step and the event text ("" if none).

        ``m`` the measurement at t_k; ``u_cmd`` (nu,) the controller's input as the master would
        apply it; ``is_fallback`` the decision's status."""
        s = self.settings
        u_cmd = np.asarray(u_cmd, float)
        u_range = self._u_range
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
            sane = (self._held is None and not is_fallback and self.safety.recovery_ok(m, x)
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
            u = self.safety.safe_input(x)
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
        band = getattr(self.safety, "band_kpa", None)
        return {"settings": self.settings.as_dict(),
                "band_kpa": list(band) if band else None,
                "safe_law": self.safety.summary(),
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
