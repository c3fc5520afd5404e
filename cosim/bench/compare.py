"""Side-by-side benchmark: the proposed LTV-MPC on each QP path against the standard NMPC and do-mpc.

``cosim bench compare [--scenario FILE] [--nmpc-scenario FILE] [--dompc-scenario FILE]
[--duration-s S] [--paths LIST] [--dompc-presets LIST] [--set KEY=VALUE …] [--plant fmu|python]
[--no-nmpc] [--no-dompc] [--json PATH]``

In one process, on one scenario (default ``scenarios/fig5.toml``, the paper's Fig. 4/5 case without
the pressure constraint), each controller runs the closed loop through the master with the scenario's
plant (the FMU): the proposed controller once per QP path (every back-end of
:data:`districtfr.controllers.ltv_mpc.problem.QP_PATHS` by default: OSQP driven directly, CVXPY's
``problem.solve``, and any other), the NMPC from ``scenarios/fig4_nmpc.toml``, and the same problem
written as a do-mpc MPC (``scenarios/fig4_dompc.toml``, :mod:`districtfr.controllers.peers.dompc`) once per
preset (``defaults``: do-mpc's collocation and IPOPT defaults; ``tuned``: its documented settings
for this plant) when do-mpc is installed (``pip install -e '.[peers]'``; said plainly when it is
not). The peers' plant, signal, run and constraints are checked to match. The proposed controller
also runs on the direct path with the stage-average applied input
(``controller.applied_input = "stage_average"``, "avg u"; ``--no-stage-average`` leaves it out).
Printed and written as JSON:

* **per-step latency** from the decisions' own solve times (``Decision.solve_time_s``: the whole
  ``decide``, i.e. for the proposed controller reference + linearization + QP + verification + inner
  law): median, p95, p99, max [ms], and the ratios NMPC / proposed and do-mpc / proposed of the
  medians (and means, p99s, maxima) for every proposed row;
* **where the proposed controller's time goes**: linearization / QP update / solve / overhead
  (median and mean of each, from the decision info);
* **closed-loop quality** over t ≥ 0: y1 RMS error [MW], PJM composite score, y2 RMS deviation
  [MJ/s], and the pressure band violation (largest excursion [kPa], time outside [s]) against the
  scenario's band, or the promised 730–830 kPa where the controller enforces none
  (:func:`districtfr.cosim.runs.score`);
* the **targets** beside the numbers: the fastest proposed path median ≤ 0.3 ms, p99 ≤ 1 ms,
  max ≤ 5 ms; proposed (direct) median ≤ 1 ms, proposed (cvxpy) median ≤ 3 ms, NMPC / proposed
  (direct) ≥ 10× at equal or better tracking (here: y1 RMS error at most 1 % above the NMPC's and a
  PJM composite at most 0.01 below it).

Times are wall-clock on a possibly shared machine: ratios taken within one invocation are the
meaningful numbers.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from districtfr.controllers.ltv_mpc.problem import QP_PATHS
from districtfr.controllers.peers.dompc import PRESETS as DOMPC_PRESETS
from districtfr.controllers.peers.dompc import dompc_available
from districtfr.cosim.bench.controller import run_once
from districtfr.cosim.runs import score
from districtfr.cosim.scenario import load_scenario, scenarios_dir

DEFAULT_SCENARIO = scenarios_dir() / "fig5.toml"
DEFAULT_NMPC_SCENARIO = scenarios_dir() / "fig4_nmpc.toml"
DEFAULT_DOMPC_SCENARIO = scenarios_dir() / "fig4_dompc.toml"
#: the peers whose ratios to every proposed row are printed: entry key -> column title
PEERS = {"nmpc": "NMPC", "dompc_defaults": "do-mpc dflt", "dompc_tuned": "do-mpc tuned"}
#: the controller's own parts of its decision (they add up to ``solve_time_s``)
BREAKDOWN = ("t_lin_s", "t_qp_update_s", "t_solve_s", "t_overhead_s")
BREAKDOWN_NAMES = {"t_lin_s": "linearization", "t_qp_update_s": "QP update",
                   "t_solve_s": "solve",
                   "t_overhead_s": "overhead"}
TARGETS = {"direct_median_ms": 1.0, "cvxpy_median_ms": 3.0, "nmpc_ratio": 10.0,
           "tracking_rms_rel_slack": 0.01, "tracking_pjm_slack": 0.01,
           "fastest_median_ms": 0.3, "fastest_p99_ms": 1.0, "fastest_max_ms": 5.0}
#: (metric key, column title): y1 RMS error [MW], PJM composite [-], y2 RMS deviation [MJ/s],
#: largest pressure excursion beyond the band [kPa], time outside the band [s]
QUALITY = (("y1_err_rms_mw", "y1 RMS"), ("pjm_composite", "PJM"), ("y2_dev_rms_mjps", "y2 RMS"),
           ("pressure_max_excursion_kpa", "p exc"), ("pressure_outside_band_time_s", "p out"))


def latency_ms(seconds) -> dict[str, float]:
    """median, p95, p99, max and mean of per-step times given in seconds, in ms."""
    a = np.asarray(seconds, dtype=float) * 1e3
    a = a[np.isfinite(a)]
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean()),
            "n": int(a.size)}


def _comparable(sc) -> dict:
    """What must agree between the proposed controller's and the NMPC's scenario."""
    return {"plant": (sc.plant.kind, str(sc.plant.fmu), sc.plant.initial_state, dict(sc.plant.params)),
            "signal": (str(sc.signal.file), sc.signal.nominal_mw, sc.signal.amplitude_mw,
                       sc.signal.start_offset_s),
            "run": (sc.run.ts_s, sc.run.t_start_s, sc.run.duration_s),
            "constraints": (sc.constraints.pressure_band_kpa, tuple(sc.constraints.u_min),
                            tuple(sc.constraints.u_max))}


def run_entry(label: str, path: Path, overrides: tuple[str, ...], plant_kind: str | None) -> dict:
    """One closed-loop run in memory: latency, breakdown (if the controller reports one), quality."""
    sc = load_scenario(path, overrides)
    traj, res, t_prepare, t_run, plant = run_once(path, plant_kind, overrides)
    status = traj["status"].astype(str)
    out = {"label": label, "scenario": str(path), "overrides": list(overrides),
           "controller": sc.controller.type, "plant": plant,
           "steps": int(len(traj)), "complete": bool(res.complete),
           "latency_ms": latency_ms(traj["solve_time_s"].to_numpy(dtype=float)),
           "decide_wall_ms": latency_ms(res.timing.decide_s),
           "fallbacks": int(status.str.startswith("FALLBACK").sum()),
           "status_counts": {k: int(v) for k, v in status.value_counts().items()},
           "prepare_s": t_prepare, "loop_s": t_run,
           "quality": {k: v for k, v in score(traj, sc).items() if isinstance(v, (int, float))}}
    if all("info_" + k in traj.columns for k in BREAKDOWN):
        out["breakdown_ms"] = {k: latency_ms(traj["info_" + k].to_numpy(dtype=float)) for k in BREAKDOWN}
    return out


def proposed_keys(entries: dict[str, dict]) -> list[str]:
    """Entry keys of the proposed controller's rows (its QP paths and the stage-average input)."""
    return [k for k in entries if k not in PEERS]


