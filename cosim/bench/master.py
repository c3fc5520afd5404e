"""Benchmark of the co-simulation master.

``cosim bench master [--repeat N] [--day-file FILE] [--skip-day] [--json]`` prints:

1. **Master overhead per step** over the plant and the controller themselves: the 2,580-s
   open-loop scenario (1,290 steps) through the FMU, recorded to a run directory. The master
   times ``plant.step`` (+ reading the plant's state and outputs) and ``controller.decide``
   separately for every step; overhead = whole step − plant − controller (building the
   measurement and preview, saturation, the CSV row and its flush, the progress hook).
   Target: ≤ 50 µs per step (median).
2. **A 24-hour RegD day** (``scenarios/open_loop_day.toml``: 43,200 steps, open-loop law, FMU plant)
   end to end *including recording* (CSV per step, Parquet, metadata; metrics and figures are
   reported separately). Target: ≤ 10 s.

Median, p99 and max are over steps (1) and over repeats (2).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from districtfr.cosim.bench import stats
from districtfr.cosim.loop.progress import ProgressBar
from districtfr.cosim.loop.recording import RunRecorder
from districtfr.cosim.prepare import prepare
from districtfr.cosim.runs import score
from districtfr.cosim.scenario import load_scenario, scenarios_dir


def _us(d: dict) -> str:
    return f"median {d['median'] * 1e6:7.1f} µs   p99 {d['p99'] * 1e6:7.1f} µs   max {d['max'] * 1e6:8.1f} µs"


def _run_once(scenario_path: Path, overrides, run_dir: Path, *, progress: bool = False):
    sc = load_scenario(scenario_path, overrides)
    prep = prepare(sc)
    try:
        rec = RunRecorder(run_dir, metadata={"benchmark": "cosim bench master"})
        bar = None
        if progress:
            import io
            bar = ProgressBar(io.StringIO())  # the bar's per-step cost, without drawing on screen
        t0 = time.perf_counter()
        res = prep.run(rec, progress=bar)
        wall = time.perf_counter() - t0
    finally:
        prep.plant.close()
    return sc, prep, res, rec, wall


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench master", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="repeats of each measurement (default 3)")
    ap.add_argument("--skip-day", action="store_true", help="only the per-step overhead")
    ap.add_argument("--json", action="store_true", help="also print the result as JSON")
    args = ap.parse_args(argv)

    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="cosim-bench-") as tmp:
        tmp = Path(tmp)
        # (1) overhead per step, 1,290-step open-loop run through the FMU, recorded, progress hook on
        master, plant, ctrl, total = [], [], [], []
        for i in range(max(1, args.repeat)):
            _, prep, res, _, _ = _run_once(scenarios_dir() / "open_loop.toml", (), tmp / f"ol{i}",
                                           progress=True)
            t = res.timing
            master.append(t.master_s)
            plant.append(t.plant_s)
            ctrl.append(t.decide_s)
            total.append(t.total_s)
        plant_name = prep.plant_info.get("kind")
        m, p, c, s = (stats(np.concatenate(a)) for a in (master, plant, ctrl, total))
        print(f"master overhead per step (open-loop 1,290 steps x {max(1, args.repeat)}, plant: {plant_name}, "
              f"recording to CSV, progress hook on)")
        print(f"  master     {_us(m)}   (target <= 50 µs median)")
        print(f"  plant      {_us(p)}")
        print(f"  controller {_us(c)}")
        print(f"  whole step {_us(s)}")
        out["overhead"] = {"master_s": m, "plant_s": p, "controller_s": c, "step_s": s, "plant": plant_name}

        if not args.skip_day:
            walls, loops, metric_t = [], [], []
            for i in range(max(1, args.repeat)):
                t0 = time.perf_counter()
                sc, prep, res, rec, loop = _run_once(scenarios_dir() / "open_loop_day.toml", (),
                                                     tmp / f"day{i}")
                wall = time.perf_counter() - t0
                t1 = time.perf_counter()
                score(rec.trajectory(), sc)
                metric_t.append(time.perf_counter() - t1)
                walls.append(wall)
                loops.append(loop)
                n = res.k_end
            w, lp, mt = stats(walls), stats(loops), stats(metric_t)
            print(f"24-h RegD day, {n} steps, open-loop law, plant: {prep.plant_info.get('kind')}, x {len(walls)}")
            print(f"  load + prepare + run + record  median {w['median']:.2f} s   max {w['max']:.2f} s   "
                  f"(target <= 10 s)")
            print(f"  of which the loop with recording  median {lp['median']:.2f} s "
                  f"({lp['median'] / n * 1e6:.1f} µs per step)")
            print(f"  metrics afterwards (not in the budget)  median {mt['median']:.2f} s")
            out["day"] = {"n_steps": n, "wall_s": w, "loop_s": lp, "metrics_s": mt}
    if args.json:
        print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
