"""Parameter sweeps: many whole closed-loop runs of one scenario, executed on Dask distributed.

A **study file** (TOML) names a base scenario and the axes to vary::

    name = "amplitude_vs_heat"          # default: the file's stem
    base = "../scenarios/fig6.toml"     # relative to the study file, the repository, or scenarios/
    set = ["run.duration_s=600"]        # overrides of the base applied to every case (--set syntax)
    trajectories = false                # keep each case's run directory (trajectory, metadata)
    max_cases = 1000                    # refuse a study that expands to more (the default)

    [grid]                              # every combination of the axes (Cartesian product)
    "signal.amplitude_mw" = [1.0, 2.0, 3.0]
    "plant.params.Q_L2" = [4.5, 5.5]

    [[cases]]                           # and/or an explicit list; each entry is crossed with the grid
    "signal.file" = "regd_pjm_2020-07-16_2s.csv"
    [[cases]]
    "signal.file" = "regd_pjm_2020-07-17_2s.csv"

An axis is any scenario key by its dotted path (quoted, or as a TOML dotted key: both read the same),
its values native TOML values. Every case is validated through the scenario parser before anything
runs; all problems are reported at once, each with the axis (``grid.<path>``, ``cases[i].<path>``)
that caused it.

**Identity.** A case is keyed by a hash of its *resolved* scenario (every default filled in, the
name, description, figure and output directory left out): two axis values that resolve to the same
scenario are one case, and a restarted sweep recognises the cases it already ran.

**Results** in the output directory::

    study.toml          the study file as given
    cases/<id>.parquet  one row per finished case, written as it finishes (the resume journal)
    results.parquet     every finished case of the study, one row each (written at the end)
    runs/<id>/          each case's run directory (only with ``trajectories = true``)

A row holds ``case_id``, ``case_index``, one column per axis (its value), ``overrides`` (JSON),
``status`` (the run's status, ``"failed"`` if it raised), ``error``, ``wall_s``, ``worker``,
``finished_utc`` and every metric of :func:`case_metrics` (the run's metrics incl. the three PJM
components and the composite, each site's pressure against the band, restarts and fallbacks).

**Execution.** A local cluster (``workers`` processes, one thread each) or an existing one
(``scheduler`` address; its workers must import this package and see the same files, e.g. one
machine or a shared file system). The compiled code every case needs (the plant FMU, the
controller's compiled linearization) is built once in the calling process before any case is
dispatched, so workers only load it from the cache. A case that raises becomes a ``"failed"`` row
with its error; the sweep goes on. Rerunning an interrupted sweep into the same directory runs only
the cases without a row (``retry_failed`` also reruns failed ones).

**Integrity.** The output directory is held by one sweep at a time (:class:`~districtfr.core.lock.FolderLock`;
a second one is refused naming the holder). A journal file counts only if :func:`check_case_file`
accepts it: one row, its ``case_id`` the file's name, its ``scenario_resolved`` hashing to its
``scenario_sha256``, that hash the case's own. Rows are written to a temporary file and renamed into
place; ``results.parquet`` is rebuilt from verified rows only. Bad input — workers below 1, a
scheduler that does not answer as one (:func:`probe_scheduler`), a study name that is not a plain
name, more cases than ``max_cases`` (default :data:`MAX_CASES`, counted before expanding) — is an
:class:`InputError` before anything is created. A cluster without a live worker for
``no_worker_timeout_s`` ends the sweep (:class:`NoWorkersError`), journal kept.
"""
from __future__ import annotations

import copy
import dataclasses
import datetime as _dt
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import socket
import time
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import pandas as pd

from districtfr.core.errors import DistrictfrError, InputError
from districtfr.core.paths import REPO
from districtfr.core.schema import REQUIRED, Field, Section
from districtfr.cosim.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    overrides_problem,
    parse_scenario,
    resolve,
    scenarios_dir,
)

__all__ = ["StudyError", "Study", "Case", "load_study", "parse_study", "expand_cases", "case_id",
           "run_case", "run_sweep", "SweepResult", "SweepProgress", "case_metrics", "read_results", "set_path",
           "prebuild", "summary_table", "open_client", "is_sweep_dir", "AXIS_COLUMNS_KEY",
           "flatten", "finished_ids", "STOPPED", "CANCELLED", "check_case_file", "scenario_digest",
           "REJECTED_KEY", "NoWorkersError", "check_workers", "probe_scheduler", "plain_name", "read_study_file",
           "MAX_CASES"]

CASES_DIR = "cases"
RESULTS_NAME = "results.parquet"
RUNS_DIR = "runs"


def _non_empty(v) -> str | None:
    return None if v else "must be a non-empty string"


_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")


def plain_name(v) -> str | None:
    """A study's name becomes a folder under ``sweeps/``: one plain path component (letters,
    digits, ``. _ -``, not starting with a dot, at most 100 characters), never a path."""
    if isinstance(v, str) and _PLAIN_NAME.fullmatch(v):
        return None
    return (f"must be a plain name (letters, digits, '.', '_', '-'; not a path), got {v!r}; "
            f"choose the folder with --out")


#: the most cases a study may expand to unless it says otherwise (``max_cases``)
MAX_CASES = 1000
#: the largest study file read [bytes]
MAX_STUDY_FILE_BYTES = 1_000_000


