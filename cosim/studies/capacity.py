"""Regulation capacity: the largest ``signal.amplitude_mw`` a district can sell, by bisection on sweeps.

A **capacity study** (TOML)::

    name = "capability"
    days = ["regd_pjm_2020-07-16_2s.csv", "regd_pjm_2020-07-17_2s.csv"]   # signal.file of each day
    heat_levels = [0.7, 0.85, 1.0, 1.15, 1.3]   # Q_L1 and Q_L2 scaled together, plant and model (1.0: the scenario's)
    amplitude_mw = [0.5, 4.0]     # the bracket searched [MW]
    tolerance_mw = 0.1            # bisection stops when the bracket is this narrow
    min_score = 0.75              # PJM composite required on every day (PJM's qualification: 0.75)
    band_tolerance_kpa = 0.5      # largest excursion of either site's pressure beyond the band
    set = ["run.duration_s=86400"]   # overrides for every formulation
    prices = "prices.csv"         # optional: hourly regulation prices → revenue
    market = "pjm_regd"           # the market that scores and settles (the default)

    [[formulations]]
    label = "paper"
    scenario = "../scenarios/regulation_paper.toml"   # relative to this file, or scenarios/
    [[formulations]]
    label = "heat shifting"
    scenario = "../scenarios/regulation_day.toml"
    set = ["controller.horizon=5"]

**Feasible** at amplitude A: on every day the run completes, each site's pressure stays within
``band_tolerance_kpa`` of the scored band (``site_pressure_max_excursion_kpa``), the inter-site
heat flow never reverses (``y2_reversal_time_s`` = 0, y2 > 0 throughout) and the PJM composite is
≥ ``min_score``. The **capacity** of a (formulation, heat level) is the largest feasible A found by
bisection on the bracket (assumed monotone: feasible up to the capacity, infeasible above); if even
the bracket's low end is infeasible the capacity is reported as 0, if its high end is feasible as
the high end (flagged ``at_bracket_top``).

All (formulation, heat level) pairs bisect together: each round evaluates one amplitude per pair on
every day as one sweep (:mod:`districtfr.cosim.studies.sweep`), so the cluster stays busy, and every run is journalled
under the study's output directory — a restarted study reuses every run already finished.

Infeasibility is cheaper to find than feasibility, so the study does not pay for it in whole days:
each run ends as soon as a site's pressure is beyond the band tolerance or y2 ≤ 0 (checked every
30 s of simulated time; the row says ``stopped: …`` with the reason and the time), and a point's
runs are dispatched day by day in the study's order, so the later days of a point whose earlier day
is already infeasible are dropped from the queue or cancelled while they run. Only the composite
criterion needs a whole day. A stopped row is reused by a restarted study with the same rules only.

**Revenue** (PJM Manual 28, regulation market settlement): for each hour h of a day,
capability credit = A · s_h · RMCCP_h and performance credit = A · s_h · mileage_h · RMPCP_h,
A the capacity [MW], s_h the hour's performance score (its composite), RMCCP and
RMPCP the capability and performance clearing prices [$/MW-h] and mileage_h the mileage ratio
(RegD mileage / RegA mileage) of the price file. The price CSV has columns ``hour`` (0–23, hour
from the signal's start), ``capability_usd_per_mwh``, ``performance_usd_per_mwh``,
``mileage_ratio``; the same hours apply to each chosen day.

The keys are validated by :data:`CAPACITY_SCHEMA` (every problem listed at once).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Hashable, Iterable

import pandas as pd

from districtfr.core.paths import REPO
from districtfr.core.schema import REQUIRED, Field, Section
from districtfr.cosim.market.base import DEFAULT_MARKET, market
from districtfr.cosim.scenario import ScenarioError, market_problem
from districtfr.cosim.studies.sweep import (
    SET_FIELD,
    STOPPED,
    Case,
    Study,
    StudyError,
    check_workers,
    finished_ids,
    parse_study,
    plain_name,
    probe_scheduler,
    read_results,
    read_study_file,
    run_sweep,
)

__all__ = ["CapacityStudy", "Formulation", "load_capacity_study", "bisect_many", "feasible",
           "run_capacity", "CapacityResult", "capacity_table"]


@dataclass(frozen=True)
class Formulation:
    label: str
    scenario: Path
    sets: tuple[str, ...] = ()


@dataclass(frozen=True)
class CapacityStudy:
    name: str
    days: tuple[str, ...]
    heat_levels: tuple[float, ...]
    bracket_mw: tuple[float, float]
    tolerance_mw: float
    min_score: float
    band_tolerance_kpa: float
    sets: tuple[str, ...]
    formulations: tuple[Formulation, ...]
    prices: Path | None = None
    source: Path | None = None
    market: str = DEFAULT_MARKET


# --------------------------------------------------------------------------------------------------
# the study file
# --------------------------------------------------------------------------------------------------


def _days(v) -> str | None:
    if isinstance(v, list) and v and all(isinstance(d, str) for d in v):
        return None
    return f"must be a non-empty list of signal files, got {v!r}"


def _non_empty(v) -> str | None:
    return None if len(v) else "must not be empty"


#: the capacity study file (module docstring)
CAPACITY_SCHEMA = Section("capacity", (
    Field("name", "str", None, check=plain_name, doc="the study's name (default: the file's stem)"),
    Field("description", "str", ""),
    Field("days", "any", REQUIRED, check=_days, doc="the signal files every amplitude must pass"),
    Field("heat_levels", "floats", (1.0,), min=0.0, min_exclusive=True, check=_non_empty,
          doc="heat demand as a fraction of the nominal, in the plant and the controller's model"),
    Field("amplitude_mw", "floats", (0.5, 4.0), length=2, min=0.0, min_exclusive=True, increasing=True,
          unit="MW", doc="the bracket bisected"),
    Field("tolerance_mw", "float", 0.1, min=0.0, min_exclusive=True, unit="MW", doc="the bisection's resolution"),
    Field("min_score", "float", 0.75, min=0.0, max=1.0, doc="the market's composite a day must reach"),
    Field("band_tolerance_kpa", "float", 0.5, min=0.0, unit="kPa", doc="how far a site may leave the band"),
    SET_FIELD,
    Field("prices", "str", None, doc="hourly price file: also settle the credits"),
    Field("market", "str", DEFAULT_MARKET, check=market_problem, doc="the market that scores and settles"),
), sections=(Section("formulations", (
    Field("label", "str", REQUIRED, check=lambda v: None if v else "must be a non-empty string",
          doc="the curve's legend text"),
    Field("scenario", "str", REQUIRED, doc="a scenario file"),
    SET_FIELD,
), array=True, doc="the formulations compared"),))


def load_capacity_study(path, *, min_score: float | None = None, prices=None,
                        overrides: Iterable[str] = ()) -> CapacityStudy:
    """Read and validate a capacity study; ``min_score``/``prices`` override the file's, ``overrides``
    ("key=value") apply to every formulation's scenario. Raises :class:`StudyError` (all problems)."""
    path = Path(path)
    raw = read_study_file(path, "capacity study file")
    if min_score is not None:
        raw["min_score"] = min_score
    if prices is not None:
        raw["prices"] = str(Path(prices).resolve())
    return parse_capacity_study(raw, source=path.resolve(), overrides=overrides)


