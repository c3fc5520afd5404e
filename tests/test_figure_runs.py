"""Scenario ``[figure]`` sections: the paper's overlay figures of several runs."""
from pathlib import Path

import pandas as pd
import pytest

from districtfr.core.paths import REPO
from districtfr.cosim.cli.main import main
from districtfr.cosim.loop.recording import load_run
from districtfr.cosim.scenario import ScenarioError, load_scenario

SCENARIOS = REPO / "scenarios"


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


#: an open-loop scenario on the Python plant; the tests add its [run] and [figure] parts
OPEN_LOOP = """
[plant]
kind = "python"
[signal]
file = "regd_paper_40min_2s.csv"
[controller]
type = "feedforward"
"""


def test_paper_scenarios_declare_their_figures():
    """Figs. 5/4, 6, 7, 8–9 overlay the runs the paper overlays, in the paper's colour order."""
    f6 = load_scenario(SCENARIOS / "fig6.toml").figure
    assert [r.is_main for r in f6.runs] == [False, True]
    assert f6.runs[0].overrides == ("constraints.pressure_band_kpa=false",)
    f8 = load_scenario(SCENARIOS / "fig8_u1limit.toml").figure
    assert f8.runs[0].scenario.name == "fig8_nolimit.toml" and f8.runs[1].is_main
    f7 = load_scenario(SCENARIOS / "fig7_y2weight.toml").figure
    assert [r.scenario.name if r.scenario else None for r in f7.runs] == [
        "fig7_y1weight.toml", "fig6.toml", None]
    f5 = load_scenario(SCENARIOS / "fig5.toml").figure
    assert f5.runs[0].scenario.name == "fig4_nmpc.toml"


def test_figure_section_problems_are_listed_together(tmp_path):
    p = write(tmp_path, """
[controller]
type = "feedforward"
[figure]
colour = "red"
[[figure.runs]]
scenario = "no_such_file.toml"
set = "run.duration_s=10"
[[figure.runs]]
label = "a"
bogus = 1
""")
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    text = str(e.value)
    for part in ("figure.colour", "figure.runs[0].label", "figure.runs[0].scenario", "no_such_file.toml",
                 "figure.runs[0].set", "figure.runs[1].bogus"):
        assert part in text, part


def test_cli_runs_the_figure_runs_and_draws_the_paper_figure(tmp_path, capsys):
    """A shortened Fig. 6 with the open-loop law: the override of the run length reaches the other
    run, which differs from the main one only by its override (no pressure band), so with an
    open-loop controller both trajectories must be identical — an oracle for the bookkeeping."""
    p = write(tmp_path, OPEN_LOOP + """
[run]
duration_s = 2400.0
[figure]
title = "test figure"
[[figure.runs]]
label = "without band"
set = ["constraints.pressure_band_kpa=false"]
[[figure.runs]]
label = "with band"
""")
    out = tmp_path / "run"
    rc = main(["run", str(p), "--out", str(out), "--quiet", "--set", "run.duration_s=20",
               "--set", "controller.gain=0.6"])
    assert rc == 0
    main_traj, _ = load_run(out)
    other_traj, meta = load_run(out / "figure_runs" / "without_band")
    assert len(main_traj) == len(other_traj) == 100
    assert meta["scenario"]["constraints"]["pressure_band_kpa"] is False
    assert meta["scenario"]["controller"]["gain"] == 0.6  # a variant takes every override
    pd.testing.assert_series_equal(main_traj["y1_mw"], other_traj["y1_mw"])
    for stem in ("paper", "paper_portrait"):
        for ext in ("png", "pdf"):
            assert (out / "figures" / f"{stem}.{ext}").stat().st_size > 1000
    text = capsys.readouterr().out
    assert "without band" in text and "with band" in text and "paper.png" in text


def test_main_only_skips_the_figure_runs(tmp_path):
    p = write(tmp_path, OPEN_LOOP + """
[run]
t_start_s = 0.0
duration_s = 20.0
[[figure.runs]]
label = "other"
set = ["constraints.pressure_band_kpa=false"]
""")
    out = tmp_path / "run"
    assert main(["run", str(p), "--out", str(out), "--quiet", "--main-only"]) == 0
    assert not (out / "figure_runs").exists()
    assert not (out / "figures" / "paper.png").exists()
