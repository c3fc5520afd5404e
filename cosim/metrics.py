"""Run metrics from a recorded trajectory, and the PJM RegD performance score.

Trajectory format (one row per sampling instant of a uniform grid, 2 s in the paper's runs; the
value recorded at t_k is the measurement at t_k):

=================  ======================================================
column             meaning
=================  ======================================================
``t_s``            time [s]
``y1_ref_mw``      power reference [MW]
``y1_mw``          y1, electric power into the infinite bus [MW]
``y2_ref_mjps``    reference for y2 [MJ/s]
``y2_mjps``        y2, heat flow from site 1 to site 2 [MJ/s]
``pressure_kpa``   mean steam-network pressure [kPa]
``u1``, ``u2``     applied inputs [-]
``solve_time_s``   optional: controller solve time of the step [s]
``deadline_missed``  optional (bool): the step missed its deadline
``status``         optional (str): solver status of the step
=================  ======================================================

Time weighting: on a uniform grid of step dt each sample stands for the interval [t_k, t_k + dt)
(sample-and-hold, as the inputs are applied), so a time average is the plain sample mean and a
duration is (number of samples) · dt.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from districtfr.core.contract import AMPLITUDE_MW, NOMINAL_MW, PRESSURE_BAND_KPA
from districtfr.cosim.market.pjm import RegDSignal

__all__ = ["compute_metrics", "pjm_performance_score", "REQUIRED_COLUMNS"]

REQUIRED_COLUMNS = ("t_s", "y1_ref_mw", "y1_mw", "y2_ref_mjps", "y2_mjps", "pressure_kpa", "u1", "u2")

# A sample counts as "at a limit" within this distance of it (inputs are clipped exactly by the
# master loop, so anything closer than this is the clip, not a coincidence).
_LIMIT_ATOL = 1e-9
_GRID_RTOL = 1e-6

# PJM scoring constants (Manual 12 §4.5.6).
_PJM_SAMPLE_S = 10.0
_PJM_WINDOW_S = 300.0
_PJM_MAX_DELAY_S = 300.0
_TIE_TOL = 1e-12
_PJM_WINDOW_SAMPLES = int(round(_PJM_WINDOW_S / _PJM_SAMPLE_S))


# --------------------------------------------------------------------------------------------------
# PJM performance score
# --------------------------------------------------------------------------------------------------


def _block_mean(x: np.ndarray, k: int) -> np.ndarray:
    n = (x.size // k) * k
    return x[:n].reshape(-1, k).mean(axis=1)


def _window_correlation(s: np.ndarray, r: np.ndarray, flat_std: float) -> float:
    """Correlation score of one (signal, shifted response) pair, in [0, 1], never NaN."""
    if np.std(s) < flat_std:
        # Manual 12: for a (nearly) flat regulation signal the correlation is replaced by
        # 1 − |slope(signal) − slope(response)| from linear regressions. Slopes are taken in
        # normalized units per window length (5 min), so a response drifting by the full capability
        # over a window scores 0.
        x = np.arange(s.size) / _PJM_WINDOW_SAMPLES
        slope_s = np.polyfit(x, s, 1)[0]
        slope_r = np.polyfit(x, r, 1)[0]
        return float(np.clip(1.0 - abs(slope_s - slope_r), 0.0, 1.0))
    if np.std(r) < 1e-12:
        # A flat response to a moving signal carries no correlation; Pearson would be 0/0.
        return 0.0
    c = np.corrcoef(s, r)[0, 1]
    return float(np.clip(c, 0.0, 1.0)) if np.isfinite(c) else 0.0


def _shifted_correlations(s: np.ndarray, R: np.ndarray) -> np.ndarray:
    """:func:`_window_correlation` of the (not flat) signal window ``s`` (n,) against each row of
    ``R`` (m, n), as numpy's corrcoef computes it (centred sums, divided by each standard
    deviation), clipped to [0, 1], 0 for a flat response or a non-finite value."""
    xs = s - s.mean()
    Rs = R - R.mean(axis=1, keepdims=True)
    n1 = s.size - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (Rs @ xs / n1) / np.sqrt(xs @ xs / n1) / np.sqrt(np.einsum("ij,ij->i", Rs, Rs) / n1)
    c = np.clip(c, -1.0, 1.0)     # (corrcoef clips its real part to [-1, 1] too)
    c = np.where(np.isfinite(c), np.clip(c, 0.0, 1.0), 0.0)
    c[R.std(axis=1) < 1e-12] = 0.0
    return c


def pjm_performance_score(
    regd_signal: np.ndarray,
    response: np.ndarray,
    dt_s: float,
    *,
    t0_s: float = 0.0,
    delay_rule: str = "coincident",
    flat_std: float = 1e-3,
    min_overlap_fraction: float = 0.5,
) -> dict[str, Any]:
    """PJM RegD performance score (PJM Manual 12: Balancing Operations, §4.5.6 "Performance Score";
    the same text is §4.4.6 in older revisions).

    Parameters
    ----------
    regd_signal : array, shape (n,)
        Normalized regulation signal [-] on a uniform grid of step ``dt_s``.
    response : array, shape (n,)
        Normalized resource response [-], ``(P − P_nominal) / amplitude``, same grid.
    dt_s : float
        Sampling step [s]; 10 s must be an integer multiple of it (2 s for RegD files).
    t0_s : float
        Time of the first sample [s]; only used to label windows and hours.
    delay_rule : {"correlation", "coincident"}
        How the delay δ* of a window is chosen. ``"coincident"`` (default): δ* maximizes
        correlation + delay score, the manual's "highest coincident Correlation and Delay score",
        which trades a little correlation for a shorter delay. ``"correlation"``: δ* maximizes the
        correlation alone (a common simplification; it never scores a lower accuracy).
    flat_std : float
        Standard deviation [-] of a signal window below which it counts as flat (see below).
    min_overlap_fraction : float
        Near the end of the data, delays whose shifted response window would run past the last
        sample are scored on the truncated overlap if it holds at least this fraction of a window.

    Method (all on 10-s samples, the average of the samples in each 10 s; an incomplete last 10 s
    is dropped), per 5-minute window of 30 samples (non-overlapping, from the first sample;
    an incomplete last window is dropped):

    * accuracy (correlation) score = max over δ ∈ {0, 10, …, 300 s} of the Pearson correlation
      between signal(t) and response(t + δ), t over the window, clipped to [0, 1];
    * delay score = |(δ* − 5 min) / 5 min|;
    * precision score = 1 − (1/n) Σ |response − signal| / mean|signal|, over the window's n = 30
      samples without shift, clipped to [0, 1];
    * composite = (accuracy + delay + precision) / 3.

    Choices where the manual leaves room (none lets NaN out):

    * flat signal window (std < ``flat_std``): the manual's replacement
      1 − |slope(signal) − slope(response)|, slopes of least-squares lines in normalized units per
      window length; a flat signal followed by a flat response scores 1;
    * flat response to a moving signal: correlation 0 (Pearson is 0/0 there);
    * no delay with a positive correlation (max correlation 0): delay score 0, since no delay can be
      identified; otherwise a resource that does nothing would earn full delay credit;
    * mean|signal| below 1e-6 in a window: the precision denominator is 1 (the full capability);
    * near the end of the data, see ``min_overlap_fraction``; δ = 0 is always available;
    * the manual's 10-s allowance for signal propagation is not applied (the response here is
      measured at the plant, with no telemetry path);
    * among scores equal within 1e-12 the smallest δ wins (periodic signals, rounding).

    Returns
    -------
    dict
        ``accuracy``, ``delay``, ``precision``, ``composite`` (float, mean over all complete
        windows), ``n_windows`` (int); per-window arrays of shape (n_windows,):
        ``window_start_s``, ``window_accuracy``, ``window_delay``, ``window_precision``,
        ``window_composite``, ``window_delay_s`` (δ* [s]); per-hour arrays (hour h averages the
        windows starting in [t0 + 3600h, t0 + 3600(h+1)); the last hour may be partial):
        ``hour_start_s``, ``hourly_accuracy``, ``hourly_delay``, ``hourly_precision``,
        ``hourly_composite``, ``hourly_n_windows``.

    Raises
    ------
    ValueError
        Mismatched shapes, non-finite values, a step that does not divide 10 s, an unknown
        ``delay_rule``, or less than one complete 5-minute window of data.
    """
    s_raw = np.asarray(regd_signal, dtype=float).reshape(-1)
    r_raw = np.asarray(response, dtype=float).reshape(-1)
    if s_raw.shape != r_raw.shape:
        raise ValueError(f"signal has {s_raw.size} samples but response has {r_raw.size}")
    if not (np.isfinite(s_raw).all() and np.isfinite(r_raw).all()):
        raise ValueError("signal and response must be finite")
    if delay_rule not in ("correlation", "coincident"):
        raise ValueError(f"delay_rule must be 'correlation' or 'coincident', got {delay_rule!r}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    per_block = _PJM_SAMPLE_S / dt_s
    k = int(round(per_block))
    if k < 1 or abs(per_block - k) > 1e-9 * per_block:
        raise ValueError(f"10 s is not an integer multiple of dt_s = {dt_s} s")

    s10 = _block_mean(s_raw, k)
    r10 = _block_mean(r_raw, k)
    win = int(round(_PJM_WINDOW_S / _PJM_SAMPLE_S))
    n_delay = int(round(_PJM_MAX_DELAY_S / _PJM_SAMPLE_S))
    n_win = s10.size // win
    if n_win == 0:
        raise ValueError(
            f"need at least one complete 5-minute window, got {s_raw.size} samples of {dt_s} s"
        )
    min_overlap = max(2, int(np.ceil(min_overlap_fraction * win)))

    acc = np.zeros(n_win)
    dly = np.zeros(n_win)
    prec = np.zeros(n_win)
    dly_s = np.zeros(n_win)
    # every full-length shifted response window at once (rows: start sample a + d)
    shifted = np.lib.stride_tricks.sliding_window_view(r10, win) if r10.size >= win else None
    for w in range(n_win):
        a = w * win
        s_w = s10[a : a + win]
        corr = np.full(n_delay + 1, -np.inf)
        # the delays whose response window is complete: all at once (same numbers as
        # _window_correlation to round-off); the truncated ones near the end, one by one
        n_full = 0 if shifted is None else min(n_delay + 1, shifted.shape[0] - a)
        if n_full > 0 and not np.std(s_w) < flat_std:
            corr[:n_full] = _shifted_correlations(s_w, shifted[a : a + n_full])
        else:
            n_full = 0
        for d in range(n_full, n_delay + 1):
            r_w = r10[a + d : a + d + win]
            m = r_w.size
            if m < win and m < min_overlap:
                break
            corr[d] = _window_correlation(s_w[:m], r_w, flat_std)
        delays = np.arange(n_delay + 1)
        delay_scores = np.abs((delays - n_delay) / n_delay)
        valid = np.isfinite(corr)
        if delay_rule == "correlation":
            objective = np.where(valid, corr, -np.inf)
        else:
            objective = np.where(valid, corr + delay_scores, -np.inf)
        # Ties within rounding go to the smallest δ: for a periodic stretch of signal the exact
        # delay and a delay of one period both correlate to 1, and rounding must not pick the latter.
        best = int(np.flatnonzero(objective >= objective.max() - _TIE_TOL)[0])
        acc[w] = corr[best]
        dly[w] = delay_scores[best] if corr[best] > 0.0 else 0.0
        dly_s[w] = best * _PJM_SAMPLE_S

        r_now = r10[a : a + win]
        denom = np.mean(np.abs(s_w))
        if denom < 1e-6:
            denom = 1.0
        prec[w] = float(np.clip(1.0 - np.mean(np.abs(r_now - s_w)) / denom, 0.0, 1.0))

    comp = (acc + dly + prec) / 3.0
    start = t0_s + np.arange(n_win) * _PJM_WINDOW_S
    hour = ((start - t0_s) // 3600.0).astype(int)
    hours = np.unique(hour)

    def hourly(x: np.ndarray) -> np.ndarray:
        return np.array([x[hour == h].mean() for h in hours])

    return {
        "accuracy": float(acc.mean()),
        "delay": float(dly.mean()),
        "precision": float(prec.mean()),
        "composite": float(comp.mean()),
        "n_windows": int(n_win),
        "window_start_s": start,
        "window_accuracy": acc,
        "window_delay": dly,
        "window_precision": prec,
        "window_composite": comp,
        "window_delay_s": dly_s,
        "hour_start_s": t0_s + hours * 3600.0,
        "hourly_accuracy": hourly(acc),
        "hourly_delay": hourly(dly),
        "hourly_precision": hourly(prec),
        "hourly_composite": hourly(comp),
        "hourly_n_windows": np.array([int((hour == h).sum()) for h in hours]),
    }


# --------------------------------------------------------------------------------------------------
# Run metrics
# --------------------------------------------------------------------------------------------------


def _grid_step(t: np.ndarray) -> float:
    if t.size < 2:
        raise ValueError(f"need at least 2 samples to define the time grid, got {t.size}")
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not dt > 0 or np.any(np.abs(steps - dt) > _GRID_RTOL * dt):
        i = int(np.flatnonzero(np.abs(steps - dt) > _GRID_RTOL * abs(dt))[0]) if dt > 0 else 0
        raise ValueError(
            f"trajectory time grid is not uniform: step {steps[i]:g} s at t = {t[i]:g} s "
            f"(median step {dt:g} s); metrics need a uniform grid"
        )
    return dt


def compute_metrics(
    traj: pd.DataFrame,
    *,
    band_kpa: tuple[float, float] = PRESSURE_BAND_KPA,
    u_max: tuple[float, float] = (1.0, 1.0),
    u_min: tuple[float, float] = (0.0, 0.0),
    t_from_s: float = 0.0,
    regd: RegDSignal | np.ndarray | None = None,
    amplitude_mw: float = AMPLITUDE_MW,
    nominal_mw: float = NOMINAL_MW,
    ok_status: Iterable[str] | None = None,
) -> dict[str, float | int]:
    """Metrics of one run, time-weighted on its uniform grid.

    Parameters
    ----------
    traj : DataFrame
        Trajectory in the module's format (columns :data:`REQUIRED_COLUMNS`, optional
        ``solve_time_s``, ``deadline_missed``, ``status``), rows on a uniform time grid.
    band_kpa : (low, high)
        Pressure band [kPa].
    u_max, u_min : (u1, u2)
        Input limits [-].
    t_from_s : float
        Only rows with t ≥ ``t_from_s`` [s] count (default 0: the warm-up before t = 0 is excluded).
    regd : RegDSignal, array of shape (len(traj),), or None
        The normalized RegD signal for the PJM score: a :class:`RegDSignal` is sampled at the rows'
        times; an array is taken row-aligned with ``traj``; ``None`` recovers it from the reference
        as (y1_ref − nominal) / amplitude.
    amplitude_mw, nominal_mw : float
        Regulation amplitude and nominal power [MW] used to normalize y1 for the PJM score.
    ok_status : iterable of str, optional
        ``status`` values (case-insensitive) that count as a successful decision; default: the
        names of the :class:`districtfr.core.contract.SolveStatus` members that are not fallbacks, as the
        master records them.

    Returns
    -------
    dict[str, float | int]
        Flat, keys carry units:

        * ``duration_s``, ``n_samples``, ``dt_s``;
        * ``y1_err_rms_mw``, ``y1_err_mean_abs_mw``, ``y1_err_max_abs_mw`` (error y1 − y1_ref);
        * ``y2_dev_rms_mjps``, ``y2_dev_max_abs_mjps`` (y2 − y2_ref), ``y2_min_mjps``,
          ``y2_reversal_time_s`` (time with y2 ≤ 0);
        * ``pressure_min_kpa``, ``pressure_max_kpa``, ``pressure_outside_band_time_s``,
          ``pressure_max_excursion_kpa`` (largest distance beyond the band, 0 if never outside);
        * per input i = 1, 2: ``u{i}_min``, ``u{i}_max``, ``u{i}_at_max_time_s``,
          ``u{i}_at_min_time_s``, ``u{i}_saturated_time_s`` (at either limit within 1e-9);
        * if ``solve_time_s`` exists: ``solve_time_median_ms``, ``solve_time_p99_ms``,
          ``solve_time_max_ms`` (over finite entries), ``n_solves``;
          if ``deadline_missed`` exists: ``deadline_misses``; if ``status`` exists:
          ``n_status_not_ok``;
        * ``pjm_n_windows`` and, when there is at least one complete 5-minute window,
          ``pjm_accuracy``, ``pjm_delay``, ``pjm_precision``, ``pjm_composite``
          (see :func:`pjm_performance_score`).

    Raises
    ------
    ValueError
        Missing columns, non-finite values in the required columns, a non-uniform grid, fewer than
        2 rows with t ≥ ``t_from_s``, or a ``regd`` array of the wrong length.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in traj.columns]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; has {list(traj.columns)}")
    t_all = traj["t_s"].to_numpy(dtype=float)
    mask = t_all >= t_from_s - 1e-9
    sel = traj.loc[mask]
    if len(sel) < 2:
        raise ValueError(f"fewer than 2 samples with t >= {t_from_s} s")
    cols = {c: sel[c].to_numpy(dtype=float) for c in REQUIRED_COLUMNS}
    bad = [c for c, v in cols.items() if not np.isfinite(v).all()]
    if bad:
        raise ValueError(f"non-finite values in column(s) {bad} (t >= {t_from_s} s)")
    t = cols["t_s"]
    dt = _grid_step(t)
    n = t.size

    def duration(flags: np.ndarray) -> float:
        return float(np.count_nonzero(flags) * dt)

    out: dict[str, float | int] = {"duration_s": n * dt, "n_samples": int(n), "dt_s": dt}

    e1 = cols["y1_mw"] - cols["y1_ref_mw"]
    out["y1_err_rms_mw"] = float(np.sqrt(np.mean(e1**2)))
    out["y1_err_mean_abs_mw"] = float(np.mean(np.abs(e1)))
    out["y1_err_max_abs_mw"] = float(np.max(np.abs(e1)))

    y2 = cols["y2_mjps"]
    e2 = y2 - cols["y2_ref_mjps"]
    out["y2_dev_rms_mjps"] = float(np.sqrt(np.mean(e2**2)))
    out["y2_dev_max_abs_mjps"] = float(np.max(np.abs(e2)))
    out["y2_min_mjps"] = float(np.min(y2))
    out["y2_reversal_time_s"] = duration(y2 <= 0.0)

    p = cols["pressure_kpa"]
    lo, hi = band_kpa
    out["pressure_min_kpa"] = float(np.min(p))
    out["pressure_max_kpa"] = float(np.max(p))
    out["pressure_outside_band_time_s"] = duration((p < lo) | (p > hi))
    out["pressure_max_excursion_kpa"] = float(max(0.0, lo - np.min(p), np.max(p) - hi))

    for i, name in enumerate(("u1", "u2")):
        u = cols[name]
        at_max = u >= u_max[i] - _LIMIT_ATOL
        at_min = u <= u_min[i] + _LIMIT_ATOL
        out[f"{name}_min"] = float(np.min(u))
        out[f"{name}_max"] = float(np.max(u))
        out[f"{name}_at_max_time_s"] = duration(at_max)
        out[f"{name}_at_min_time_s"] = duration(at_min)
        out[f"{name}_saturated_time_s"] = duration(at_max | at_min)

    if "solve_time_s" in sel.columns:
        st = pd.to_numeric(sel["solve_time_s"], errors="coerce").to_numpy(dtype=float)
        st = st[np.isfinite(st)]
        out["n_solves"] = int(st.size)
        if st.size:
            out["solve_time_median_ms"] = float(np.median(st) * 1e3)
            out["solve_time_p99_ms"] = float(np.percentile(st, 99) * 1e3)
            out["solve_time_max_ms"] = float(np.max(st) * 1e3)
    if "deadline_missed" in sel.columns:
        out["deadline_misses"] = int(sel["deadline_missed"].fillna(False).astype(bool).sum())
    if "status" in sel.columns:
        if ok_status is None:
            from districtfr.core.contract import SolveStatus
            ok_status = [m.name for m in SolveStatus if not m.is_fallback]
        ok = {s.lower() for s in ok_status}
        status = sel["status"].astype(str).str.lower()
        out["n_status_not_ok"] = int((~status.isin(ok)).sum())

    if regd is None:
        signal = (cols["y1_ref_mw"] - nominal_mw) / (amplitude_mw or math.nan)
    elif isinstance(regd, RegDSignal):
        signal = np.asarray(regd.value_at(t), dtype=float)
    else:
        arr = np.asarray(regd, dtype=float).reshape(-1)
        if arr.size != len(traj):
            raise ValueError(f"regd has {arr.size} samples, trajectory has {len(traj)} rows")
        signal = arr[mask]
    if not amplitude_mw:     # no regulation offered: nothing to score against the signal
        n_win = 0
        response = signal = None
    else:
        response = (cols["y1_mw"] - nominal_mw) / amplitude_mw
        n_win = int((n * dt) // _PJM_WINDOW_S) if dt <= _PJM_SAMPLE_S else 0
    out["pjm_n_windows"] = 0
    if n_win > 0:
        try:
            score = pjm_performance_score(signal, response, dt, t0_s=float(t[0]))
        except ValueError:
            score = None  # grid step does not divide 10 s, or too short after block averaging
        if score is not None:
            out["pjm_n_windows"] = score["n_windows"]
            for key in ("accuracy", "delay", "precision", "composite"):
                out[f"pjm_{key}"] = score[key]
    return out