def parse_capacity_study(raw: dict, *, source: Path | None = None, overrides=()) -> CapacityStudy:
    where = str(source) if source else "capacity study"
    base = source.parent if source else Path.cwd()
    bad: list[str] = []
    v = CAPACITY_SCHEMA.parse(raw, "", bad)
    name = v["name"] if v["name"] is not None else (source.stem if source else "capacity")
    if v["name"] is None and plain_name(name) is not None:
        bad.append(f"name: the file's stem {name!r} is not a plain name; give name = \"…\"")
    days = v["days"] or []
    levels, bracket = list(v["heat_levels"]), list(v["amplitude_mw"])
    sets = [*v["set"], *overrides]
    prices = None
    if v["prices"] is not None:
        p = Path(v["prices"]).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            bad.append(f"prices: file {str(p)!r} not found")
        else:
            prices = p
    if not v["formulations"] and not any(b.startswith("formulations") for b in bad):
        bad.append("formulations: must be a non-empty array of tables ([[formulations]])")
    forms = []
    for i, e in enumerate(v["formulations"]):
        path = None
        if e["scenario"] is not None:
            for d in (base, REPO, REPO / "scenarios"):
                if (d / e["scenario"]).is_file():
                    path = (d / e["scenario"]).resolve()
                    break
            if path is None:
                bad.append(f"formulations[{i}].scenario: {e['scenario']!r} not found")
        if path is not None and e["label"]:
            forms.append(Formulation(label=e["label"], scenario=path, sets=tuple(e["set"])))
    labels = [f.label for f in forms]
    if len(set(labels)) != len(labels):
        bad.append(f"formulations: labels must differ, got {labels}")
    study = CapacityStudy(name=str(name), days=tuple(days), heat_levels=tuple(levels),
                          bracket_mw=tuple(bracket), tolerance_mw=v["tolerance_mw"], min_score=v["min_score"],
                          band_tolerance_kpa=v["band_tolerance_kpa"], sets=tuple(sets),
                          formulations=tuple(forms), prices=prices, source=source, market=v["market"])
    if not bad:
        # every (formulation, day, heat level) at both ends of the bracket must be a valid scenario
        try:
            _cases(study, [(f.label, lv, a) for f in forms for lv in levels for a in bracket])
        except ScenarioError as exc:
            bad += exc.problems
    if prices is not None and not bad:
        try:
            market(study.market).load_prices(prices)
        except ValueError as exc:
            bad.append(f"prices: {exc}")
    if bad:
        raise StudyError(where, bad)
    return study


