"""The headers' safety valves (``k_relief``, ``p_relief``): nothing changes below the set pressure,
and above it the valves vent what the units make too much of, so no input can take a header to an
impossible pressure. References: the model without valves (bit for bit below the set pressure), the
steady-state heat balance, and the no-valve pressure ramp S/(e1 + e2)."""
from __future__ import annotations

import numpy as np
import pytest

from districtfr.models.twosite.equations import rhs_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams, derived
from districtfr.models.twosite.plant import PLANT, PythonPlant

VALVES = TwoSiteParams(k_relief=600.0)


def test_below_the_set_pressure_the_valves_change_nothing_bit_for_bit():
    f = rhs_function()
    rng = np.random.default_rng(7)
    x0 = np.asarray(equilibrium(P=VALVES)[0], float)
    D = derived(VALVES)
    for _ in range(200):
        x = x0 + rng.normal(0, 0.05, 13)
        x[[10, 11]] = (rng.uniform(600e3, 849.9e3, 2) - D.p_origin) / D.p_r
        u = rng.uniform(0, 1, 2)
        a = np.asarray(f(x, u, VALVES.vector())).ravel()
        b = np.asarray(f(x, u, TwoSiteParams().vector())).ravel()
        assert np.array_equal(a, b)


def test_full_fuel_held_is_vented_by_the_valves_and_ramps_the_pressure_without_them():
    """u = (1, 1) from the nominal point for 1 h. Without valves the mean pressure ramps at the
    surplus S over the storage (e1 + e2); with them it settles where the vented heat equals S,
    every header below 860 kPa."""
    runs = {}
    for name, P in (("none", TwoSiteParams()), ("valves", VALVES)):
        x0, _ = equilibrium(P=P)
        plant = PythonPlant(P, x0=x0)
        p = []
        Dp = derived(P)
        for _ in range(1800):
            x = plant.step(np.array([1.0, 1.0]), 2.0)
            p.append((Dp.p_origin + Dp.p_r * np.asarray(x)[[10, 11]]) / 1e3)
        runs[name] = (plant, np.array(p))
    P = VALVES
    D = derived(P)
    surplus_w = (P.k_h1 + P.k_h2 - P.Q_L1 - P.Q_L2) * 1e6            # full fuel: Q = k_h (beta = 0)
    _, p_none = runs["none"]
    ramp = np.diff(p_none.mean(axis=1)[-600:]).mean() / 2.0 * 1e3      # Pa/s over the last 20 min
    assert ramp == pytest.approx(surplus_w / (P.e1 + P.e2), rel=1e-3)
    assert p_none.max() > 2000.0
    plant, p_valves = runs["valves"]
    assert p_valves.max() < 860.0
    vented_w = P.k_relief * np.maximum(0.0, p_valves[-1] * 1e3 - P.p_relief).sum()
    assert vented_w == pytest.approx(surplus_w, rel=1e-3)
    assert D.p_origin < P.p_relief


def test_the_plant_description_names_the_set_pressure_and_runs_score_the_time_relieving():
    assert PLANT.relief_set_kpa(TwoSiteParams()) is None                 # the paper's plant: none
    assert PLANT.relief_set_kpa(VALVES) == 850.0
    import pandas as pd

    from districtfr.cosim.metrics import compute_metrics
    t = np.arange(0.0, 100.0, 2.0)
    p1 = np.where(t >= 60.0, 852.0, 800.0)
    traj = pd.DataFrame({"k": np.arange(len(t)), "t_s": t, "signal": 0.0, "y1_ref_mw": 5.0, "y1_mw": 5.0,
                         "y2_ref_mjps": 1.687, "y2_mjps": 1.687, "pressure_kpa": (p1 + 800.0) / 2,
                         "p1_kpa": p1, "p2_kpa": 800.0, "u1": 0.5, "u2": 0.4, "status": "OK"})
    m = compute_metrics(traj, model=PLANT, band_kpa=(730.0, 830.0), relief_kpa=850.0)
    assert m["p1_relief_time_s"] == 40.0 and m["p2_relief_time_s"] == 0.0
    assert "p1_relief_time_s" not in compute_metrics(traj, model=PLANT, band_kpa=(730.0, 830.0))


def test_the_valves_cap_a_runaway_that_the_safe_law_alone_would_not():
    """Generator 1 on a tie too weak for its power slips poles; the safe law restricted to its LQR
    (the heat-balance mode never entered) opens both fuel valves. With the headers' valves the
    pressure stops below 860 kPa, and the run's metrics count the time each valve vented."""
    from districtfr.controllers.ltv_mpc import LTVMPC
    from districtfr.core.paths import shared_data_dir
    from districtfr.cosim.loop.master import MasterSettings, run
    from districtfr.cosim.loop.supervisor import Supervisor
    from districtfr.cosim.market.pjm import load_regd
    from districtfr.cosim.runs import score
    from tests.helpers import paper_reference

    weak = TwoSiteParams(B10=0.6, k_relief=600.0)
    sup = Supervisor.for_plant(PLANT, weak, band_kpa=(730.0, 830.0))
    sup.safety.law._margin_kpa = 1e9
    ref = paper_reference(load_regd(shared_data_dir() / "regd_paper_40min_2s.csv"))
    x0, _ = equilibrium(P=TwoSiteParams())
    res = run(PythonPlant(weak), LTVMPC(TwoSiteParams()), ref, MasterSettings(n_steps=900, x0=x0, t0_s=0.0),
              supervisor=sup)
    tr = res.trajectory()
    assert res.status.startswith("tripped") and tr["delta1"].abs().max() > 100.0
    p = tr[["p1_kpa", "p2_kpa"]].to_numpy()
    assert p.max() < 860.0 and p.max() > 850.0                    # the valves, not the law, hold it
    m = score(tr, {"plant": {"params": {"B10": 0.6, "k_relief": 600.0}}})
    assert m["p1_relief_time_s"] > 60.0 and m["p2_relief_time_s"] > 60.0
