"""Tests of districtfr.cosim.metrics.

The PJM score is checked on the paper's RegD signal with responses whose scores follow from the
definition by hand (perfect, delayed by 30 s, scaled by 0.8, flat); compute_metrics on synthetic
trajectories whose durations, RMS values and extremes are counted by hand below.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from districtfr.core.paths import shared_data_dir
from districtfr.cosim.market.pjm import MARKET, load_regd, pjm_performance_score
from districtfr.cosim.metrics import compute_metrics as _compute_metrics
from districtfr.models.twosite import PLANT


def compute_metrics(traj, **kw):
    """The metrics of a two-site trajectory scored on PJM's RegD."""
    return _compute_metrics(traj, model=PLANT, market=MARKET, **kw)

PAPER = shared_data_dir() / "regd_paper_40min_2s.csv"
needs_data = pytest.mark.skipif(not PAPER.is_file(), reason=f"{PAPER} not found")

# Correlations of identical (or exactly proportional) float vectors come out as 1 up to a few ulps of
# the sums inside corrcoef; 1e-12 is far above that and far below any real loss of correlation.
EXACT = 1e-12


@pytest.fixture(scope="module")
def paper():
    return load_regd(PAPER).values


def _components(score):
    return np.array([score[k] for k in ("accuracy", "delay", "precision", "composite")])


@needs_data
def test_perfect_response_scores_one(paper):
    score = pjm_performance_score(paper, paper, 2.0)
    # 1201 samples of 2 s = 240 full 10-s samples (the lone last sample is dropped) = 8 windows.
    assert score["n_windows"] == 8
    np.testing.assert_allclose(_components(score), 1.0, rtol=0, atol=EXACT)
    for key in ("window_accuracy", "window_delay", "window_precision", "window_composite"):
        np.testing.assert_allclose(score[key], 1.0, rtol=0, atol=EXACT)
    np.testing.assert_array_equal(score["window_delay_s"], 0.0)
    np.testing.assert_array_equal(score["window_start_s"], 300.0 * np.arange(8))


@needs_data
def test_response_delayed_30s(paper):
    """Response r(t) = s(t − 30 s), holding s(0) for t < 30 s, scored with δ* = argmax correlation.

    30 s is 15 samples of 2 s and exactly 3 samples of 10 s, and the 10-s blocks of r and s are
    aligned, so the 10-s averages satisfy r10[j] = s10[j − 3] for j ≥ 3. In every window, at δ = 30 s
    the correlation compares s10 over the window with itself: it is 1 (to rounding). At any other δ
    it compares the signal with a shifted copy of itself, which the RegD signal (autocorrelation
    ≈ 0.99 at 10 s, README) does not match exactly, so δ* = 30 s and

        delay score = |(30 s − 300 s) / 300 s| = 0.9 exactly.

    The last window still reaches δ = 30 s: its shifted response overlaps the data in 27 of 30 samples,
    above the half-window minimum. Precision compares r and s without shift:
    1 − mean|s(t − 30) − s(t)| / mean|s|, strictly below 1 because the signal moves within 30 s, and
    positive unless the 30-s changes are as large as the signal itself.
    """
    r = np.concatenate([np.full(15, paper[0]), paper[:-15]])
    score = pjm_performance_score(paper, r, 2.0, delay_rule="correlation")
    np.testing.assert_allclose(score["window_accuracy"], 1.0, rtol=0, atol=EXACT)
    np.testing.assert_array_equal(score["window_delay_s"], 30.0)
    np.testing.assert_allclose(score["window_delay"], 0.9, rtol=0, atol=EXACT)
    assert np.all(score["window_precision"] < 1.0)
    assert np.all(score["window_precision"] > 0.0)
    assert score["accuracy"] == pytest.approx(1.0, abs=EXACT)
    assert score["delay"] == pytest.approx(0.9, abs=EXACT)
    assert score["composite"] == pytest.approx((1.0 + 0.9 + score["precision"]) / 3.0, abs=EXACT)
    assert score["composite"] < (1.0 + 0.9 + 1.0) / 3.0


