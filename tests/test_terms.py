"""Formulation terms (controllers/terms.py): lookup by name, built-in terms on the same mechanism as
user terms, Parameters updated per step without a rebuild, and the same terms in the NMPC.

Oracles: a problem rebuilt from scratch with the new numbers (the per-step update must give its plan,
1e-6 = solver accuracy at eps 1e-7 with polishing), and the constraint itself on the prediction.
"""
from __future__ import annotations

import numpy as np
import pytest

from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings
from districtfr.controllers.ltv_mpc.problem import MPCProblem, QPSettings, StageData
from districtfr.controllers.nmpc import NMPC, NMPCSettings
from districtfr.controllers.terms import Term, TermParts, make_term, min_heat_flow, term_names
from districtfr.controllers.tracking import dare, outer_model, reference_trajectory
from districtfr.core.contract import SolveStatus
from districtfr.models.twosite.equations import NU, NX, outputs_function
from districtfr.models.twosite.equilibrium import equilibrium, input_limit_halfplanes
from districtfr.models.twosite.params import TwoSiteParams
from tests.helpers import measurement, preview

TS, Y2 = 2.0, 1.6866666666666668
PV = TwoSiteParams().vector()


def _measurement(x, k=0, t=0.0):
    y = np.asarray(outputs_function()(x, PV)[1]).ravel()
    return measurement(k, t, x, y[0], y[1], y[2])


def _preview(y1_mw, n=6, t=0.0):
    y1 = np.full(n, float(y1_mw))
    return preview(t, TS, y1, np.full(n, Y2), (y1 - 5.0) / 2.0)


def test_registry_names_and_errors():
    for name in ("tracking", "terminal", "input", "input_limits", "pressure_band", "min_heat_flow",
                 "input_rate_penalty"):
        assert name in term_names()
    t = make_term("min_heat_flow", {"floor_mjps": 1.2})
    assert t.name == "min_heat_flow" and t.settings == {"floor_mjps": 1.2}
    with pytest.raises(ValueError, match="unknown term 'nope'.*min_heat_flow"):
        make_term("nope", {})
    with pytest.raises(ValueError, match="unknown setting.*floor.*missing setting.*floor_mjps"):
        make_term("min_heat_flow", {"floor": 1.2})


def test_builtin_terms_in_order_and_user_terms_after_them():
    c = LTVMPC(terms=[min_heat_flow(1.2)], extra_cost=[lambda m: 0.0 * m.v[0, 0]])
    names = [t.name for t in c.qp.terms]
    assert names[:5] == ["tracking", "terminal", "input", "input_limits", "pressure_band"]
    assert names[5].startswith("cost:") and names[6] == "min_heat_flow"
    assert all(t.builtin for t in c.qp.terms[:5]) and not any(t.builtin for t in c.qp.terms[5:])
    assert c.qp.parts("pressure_band").variables["slack"] is c.qp.vars.slack
    with pytest.raises(ValueError, match="share the name"):
        LTVMPC(terms=[min_heat_flow(1.2), min_heat_flow(1.3)])


def _data(s1):
    rng = np.random.default_rng(7)
    zd, vd = reference_trajectory(np.full(6, s1), np.full(6, Y2), 5, TS, (5, 4))
    return StageData(z0=zd[0] + 0.01 * rng.standard_normal(9), w0=0.05 * rng.standard_normal(4),
                     zd=zd, vd=vd, Fz=0.05 * rng.standard_normal((5, 4, 9)),
                     Fw=np.eye(4) + 0.05 * rng.standard_normal((5, 4, 4)),
                     Gw=0.05 * rng.standard_normal((5, 4, 2)), wt=0.01 * rng.standard_normal((5, 4)),
                     w4_band=(-50.0, 50.0))


