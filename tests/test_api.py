"""The Python API (districtfr.cosim.api, docs/api.md) against what the CLI does with the same input."""
import json

import numpy as np
import pytest

from districtfr.cosim import api
from districtfr.cosim.cli.main import metrics_table
from districtfr.cosim.runs import run_settings
from districtfr.cosim.scenario import ScenarioError, load_scenario


def test_load_takes_a_shipped_name_with_or_without_suffix_and_a_path():
    a = api.load("fig6", set=["run.duration_s=60"])
    b = api.load("fig6.toml", set=["run.duration_s=60"])
    c = load_scenario("scenarios/fig6.toml", ["run.duration_s=60"])
    assert a.source == b.source == c.source and a.run.duration_s == b.run.duration_s == 60
    assert api.load(a) is a
    with pytest.raises(ValueError, match="not to a loaded Scenario"):
        api.load(a, set=["run.duration_s=1"])
    with pytest.raises(ScenarioError) as exc:
        api.load("fig6", set=["run.nope=1", "controller.also_nope=2"])
    assert "nope" in str(exc.value) and "also_nope" in str(exc.value)


def test_a_run_from_python_is_the_run_on_disk_and_its_summary_is_the_cli_table(tmp_path):
    run = api.run("fig6", set=["run.duration_s=60"], out=tmp_path / "r", figures=False)
    assert run.ok and run.status == "complete" and run.run_dir == (tmp_path / "r").resolve()
    assert len(run.trajectory) == 120 and run.figures == []
    again = api.open_run(run.run_dir)
    assert again.status == run.status and again.metrics == json.loads((run.run_dir / "metrics.json").read_text())
    np.testing.assert_array_equal(again.trajectory["p1_kpa"], run.trajectory["p1_kpa"])
    # the summary is the printed table: same labels, same order, same numbers
    table = metrics_table({"r": run.metrics}, run_settings(run.metadata["scenario"])).splitlines()[1:]
    assert len(table) == len(run.summary) > 20
    for line, (label, value) in zip(table, run.summary.items()):
        assert line.startswith(label)
        shown = line[len(label):].strip()
        assert float(shown) == pytest.approx(float(value), abs=10 ** -(len(shown.split(".")[-1]) if "." in shown
                                                                    else 0) * 0.51)
    sites = run.sites_kpa()
    assert list(sites.columns) == ["p1", "p2"] and sites.index.name == "t_s"
    assert sites["p1"].max() == pytest.approx(run.metrics["p1_max_kpa"])   # the table's number is the data's


def test_plant_fmu_measured_from_python_matches_the_cli_setting(tmp_path):
    run = api.run("fig6", set=["run.duration_s=-170"], out=tmp_path / "m", plant="fmu-measured", figures=False)
    assert run.ok
    sc = run.metadata["scenario"]
    assert sc["plant"]["fmu"].endswith("TwoSiteDHCMeasured.fmu") and sc["controller"]["estimator"] == "ekf"
    assert run.trajectory["V1"].isna().all() and run.trajectory["p1_kpa"].notna().all()