def read_study_file(path: Path, what: str = "study file") -> dict:
    """A study file's TOML table; :class:`StudyError` if missing, too large or not TOML."""
    path = Path(path)
    if not path.is_file():
        raise StudyError(str(path), [f"{what} not found"])
    size = path.stat().st_size
    if size > MAX_STUDY_FILE_BYTES:
        raise StudyError(str(path), [f"{size:,} bytes: larger than the {MAX_STUDY_FILE_BYTES:,} a {what} may be "
                                     f"(write the axes as lists in [grid] instead of one [[cases]] per run)"])
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise StudyError(str(path), [f"not UTF-8 text ({exc.reason} at byte {exc.start})"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(str(path), [f"not valid TOML: {exc}"]) from None


#: one ``set`` key, as a study and a capacity study declare it
SET_FIELD = Field("set", "any", [], check=overrides_problem, doc="overrides of every case's scenario (\"key=value\")")
#: the sweep study file (module docstring)
STUDY_SCHEMA = Section("study", (
    Field("name", "str", None, check=plain_name, doc="the study's name (default: the file's stem)"),
    Field("description", "str", ""),
    Field("base", "str", REQUIRED, doc="the scenario file every case varies"),
    SET_FIELD,
    Field("trajectories", "bool", False, doc="keep every case's trajectory"),
    Field("max_cases", "int", MAX_CASES, min=1, doc="refuse a study that expands to more cases"),
    Field("grid", "table", {}, doc="axis = [values]: every combination is a case"),
), sections=(Section("cases", array=True, extra=True, doc="listed cases: key = value each"),))
#: resolved-scenario entries that do not change what a case computes (left out of its hash)
_NOT_HASHED = ("name", "description", "source", "figure")


class StudyError(ScenarioError):
    """A study file that cannot run; ``problems`` lists each one with its dotted path."""


@dataclass(frozen=True)
class Case:
    """One case: its ``index`` in the study, its ``overrides`` (dotted path → value), the
    validated ``scenario``, the ``raw`` scenario table it was parsed from and its ``id``;
    ``sources`` the positions in the expansion (list entry × grid combination, in that order) that
    resolved to this scenario — more than one where several are the same run, kept once."""

    index: int
    overrides: dict
    scenario: Scenario
    raw: dict
    id: str
    sources: tuple[int, ...] = ()
    #: the full SHA-256 of the resolved scenario (:func:`scenario_digest`); ``id`` is its start
    digest: str = ""


@dataclass(frozen=True)
class Study:
    """A validated study: ``base`` scenario file, fixed ``sets``, the expanded ``cases``."""

    name: str
    description: str
    source: Path | None
    base: Path
    sets: tuple[str, ...]
    axes: tuple[str, ...]
    cases: tuple[Case, ...]
    trajectories: bool = False
    #: early-stop rules of every case (:func:`run_case`), None: every case runs to its end
    stop_rules: dict | None = None


# --------------------------------------------------------------------------------------------------
# dotted paths
# --------------------------------------------------------------------------------------------------


def flatten(tbl: dict, prefix: str = "") -> dict:
    """``{"signal": {"amplitude_mw": 2}}`` and ``{"signal.amplitude_mw": 2}`` → the latter.

    Tables are descended into; any other value (also a list) is a leaf."""
    out = {}
    for k, v in tbl.items():
        path = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, path + "."))
        else:
            out[path] = v
    return out


def set_path(raw: dict, path: str, value) -> str | None:
    """Set ``raw[a][b][c] = value`` for ``path`` "a.b.c" in place (tables created as needed).
    Returns a problem text if a prefix of the path is not a table, else None."""
    parts = path.split(".")
    if not all(parts):
        return f"empty name in the dotted key {path!r}"
    node = raw
    for i, p in enumerate(parts[:-1]):
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            return f"{'.'.join(parts[:i + 1])} is not a table"
        node = nxt
    node[parts[-1]] = copy.deepcopy(value)
    return None


# --------------------------------------------------------------------------------------------------
# study files
# --------------------------------------------------------------------------------------------------


def _find_base(value, study_dir: Path | None) -> Path | None:
    p = Path(value).expanduser()
    if p.is_absolute():
        return p if p.is_file() else None
    for d in ([study_dir] if study_dir else []) + [Path.cwd(), REPO, scenarios_dir()]:
        if (d / p).is_file():
            return (d / p).resolve()
    return None


def load_study(path, overrides: Iterable[str] = (), *, max_cases: int | None = None) -> Study:
    """Read and validate a study file; ``overrides`` ("key=value") apply to the base scenario of
    every case (after the study's own ``set``). Raises :class:`StudyError` listing every problem."""
    path = Path(path)
    raw = read_study_file(path)
    return parse_study(raw, source=path.resolve(), overrides=overrides, max_cases=max_cases)


def parse_study(raw: dict, *, source: Path | None = None, overrides: Iterable[str] = (),
                max_cases: int | None = None) -> Study:
    """Validate a study table (see the module docstring) and expand its cases. ``max_cases``
    overrides the file's ``max_cases`` (the size limit)."""
    where = str(source) if source else "study"
    problems: list[str] = []
    v = STUDY_SCHEMA.parse(raw, "", problems)
    name = v["name"] if v["name"] is not None else (source.stem if source else "study")
    if v["name"] is None and plain_name(name) is not None:
        problems.append(f"name: the file's stem {name!r} is not a plain name; give name = \"…\"")
    description, trajectories = v["description"], v["trajectories"]
    sets = [*v["set"], *overrides]
    base_path = None
    base_raw: dict = {}
    if v["base"] is not None:
        base_path = _find_base(v["base"], source.parent if source else None)
        if base_path is None:
            problems.append(f"base: scenario {v['base']!r} not found")
        else:
            try:
                base_raw = tomllib.loads(base_path.read_text(encoding="utf-8"))
            except tomllib.TOMLDecodeError as exc:
                problems.append(f"base: {base_path} is not valid TOML: {exc}")
    axes: dict[str, list] = {}
    for axis, values in flatten(v["grid"]).items():
        if not isinstance(values, list) or not values:
            problems.append(f"grid.{axis}: must be a non-empty list of values, got {values!r}")
        else:
            axes[axis] = values
    entries = [flatten(e) for e in v["cases"]]
    for i, e in enumerate(entries):
        if not e:
            problems.append(f"cases[{i}]: empty (give at least one key = value)")
        for k in e:
            if k in axes:
                problems.append(f"cases[{i}].{k}: also a grid axis; vary it in one place only")
    if base_path is None:
        raise StudyError(where, problems)
    limit = max_cases if max_cases is not None else (v["max_cases"] or MAX_CASES)
    n = math.prod(len(x) for x in axes.values()) * max(1, len(entries))
    if n > limit:   # counted before anything is expanded: a million-case grid is refused at once
        problems.append(f"the study expands to {n:,} cases, more than max_cases = {limit:,}; set max_cases "
                        f"in the study file (or --max-cases) to run it anyway")
        raise StudyError(where, problems)

    base_raw, set_problems = apply_overrides(base_raw, sets)
    problems += [f"set: {p}" for p in set_problems]
    cases, case_problems = expand_cases(base_raw, base_path, axes, entries)
    problems += case_problems
    if problems:
        raise StudyError(where, problems)
    all_axes = list(axes) + [k for e in entries for k in e if k not in axes]
    return Study(name=name, description=description, source=source, base=base_path, sets=tuple(sets),
                 axes=tuple(dict.fromkeys(all_axes)), cases=tuple(cases), trajectories=trajectories)


