"""Side-by-side benchmark: the proposed LTV-MPC on each QP path against the standard NMPC (issue 6).

``cosim bench compare [--scenario FILE] [--nmpc-scenario FILE] [--duration-s S] [--paths LIST]
[--set KEY=VALUE …] [--plant fmu|python] [--no-nmpc] [--json PATH]``

In one process, on one scenario (default ``scenarios/fig5.toml``, the paper's Fig. 4/5 case without
the pressure constraint), each controller runs the closed loop through the master with the scenario's
plant (the FMU): the proposed controller once per QP path (``direct``, ``cvxpy``), and the NMPC from
``scenarios/fig4_nmpc.toml`` (the same case; its plant, signal, run and constraints are checked to
match). The proposed controller also runs on the direct path with the stage-average applied input
(``controller.applied_input = "stage_average"``, "avg u"; ``--no-stage-average`` leaves it out).
Printed and written as JSON:

* **per-step latency** from the decisions' own solve times (``Decision.solve_time_s``: the whole
  ``decide``, i.e. for the proposed controller reference + linearization + QP + verification + inner
  law): median, p95, p99, max [ms], and the ratio NMPC / proposed of the medians (and means);
* **where the proposed controller's time goes**: linearization / QP update / solve / overhead
  (median and mean of each, from the decision info);
* **closed-loop quality** over t ≥ 0: y1 RMS error [MW], PJM composite score, y2 RMS deviation
  [MJ/s], and the pressure band violation (largest excursion [kPa], time outside [s]) against the
  scenario's band, or the promised 730–830 kPa where the controller enforces none
  (:func:`cosim.runs.score`);
* the **targets** beside the numbers: proposed (direct) median ≤ 1 ms, proposed (cvxpy) median ≤ 3 ms,
  NMPC / proposed (direct) ≥ 10× at equal or better tracking (here: y1 RMS error at most 1 % above
  the NMPC's and a PJM composite at most 0.01 below it).

Times are wall-clock on a possibly shared machine: ratios taken within one invocation are the
meaningful numbers.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cosim.bench.controller import run_once
from cosim.runs import score
from cosim.scenario import REPO, load_scenario

DEFAULT_SCENARIO = REPO / "scenarios" / "fig5.toml"
DEFAULT_NMPC_SCENARIO = REPO / "scenarios" / "fig4_nmpc.toml"
BREAKDOWN = ("t_lin_s", "t_qp_update_s", "t_solve_s", "t_overhead_s")
BREAKDOWN_NAMES = {"t_lin_s": "linearization", "t_qp_update_s": "QP update", "t_solve_s": "solve",
                   "t_overhead_s": "overhead"}
TARGETS = {"direct_median_ms": 1.0, "cvxpy_median_ms": 3.0, "nmpc_ratio": 10.0,
           "tracking_rms_rel_slack": 0.01, "tracking_pjm_slack": 0.01}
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


def verdicts(entries: dict[str, dict]) -> dict:
    """Ratios and target verdicts from the entries ``direct``, ``cvxpy``, ``nmpc`` (any may be absent)."""
    T = TARGETS
    out: dict = {"ratios": {}, "targets": {}}
    c, n = entries.get("cvxpy"), entries.get("nmpc")
    if c:
        out["targets"]["cvxpy_median_le_3ms"] = c["latency_ms"]["median"] <= T["cvxpy_median_ms"]
    # the fast path with either applied input (suffix "" for the paper's sampled law)
    for key, sfx in (("direct", ""), ("direct_avg", "_avg")):
        d = entries.get(key)
        if d:
            out["targets"][f"direct_median_le_1ms{sfx}"] = d["latency_ms"]["median"] <= T["direct_median_ms"]
    if n:
        for key in ("direct", "cvxpy", "direct_avg"):
            e = entries.get(key)
            if e:
                out["ratios"][f"nmpc/{key}"] = {
                    s: n["latency_ms"][s] / e["latency_ms"][s] for s in ("median", "mean", "p99", "max")}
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
    head = (f"{'controller':<20}{'median':>8}{'p95':>8}{'p99':>8}{'max':>8}{'mean':>8}"
            f"{'NMPC/x':>8} |" + "".join(f"{name:>9}" for _, name in QUALITY))
    print(head)
    print(f"{'':<20}{'per step [ms]':>40}{'median':>8} |{'[MW]':>9}{'[-]':>9}{'[MJ/s]':>9}"
          f"{'[kPa]':>9}{'[s]':>9}")
    print("-" * len(head))
    ratios = result["verdicts"]["ratios"]
    for key, e in entries.items():
        L = e["latency_ms"]
        r = ratios.get(f"nmpc/{key}", {}).get("median")
        q = e["quality"]
        print(f"{e['label']:<20}" + "".join(_fmt(L[s], 8, 3) for s in ("median", "p95", "p99", "max", "mean"))
              + (f"{r:7.1f}x" if r is not None else f"{'':>8}") + " |"
              + "".join(_fmt(q.get(k), 9, {"pressure_outside_band_time_s": 0,
                                            "y2_dev_rms_mjps": 5}.get(k, 4)) for k, _ in QUALITY)
              + (f"   [{e['fallbacks']} fallback steps]" if e["fallbacks"] else ""))
    print()
    for key, e in entries.items():
        if "breakdown_ms" not in e:
            continue
        b = e["breakdown_ms"]
        parts = "   ".join(f"{BREAKDOWN_NAMES[k]} {b[k]['median']:.3f} / {b[k]['mean']:.3f}" for k in BREAKDOWN)
        print(f"  {e['label']:<18} time per step, median / mean [ms]: {parts}")
    T, V = TARGETS, result["verdicts"]["targets"]
    print("\nTargets (issue 6):")

    def line(text, key):
        verdict = "n/a (no metrics on this run)" if key not in V else "met" if V[key] else "MISSED"
        print(f"  {text:<72} {verdict}")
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
    ap.add_argument("--duration-s", type=float, default=None, help="override run.duration_s")
    ap.add_argument("--paths", default="direct,cvxpy", help="QP paths of the proposed controller")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override in the proposed controller's scenario, e.g. "
                         "controller.osqp.polishing=false (repeatable)")
    ap.add_argument("--plant", choices=("fmu", "python"), default=None, help="override plant.kind")
    ap.add_argument("--no-nmpc", action="store_true", help="leave the NMPC out")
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