def verdicts(entries: dict[str, dict]) -> dict:
    """Ratios and target verdicts from the entries: the proposed controller's (``direct``,
    ``cvxpy``, other paths, ``direct_avg``) and the peers' (``nmpc``, ``dompc_*``); any may be absent."""
    T = TARGETS
    out: dict = {"ratios": {}, "targets": {}, "fastest": None}
    c, n = entries.get("cvxpy"), entries.get("nmpc")
    mine = proposed_keys(entries)
    for peer in (k for k in entries if k in PEERS):
        for key in mine:
            out["ratios"][f"{peer}/{key}"] = {
                s: entries[peer]["latency_ms"][s] / entries[key]["latency_ms"][s]
                for s in ("median", "mean", "p99", "max")}
    # the fastest path with the paper's applied input (the QP paths, not the stage-average row)
    paths = [k for k in mine if k != "direct_avg"]
    if paths:
        f = min(paths, key=lambda k: entries[k]["latency_ms"]["median"])
        L = entries[f]["latency_ms"]
        out["fastest"] = f
        out["targets"]["fastest_median_le_0.3ms"] = L["median"] <= T["fastest_median_ms"]
        out["targets"]["fastest_p99_le_1ms"] = L["p99"] <= T["fastest_p99_ms"]
        out["targets"]["fastest_max_le_5ms"] = L["max"] <= T["fastest_max_ms"]
    if c:
        out["targets"]["cvxpy_median_le_3ms"] = c["latency_ms"]["median"] <= T["cvxpy_median_ms"]
    # the fast path with either applied input (suffix "" for the paper's sampled law)
    for key, sfx in (("direct", ""), ("direct_avg", "_avg")):
        d = entries.get(key)
        if d:
            out["targets"][f"direct_median_le_1ms{sfx}"] = d["latency_ms"]["median"] <= T["direct_median_ms"]
    if n:
        for key, sfx in (("direct", ""), ("direct_avg", "_avg")):
            d = entries.get(key)
            if not d:
                continue
            ratio_ok = out["ratios"][f"nmpc/{key}"]["median"] >= T["nmpc_ratio"]
            out["targets"][f"nmpc_ratio_ge_10{sfx}"] = ratio_ok
            qd, qn = d["quality"], n["quality"]
            if "y1_err_rms_mw" in qd and "y1_err_rms_mw" in qn:   # (no metrics before t = 0)
                ok = qd["y1_err_rms_mw"] <= (1 + T["tracking_rms_rel_slack"]) * qn["y1_err_rms_mw"]
                if "pjm_composite" in qd and "pjm_composite" in qn:  # (needs a 5-min window)
                    ok = ok and qd["pjm_composite"] >= qn["pjm_composite"] - T["tracking_pjm_slack"]
                out["targets"][f"tracking_equal_or_better{sfx}"] = bool(ok)
                out["targets"][f"nmpc_ratio_ge_10_at_equal_tracking{sfx}"] = bool(ok and ratio_ok)
    return out