def expand_cases(base_raw: dict, base_path: Path, axes: dict[str, list],
                 entries: list[dict]) -> tuple[list[Case], list[str]]:
    """Every (list entry × grid combination) as a validated :class:`Case`, and the problems.

    A problem of a case's scenario is reported once, under the axis whose value caused it
    (``grid.<axis> = value: …`` or ``cases[i].<key> = value: …``); a problem not traced to an
    axis is the base scenario's (``base: …``). Cases resolving to one scenario are kept once.
    """
    names = list(axes)
    combos = list(itertools.product(*(axes[a] for a in names))) if names else [()]
    entry_list = entries or [{}]
    problems: dict[Any, None] = {}
    traced: dict[tuple[str, str], list[str]] = {}
    cases: list[Case] = []
    seen: dict[str, int] = {}       # case id -> its index
    index = 0
    for ei, entry in enumerate(entry_list):
        for ci, combo in enumerate(combos):
            pos = ei * len(combos) + ci
            over = {**entry, **dict(zip(names, combo))}
            origin = {a: f"grid.{a}" for a in names}
            origin.update({k: f"cases[{ei}].{k}" for k in entry})
            raw = copy.deepcopy(base_raw)
            bad = False
            for path, value in over.items():
                msg = set_path(raw, path, value)
                if msg is not None:
                    problems[f"{origin[path]}: {msg}"] = None
                    bad = True
            try:
                sc = parse_scenario(raw, source=base_path)
            except ScenarioError as exc:
                bad = True
                for p in exc.problems:
                    key = p.split(":", 1)[0].strip()
                    hit = [a for a in over if key == a or key.startswith(a + ".") or a.startswith(key + ".")]
                    if hit:
                        a = hit[0]
                        vals = traced.setdefault((origin[a], p), [])
                        text = json.dumps(over[a], default=str)
                        if text not in vals:
                            vals.append(text)
                        problems[(origin[a], p)] = None
                    else:
                        problems[f"base: {p}"] = None
                continue
            if bad:
                continue
            digest = scenario_digest(sc)[1]
            cid = digest[:16]
            if cid in seen:
                j = seen[cid]
                cases[j] = dataclasses.replace(cases[j], sources=cases[j].sources + (pos,))
                continue
            seen[cid] = index
            cases.append(Case(index=index, overrides=over, scenario=sc, raw=raw, id=cid, sources=(pos,),
                              digest=digest))
            index += 1
    out = []
    for item in problems:
        if isinstance(item, tuple):   # an axis problem: with the values that cause it
            where, p = item
            axis = where.split(".", 1)[1] if where.startswith("grid.") else None
            vals = traced[item]
            every = axis is not None and len(vals) == len(axes[axis])
            out.append(f"{where}: {p}" if every else f"{where} = {', '.join(vals)}: {p}")
        else:
            out.append(item)
    return cases, out


def scenario_digest(scenario: Scenario) -> tuple[str, str]:
    """(text, sha256 hex) of the resolved scenario as JSON with sorted keys, without the entries
    that do not change the run (name, description, source, figure, output directory): what a case
    computes, and the hash its journal file must carry to count."""
    res = resolve(scenario)
    for k in _NOT_HASHED:
        res.pop(k, None)
    res.get("run", {}).pop("output_dir", None)
    text = json.dumps(res, sort_keys=True, default=str, separators=(",", ":"))
    return text, hashlib.sha256(text.encode()).hexdigest()


def case_id(scenario: Scenario) -> str:
    """16 hex digits of the SHA-256 of the resolved scenario (:func:`scenario_digest`)."""
    return scenario_digest(scenario)[1][:16]


# --------------------------------------------------------------------------------------------------
# one case (runs on a worker)
# --------------------------------------------------------------------------------------------------


