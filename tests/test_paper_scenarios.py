"""The paper's scenarios end to end through the master and the plant FMU, with the proposed controller.

Every run starts at t = −180 s at the nominal equilibrium (reference held at 5 MW until t = 0) and
follows the paper's RegD signal, as the scenario files say. Runs that a claim does not need in full
are shortened with an override of ``run.duration_s`` (the reason is given at each). The plant is the
FMU (the scenario's ``plant.kind``; the scenario layer falls back to the Python plant, with a warning,
only if no C compiler can build it).

Band tolerance 0.5 kPa: the QP holds the band on its prediction exactly, but the plant sees
the inner law's input held for 2 s (zero-order hold) while the prediction runs the inner loop
continuously, so the plant may cross the band by a fraction of a kPa
(measured 0.13 kPa).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import run
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import load_scenario
from districtfr.models.twosite.equations import outputs_function
from districtfr.models.twosite.equilibrium import equilibrium, equilibrium_at_input
from districtfr.models.twosite.params import TwoSiteParams

SCEN = REPO / "scenarios"
BAND = (730.0, 830.0)
BAND_TOL_KPA = 0.5


@functools.lru_cache(maxsize=None)
def trajectory(name: str, overrides: tuple[str, ...] = ()):
    """The recorded trajectory (pandas DataFrame) of scenario ``name`` with ``overrides``, in memory."""
    sc = load_scenario(SCEN / f"{name}.toml", overrides)
    prep = prepare(sc)
    try:
        res = run(prep.plant, prep.controller, prep.reference, prep.settings)
    finally:
        prep.plant.close()
    assert res.complete
    return res.trajectory()


def _failed_solves(t) -> int:
    return int(((t["status"] == "FALLBACK") & t["reason"].isin(["solver_failed", "stale"])).sum())


def _nominal_y2() -> float:
    x = equilibrium()[0]
    return float(np.asarray(outputs_function()(x, TwoSiteParams().vector())[1])[1, 0])


@pytest.mark.parametrize("name", ["fig6", "fig8_nolimit", "fig8_u1limit"])
def test_band_held_and_steam_flow_positive(name):
    """Figs. 6 and 8–9, full 40-min runs: mean pressure within 730–830 kPa up to 0.5 kPa, y2 > 0,
    no failed or stale solve."""
    t = trajectory(name)
    assert len(t) == 1290
    p = t["pressure_kpa"].to_numpy()
    assert p.min() >= BAND[0] - BAND_TOL_KPA and p.max() <= BAND[1] + BAND_TOL_KPA
    assert t["y2_mjps"].min() > 0.0
    assert _failed_solves(t) == 0
    # the band is really active (the runs are not trivially inside it): within 1 kPa of a limit
    assert ((p > BAND[1] - 1.0) | (p < BAND[0] + 1.0)).sum() > 20


def test_u1_limit_respected_and_y1_settles_at_point_b():
    """u1 ≤ 0.6: the applied input never exceeds it (nor the controller's command), and while the
    upper band is active and the reference is out of reach (t ≥ 600 s, pressure ≥ 829 kPa,
    y1_ref > B + 0.2 MW) y1 sits at point B (u1 = 0.6 on the equilibrium line, 5.4532 MW from the
    model). Median within 0.02 MW: the plant settles on the line up to the ZOH mismatch (measured
    0.001 MW); at the window's end the preview of a falling reference pulls y1 below B early, so the
    median, not the maximum, is the claim."""
    t = trajectory("fig8_u1limit")
    assert t["u1"].max() <= 0.6 + 1e-12 and t["u1_cmd"].max() <= 0.6 + 1e-12
    xB, _ = equilibrium_at_input(0.6)
    yB = float(np.asarray(outputs_function()(xB, TwoSiteParams().vector())[1])[0, 0])
    active = (t["t_s"] >= 600) & (t["pressure_kpa"] >= BAND[1] - 1.0) & (t["y1_ref_mw"] > yB + 0.2)
    assert active.sum() >= 50
    assert abs(float(np.median(t.loc[active, "y1_mw"])) - yB) < 0.02
    # without the limit y1 goes past B in the same period (the limit is what holds it there)
    free = trajectory("fig8_nolimit")
    assert free.loc[(free["t_s"] >= 200) & (free["t_s"] <= 560), "y1_mw"].max() > yB + 0.3


def test_without_pressure_constraint_the_pressure_leaves_the_band():
    """Fig. 5 (no band in the QP): the pressure leaves 730–830 kPa (at ≈ 514 s, up to ≈ 890 kPa).
    Shortened to t = 700 s: the claim is decided by then. With the correct cost y2 is regulated at the
    nominal 1.68667 MJ/s (tolerance 1e-4: the regulation error at constant reference is at
    round-off; the paper prints 1.6867)."""
    t = trajectory("fig5", ("run.duration_s=700.0",))
    assert t["pressure_kpa"].max() > BAND[1] + 10.0
    y2_warm = t.loc[(t["t_s"] >= -40) & (t["t_s"] < 0), "y2_mjps"]
    assert abs(y2_warm.mean() - _nominal_y2()) < 1e-4
    assert abs(_nominal_y2() - 1.6867) < 1e-4


def test_authors_input_weight_sign_biases_y2():
    """The authors' sign of the input-weight term settles y2 at their published 1.6791 MJ/s
    (tolerance 1e-4, the printed precision). The bias is the QP's fixed point at constant reference,
    reached within the 180-s warm-up, so the run stops at t = 0 (the full 40-min run ends at the same
    value to 5 digits)."""
    t = trajectory("fig5", ("run.duration_s=0.0", "controller.authors_input_weight_sign=true"))
    tail = t.loc[t["t_s"] >= -40, "y2_mjps"]
    assert abs(tail.mean() - 1.6791) < 1e-4
    assert tail.max() - tail.min() < 1e-5      # settled


def test_all_replication_options_reproduce_the_published_flow_reversal_and_overshoot():
    """All four replication options on the Figs. 8–9 limited run: the steam flow reverses (y2 < 0 for
    ≈ 26 s around 1,420 s in the published run) and the pressure overshoots the band by more than
    the 0.5-kPa tolerance (published 1.39 kPa). Shortened to t = 1,500 s, after both events.
    The default controller on the same run has neither (test above)."""
    t = trajectory("fig8_u1limit", ("run.duration_s=1500.0", "controller.authors_all=true"))
    rev = t["y2_mjps"] < 0
    assert 10 <= 2.0 * rev.sum() <= 60
    assert 1350 <= t.loc[rev, "t_s"].min() <= 1450
    assert t["pressure_kpa"].min() < BAND[0] - BAND_TOL_KPA


def test_min_heat_flow_extension_holds_the_floor():
    """The worked extension (y2 ≥ 1.4 MJ/s) on the Figs. 8–9 limited run, where y2 otherwise dips to
    ≈ 1.16 MJ/s: the plant's y2 stays above the floor up to 0.01 MJ/s (the floor holds on the
    prediction exactly; the plant's ZOH input differs slightly — measured 1.3999), the band still
    holds, nothing fails."""
    t = trajectory("min_heat_flow")
    assert t["y2_mjps"].min() >= 1.4 - 0.01
    assert trajectory("fig8_u1limit")["y2_mjps"].min() < 1.3
    p = t["pressure_kpa"]
    assert p.min() >= BAND[0] - BAND_TOL_KPA and p.max() <= BAND[1] + BAND_TOL_KPA
    assert _failed_solves(t) == 0


def _rms_after_zero(t, col, ref=None):
    d = t.loc[t["t_s"] >= 0]
    e = d[col] - (d[ref] if ref else 0.0)
    return float(np.sqrt(np.mean(e ** 2)))


def test_weight_study_shows_the_trade_off():
    """Fig. 7: more weight on y2 brings y2 nearer its set-point than Fig. 6 and tracks y1 worse;
    more weight on y1 (and y2's derivatives) tracks y1 better and lets y2 fluctuate more (measured
    RMS y1 error 0.717 / 0.694 / 0.540 MW, y2 deviation 0.003 / 0.027 / 0.193 MJ/s). Orderings only:
    the paper shows the trade-off, not numbers. The y1-weight run has exactly the settings of
    fig8_nolimit (checked), so that run is reused."""
    a = load_scenario(SCEN / "fig7_y1weight.toml")
    b = load_scenario(SCEN / "fig8_nolimit.toml")
    assert dict(a.controller.settings) == dict(b.controller.settings)
    assert a.constraints == b.constraints
    runs = {n: trajectory(n) for n in ("fig7_y2weight", "fig6", "fig8_nolimit")}
    y1 = {n: _rms_after_zero(t, "y1_mw", "y1_ref_mw") for n, t in runs.items()}
    y2 = {n: _rms_after_zero(t, "y2_mjps", "y2_ref_mjps") for n, t in runs.items()}
    assert y2["fig7_y2weight"] < y2["fig6"] < y2["fig8_nolimit"]
    assert y1["fig7_y2weight"] > y1["fig6"] > y1["fig8_nolimit"]
    t = runs["fig7_y2weight"]
    assert t["pressure_kpa"].min() >= BAND[0] - BAND_TOL_KPA
    assert t["pressure_kpa"].max() <= BAND[1] + BAND_TOL_KPA


def test_pause_and_resume_continue_exactly():
    """A run paused at step 40 and resumed in a *fresh* plant and controller from its checkpoint
    (state vector and the controller's plan, via get_state/set_state) equals the uninterrupted run.
    Tolerance 1e-6 in u: the only difference is OSQP's warm start (a new solver instance), which moves
    the solution within its 1e-7 tolerances (polished)."""
    import dataclasses
    over = ("run.duration_s=60.0",)
    whole = trajectory("fig6", over)
    sc = load_scenario(SCEN / "fig6.toml", over)
    prep = prepare(sc)
    try:
        first = run(prep.plant, prep.controller, prep.reference,
                    dataclasses.replace(prep.settings, stop_after=40))
    finally:
        prep.plant.close()
    assert first.checkpoint.controller_state is not None
    prep2 = prepare(sc)
    try:
        second = run(prep2.plant, prep2.controller, prep2.reference, prep2.settings,
                     start=dataclasses.replace(first.checkpoint, plant_state=None))
    finally:
        prep2.plant.close()
    joined = np.r_[first.trajectory()["u1"].to_numpy(), second.trajectory()["u1"].to_numpy()]
    np.testing.assert_allclose(joined, whole["u1"].to_numpy(), atol=1e-6)


def test_backoff_margin_keeps_the_plant_inside_the_band():
    """A remedy for the ZOH mismatch: a 0.5-kPa back-off on the prediction keeps the
    plant itself inside 730–830 kPa (no tolerance), where the plain Fig. 6 run crosses it by
    0.13 kPa (above). Shortened to t = 900 s: the upper band is active over ≈ 520–850 s; the margin,
    larger than the measured crossing, is what the claim rests on."""
    t = trajectory("fig6", ("run.duration_s=900.0", "controller.backoff_kpa=0.5"))
    plain = trajectory("fig6")
    assert plain.loc[plain["t_s"] <= 900, "pressure_kpa"].max() > BAND[1]
    assert t["pressure_kpa"].max() <= BAND[1]
    assert t["pressure_kpa"].max() > BAND[1] - 1.0      # still uses the band (margin 0.5 kPa)
    assert _failed_solves(t) == 0
