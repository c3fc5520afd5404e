"""The robustness report: the proposed controller on a plant that is not its model.

A matrix of cases — each a true plant that differs from the controller's nominal model (parameter
errors of ±10 % or ±20 %, a heat-demand step at mid-run, sensor noise, all at once in two sign
combinations) — is run on a base scenario (the paper's Fig. 6 case, 40 min; or a 24-h RegD day)
with the state estimator and offset-free targets (``estimator = "ekf"``), with the controller that
knows the plant (``known``, below: each case's perfect-model run) and with the paper's full-state
assumption (``estimator = "perfect"``, nominal model). Each EKF cell is marked met/missed against:

* ``band``: no site's TRUE pressure (nor their mean) leaves the band by more than 0.5 kPa (the supply
  contract is per site: judging the mean alone called "met" runs with a site 1.3 kPa out for 342 s);
* ``offset``: when the band is not active, the mean y1 tracking error is at most 0.02 MW (steps at
  t ≥ 0 whose true pressure is ≥ 2 kPa inside the band and whose soft-band slack is zero); "not
  judged" over fewer than :data:`MIN_INACTIVE_STEPS` such steps (a run too short to tell);
* ``fallbacks``: no nominal restart and no step without a solved QP;
* ``pjm``: the PJM composite at most 0.03 below the perfect-model run's: the cell's own ``known``
  run (below) when it ran, else the full-state run on the nominal plant (``pjm_reference_run``
  says which); ``pjm_vs_nominal`` judges against the nominal full-state run in every cell.

Beside them, with ``known`` among the estimators: each case once more with the full state AND the
true plant's parameters as the controller's model (``[model]`` = ``[plant.params]``, and a mid-run
change told to the model when the plant takes it, ``[disturbances] told = true``) — what the same
controller achieves on that plant when it knows it. Its PJM is ``pjm_known``, the reference of
``pjm``: a plant whose physics regulate worse (e.g. a lower turbine gain burns more fuel, hence
moves more heat, per MW of regulation, and the pressure band binds more often) lowers both, and
only a gap between them is the estimator's. ``band_active`` is the fraction of steps (t ≥ 0)
whose plan touches the backed-off band.

The case parameters are computed from the base scenario's nominal model, never typed in.
Writes ``robustness.csv`` and ``robustness.png`` in the output directory, one run directory per
cell under ``runs/``, and prints the table.
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the return annotation only
    import pandas as pd

BAND_TOL_KPA = 0.5
OFFSET_TOL_MW = 0.02
#: the offset is a mean over band-inactive steps; over fewer than this many (20 min) it measures the
#: signal's short-term trend and the estimator's start, not an offset: "not judged" (too short)
MIN_INACTIVE_STEPS = 600
PJM_TOL = 0.03
#: a step counts as "band inactive" when the true pressure is at least this far inside [kPa]
INACTIVE_MARGIN_KPA = 2.0

#: seeds of the matrix's random draws of all parameters
RANDOM_SEEDS = (1, 2, 3, 4, 5)

NOISE_PRESSURE_KPA = 1.0
NOISE_REL = 0.005
_PRESSURES = ("p1_kpa", "p2_kpa", "pressure_kpa")
_POWERS_FLOWS = ("y1_mw", "pe1_mw", "pe2_mw", "fuel1_pu", "fuel2_pu", "steam_velocity_mps", "y2_mjps")


def noise_overrides(seed: int = 1) -> list[str]:
    """Sensor noise of the matrix: 1 kPa on the pressures, 0.5 % on powers and flows."""
    out = [f"sensors.seed={seed}"]
    out += [f"sensors.{s}.std={NOISE_PRESSURE_KPA}" for s in _PRESSURES]
    out += [f"sensors.{s}.rel_std={NOISE_REL}" for s in _POWERS_FLOWS]
    return out


def _scaled(P, names, factor) -> list[str]:
    return [f"plant.params.{n}={getattr(P, n) * factor!r}" for n in names]


def cases(mid_run_s: float, params) -> dict[str, list[str]]:
    """Case name -> scenario overrides (the true plant, disturbances, sensors); ``params`` the nominal
    parameters the changes are relative to (the base scenario's plant model's)."""
    heat_step = [f'disturbances.events=[{{param="Q_L2", t_s={mid_run_s!r}, scale=1.1}}]']
    groups = {"k_e": (("k_e1", "k_e2"), 0.10), "k_h1": (("k_h1",), 0.10), "k_h2": (("k_h2",), 0.10),
              "Q_L1": (("Q_L1",), 0.10), "Q_L2": (("Q_L2",), 0.10), "L": (("L",), 0.20),
              "lam": (("lam",), 0.20), "d": (("d",), 0.20), "e": (("e1", "e2"), 0.20)}
    out: dict[str, list[str]] = {"nominal": []}
    for g, (names, frac) in groups.items():
        for sign, tag in ((1, "+"), (-1, "-")):
            out[f"{g} {tag}{int(frac * 100)}%"] = _scaled(params, names, 1 + sign * frac)
    out["Q_L2 step +10% mid-run"] = heat_step
    out["noise 1 kPa, 0.5%"] = noise_overrides()
    for tag, sign in (("all +", 1), ("all -", -1)):
        ov = []
        for names, frac in groups.values():
            ov += _scaled(params, names, 1 + sign * frac)
        out[tag] = ov + heat_step + noise_overrides()
    # seeded random draws: every parameter of the groups off by up to its range, independently
    for seed in RANDOM_SEEDS:
        rng = np.random.default_rng(seed)
        ov = []
        for names, frac in groups.values():
            for n in names:
                ov += _scaled(params, (n,), 1 + float(rng.uniform(-frac, frac)))
        out[f"random draw {seed}"] = ov + noise_overrides(seed)
    # untold heat-demand steps of either sign, with the noise
    for scale, tag in ((1.2, "+20%"), (0.8, "-20%")):
        out[f"Q_L2 step {tag} untold, noise"] = [
            f'disturbances.events=[{{param="Q_L2", t_s={mid_run_s!r}, scale={scale}}}]'] + noise_overrides()
    # each fault class on each site's pressure sensor, from mid-run, with the noise
    for s in ("p1_kpa", "p2_kpa"):
        for fault, ov in (("bias +3 kPa", [f"sensors.{s}.fault_bias=3.0"]),
                          ("stuck", [f"sensors.{s}.fault_stuck=true"]),
                          ("dropout", [f"sensors.{s}.fault_dropout=true"])):
            out[f"{s.split('_')[0]} {fault}"] = noise_overrides() + ov + [f"sensors.{s}.fault_t_s={mid_run_s!r}"]
    return out


def _cell_metrics(traj, metrics: dict, band) -> dict:
    t = traj["t_s"].to_numpy(float)
    p = traj["pressure_kpa"].to_numpy(float)
    e = (traj["y1_mw"] - traj["y1_ref_mw"]).to_numpy(float)
    slack = traj.get("info_slack_kpa")
    slack = np.zeros(len(traj)) if slack is None else np.nan_to_num(slack.to_numpy(float), nan=0.0)
    inactive = (t >= 0) & (p >= band[0] + INACTIVE_MARGIN_KPA) & (p <= band[1] - INACTIVE_MARGIN_KPA) \
        & (slack <= 1e-9)
    reason = traj["reason"].astype(str) if "reason" in traj else traj["status"].astype(str)
    # the plan touches the backed-off band (within 0.05 kPa): the band limits the regulation there
    active = math.nan
    if "info_pred_pressure_min_kpa" in traj:
        bo = traj["info_backoff_now_kpa"].to_numpy(float) if "info_backoff_now_kpa" in traj else 0.0
        lo = np.nan_to_num(traj["info_pred_pressure_min_kpa"].to_numpy(float), nan=np.inf)
        hi = np.nan_to_num(traj["info_pred_pressure_max_kpa"].to_numpy(float), nan=-np.inf)
        on = (lo <= band[0] + bo + 0.05) | (hi >= band[1] - bo - 0.05)
        active = float(on[t >= 0].mean()) if (t >= 0).any() else math.nan
    return {
        "band_excursion_kpa": max(float(metrics.get("pressure_max_excursion_kpa", math.nan)),
                                  float(metrics.get("site_pressure_max_excursion_kpa", 0.0))),
        "outside_band_s": max([float(metrics.get("pressure_outside_band_time_s", math.nan))]
                              + [float(v) for k, v in metrics.items()
                                 if k.endswith("_outside_band_time_s") and k != "pressure_outside_band_time_s"]),
        "y1_offset_mw": float(np.mean(e[inactive])) if inactive.any() else math.nan,
        "inactive_steps": int(inactive.sum()),
        "y1_rms_mw": float(metrics.get("y1_err_rms_mw", math.nan)),
        "band_active": active,
        "restarts": int((reason == "nominal_restart").sum()),
        "no_qp_steps": int(reason.isin(["nominal_irregular", "solver_failed", "stale", "input_nonfinite"]).sum()),
        "pjm_composite": float(metrics.get("pjm_composite", math.nan)),
        "pjm_accuracy": float(metrics.get("pjm_accuracy", math.nan)),
        "pjm_delay": float(metrics.get("pjm_delay", math.nan)),
        "pjm_precision": float(metrics.get("pjm_precision", math.nan)),
        "est_time_median_us": float(np.nanmedian(traj["info_t_est_s"]) * 1e6) if "info_t_est_s" in traj else math.nan,
        "decide_median_ms": float(np.median(traj["decide_time_s"]) * 1e3),
    }


def judge(row: dict, pjm_ref: float) -> dict:
    """met / missed of one cell against the four criteria (module docstring); "not judged" where
    the run gives nothing to judge on (no band-inactive step, no PJM score: too short). Not "n/a",
    which pandas reads back as NaN."""
    off = row["y1_offset_mw"]
    return {
        "band": "met" if row["band_excursion_kpa"] <= BAND_TOL_KPA else "missed",
        "offset": ("not judged" if not math.isfinite(off) or row.get("inactive_steps", MIN_INACTIVE_STEPS)
                   < MIN_INACTIVE_STEPS else "met" if abs(off) <= OFFSET_TOL_MW else "missed"),
        "fallbacks": "met" if row["restarts"] == 0 and row["no_qp_steps"] == 0 else "missed",
        # "within 0.03 of the perfect-model run": not worse by more than that (a better score is met);
        # a run too short for a PJM score (or without its reference) cannot be judged on it
        "pjm": ("not judged" if not (math.isfinite(row["pjm_composite"]) and math.isfinite(pjm_ref)) else
                "met" if row["pjm_composite"] >= pjm_ref - PJM_TOL else "missed"),
    }


def summary(df) -> tuple[int, int, list[str]]:
    """(EKF cells meeting every criterion, EKF cells, names of those missing one)."""
    ekf = df[df.estimator == "ekf"]
    crit = ["band", "offset", "fallbacks", "pjm"]
    missed = [str(c) for c, *marks in zip(ekf.case, *(ekf[k] for k in crit)) if "missed" in marks]
    return len(ekf) - len(missed), len(ekf), missed


#: ``--plant`` choices: the Python model, the FMU exposing its state, the FMU exposing only its
#: inputs and measured outputs (``fmus/TwoSiteDHCMeasured.fmu``, built on demand)
PLANTS = ("python", "fmu", "fmu-measured")


def plant_overrides(plant: str, estimator: str) -> list[str]:
    """Scenario overrides choosing the plant of a cell. With ``fmu-measured`` the full-state
    cells (``perfect``, which must read the state) run the same plant through the FMU that exposes
    it — the closed loop through either FMU is the same, bit for bit."""
    if plant not in PLANTS:
        raise ValueError(f"plant {plant!r}: choose from {', '.join(PLANTS)}")
    if plant == "fmu-measured":
        return ["plant.kind=fmu"] + (["plant.fmu=fmus/TwoSiteDHCMeasured.fmu"] if estimator != "perfect" else [])
    return [f"plant.kind={plant}"]


def _order(table, only) -> list[str]:
    """The cells' run order: that of ``only`` where given (unknown names are refused), else the
    table's (the sweep engine starts the cells in this order)."""
    if only is None:
        return list(table)
    unknown = [n for n in only if n not in table]
    if unknown:
        raise ValueError(f"unknown case(s) {', '.join(map(repr, unknown))}; cases: {', '.join(table)}")
    return list(dict.fromkeys(only))


