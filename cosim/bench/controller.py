"""Benchmark of the proposed LTV-MPC on the paper's Fig. 6 run (``scenarios/fig6.toml``).

``cosim bench controller [--repeat N] [--scenario FILE] [--plant fmu|python] [--json]`` prints

1. **per control step** (``controller.decide``: reference, linearization, QP update, solve,
   verification, inner law) over the 1,290 steps: median / p99 / max, and the breakdown
   linearization / QP update (the parameter values into the QP solver's data) / solve (the
   scenario's QP path: the condensed QP on DAQP by default) / overhead (the rest).
   Targets: median ≤ 5 ms, max ≤ 50 ms (the paper: 180 ms mean, 250 ms max in MATLAB).
2. **the whole 40-min closed-loop run**: load + prepare (controller build, warm-up) + run, in memory.
   Target: ≤ 15 s. The first repeat may include compiling the linearization to C (cached on disk
   afterwards); it is reported separately.

Times are wall-clock on a shared machine: compare ratios, not single numbers.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from districtfr.cosim.bench import stats
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import load_scenario, scenarios_dir

#: the controller's own parts of its decision (they add up to ``solve_time_s``)
BREAKDOWN = ("t_lin_s", "t_qp_update_s", "t_solve_s", "t_overhead_s")


def _ms(d: dict) -> str:
    return f"median {d['median'] * 1e3:6.2f} ms   p99 {d['p99'] * 1e3:6.2f} ms   max {d['max'] * 1e3:6.2f} ms"


def run_once(path: Path, plant_kind: str | None = None, overrides=()):
    """(trajectory, RunResult, prepare time [s], run time [s], plant kind) of one in-memory run."""
    t0 = time.perf_counter()
    sc = load_scenario(path, overrides)
    prep = prepare(sc, plant_kind=plant_kind)
    t1 = time.perf_counter()
    try:
        res = prep.run()
    finally:
        prep.plant.close()
    t2 = time.perf_counter()
    return res.trajectory(), res, t1 - t0, t2 - t1, prep.plant_info.get("kind")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench controller", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop runs (default 3)")
    ap.add_argument("--scenario", default=str(scenarios_dir() / "fig6.toml"))
    ap.add_argument("--plant", choices=("fmu", "python"), default=None, help="override plant.kind")
    ap.add_argument("--json", action="store_true", help="also print the result as JSON")
    args = ap.parse_args(argv)

    decide, parts, walls, preps, loops = [], {k: [] for k in BREAKDOWN}, [], [], []
    fallbacks = 0
    kind = None
    for _ in range(max(1, args.repeat)):
        traj, res, t_prep, t_run, kind = run_once(Path(args.scenario), args.plant)
        decide.append(res.timing.decide_s)
        for k in BREAKDOWN:
            parts[k].append(traj["info_" + k].to_numpy(dtype=float))
        fallbacks += int((traj["status"].astype(str).str.startswith("FALLBACK")).sum())
        walls.append(t_prep + t_run)
        preps.append(t_prep)
        loops.append(t_run)
    n = len(decide[0])
    step = stats(np.concatenate(decide))
    brk = {k: stats(np.concatenate(v)) for k, v in parts.items()}
    out = {"scenario": str(args.scenario), "plant": kind, "steps": n, "repeats": len(walls),
           "step_s": step, "breakdown_s": brk, "fallbacks": fallbacks,
           "run_wall_s": {"first": walls[0], **stats(walls[1:] or walls)},
           "prepare_s": stats(preps), "loop_s": stats(loops),
           "targets": {"step_median_s": 5e-3, "step_max_s": 50e-3, "run_s": 15.0}}
    print(f"LTV-MPC, {Path(args.scenario).name}: {n} steps x {len(walls)}, plant: {kind}")
    print(f"  per step       {_ms(step)}   (targets: median <= 5 ms, max <= 50 ms)")
    names = {"t_lin_s": "linearization", "t_qp_update_s": "QP update", "t_solve_s": "solve",
             "t_overhead_s": "overhead"}
    for k in BREAKDOWN:
        print(f"  {names[k]:<15}{_ms(brk[k])}")
    w = out["run_wall_s"]
    print(f"  whole run (load + prepare + {n} steps): first {walls[0]:.2f} s, then median "
          f"{w['median']:.2f} s, max {w['max']:.2f} s   (target <= 15 s)")
    print(f"    of which prepare median {out['prepare_s']['median']:.2f} s, loop median "
          f"{out['loop_s']['median']:.2f} s; fallback decisions: {fallbacks}")
    if args.json:
        print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
