"""Benchmark: one real 24-h day closed loop, end to end (``scenarios/day.toml``).

``cosim bench day [--scenario FILE] [--set KEY=VALUE …] [--duration-s S] [--plant fmu|python]
[--out DIR] [--json PATH]``

The proposed controller (Fig. 6 settings) on PJM's RegD signal of 2020-07-17 (43,200 steps of 2 s)
through the plant FMU, recorded to a run directory (CSV row per step, Parquet copy, metadata) and
scored (metrics.json), exactly as ``cosim run`` records and scores a run (figures are not drawn).
Printed: the whole wall time and where it goes,

* **prepare**: loading the scenario and the signal, the FMU, building the controller (compiled
  code from the cache) and its warm-up;
* per step, summed over the loop: **plant** (``plant.step`` + reading its state and outputs),
  **controller** (``decide``), **recording** (the recorder's ``record`` calls: the CSV row and
  its flush), **master** (the rest of the loop: measurement and preview objects, saturation,
  the row's assembly, the progress hook);
* **finish**: closing the recording (Parquet copy, final metadata);
* **metrics**: reading the trajectory back and scoring it (tracking, band, PJM score), metrics.json;

and the controller's per-step latency (median, p99, max, with its own breakdown) and the day's
closed-loop quality. Target: the whole day ≤ 30 s. Wall-clock on a possibly shared machine.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from districtfr.core.paths import REPO
from districtfr.cosim.bench import stats
from districtfr.cosim.loop.recording import RunRecorder
from districtfr.cosim.prepare import prepare
from districtfr.cosim.runs import score
from districtfr.cosim.scenario import load_scenario

DEFAULT_SCENARIO = REPO / "scenarios" / "day.toml"
TARGET_S = 30.0
BREAKDOWN = ("t_lin_s", "t_qp_update_s", "t_solve_s", "t_overhead_s")
BREAKDOWN_NAMES = {"t_lin_s": "linearization", "t_qp_update_s": "QP update", "t_solve_s": "solve",
                   "t_overhead_s": "overhead"}
QUALITY = (("y1_err_rms_mw", "y1 RMS error [MW]", 4), ("pjm_composite", "PJM composite [-]", 4),
           ("y2_dev_rms_mjps", "y2 RMS deviation [MJ/s]", 4), ("pressure_min_kpa", "pressure min [kPa]", 2),
           ("pressure_max_kpa", "pressure max [kPa]", 2),
           ("pressure_max_excursion_kpa", "largest band excursion [kPa]", 3),
           ("pressure_outside_band_time_s", "time outside the band [s]", 0))


class TimedRecorder:
    """A recorder that times the calls the master makes on the one it wraps (``record`` and
    ``extend_columns`` in :attr:`loop_s`, ``finish`` in :attr:`finish_s`)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.loop_s = 0.0
        self.finish_s = 0.0
        self.run_dir = inner.run_dir

    def begin(self, columns, *, start_k: int = 0):
        return self.inner.begin(columns, start_k=start_k)

    def record(self, row) -> None:
        t0 = time.perf_counter()
        self.inner.record(row)
        self.loop_s += time.perf_counter() - t0

    def extend_columns(self, names) -> None:
        t0 = time.perf_counter()
        self.inner.extend_columns(names)
        self.loop_s += time.perf_counter() - t0

    def finish(self, status: str, *, resume=None) -> None:
        t0 = time.perf_counter()
        self.inner.finish(status, resume=resume)
        self.finish_s += time.perf_counter() - t0

    def trajectory(self):
        return self.inner.trajectory()


