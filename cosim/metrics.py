"""Run metrics from a recorded trajectory, for any plant and market.

Trajectory format (one row per sampling instant of a uniform grid, 2 s in the paper's runs; the
value recorded at t_k is the measurement at t_k; names from the plant's description, here the two-site
plant's):

=================  ======================================================
column             meaning
=================  ======================================================
``t_s``            time [s]
``signal``         the market's normalized signal [-]
``y1_ref_mw``      the power output's reference [MW] (``roles.power``)
``y1_mw``          the power into the grid [MW]
``y2_ref_mjps``    the reference of a set-point output (``roles.setpoints``)
``y2_mjps``        the set-point output (here the heat flow site 1 → 2) [MJ/s]
``pressure_kpa``   an output held in the supply band (``roles.bands``) [kPa]
``p1_kpa``, …      each site's band output (``roles.sites``) [kPa], where recorded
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

import numpy as np
import pandas as pd

from districtfr.core.plant import reference_name, stem_unit
from districtfr.cosim.market.signal import MarketSignal

__all__ = ["compute_metrics", "required_columns", "summary_rows"]

# A sample counts as "at a limit" within this distance of it (inputs are clipped exactly by the
# master loop, so anything closer than this is the clip, not a coincidence).
_LIMIT_ATOL = 1e-9
_GRID_RTOL = 1e-6


def summary_rows(model, market) -> list[tuple[str, str, str]]:
    """(metric key, label, format) of the metrics a run's summary shows, in order, for a plant
    described by ``model`` scored by ``market``: the power's tracking error, each set-point
    output's deviation, minimum and (for a flow) reversal time, each band output's range, time
    outside and excursion, each site's range, time outside and excursion, each input's time at a
    limit, the solve times and fallbacks, and the market's score."""
    units = {v.name: v.unit for v in model.outputs}
    r = model.roles
    rows = []
    stem, unit = stem_unit(r.power)
    for k, what in (("rms", "RMS"), ("mean_abs", "mean |e|"), ("max_abs", "max |e|")):
        rows.append((f"{stem}_err_{k}_{unit}", f"{stem} error {what} [{units[r.power]}]", "{:.4f}"))
    for name in r.setpoints:
        stem, unit = stem_unit(name)
        rows += [(f"{stem}_dev_rms_{unit}", f"{stem} deviation RMS [{units[name]}]", "{:.4f}"),
                 (f"{stem}_dev_rms_vs_nominal_{unit}", f"{stem} deviation RMS from the nominal target "
                                                        f"[{units[name]}]", "{:.4f}"),
                 (f"{stem}_min_{unit}", f"{stem} min [{units[name]}]", "{:.4f}")]
        if name in r.flows:
            rows.append((f"{stem}_reversal_time_s", f"{stem} reversal ({stem} <= 0) [s]", "{:.0f}"))
    for name in r.bands:
        stem, unit = stem_unit(name)
        rows += [(f"{stem}_min_{unit}", f"{stem} min [{units[name]}]", "{:.2f}"),
                 (f"{stem}_max_{unit}", f"{stem} max [{units[name]}]", "{:.2f}"),
                 (f"{stem}_outside_band_time_s", f"{stem} outside band [s]", "{:.0f}"),
                 (f"{stem}_max_excursion_{unit}", f"{stem} max excursion [{units[name]}]", "{:.3f}")]
    for name in r.sites:   # each site's pressure against the band: the supply contract is per site
        stem, unit = stem_unit(name)
        rows += [(f"{stem}_min_{unit}", f"{stem} min [{units[name]}]", "{:.2f}"),
                 (f"{stem}_max_{unit}", f"{stem} max [{units[name]}]", "{:.2f}"),
                 (f"{stem}_outside_band_time_s", f"{stem} outside band [s]", "{:.0f}"),
                 (f"{stem}_max_excursion_{unit}", f"{stem} max excursion [{units[name]}]", "{:.3f}"),
                 (f"{stem}_relief_time_s", f"{stem} safety valve open [s]", "{:.0f}")]
    rows += [(f"{v.name}_saturated_time_s", f"{v.name} at a limit [s]", "{:.0f}") for v in model.inputs]
    rows += [(f"{v.name}_chatter_max_per_10min", f"{v.name} reversals, most in 10 min", "{:d}") for v in model.inputs]
    rows += [("solve_time_median_ms", "solve time median [ms]", "{:.3f}"),
             ("solve_time_p99_ms", "solve time p99 [ms]", "{:.3f}"),
             ("solve_time_max_ms", "solve time max [ms]", "{:.3f}"),
             ("deadline_misses", "deadline misses", "{:d}"),
             ("n_status_not_ok", "fallback decisions", "{:d}")]
    rows += [(f"{market.key}_{k}", f"{market.key.upper()} {k}", "{:.4f}") for k in market.score_keys]
    return rows


