"""Formulation terms named in scenario files ([[controller.terms]]) reach the CVXPY problem; the
regulation terms do what they say on a closed-loop step; bad names are listed."""
from __future__ import annotations

import numpy as np
import pytest

from districtfr.core.paths import REPO
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import ScenarioError, load_scenario
from districtfr.models.twosite.params import TwoSiteParams, derived
from tests.helpers import measurement, preview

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
    from districtfr.models.twosite.equilibrium import equilibrium

    def first_plan(ctrl):
        x, _ = equilibrium()
        m = measurement(0, 0.0, x, 5.0, 1.687, 780.0)
        n = ctrl.preview_length
        pv = preview(0.0, 2.0, np.full(n, 6.0), np.full(n, 1.687), np.full(n, 0.5))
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
    from districtfr.models.twosite.equilibrium import equilibrium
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


def _band_controller(linearization, band, more=()):
    """regulation_day's terms with each site's band ``band`` [kPa] (python plant, a short run)."""
    terms = ('controller.terms=[{name = "heat_flow_range", min_mjps = 0.3, max_mjps = 3.5}, '
             f'{{name = "site_pressure_band", band_kpa = {band}, linearization = "{linearization}"}}]')
    prep = prepare(load_scenario(REPO / "scenarios" / "regulation_day.toml",
                                 [*SHORT, "plant.kind=python", terms, *more]))
    prep.plant.close()
    return prep.controller


def _plan_against_the_model(ctrl, steps=4):
    """Four closed-loop decisions at the equilibrium towards 6.5 MW; the QP's (z, w) at the last
    one and the nonlinear trajectory of the model under the plan it returned."""
    from districtfr.models.twosite.equilibrium import equilibrium

    x, _ = equilibrium()
    m = measurement(0, 0.0, x, 5.0, 1.687, 780.0)
    n = ctrl.preview_length
    ctrl.reset(m)
    for k in range(steps):
        pv = preview(2.0 * k, 2.0, np.full(n, 6.5), np.full(n, 1.687), np.full(n, 0.75))
        before = np.asarray(ctrl._plan).copy()
        ctrl.decide(m, pv)
    V = ctrl.qp.vars
    # the nominal y2 of the last decision: the plan before it, shifted by one stage (copied: the
    # linearizer's outputs are views of its buffers)
    ctrl.last_nominal_y2 = ctrl.lin(x, np.concatenate((before[1:], before[-1:]))).z[1:, 5].copy()
    return V.z.value.copy(), V.w.value.copy(), ctrl.lin(x, np.asarray(ctrl._plan)).X


def test_site_pressures_are_exact_functions_of_the_predicted_states():
    """Δ = k_F (z₅/k_Q)² + t_h3 z₆/k_Q equals p̃1 − p̃2 of the model's states along a nonlinear
    trajectory on which y2 moves (U̇ ≠ 0), not only at the equilibrium."""
    D = derived(TwoSiteParams())
    ctrl = _band_controller("nominal", [770.0, 780.9])
    _, _, X = _plan_against_the_model(ctrl)
    lin = ctrl.lin(X[0], np.asarray(ctrl._plan))
    z = lin.z
    assert np.ptp(z[:, 5]) * D.q_unit_mjps > 0.1 and np.abs(z[:, 6]).max() > 1e-3   # y2 moves
    delta = D.k_F * (z[:, 5] / D.k_Q) ** 2 + D.t_h3 * z[:, 6] / D.k_Q
    np.testing.assert_allclose(delta, lin.X[:, 10] - lin.X[:, 11], rtol=0, atol=1e-9)