@needs_data
def test_coincident_delay_rule_on_delayed_response(paper):
    """With δ* = argmax (correlation + delay score), δ = 30 s offers 1 + 0.9 = 1.9, so the chosen
    sum is ≥ 1.9; a δ above 30 s has delay score < 0.9 and correlation ≤ 1, so it cannot win:
    δ* ≤ 30 s in every window."""
    r = np.concatenate([np.full(15, paper[0]), paper[:-15]])
    score = pjm_performance_score(paper, r, 2.0)  # the default rule
    assert np.all(score["window_accuracy"] + score["window_delay"] >= 1.9 - EXACT)
    assert np.all(score["window_delay_s"] <= 30.0)
    by_corr = pjm_performance_score(paper, r, 2.0, delay_rule="correlation")
    assert score["accuracy"] <= by_corr["accuracy"] + EXACT
    assert score["delay"] >= by_corr["delay"] - EXACT


def _blocks(x):
    """10-s averages of a 2-s series (an incomplete last block dropped)."""
    n = x.size // 5 * 5
    return x[:n].reshape(-1, 5).mean(axis=1)


@needs_data
def test_response_scaled_by_0p8(paper):
    """r = 0.8·s. Averaging is linear, so r10 = 0.8·s10: correlation is 1 at δ = 0 (Pearson ignores
    scale), hence delay score 1, and the hour's precision = 1 − mean|0.8s − s| / mean|s| = 1 − 0.2 =
    0.8 (the 40-min signal is one hour). Composite = (1 + 1 + 0.8)/3 = 0.9333… A window's own share,
    against the hour's average |s|, is 1 − 0.2·mean_w|s| / mean_hour|s|: below 0.8 where the signal
    is larger than the hour's average."""
    score = pjm_performance_score(paper, 0.8 * paper, 2.0)
    np.testing.assert_allclose(score["window_accuracy"], 1.0, rtol=0, atol=EXACT)
    np.testing.assert_allclose(score["window_delay"], 1.0, rtol=0, atol=EXACT)
    np.testing.assert_allclose(score["hourly_precision"], [0.8], rtol=0, atol=EXACT)
    assert score["precision"] == pytest.approx(0.8, abs=EXACT)
    s10 = np.abs(_blocks(paper))[:240].reshape(8, 30)
    np.testing.assert_allclose(score["window_precision"], 1 - 0.2 * s10.mean(axis=1) / s10.mean(), atol=EXACT)
    assert score["composite"] == pytest.approx(2.8 / 3.0, abs=EXACT)


def test_precision_is_normalized_by_the_hours_average_signal():
    """PJM Manual 12: precision = 1 − (1/n)·Σ|response − signal| / (hourly average |signal|), n the
    hour's samples. An hour whose first half moves the signal by ±1 and second half by ±0.1, answered
    with a constant error of 0.05: by the hour, 1 − 0.05 / mean|s| over the hour; normalizing each
    5-min window by its own average would give the quiet windows 1 − 0.05 / mean|s_w| ≈ 0.2 and
    the hour ≈ 0.57 instead."""
    t = np.arange(0.0, 3600.0, 2.0)
    s = np.where(t < 1800.0, 1.0, 0.1) * np.sin(2 * np.pi * t / 300.0)
    score = pjm_performance_score(s, s + 0.05, 2.0)
    s10 = _blocks(s)
    by_hour = 1.0 - 0.05 / np.mean(np.abs(s10))
    assert score["hourly_precision"][0] == pytest.approx(by_hour, abs=1e-12)
    assert score["precision"] == pytest.approx(by_hour, abs=1e-12)
    per_window = np.mean(np.clip(1.0 - 0.05 / np.abs(s10).reshape(12, 30).mean(axis=1), 0, 1))
    assert per_window < by_hour - 0.25          # the rule makes a difference here
    assert score["hourly_composite"][0] == pytest.approx(
        (score["hourly_accuracy"][0] + score["hourly_delay"][0] + by_hour) / 3, abs=1e-12)


