"""Structure of the two-site plant for the outputs (y1, y2): normal form, zero dynamics coordinates.

Paper Sec. II-C / Eq. (3): ξ_e = (h1, L_f h1, …, L_f⁴ h1), ξ_h = (h2, …, L_f³ h2) with vector relative
degree (5, 4), detected from the symbolic model (:func:`districtfr.models.lie.normal_form`). The internal state
is w = (x3, x8, x7, x11 + x12) = (P_gg1, ω1, δ1, p̃1 + p̃2).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca

from ..lie import NormalForm, normal_form
from .equations import symbolic_model
from .params import TwoSiteParams

#: internal coordinates w as (state index, …): w4 = x11 + x12 is twice the scaled mean pressure
INTERNAL_STATE_SPEC = ((2,), (7,), (6,), (10, 11))


@dataclass(frozen=True)
class TwoSiteStructure:
    normal_form: NormalForm
    xi: ca.SX        # (9,1)
    w: ca.SX         # (4,1)
    phi: ca.Function   # (x, p) -> (z[9], w[4])
    decoupling: ca.Function  # (x, p) -> (A[2x2], b[2])


@functools.lru_cache(maxsize=None)
def structure() -> TwoSiteStructure:
    m = symbolic_model()
    nf = normal_form(m.f, m.G, m.h[0:2], m.x, m.p, TwoSiteParams().vector())
    xi = nf.xi
    w = ca.vertcat(*[sum(m.x[i] for i in idx) for idx in INTERNAL_STATE_SPEC])
    phi = ca.Function("twosite_phi", [m.x, m.p], [xi, w], ["x", "p"], ["z", "w"])
    dec = ca.Function("twosite_decoupling", [m.x, m.p], [nf.A, nf.b], ["x", "p"], ["A", "b"])
    return TwoSiteStructure(nf, xi, w, phi, dec)
