"""The safety supervisor: trips, the safe law, recovery, and the run's status and exit code."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.linalg

from districtfr.controllers.ltv_mpc import LTVMPC
from districtfr.core.contract import Decision, SolveStatus
from districtfr.core.paths import shared_data_dir
from districtfr.cosim.loop.master import MasterSettings, run
from districtfr.cosim.loop.supervisor import EXIT_TRIPPED, Supervisor, SupervisorSettings
from districtfr.cosim.market.pjm import load_regd
from districtfr.models.twosite.equations import rhs_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams, derived
from districtfr.models.twosite.plant import PLANT, PythonPlant
from districtfr.models.twosite.safety import SafeLaw
from tests.helpers import paper_reference

P = TwoSiteParams()
D = derived(P)
X_EQ = np.asarray(equilibrium(P=P)[0], float)


def start_at(mean_kpa: float) -> np.ndarray:
    """The nominal equilibrium with both site pressures moved so that the mean is ``mean_kpa``."""
    x = X_EQ.copy()
    shift = (mean_kpa * 1e3 - D.p_origin) / D.p_r - 0.5 * (x[10] + x[11])
    x[10] += shift
    x[11] += shift
    return x


@pytest.fixture(scope="module")
def reference():
    return paper_reference(load_regd(shared_data_dir() / "regd_paper_40min_2s.csv"))


def test_safe_law_is_the_lqr_of_a_finite_difference_linearization():
    """K from CasADi's Jacobian equals K from central differences of the model's right-hand side
    through scipy's DARE; the closed loop is stable."""
    law = SafeLaw(P)
    f = rhs_function()
    p = P.vector()
    x0, u0 = law.x_eq, law.u_eq
    h = 1e-6
    A = np.column_stack([(np.asarray(f(x0 + h * e, u0, p)).ravel() - np.asarray(f(x0 - h * e, u0, p)).ravel())
                         / (2 * h) for e in np.eye(13)])
    B = np.column_stack([(np.asarray(f(x0, u0 + h * e, p)).ravel() - np.asarray(f(x0, u0 - h * e, p)).ravel())
                         / (2 * h) for e in np.eye(2)])
    M = np.zeros((15, 15))
    M[:13, :13], M[:13, 13:] = A, B
    E = scipy.linalg.expm(2.0 * M)
    Ad, Bd = E[:13, :13], E[:13, 13:]
    S = scipy.linalg.solve_discrete_are(Ad, Bd, law.Q, law.R)
    K = np.linalg.solve(law.R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    assert np.allclose(law.gain, K, rtol=1e-4, atol=1e-6)
    assert law.closed_loop_radius < 1.0
    assert 0 < law.max_pressure_error_kpa < 50.0


# the starts: mean pressure a few kPa below/above the band and at the band edges ± 10 kPa
STARTS_KPA = (720.0, 725.2, 728.0, 832.0, 840.0)


@pytest.mark.parametrize("mean_kpa", STARTS_KPA)
def test_off_equilibrium_starts_end_synchronous_with_the_band_regained(reference, mean_kpa):
    sup = Supervisor.for_plant(PLANT, P, band_kpa=(730.0, 830.0))
    res = run(PythonPlant(P), LTVMPC(P), reference, MasterSettings(n_steps=120, x0=start_at(mean_kpa), t0_s=0.0),
              supervisor=sup)
    tr = res.trajectory()
    end = tr.iloc[-10:]
    # synchronous: angles well inside the stability limit, speed deviations ~0 at the end
    assert tr[["delta1", "delta2"]].abs().to_numpy().max() < math.pi / 2
    assert end[["omega1", "omega2"]].abs().to_numpy().max() < 0.01
    assert end["pressure_kpa"].between(730.0 - 0.5, 830.0 + 0.5).all()
    if sup.n_trips:   # every trip is in the status, the columns and the metadata
        assert res.status.startswith("tripped:")
        assert tr["safe_mode"].sum() == sup.n_safe_steps > 0
        assert tr["supervisor_event"].str.startswith("trip:").sum() == sup.n_trips
        meta = res.recorder.metadata["supervisor"]
        assert meta["trips"] == sup.n_trips and meta["events"][0]["kind"] in ("trip", "fallback_rate")
        assert not sup.tripped, "control is handed back to the controller once the plant is safe"
    else:
        assert res.status == "complete"


def test_below_the_band_trips_and_recovers(reference):
    """4.8 kPa below the band the MPC pushes the rotors toward slipping: the supervisor trips on
    the speed deviation within a few steps, and hands back after the band is regained."""
    sup = Supervisor.for_plant(PLANT, P, band_kpa=(730.0, 830.0))
    res = run(PythonPlant(P), LTVMPC(P), reference, MasterSettings(n_steps=80, x0=start_at(725.2), t0_s=0.0),
              supervisor=sup)
    kinds = [e.kind for e in sup.events]
    assert "trip" in kinds and "recovery" in kinds
    trip = next(e for e in sup.events if e.kind == "trip")
    assert trip.k <= 5 and "synchronism" in trip.reason
    tr = res.trajectory()
    rec = next(e for e in sup.events if e.kind == "recovery")
    assert tr.loc[tr.k == rec.k, "pressure_kpa"].item() >= 730.0 + sup.settings.recover_margin_kpa


def test_the_ltv_mpc_fallback_does_not_chatter(reference):
    """Without the supervisor, from below the band: the irregular-nominal fallback applies the
    steady-state input of the plan instead of the inner law at a near-singular A(x), so the inputs
    no longer flip between 0 and 1 (they flipped on ~140 of 300 steps)."""
    res = run(PythonPlant(P), LTVMPC(P), reference, MasterSettings(n_steps=60, x0=start_at(725.2), t0_s=0.0))
    tr = res.trajectory()
    flips = int((np.abs(np.diff(tr[["u1", "u2"]].to_numpy(), axis=0)) > 0.5).sum())
    assert flips <= 2


class _Chatter:
    """A controller whose input flips by ±0.05 around the equilibrium every step (a broken
    fallback, small enough not to trip on the speed first), never with a fallback status."""

    name = "chatter"
    preview_length = 1

    def reset(self, m):
        self.i = 0

    def decide(self, m, pv):
        self.i += 1
        return Decision(u=np.asarray(equilibrium(P=P)[1]) + (0.05 if self.i % 2 else -0.05),
                        status=SolveStatus.OK)


class _AlwaysFallback:
    name = "always_fallback"
    preview_length = 1

    def reset(self, m):
        pass

    def decide(self, m, pv):
        return Decision(u=np.asarray(equilibrium(P=P)[1]), status=SolveStatus.FALLBACK)


def test_chattering_input_trips_to_the_safe_law(reference):
    sup = Supervisor.for_plant(PLANT, P, band_kpa=(730.0, 830.0), settings=SupervisorSettings(chatter_jump=0.08))
    res = run(PythonPlant(P), _Chatter(), reference, MasterSettings(n_steps=30, t0_s=0.0), supervisor=sup)
    trip = next(e for e in sup.events if e.kind == "trip")
    assert "chattering" in trip.reason and trip.k <= 6
    tr = res.trajectory()
    after = tr[tr.k > trip.k]
    assert after["safe_mode"].all()     # the broken controller's plans are never sane: never handed back
    assert np.abs(np.diff(after["u1"].to_numpy())).max() < 0.5
    assert tr[["delta1", "delta2"]].abs().to_numpy().max() < math.pi / 2


def test_a_high_fallback_rate_is_an_event_not_a_trip(reference):
    sup = Supervisor.for_plant(PLANT, P, band_kpa=(730.0, 830.0), settings=SupervisorSettings(fallback_window=20))
    res = run(PythonPlant(P), _AlwaysFallback(), reference, MasterSettings(n_steps=25, t0_s=0.0), supervisor=sup)
    kinds = [e.kind for e in sup.events]
    assert kinds == ["fallback_rate"]       # recorded once per crossing
    assert res.status == "complete"
    assert res.trajectory()["supervisor_event"].str.startswith("fallback_rate:").sum() == 1


def test_cli_run_that_tripped_exits_with_its_code(tmp_path):
    from districtfr.cosim.cli.main import main

    x0 = ", ".join(repr(float(v)) for v in start_at(725.2))
    sc = tmp_path / "off.toml"
    sc.write_text(f'name = "off"\n[plant]\nkind = "python"\ninitial_state = [{x0}]\n'
                  '[signal]\nfile = "regd_paper_40min_2s.csv"\n[run]\nt_start_s = 0.0\nduration_s = 60.0\n'
                  '[controller]\ntype = "ltv_mpc"\n')
    out = tmp_path / "run"
    assert main(["run", str(sc), "--out", str(out), "--quiet", "--no-figures"]) == EXIT_TRIPPED
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["status"].startswith("tripped:") and meta["supervisor"]["trips"] >= 1


def test_supervisor_settings_are_validated(tmp_path):
    from districtfr.cosim.scenario import ScenarioError, load_scenario

    sc = tmp_path / "s.toml"
    sc.write_text('[supervisor]\nmax_speed_dev_hz = nan\nchatter_window = 0\nbogus = 1\n'
                  '[controller]\ntype = "feedforward"\n')
    with pytest.raises(ScenarioError) as e:
        load_scenario(sc)
    text = str(e.value)
    assert "supervisor.max_speed_dev_hz" in text and "supervisor.chatter_window" in text
    assert "supervisor.bogus" in text


def test_a_plant_without_state_is_supervised_on_what_its_readings_imply():
    """A plant exposing only measured signals (Measurement.x is None): the supervisor reconstructs
    the state from the readings. At a steady point that is the true state, so the safe law gives
    the input it gives on the true state; a generator's measured speed deviation beyond the limit
    trips on loss of synchronism (the old zero-state check could not see it)."""
    from types import SimpleNamespace

    from districtfr.models.twosite.sensors import SIGNAL_NAMES, measured_signals_function
    sv = Supervisor.for_plant(PLANT, P, band_kpa=(730.0, 830.0))
    x = start_at(790.0)
    x[0] += 0.02                                  # a valve off its steady value: the law acts on it
    x[1] = x[2] = x[0]                            # ... with the fuel states settled there
    sig = dict(zip(SIGNAL_NAMES, np.asarray(measured_signals_function()(x, P.vector())).ravel()))
    m = SimpleNamespace(x=None, signals=sig, pressure_kpa=sig["pressure_kpa"], y2_mjps=sig["y2_mjps"], k=0, t_s=0.0)
    assert np.allclose(sv.state(m)[[0, 1, 2, 3, 4, 5, 7, 9, 10, 11, 12]],
                       x[[0, 1, 2, 3, 4, 5, 7, 9, 10, 11, 12]], atol=1e-12)
    np.testing.assert_allclose(sv.safe_law(sv.state(m)), sv.safe_law(x), atol=1e-6)
    assert sv.trip_reason(m) is None
    fast = dict(sig, f1_dev_hz=1.5 * 0.05)   # the plant's default max_speed_dev_hz
    reason = sv.trip_reason(SimpleNamespace(**{**vars(m), "signals": fast}))
    assert reason is not None and reason.startswith("loss of synchronism: generator 1 speed deviation")


def test_the_heat_balance_law_gives_the_equilibrium_inputs_where_the_heat_balances():
    """At any equilibrium of the model (here 5 and 6.5 MW, pressures at the band's middle) each
    site's boiler heat equals its demand ± the pipe flow, so the heat-balance law returns exactly the
    equilibrium's inputs; with site 1 10 kPa high both sites get less fuel, by the same pressure rate."""
    for y1_pu in (1.0, 1.3):
        x, u = (np.asarray(a, float) for a in equilibrium(y1_pu, mean_pressure_kpa=780.0, P=P))
        law = SafeLaw(P, band_kpa=(730.0, 830.0))
        np.testing.assert_allclose(law.heat_balance(x), u, atol=1e-12)
        high = x.copy()
        high[10] += 10e3 / D.p_r
        u_high = law.heat_balance(high)
        assert u_high[0] < u[0] and u_high[1] < u[1]
        # each site's pressure rate (model right-hand side at rest in the fuel states) is the same
        rates = []
        for uu in (u, u_high):
            xs = high.copy()
            xs[[0, 3]] = [P.alpha1 + (1 - P.alpha1) * uu[0], P.alpha2 + (1 - P.alpha2) * uu[1]]
            xs[[1, 2, 4, 5]] = xs[[0, 0, 3, 3]]
            rates.append(np.asarray(rhs_function()(xs, uu, P.vector())).ravel()[[10, 11]])
        dp = rates[1]
        assert dp[0] == pytest.approx(dp[1], rel=1e-9) and dp[0] == pytest.approx(
            -5e3 / D.p_r / law.pressure_time_constant_s, rel=1e-9)


def _weak_tie_run(law_margin_kpa, n_steps=600):
    """Generator 1 on a tie too weak for its power (B10 = 0.6 p.u.): it slips poles from the start."""
    weak = TwoSiteParams(B10=0.6)
    sup = Supervisor.for_plant(PLANT, weak, band_kpa=(730.0, 830.0))
    sup.safety.law._margin_kpa = law_margin_kpa
    ref = paper_reference(load_regd(shared_data_dir() / "regd_paper_40min_2s.csv"))
    res = run(PythonPlant(weak), LTVMPC(P), ref, MasterSettings(n_steps=n_steps, x0=X_EQ, t0_s=0.0),
              supervisor=sup)
    return sup, res.trajectory()


def test_after_a_pole_slip_the_safe_law_holds_every_site_pressure():
    """The LQR of the nominal linearization alone (the heat-balance mode never entered) drives both
    fuel valves open and the pressure far above anything a network survives; with the heat balance
    beyond the trip margin every site stays within 700-860 kPa for the 20 min, the run tripped."""
    lqr_only_sup, lqr_only = _weak_tie_run(law_margin_kpa=1e9)
    assert lqr_only[["p1_kpa", "p2_kpa"]].to_numpy().max() > 950.0        # and rising 0.4 kPa/s
    sup, tr = _weak_tie_run(law_margin_kpa=15.0)
    assert sup.n_trips >= 1 and "loss of synchronism" in sup.events[0].reason
    assert tr["delta1"].abs().max() > 10 * math.pi              # it does slip poles all along
    p = tr[["p1_kpa", "p2_kpa"]].to_numpy()
    assert 700.0 < p.min() and p.max() < 860.0
    assert p.max() < 830.0 + 15.0 + 1.0                          # the law's own margin, overshoot < 1 kPa
    assert sup.safety.summary()["heat_balance_steps"] > 0