#: a move of an input counts towards chattering when at least this fraction of its range …
CHATTER_MOVE = 0.01
#: … and the run's summary warns when some 10-min window holds more reversals than this (one
#: every 6 s: a valve that hunts, which wears it, whatever the tracking)
CHATTER_WARN_PER_10MIN = 100


def chatter(u: np.ndarray, dt_s: float, u_range: float) -> int:
    """The most direction reversals of ``u`` in any 10-min window, counting moves of at least
    :data:`CHATTER_MOVE` of its range ``u_range`` (smaller moves are ignored, not merged)."""
    d = np.diff(np.asarray(u, float))
    idx = np.flatnonzero(np.abs(d) >= CHATTER_MOVE * max(float(u_range), 1e-12))
    if idx.size < 2:
        return 0
    flips = idx[1:][np.sign(d[idx[1:]]) != np.sign(d[idx[:-1]])]   # step index of each reversal
    win = max(1, int(round(600.0 / dt_s)))
    # for each reversal, how many fall within the window ending there
    return int(np.max(np.arange(1, flips.size + 1) - np.searchsorted(flips, flips - win + 1))) if flips.size else 0


def target_shift(traj: pd.DataFrame, name: str):
    """The shift the controller applied to the reference of set-point output ``name`` (its
    decision info ``<stem>_target_shift_<unit>``, e.g. the EKF's offset-free y2 target), as an
    array over ``traj``'s rows, or None where it recorded none or never shifted."""
    stem, unit = stem_unit(name)
    col = f"info_{stem}_target_shift_{unit}"
    if col not in traj.columns:
        return None
    v = np.nan_to_num(pd.to_numeric(traj[col], errors="coerce").to_numpy(dtype=float))
    return v if np.any(v != 0.0) else None