#: what a cell's "estimator" column can say: the EKF, the full-state assumption on the nominal
#: model, the full state with the true plant's parameters as the model
ESTIMATORS = ("ekf", "perfect", "known")


def known_model_overrides(case_overrides) -> list[str]:
    """The case's true plant parameters as the controller's model (``plant.params.X`` → ``model.X``)."""
    return [o.replace("plant.params.", "model.", 1) for o in case_overrides if o.startswith("plant.params.")]


def cell_overrides(est: str, case_overrides, plant: str) -> list[str]:
    """The scenario overrides of one cell: plant, estimator, the case (and for ``known`` its model)."""
    if est not in ESTIMATORS:
        raise ValueError(f"estimator {est!r}: choose from {', '.join(ESTIMATORS)}")
    if est == "known":
        told = ["disturbances.told=true"] if any(o.startswith("disturbances.") for o in case_overrides) else []
        return [*plant_overrides(plant, "perfect"), "controller.estimator=perfect", *case_overrides,
                *known_model_overrides(case_overrides), *told]
    return [*plant_overrides(plant, est), f"controller.estimator={est}", *case_overrides]


def _names(est: str, table, only, reference_only: bool) -> list[str]:
    """The cases run with estimator ``est``; ``reference_only``: the full-state run on the nominal
    case only (the PJM reference), whatever ``only`` says."""
    if est == "perfect" and reference_only:
        return ["nominal"]
    return _order(table, only)


