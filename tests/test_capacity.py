"""Capacity study: bisection on a monotone toy, PJM settlement on a hand-computed case, feasibility,
study validation, the sweep report's figures, and one real (tiny) capacity run end to end."""
from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from districtfr.cosim.market.pjm import load_prices, revenue
from districtfr.cosim.studies.capacity import (
    bisect_many,
    feasible,
    load_capacity_study,
    parse_capacity_study,
    run_capacity,
)
from districtfr.cosim.studies.sweep import StudyError


def test_bisection_finds_each_threshold_of_a_monotone_toy_in_lockstep():
    truth = {"a": 1.37, "b": 2.905, "low": 0.2, "top": 9.0}
    batches = []

    def evaluate(points):
        batches.append(len(points))
        return {(k, x): x <= truth[k] for k, x in points}

    tol = 1e-3
    res = bisect_many(truth, 0.5, 4.0, tol, evaluate)
    for k in ("a", "b"):
        r = res[k]
        assert r["capacity"] <= truth[k] < r["capacity"] + tol      # the largest feasible point, within tol
        assert r["hi"] - r["lo"] <= tol and not r["at_bracket_top"]
        # every evaluation agrees with the oracle
        assert all(ok == (x <= truth[k]) for x, ok in r["evaluations"])
    n_rounds = math.ceil(math.log2(3.5 / tol))
    assert res["low"]["capacity"] == 0.0 and res["low"]["evaluations"][-1] == (0.5, False)  # infeasible at lo
    assert res["top"]["capacity"] == 4.0 and res["top"]["at_bracket_top"]                 # feasible at hi
    assert res["top"]["evaluations"][-1] == (4.0, True)
    # one midpoint per key per round, all keys at once; then only the ends still unknown: lo of
    # "low" (no feasible midpoint) and hi of "top" (no infeasible one), never an end of "a" or "b"
    assert batches == [4] * n_rounds + [2]
    for k in ("a", "b"):
        assert not {0.5, 4.0} & {x for x, _ in res[k]["evaluations"]}


def test_bisection_of_an_interrupted_study_keeps_what_was_learnt():
    """A point without a verdict (its runs not in the journal) stops that key only: unresolved, with
    the bracket of the points answered before; the other keys go on to their answer."""
    truth = {"a": 1.37, "b": 2.905}
    asked = []

    def evaluate(points):
        asked.append(points)
        return {(k, x): (None if k == "b" and len(asked) == 2 else x <= truth[k]) for k, x in points}

    res = bisect_many(truth, 0.5, 4.0, 0.1, evaluate)
    assert res["a"]["resolved"] and res["a"]["capacity"] <= 1.37 < res["a"]["capacity"] + 0.1
    b = res["b"]
    assert not b["resolved"] and b["evaluations"] == [(2.25, True)]
    assert (b["lo"], b["hi"], b["capacity"]) == (2.25, 4.0, 2.25)
    assert all(k == "a" for batch in asked[2:] for k, _ in batch)


def test_revenue_by_pjm_settlement_on_a_hand_computed_case(tmp_path):
    p = tmp_path / "prices.csv"
    p.write_text("hour,capability_usd_per_mwh,performance_usd_per_mwh,mileage_ratio\n"
                 "0,10,2,3\n1,20,3,4\n")
    prices = load_prices(p)
    # A = 2 MW; hour 0: 2·0.9·10 = 18 and 2·0.9·3·2 = 10.8; hour 1: 2·0.8·20 = 32 and 2·0.8·4·3 = 19.2
    r = revenue(2.0, [0.9, 0.8], prices)
    assert r["capability_usd"] == pytest.approx(50.0)
    assert r["performance_usd"] == pytest.approx(30.0)
    assert r["total_usd"] == pytest.approx(80.0) and r["unpriced_hours"] == 0
    # an hour without a price earns nothing and is counted
    r = revenue(2.0, [0.9, 0.8, 1.0], prices, hours=[0, 1, 2])
    assert r["total_usd"] == pytest.approx(80.0) and r["unpriced_hours"] == 1
    bad = tmp_path / "bad.csv"
    bad.write_text("hour,capability_usd_per_mwh\n0,1\n")
    with pytest.raises(ValueError, match="missing column"):
        load_prices(bad)


