"""Sweep scaling: the same cases on 1 and on N local Dask workers, in one invocation.

``cosim bench sweep [--scenario FILE] [--cases 8] [--duration-s 1200] [--workers 2] [--set KEY=VALUE …]
[--json PATH]``

The cases are the scenario (default ``scenarios/fig6.toml``, the proposed controller through the FMU)
at ``--cases`` regulation amplitudes between 1 and 3 MW, each ``--duration-s`` long from t = 0.
They run first on a local cluster of 1 worker, then of ``--workers`` workers (processes, one
thread each), each time into a fresh output directory, so nothing is skipped. Printed (and written
as JSON): per cluster size the dispatch time (first case handed out → last row written; the
compiled code is built before and the cluster started before, so both are excluded), the whole
call, the cases' own wall times (median, p99, max), and the speed-up of the dispatch time against
1 worker, with the target (≥ 1.7× on 2 workers). On a machine shared with other work the ratio is
the meaningful number; a busy machine lowers it.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from cosim.bench import stats
from cosim.scenario import scenarios_dir
from cosim.sweep import parse_study, run_sweep

DEFAULT_SCENARIO = scenarios_dir() / "fig6.toml"
TARGET_SPEEDUP_2 = 1.7


def study(scenario: Path, n_cases: int, duration_s: float, sets=()):
    """The benchmark's study: ``n_cases`` amplitudes in [1, 3] MW of ``scenario``, ``duration_s`` each."""
    amps = [round(float(a), 4) for a in np.linspace(1.0, 3.0, n_cases)]
    return parse_study({"name": "bench_sweep", "base": str(scenario),
                        "set": ["run.t_start_s=0", f"run.duration_s={duration_s:g}", *sets],
                        "grid": {"signal.amplitude_mw": amps}}, source=None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="cosim bench sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO)
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--duration-s", type=float, default=1200.0)
    ap.add_argument("--workers", type=int, default=2, help="the larger cluster (default 2)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    st = study(args.scenario, args.cases, args.duration_s, args.set)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        for n in sorted({1, args.workers}):
            res = run_sweep(st, Path(tmp) / f"w{n}", workers=n)
            df = res.results
            bad = df[df["status"] != "complete"]
            if len(bad):
                print(f"{len(bad)} case(s) did not complete on {n} worker(s): "
                      f"{bad['error'].dropna().tolist()[:1]}")
                return 1
            rows[n] = {"workers": n, "dispatch_s": res.dispatch_s, "call_s": res.wall_s,
                       "case_wall_s": stats(df["wall_s"].to_numpy(dtype=float)),
                       "n_worker_names": int(df["worker"].nunique())}
    base = rows[1]["dispatch_s"]
    print(f"sweep scaling: {args.cases} cases of {args.scenario.name}, {args.duration_s:g} s each "
          f"({int(args.duration_s / 2)} steps), amplitudes 1-3 MW; this machine has {os.cpu_count()} CPUs")
    print(f"{'workers':>7}  {'dispatch [s]':>12}  {'call [s]':>9}  {'case median/p99/max [s]':>24}  "
          f"{'speed-up':>8}")
    for n, r in rows.items():
        r["speedup"] = base / r["dispatch_s"]
        c = r["case_wall_s"]
        print(f"{n:>7}  {r['dispatch_s']:>12.2f}  {r['call_s']:>9.2f}  "
              f"{c['median']:>8.2f}/{c['p99']:>6.2f}/{c['max']:>6.2f}  {r['speedup']:>7.2f}x")
    if args.workers == 2:
        s = rows[2]["speedup"]
        print(f"target: speed-up >= {TARGET_SPEEDUP_2}x on 2 workers: "
              f"{'met' if s >= TARGET_SPEEDUP_2 else 'NOT met'} ({s:.2f}x)")
    if args.json:
        args.json.write_text(json.dumps({"cases": args.cases, "duration_s": args.duration_s,
                                         "rows": list(rows.values())}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