def run_matrix(base: str | Path, out_dir: Path, *, extra_overrides=(), estimators=("ekf", "perfect"),
               only=None, plant: str = "python", progress=print,
               reference_only: bool = False) -> "pd.DataFrame":
    """Run every case × estimator of :func:`cases` on scenario ``base``; returns the table.
    ``reference_only``: the perfect-state estimator on the nominal case only (the PJM reference)."""
    import pandas as pd

    from districtfr.cosim.loop.recording import load_run
    from districtfr.cosim.runs import run_scenario
    from districtfr.cosim.scenario import load_scenario

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sc0 = load_scenario(base, list(extra_overrides))
    n_steps = sc0.n_steps(sc0.market.load_signal(sc0.signal.file, column=sc0.signal.column))
    t_end = sc0.run.t_start_s + n_steps * sc0.run.ts_s
    mid = max(0.0, round(t_end / 2.0 / sc0.run.ts_s) * sc0.run.ts_s)   # mid-way through t >= 0
    rows = []
    table = cases(mid, sc0.plant_model.make_params())
    band = sc0.constraints.pressure_band_kpa or sc0.plant_model.operating_point.band_kpa
    for est in estimators:
        for name in _names(est, table, only, reference_only):
            ov = [*extra_overrides, *cell_overrides(est, table[name], plant)]
            sc = dataclasses.replace(load_scenario(base, ov), figure=None)
            slug = f"{est}_" + "".join(c if c.isalnum() else {"+": "p", "-": "m"}.get(c, "_") for c in name)
            run_dir = out_dir / "runs" / slug
            if run_dir.exists():
                import shutil
                shutil.rmtree(run_dir)
            t0 = time.perf_counter()
            res = run_scenario(sc, run_dir=run_dir, figures=False)
            traj = load_run(res.run_dir)[0]
            row = {"case": name, "estimator": est, "status": res.status,
                   **_cell_metrics(traj, res.metrics, band), "wall_s": time.perf_counter() - t0}
            rows.append(row)
            progress(f"  {est:8s} {name:26s} band {row['band_excursion_kpa']:.3f} kPa, offset "
                     f"{row['y1_offset_mw']:+.4f} MW, restarts {row['restarts']}, no-QP "
                     f"{row['no_qp_steps']}, PJM {row['pjm_composite']:.3f} ({row['wall_s']:.0f} s)")
    return _finish(pd.DataFrame(rows), out_dir)