def test_site_rows_linearized_along_the_nominal_hold_the_nonlinear_p1_at_the_edge():
    """The upper site row active (site band top 780.9 kPa, just above p1 at the equilibrium): the
    nonlinear model's p1 under the returned plan (states integrated by the model, not the row's
    formula) stays within 0.05 kPa of the edge and of the row's own value (w₄ + Δ_lin)/2 with
    Δ_lin the tangent at the nominal's y2; the fixed secant over [0.3, 3.5] MJ/s keeps it ≥ 0.2 kPa
    below the edge (its conservatism, ≤ k_F (b − a)²/(4 k_Q²)/2 ≈ 0.6 kPa)."""
    D = derived(TwoSiteParams())
    kpa = lambda s: (D.p_origin + D.p_r * np.asarray(s)) / 1e3   # noqa: E731
    hi = 780.9
    ctrl = _band_controller("nominal", [770.0, hi])
    z, w, X = _plan_against_the_model(ctrl)
    p1_model = kpa(X[1:, 10])
    slope = ctrl.qp.term_parameters["site_pressure_band.slope"].value
    ybar_sq = ctrl.qp.term_parameters["site_pressure_band.ybar_sq"].value
    ybar = ctrl.last_nominal_y2                                 # linearized at this step's nominal
    np.testing.assert_allclose(slope, 2 * ybar, rtol=1e-12)
    np.testing.assert_allclose(ybar_sq, ybar**2, rtol=1e-12)
    d_lin = D.k_F * (slope * z[1:, 5] - ybar_sq) / D.k_Q**2 + D.t_h3 * z[1:, 6] / D.k_Q
    p1_row = kpa((w[1:, 3] + d_lin) / 2)
    assert p1_row.max() == pytest.approx(hi, abs=1e-3)          # the row is active
    assert np.abs(p1_model - p1_row).max() < 0.05
    assert p1_model.max() == pytest.approx(hi, abs=0.05)
    _, _, Xs = _plan_against_the_model(_band_controller("secant", [770.0, hi]))
    assert kpa(Xs[1:, 10]).max() < hi - 0.2


def test_rows_linearized_along_the_nominal_are_the_same_on_the_condensed_and_cvxpy_paths():
    """The per-step Parameters (coefficients of z₅ in the site rows) reach the condensed QP (DAQP,
    through the tabulated data map) as they reach CVXPY's own problem.solve: the same plans with
    the row active."""
    plans = {}
    for path in ("condensed", "cvxpy"):
        ctrl = _band_controller("nominal", [770.0, 780.9], [f'controller.qp_path="{path}"'])
        _plan_against_the_model(ctrl)
        plans[path] = np.asarray(ctrl._plan)
    np.testing.assert_allclose(plans["condensed"], plans["cvxpy"], rtol=0, atol=1e-5)


@pytest.mark.slow
def test_the_heat_flow_range_bounds_the_set_point_so_the_fuel_valves_do_not_chatter_at_the_floor(tmp_path):
    """regulation_day_keep_out on 07-16 to t = 1,500 s: y2 reaches its 0.15-MJ/s floor at t ≈ 1,200 s.
    With the floor on the sampled prediction only (min_heat_flow, the same 0.15 MJ/s) the plan swings
    y2's set-point between ≈ 0 and 0.33 MJ/s every step: both inputs reverse on most steps and y2
    dips below the floor between the samples' checks. The heat_flow_range term also bounds the
    set-point: no reversal, y2 at or above its floor."""
    from districtfr.cosim.runs import run_scenario

    base = ["run.duration_s=1500", "plant.kind=python"]
    only_samples = ['controller.terms=[{name = "min_heat_flow", floor_mjps = 0.15}, '
                    '{name = "site_pressure_band", penalty_per_kpa = 100.0, linearization = "nominal"}, '
                    '{name = "pressure_keep_out", margin_kpa = 25.0, weight = 0.01}]']
    runs = {}
    for label, sets in (("range", base), ("samples only", [*base, *only_samples])):
        sc = load_scenario(REPO / "scenarios" / "regulation_day_keep_out.toml", sets)
        res = run_scenario(sc, run_dir=tmp_path / label.replace(" ", "_"), figures=False)
        assert res.status == "complete", (label, res.status)
        runs[label] = res
    traj = runs["range"].trajectory()
    late = traj[traj["t_s"] >= 1100]
    assert late["y2_mjps"].min() < 0.16                   # the floor is reached in this window
    du = np.diff(late["u2"].to_numpy())
    reversals = int(((du[1:] * du[:-1] < 0) & (np.abs(du[1:]) > 0.01)).sum())
    assert reversals <= 2 and runs["range"].metrics["u2_chatter_max_per_10min"] <= 10
    assert traj.loc[traj["t_s"] >= 0, "y2_mjps"].min() >= 0.15 - 1e-6
    # the formulation that bounds only the samples chatters in the same window
    assert runs["samples only"].metrics["u2_chatter_max_per_10min"] > 50
    assert runs["samples only"].metrics["y1_err_rms_mw"] == pytest.approx(runs["range"].metrics["y1_err_rms_mw"],
                                                                          rel=0.1)