def run_day(path: Path, overrides=(), plant_kind: str | None = None, run_dir: Path | None = None) -> dict:
    """One recorded and scored closed-loop run of ``path`` with its wall-time breakdown [s]."""
    t0 = time.perf_counter()
    sc = load_scenario(path, overrides)
    prep = prepare(sc, plant_kind=plant_kind)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cosim-bench-day-") as tmp:
        out_dir = Path(run_dir) if run_dir is not None else Path(tmp) / sc.name
        rec = TimedRecorder(RunRecorder(out_dir, metadata={"benchmark": "cosim bench day"}))
        try:
            t2 = time.perf_counter()
            res = prep.run(rec)
            t3 = time.perf_counter()
        finally:
            prep.plant.close()
        traj = rec.trajectory()
        metrics = score(traj, sc)
        rec.inner.write_metrics(metrics)
        t4 = time.perf_counter()
    tm = res.timing
    plant_s, ctrl_s = float(tm.plant_s.sum()), float(tm.decide_s.sum())
    loop_s = t3 - t2 - rec.finish_s
    parts = {"prepare": t1 - t0, "plant": plant_s, "controller": ctrl_s, "recording": rec.loop_s,
             "master": loop_s - plant_s - ctrl_s - rec.loop_s, "finish": rec.finish_s,
             "metrics": t4 - t3}
    out = {"scenario": str(path), "overrides": list(overrides), "name": sc.name,
           "plant": prep.plant_info.get("kind"), "controller": sc.controller.type,
           "steps": int(res.k_end - res.k_start), "status": res.status, "total_s": t4 - t0,
           "parts_s": parts, "decide_s": stats(tm.decide_s),
           "fallbacks": int(traj["status"].astype(str).str.startswith("FALLBACK").sum()),
           "quality": {k: float(v) for k, v in metrics.items()
                       if isinstance(v, (int, float)) and not isinstance(v, bool)},
           "run_dir": None if run_dir is None else str(out_dir)}
    if all("info_" + k in traj.columns for k in BREAKDOWN):
        out["controller_breakdown_s"] = {k: stats(traj["info_" + k].to_numpy(dtype=float))
                                         for k in BREAKDOWN}
    return out


def print_report(r: dict) -> None:
    n = r["steps"]
    print(f"24-h closed-loop day: {Path(r['scenario']).name} ({r['controller']}, plant: {r['plant']}), "
          f"{n} steps, {r['status']}")
    tot = r["total_s"]
    verdict = "met" if tot <= TARGET_S else "MISSED"
    print(f"  whole day, load to metrics      {tot:8.2f} s   (target <= {TARGET_S:g} s: {verdict})")
    for key, text in (("prepare", "prepare (load, FMU, controller)"), ("plant", "plant"),
                      ("controller", "controller"), ("recording", "recording (CSV rows)"),
                      ("master", "master (the loop itself)"), ("finish", "finish (Parquet, metadata)"),
                      ("metrics", "metrics (read back, score)")):
        s = r["parts_s"][key]
        per = f"{s / n * 1e6:8.1f} µs/step" if key in ("plant", "controller", "recording", "master") else ""
        print(f"    {text:<30}{s:8.2f} s  {100 * s / tot:5.1f} %   {per}")
    d = r["decide_s"]
    print(f"  controller per step: median {d['median'] * 1e3:.3f} ms   p99 {d['p99'] * 1e3:.3f} ms   "
          f"max {d['max'] * 1e3:.3f} ms   fallback steps: {r['fallbacks']}")
    if "controller_breakdown_s" in r:
        b = r["controller_breakdown_s"]
        print("    median [ms]: " + "   ".join(f"{BREAKDOWN_NAMES[k]} {b[k]['median'] * 1e3:.3f}"
                                                 for k in BREAKDOWN))
    q = r["quality"]
    print("  closed loop (t >= 0): " + "   ".join(
        f"{text} {q[k]:.{dig}f}" for k, text, dig in QUALITY if k in q))
    if r.get("run_dir"):
        print(f"  run directory: {r['run_dir']}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench day", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="default: scenarios/day.toml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override, e.g. controller.qp_path=cvxpy (repeatable)")
    ap.add_argument("--duration-s", type=float, default=None, help="override run.duration_s")
    ap.add_argument("--plant", choices=("fmu", "python"), default=None, help="override plant.kind")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="keep the run directory here (default: a temporary one, removed)")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the result as JSON here")
    args = ap.parse_args(argv)
    ov = tuple(args.set) + (() if args.duration_s is None else (f"run.duration_s={args.duration_s!r}",))
    r = run_day(Path(args.scenario), ov, args.plant, None if args.out is None else Path(args.out))
    print_report(r)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r, indent=2, default=str))
    return r


if __name__ == "__main__":
    main()