@needs_data
def test_flat_response_scores_zero(paper):
    """A resource that stays at nominal: correlation 0 (flat response to a moving signal), no
    identifiable delay → delay score 0, precision 1 − mean|s|/mean|s| = 0."""
    score = pjm_performance_score(paper, np.zeros_like(paper), 2.0)
    np.testing.assert_allclose(_components(score), 0.0, rtol=0, atol=EXACT)


def test_flat_signal_window_has_no_nan():
    """Signal exactly 0 for the first 10 minutes, then a sine. The first windows use the manual's
    slope rule: a flat response has slope 0 like the signal → correlation 1; mean|s| = 0 → precision
    denominator 1 → precision 1 − 0 = 1; so a perfect response still scores 1 everywhere.

    A response drifting as 0.5·t/300 s over those 10 minutes has, at every delay searched for
    window 0 (all inside the first 10 minutes), a least-squares slope of 0.5 per window length
    (10-s averages of a line lie on a line of the same slope), so its correlation is 1 − 0.5."""
    t = np.arange(0.0, 1800.0, 2.0)
    s = np.where(t < 600.0, 0.0, 0.5 * np.sin(2 * np.pi * (t - 600.0) / 240.0))
    score = pjm_performance_score(s, s.copy(), 2.0)
    for key, value in score.items():
        assert np.all(np.isfinite(value)), key
    np.testing.assert_allclose(_components(score), 1.0, rtol=0, atol=EXACT)

    drift = s.copy()
    drift[t < 600.0] = 0.5 * t[t < 600.0] / 300.0
    w0 = pjm_performance_score(s, drift, 2.0)
    assert w0["window_accuracy"][0] == pytest.approx(0.5, abs=1e-9)
    assert w0["window_delay"][0] == 1.0  # all delays tie; the smallest wins
    for key, value in w0.items():
        assert np.all(np.isfinite(value)), key


@needs_data
def test_hourly_and_overall_averages():
    """Two hours of the real 2020-07-16 signal with a 20-s delayed, 0.9-scaled response: each hour
    averages its 12 windows' accuracy and delay, its precision is over its own samples, overall
    averages all 24 windows."""
    s = load_regd(shared_data_dir() / "regd_pjm_2020-07-16_2s.csv").values[: 2 * 1800]
    r = 0.9 * np.concatenate([np.full(10, s[0]), s[:-10]])
    score = pjm_performance_score(s, r, 2.0, t0_s=100.0)
    assert score["n_windows"] == 24
    np.testing.assert_array_equal(score["hour_start_s"], [100.0, 3700.0])
    np.testing.assert_array_equal(score["hourly_n_windows"], [12, 12])
    for name in ("accuracy", "delay", "precision", "composite"):
        w = score[f"window_{name}"]
        # (no window clipped here: the hour's precision is the mean of its windows' shares too)
        np.testing.assert_allclose(score[f"hourly_{name}"], [w[:12].mean(), w[12:].mean()], rtol=1e-14)
        assert score[name] == pytest.approx(w.mean(), rel=1e-14)
    # each hour's precision from its 10-s samples directly: 1 − mean|r − s| / mean|s|
    s10, r10 = _blocks(s).reshape(2, 360), _blocks(r).reshape(2, 360)
    np.testing.assert_allclose(score["hourly_precision"],
                               1 - np.abs(r10 - s10).mean(axis=1) / np.abs(s10).mean(axis=1), rtol=1e-13)
    np.testing.assert_allclose(
        score["window_composite"],
        (score["window_accuracy"] + score["window_delay"] + score["window_precision"]) / 3,
        rtol=1e-15,
    )
    assert 0.0 < score["composite"] < 1.0