# --------------------------------------------------------------------------------------------------
# bisection
# --------------------------------------------------------------------------------------------------


def bisect_many(keys: Iterable[Hashable], lo: float, hi: float, tol: float,
                evaluate: Callable[[list[tuple[Hashable, float]]], dict]) -> dict:
    """Largest feasible x in [lo, hi] for each key, all keys bisected in lockstep.

    ``evaluate(points)`` gets a batch of (key, x) and returns {(key, x): bool feasible}; each round
    asks one batch: the midpoint of every key's bracket until it is at most ``tol`` wide. The ends
    of the bracket are asked last and only where needed — ``lo`` for a key none of whose midpoints
    was feasible, ``hi`` for a key all of whose midpoints were — since in a study an end is the
    costliest point to learn least from (a feasible run costs whole days, an infeasible one ends
    early). Feasibility is assumed monotone in x (true up to the capacity, false above). Returns
    key → {"capacity": largest feasible x (0.0 if lo is infeasible), "lo", "hi" (final bracket),
    "at_bracket_top": hi feasible, "evaluations": [(x, ok)…] in the order asked, "resolved"}.
    ``evaluate`` may answer None for a point it cannot decide (e.g. a study read from an interrupted
    journal): that key stops there, ``resolved`` False, its bracket what was learnt so far.
    """
    keys = list(keys)
    state = {k: {"lo": lo, "hi": hi, "evaluations": [], "capacity": 0.0, "at_bracket_top": False,
                 "resolved": True} for k in keys}
    lo_seen = dict.fromkeys(keys, False)   # a feasible point is known (the capacity is >= state lo)
    hi_seen = dict.fromkeys(keys, False)   # an infeasible point is known
    while True:
        active = [k for k in keys if state[k]["resolved"] and state[k]["hi"] - state[k]["lo"] > tol]
        if not active:
            break
        mids = {k: 0.5 * (state[k]["lo"] + state[k]["hi"]) for k in active}
        res = evaluate([(k, mids[k]) for k in active])
        for k in active:
            if res[(k, mids[k])] is None:
                state[k]["resolved"] = False
                continue
            ok = bool(res[(k, mids[k])])
            state[k]["evaluations"].append((mids[k], ok))
            if ok:
                state[k]["lo"] = state[k]["capacity"] = mids[k]
                lo_seen[k] = True
            else:
                state[k]["hi"] = mids[k]
                hi_seen[k] = True
    ends = ([(k, lo) for k in keys if state[k]["resolved"] and not lo_seen[k]]
            + [(k, hi) for k in keys if state[k]["resolved"] and not hi_seen[k]])
    if ends:
        res = evaluate(ends)
        for k, x in ends:
            if res[(k, x)] is None:
                state[k]["resolved"] = False
                continue
            ok = bool(res[(k, x)])
            state[k]["evaluations"].append((x, ok))
            if x == hi and ok:
                state[k].update(capacity=hi, lo=hi, at_bracket_top=True)
            elif x == lo and ok and not state[k]["at_bracket_top"]:
                state[k]["capacity"] = lo
            elif x == lo and not ok:
                state[k].update(capacity=0.0, hi=lo)
    return state


