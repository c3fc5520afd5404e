"""`cosim robustness`: the case matrix is computed from the model, cells are judged, the command
writes its table and figure (a short run of two cells; the real matrix is a report, not a test)."""
import math

import pandas as pd

from districtfr.cosim.cli.main import main
from districtfr.cosim.studies import robustness as rb
from districtfr.models.twosite.params import TwoSiteParams


def test_cases_are_computed_from_the_nominal_model():
    c = rb.cases(1200.0, TwoSiteParams())
    P = TwoSiteParams()
    # nominal, ±each group, heat step, noise, all ±, 5 random draws, ±20 % untold steps, 3 faults × 2 sites
    assert len(c) == 1 + 9 * 2 + 2 + 2 + 5 + 2 + 6
    draws = [c[f"random draw {s}"] for s in rb.RANDOM_SEEDS]
    assert len({tuple(d) for d in draws}) == 5 and draws[0] == rb.cases(1200.0, TwoSiteParams())["random draw 1"]
    for d in draws:   # each parameter within its group's range of the nominal
        for o in d:
            if o.startswith("plant.params."):
                name, v = o[len("plant.params."):].split("=")
                frac = 0.2 if name in ("L", "lam", "d", "e1", "e2") else 0.1
                assert abs(float(v) / getattr(P, name) - 1) <= frac + 1e-12
    assert "sensors.p2_kpa.fault_stuck=true" in c["p2 stuck"] and "sensors.p2_kpa.fault_t_s=1200.0" in c["p2 stuck"]
    assert f"plant.params.k_e1={P.k_e1 * 1.1!r}" in c["k_e +10%"]
    assert f"plant.params.k_e2={P.k_e2 * 1.1!r}" in c["k_e +10%"]
    assert f"plant.params.d={P.d * 0.8!r}" in c["d -20%"]
    assert any("t_s=1200.0" in o and "Q_L2" in o for o in c["Q_L2 step +10% mid-run"])
    assert "sensors.p1_kpa.std=1.0" in c["noise 1 kPa, 0.5%"] and "sensors.pe1_mw.rel_std=0.005" in c["all -"]


def test_judge_marks_each_criterion():
    row = {"band_excursion_kpa": 0.4, "y1_offset_mw": -0.019, "restarts": 0, "no_qp_steps": 0,
           "pjm_composite": 0.80}
    assert rb.judge(row, 0.82) == {"band": "met", "offset": "met", "fallbacks": "met", "pjm": "met"}
    bad = dict(row, band_excursion_kpa=0.6, y1_offset_mw=0.03, restarts=1, pjm_composite=0.78)
    assert set(rb.judge(bad, 0.82).values()) == {"missed"}
    assert rb.judge(dict(row, y1_offset_mw=math.nan), 0.82)["offset"] == "not judged"
    assert rb.judge(dict(row, pjm_composite=0.90), 0.82)["pjm"] == "met"     # better is not a miss
    assert rb.judge(dict(row, pjm_composite=math.nan), 0.82)["pjm"] == "not judged"  # too short to score
    # an offset over fewer band-inactive steps than MIN_INACTIVE_STEPS is not one to judge
    short = dict(row, y1_offset_mw=0.05, inactive_steps=rb.MIN_INACTIVE_STEPS - 1)
    assert rb.judge(short, 0.82)["offset"] == "not judged"
    assert rb.judge(dict(short, inactive_steps=rb.MIN_INACTIVE_STEPS), 0.82)["offset"] == "missed"


def test_command_writes_table_and_figure(tmp_path, capsys):
    out = tmp_path / "rb"
    rc = main(["robustness", "--case", "nominal", "--case", "Q_L2 +10%", "--set", "run.duration_s=40",
               "--set", "run.t_start_s=-20", "--out", str(out)])
    df = pd.read_csv(out / "robustness.csv")
    met, n, missed = rb.summary(df)
    assert n == 2 and rc == (1 if missed else 0)     # exit 1 when an EKF cell misses a criterion
    assert sorted(zip(df.case, df.estimator)) == sorted(
        [(c, e) for c in ("nominal", "Q_L2 +10%") for e in ("ekf", "known", "perfect")])
    assert set(df.band) <= {"met", "missed"} and (out / "robustness.png").stat().st_size > 1000
    assert list(df.pjm_reference_run[df.estimator == "ekf"]) == ["known", "known"]
    assert set(df.pjm) == {"not judged"}                 # 40 s: no PJM window, nothing to judge it on
    assert set(df.offset) == {"not judged"}              # … nor an offset
    printed = capsys.readouterr().out
    assert "offset not judged in 2" in printed
    assert "Q_L2 +10%" in printed and f"EKF cells meeting every criterion: {met} of 2" in printed
    assert (out / "runs" / "ekf_Q_L2_p10_").is_dir()


