"""Sweep scaling: the same cases on 1 and on N local Dask workers, in one invocation.

``cosim bench sweep [--scenario FILE] [--cases 8] [--duration-s 21600] [--workers 2] [--set KEY=VALUE …]
[--json PATH]``

The cases are what a study runs: the scenario (default ``scenarios/regulation_paper.toml``, a real
RegD day through the plant FMU, with its 180-s warm-up) at ``--cases`` regulation amplitudes between
1 and 3 MW, each the first ``--duration-s`` of the day (default 6 h, 10,890 steps) — long enough that
the closed loop, not the per-case build, is what a case costs. They run first on a local cluster of
1 worker, then of ``--workers`` workers (processes, one thread each), each time into a fresh output
directory, so nothing is skipped.

What is timed, per cluster size:

* **start-up** — starting the cluster and warming each worker (importing the simulation, solver and
  table packages once per process, as any long study amortises): reported, not in the dispatch time;
* **dispatch** — first case handed to the cluster → last row written: the number the speed-up is
  the ratio of. The compiled code (FMU, the controller's compiled functions) is built before, in
  the calling process (:func:`districtfr.cosim.studies.sweep.prebuild`), so it is not in it either;
* **each case** — its wall time on the worker, split into *build* (scenario, plant instance,
  controller: linearization functions loaded, the QP's data map tabulated), *loop* (the closed loop)
  and *score* (metrics, files).

Printed (and written as JSON with ``--json``): each case's times, per cluster size the start-up,
dispatch and whole-call times and the cases' median / p99 / max, the speed-up of the dispatch time
against 1 worker with the target (≥ 1.7× on 2 workers) and each case's build share. On a machine
shared with other work a busy neighbour lowers the ratio; the load average is printed with it.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from districtfr.cosim.bench import stats
from districtfr.cosim.scenario import scenarios_dir
from districtfr.cosim.studies.sweep import open_client, parse_study, run_sweep

DEFAULT_SCENARIO = scenarios_dir() / "regulation_paper.toml"
TARGET_SPEEDUP_2 = 1.7


def study(scenario: Path, n_cases: int, duration_s: float, sets=()):
    """The benchmark's study: ``n_cases`` amplitudes in [1, 3] MW of ``scenario``, ``duration_s`` each."""
    amps = [round(float(a), 4) for a in np.linspace(1.0, 3.0, n_cases)]
    return parse_study({"name": "bench_sweep", "base": str(scenario),
                        "set": [f"run.duration_s={duration_s:g}", *sets],
                        "grid": {"signal.amplitude_mw": amps}}, source=None)


def _warm() -> float:
    """Import in a worker what every case imports (once per process); returns the time it took [s]."""
    t0 = time.perf_counter()
    import casadi  # noqa: F401
    import cvxpy  # noqa: F401
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    import districtfr.controllers.ltv_mpc  # noqa: F401
    import districtfr.cosim.loop.master  # noqa: F401
    import districtfr.cosim.loop.recording  # noqa: F401
    import districtfr.cosim.metrics  # noqa: F401
    import districtfr.cosim.runs  # noqa: F401
    import districtfr.cosim.scenario  # noqa: F401
    import districtfr.cosim.studies.sweep  # noqa: F401
    return time.perf_counter() - t0


def _load() -> str:
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "?"