def feasible(row, *, min_score: float, band_tolerance_kpa: float) -> tuple[bool, str]:
    """(ok, reason) of one day's run: complete, each site within the band tolerance, no reversal,
    PJM composite ≥ ``min_score``."""
    status = str(row.get("status"))
    if status.startswith(STOPPED):   # ended early by a broken rule (districtfr.cosim.studies.sweep.run_case)
        return False, status.split(":", 1)[-1].strip()
    if status != "complete":
        return False, f"status {row.get('status')}: {row.get('error')}"
    exc = row.get("site_pressure_max_excursion_kpa")
    if exc is None or not exc <= band_tolerance_kpa:
        return False, f"site pressure {exc:.3f} kPa beyond the band" if exc is not None else "no site pressure"
    rev = row.get("y2_reversal_time_s")
    if rev is None or rev > 0:
        return False, f"y2 reversed for {rev:g} s"
    score = row.get("pjm_composite")
    if score is None or not score >= min_score:
        return False, f"PJM composite {score}"
    return True, "ok"


# --------------------------------------------------------------------------------------------------
# revenue
# --------------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------------
# the study on sweeps
# --------------------------------------------------------------------------------------------------


def stop_rules(study: CapacityStudy) -> dict:
    """The early-stop rules of the study's runs (:func:`districtfr.cosim.studies.sweep.run_case`): a run ends as soon as
    a site's pressure is beyond the band tolerance or y2 ≤ 0 — either makes the point infeasible
    whatever the rest of the day does. Checked every 15 steps (30 s)."""
    return {"tolerance_kpa": float(study.band_tolerance_kpa), "y2_min_mjps": 0.0, "every_steps": 15}


def _level_overrides(form: Formulation, level: float, sets) -> dict:
    """Q_L1, Q_L2 of the formulation's scenario scaled by ``level``, in the plant and in the
    controller's model alike: the operator offering regulation knows the district's heat demand
    (the model's equilibrium, hence the y2 reference and the predictions, follow it). Scaling the
    plant only would measure a heat-demand mismatch the controller is not told about instead."""
    from districtfr.cosim.scenario import load_scenario
    sc = load_scenario(form.scenario, [*sets, *form.sets])
    P, M = sc.plant_params(), sc.model_params()
    return {"plant.params.Q_L1": round(level * P.Q_L1, 9), "plant.params.Q_L2": round(level * P.Q_L2, 9),
            "model.Q_L1": round(level * M.Q_L1, 9), "model.Q_L2": round(level * M.Q_L2, 9)}


def _cases(study: CapacityStudy, points) -> tuple[list[Case], dict]:
    """The sweep cases of (formulation label, heat level, amplitude) points on every day (each
    distinct run once), and point → [(case id, day), …]. Raises StudyError on bad cases."""
    forms = {f.label: f for f in study.formulations}
    cases: dict[str, Case] = {}
    per_point: dict[tuple, list] = {}
    for label, level, amp in points:
        f = forms[label]
        q = _level_overrides(f, level, study.sets)
        entries = [{"signal.file": d, "signal.amplitude_mw": float(amp), **q} for d in study.days]
        sub = parse_study({"name": study.name, "base": str(f.scenario), "set": [*study.sets, *f.sets],
                           "cases": entries}, source=study.source)
        per_point[(label, level, float(amp))] = [(c.id, c.overrides["signal.file"]) for c in sub.cases]
        for c in sub.cases:
            cases.setdefault(c.id, c)
    return list(cases.values()), per_point


