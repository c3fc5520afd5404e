"""The paper authors' open-loop feed-forward law (their ``open_loop.csv`` run).

u = u_nom + (k_ff, 0)·(y1_ref − 1) with y1_ref in p.u. of the power base; by default
u_nom = (0.499278, 0.41847) and k_ff = 0.666 as the authors wrote them (rounded values of the
nominal equilibrium inputs and of 1/k_e1). ``FeedForward.from_model(params)`` (scenario setting
``u_nom = "model"``) uses instead the exact nominal inputs and 1/k_e1 of the given model.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from districtfr.core.contract import Decision, Measurement, Preview, SolveStatus
from districtfr.core.schema import Field, parse_settings, setting
from districtfr.models.twosite.params import TwoSiteParams

AUTHORS_U_NOM = (0.499278, 0.41847)
AUTHORS_GAIN = 0.666


class FeedForward:
    """u = u_nom + (gain, 0)·(y1_ref / base − 1): a static law of the reference at t_k.

    ``base_mw`` the power base [MW] (None: the default model's ``base_mw``). Being memoryless it
    works at any sampling period (``ts_s`` None).
    """

    name = "feedforward"
    preview_length = 1
    ts_s = None

    def __init__(self, *, u_nom=AUTHORS_U_NOM, gain: float = AUTHORS_GAIN, base_mw: float | None = None) -> None:
        self.u_nom = np.asarray(u_nom, dtype=float)
        self.gain = float(gain)
        self.base_mw = float(TwoSiteParams().base_mw if base_mw is None else base_mw)

    @classmethod
    def from_model(cls, params, *, gain: float | None = None) -> "FeedForward":
        """The law with this model's exact nominal inputs and, unless given, gain 1/k_e1
        (quasi-steady: y1 = k_e1·u1 + k_e2·u2, so Δu1 = Δy1/k_e1)."""
        from districtfr.models.twosite.equilibrium import equilibrium
        return cls(u_nom=equilibrium(P=params)[1], gain=1.0 / params.k_e1 if gain is None else gain,
                   base_mw=params.base_mw)

    def reset(self, measurement: Measurement) -> None:
        pass

    def law(self, y1_ref_mw: float) -> np.ndarray:
        """u (2,) for the power reference y1_ref [MW]."""
        return self.u_nom + np.array([self.gain, 0.0]) * (y1_ref_mw / self.base_mw - 1.0)

    def decide(self, measurement: Measurement, preview: Preview) -> Decision:
        t0 = time.perf_counter()
        u = self.law(preview.y1_mw[0])
        return Decision(u=u, status=SolveStatus.OPEN_LOOP, solve_time_s=time.perf_counter() - t0)


def _u_nom(v):
    """``"model"`` or 2 finite numbers (the nominal inputs)."""
    if v == "model":
        return v
    return Field("u_nom", "floats", length=2).validate(v)


@dataclass(frozen=True)
class FeedForwardSettings:
    """Settings of the open-loop law (``[controller] type = "feedforward"``)."""

    u_nom: tuple | str = setting(AUTHORS_U_NOM, "any", convert=_u_nom,
                                 doc='nominal inputs (2 numbers), or "model": the scenario model\'s exact '
                                     'nominal inputs with gain 1/k_e1')
    gain: float | None = setting(None, "float", doc=f"Δu1 per p.u. of y1_ref (default {AUTHORS_GAIN}, "
                                                    f"or 1/k_e1 with u_nom = \"model\")")


#: the settings class the scenario parser validates ``[controller] type = "feedforward"`` against
SETTINGS = FeedForwardSettings


def from_settings(settings: dict, ctx) -> FeedForward:
    """Scenario factory: the keys of :class:`FeedForwardSettings` (every problem listed at once)."""
    st, problems = parse_settings(FeedForwardSettings, settings)
    if problems:
        raise ValueError("invalid feedforward settings: " + "; ".join(problems))
    if st.u_nom == "model":
        return FeedForward.from_model(ctx.params, gain=st.gain)
    return FeedForward(u_nom=st.u_nom, gain=AUTHORS_GAIN if st.gain is None else st.gain, base_mw=ctx.base_mw)
