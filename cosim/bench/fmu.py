"""Benchmark: the plant FMUs (FMI 2.0 and 3.0) through fmpy's low-level API vs the Python plant.

``cosim bench fmu [--repeat N] [--fmu PATH] [--fmi-version 2|3|both] [--json]`` builds the
FMUs (``fmus/TwoSiteDHC.fmu``, ``fmus/TwoSiteDHC-fmi3.fmu``) if missing or stale, then measures, side
by side in one process, for each FMI version:

* one 2-s ``fmi2DoStep`` / ``fmi3DoStep`` (200 RK4 sub-steps of 0.01 s) called through fmpy's
  ``FMU2Slave.doStep`` / ``FMU3Slave.doStep``: median / p99 / max over every step of the runs
  (target: median ≤ 50 µs);
* the authors' 2,580-s open-loop run (1,290 steps of 2 s, the inputs of ``districtfr.cosim.bench.plant``)
  through the FMU — set u, doStep, read the 3 outputs and 13 states each step, as the master does
  (target ≤ 0.3 s) — and the same run with the plant's Python plant, and their ratio.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from districtfr.core.contract import TS_S
from districtfr.cosim.bench import stats
from districtfr.cosim.bench.plant import open_loop

DT_S = TS_S
TARGET_STEP_US = 50.0
TARGET_RUN_S = 0.3


def _initialize(fmu, v3: bool) -> None:
    if v3:
        fmu.enterInitializationMode(startTime=0.0)
    else:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
    fmu.exitInitializationMode()


def _open(path: Path, md, unzipdir: str):
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave
    v3 = md.fmiVersion == "3.0"
    cls = FMU3Slave if v3 else FMU2Slave
    fmu = cls(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
              instanceName="bench")
    fmu.instantiate()
    _initialize(fmu, v3)
    return fmu


def _fmu_run(fmu, u: np.ndarray, vr_u, vr_read) -> tuple[float, np.ndarray]:
    """Total wall time [s] of the run and the time of each doStep alone [s] (n,)."""
    from fmpy.fmi3 import _FMU3
    v3 = isinstance(fmu, _FMU3)
    set_, get = (fmu.setFloat64, fmu.getFloat64) if v3 else (fmu.setReal, fmu.getReal)
    steps = np.empty(len(u))
    clock = time.perf_counter
    t0 = clock()
    for k in range(len(u)):
        set_(vr_u, [float(u[k, 0]), float(u[k, 1])])
        s = clock()
        fmu.doStep(k * DT_S, DT_S)  # t_k from the integer step index
        steps[k] = clock() - s
        get(vr_read)
    return clock() - t0, steps


def _measure(path: Path, model, u: np.ndarray, repeat: int) -> dict:
    from fmpy import extract, read_model_description
    md = read_model_description(str(path))
    by_name = {v.name: v.valueReference for v in md.modelVariables}
    vr_u = [by_name[v.name] for v in model.inputs]
    vr_read = ([by_name[n] for n in model.interface_outputs] + [by_name[v.name] for v in model.states])
    tmp = tempfile.TemporaryDirectory(prefix="bench-fmu-")
    fmu = _open(path, md, extract(str(path), unzipdir=tmp.name))
    try:
        _fmu_run(fmu, u[:50], vr_u, vr_read)  # warm-up: page in the library, settle the CPU clock
        fmu_runs, step_times = [], []
        for _ in range(repeat):
            fmu.reset()
            _initialize(fmu, md.fmiVersion == "3.0")
            total, steps = _fmu_run(fmu, u, vr_u, vr_read)
            fmu_runs.append(total)
            step_times.append(steps)
    finally:
        fmu.terminate()
        fmu.freeInstance()
        tmp.cleanup()
    return {"fmu": str(path), "fmi_version": md.fmiVersion,
            "step_us": {k: v * 1e6 for k, v in stats(np.concatenate(step_times)).items()},
            "fmu_run_s": stats(fmu_runs)}


def _python_run(model, u: np.ndarray) -> float:
    plant = model.python_plant(model.make_params())
    t0 = time.perf_counter()
    for uk in u:
        plant.step(uk, DT_S)
        plant.outputs()
    return time.perf_counter() - t0


def main(argv=None) -> dict:
    """Run the benchmark, print it (or JSON with ``--json``) and return the numbers as a dict.

    Keys: ``versions`` {"2.0"/"3.0": {fmu, step_us {median, p99, max} of one doStep [µs], fmu_run_s
    {median, p99, max} of the whole run [s], ratio = Python / FMU median run time}};
    ``python_run_s``; ``targets``; and, for the first version measured, its ``fmu``, ``step_us``,
    ``fmu_run_s`` and ``ratio`` at the top level. Returns ``{"fmu": None, ...}`` (and prints why)
    when no FMU can be built.
    """
    ap = argparse.ArgumentParser(prog="cosim bench fmu", description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs of each kind (default 5)")
    ap.add_argument("--fmu", type=Path, default=None, help="one FMU to measure (default: build the plant's)")
    ap.add_argument("--fmi-version", choices=("2", "3", "both"), default="both",
                    help="which plant FMU to build and measure (default both)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)

    from districtfr.fmus.build import ensure_fmu

    model, u = open_loop()
    if args.fmu is not None:
        paths = [args.fmu]
    else:
        versions = (2, 3) if args.fmi_version == "both" else (int(args.fmi_version),)
        spec = model.fmu_spec()
        paths = [ensure_fmu(spec, fmi_version=v) for v in versions]
    if any(p is None for p in paths):
        print("no FMU (no C compiler): nothing to measure; the Python plant is the fallback")
        return {"fmu": None}
    results = [_measure(Path(p), model, u, args.repeat) for p in paths]
    _python_run(model, u[:5])  # builds the CasADi step function outside the timing
    py_runs = [_python_run(model, u) for _ in range(args.repeat)]
    py = stats(py_runs)
    for r in results:
        r["ratio"] = py["median"] / r["fmu_run_s"]["median"]
    out = {"versions": {r["fmi_version"]: r for r in results}, "steps": len(u), "python_run_s": py,
           "targets": {"step_median_us": TARGET_STEP_US, "fmu_run_s": TARGET_RUN_S}}
    out.update({k: results[0][k] for k in ("fmu", "step_us", "fmu_run_s", "ratio")})
    if args.json:
        print(json.dumps(out, indent=2))
        return out
    print(f"Plant FMUs via fmpy; {len(u)} steps of 2 s (RK4 at 0.01 s), {args.repeat} runs each, one process")
    for r in results:
        s, f = r["step_us"], r["fmu_run_s"]
        print(f"FMI {r['fmi_version']}  {Path(r['fmu']).name}")
        print(f"  one doStep     median {s['median']:6.1f} us  p99 {s['p99']:6.1f} us  max {s['max']:7.1f} us"
              f"   (target median <= {TARGET_STEP_US:.0f} us)")
        print(f"  run, FMU       median {f['median']:.3f} s   p99 {f['p99']:.3f} s   max {f['max']:.3f} s"
              f"   (target <= {TARGET_RUN_S} s)   Python / FMU {r['ratio']:.1f}x")
    print(f"run, Python      median {py['median']:.3f} s   p99 {py['p99']:.3f} s   max {py['max']:.3f} s")
    if len(results) == 2:
        print(f"doStep median FMI 3.0 / FMI 2.0: "
              f"{results[1]['step_us']['median'] / results[0]['step_us']['median']:.2f}")
    return out


if __name__ == "__main__":
    main()