@dataclass
class CapacityResult:
    table: pd.DataFrame            # one row per (formulation, heat level)
    runs: pd.DataFrame             # every run of the study, with its point
    out_dir: Path
    figure: Path | None = None
    notes: list[str] = field(default_factory=list)


def run_capacity(study: CapacityStudy, out_dir, *, workers=None, scheduler=None, progress=None,
                 log=print, journal_only: bool = False) -> CapacityResult:
    """Bisect every (formulation, heat level) on the sweep machinery; write ``capacity.csv``,
    ``runs.parquet``, ``metadata.json`` and the capability figure into ``out_dir`` (runs journalled
    in ``sweep/``). ``out_dir`` is held for the whole study (a second study or sweep on it is
    refused); bad workers, scheduler or folder raise an InputError before anything is written.

    ``journal_only``: run nothing, follow the bisection through the runs already journalled (an
    interrupted study's state); a (formulation, heat level) whose next point has no verdict yet is
    reported ``resolved`` False with the bracket learnt so far. An ``out_dir`` without any
    journalled run is an InputError (there is nothing to report)."""
    from districtfr.core.errors import InputError
    from districtfr.core.lock import FolderLock

    out_dir = Path(out_dir)
    if journal_only:
        if not (out_dir / "sweep" / "cases").is_dir() or not any((out_dir / "sweep" / "cases").glob("*.parquet")):
            raise InputError(f"{out_dir}: no journalled run of a capacity study there; run the study "
                             f"without --journal-only (or give its --out)")
    else:
        check_workers(workers)
        if scheduler is not None:
            probe_scheduler(scheduler)
    created = not out_dir.exists()
    lock = FolderLock(out_dir, "capacity study").acquire()
    try:
        return _run_capacity(study, out_dir, workers=workers, scheduler=scheduler, progress=progress, log=log,
                             journal_only=journal_only, created=created)
    finally:
        lock.release()