@pytest.mark.parametrize("path", ["direct", "cvxpy", "condensed"])
def test_parametric_input_limits_update_without_rebuild_equal_a_rebuilt_problem(path):
    """The half-planes as Parameters: switching u1 ≤ 1 to u1 ≤ 0.6 per step by set_parameter gives
    the plan of a problem built with the 0.6 limit (which binds: y1 reference 1.3 p.u. is above the
    u1 ≤ 0.6 line's 1.21 p.u. at the y2 set-point)."""
    om, c = outer_model(TS), LTVMPC(settings=LTVMPCSettings(pressure_band_kpa=None))
    Q, R = np.array([10, 1, 1, 1, 1, 10, 1, 1, 1.0]), np.array([0.01, 0.01])

    def problem(hps, parametric):
        st = QPSettings(Q_z=Q, R=R, P_z=dare(om.F, om.G, np.diag(Q), np.diag(R)), halfplanes=hps,
                        pressure_band=False, parametric_limits=parametric, qp_path=path)
        return MPCProblem(5, TS, om.F, om.G, c.units, st)

    wide, tight = input_limit_halfplanes((0, 0), (1, 1)), input_limit_halfplanes((0, 0), (0.6, 1))
    upd, ref = problem(wide, True), problem(tight, False)
    d = _data(1.3)
    upd.set_data(d)
    free = upd.solve()
    assert free.ok
    upd.set_parameter("input_limits.coef", ref.hp_rows)
    upd.set_parameter("input_limits.rhs", ref.hp_rhs)
    upd.set_data(d)
    ref.set_data(d)
    a, b = upd.solve(), ref.solve()
    assert a.ok and b.ok
    np.testing.assert_allclose(a.v, b.v, atol=1e-6)
    assert np.max(np.abs(a.v - free.v)) > 1e-2               # the new limit changed the plan
    g = a.z[1:, [0, 5]] @ ref.hp_rows.T - ref.hp_rhs
    assert g.max() > -1e-6 and g.max() < 1e-6                # and it binds, and holds
    # the verification reads the current values: the old (free) plan now violates them
    assert upd.verify(free.v, free.z, free.w, None) > 1.0
    with pytest.raises(KeyError, match="input_limits.rhs"):
        ref.set_parameter("input_limits.rhs", ref.hp_rhs)
    with pytest.raises(ValueError, match="Invalid dimensions"):
        upd.set_parameter("input_limits.rhs", ref.hp_rhs[:-1])


def _nmpc_y2_plan(ctrl):
    wb = ctrl._plan.w.reshape(-1, ctrl.block_w)
    return np.array([float(np.asarray(outputs_function()(x, PV)[1])[1, 0]) for x in wb[:, NU:NU + NX]])


def test_nmpc_takes_the_same_term_and_it_binds():
    """min_heat_flow on the NMPC: y2 ≥ floor on its nonlinear prediction (IPOPT tol 1e-8: 1e-6),
    where the same NMPC without the term goes below it."""
    floor = 1.75
    x = equilibrium()[0]
    runs = {}
    for key, terms in (("floor", (min_heat_flow(floor),)), ("free", ())):
        ctrl = NMPC(settings=NMPCSettings(), terms=terms)
        ctrl.reset(_measurement(x))
        d = ctrl.decide(_measurement(x), _preview(5.5))
        assert d.status is SolveStatus.OK, d.info
        runs[key] = _nmpc_y2_plan(ctrl)
        if terms:   # the warm-started second step keeps it (the terms' multipliers shift too)
            d = ctrl.decide(_measurement(x, 1, 2.0), _preview(5.5))
            assert d.status is SolveStatus.OK
            assert _nmpc_y2_plan(ctrl).min() >= floor - 1e-6
    assert runs["floor"].min() >= floor - 1e-6
    assert runs["free"].min() < floor - 0.01


def test_nmpc_refuses_a_qp_only_term():
    only_qp = Term("qp_only", qp=lambda m: TermParts())
    with pytest.raises(ValueError, match="qp_only"):
        NMPC(terms=(only_qp,))
