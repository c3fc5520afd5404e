"""The LTV-MPC's applied input: the paper's sampled inner law, or its mean over the step."""
import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings, from_settings
from districtfr.controllers.ltv_mpc.transform import inner_loop_symbols, outer_model, stage_average_law_function
from districtfr.core.contract import ControllerContext
from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import run
from districtfr.cosim.prepare import prepare
from districtfr.cosim.runs import score
from districtfr.cosim.scenario import load_scenario
from districtfr.models.twosite.equations import outputs_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams

P0 = TwoSiteParams()
p0 = np.array(P0.vector())
GAINS = outer_model(2.0).gains


def test_stage_average_equals_an_independent_quadrature():
    """u_mean against scipy's RK45 (rtol 1e-10) of the closed loop with ∫u dt as an extra state.

    Off-equilibrium start and set-point so that u varies strongly within the step; the RK4 at
    0.05 s of the prediction is accurate to ≈1e-5 per stage, which bounds the difference."""
    s = inner_loop_symbols()
    cl = ca.Function("cl", [s.x, s.v, s.p, s.c], [s.xdot_cl, s.u])
    x0, _ = equilibrium(1.0)
    x0 = x0 + np.r_[0.01, 0.0, 0.0, -0.01, 0, 0, 0.02, 0.01, 0, 0, 0, 0, 0]
    v = np.array([1.1, 1.6])

    def rhs(t, a):
        f, u = cl(a[:13], v, p0, GAINS)
        return np.r_[np.asarray(f).ravel(), np.asarray(u).ravel()]

    sol = solve_ivp(rhs, (0.0, 2.0), np.r_[x0, 0.0, 0.0], method="RK45", rtol=1e-10, atol=1e-12)
    ref = sol.y[13:, -1] / 2.0
    got = np.asarray(stage_average_law_function(2.0, 0.05)(x0, v, p0, GAINS)).ravel()
    np.testing.assert_allclose(got, ref, atol=1e-5)
    sampled = np.asarray(cl(x0, v, p0, GAINS)[1]).ravel()
    assert np.max(np.abs(sampled - ref)) > 100 * np.max(np.abs(got - ref))  # the point of the option


def test_at_an_equilibrium_both_laws_give_its_input():
    """With v at the equilibrium's own outputs nothing moves: both laws return the equilibrium input."""
    x, u = equilibrium(1.1, 800.0)
    y = np.asarray(outputs_function()(x, p0)[0]).ravel()  # scaled (y1 p.u., y2 units of Q_r)
    for mode in ("sampled", "stage_average"):
        ctrl = LTVMPC(P0, 2.0, LTVMPCSettings(applied_input=mode))
        np.testing.assert_allclose(ctrl.applied_law(x, y[:2]), u, atol=1e-8)


def test_bad_applied_input_is_listed():
    with pytest.raises(ValueError, match="applied_input"):
        from_settings({"applied_input": "midpoint"}, ControllerContext(params=P0))


def _fig5(mode: str, duration_s: float):
    sc = load_scenario(REPO / "scenarios" / "fig5.toml",
                       [f"run.duration_s={duration_s}", 'plant.kind="python"',
                        f'controller.applied_input="{mode}"'])
    prep = prepare(sc)
    res = run(prep.plant, prep.controller, prep.reference, prep.settings)
    return score(res.recorder.trajectory(), sc)


def test_stage_average_input_tracks_better_on_the_fig5_case():
    """Fig. 5 case, first 480 s (t = −180 … 300 s): holding the law's mean instead of its sampled
    value follows the prediction's continuous inner loop, so y1 tracks the RegD reference better.
    Measured on the full 40-min run: 0.102 → 0.022 MW; the test asks for a factor of 2 on this window."""
    sampled, averaged = _fig5("sampled", 300.0), _fig5("stage_average", 300.0)
    assert averaged["y1_err_rms_mw"] < 0.5 * sampled["y1_err_rms_mw"]
    assert averaged["y2_dev_rms_mjps"] < 1e-6 and sampled["y2_dev_rms_mjps"] < 1e-6