def test_reference_only_on_the_measured_only_fmu(tmp_path, fmu_path):
    """--plant fmu-measured: the EKF cells run the FMU that exposes only measured signals, the
    full-state cells (the known-model runs, and the only perfect cell with --reference-only) the FMU
    that exposes its state."""
    import json
    out = tmp_path / "rb"
    rc = main(["robustness", "--case", "nominal", "--case", "Q_L2 +10%", "--reference-only",
               "--plant", "fmu-measured", "--set", "run.duration_s=20", "--set", "run.t_start_s=-10",
               "--out", str(out)])
    df = pd.read_csv(out / "robustness.csv")
    assert rc == (1 if rb.summary(df)[2] else 0)
    assert sorted(zip(df.case, df.estimator)) == sorted(
        [("nominal", "ekf"), ("Q_L2 +10%", "ekf"), ("nominal", "known"), ("Q_L2 +10%", "known"),
         ("nominal", "perfect")])
    fmus = {d.name: json.loads((d / "metadata.json").read_text())["plant"]["fmu"]
            for d in (out / "runs").iterdir()}
    assert fmus["ekf_nominal"].endswith("TwoSiteDHCMeasured.fmu")
    assert fmus["perfect_nominal"].endswith("TwoSiteDHC.fmu")
    assert fmus["known_Q_L2_p10_"].endswith("TwoSiteDHC.fmu")


def test_known_model_cells_give_the_controller_the_true_plant():
    c = rb.cases(600.0, TwoSiteParams())
    ov = rb.cell_overrides("known", c["k_e -10%"], "python")
    P = TwoSiteParams()
    assert "controller.estimator=perfect" in ov and "plant.kind=python" in ov
    assert f"model.k_e1={P.k_e1 * 0.9!r}" in ov and f"plant.params.k_e1={P.k_e1 * 0.9!r}" in ov
    assert not any(o.startswith("model.") for o in rb.cell_overrides("known", c["Q_L2 step +10% mid-run"], "fmu"))
    assert rb.cell_overrides("ekf", c["nominal"], "fmu-measured") == [
        "plant.kind=fmu", "plant.fmu=fmus/TwoSiteDHCMeasured.fmu", "controller.estimator=ekf"]
    df = pd.DataFrame([{"case": "nominal", "estimator": e, "pjm_composite": v, "band_excursion_kpa": 0.0,
                        "y1_offset_mw": 0.0, "restarts": 0, "no_qp_steps": 0}
                       for e, v in (("ekf", 0.70), ("known", 0.72), ("perfect", 0.80))])
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as d:
        out = rb._finish(df, Path(d))
    # each cell against its own known-model run; the known run itself against the nominal reference
    assert list(out.pjm_reference_run) == ["known", "nominal full state", "known"]
    assert list(out.pjm) == ["met", "missed", "met"] and list(out.pjm_vs_nominal) == ["missed", "missed", "met"]
    assert rb.summary(out) == (1, 1, [])
    out.loc[out.estimator == "ekf", "band"] = "missed"
    assert rb.summary(out) == (0, 1, ["nominal"])
    told = rb.cell_overrides("known", c["Q_L2 step +10% mid-run"], "python")
    assert "disturbances.told=true" in told and "disturbances.told=true" not in ov


def test_the_band_criterion_judges_each_site_not_only_the_mean():
    """A run whose mean pressure stays inside while site 1 is 1.3 kPa above the band for 342 s (as
    Fig. 6-formulation runs were) misses the band criterion; the site's numbers are the cell's."""
    import numpy as np
    t = np.arange(-10.0, 1200.0, 2.0)
    traj = pd.DataFrame({"t_s": t, "pressure_kpa": 800.0, "y1_mw": 5.0, "y1_ref_mw": 5.0,
                         "decide_time_s": 1e-3, "status": "OK", "reason": ""})
    metrics = {"pressure_max_excursion_kpa": 0.0, "pressure_outside_band_time_s": 0.0,
               "p1_max_excursion_kpa": 1.3, "p1_outside_band_time_s": 342.0,
               "p2_max_excursion_kpa": 0.0, "p2_outside_band_time_s": 0.0,
               "site_pressure_max_excursion_kpa": 1.3, "pjm_composite": 0.9}
    row = rb._cell_metrics(traj, metrics, (730.0, 830.0))
    assert row["band_excursion_kpa"] == 1.3 and row["outside_band_s"] == 342.0
    assert rb.judge({**row, "restarts": 0, "no_qp_steps": 0}, 0.9)["band"] == "missed"
