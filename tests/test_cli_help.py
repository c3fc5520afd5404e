"""What a new user meets first: help texts, progress lines, messages, where ``cosim report`` writes,
how runs are labelled, scenario and data look-up."""
from __future__ import annotations

import argparse
import io
import logging
import re

import pytest

from districtfr.core.paths import REPO
from districtfr.cosim.cli.main import available_benchmarks, build_parser, main
from districtfr.cosim.loop.progress import ProgressBar
from districtfr.cosim.loop.recording import load_run
from districtfr.cosim.scenario import ScenarioError, find_scenario, load_scenario, scenarios_dir

OPEN_LOOP = str(REPO / "scenarios" / "open_loop.toml")


def _all_help_texts() -> dict[str, str]:
    ap = build_parser()
    texts = {"cosim": ap.format_help()}
    todo = [("cosim", ap)]
    while todo:
        name, p = todo.pop()
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, sp in action.choices.items():
                    texts[f"{name} {sub}"] = sp.format_help()
                    todo.append((f"{name} {sub}", sp))
    return texts


def test_help_texts_list_the_benchmarks_describe_report_and_name_no_issue(capsys):
    texts = _all_help_texts()
    bench = texts["cosim bench"]
    for name in available_benchmarks():
        assert re.search(rf"^\s+{name}\s+\S", bench, flags=re.M), name  # listed with a description
    assert "Score saved runs" in texts["cosim report"] and "comparison-<UTC time>" in texts["cosim report"]
    for name in available_benchmarks():
        with pytest.raises(SystemExit):
            main(["bench", name, "--help"])
        texts[f"cosim bench {name}"] = capsys.readouterr().out
        assert texts[f"cosim bench {name}"].startswith(f"usage: cosim bench {name}"), name
    for name, text in texts.items():
        assert not re.search(r"\bissue \d", text), name
        assert "python -m" not in text, name


def test_progress_names_its_run_and_shows_no_nan_in_the_lead_in():
    out = io.StringIO()
    bar = ProgressBar(out, label="with pressure constraint")
    bar.start(n_steps=20, t0_s=-20.0, ts_s=2.0)
    for k in range(20):
        t = -20.0 + 2.0 * k
        bar.update(k, t, 5.1, 5.0, 780.0, 1e-3, False)
    bar.finish("complete")
    lines = out.getvalue().splitlines()
    assert lines and all(line.startswith("with pressure constraint [") for line in lines)
    assert "nan" not in out.getvalue()
    assert "y1 RMS - (lead-in)" in lines[0] and "y1 RMS 0.100 MW" in lines[-1]


def test_steam_flow_reversal_is_a_warning(capsys):
    from districtfr.cosim.cli.main import _reversal_warning

    _reversal_warning("fig8", {"y2_reversal_time_s": 26.0, "y2_min_mjps": -0.05})
    _reversal_warning("fig6", {"y2_reversal_time_s": 0.0, "y2_min_mjps": 1.56})
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "fig8" in err and "reversed" in err and "26 s" in err


def test_compiling_says_so(tmp_path, monkeypatch, caplog):
    from districtfr.core.cache import build_shared

    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))
    with caplog.at_level(logging.INFO, logger="districtfr"):
        lib = build_shared("test", "tiny", "double f(double x) { return 2 * x; }\n", ("-O0",))
    if lib is None:
        pytest.skip("no C compiler")
    assert any("compiling tiny code" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="districtfr"):
        assert build_shared("test", "tiny", "double f(double x) { return 2 * x; }\n", ("-O0",)) == lib
    assert not caplog.records  # cached: nothing to say


def test_a_bare_scenario_name_finds_the_shipped_scenarios(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert find_scenario("fig8_u1limit.toml") == scenarios_dir() / "fig8_u1limit.toml"
    assert find_scenario("fig8_u1limit") == scenarios_dir() / "fig8_u1limit.toml"
    (tmp_path / "fig6.toml").write_text("[controller]\ntype = 'feedforward'\n")
    assert find_scenario("fig6.toml") == tmp_path.joinpath("fig6.toml").relative_to(tmp_path)  # a local file wins
    assert main(["run", "no_such.toml"]) == 2
    err = capsys.readouterr().err
    assert "scenario file not found" in err and "fig8_u1limit.toml" in err and str(scenarios_dir()) in err


def test_missing_signal_names_the_shared_data_variable(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[signal]\nfile = "regd_nowhere.csv"\n[controller]\ntype = "feedforward"\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    assert "DISTRICTFR_SHARED_DATA" in str(exc.value)


@pytest.mark.slow
def test_report_labels_by_scenario_writes_beside_the_runs_and_redraws_the_paper_figure(tmp_path, monkeypatch,
                                                                                      capsys):
    """A shortened open-loop figure run (two runs), then ``cosim report`` from another directory."""
    sc = tmp_path / "fig.toml"
    sc.write_text((REPO / "scenarios" / "open_loop.toml").read_text() + """
[figure]
title = "report test"
[[figure.runs]]
label = "gain 0.5"
set = ["controller.gain=0.5"]
[[figure.runs]]
label = "as written"
""")
    runs = tmp_path / "runs"
    main_dir = runs / "main"
    assert main(["run", str(sc), "--plant", "python", "--quiet", "--set", "run.duration_s=-140",
                 "--out", str(main_dir)]) == 0
    other = main_dir / "figure_runs" / "gain_0.5"
    paper = main_dir / "figures" / "paper.png"
    first = paper.stat().st_mtime_ns
    paper.unlink()
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    assert main(["report", str(main_dir), str(other)]) == 0
    text = capsys.readouterr().out
    assert paper.is_file() and paper.stat().st_mtime_ns >= first  # the paper figure redrawn
    assert "paper figure redrawn" in text
    header = text.splitlines()
    assert any(line.startswith("open_loop: ") for line in header)
    assert any(line.startswith("gain 0.5: ") for line in header)
    assert not list(elsewhere.iterdir())  # nothing in the working directory
    (cmp_dir,) = [d for d in runs.iterdir() if d.name.startswith("comparison-")]
    assert (cmp_dir / "comparison.png").is_file() and (cmp_dir / "comparison_portrait.png").is_file()
    assert len(load_run(other)[0]) == len(load_run(main_dir)[0]) == 20