def run_matrix_sweep(base: str | Path, out_dir: Path, *, workers: int = 2, extra_overrides=(),
                     estimators=("ekf", "perfect"), only=None, progress=print,
                     reference_only: bool = False, plant: str = "python"):
    """:func:`run_matrix` on the Dask sweep engine (``districtfr.cosim.studies.sweep``), ``workers`` local processes;
    the cells' run directories are kept (``trajectories = true``) and judged as in run_matrix."""
    import pandas as pd

    from districtfr.cosim.loop.recording import load_run
    from districtfr.cosim.scenario import _parse_value, load_scenario
    from districtfr.cosim.studies.sweep import SweepProgress, parse_study, run_sweep

    out_dir = Path(out_dir)
    sc0 = load_scenario(base, list(extra_overrides))
    n_steps = sc0.n_steps(sc0.market.load_signal(sc0.signal.file, column=sc0.signal.column))
    t_end = sc0.run.t_start_s + n_steps * sc0.run.ts_s
    table = cases(max(0.0, round(t_end / 2.0 / sc0.run.ts_s) * sc0.run.ts_s), sc0.plant_model.make_params())
    band = sc0.constraints.pressure_band_kpa or sc0.plant_model.operating_point.band_kpa
    labels, entries = [], []
    for est in estimators:
        for name in _names(est, table, only, reference_only):
            e = {}
            for item in cell_overrides(est, table[name], plant):
                k, v = item.split("=", 1)
                e[k.strip()] = _parse_value(v.strip())
            labels.append((name, est))
            entries.append(e)
    study = parse_study({"name": "robustness", "base": str(Path(base).resolve()),
                         "set": list(extra_overrides), "trajectories": True, "cases": entries})
    import sys
    res = run_sweep(study, out_dir / "sweep", workers=workers, progress=SweepProgress(sys.stderr))
    by_index = {int(r["case_index"]): r for r in res.results.to_dict("records")}
    # the study keeps once the cells resolving to one scenario (the full-state nominal run is the
    # nominal plant's known-model run): each label finds its case by its entry's position
    case_of = {pos: c for c in study.cases for pos in c.sources}
    rows = []
    for pos, est in enumerate(labels):
        case = case_of[pos]
        r = by_index.get(int(case.index))
        if r is None or r.get("status") == "failed":
            progress(f"  {est[1]:8s} {est[0]:26s} FAILED: {None if r is None else r.get('error')}")
            continue
        traj = load_run(out_dir / "sweep" / "runs" / case.id)[0]
        rows.append({"case": est[0], "estimator": est[1], "status": r["status"],
                     **_cell_metrics(traj, r, band), "wall_s": float(r.get("wall_s", math.nan))})
    return _finish(pd.DataFrame(rows), out_dir)