def required_columns(model) -> tuple[str, ...]:
    """The columns :func:`compute_metrics` needs of a trajectory of a plant described by ``model``."""
    r = model.roles
    cols = ["t_s", reference_name(r.power), r.power]
    for name in r.setpoints:
        cols += [reference_name(name), name]
    cols += [n for n in r.bands if n not in cols]
    cols += [v.name for v in model.inputs]
    return tuple(cols)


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
    model,
    market=None,
    band_kpa: tuple[float, float] | None = None,
    u_max=None,
    u_min=None,
    t_from_s: float = 0.0,
    signal: MarketSignal | np.ndarray | None = None,
    amplitude_mw: float | None = None,
    nominal_mw: float | None = None,
    ok_status: Iterable[str] | None = None,
    relief_kpa: float | None = None,
) -> dict[str, float | int]:
    """Metrics of one run, time-weighted on its uniform grid.

    Parameters
    ----------
    traj : DataFrame
        Trajectory in the module's format (columns :func:`required_columns`, optional site band
        outputs, ``solve_time_s``, ``deadline_missed``, ``status``), rows on a uniform time grid.
    model : the plant's description (:class:`districtfr.core.plant.PlantModel`): the roles of its
        outputs name the columns and the keys.
    market : the market whose score is computed (:class:`~districtfr.cosim.market.base.Market`);
        None: no score.
    band_kpa : (low, high)
        The supply band [kPa] of the band outputs (None: the plant's; ``(-inf, inf)``: none).
    u_max, u_min : (nu,)
        Input limits [-] (None: the plant's input range).
    t_from_s : float
        Only rows with t ≥ ``t_from_s`` [s] count (default 0: the warm-up before t = 0 is excluded).
    signal : MarketSignal, array of shape (len(traj),), or None
        The normalized signal for the market's score: a :class:`MarketSignal` is sampled at the rows'
        times; an array is taken row-aligned with ``traj``; ``None`` recovers it from the power
        reference as (ref − nominal) / amplitude.
    amplitude_mw, nominal_mw : float
        Regulation amplitude and nominal power [MW] used to normalize the power for the score (None:
        the plant's operating point).
    ok_status : iterable of str, optional
        ``status`` values (case-insensitive) that count as a successful decision; default: the
        names of the :class:`districtfr.core.contract.SolveStatus` members that are not fallbacks, as the
        master records them.
    relief_kpa : float, optional
        The sites' safety-valve set pressure [kPa]: adds each site's ``<site>_relief_time_s`` (time
        above it, the valve venting). None: a plant without valves.

    Returns
    -------
    dict[str, float | int]
        Flat, keys carry units (stem and unit of each output's name: ``y1_mw`` → ``y1_…_mw``; the
        two-site plant's keys shown):

        * ``duration_s``, ``n_samples``, ``dt_s``;
        * the power output: ``y1_err_rms_mw``, ``y1_err_mean_abs_mw``, ``y1_err_max_abs_mw``
          (error y1 − y1_ref);
        * each set-point output: ``y2_dev_rms_mjps``, ``y2_dev_max_abs_mjps`` (y2 − y2_ref),
          ``y2_min_mjps``; each flow output ``y2_reversal_time_s`` (time with y2 ≤ 0);
        * each band output, then each site's where recorded: ``pressure_min_kpa``,
          ``pressure_max_kpa``, ``pressure_outside_band_time_s``, ``pressure_max_excursion_kpa``
          (largest distance beyond the band, 0 if never outside); ``site_pressure_max_excursion_kpa``
          the largest of the sites';
        * per input: ``u1_min``, ``u1_max``, ``u1_at_max_time_s``, ``u1_at_min_time_s``,
          ``u1_saturated_time_s`` (at either limit within 1e-9);
        * if ``solve_time_s`` exists: ``solve_time_median_ms``, ``solve_time_p99_ms``,
          ``solve_time_max_ms`` (over finite entries), ``n_solves``;
          if ``deadline_missed`` exists: ``deadline_misses``; if ``status`` exists:
          ``n_status_not_ok``;
        * with a market (key ``pjm``): ``pjm_n_windows`` and, when there is at least one complete
          5-minute window, ``pjm_accuracy``, ``pjm_delay``, ``pjm_precision``, ``pjm_composite``.

    Raises
    ------
    ValueError
        Missing columns, non-finite values in the required columns, a non-uniform grid, fewer than
        2 rows with t ≥ ``t_from_s``, or a ``signal`` array of the wrong length.
    """
    roles = model.roles
    op = model.operating_point
    band_kpa = (op.band_kpa or (-math.inf, math.inf)) if band_kpa is None else band_kpa
    u_min = tuple(v.min for v in model.inputs) if u_min is None else tuple(u_min)
    u_max = tuple(v.max for v in model.inputs) if u_max is None else tuple(u_max)
    nominal_mw = op.nominal_mw if nominal_mw is None else nominal_mw
    amplitude_mw = op.amplitude_mw if amplitude_mw is None else amplitude_mw
    required = required_columns(model)
    missing = [c for c in required if c not in traj.columns]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; has {list(traj.columns)}")
    t_all = traj["t_s"].to_numpy(dtype=float)
    mask = t_all >= t_from_s - 1e-9
    sel = traj.loc[mask]
    if len(sel) < 2:
        raise ValueError(f"fewer than 2 samples with t >= {t_from_s} s")
    sites = [n for n in roles.sites if n in sel.columns and sel[n].notna().all()]
    cols = {c: sel[c].to_numpy(dtype=float) for c in (*required, *sites)}
    bad = [c for c, v in cols.items() if not np.isfinite(v).all()]
    if bad:
        raise ValueError(f"non-finite values in column(s) {bad} (t >= {t_from_s} s)")
    t = cols["t_s"]
    dt = _grid_step(t)
    n = t.size

    def duration(flags: np.ndarray) -> float:
        return float(np.count_nonzero(flags) * dt)

    out: dict[str, float | int] = {"duration_s": n * dt, "n_samples": int(n), "dt_s": dt}

    stem, unit = stem_unit(roles.power)
    e1 = cols[roles.power] - cols[reference_name(roles.power)]
    out[f"{stem}_err_rms_{unit}"] = float(np.sqrt(np.mean(e1**2)))
    out[f"{stem}_err_mean_abs_{unit}"] = float(np.mean(np.abs(e1)))
    out[f"{stem}_err_max_abs_{unit}"] = float(np.max(np.abs(e1)))

    for name in roles.setpoints:
        stem, unit = stem_unit(name)
        y = cols[name]
        ref = cols[reference_name(name)]
        shift = target_shift(sel, name)
        if shift is not None:   # the target the controller used (an offset-free shift): scored against it
            out[f"{stem}_dev_rms_vs_nominal_{unit}"] = float(np.sqrt(np.mean((y - ref) ** 2)))
            ref = ref + shift
        e = y - ref
        out[f"{stem}_dev_rms_{unit}"] = float(np.sqrt(np.mean(e**2)))
        out[f"{stem}_dev_max_abs_{unit}"] = float(np.max(np.abs(e)))
        out[f"{stem}_min_{unit}"] = float(np.min(y))
    for name in roles.flows:
        if name in cols:
            out[f"{stem_unit(name)[0]}_reversal_time_s"] = duration(cols[name] <= 0.0)

    lo, hi = band_kpa
    excursions = []
    for name in (*roles.bands, *sites):
        stem, unit = stem_unit(name)
        p = cols[name]
        out[f"{stem}_min_{unit}"] = float(np.min(p))
        out[f"{stem}_max_{unit}"] = float(np.max(p))
        out[f"{stem}_outside_band_time_s"] = duration((p < lo) | (p > hi))
        out[f"{stem}_max_excursion_{unit}"] = exc = float(max(0.0, lo - np.min(p), np.max(p) - hi))
        if name in sites:
            excursions.append(exc)
            if relief_kpa is not None:   # the site's safety valve venting
                out[f"{stem}_relief_time_s"] = duration(p > relief_kpa)
    if excursions:
        out["site_pressure_max_excursion_kpa"] = max(excursions)

    for i, v in enumerate(model.inputs):
        name = v.name
        u = cols[name]
        at_max = u >= u_max[i] - _LIMIT_ATOL
        at_min = u <= u_min[i] + _LIMIT_ATOL
        out[f"{name}_min"] = float(np.min(u))
        out[f"{name}_max"] = float(np.max(u))
        out[f"{name}_at_max_time_s"] = duration(at_max)
        out[f"{name}_at_min_time_s"] = duration(at_min)
        out[f"{name}_saturated_time_s"] = duration(at_max | at_min)
        out[f"{name}_chatter_max_per_10min"] = chatter(u, dt, u_max[i] - u_min[i])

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

    if market is None:
        return out
    if signal is None:
        sig = (cols[reference_name(roles.power)] - nominal_mw) / (amplitude_mw or math.nan)
    elif isinstance(signal, MarketSignal):
        sig = np.asarray(signal.value_at(t), dtype=float)
    else:
        arr = np.asarray(signal, dtype=float).reshape(-1)
        if arr.size != len(traj):
            raise ValueError(f"the signal has {arr.size} samples, the trajectory has {len(traj)} rows")
        sig = arr[mask]
    key = market.key
    out[f"{key}_n_windows"] = 0
    if not amplitude_mw:     # no regulation offered: nothing to score against the signal
        return out
    response = (cols[roles.power] - nominal_mw) / amplitude_mw
    try:
        score = market.score(sig, response, dt, t0_s=float(t[0]))
    except ValueError:
        score = None  # the market cannot score this run (too short, or a grid it does not take)
    if score is not None:
        out[f"{key}_n_windows"] = score["n_windows"]
        for k in market.score_keys:
            out[f"{key}_{k}"] = score[k]
    return out
