"""QP solvers and forms on the LTV-MPC's own QP instances (``cosim bench qp``).

``cosim bench qp [--scenario FILE] [--duration-s S] [--plant fmu|python] [--passes K]
[--solvers LIST] [--json PATH]``

1. Runs the scenario (default ``scenarios/fig6.toml``: the paper's Fig. 6 case, band 730–830 kPa)
   closed loop with the proposed controller on the polished direct OSQP path and records every
   step's QP data (the Parameter values) and its plan — the **reference**.
2. Replays the instances in run order (so warm starts see what they would in the loop) through
   every selected solver and form, **interleaved** (instance by instance, all solvers in turn), in
   one process: ``direct`` (OSQP on the full QP, as in the loop), ``cvxpy`` (``problem.solve``),
   ``condensed/<solver>`` (predicted states eliminated, condensing in generated C; DAQP, ProxSuite,
   PIQP, Clarabel, OSQP) and ``sparse/<solver>`` (the full QP: PIQP, Clarabel, QPALM, ProxSuite).

Printed per solver/form: time per QP [µs] — data to the solver (for the condensed forms: the
condensing), solve, reading back and verification, i.e. ``MPCProblem.set_data`` + ``solve`` —
median, p99, max over all instances and passes; the largest first-move error and plan error against
the reference [scaled units]; iterations median / max; failed solves (an OSQP fallback on the fast
paths) and verification rejections. And how many steps had the band row active on the prediction
and a positive slack.

Times are wall-clock on a possibly shared machine: compare the rows of one invocation.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import run
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import load_scenario

DEFAULT_FORMS = ("direct", "cvxpy", "condensed/daqp", "condensed/proxsuite", "condensed/piqp",
                 "condensed/clarabel", "condensed/osqp", "sparse/piqp", "sparse/clarabel",
                 "sparse/qpalm", "sparse/proxsuite")


class _Recorder:
    """The controller, passing decisions through; keeps a copy of each step's QP data and plan."""

    def __init__(self, ctrl) -> None:
        self.ctrl = ctrl
        self.preview_length, self.info_keys = ctrl.preview_length, ctrl.info_keys
        self.instances: list = []
        self.recording = False

    def reset(self, m) -> None:
        self.ctrl.reset(m)
        self.recording = True

    def get_state(self):
        return self.ctrl.get_state()

    def set_state(self, s) -> None:
        self.ctrl.set_state(s)

    def decide(self, m, p):
        d = self.ctrl.decide(m, p)
        if self.recording and d.info.get("qp_status") == "solved":
            self.instances.append((copy.deepcopy(self.ctrl.qp.data), self.ctrl._plan.copy(),
                                   d.info["slack_kpa"], d.info["pred_pressure_max_kpa"],
                                   d.info["pred_pressure_min_kpa"]))
        return d


def record(scenario: Path, overrides=(), plant_kind=None):
    """(the recording controller, the scenario's band) from one closed-loop run on the direct path."""
    sc = load_scenario(scenario, tuple(overrides) + ("controller.qp_path=direct",))
    prep = prepare(sc, plant_kind=plant_kind)
    rec = _Recorder(prep.controller)
    try:
        run(prep.plant, rec, prep.reference, prep.settings)
    finally:
        prep.plant.close()
    return rec, sc.constraints.pressure_band_kpa


def _problem(ctrl, form: str):
    from districtfr.controllers.ltv_mpc.problem import MPCProblem
    path, _, solver = form.partition("/")
    st = dataclasses.replace(ctrl.qp.settings, qp_path=path, qp_solver=solver or None)
    return MPCProblem(ctrl.N, ctrl.ts_s, ctrl.outer.F, ctrl.outer.G, ctrl.units, st)


def measure(rec: _Recorder, forms, passes: int = 1) -> dict:
    """Replay the recorded instances through every form (interleaved); statistics per form."""
    probs = {f: _problem(rec.ctrl, f) for f in forms}
    out = {f: {"t": [], "err_first": 0.0, "err_plan": 0.0, "iters": [], "failed": 0, "stale": 0}
           for f in forms}
    for _ in range(max(1, passes)):
        for data, plan_ref, *_ in rec.instances:
            for f, qp in probs.items():
                o = out[f]
                t0 = time.perf_counter()
                qp.set_data(data)
                r = qp.solve()
                o["t"].append(time.perf_counter() - t0)
                o["iters"].append(r.iterations)
                if r.fallback_from or r.status == "solver_failed":
                    o["failed"] += 1
                if r.status == "stale":
                    o["stale"] += 1
                if r.v is not None:
                    o["err_first"] = max(o["err_first"], float(np.max(np.abs(r.v[0] - plan_ref[0]))))
                    o["err_plan"] = max(o["err_plan"], float(np.max(np.abs(r.v - plan_ref))))
    res = {}
    for f, o in out.items():
        t = np.asarray(o["t"]) * 1e6
        res[f] = {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                  "max_us": float(t.max()), "first_move_err": o["err_first"], "plan_err": o["err_plan"],
                  "iter_median": float(np.median(o["iters"])), "iter_max": int(np.max(o["iters"])),
                  "failed": o["failed"], "stale": o["stale"], "n": int(t.size)}
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="cosim bench qp", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=str(REPO / "scenarios" / "fig6.toml"))
    ap.add_argument("--duration-s", type=float, default=None, help="override run.duration_s")
    ap.add_argument("--plant", choices=("fmu", "python"), default=None, help="override plant.kind")
    ap.add_argument("--passes", type=int, default=1, help="replays of all instances (default 1)")
    ap.add_argument("--solvers", default=",".join(DEFAULT_FORMS),
                    help="forms to measure, comma-separated (default: all)")
    ap.add_argument("--json", default=None, metavar="PATH", help="write the result as JSON here")
    args = ap.parse_args(argv)
    over = () if args.duration_s is None else (f"run.duration_s={args.duration_s!r}",)
    forms = [f.strip() for f in args.solvers.split(",") if f.strip()]
    rec, band = record(Path(args.scenario), over, args.plant)
    inst = rec.instances
    lo, hi = band if band else (-np.inf, np.inf)
    n_band = sum(1 for *_, pmax, pmin in inst if pmax >= hi - 1e-3 or pmin <= lo + 1e-3)
    n_slack = sum(1 for _, _, s, *_ in inst if s > 1e-9)
    res = measure(rec, forms, args.passes)
    print(f"QP solvers on {len(inst)} QP instances of {Path(args.scenario).name} (band row active on "
          f"{n_band}, slack > 0 on {n_slack}); {args.passes} pass(es), interleaved, warm starts in run "
          f"order; reference: the polished direct OSQP plans of the run")
    head = (f"{'solver / form':<22}{'median':>9}{'p99':>9}{'max':>9}{'first-move':>12}{'plan':>10}"
            f"{'iter':>11}{'failed':>8}{'stale':>7}")
    print(head)
    print(f"{'':<22}{'per QP [us]':>27}{'error':>12}{'error':>10}{'med/max':>11}")
    print("-" * len(head))
    for f, r in res.items():
        print(f"{f:<22}{r['median_us']:9.0f}{r['p99_us']:9.0f}{r['max_us']:9.0f}"
              f"{r['first_move_err']:12.1e}{r['plan_err']:10.1e}"
              f"{r['iter_median']:7.0f}/{r['iter_max']:<3d}{r['failed']:8d}{r['stale']:7d}")
    result = {"scenario": args.scenario, "instances": len(inst), "band_active": n_band,
              "slack_positive": n_slack, "passes": args.passes, "forms": res}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"\nwritten: {args.json}")
    return result


if __name__ == "__main__":
    main()
