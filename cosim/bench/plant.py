"""Benchmark: the authors' 2,580-s open-loop run (1,290 steps of 2 s) with the Python plant.

``cosim bench plant [--repeat N]`` prints the first run (which includes building the CasADi step
function) and the median / p99 / max of the repeated runs and of a single 2-s step.
Target: the whole run under 2 s on a 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from districtfr.core.contract import TS_S
from districtfr.cosim.bench import stats
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import load_scenario, scenarios_dir


def open_loop(scenario: str = "open_loop.toml"):
    """(the plant description, the (1290, 2) inputs of the authors' open-loop run): their
    feed-forward law on the paper's RegD reference, t = −180 … 2398 s (reference held at nominal
    before t = 0)."""
    sc = load_scenario(scenarios_dir() / scenario)
    prep = prepare(sc, plant_kind="python")
    prep.plant.close()
    t = sc.run.t_start_s + sc.run.ts_s * np.arange(sc.n_steps())
    _, refs = prep.reference.sample(t)
    ff = prep.controller
    return sc.plant_model, np.array([ff.law(y) for y in refs[sc.plant_model.roles.power]])


def open_loop_inputs() -> np.ndarray:
    """The inputs of :func:`open_loop`."""
    return open_loop()[1]


def _run(u: np.ndarray, model) -> tuple[float, np.ndarray]:
    plant = model.python_plant(model.make_params())
    steps = np.empty(len(u))
    t0 = time.perf_counter()
    for k, uk in enumerate(u):
        s = time.perf_counter()
        plant.step(uk, TS_S)
        steps[k] = time.perf_counter() - s
    return time.perf_counter() - t0, steps


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench plant", description=__doc__)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    model, u = open_loop()
    first, _ = _run(u, model)
    runs, step_times = [], []
    for _ in range(args.repeat):
        total, steps = _run(u, model)
        runs.append(total)
        step_times.extend(steps)
    out = {"first_run_s": first, "run_s": stats(runs), "step_us": {k: v * 1e6 for k, v in stats(step_times).items()},
           "steps": len(u), "target_run_s": 2.0}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        r, s = out["run_s"], out["step_us"]
        print(f"Python plant, 2,580-s open-loop run ({len(u)} steps of 2 s, RK4 at 0.01 s)")
        print(f"  first run (builds the step function): {first:.3f} s")
        print(f"  run  median {r['median']:.3f} s   p99 {r['p99']:.3f} s   max {r['max']:.3f} s   (target < 2 s)")
        print(f"  step median {s['median']:.0f} us  p99 {s['p99']:.0f} us  max {s['max']:.0f} us")
    return out


if __name__ == "__main__":
    main()
