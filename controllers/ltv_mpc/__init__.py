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

from .controller import LTVMPC, ReplicationOptions
from .extensions import input_rate_penalty, min_heat_flow
from .settings import LTVMPCSettings

__all__ = ["LTVMPC", "LTVMPCSettings", "ReplicationOptions", "from_settings", "min_heat_flow",
           "input_rate_penalty", "SETTINGS"]

SETTINGS = LTVMPCSettings
if __doc__ is not None:   # the key table, from the schema (python -OO strips docstrings)
    __doc__ += "\n" + LTVMPCSettings.section().doc_table() + "\n"


def from_settings(settings: dict[str, Any], ctx) -> LTVMPC:
    """Build the controller from a scenario's ``[controller]`` table and the context.

    The table is validated against :class:`LTVMPCSettings` (unknown keys and wrong types or values
    raise one :class:`ValueError` listing every problem).
    """
    st, problems = LTVMPCSettings.parse(settings)
    if problems:
        raise ValueError("invalid ltv_mpc settings: " + "; ".join(problems))
    return st.build(ctx)
