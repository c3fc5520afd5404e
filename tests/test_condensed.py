"""The condensed QP path (controllers/ltv_mpc/condensed.py) against the polished direct OSQP path.

Oracle: the direct path (OSQP, polished: the exact solution of its active set) on the same data.
Tolerances: DAQP returns the exact solution of its final active set, so the plans agree to round-off
(1e-8 asserted, measured ≈ 1e-13); the interior-point and ADMM solvers of the condensed QP are held to
their tolerances (1e-6). The band-breaking case starts 3 kPa below the band, where the band cannot
be held on the first steps (the slack must be positive) and the slack's zero curvature matters.
"""
from __future__ import annotations

import numpy as np
import pytest

from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings, from_settings
from districtfr.controllers.ltv_mpc.condensed import CONDENSED_SOLVERS, CondensingError
from districtfr.controllers.terms import min_heat_flow
from districtfr.core.contract import ControllerContext, SolveStatus
from districtfr.models.twosite.equations import outputs_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from districtfr.models.twosite.plant import PythonPlant
from tests.doubles import inject
from tests.helpers import measurement, preview

PV = TwoSiteParams().vector()
Y2 = 1.6866666666666668


def _m(x, k=0, t=0.0):
    y = np.asarray(outputs_function()(x, PV)[1]).ravel()
    return measurement(k, t, x, y[0], y[1], y[2])


def _pv(y1_mw, t=0.0):
    return preview(t, 2.0, np.full(6, float(y1_mw)), np.full(6, Y2), np.zeros(6))


def _lockstep(ctrls, x0, n, y1=lambda k: 5.0 + 2.0 * np.sin(0.3 * k)):
    """Plant driven by ctrls[0]; every controller decides on the same measurements."""
    plant = PythonPlant(TwoSiteParams(), x0=x0)
    for c in ctrls:
        c.reset(_m(plant.x))
    out = []
    for k in range(n):
        m = _m(plant.x, k, 2.0 * k)
        ds = [c.decide(m, _pv(y1(k), m.t_s)) for c in ctrls]
        out.append((ds, [c._plan.copy() for c in ctrls]))
        plant.step(ds[0].u, 2.0)
    return out


def test_band_that_must_be_broken_agrees_with_the_direct_path():
    """From 3 kPa below the band the slack is positive on the first steps (the L1 penalty's zero
    curvature): DAQP's plans equal the polished OSQP plans to 1e-8, slack and objective too."""
    x0 = equilibrium(mean_pressure_kpa=727.0)[0]
    out = _lockstep([LTVMPC(), LTVMPC(settings=LTVMPCSettings(qp_path="condensed"))], x0, 8)
    assert out[0][0][0].info["slack_kpa"] > 0.5            # the band is broken on the plan
    for k, (ds, plans) in enumerate(out):
        a, b = ds
        assert not a.status.is_fallback or a.reason == "nominal_restart"
        assert b.status is a.status and b.info["qp_backend"] == "condensed/daqp"
        np.testing.assert_allclose(plans[1], plans[0], atol=1e-8, rtol=0, err_msg=f"step {k}")
        assert abs(b.info["slack_kpa"] - a.info["slack_kpa"]) <= 1e-8
        assert abs(b.info["objective"] - a.info["objective"]) <= 1e-8 * max(1.0, abs(a.info["objective"]))


def test_forced_solver_failure_falls_back_to_osqp_and_is_recorded():
    c = LTVMPC(settings=LTVMPCSettings(qp_path="condensed"))
    ref = LTVMPC()
    x = equilibrium()[0]
    for ctrl in (c, ref):
        ctrl.reset(_m(x))
        ctrl.decide(_m(x), _pv(5.5))
    inject(c.qp, "solver_failure")
    d = c.decide(_m(x, 1, 2.0), _pv(6.0))
    ref.decide(_m(x, 1, 2.0), _pv(6.0))
    assert d.status is SolveStatus.OK                          # the OSQP fallback solved it
    assert d.info["qp_backend"] == "direct (after condensed/daqp: stopped (injected fault))"
    assert d.info["qp_backend_fallbacks"] == 1 and d.info["fallbacks"] == 0
    np.testing.assert_allclose(c._plan, ref._plan, atol=1e-8)
    d2 = c.decide(_m(x, 2, 4.0), _pv(6.0))                     # and the fast path is back
    assert d2.info["qp_backend"] == "condensed/daqp" and d2.info["qp_backend_fallbacks"] == 1


def test_stale_condensed_data_is_rejected_by_the_verification():
    """The plan verification applies unchanged: a solve on the previous step's condensed data is
    caught and the controller falls back to the shifted plan."""
    c = LTVMPC(settings=LTVMPCSettings(qp_path="condensed"))
    x = equilibrium()[0]
    c.reset(_m(x))
    c.decide(_m(x), _pv(5.0))
    assert c.decide(_m(x, 1, 2.0), _pv(6.0)).status is SolveStatus.OK   # a new nominal plan
    plan = c._plan.copy()
    inject(c.qp, "stale")
    d = c.decide(_m(x, 2, 4.0), _pv(4.0))
    assert d.status is SolveStatus.FALLBACK and d.reason == "stale" and d.info["qp_residual"] > 1.0
    np.testing.assert_allclose(c._plan, np.vstack([plan[1:], plan[-1:]]))


@pytest.mark.parametrize("solver", [s for s in CONDENSED_SOLVERS if s != "daqp"])
def test_other_condensed_solvers_solve_the_same_qp(solver):
    """One setting away: each other dense solver on the condensed QP, with a user term (a floor on
    y2 that binds) to show the condensing takes terms along, to 1e-6 of the polished direct plan."""
    x0 = equilibrium(mean_pressure_kpa=728.0)[0]
    terms = [min_heat_flow(1.70)]
    out = _lockstep([LTVMPC(terms=terms),
                     LTVMPC(settings=LTVMPCSettings(qp_path="condensed", qp_solver=solver), terms=terms)],
                    x0, 3)
    for ds, plans in out:
        assert ds[1].info["qp_backend"] == f"condensed/{solver}", ds[1].info["qp_backend"]
        np.testing.assert_allclose(plans[1], plans[0], atol=1e-6, rtol=0)


def test_settings_select_path_and_solver():
    ctx = ControllerContext(params=TwoSiteParams())
    c = from_settings({"qp_path": "condensed", "qp_solver": "proxsuite"}, ctx)
    assert c.qp.backend.name == "condensed/proxsuite"
    with pytest.raises(ValueError, match="qp_solver"):
        from_settings({"qp_solver": "gurobi"}, ctx)


def test_a_term_with_an_undetermined_variable_cannot_be_condensed():
    import cvxpy as cp

    from districtfr.controllers.terms import Term, TermParts

    def qp(m):
        a, b = cp.Variable(name="a"), cp.Variable(name="b")
        return TermParts(cost=cp.sum_squares(m.v[0, 0] - a) + cp.sum_squares(b), constraints=[a == b + 1.0],
                         variables={"a": a, "b": b})
    with pytest.raises(CondensingError):
        LTVMPC(settings=LTVMPCSettings(qp_path="condensed"), terms=[Term("two_vars_one_row", qp=qp)])
