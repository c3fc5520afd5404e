"""The proposed controller: feedback linearization + successive linearization + CVXPY LTV-MPC.

Modules: :mod:`.transform` (Φ, inner loop; F, G and the DARE from :mod:`districtfr.controllers.tracking`),
:mod:`.linearize` (nominal and sensitivities, one compiled CasADi function), :mod:`.problem` (the QP:
the prediction model plus named terms, :mod:`districtfr.controllers.terms`, built once, DPP), :mod:`.datamap`
(the QP data as an affine map of the Parameters), :mod:`.backends` (solving paths), :mod:`.verify`
(plan verification), :mod:`.controller` (the step), :mod:`.extensions` (formulation experiments).

Scenario factory :func:`from_settings` (registry name ``ltv_mpc``). Settings (all optional; the
table below is generated from their one declaration, :class:`~.settings.LTVMPCSettings`):

"""
from __future__ import annotations

from typing import Any

from .controller import LTVMPC
from .extensions import input_rate_penalty, min_heat_flow
from .settings import FROM_CONTEXT, LTVMPCSettings, ReplicationOptions

__all__ = ["LTVMPC", "LTVMPCSettings", "ReplicationOptions", "from_settings", "min_heat_flow",
           "input_rate_penalty", "SETTINGS"]

SETTINGS = LTVMPCSettings
if __doc__ is not None:   # the key table, from the schema (python -OO strips docstrings)
    __doc__ += "\n" + LTVMPCSettings.section().doc_table() + "\n"


def from_settings(settings: dict[str, Any], ctx) -> LTVMPC:
    """Build the controller from a scenario's ``[controller]`` table and the context (model, Ts,
    constraints, power base).

    The table is validated against :class:`LTVMPCSettings` (unknown keys and wrong types or values
    raise one :class:`ValueError` listing every problem); its ``[[controller.terms]]`` tables become
    the formulation's terms (:func:`districtfr.controllers.regulation.scenario_terms`).
    """
    st, problems = LTVMPCSettings.parse(settings)
    if problems:
        raise ValueError("invalid ltv_mpc settings: " + "; ".join(problems))
    terms = []
    if st.terms is not None:
        from districtfr.controllers.regulation import scenario_terms
        band = ctx.constraints.pressure_band_kpa if st.pressure_band_kpa == FROM_CONTEXT else st.pressure_band_kpa
        terms, problems = scenario_terms(list(st.terms), params=ctx.params,
                                         band_kpa=band if band is not None else ctx.constraints.pressure_band_kpa)
        if problems:
            raise ValueError("invalid ltv_mpc settings: " + "; ".join(problems))
    return LTVMPC(ctx.params, ctx.ts_s, st, constraints=ctx.constraints, terms=terms, base_mw=ctx.base_mw)