def test_feasibility_rules():
    ok = {"status": "complete", "site_pressure_max_excursion_kpa": 0.4, "y2_reversal_time_s": 0.0,
          "pjm_composite": 0.8}
    assert feasible(ok, min_score=0.75, band_tolerance_kpa=0.5) == (True, "ok")
    for change, word in (({"site_pressure_max_excursion_kpa": 0.6}, "site pressure"),
                         ({"y2_reversal_time_s": 2.0}, "reversed"), ({"pjm_composite": 0.74}, "PJM"),
                         ({"status": "failed", "error": "boom"}, "boom")):
        flag, why = feasible(ok | change, min_score=0.75, band_tolerance_kpa=0.5)
        assert not flag and word in why


def test_capacity_study_validation_lists_every_problem(tmp_path):
    with pytest.raises(StudyError) as ei:
        parse_capacity_study({"days": [], "amplitude_mw": [3.0, 1.0], "min_score": 2, "colour": 1,
                              "formulations": [{"label": "x", "scenario": "nope.toml", "bad": 1}]},
                             source=tmp_path / "c.toml")
    text = "\n".join(ei.value.problems)
    for part in ("colour: unknown key", "days: must be a non-empty list", "amplitude_mw: must be increasing",
                 "min_score: must be ≤ 1", "formulations[0].bad: unknown key",
                 "formulations[0].scenario: 'nope.toml' not found"):
        assert part in text, text
    # a bad day is found through the scenario validation, with its path
    with pytest.raises(StudyError, match="signal.file"):
        parse_capacity_study({"days": ["no_such_day.csv"], "formulations": [
            {"label": "paper", "scenario": "fig6.toml"}]}, source=tmp_path / "c.toml")