def case_metrics(traj: pd.DataFrame, scenario: Scenario) -> dict:
    """The run's metrics (``districtfr.cosim.runs.score``: each site's pressure against the band among
    them) plus what a regulation study ranks by: ``nominal_restarts``, ``fallbacks`` the controller's
    counters at the end of the run (if it reports them), ``n_fallback_steps`` decisions not solved
    normally, and the market's hourly composite (``pjm_hour_start_s``, ``pjm_hourly_composite``, JSON
    lists: the market settles credits per hour)."""
    import numpy as np

    from districtfr.cosim.runs import run_settings, score

    m = dict(score(traj, scenario))
    sel = traj[traj["t_s"] >= -1e-9]
    for col, key in (("info_nominal_restarts", "nominal_restarts"), ("info_fallbacks", "fallbacks")):
        if col in traj.columns and len(traj):
            v = pd.to_numeric(traj[col], errors="coerce").to_numpy(dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                m[key] = int(v[-1])
    if "n_status_not_ok" in m:
        m["n_fallback_steps"] = m["n_status_not_ok"]
    mk = scenario.market
    if m.get(f"{mk.key}_n_windows"):
        kw = run_settings(scenario)
        power = kw["model"].roles.power
        t = sel["t_s"].to_numpy(dtype=float)
        try:
            s = mk.score(sel["signal"].to_numpy(dtype=float),
                         (sel[power].to_numpy(dtype=float) - kw["nominal_mw"]) / kw["amplitude_mw"],
                         float(t[1] - t[0]), t0_s=float(t[0]))
            m[f"{mk.key}_hour_start_s"] = json.dumps([float(v) for v in s["hour_start_s"]])
            m[f"{mk.key}_hourly_composite"] = json.dumps([float(v) for v in s["hourly_composite"]])
        except ValueError:
            pass
    return {k: v for k, v in m.items() if isinstance(v, (int, float, str, bool)) or v is None}


def _worker_name() -> str:
    try:
        from distributed import get_worker
        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


class _Verdict(Exception):
    """Raised by the early-stop check: the run has already broken one of the study's rules."""


#: status prefix of a case ended early by its study's stop rules
STOPPED = "stopped"
#: status of a case the sweep cancelled while it ran (never journalled)
CANCELLED = "cancelled"
CANCEL_DIR = "cancel"


class _Cancelled(Exception):
    """Raised by the early-stop check when the sweep no longer needs the case (its cancel file)."""


def _stop_check(rules: dict | None, plant, scenario: Scenario, settings, cancel_path: str | None = None):
    """The ``stop`` callable of :func:`districtfr.cosim.loop.master.run` for ``rules``: every ``every_steps`` steps
    (from t = 0 on) it reads the plant and raises :class:`_Verdict` once a site's pressure is more
    than ``tolerance_kpa`` beyond ``band_kpa`` (default: the scored band, as :func:`case_metrics`)
    or, with ``y2_min_mjps``, y2 ≤ that value. A
    verdict is only ever a rule already broken; a run that breaks a rule between two checks still
    shows it in its metrics at the end. With ``cancel_path`` it also raises :class:`_Cancelled`
    once that file exists (the sweep cancelled the case: a running task cannot be stopped otherwise)."""
    from districtfr.cosim.loop.master import plant_readings

    rules = rules or {}
    model = scenario.plant_model
    sites = tuple(model.roles.sites)
    flow = model.roles.flows[0] if model.roles.flows else None
    band = rules.get("band_kpa") or scenario.constraints.pressure_band_kpa or model.operating_point.band_kpa
    lo, hi = (float(v) for v in band)
    active = "tolerance_kpa" in rules or "band_kpa" in rules
    tol = float(rules.get("tolerance_kpa", 0.0))
    y2_min = rules.get("y2_min_mjps")
    every = max(1, int(rules.get("every_steps", 15)))
    k = [-1]
    t0, ts = settings.t0_s, settings.ts_s

    def stop():
        k[0] += 1
        t = t0 + k[0] * ts
        if k[0] % every:
            return
        if cancel_path is not None and os.path.exists(cancel_path):
            raise _Cancelled(cancel_path)
        if t < 0:
            return
        readings = plant_readings(plant) if active or y2_min is not None else {}
        if active:
            for name in sites:
                p = float(readings.get(name, math.nan))
                exc = max(lo - p, p - hi)
                if exc > tol:
                    raise _Verdict(f"{name.partition('_')[0]} {p:.2f} kPa, {exc:.2f} kPa beyond the band "
                                   f"at t = {t:.0f} s")
        if y2_min is not None and flow is not None:
            y2 = float(plant.outputs().get(flow, readings.get(flow, math.nan)))
            if y2 <= float(y2_min):
                raise _Verdict(f"{flow.partition('_')[0]} {y2:.3f} MJ/s at t = {t:.0f} s")

    return stop


def run_case(payload: dict) -> dict:
    """Run one case from its ``payload`` (``raw`` scenario table, ``source``, ``id``, ``index``,
    ``overrides``, ``run_dir`` or None, optional ``stop_rules``) and return its result row; never
    raises (an exception becomes ``status = "failed"`` with ``error``).

    ``stop_rules`` ({"band_kpa": [lo, hi] (optional), "tolerance_kpa", "y2_min_mjps" (optional),
    "every_steps"}) end the run as soon as it breaks one (:func:`_stop_check`): the row's status is
    ``"stopped: <reason>"``, it carries the rules (``stop_rules``, JSON) and only the site-pressure
    metrics of the part run. The row also splits the wall time: ``prepare_s`` (scenario, plant,
    controller build), ``loop_s`` (the closed loop), ``score_s`` (metrics and files)."""
    from districtfr.cosim.loop.recording import RunRecorder
    from districtfr.cosim.prepare import prepare

    t0 = time.perf_counter()
    rules = payload.get("stop_rules")
    row: dict[str, Any] = {"case_id": payload["id"], "case_index": int(payload["index"]),
                           "overrides": json.dumps(payload["overrides"], sort_keys=True, default=str),
                           "worker": _worker_name(), "error": None}
    if rules:
        row["stop_rules"] = json.dumps(rules, sort_keys=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            sc = parse_scenario(payload["raw"], source=Path(payload["source"]))
            text, digest = scenario_digest(sc)
            if payload.get("digest") and digest != payload["digest"]:
                raise RuntimeError("this worker resolves the case to another scenario than the sweep did "
                                   "(a different version of the package or of its files on this worker?)")
            row["scenario_sha256"], row["scenario_resolved"] = digest, text
            prep = prepare(sc)
            t1 = time.perf_counter()
            row["prepare_s"] = t1 - t0
            run_dir = payload.get("run_dir")
            if run_dir is not None:
                shutil.rmtree(run_dir, ignore_errors=True)   # a half-run case from an interrupted sweep
            verdict = None
            try:
                meta = {"scenario": resolve(sc), "plant": prep.plant_info, "case_id": payload["id"],
                        "overrides": payload["overrides"]}
                rec = RunRecorder(run_dir, metadata=meta, flush_every=500)
                cancel = payload.get("cancel_path")
                stop = (_stop_check(rules, prep.plant, sc, prep.settings, cancel)
                        if rules or cancel else None)
                try:
                    # supervised as `cosim run` is: a case whose plant left its safe region
                    # ends "tripped …", never "complete"
                    result = prep.run(rec, stop=stop)
                except _Verdict as exc:
                    verdict = str(exc)
            finally:
                prep.plant.close()
            t2 = time.perf_counter()
            row["loop_s"] = t2 - t1
            traj = rec.trajectory()
            if verdict is None:
                metrics = case_metrics(traj, sc)
                rec.write_metrics(metrics)
                row["status"] = result.status
            else:   # a part run: its PJM scores would mean nothing, its pressures are the verdict
                try:
                    metrics = {k: v for k, v in case_metrics(traj, sc).items()
                               if k.startswith(("p1_", "p2_", "site_", "y2_"))}
                except Exception:   # noqa: BLE001 — the verdict is the result
                    metrics = {}
                row["status"] = f"{STOPPED}: {verdict}"
            row["score_s"] = time.perf_counter() - t2
        row.update({k: v for k, v in metrics.items() if k not in row})
    except _Cancelled:
        row["status"] = CANCELLED
    except Exception as exc:   # a failed case is a result too; the sweep goes on
        row["status"] = "failed"
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - t0
    row["finished_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    return row


# --------------------------------------------------------------------------------------------------
# the sweep
# --------------------------------------------------------------------------------------------------


@dataclass
class SweepResult:
    """``results`` one row per case of the study (finished ones); ``ran`` ids run in this call,
    ``skipped`` ids already finished before it; ``failed`` ids whose row says failed; ``wall_s``
    the whole call [s], ``dispatch_s`` from the first case handed to the cluster to the last row
    written [s] (no build, no cluster start-up); ``workers`` the cluster's worker count."""

    out_dir: Path
    results: pd.DataFrame
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    cancelled: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    dispatch_s: float = 0.0
    workers: int = 0
    #: journal files that did not count (:func:`check_case_file`): name → reason
    rejected: dict = field(default_factory=dict)


def _journal(out_dir: Path, cid: str) -> Path:
    return out_dir / CASES_DIR / f"{cid}.parquet"


def _write_row(out_dir: Path, row: dict, case: Case) -> None:
    """One case's row as a one-row Parquet file, written next to its place and renamed into it (a
    killed sweep never leaves a half-written row that would count as finished). The row carries
    the case's key and its resolved scenario with the scenario's hash (:func:`check_case_file`)."""
    row = dict(row)
    if not row.get("scenario_sha256"):   # a row the worker could not write (it died)
        row["scenario_resolved"], row["scenario_sha256"] = scenario_digest(case.scenario)
    full = {**{f"{a}": _cell(v) for a, v in case.overrides.items()}, **row}
    df = pd.DataFrame([full])
    path = _journal(out_dir, row["case_id"])
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        df.to_parquet(part, index=False)
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)


def check_case_file(path: Path, case: Case | None = None) -> tuple[pd.DataFrame | None, str | None]:
    """``(row, None)`` for a journal file that counts, ``(None, reason)`` for one that does not.

    A file counts when it is readable, holds exactly one row, that row's ``case_id`` is the file's
    name, its ``scenario_resolved`` hashes to its ``scenario_sha256`` which starts with the case id,
    and (given ``case``) that hash is the case's own: a row copied from another case, another study
    or another version of the package, or edited by hand, never counts as this case's result."""
    try:
        df = pd.read_parquet(path)
    except Exception as exc:   # noqa: BLE001 — any unreadable file is rejected, with why
        return None, f"unreadable ({type(exc).__name__}: {str(exc)[:80]})"
    if len(df) != 1:
        return None, f"holds {len(df)} rows instead of one"
    r = df.iloc[0]
    cid = r.get("case_id")
    if cid != path.stem:
        return None, f"holds the row of case {cid!r}, not of {path.stem}"
    sha, text = r.get("scenario_sha256"), r.get("scenario_resolved")
    if not isinstance(sha, str) or not isinstance(text, str):
        return None, "carries no scenario hash (written by another version, or by hand)"
    if hashlib.sha256(text.encode()).hexdigest() != sha or not sha.startswith(str(cid)):
        return None, "its scenario does not match its hash (edited or corrupted)"
    if case is not None and case.digest and sha != case.digest:
        return None, "holds a run of another scenario than this study's case"
    return df, None


def _cell(v):
    """An axis value as a table cell: numbers, strings and bools as they are, lists as JSON text."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v, default=str)


#: ``DataFrame.attrs`` key of :func:`read_results` naming the axis columns
AXIS_COLUMNS_KEY = "axes"


def is_sweep_dir(path) -> bool:
    """Whether ``path`` is a sweep's output directory (it has a ``cases/`` journal)."""
    return (Path(path) / CASES_DIR).is_dir()


#: ``DataFrame.attrs`` key of :func:`read_results`: rejected journal files, name → reason
REJECTED_KEY = "rejected"


def read_results(out_dir, cases: Iterable[Case | str] | None = None) -> pd.DataFrame:
    """The verified journal rows of ``out_dir`` (only those of ``cases`` if given: :class:`Case`
    objects, checked against their scenario hash, or case ids), one per case, by case index.

    ``df.attrs["axes"]`` lists the axis columns (the keys of the cases' overrides),
    ``df.attrs["rejected"]`` the journal files that did not count (:func:`check_case_file`), each
    with its reason. A given :class:`Case` also sets its row's ``case_index`` (a row may come from
    another study that shared the case)."""
    out_dir = Path(out_dir)
    folder = out_dir / CASES_DIR
    if cases is None:
        wanted = {f.stem: None for f in sorted(folder.glob("*.parquet"))}
    else:
        wanted = {}
        for c in cases:
            wanted[c.id if isinstance(c, Case) else str(c)] = c if isinstance(c, Case) else None
    frames, rejected = [], {}
    for cid, c in wanted.items():
        f = folder / f"{cid}.parquet"
        if not f.is_file():
            continue
        df1, why = check_case_file(f, c)
        if why is not None:
            rejected[f.name] = why
            continue
        if c is not None:
            df1["case_index"] = c.index
        frames.append(df1)
    if not frames:
        df = pd.DataFrame()
    else:
        df = pd.concat(frames, ignore_index=True, sort=False)
        df = df.sort_values("case_index", kind="stable").reset_index(drop=True)
    axes: dict[str, None] = {}
    for text in (df["overrides"].dropna() if "overrides" in df else ()):
        axes.update(dict.fromkeys(json.loads(text)))
    df.attrs[AXIS_COLUMNS_KEY] = list(axes)
    df.attrs[REJECTED_KEY] = rejected
    return df


def _rejection(out_dir: Path, case: Case) -> str | None:
    p = _journal(out_dir, case.id)
    return check_case_file(p, case)[1] if p.is_file() else None


def finished_ids(out_dir: Path, cases, retry_failed: bool, stop_rules: dict | None = None) -> set[str]:
    """Ids of the cases with a verified journal row (:func:`check_case_file`); a failed row does
    not count with ``retry_failed``, a stopped one only if it was stopped under the same
    ``stop_rules`` (else it is run again)."""
    done = set()
    rules = json.dumps(stop_rules, sort_keys=True) if stop_rules else None
    for c in cases:
        p = _journal(out_dir, c.id)
        if not p.is_file():
            continue
        df1, why = check_case_file(p, c)
        if why is not None:
            continue
        row = df1.iloc[0]
        status = str(row.get("status"))
        if retry_failed and status == "failed":
            continue
        if status.startswith(STOPPED) and row.get("stop_rules") != rules:
            continue
        done.add(c.id)
    return done


def prebuild(cases: Iterable[Case], log: Callable[[str], None] = lambda s: None) -> list[str]:
    """Build the compiled code the cases need in this process, once per distinct plant/controller
    configuration, before any worker starts a case: the plant FMU (``districtfr.fmus.build``) and the
    controller's compiled functions (``districtfr.core.cache``) land in their caches, where the workers
    find them, so no two workers ever compile the same code. Returns the problems of configurations
    whose settings are rejected (e.g. by the controller's factory), each naming its case; any other
    failure is left to its cases (they fail with the reason)."""
    from districtfr.cosim.prepare import prepare

    keys: dict[str, Case] = {}
    for c in cases:
        res = resolve(c.scenario)
        key = json.dumps([res["plant"]["kind"], res["plant"]["fmu"], res["controller"]],
                         sort_keys=True, default=str)
        keys.setdefault(key, c)
    problems: dict[str, None] = {}
    for c in keys.values():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                prep = prepare(c.scenario)
            prep.plant.close()
        except ScenarioError as exc:   # e.g. controller settings its factory rejects
            where = ", ".join(f"{k} = {json.dumps(v, default=str)}" for k, v in c.overrides.items())
            for p in exc.problems:
                if not p.startswith("controller"):   # per case, not per configuration: the case's own row
                    continue
                problems[f"case {c.index}" + (f" ({where})" if where else "") + f": {p}"] = None
        except Exception as exc:   # noqa: BLE001 — reported by the case itself
            log(f"prebuild: case {c.index} cannot be prepared ({type(exc).__name__}); left to the case")
    return list(problems)


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class SweepProgress:
    """Progress lines: ``sweep NAME: 3/8 done, 2 running, 1 failed; 1m02s elapsed, ETA 0m40s``."""

    def __init__(self, stream=None, *, interval_s: float | None = None) -> None:
        self.stream = stream
        # a terminal gets a line every 10 s; a log file one a minute (and one per finished case)
        tty = bool(getattr(stream, "isatty", lambda: False)())
        self.interval_s = float(interval_s if interval_s is not None else (10.0 if tty else 60.0))
        self._last = -math.inf

    def start(self, name: str, total: int, skipped: int, workers: int) -> None:
        self.name, self.total, self.skipped, self.workers = name, total, skipped, workers
        self.t0 = time.perf_counter()
        if self.stream is not None:
            print(f"sweep {name}: {total} case(s), {skipped} already finished, "
                  f"{total - skipped} to run on {workers} worker(s)", file=self.stream, flush=True)

    def update(self, done: int, running: int, failed: int, walls: list[float], force=False) -> str:
        now = time.perf_counter()
        elapsed = now - self.t0
        left = self.total - self.skipped - done
        if done:
            eta = elapsed / done * left if left else 0.0
        else:
            eta = math.inf
        line = (f"sweep {self.name}: {self.skipped + done}/{self.total} done, {running} running, "
                f"{failed} failed; {_fmt_s(elapsed)} elapsed, ETA {_fmt_s(eta)}")
        if self.stream is not None and (force or now - self._last >= self.interval_s):
            print(line, file=self.stream, flush=True)
            self._last = now
        return line


#: how long a sweep waits with no live worker before it ends (exit 1, journal kept) [s]
NO_WORKER_TIMEOUT_S = 120.0


class NoWorkersError(DistrictfrError):
    """The cluster had no live worker for longer than the sweep's ``no_worker_timeout_s``: the
    sweep ends (exit 1) with every finished case journalled; rerunning continues it."""


def check_workers(workers, option: str = "--workers") -> None:
    """``workers`` must be None (the CPU count) or a whole number ≥ 1; :class:`InputError` else."""
    if workers is None:
        return
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"{option}: must be a whole number of at least 1, got {workers!r}")


def run_sweep(study: Study, out_dir, *, workers: int | None = None, scheduler: str | None = None,
              retry_failed: bool = False, progress: SweepProgress | None = None,
              cluster_kwargs: dict | None = None, client=None,
              on_row: Callable[[dict], Iterable[str]] | None = None,
              no_worker_timeout_s: float | None = NO_WORKER_TIMEOUT_S) -> SweepResult:
    """Run every unfinished case of ``study`` into ``out_dir`` on Dask; see the module docstring.

    ``workers`` local worker processes (default: the CPU count; ignored with ``scheduler``);
    ``scheduler`` the address of a running Dask scheduler (e.g. ``tcp://10.0.0.5:8786``), probed
    before anything is written (:func:`probe_scheduler`).
    ``client`` an open ``distributed.Client`` to use (and leave open) instead of either.
    ``on_row(row)`` is called with each row as it is written and returns the ids of cases no longer
    needed (e.g. the other days of a point a capacity study already knows to be infeasible): those
    not finished yet are cancelled and get no row (a rerun would run them).
    ``no_worker_timeout_s``: with no live worker for this long the sweep ends with
    :class:`NoWorkersError` (None: wait for ever).

    ``out_dir`` is held for the whole call (:class:`~districtfr.core.lock.FolderLock`): a second
    sweep on it is refused with :class:`~districtfr.core.lock.FolderBusyError` naming the holder.
    Bad input (workers, scheduler, folder, settings the controller rejects) raises an
    :class:`InputError` before anything is left in ``out_dir``.
    On KeyboardInterrupt the rows written so far stay; rerunning continues from them.
    """
    from distributed import wait

    from districtfr.core.lock import FolderLock

    out_dir = Path(out_dir)
    progress = progress or SweepProgress(None)
    check_workers(workers)
    if client is None and scheduler is not None:
        probe_scheduler(scheduler)
    created = not out_dir.exists()
    lock = FolderLock(out_dir, "sweep").acquire()
    try:
        return _run_locked(study, out_dir, workers=workers, scheduler=scheduler, retry_failed=retry_failed,
                           progress=progress, cluster_kwargs=cluster_kwargs, client=client, on_row=on_row,
                           no_worker_timeout_s=no_worker_timeout_s, created=created, wait=wait)
    finally:
        lock.release()


def _remove_if_only_lock(out_dir: Path) -> None:
    """Undo the folder a refused sweep created: only its lock file is in it."""
    from districtfr.core.lock import LOCK_NAME
    try:
        if {p.name for p in out_dir.iterdir()} <= {LOCK_NAME}:
            (out_dir / LOCK_NAME).unlink(missing_ok=True)
            out_dir.rmdir()
    except OSError:
        pass


def _run_locked(study, out_dir, *, workers, scheduler, retry_failed, progress, cluster_kwargs, client,
                on_row, no_worker_timeout_s, created, wait) -> SweepResult:
    done_ids = finished_ids(out_dir, study.cases, retry_failed, study.stop_rules)
    todo = [c for c in study.cases if c.id not in done_ids]
    t_start = time.perf_counter()
    result = SweepResult(out_dir=out_dir, results=pd.DataFrame(), skipped=sorted(done_ids))
    # journal files that do not count for their case: named, and their cases run again
    rejected0 = {c.id: why for c in todo if (why := _rejection(out_dir, c)) is not None}
    result.rejected = {f"{cid}.parquet": why for cid, why in rejected0.items()}
    closer = lambda: None   # noqa: E731 — the caller's client stays open
    try:
        if todo:
            bad = prebuild(todo, log=lambda s: progress.stream and print(s, file=progress.stream))
            if bad:   # before anything is written: a rejected study leaves no output directory
                raise StudyError(str(study.source or study.name), bad)
            if client is None:
                client, closer = open_client(workers=workers, scheduler=scheduler, cluster_kwargs=cluster_kwargs)
    except BaseException:
        if created:
            _remove_if_only_lock(out_dir)
        raise
    try:
        (out_dir / CASES_DIR).mkdir(parents=True, exist_ok=True)
        for c in todo:   # a cancel mark left by an earlier call would end the case at once
            (out_dir / CANCEL_DIR / c.id).unlink(missing_ok=True)
        if study.source is not None and study.source.is_file():
            _copy_atomic(study.source, out_dir / "study.toml")
        if todo:
            _dispatch(study, out_dir, todo, done_ids, client, progress, on_row, no_worker_timeout_s,
                      result, wait)
    finally:
        closer()
        df = read_results(out_dir, study.cases)
        result.rejected.update(df.attrs.get(REJECTED_KEY, {}))
        if len(df):
            part = out_dir / f".{RESULTS_NAME}.{os.getpid()}.part"
            try:   # only verified rows, renamed into place: never half a table
                df.to_parquet(part, index=False)
                os.replace(part, out_dir / RESULTS_NAME)
            except OSError:
                part.unlink(missing_ok=True)
            result.failed = df.loc[df["status"] == "failed", "case_id"].tolist()
        result.results = df
        result.wall_s = time.perf_counter() - t_start
    return result


def _copy_atomic(src: Path, dst: Path) -> None:
    part = dst.with_name(f".{dst.name}.{os.getpid()}.part")
    try:
        shutil.copyfile(src, part)
        os.replace(part, dst)
    finally:
        part.unlink(missing_ok=True)


def _live_workers(client) -> int | None:
    """Workers the scheduler knows now (None: the scheduler does not answer)."""
    try:
        return len(client.nthreads())
    except Exception:   # noqa: BLE001 — a scheduler that is gone has no workers
        return None


def _dispatch(study, out_dir, todo, done_ids, client, progress, on_row, no_worker_timeout_s, result,
              wait) -> None:
    n_workers = _live_workers(client) or 0
    result.workers = n_workers
    progress.start(study.name, len(study.cases), len(done_ids), n_workers)
    by_key = {}
    futures = []
    t_dispatch = time.perf_counter()
    for c in todo:
        payload = {"raw": c.raw, "source": str(c.scenario.source or study.base), "id": c.id,
                   "digest": c.digest,
                   "index": c.index, "overrides": c.overrides,
                   "run_dir": str(out_dir / RUNS_DIR / c.id) if study.trajectories else None,
                   "stop_rules": study.stop_rules,
                   "cancel_path": str(out_dir / CANCEL_DIR / c.id) if on_row is not None else None}
        fut = client.submit(run_case, payload, key=f"case-{c.id}", pure=False)
        by_key[fut.key] = c
        futures.append(fut)
    pending = set(futures)
    fut_of = {by_key[f.key].id: f for f in futures}
    walls: list[float] = []
    n_done = n_failed = 0
    no_worker_since = None if n_workers else time.monotonic()
    while pending:
        try:
            finished, pending = wait(pending, timeout=min(progress.interval_s, 10.0, no_worker_timeout_s or 10.0),
                                     return_when="FIRST_COMPLETED")
        except TimeoutError:
            finished = set()
        for fut in finished:
            c = by_key[fut.key]
            try:
                row = fut.result()
            except Exception as exc:   # the worker died (e.g. a crash in compiled code)
                row = {"case_id": c.id, "case_index": c.index, "status": "failed",
                       "overrides": json.dumps(c.overrides, sort_keys=True, default=str),
                       "error": f"{type(exc).__name__}: {exc}", "worker": None, "wall_s": math.nan,
                       "finished_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
            if row.get("status") == CANCELLED:   # not a result: a rerun runs the case
                fut.release()
                result.cancelled.append(c.id)
                continue
            _write_row(out_dir, row, c)
            fut.release()
            n_done += 1
            walls.append(float(row.get("wall_s") or 0.0))
            result.ran.append(c.id)
            if row["status"] == "failed":
                n_failed += 1
            for cid in (on_row(row) if on_row is not None else ()):
                f = fut_of.get(cid)
                if f is not None and f in pending:
                    # a queued task is dropped; a running one sees its cancel file and ends
                    (out_dir / CANCEL_DIR).mkdir(exist_ok=True)
                    (out_dir / CANCEL_DIR / cid).touch()
                    f.cancel()
                    pending.discard(f)
                    result.cancelled.append(cid)
        if not pending:
            break
        live = _live_workers(client)
        if live:
            no_worker_since = None
        elif no_worker_since is None:
            no_worker_since = time.monotonic()
        elif no_worker_timeout_s is not None and time.monotonic() - no_worker_since > no_worker_timeout_s:
            for f in pending:
                f.cancel()
            raise NoWorkersError(
                f"sweep {study.name}: no live worker for {no_worker_timeout_s:g} s "
                f"({'the scheduler does not answer' if live is None else 'the cluster has none'}); "
                f"{len(pending)} case(s) unfinished, the {n_done} finished in this call are in "
                f"{out_dir / CASES_DIR}/: rerun the same command when workers are back")
        running = _n_running(client, {f.key for f in pending})
        progress.update(n_done + len(result.cancelled), running, n_failed, walls, force=bool(finished))
    result.dispatch_s = time.perf_counter() - t_dispatch


#: how long the scheduler probe waits for a connection and for the scheduler's greeting [s]
PROBE_TIMEOUT_S = 10.0


def probe_scheduler(address: str, timeout_s: float | None = None) -> None:
    """Check that ``address`` is a Dask scheduler that answers, within ``timeout_s``:
    :class:`InputError` naming what is wrong otherwise (not an address, no such host, nothing
    listening, something that is not a Dask scheduler, e.g. its dashboard's HTTP port). A Dask
    server greets a new connection first, so a silent peer is not one (Dask's own client would
    wait for ever there)."""
    from distributed.comm.addressing import parse_address, parse_host_port

    timeout_s = PROBE_TIMEOUT_S if timeout_s is None else float(timeout_s)
    where = f"--scheduler {address!r}"
    try:
        proto, loc = parse_address(address)
    except (ValueError, TypeError) as exc:
        raise InputError(f"{where}: not a scheduler address ({exc}); e.g. tcp://10.0.0.5:8786") from None
    if proto not in ("tcp", "tls"):
        if proto == "inproc":
            return
        raise InputError(f"{where}: protocol {proto!r} is not supported here; use tcp:// or tls://")
    try:
        host, port = parse_host_port(loc)
    except (ValueError, TypeError) as exc:
        raise InputError(f"{where}: not a host:port ({exc}); e.g. tcp://10.0.0.5:8786") from None
    if port is None:
        raise InputError(f"{where}: no port; e.g. tcp://{host}:8786")
    try:
        sock = socket.create_connection((host, int(port)), timeout=timeout_s)
    except socket.gaierror as exc:
        raise InputError(f"{where}: unknown host {host!r} ({exc.strerror})") from None
    except (socket.timeout, TimeoutError):
        raise InputError(f"{where}: no answer within {timeout_s:g} s (host down or port filtered?)") from None
    except OSError as exc:
        raise InputError(f"{where}: cannot connect ({exc.strerror or exc}); is a scheduler running there?") from None
    with sock:
        if proto != "tcp":
            return   # a TLS server speaks after the TLS handshake, which the client does
        sock.settimeout(timeout_s)
        try:
            greeting = sock.recv(16)
        except (socket.timeout, TimeoutError):
            raise InputError(f"{where}: something listens there but it is not a Dask scheduler (it did "
                             f"not greet within {timeout_s:g} s; a dashboard's HTTP port?)") from None
        except OSError as exc:
            raise InputError(f"{where}: connection dropped ({exc.strerror or exc})") from None
        if not greeting:
            raise InputError(f"{where}: the server there closed the connection: not a Dask scheduler?")


def open_client(*, workers: int | None = None, scheduler: str | None = None, cluster_kwargs=None):
    """(client, close): a client of the running scheduler at ``scheduler`` (probed first:
    :func:`probe_scheduler`), or of a new local cluster of ``workers`` processes (default: the
    CPU count) with one thread each."""
    from distributed import Client, LocalCluster

    check_workers(workers)
    if scheduler is not None:
        probe_scheduler(scheduler)
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler!r}: {type(exc).__name__}: {exc}") from None
        return client, client.close
    n = int(workers or os.cpu_count() or 1)
    # processes, one thread each: the controllers hold the GIL and keep solver state
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                           **(cluster_kwargs or {}))
    client = Client(cluster)

    def close():
        client.close()
        cluster.close()

    return client, close


def _n_running(client, keys: set) -> int:
    """Cases executing now: a worker's ``processing`` set also holds tasks queued on it, so at most
    one per worker thread counts."""
    try:
        proc = client.processing()
        threads = client.nthreads()
    except Exception:   # progress only
        return 0
    return sum(min(sum(1 for k in ks if k in keys), int(threads.get(w, 1))) for w, ks in proc.items())


def summary_table(df: pd.DataFrame, axes: Iterable[str], metrics=("pjm_composite", "pjm_accuracy",
                  "pjm_delay", "pjm_precision", "y1_err_rms_mw", "site_pressure_max_excursion_kpa",
                  "y2_min_mjps", "nominal_restarts", "wall_s")) -> str:
    """A text table of the results: the axes, then the chosen metrics, status last."""
    cols = [a for a in axes if a in df.columns] + [m for m in metrics if m in df.columns] + ["status"]
    if df.empty:
        return "no results"
    view = df[cols].copy()
    for m in view.columns:
        if pd.api.types.is_float_dtype(view[m]):
            view[m] = view[m].map(lambda v: "-" if pd.isna(v) else f"{v:.4g}")
    return view.to_string(index=False)
