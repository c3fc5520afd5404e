"""Offset-free control: a constant model mismatch leaves no steady tracking error with the EKF."""
import numpy as np
import pytest

from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings
from districtfr.cosim.loop.master import MasterSettings, run
from districtfr.models.twosite.equilibrium import equilibrium_heat_flow_mjps
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PythonPlant

Y1_MW = 5.0


class _Constant:
    """y1_ref = 5 MW, y2_ref on the nominal model's equilibrium line: what the controller is told."""

    names = ("y1_mw", "y2_mjps")

    def sample(self, t):
        t = np.asarray(t, float)
        return np.zeros(t.shape), {"y1_mw": np.full(t.shape, Y1_MW),
                                   "y2_mjps": np.full(t.shape, equilibrium_heat_flow_mjps(1.0))}


def _run(truth, estimator, n=160):
    ctrl = LTVMPC(TwoSiteParams(), 2.0, LTVMPCSettings(Q_z=[10, 1, 1, 1, 1, 10, 1, 1, 1], R=0.01, estimator=estimator))
    res = run(PythonPlant(truth), ctrl, _Constant(), MasterSettings(n_steps=n, t0_s=0.0))
    return res.trajectory()


@pytest.mark.parametrize("truth", [TwoSiteParams(Q_L2=5.5), TwoSiteParams(k_e1=1.65)],
                         ids=["Q_L2+10%", "k_e1+10%"])
def test_constant_mismatch_leaves_no_steady_error_with_the_ekf(truth):
    tr = _run(truth, "ekf")
    tail = tr.iloc[-30:]
    assert set(tr.status) == {"OK"}
    # y1 on its reference, y2 at the TRUE plant's equilibrium heat flow, the pressure at rest
    assert abs((tail.y1_mw - Y1_MW).mean()) < 1e-3
    assert abs(tail.y2_mjps.mean() - equilibrium_heat_flow_mjps(1.0, truth)) < 2e-3
    assert abs(tail.pressure_kpa.iloc[-1] - tail.pressure_kpa.iloc[0]) < 0.02


def test_the_same_mismatch_with_the_perfect_state_drifts():
    """The reference the EKF test beats: with the nominal model the heat balance is wrong, so the
    pressure moves steadily (it only stops at a band edge, leaving a y1 offset)."""
    tr = _run(TwoSiteParams(Q_L2=5.5), "perfect")
    tail = tr.iloc[-30:]
    assert abs(tail.pressure_kpa.iloc[-1] - tail.pressure_kpa.iloc[0]) > 1.0