def _finish(df, out_dir: Path):
    """Judge every cell (module docstring) and write ``robustness.csv``. PJM reference of a cell:
    its own perfect-model run (``known`` of the same case) when that ran, else the full-state run
    on the nominal plant; ``pjm_vs_nominal`` judges every cell against the latter as well."""
    ref = df[(df.case == "nominal") & (df.estimator == "perfect")]
    if not len(ref):
        ref = df[(df.case == "nominal") & (df.estimator == "known")]   # the same scenario
    pjm_nominal = float(ref.pjm_composite.iloc[0]) if len(ref) else math.nan
    known = dict(zip(df.case[df.estimator == "known"], df.pjm_composite[df.estimator == "known"]))
    df["pjm_known"] = [known.get(c, math.nan) for c in df.case]
    own = [e != "known" and c in known for e, c in zip(df.estimator, df.case)]
    df["pjm_reference"] = [k if o else pjm_nominal for k, o in zip(df.pjm_known, own)]
    df["pjm_reference_run"] = ["known" if o else "nominal full state" for o in own]
    marks = [judge(r, r["pjm_reference"]) for r in df.to_dict("records")]
    for k in ("band", "offset", "fallbacks", "pjm"):
        df[k] = [m[k] for m in marks]
    df["pjm_nominal"] = pjm_nominal
    df["pjm_vs_nominal"] = [judge(r, pjm_nominal)["pjm"] for r in df.to_dict("records")]
    df.to_csv(out_dir / "robustness.csv", index=False)
    return df