def _fmt(v, width: int, digits: int) -> str:
    ok = isinstance(v, (int, float)) and np.isfinite(v)
    return format(v, f"{width}.{digits}f") if ok else "-".rjust(width)


def print_report(result: dict) -> None:
    entries = result["entries"]
    print(f"Controller comparison on {Path(result['scenario']).name}"
          f"{'' if result['duration_s'] is None else ', ' + format(result['duration_s'], 'g') + ' s'}"
          f" (plant: {next(iter(entries.values()))['plant']}; one process, same machine)")
    peers = [p for p in PEERS if p in entries]
    head = (f"{'controller':<20}{'median':>8}{'p95':>8}{'p99':>8}{'max':>8}{'mean':>8}"
            + "".join(f"{PEERS[p][:12] + '/x':>15}" for p in peers) + " |"
            + "".join(f"{name:>9}" for _, name in QUALITY))
    print(head)
    print(f"{'':<20}{'per step [ms]':>40}" + "".join(f"{'median':>15}" for _ in peers)
          + f" |{'[MW]':>9}{'[-]':>9}{'[MJ/s]':>9}{'[kPa]':>9}{'[s]':>9}")
    print("-" * len(head))
    ratios = result["verdicts"]["ratios"]
    for key, e in entries.items():
        L = e["latency_ms"]
        q = e["quality"]
        cells = ""
        for p in peers:
            r = ratios.get(f"{p}/{key}", {}).get("median")
            cells += f"{r:14.1f}x" if r is not None else f"{'':>15}"
        print(f"{e['label']:<20}" + "".join(_fmt(L[s], 8, 3) for s in ("median", "p95", "p99", "max", "mean"))
              + cells + " |"
              + "".join(_fmt(q.get(k), 9, {"pressure_outside_band_time_s": 0,
                                            "y2_dev_rms_mjps": 5}.get(k, 4)) for k, _ in QUALITY)
              + (f"   [{e['fallbacks']} fallback steps]" if e["fallbacks"] else ""))
    print()
    for e in entries.values():
        if "breakdown_ms" not in e:
            continue
        b = e["breakdown_ms"]
        parts = "   ".join(f"{BREAKDOWN_NAMES[k]} {b[k]['median']:.3f} / {b[k]['mean']:.3f}" for k in BREAKDOWN)
        print(f"  {e['label']:<18} time per step, median / mean [ms]: {parts}")
    mine = proposed_keys(entries)
    if mine:
        print("\n  proposed controller per step [ms], every path side by side:")
        print(f"    {'':<16}" + "".join(f"{entries[k]['label'].removeprefix('proposed '):>18}" for k in mine))
        for s in ("median", "p99", "max"):
            print(f"    {s:<16}" + "".join(f"{entries[k]['latency_ms'][s]:18.3f}" for k in mine))
        for p in peers:
            print(f"    {PEERS[p] + '/x':<16}" + "".join(
                f"{ratios[f'{p}/{k}']['median']:17.1f}x" for k in mine) + "   (ratio of medians)")
    T, V = TARGETS, result["verdicts"]["targets"]
    print("\nTargets:")

    def line(text, key):
        verdict = "n/a (no metrics on this run)" if key not in V else "met" if V[key] else "MISSED"
        print(f"  {text:<72} {verdict}")
    f = result["verdicts"].get("fastest")
    if f:
        L = entries[f]["latency_ms"]
        line(f"proposed, fastest path ({f}): median {L['median']:.3f} ms <= {T['fastest_median_ms']:g} ms",
             "fastest_median_le_0.3ms")
        line(f"proposed, fastest path ({f}): p99 {L['p99']:.3f} ms <= {T['fastest_p99_ms']:g} ms",
             "fastest_p99_le_1ms")
        line(f"proposed, fastest path ({f}): max {L['max']:.3f} ms <= {T['fastest_max_ms']:g} ms",
             "fastest_max_le_5ms")
    if "direct" in entries:
        line(f"proposed, direct path: median {entries['direct']['latency_ms']['median']:.3f} ms "
             f"<= {T['direct_median_ms']:g} ms", "direct_median_le_1ms")
    if "cvxpy" in entries:
        line(f"proposed, cvxpy path: median {entries['cvxpy']['latency_ms']['median']:.3f} ms "
             f"<= {T['cvxpy_median_ms']:g} ms", "cvxpy_median_le_3ms")
    if "nmpc/direct" in ratios:
        line(f"NMPC / proposed (direct) median {ratios['nmpc/direct']['median']:.1f}x >= "
             f"{T['nmpc_ratio']:g}x", "nmpc_ratio_ge_10")
        line("tracking of the proposed (direct) equal or better than the NMPC's", "tracking_equal_or_better")
        line("both: >= 10x at equal or better tracking", "nmpc_ratio_ge_10_at_equal_tracking")
    if "direct_avg" in entries:
        line(f"proposed, direct path, stage-average input: median "
             f"{entries['direct_avg']['latency_ms']['median']:.3f} ms <= {T['direct_median_ms']:g} ms",
             "direct_median_le_1ms_avg")
    if "nmpc/direct_avg" in ratios:
        line(f"NMPC / proposed (direct, stage-average input) median "
             f"{ratios['nmpc/direct_avg']['median']:.1f}x >= {T['nmpc_ratio']:g}x", "nmpc_ratio_ge_10_avg")
        line("tracking of the proposed (stage-average input) equal or better than the NMPC's",
             "tracking_equal_or_better_avg")
        line("both: >= 10x at equal or better tracking (stage-average input)",
             "nmpc_ratio_ge_10_at_equal_tracking_avg")
    print("  (equal or better tracking: y1 RMS error at most 1 % above the NMPC's and PJM composite "
          "at most 0.01 below it;\n   quality columns over t >= 0: y1 RMS error, PJM composite, y2 RMS "
          "deviation, pressure excursion beyond the band and time outside it)")
    for note in result.get("notes", []):
        print(f"  note: {note}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench compare", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO),
                    help="scenario of the proposed controller (default: scenarios/fig5.toml)")
    ap.add_argument("--nmpc-scenario", default=None,
                    help="scenario of the NMPC (default: scenarios/fig4_nmpc.toml)")
    ap.add_argument("--duration-s", type=float, default=None,
                    help="override run.duration_s (where the run ends, counted from t = 0)")
    ap.add_argument("--dompc-scenario", default=None,
                    help="scenario of the do-mpc peer (default: scenarios/fig4_dompc.toml)")
    ap.add_argument("--paths", default=",".join(QP_PATHS),
                    help=f"QP paths of the proposed controller (default: all, {','.join(QP_PATHS)})")
    ap.add_argument("--dompc-presets", default=",".join(DOMPC_PRESETS),
                    help="do-mpc presets to run (default: defaults,tuned)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override in the proposed controller's scenario, e.g. "
                         "controller.osqp.polishing=false (repeatable)")
    ap.add_argument("--plant", choices=("fmu", "python"), default=None, help="override plant.kind")
    ap.add_argument("--no-nmpc", action="store_true", help="leave the NMPC out")
    ap.add_argument("--no-dompc", action="store_true", help="leave the do-mpc peer out")
    ap.add_argument("--no-stage-average", action="store_true",
                    help="leave out the proposed controller with the stage-average applied input")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the result as JSON here")
    args = ap.parse_args(argv)

    base = () if args.duration_s is None else (f"run.duration_s={args.duration_s!r}",)
    scen = Path(args.scenario)
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    notes: list[str] = []
    entries: dict[str, dict] = {}
    for p in paths:
        entries[p] = run_entry(f"proposed ({p})", scen,
                               base + tuple(args.set) + (f"controller.qp_path={p}",), args.plant)
    if not args.no_stage_average and "direct" in paths:
        entries["direct_avg"] = run_entry("proposed (avg u)", scen, base + tuple(args.set) + (
            "controller.qp_path=direct", 'controller.applied_input="stage_average"'), args.plant)
    if not args.no_nmpc:
        npath = Path(args.nmpc_scenario) if args.nmpc_scenario else DEFAULT_NMPC_SCENARIO
        if not npath.is_file():
            notes.append(f"no NMPC scenario {npath}: NMPC left out")
        else:
            mine, theirs = _comparable(load_scenario(scen, base)), _comparable(load_scenario(npath, base))
            differ = [k for k in mine if mine[k] != theirs[k]]
            if differ:
                notes.append(f"the NMPC scenario {npath.name} differs from {scen.name} in "
                             f"{', '.join(differ)}: the comparison is not like for like")
            entries["nmpc"] = run_entry("NMPC (IPOPT)", npath, base, args.plant)
    if not args.no_dompc:
        dpath = Path(args.dompc_scenario) if args.dompc_scenario else DEFAULT_DOMPC_SCENARIO
        presets = [p.strip() for p in args.dompc_presets.split(",") if p.strip()]
        bad = [p for p in presets if p not in DOMPC_PRESETS]
        if bad:
            ap.error(f"unknown do-mpc preset(s) {', '.join(bad)}; known: {', '.join(DOMPC_PRESETS)}")
        if not dompc_available():
            notes.append("do-mpc is not installed: its rows are left out (pip install -e '.[peers]')")
        elif not dpath.is_file():
            notes.append(f"no do-mpc scenario {dpath}: do-mpc left out")
        else:
            mine, theirs = _comparable(load_scenario(scen, base)), _comparable(load_scenario(dpath, base))
            differ = [k for k in mine if mine[k] != theirs[k]]
            if differ:
                notes.append(f"the do-mpc scenario {dpath.name} differs from {scen.name} in "
                             f"{', '.join(differ)}: the comparison is not like for like")
            for p in presets:
                entries[f"dompc_{p}"] = run_entry(f"do-mpc ({p})", dpath,
                                                  base + (f'controller.preset="{p}"',), args.plant)
    result = {"scenario": str(scen), "duration_s": args.duration_s, "entries": entries,
              "verdicts": verdicts(entries), "targets": TARGETS, "notes": notes}
    print_report(result)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2, default=str))
        print(f"\nwritten: {args.json}")
    return result


if __name__ == "__main__":
    main()
