"""PJM's regulation market for RegD: its signal, its performance score (Manual 12) and its
settlement (Manual 28), as one :class:`~districtfr.cosim.market.base.Market` (``MARKET``, registry name
``pjm_regd``).

* Signal: a CSV with ``t_s`` and ``regd`` (PJM's normalized Regulation D dispatch signal, in
  [-1, 1]: +1 = full regulation capability up, -1 = full down); the two-site plant's power reference is
  ``y1_ref = Y1_nom + Y1_AS · regd`` (5 MW and 2 MW: ``1.0 + 0.4 · regd`` in p.u. of its 5-MW base).
* Score: :func:`pjm_performance_score` (accuracy, delay, precision, composite, per 5-min window and
  per hour).
* Settlement: :func:`revenue` — per hour h, capability credit A·s_h·RMCCP_h and performance credit
  A·s_h·mileage_h·RMPCP_h, s_h the hour's performance score; prices from :func:`load_prices`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from districtfr.cosim.market.signal import MarketSignal, load_signal

__all__ = ["MARKET", "PJMRegD", "pjm_performance_score", "load_regd", "load_prices", "revenue",
           "PRICE_COLUMNS", "QUALIFYING_SCORE"]

#: the composite a resource must reach in PJM's qualification test
QUALIFYING_SCORE = 0.75
#: columns of a price file of :func:`load_prices`
PRICE_COLUMNS = ("hour", "capability_usd_per_mwh", "performance_usd_per_mwh", "mileage_ratio")


def load_regd(path, *, column: str = "regd") -> MarketSignal:
    """A RegD signal file (:func:`~districtfr.cosim.market.signal.load_signal` with PJM's column)."""
    return load_signal(path, column=column)


# PJM scoring constants (Manual 12 §4.5.6).
_PJM_SAMPLE_S = 10.0
_PJM_WINDOW_S = 300.0
_PJM_MAX_DELAY_S = 300.0
_TIE_TOL = 1e-12
_PJM_WINDOW_SAMPLES = int(round(_PJM_WINDOW_S / _PJM_SAMPLE_S))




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
    * precision score, per hour as Manual 12 defines it: 1 − (1/n) Σ |response − signal| / (the
      hour's average |signal|), over the hour's n samples without shift, clipped to [0, 1] (the
      hour's samples are those of its complete windows). Normalizing each 5-min window by its own
      average |signal| instead would weigh a quiet window's error as much as a busy one's;
    * composite = (accuracy + delay + precision) / 3, per hour; accuracy and delay of an hour are
      the means of its windows'.

    Choices where the manual leaves room (none lets NaN out):

    * flat signal window (std < ``flat_std``): the manual's replacement
      1 − |slope(signal) − slope(response)|, slopes of least-squares lines in normalized units per
      window length; a flat signal followed by a flat response scores 1;
    * flat response to a moving signal: correlation 0 (Pearson is 0/0 there);
    * no delay with a positive correlation (max correlation 0): delay score 0, since no delay can be
      identified; otherwise a resource that does nothing would earn full delay credit;
    * the hour's average |signal| below 1e-6: the precision denominator is 1 (the full capability);
    * near the end of the data, see ``min_overlap_fraction``; δ = 0 is always available;
    * the manual's 10-s allowance for signal propagation is not applied (the response here is
      measured at the plant, with no telemetry path);
    * among scores equal within 1e-12 the smallest δ wins (periodic signals, rounding).

    Returns
    -------
    dict
        ``accuracy``, ``delay``, ``precision``, ``composite`` (float: the hours' values weighted by
        their numbers of windows, i.e. accuracy and delay the means over all complete windows),
        ``n_windows`` (int); per-window arrays of shape (n_windows,): ``window_start_s``,
        ``window_accuracy``, ``window_delay``, ``window_precision`` (the window's own precision
        against its *hour's* average |signal|: the hour's precision is their mean, before
        clipping), ``window_composite``, ``window_delay_s`` (δ* [s]); per-hour arrays (hour h holds
        the windows starting in [t0 + 3600h, t0 + 3600(h+1)); the last hour may be partial):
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
    err = np.zeros(n_win)      # mean |response − signal| of each window, unshifted
    mag = np.zeros(n_win)      # mean |signal| of each window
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

        err[w] = np.mean(np.abs(r10[a : a + win] - s_w))
        mag[w] = np.mean(np.abs(s_w))

    start = t0_s + np.arange(n_win) * _PJM_WINDOW_S
    hour = ((start - t0_s) // 3600.0).astype(int)
    hours = np.unique(hour)

    def hourly(x: np.ndarray) -> np.ndarray:
        return np.array([x[hour == h].mean() for h in hours])

    # precision per hour (Manual 12): the hour's mean absolute error over its average |signal|
    # (windows are of equal length, so means of window means are means over the hour's samples)
    hour_mag = hourly(mag)
    hour_mag = np.where(hour_mag < 1e-6, 1.0, hour_mag)
    hour_prec = np.clip(1.0 - hourly(err) / hour_mag, 0.0, 1.0)
    prec = np.clip(1.0 - err / hour_mag[np.searchsorted(hours, hour)], 0.0, 1.0)
    comp = (acc + dly + prec) / 3.0
    n_per_hour = np.array([int((hour == h).sum()) for h in hours])
    precision = float(np.dot(n_per_hour, hour_prec) / n_win)
    return {
        "accuracy": float(acc.mean()),
        "delay": float(dly.mean()),
        "precision": precision,
        "composite": float((acc.mean() + dly.mean() + precision) / 3.0),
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
        "hourly_precision": hour_prec,
        "hourly_composite": (hourly(acc) + hourly(dly) + hour_prec) / 3.0,
        "hourly_n_windows": n_per_hour,
    }


# --------------------------------------------------------------------------------------------------
# settlement (Manual 28)
# --------------------------------------------------------------------------------------------------


#: a price file larger than this is refused [bytes] (24 hours of prices are a few hundred bytes)
MAX_PRICE_FILE_BYTES = 1_000_000
#: above any clearing price a regulation market has paid [$/MW-h]; a larger one is a unit mistake
MAX_PRICE_USD_PER_MWH = 100_000.0
#: RegD/RegA mileage ratios in PJM's data lie between about 1 and 10
MAX_MILEAGE_RATIO = 100.0


def load_prices(path) -> pd.DataFrame:
    """The hourly price table (columns :data:`PRICE_COLUMNS`), indexed by hour.

    ValueError listing every problem, each with its line: a missing column, a value that is not
    a finite number, a negative price or mileage ratio (or one beyond :data:`MAX_PRICE_USD_PER_MWH`
    / :data:`MAX_MILEAGE_RATIO`), an hour that is not a whole number 0–23, an hour given twice, no
    row at all. Hours may be missing: they earn nothing and are reported (``unpriced_hours``)."""
    import csv
    import os

    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    if size > MAX_PRICE_FILE_BYTES:
        raise ValueError(f"{path}: {size:,} bytes, more than the {MAX_PRICE_FILE_BYTES:,} an hourly price file may be")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    while lines and not any(c.strip() for c in lines[-1]):
        lines.pop()
    if not lines:
        raise ValueError(f"{path}: empty (need a header: {', '.join(PRICE_COLUMNS)})")
    header = [c.strip() for c in lines[0]]
    missing = [c for c in PRICE_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: line 1: missing column(s) {missing} (need {', '.join(PRICE_COLUMNS)})")
    col = {c: header.index(c) for c in PRICE_COLUMNS}
    problems: list[str] = []
    rows: dict[int, list[float]] = {}
    line_of: dict[int, int] = {}
    for n, cells in enumerate(lines[1:], start=2):
        if not any(c.strip() for c in cells):
            continue
        vals, ok = {}, True
        for c, i in col.items():
            text = cells[i].strip() if i < len(cells) else ""
            try:
                v = float(text)
            except ValueError:
                problems.append(f"line {n}: {c} {text!r} is not a number")
                ok = False
                continue
            if not math.isfinite(v):
                problems.append(f"line {n}: {c} {text!r} is not a finite number")
                ok = False
                continue
            vals[c] = v
        if not ok:
            continue
        h = vals["hour"]
        if h != int(h) or not 0 <= h <= 23:
            problems.append(f"line {n}: hour {cells[col['hour']].strip()!r} is not a whole hour 0–23")
            continue
        h = int(h)
        for c in PRICE_COLUMNS[1:]:
            cap = MAX_MILEAGE_RATIO if c == "mileage_ratio" else MAX_PRICE_USD_PER_MWH
            if vals[c] < 0:
                problems.append(f"line {n}: {c} {vals[c]:g} is negative")
            elif vals[c] > cap:
                problems.append(f"line {n}: {c} {vals[c]:g} is beyond {cap:g} (a unit mistake?)")
        if h in rows:
            problems.append(f"line {n}: hour {h} already given on line {line_of[h]}")
            continue
        rows[h], line_of[h] = [vals[c] for c in PRICE_COLUMNS], n
    if not rows and not problems:
        problems.append("no price row below the header")
    if problems:
        raise ValueError(f"{path}: " + "; ".join(problems[:20])
                         + (f"; … {len(problems) - 20} more" if len(problems) > 20 else ""))
    df = pd.DataFrame(sorted(rows.values()), columns=list(PRICE_COLUMNS))
    return df.set_index(df["hour"].astype(int))


def revenue(capacity_mw: float, hourly_score, prices: pd.DataFrame, hours=None) -> dict:
    """PJM regulation credits of one day [$]: capability = Σ_h A·s_h·RMCCP_h, performance =
    Σ_h A·s_h·mileage_h·RMPCP_h, over the hours with a score (``hours``: their hour numbers,
    default 0, 1, …). An hour without a price row earns nothing and is counted in ``unpriced_hours``."""
    s = np.asarray(hourly_score, dtype=float)
    hrs = np.arange(s.size) if hours is None else np.asarray(hours, dtype=int)
    cap = perf = 0.0
    unpriced = 0
    for h, sh in zip(hrs, s):
        if h not in prices.index or not math.isfinite(sh):
            unpriced += 1
            continue
        p = prices.loc[h]
        cap += capacity_mw * sh * float(p["capability_usd_per_mwh"])
        perf += capacity_mw * sh * float(p["mileage_ratio"]) * float(p["performance_usd_per_mwh"])
    return {"capability_usd": cap, "performance_usd": perf, "total_usd": cap + perf,
            "unpriced_hours": unpriced}


class PJMRegD:
    """PJM RegD as a :class:`~districtfr.cosim.market.base.Market` (module docstring)."""

    name = "pjm_regd"
    key = "pjm"
    signal_column = "regd"
    score_keys = ("accuracy", "delay", "precision", "composite")
    qualifying_score = QUALIFYING_SCORE

    def load_signal(self, path, *, column: str | None = None) -> MarketSignal:
        return load_signal(path, column=column or self.signal_column)

    def score(self, signal, response, dt_s: float, *, t0_s: float = 0.0) -> dict[str, Any]:
        return pjm_performance_score(signal, response, dt_s, t0_s=t0_s)

    def settle(self, capacity_mw: float, hourly_score, prices, *, hours=None, **assumptions) -> dict:
        if assumptions:
            raise ValueError(f"PJM settlement takes no {', '.join(sorted(assumptions))}: the mileage "
                             f"ratio is a column of the price table")
        return revenue(capacity_mw, hourly_score, prices, hours)

    def load_prices(self, path) -> pd.DataFrame:
        return load_prices(path)

    def __repr__(self) -> str:
        return "districtfr.cosim.market.pjm.MARKET"


MARKET = PJMRegD()
