"""Benchmark of the state estimator on the paper's Fig. 6 run (``scenarios/fig6.toml``).

``cosim bench estimator [--repeat N] [--plant python|fmu|fmu-measured] [--json]`` runs the 40-min closed loop
with ``estimator = "ekf"`` and with ``estimator = "perfect"`` alternately in one process and prints

1. the EKF's own time per step (``info_t_est_s``: predict over 2 s with 40 RK4 sub-steps and their
   Jacobian, correct with the 11 readings, the offset-free parameter write): median / p99 / max.
   Target: median ≤ 0.2 ms.
2. the whole decision per step for both, the estimator stage (``info_t_est_s``) plus the
   controller's ``decide`` (as the master timed it), and their ratio.
   Target: median ≤ 1.5 ms with the EKF.

Times are wall-clock on a shared machine: compare ratios, not single numbers.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from districtfr.core.paths import REPO
from districtfr.cosim.bench import stats
from districtfr.cosim.bench.controller import run_once
from districtfr.cosim.studies.robustness import plant_overrides


def _ms(d: dict) -> str:
    return f"median {d['median'] * 1e3:6.3f} ms   p99 {d['p99'] * 1e3:6.3f} ms   max {d['max'] * 1e3:6.3f} ms"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench estimator", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=2, help="closed-loop runs of each (default 2)")
    ap.add_argument("--scenario", default=str(REPO / "scenarios" / "fig6.toml"))
    ap.add_argument("--plant", choices=("python", "fmu", "fmu-measured"), default="python",
                    help="fmu-measured: the EKF runs through the FMU exposing only measured signals "
                         "(the full-state run through the FMU)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    est, dec = [], {"ekf": [], "perfect": []}
    for _ in range(max(1, args.repeat)):
        for e in ("ekf", "perfect"):
            ov = plant_overrides(args.plant, e) + [f"controller.estimator={e}"]
            traj, res, *_ = run_once(Path(args.scenario), None, ov)
            # the estimator is the loop stage before the decision: a step's decision costs both
            t_est = np.nan_to_num(traj["info_t_est_s"].to_numpy(float)) if "info_t_est_s" in traj else 0.0
            dec[e].append(res.timing.decide_s + t_est)
            if e == "ekf":
                est.append(traj["info_t_est_s"].to_numpy(float))
    s_est = stats(np.concatenate(est))
    s_dec = {e: stats(np.concatenate(v)) for e, v in dec.items()}
    ratio = s_dec["ekf"]["median"] / s_dec["perfect"]["median"]
    out = {"estimator_s": s_est, "decide_s": s_dec, "ratio_median": ratio,
           "targets": {"estimator_median_s": 2e-4, "decide_median_s": 1.5e-3}}
    print(f"estimator, {Path(args.scenario).name} ({args.plant} plant), {len(est[0])} steps x {len(est)}")
    print(f"  EKF step                  {_ms(s_est)}   (target: median <= 0.2 ms)")
    print(f"  decide, EKF + controller  {_ms(s_dec['ekf'])}   (target: median <= 1.5 ms)")
    print(f"  decide, perfect state     {_ms(s_dec['perfect'])}")
    print(f"  ratio of medians EKF / perfect: {ratio:.2f}")
    if args.json:
        print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
