"""The do-mpc peer solves the NMPC baseline's problem (skipped when do-mpc is not installed).

Oracle: our NMPC (controllers/nmpc.py, RK4 multiple shooting), a second implementation of the same
continuous-time problem. Both discretize it: the NMPC by RK4 at 0.1 s, do-mpc's "tuned" preset by
Radau collocation of degree 3 on 0.25-s elements. Measured at this point: their first moves differ
by 3e-5; do-mpc's collocation converged (degree 3, 32 elements per stage) differs from the NMPC by
1.5e-4 — the NMPC's own discretization error. Tolerance 5e-4 on u (inputs in [0, 1]): 3× that.
do-mpc's defaults (degree 2, one element per 2-s stage) are off by 3e-2: checked to be worse.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("do_mpc")

from districtfr.controllers.nmpc import FIG5_Q_DIAG, FIG5_R_DIAG, NMPC, NMPCSettings
from districtfr.controllers.peers.dompc import DoMPC, DoMPCSettings, parse_settings
from districtfr.controllers.registry import make_controller
from districtfr.core.contract import (
    Constraints,
    ControllerContext,
    SolveStatus,
)
from districtfr.models.twosite.equations import outputs_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from tests.helpers import measurement, preview

TOL_U = 5e-4


def _case():
    P = TwoSiteParams()
    rng = np.random.default_rng(0)
    x = equilibrium()[0] + 0.002 * rng.standard_normal(13)
    y = np.asarray(outputs_function()(x, P.vector())[1]).ravel()
    m = measurement(0, 0.0, x, float(y[0]), float(y[1]), float(y[2]))
    pv = preview(0.0, 2.0, np.full(6, 5.4), np.full(6, 1.6867), np.zeros(6))
    return m, pv


def test_first_move_matches_the_nmpc():
    m, pv = _case()
    nm = NMPC(settings=NMPCSettings(Q_z=FIG5_Q_DIAG, R=FIG5_R_DIAG), constraints=Constraints(pressure_band_kpa=None))
    nm.reset(m)
    dn = nm.decide(m, pv)
    assert dn.status is SolveStatus.OK
    out = {}
    for preset in ("tuned", "defaults"):
        c = DoMPC(DoMPCSettings(Q_z=FIG5_Q_DIAG, R=FIG5_R_DIAG, preset=preset),
                  constraints=Constraints(pressure_band_kpa=None))
        c.reset(m)
        d = c.decide(m, pv)
        assert d.status is SolveStatus.OK, d.info
        out[preset] = np.max(np.abs(d.u - dn.u))
        # a second decision from the same point (do-mpc's warm start) finds the same move
        np.testing.assert_allclose(c.decide(m, pv).u, d.u, atol=1e-6)
    assert out["tuned"] < TOL_U, out
    assert out["defaults"] > out["tuned"]      # its default discretization is too coarse here


def test_settings_are_validated_and_the_registry_builds_it():
    with pytest.raises(ValueError) as e:
        parse_settings({"horizon": 0, "preset": "fast", "colour": 1})
    text = str(e.value)
    assert "horizon" in text and "preset" in text and "colour" in text
    c = make_controller("dompc", {"preset": "defaults", "R": 1.0},
                        ControllerContext(params=TwoSiteParams(), ts_s=2.0,
                                          constraints=Constraints(pressure_band_kpa=(730.0, 830.0))))
    assert c.settings.R == (1.0, 1.0) and c.band == (730.0, 830.0) and c.ts_s == 2.0