def format_table(df) -> str:
    cols = ["case", "estimator", "band_excursion_kpa", "y1_offset_mw", "restarts", "no_qp_steps",
            "pjm_composite", "y1_rms_mw", "band_active", "pjm_reference", "band", "offset", "fallbacks",
            "pjm", "pjm_vs_nominal"]
    head = (f"{'case':26s} {'est':8s} {'band exc':>9s} {'y1 off':>8s} {'rst':>4s} {'noQP':>5s} "
            f"{'PJM':>6s} {'y1 RMS':>6s} {'active':>6s} {'ref':>6s}  band   offset fallbk pjm    vs nominal")
    lines = [head, "-" * len(head)]
    for r in df.reindex(columns=cols).to_dict("records"):
        lines.append(f"{r['case']:26s} {r['estimator']:8s} {r['band_excursion_kpa']:9.3f} "
                     f"{r['y1_offset_mw']:+8.4f} {r['restarts']:4d} {r['no_qp_steps']:5d} "
                     f"{r['pjm_composite']:6.3f} {r['y1_rms_mw']:6.3f} {r['band_active']:6.3f} "
                     f"{r['pjm_reference']:6.3f}  {r['band']:6s} {r['offset']:6s} {r['fallbacks']:6s} "
                     f"{r['pjm']:6s} {r['pjm_vs_nominal']}")
    return "\n".join(lines)


def plot(df, path: Path, title: str):
    """One figure: per case, the band excursion, |y1 offset| and PJM composite of both estimators,
    with the criteria as dashed lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(df.case))
    x = np.arange(len(names))
    fig, axes = plt.subplots(3, 1, figsize=(12, 8.5), sharex=True)
    specs = [("band_excursion_kpa", "band excursion [kPa]", BAND_TOL_KPA),
             ("y1_offset_mw", "|y1 offset|, band inactive [MW]", OFFSET_TOL_MW),
             ("pjm_composite", "PJM composite", None)]
    ests = list(dict.fromkeys(df.estimator))
    w = 0.8 / max(1, len(ests))
    for ax, (col, label, tol) in zip(axes, specs):
        for i, est in enumerate(ests):
            sub = df[df.estimator == est].set_index("case").reindex(names)
            vals = sub[col].to_numpy(float)
            if col == "y1_offset_mw":
                vals = np.abs(vals)
            ax.bar(x + (i - (len(ests) - 1) / 2) * w, vals, w, label=f"estimator = {est}")
        if tol is not None:
            ax.axhline(tol, ls="--", color="k", lw=1, label="criterion")
        if col == "pjm_composite" and len(df):
            # each case's threshold: its perfect-model run (own known run, else nominal) − 0.03
            ekf = df[df.estimator == ests[0]].set_index("case").reindex(names)
            thr = ekf.pjm_reference.to_numpy(float) - PJM_TOL
            ax.step(np.r_[x - 0.5, x[-1] + 0.5], np.r_[thr, thr[-1]], where="post", ls="--",
                    color="k", lw=1, label="perfect-model run − 0.03")
        if col != "pjm_composite":
            ax.set_yscale("symlog", linthresh=tol / 10)
        else:
            # a short run has no PJM score (NaN): fall back to a fixed axis
            vals = [v for v in df[col].to_numpy(float).tolist()
                    + (df.pjm_reference.to_numpy(float) - PJM_TOL).tolist()
                    if math.isfinite(v)] if len(df) else []
            lo = min(vals) if vals else 0.5
            ax.set_ylim(max(0.0, lo - 0.05), 1.0)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(loc="upper left", fontsize=8, ncol=3)
    axes[-1].set_xticks(x, names, rotation=40, ha="right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