def test_pjm_input_errors():
    x = np.zeros(300)
    with pytest.raises(ValueError, match="integer multiple"):
        pjm_performance_score(x, x, 3.0)
    with pytest.raises(ValueError, match="5-minute"):
        pjm_performance_score(x[:100], x[:100], 2.0)
    with pytest.raises(ValueError, match="samples"):
        pjm_performance_score(x, x[:-1], 2.0)
    with pytest.raises(ValueError, match="delay_rule"):
        pjm_performance_score(x, x, 2.0, delay_rule="best")
    y = x.copy()
    y[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        pjm_performance_score(x, y, 2.0)


# --------------------------------------------------------------------------------------------------
# compute_metrics on a synthetic trajectory
# --------------------------------------------------------------------------------------------------

DT = 2.0
Y2_REF = 1.686667


def _synthetic() -> pd.DataFrame:
    """Warm-up −10…−2 s (5 samples with wild values that must not count), then 0…600 s (301 samples).

    Run part, sample counts by time interval (each sample stands for 2 s):
      y1 − y1_ref = +0.3 MW on [0, 100) (50 samples), −0.1 MW on [100, 600] (251 samples);
      pressure 780 kPa except 840 on [200, 220) (10 samples, 20 s above) and 725 on [300, 306)
        (3 samples, 6 s below);
      y2 = Y2 + 0.05 except −0.2 on [400, 410) (5 samples) and exactly 0 at t = 410 (1 sample);
      u1 = 0.5 except 1 − 1e-12 on [0, 20) (10 samples, at the upper limit within 1e-9);
      u2 = 0.4 except 0 on [500, 504) (2 samples) and 1e-6 at t = 520 (not at the limit);
      solve_time_s = 1, 2, 3, … ms (ramp), NaN in the warm-up;
      deadline_missed on 3 run samples (and 2 warm-up ones); status "infeasible" on 2 run samples.
    """
    t = DT * np.arange(-5, 301)
    run = t >= 0
    y1_ref = 5.0 + 0.5 * np.sin(t / 50.0)
    err = np.where(t < 100.0, 0.3, -0.1)
    err[~run] = 10.0
    p = np.full(t.size, 780.0)
    p[(t >= 200) & (t < 220)] = 840.0
    p[(t >= 300) & (t < 306)] = 725.0
    p[~run] = 600.0
    y2 = np.full(t.size, Y2_REF + 0.05)
    y2[(t >= 400) & (t < 410)] = -0.2
    y2[t == 410] = 0.0
    y2[~run] = -5.0
    u1 = np.where((t >= 0) & (t < 20), 1.0 - 1e-12, 0.5)
    u1[~run] = 1.0
    u2 = np.full(t.size, 0.4)
    u2[(t >= 500) & (t < 504)] = 0.0
    u2[t == 520] = 1e-6
    solve = np.where(run, 1e-3 * (1 + np.cumsum(run) - 1), np.nan)
    missed = np.zeros(t.size, bool)
    missed[[0, 1, 10, 20, 30]] = True  # rows 0, 1 are warm-up
    status = np.array(["OK"] * t.size, dtype=object)
    status[[40, 41]] = "FALLBACK"
    status[2] = "FALLBACK"  # warm-up
    return pd.DataFrame(
        {
            "t_s": t,
            "y1_ref_mw": y1_ref,
            "y1_mw": y1_ref + err,
            "y2_ref_mjps": Y2_REF,
            "y2_mjps": y2,
            "pressure_kpa": p,
            "u1": u1,
            "u2": u2,
            "solve_time_s": solve,
            "deadline_missed": missed,
            "status": status,
        }
    )


def test_compute_metrics_hand_counted():
    m = compute_metrics(_synthetic())
    n = 301
    assert m["n_samples"] == n
    assert m["dt_s"] == DT
    assert m["duration_s"] == n * DT

    assert m["y1_err_rms_mw"] == pytest.approx(np.sqrt((50 * 0.3**2 + 251 * 0.1**2) / n), rel=1e-12)
    assert m["y1_err_mean_abs_mw"] == pytest.approx((50 * 0.3 + 251 * 0.1) / n, rel=1e-12)
    assert m["y1_err_max_abs_mw"] == pytest.approx(0.3, rel=1e-12)

    dev_low = -0.2 - Y2_REF
    dev_zero = -Y2_REF
    ms = (295 * 0.05**2 + 5 * dev_low**2 + dev_zero**2) / n
    assert m["y2_dev_rms_mjps"] == pytest.approx(np.sqrt(ms), rel=1e-12)
    assert m["y2_dev_max_abs_mjps"] == pytest.approx(abs(dev_low), rel=1e-12)
    assert m["y2_min_mjps"] == -0.2
    assert m["y2_reversal_time_s"] == 6 * DT  # y2 ≤ 0 includes the exact zero

    assert m["pressure_min_kpa"] == 725.0
    assert m["pressure_max_kpa"] == 840.0
    assert m["pressure_outside_band_time_s"] == (10 + 3) * DT
    assert m["pressure_max_excursion_kpa"] == 10.0

    assert m["u1_at_max_time_s"] == 10 * DT
    assert m["u1_at_min_time_s"] == 0.0
    assert m["u1_saturated_time_s"] == 10 * DT
    assert m["u1_max"] == pytest.approx(1.0, abs=1e-11)
    assert m["u2_at_min_time_s"] == 2 * DT  # 1e-6 is not "at" the limit
    assert m["u2_saturated_time_s"] == 2 * DT
    assert m["u2_min"] == 0.0

    # Solve times 1..301 ms: median 151 ms; p99 by linear interpolation at rank 0.99·300 = 297
    # → 298 ms; max 301 ms.
    assert m["n_solves"] == n
    assert m["solve_time_median_ms"] == pytest.approx(151.0, rel=1e-12)
    assert m["solve_time_p99_ms"] == pytest.approx(298.0, rel=1e-12)
    assert m["solve_time_max_ms"] == pytest.approx(301.0, rel=1e-12)
    assert m["deadline_misses"] == 3
    assert m["n_status_not_ok"] == 2

    for key, value in m.items():
        assert isinstance(value, (int, float)), key
        assert np.isfinite(value), key


def test_compute_metrics_window_and_band_options():
    traj = _synthetic()
    m = compute_metrics(traj, t_from_s=-10.0)
    assert m["n_samples"] == 306
    assert m["pressure_min_kpa"] == 600.0  # the warm-up now counts
    m = compute_metrics(traj, band_kpa=(700.0, 850.0))
    assert m["pressure_outside_band_time_s"] == 0.0
    assert m["pressure_max_excursion_kpa"] == 0.0
    m = compute_metrics(traj, u_max=(0.5, 1.0))
    assert m["u1_at_max_time_s"] == 301 * DT  # every run sample is at or above 0.5
    m = compute_metrics(traj, t_from_s=250.0)
    assert m["pressure_outside_band_time_s"] == 3 * DT


def test_compute_metrics_optional_columns_absent():
    traj = _synthetic().drop(columns=["solve_time_s", "deadline_missed", "status"])
    m = compute_metrics(traj)
    for key in ("solve_time_median_ms", "deadline_misses", "n_status_not_ok"):
        assert key not in m
    # 602 s of data = 2 complete 5-minute windows for the PJM score.
    assert m["pjm_n_windows"] == 2


def test_compute_metrics_rejects_bad_input():
    traj = _synthetic()
    with pytest.raises(ValueError, match="y2_mjps"):
        compute_metrics(traj.drop(columns=["y2_mjps"]))
    bad = traj.drop(index=[100])
    with pytest.raises(ValueError, match="uniform"):
        compute_metrics(bad)
    nan = traj.copy()
    nan.loc[50, "y1_mw"] = np.nan
    with pytest.raises(ValueError, match="y1_mw"):
        compute_metrics(nan)
    with pytest.raises(ValueError, match="signal"):
        compute_metrics(traj, signal=np.zeros(3))


def test_compute_metrics_short_run_has_no_pjm_keys():
    traj = _synthetic()
    m = compute_metrics(traj[traj["t_s"] < 200.0])
    assert m["pjm_n_windows"] == 0
    assert "pjm_composite" not in m


@needs_data
def test_compute_metrics_pjm_from_reference_and_from_signal():
    """y1 = 5 + 2·0.8·regd against y1_ref = 5 + 2·regd: the normalized response is 0.8·regd, so
    the PJM scores are those of the scaled test above: (1, 1, 0.8) and composite 2.8/3, whether the
    signal is recovered from y1_ref or given as the MarketSignal (sampled at the rows' times)."""
    sig = load_regd(PAPER)
    t = np.concatenate([np.arange(-180.0, 0.0, 2.0), sig.t_s])
    regd = sig.value_at(t)
    traj = pd.DataFrame(
        {
            "t_s": t,
            "y1_ref_mw": 5.0 + 2.0 * regd,
            "y1_mw": 5.0 + 1.6 * regd,
            "y2_ref_mjps": Y2_REF,
            "y2_mjps": Y2_REF,
            "pressure_kpa": 780.0,
            "u1": 0.5,
            "u2": 0.4,
        }
    )
    for source in (None, sig, regd):
        m = compute_metrics(traj, signal=source)
        assert m["pjm_n_windows"] == 8
        assert m["pjm_accuracy"] == pytest.approx(1.0, abs=EXACT)
        assert m["pjm_delay"] == pytest.approx(1.0, abs=EXACT)
        assert m["pjm_precision"] == pytest.approx(0.8, abs=EXACT)
        assert m["pjm_composite"] == pytest.approx(2.8 / 3.0, abs=EXACT)
        # The y1 error is 0.4·|regd| MW, time-weighted over t ≥ 0 only.
        assert m["y1_err_mean_abs_mw"] == pytest.approx(0.4 * np.mean(np.abs(sig.values)), rel=1e-12)


def test_the_shifted_correlations_at_once_equal_the_one_window_function():
    """All delays of a window in one product give what _window_correlation gives row by row:
    random, perfectly correlated, anti-correlated and flat responses (0 there, never NaN)."""
    from districtfr.cosim.market.pjm import _shifted_correlations, _window_correlation

    rng = np.random.default_rng(11)
    s = np.cumsum(rng.standard_normal(30)) * 0.1
    R = np.vstack([rng.standard_normal((5, 30)), s * 3 + 1, -s, np.full(30, 0.2),
                   s + 1e-14 * rng.standard_normal(30)])
    got = _shifted_correlations(s, R)
    want = np.array([_window_correlation(s, r, 1e-3) for r in R])
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    assert got[5] == pytest.approx(1.0) and got[6] == 0.0 and got[7] == 0.0


def test_a_set_point_is_scored_against_the_target_the_controller_used():
    """An offset-free controller that moved the y2 target (decision info y2_target_shift_mjps):
    the deviation is y2 − (y2_ref + shift), the deviation from the nominal target is kept beside."""
    tr = _synthetic()
    shift = np.where(tr["t_s"] >= 0, -0.6, 0.0)
    tr["info_y2_target_shift_mjps"] = shift
    tr["y2_mjps"] = tr["y2_ref_mjps"] + shift + 0.01   # 0.01 MJ/s off the target used
    m = compute_metrics(tr)
    assert m["y2_dev_rms_mjps"] == pytest.approx(0.01)
    assert m["y2_dev_rms_vs_nominal_mjps"] == pytest.approx(0.59)
    assert "y2_dev_rms_vs_nominal_mjps" not in compute_metrics(_synthetic())   # no shift recorded


def test_chattering_counts_reversals_of_real_moves_in_the_worst_10_minutes():
    from districtfr.cosim.metrics import chatter

    dt = 2.0
    u = np.full(1000, 0.5)
    u[400:500] += 0.05 * (np.arange(100) % 2)      # ±0.05 every step for 200 s: 100 moves (back to 0.5
    #                                                at 500 too), 99 reversals
    u[700:720] += 0.001 * (np.arange(20) % 2)      # below 1 % of the range: not counted
    assert chatter(u, dt, 1.0) == 99
    assert chatter(np.linspace(0, 1, 500), dt, 1.0) == 0           # a ramp never reverses
    assert chatter(np.sin(np.arange(3000) * dt * 2 * np.pi / 120.0), dt, 2.0) == 10  # 2 per period of 2 min
    m = compute_metrics(_synthetic())
    assert isinstance(m["u1_chatter_max_per_10min"], int)