def _run_capacity(study, out_dir, *, workers, scheduler, progress, log, journal_only, created) -> CapacityResult:
    sweep_dir = out_dir / "sweep"
    rows_by_point: dict[tuple, list[dict]] = {}
    round_no = [0]

    rules = stop_rules(study)

    def ok_row(r) -> bool:
        return feasible(r, min_score=study.min_score, band_tolerance_kpa=study.band_tolerance_kpa)[0]

    def from_journal(points):
        pts = [(k[0], k[1], x) for k, x in points]
        cases, per_point = _cases(study, pts)
        usable = finished_ids(sweep_dir, cases, False, rules) if (sweep_dir / "cases").is_dir() else set()
        df = read_results(sweep_dir, usable) if usable else pd.DataFrame()
        df = df.set_index("case_id") if len(df) else df
        out = {}
        for (key, x), (lab, lv, amp) in zip(points, pts):
            ids = per_point[(lab, lv, float(amp))]
            day_rows = [df.loc[cid].to_dict() | {"case_id": cid, "day": day} for cid, day in ids if cid in df.index]
            oks = [feasible(r, min_score=study.min_score, band_tolerance_kpa=study.band_tolerance_kpa)
                   for r in day_rows]
            for r, (ok, why) in zip(day_rows, oks):
                r.update(formulation=lab, heat_level=lv, amplitude_mw=float(amp), feasible=ok, reason=why)
            if day_rows:
                rows_by_point[(lab, lv, float(amp))] = day_rows
            if any(not ok for ok, _ in oks):
                out[(key, x)] = False
            elif len(day_rows) == len(ids):
                out[(key, x)] = True
            else:
                out[(key, x)] = None
        return out

    def evaluate(points):
        pts = [(k[0], k[1], x) for k, x in points]
        cases, per_point = _cases(study, pts)
        points_of: dict[str, list[tuple]] = {}
        for pt, ids in per_point.items():
            for cid, _ in ids:
                points_of.setdefault(cid, []).append(pt)
        # a point is infeasible once one day is: its other days are not run (or are cancelled)
        known = read_results(sweep_dir, [c.id for c in cases]) if (sweep_dir / "cases").is_dir() else None
        decided = set()
        if known is not None and len(known):
            usable = finished_ids(sweep_dir, cases, False, rules)
            for _, r in known.iterrows():
                if r["case_id"] in usable and not ok_row(r.to_dict()):
                    decided.update(points_of.get(r["case_id"], []))
        needed = {cid for pt, ids in per_point.items() if pt not in decided for cid, _ in ids}
        known_ids = set(known["case_id"]) if known is not None and len(known) else set()
        # day by day (the study's order): the first day of every point runs before any second day
        order = {d: i for i, d in enumerate(study.days)}
        run_cases = sorted((c for c in cases if c.id in needed or c.id in known_ids),
                           key=lambda c: order.get(c.overrides["signal.file"], 0))
        round_no[0] += 1
        log(f"capacity round {round_no[0]}: {len(pts)} amplitude(s) × {len(study.days)} day(s) = "
            f"{len(cases)} run(s), {len(cases) - len(run_cases)} not needed (a day already infeasible)")

        def on_row(row):
            if ok_row(row):
                return []
            return [cid for pt in points_of.get(row["case_id"], []) for cid, _ in per_point[pt]
                    if cid != row["case_id"]]

        st = Study(name=f"{study.name}-round{round_no[0]}", description="", source=None,
                   base=study.formulations[0].scenario, sets=(), axes=("signal.file", "signal.amplitude_mw"),
                   cases=tuple(Case(index=i, overrides=c.overrides, scenario=c.scenario, raw=c.raw, id=c.id,
                                    digest=c.digest)
                               for i, c in enumerate(run_cases)), stop_rules=rules)
        res = run_sweep(st, sweep_dir, client=client, progress=progress, on_row=on_row)
        df = res.results.set_index("case_id") if len(res.results) else pd.DataFrame()
        out = {}
        for (key, x), (lab, lv, amp) in zip(points, pts):
            day_rows = [df.loc[cid].to_dict() | {"case_id": cid, "day": day}
                        for cid, day in per_point[(lab, lv, float(amp))] if cid in df.index]
            oks = [feasible(r, min_score=study.min_score, band_tolerance_kpa=study.band_tolerance_kpa)
                   for r in day_rows]
            for r, (ok, why) in zip(day_rows, oks):
                r.update(formulation=lab, heat_level=lv, amplitude_mw=float(amp), feasible=ok, reason=why)
            rows_by_point[(lab, lv, float(amp))] = day_rows
            complete = len(day_rows) == len(per_point[(lab, lv, float(amp))])
            if not complete and all(ok for ok, _ in oks):
                raise RuntimeError(f"capacity: runs of {lab} at {lv:g}, {amp:g} MW missing from {sweep_dir}")
            out[(key, x)] = complete and all(ok for ok, _ in oks)
        return out

    keys = [(f.label, lv) for f in study.formulations for lv in study.heat_levels]
    lo, hi = study.bracket_mw
    if journal_only:
        state = bisect_many(keys, lo, hi, study.tolerance_mw, from_journal)
    else:
        from districtfr.cosim.studies.sweep import _remove_if_only_lock, open_client
        try:
            client, closer = open_client(workers=workers, scheduler=scheduler)
        except BaseException:
            if created:
                _remove_if_only_lock(out_dir)
            raise
        try:
            state = bisect_many(keys, lo, hi, study.tolerance_mw, evaluate)
        finally:
            closer()
    mk = market(study.market)
    prices = mk.load_prices(study.prices) if study.prices is not None else None
    rows = []
    for (lab, lv), s in state.items():
        cap = s["capacity"]
        day_rows = rows_by_point.get((lab, lv, float(cap)), []) if cap > 0 else []
        row = {"formulation": lab, "heat_level": lv, "capacity_mw": cap, "bracket_lo_mw": s["lo"],
               "bracket_hi_mw": s["hi"], "at_bracket_top": s["at_bracket_top"], "resolved": s["resolved"],
               "n_evaluations": len(s["evaluations"])}
        if not s["resolved"] and not any(ok for _, ok in s["evaluations"]):
            row["bracket_lo_mw"] = 0.0   # no feasible amplitude known yet: anything below hi
        # what stopped it: the reason of the smallest infeasible amplitude tried
        bad = sorted(x for x, ok in s["evaluations"] if not ok)
        if bad:
            why = [f"{bad[0]:g} MW, {_day_tag(r['day'])}: {r['reason']}"
                   for r in rows_by_point.get((lab, lv, bad[0]), []) if not r["feasible"]]
            row["limited_by"] = "; ".join(sorted(set(why)))
        for r in day_rows:
            tag = Path(r["day"]).stem
            row[f"pjm_composite[{tag}]"] = r.get("pjm_composite")
            row[f"site_exc_kpa[{tag}]"] = r.get("site_pressure_max_excursion_kpa")
        if prices is not None and day_rows:
            tot = {"capability_usd": 0.0, "performance_usd": 0.0, "total_usd": 0.0}
            unpriced = 0
            for r in day_rows:
                sc = json.loads(r.get("pjm_hourly_composite") or "[]")
                hrs = [int(h // 3600) for h in json.loads(r.get("pjm_hour_start_s") or "[]")]
                rv = mk.settle(cap, sc, prices, hours=hrs or None)
                for k in tot:
                    tot[k] += rv[k]
                unpriced += int(rv.get("unpriced_hours", 0))
            n = len(day_rows)
            row.update({f"{k.removesuffix('_usd')}_usd_per_day": v / n for k, v in tot.items()})
            # an hour without a price (or without a score) earns nothing: say how many, never hide it
            row["unpriced_hours"] = unpriced
        rows.append(row)
    table = pd.DataFrame(rows)
    runs = pd.DataFrame([r for rs in rows_by_point.values() for r in rs])
    out_dir.mkdir(parents=True, exist_ok=True)
    table.to_csv(out_dir / "capacity.csv", index=False)
    meta = {"study": study.name, "source": str(study.source) if study.source else None,
            "days": list(study.days), "market": study.market,
            "prices": str(study.prices) if study.prices else None,
            "unpriced_hours": int(table["unpriced_hours"].sum()) if "unpriced_hours" in table else None,
            "resolved": bool(table["resolved"].all()) if len(table) else False,
            "journal_only": bool(journal_only)}
    from districtfr.cosim.loop.recording import _write_json
    _write_json(out_dir / "metadata.json", meta)
    if len(runs):
        runs.astype({c: str for c in runs.columns if runs[c].dtype == object}).to_parquet(
            out_dir / "runs.parquet", index=False)
    fig = None
    try:
        from districtfr.cosim.plots import save_figure
        from districtfr.cosim.studies.plots import plot_capability
        days = ", ".join(_day_tag(d) for d in study.days)
        fig, _ = save_figure(plot_capability(table, title=(
            f"{study.name}: largest regulation amplitude with each site within {study.band_tolerance_kpa:g} kPa "
            f"of the band, no y2 reversal and PJM composite >= {study.min_score:g} on every day ({days})")),
                             out_dir / "capability")
    except Exception as exc:   # the table stands without the figure
        log(f"capability figure not drawn: {type(exc).__name__}: {exc}")
    return CapacityResult(table=table, runs=runs, out_dir=out_dir, figure=fig)


def _day_tag(day: str) -> str:
    """``regd_pjm_2020-07-16_2s.csv`` → ``2020-07-16``."""
    return Path(day).stem.removeprefix("regd_pjm_").removesuffix("_2s")


def capacity_table(table: pd.DataFrame) -> str:
    """A text table of :func:`run_capacity`'s result."""
    if table.empty:
        return "no result"
    view = table.copy()
    for c in view.columns:
        if pd.api.types.is_float_dtype(view[c]):
            view[c] = view[c].map(lambda v: "-" if pd.isna(v) else f"{v:.3f}")
    return view.to_string(index=False)
