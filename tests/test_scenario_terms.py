"""Formulation terms named in scenario files ([[controller.terms]]) reach the CVXPY problem; the
regulation terms do what they say on a closed-loop step; bad names are listed."""
from __future__ import annotations

import numpy as np
import pytest

from cosim.scenario import REPO, ScenarioError, load_scenario, prepare
from models.twosite.params import TwoSiteParams, derived

FIG6 = REPO / "scenarios" / "fig6.toml"
SHORT = ["run.t_start_s=0", "run.duration_s=20"]


def _controller(sets):
    prep = prepare(load_scenario(FIG6, [*SHORT, *sets]))
    prep.plant.close()
    return prep.controller


def test_named_and_imported_terms_reach_the_cvxpy_problem():
    ctrl = _controller(['controller.terms=[{name = "heat_flow_range", min_mjps = 0.5, max_mjps = 1.6},'
                        ' {import = "tests.data.user_term:y1_cap", max_mw = 5.5}]'])
    names = [t.name for t in ctrl.qp.terms]
    assert names[-2:] == ["heat_flow_range", "y1_cap"]
    assert ctrl.qp.term("heat_flow_range").settings == {"min_mjps": 0.5, "max_mjps": 1.6}
    problem_ids = {c.id for c in ctrl.qp.cvxpy_problem.constraints}
    for name in ("heat_flow_range", "y1_cap"):
        parts = ctrl.qp.parts(name)
        assert parts.constraints and {c.id for c in parts.constraints} <= problem_ids


def test_a_named_term_changes_the_plan():
    """y2 ≤ 1.6 MJ/s below the nominal 1.687: the plan the QP returns obeys the ceiling, the same
    scenario without the term does not."""
    from models.contract import Measurement, Preview
    from models.twosite.equilibrium import equilibrium

    def first_plan(ctrl):
        x, _ = equilibrium()
        m = Measurement(k=0, t_s=0.0, x=x, y1_mw=5.0, y2_mjps=1.687, pressure_kpa=780.0)
        n = ctrl.preview_length
        pv = Preview(t_s=0.0, dt_s=2.0, y1_mw=np.full(n, 6.0), y2_mjps=np.full(n, 1.687), regd=np.full(n, 0.5))
        ctrl.reset(m)
        ctrl.decide(m, pv)
        return ctrl.qp.vars.y2_mjps.value

    free = first_plan(_controller([]))
    capped = first_plan(_controller(['controller.terms=[{name = "heat_flow_range", min_mjps = 0.5, '
                                     'max_mjps = 1.6}]']))
    assert free.max() > 1.6 + 1e-3
    assert capped.max() <= 1.6 + 1e-4


def test_bad_term_names_and_settings_are_listed():
    with pytest.raises(ScenarioError) as ei:
        _controller(['controller.terms=[{name = "no_such_term"}, {name = "heat_flow_range", floor = 1},'
                     ' {import = "tests.data.user_term:nope"}, {min_mjps = 1}]'])
    text = str(ei.value)
    assert "terms[0].name: unknown term 'no_such_term' (known:" in text and "site_pressure_band" in text
    assert "terms[1]: term 'heat_flow_range': unknown setting(s) floor" in text
    assert "terms[2].import: cannot import 'tests.data.user_term:nope'" in text
    assert "terms[3]: give either name" in text


def test_site_pressure_rows_bound_each_site_from_the_pipe_momentum_equation():
    """Δ = p̃1 − p̃2 = k_F U² + t_h3 U̇ at the nominal equilibrium (U̇ = 0) against the states; the
    secant bound is above Δ and the tangent below it over the y2 range."""
    from models.twosite.equilibrium import equilibrium
    P = TwoSiteParams()
    D = derived(P)
    x, _ = equilibrium()
    y2 = D.k_Q * x[12]                                  # scaled heat flow = z₅
    delta = D.k_F * (y2 / D.k_Q) ** 2
    assert delta == pytest.approx(x[10] - x[11], rel=1e-9)
    a, b = 0.3 / D.q_unit_mjps, 3.5 / D.q_unit_mjps
    c = (a + b) / 2
    for yy in np.linspace(a, b, 7):
        true = D.k_F * (yy / D.k_Q) ** 2
        assert D.k_F * ((a + b) * yy - a * b) / D.k_Q**2 >= true - 1e-12
        assert D.k_F * (2 * c * yy - c * c) / D.k_Q**2 <= true + 1e-12