@pytest.mark.slow
def test_capacity_end_to_end_on_a_tiny_study(tmp_path):
    """Two 6-min slices of the paper's signal, two heat levels, the Fig. 6 formulation, a score
    threshold that binds: the capacity found is feasible on both days and the next bracket end is
    not; the table, the runs and the figure are written; the revenue follows the hourly scores."""
    (tmp_path / "prices.csv").write_text(
        "hour,capability_usd_per_mwh,performance_usd_per_mwh,mileage_ratio\n0,10,2,3\n")
    study = tmp_path / "cap.toml"
    sig = "regd_paper_40min_2s.csv"
    study.write_text(f"""
days = ["{sig}", "regd_alt_40min_2s.csv"]
heat_levels = [0.9, 1.1]
amplitude_mw = [1.0, 5.0]
tolerance_mw = 2.0
min_score = 0.5
set = ["run.t_start_s=0", "run.duration_s=360"]
prices = "prices.csv"
[[formulations]]
label = "paper"
scenario = "fig6.toml"
""")
    st = load_capacity_study(study)
    res = run_capacity(st, tmp_path / "out", workers=2, log=lambda s: None)
    t = res.table
    assert len(t) == 2 and set(t["heat_level"]) == {0.9, 1.1}
    runs = res.runs
    for _, row in t.iterrows():
        cap = row["capacity_mw"]
        at = runs[(runs["heat_level"] == row["heat_level"]) & (runs["amplitude_mw"] == cap)]
        assert len(at) == 2 and at["feasible"].all()         # feasible on both days at the capacity
        if not row["at_bracket_top"]:
            above = runs[(runs["heat_level"] == row["heat_level"]) & (runs["amplitude_mw"] > cap)]
            assert (~above.groupby("amplitude_mw")["feasible"].all()).all()
        # revenue: A · s_0 · (10 + 3·2) per day, averaged over the days
        s0 = [json.loads(v)[0] for v in at["pjm_hourly_composite"]]
        assert row["total_usd_per_day"] == pytest.approx(cap * 16.0 * sum(s0) / 2)
    # heat demand scaled together at each level
    q = runs.groupby("heat_level")[["plant.params.Q_L1", "plant.params.Q_L2"]].first()
    from districtfr.models.twosite.params import TwoSiteParams
    P = TwoSiteParams()
    assert q.loc[1.1, "plant.params.Q_L1"] == pytest.approx(1.1 * P.Q_L1)
    assert q.loc[0.9, "plant.params.Q_L2"] == pytest.approx(0.9 * P.Q_L2)
    # ... and the controller's model knows it
    m = runs.groupby("heat_level")[["model.Q_L1", "model.Q_L2"]].first()
    assert m.loc[1.1, "model.Q_L1"] == pytest.approx(1.1 * P.Q_L1)
    assert m.loc[0.9, "model.Q_L2"] == pytest.approx(0.9 * P.Q_L2)
    assert (tmp_path / "out" / "capacity.csv").is_file() and res.figure.is_file()
    assert not pd.read_parquet(tmp_path / "out" / "runs.parquet").empty
    assert (t["unpriced_hours"] == 0).all()
    # prices without the hour the runs scored: no credit, and the unpriced hours are counted in the
    # table, capacity.csv and the metadata (read from the journal, nothing run again)
    (tmp_path / "later.csv").write_text(
        "hour,capability_usd_per_mwh,performance_usd_per_mwh,mileage_ratio\n5,10,2,3\n")
    st2 = load_capacity_study(study, prices=tmp_path / "later.csv")
    res2 = run_capacity(st2, tmp_path / "out", journal_only=True, log=lambda s: None)
    assert (res2.table["total_usd_per_day"] == 0).all() and (res2.table["unpriced_hours"] == 2).all()
    assert (pd.read_csv(tmp_path / "out" / "capacity.csv")["unpriced_hours"] == 2).all()
    meta = json.loads((tmp_path / "out" / "metadata.json").read_text())
    assert meta["unpriced_hours"] == 4 and meta["prices"].endswith("later.csv")


def test_sweep_report_draws_heat_map_and_curves(tmp_path, capsys):
    from districtfr.cosim.cli.main import main
    from districtfr.cosim.studies.sweep import CASES_DIR
    d = tmp_path / "sw"
    (d / CASES_DIR).mkdir(parents=True)
    import hashlib
    i = 0
    for a in (1.0, 2.0, 3.0):
        for q in (5.0, 5.5):
            # a journal row as a sweep writes it: keyed by the hash of the scenario it carries
            text = json.dumps({"signal": {"amplitude_mw": a}, "plant": {"params": {"Q_L2": q}}})
            sha = hashlib.sha256(text.encode()).hexdigest()
            row = {"signal.amplitude_mw": a, "plant.params.Q_L2": q, "case_id": sha[:16], "case_index": i,
                   "overrides": json.dumps({"signal.amplitude_mw": a, "plant.params.Q_L2": q}),
                   "status": "complete", "pjm_composite": 0.9 - 0.05 * a + 0.01 * q,
                   "scenario_sha256": sha, "scenario_resolved": text}
            pd.DataFrame([row]).to_parquet(d / CASES_DIR / f"{sha[:16]}.parquet")
            i += 1
    assert main(["report", str(d), "--out", str(tmp_path / "fig")]) == 0
    out = capsys.readouterr().out
    assert "heatmap_pjm_composite.png" in out
    assert (tmp_path / "fig" / "heatmap_pjm_composite.png").is_file()
    assert (tmp_path / "fig" / "curves_pjm_composite_vs_signal_amplitude_mw.png").is_file()
    assert main(["report", str(d), "--metric", "no_such_metric"]) == 2