def run_size(st, n: int, out_dir: Path) -> dict:
    """The study on a fresh local cluster of ``n`` workers: start-up, dispatch, each case."""
    t0 = time.perf_counter()
    client, close = open_client(workers=n)
    try:
        t_cluster = time.perf_counter() - t0
        warm = client.run(_warm)
        t_start = time.perf_counter() - t0
        load0 = _load()
        res = run_sweep(st, out_dir, client=client)
    finally:
        close()
    df = res.results
    cases = []
    for _, r in df.iterrows():
        cases.append({"amplitude_mw": float(r["signal.amplitude_mw"]), "status": str(r["status"]),
                      "worker": str(r["worker"]), "wall_s": float(r["wall_s"]),
                      "build_s": float(r.get("prepare_s", np.nan)), "loop_s": float(r.get("loop_s", np.nan)),
                      "score_s": float(r.get("score_s", np.nan)), "error": r.get("error")})
    return {"workers": n, "startup_s": t_start, "cluster_s": t_cluster,
            "warm_import_s": sorted(float(v) for v in warm.values()),
            "dispatch_s": res.dispatch_s, "call_s": res.wall_s, "load_before": load0, "load_after": _load(),
            "case_wall_s": stats(df["wall_s"].to_numpy(dtype=float)),
            "n_worker_names": int(df["worker"].nunique()), "cases": cases}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="cosim bench sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO)
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--duration-s", type=float, default=21600.0,
                    help="each case's length after the scenario's start [s] (default 6 h)")
    ap.add_argument("--workers", type=int, default=2, help="the larger cluster (default 2)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.cases < 1 or args.workers < 1 or not args.duration_s > 0:
        print("error: --cases and --workers must be >= 1 and --duration-s > 0")
        return 2
    st = study(args.scenario, args.cases, args.duration_s, args.set)
    sc = st.cases[0].scenario
    n_steps = int(round((sc.run.duration_s - sc.run.t_start_s) / sc.run.ts_s))
    rows = {}
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        for n in sorted({1, args.workers}):
            rows[n] = run_size(st, n, Path(tmp) / f"w{n}")
            bad = [c for c in rows[n]["cases"] if c["status"] != "complete"]
            if bad:
                print(f"{len(bad)} case(s) did not complete on {n} worker(s): {bad[0]['status']} {bad[0]['error']}")
                return 1
    base = rows[1]["dispatch_s"]
    print(f"sweep scaling: {args.cases} cases of {args.scenario.name} ({sc.signal.file}), {n_steps} steps each "
          f"({sc.run.t_start_s:g} s to {sc.run.duration_s:g} s), amplitudes 1-3 MW; "
          f"this machine has {os.cpu_count()} CPUs")
    for n, r in rows.items():
        print(f"\n{n} worker(s): start-up {r['startup_s']:.2f} s (cluster {r['cluster_s']:.2f} s, warm-up imports "
              f"{', '.join(f'{v:.2f}' for v in r['warm_import_s'])} s; not in the dispatch time); "
              f"load average {r['load_before']} -> {r['load_after']}")
        print(f"  {'A [MW]':>6}  {'worker':>22}  {'wall [s]':>8}  {'build':>6}  {'loop':>7}  {'score':>6}  "
              f"{'build share':>11}")
        for c in r["cases"]:
            print(f"  {c['amplitude_mw']:>6.3f}  {c['worker'][-22:]:>22}  {c['wall_s']:>8.2f}  {c['build_s']:>6.2f}  "
                  f"{c['loop_s']:>7.2f}  {c['score_s']:>6.2f}  {c['build_s'] / c['wall_s']:>10.1%}")
    print(f"\n{'workers':>7}  {'start-up [s]':>12}  {'dispatch [s]':>12}  {'call [s]':>9}  "
          f"{'case median/p99/max [s]':>24}  {'build median [s]':>16}  {'speed-up':>8}")
    for n, r in rows.items():
        r["speedup"] = base / r["dispatch_s"]
        c = r["case_wall_s"]
        b = float(np.median([x["build_s"] for x in r["cases"]]))
        print(f"{n:>7}  {r['startup_s']:>12.2f}  {r['dispatch_s']:>12.2f}  {r['call_s']:>9.2f}  "
              f"{c['median']:>8.2f}/{c['p99']:>6.2f}/{c['max']:>6.2f}  {b:>16.2f}  {r['speedup']:>7.2f}x")
    if args.workers == 2:
        s = rows[2]["speedup"]
        print(f"target: speed-up >= {TARGET_SPEEDUP_2}x on 2 workers: "
              f"{'met' if s >= TARGET_SPEEDUP_2 else 'NOT met'} ({s:.2f}x)")
    if args.json:
        args.json.write_text(json.dumps({"scenario": str(args.scenario), "cases": args.cases,
                                         "duration_s": args.duration_s, "n_steps": n_steps,
                                         "rows": list(rows.values())}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
