"""The README's Python snippets run as written."""
import re

import pytest

from districtfr.core.paths import REPO

README = (REPO / "README.md").read_text(encoding="utf-8")
SNIPPETS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_has_the_two_commands():
    sh = re.findall(r"```sh\n(.*?)```", README, flags=re.S)
    assert any("cosim run" in s and "pip install -e ." in s for s in sh)
    assert any("pytest" in s and "[test]" in s for s in sh)
    ci = (REPO / ".ci" / "run").read_text()
    test_cmd = next(s for s in sh if "pytest" in s).strip()
    assert test_cmd in ci, "CI must run exactly the README's test command"


def test_readme_python_snippets_run(tmp_path, monkeypatch, capsys):
    assert len(SNIPPETS) == 2
    load_snippet, formulation_snippet = SNIPPETS
    monkeypatch.chdir(REPO)
    ns: dict = {}
    exec(compile(formulation_snippet, "README.md[formulation]", "exec"), ns)
    result = ns["result"]
    assert result.status == "complete"
    traj = result.recorder.trajectory()
    assert traj["t_s"].iloc[-1] == 1498.0
    binding = traj[traj["t_s"].between(1300, 1500)]
    # the floor acts (without it y2 falls to 1.617 MJ/s here) and holds to the measured 1.1e-5
    assert binding["y2_mjps"].min() == pytest.approx(1.65, abs=2e-5)
    printed = re.search(r"min y2 over t = 1300-1500 s: ([0-9.]+) MJ/s", capsys.readouterr().out)
    assert printed and float(printed.group(1)) == pytest.approx(1.65, abs=2e-5)
    # the API snippet, in an empty folder (its run goes to runs/ there)
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(load_snippet, "README.md[api]", "exec"), ns)
    run = ns["run"]
    assert run.ok and run.run_dir.parent == (tmp_path / "runs").resolve() and len(run.trajectory) == 390
    out = capsys.readouterr().out
    first = out.splitlines()[0].split()
    assert first[0] == "True"
    assert float(first[1]) == pytest.approx(run.metrics["p1_max_kpa"]) == pytest.approx(run.trajectory["p1_kpa"][
        run.trajectory["t_s"] >= 0].max())
    assert float(first[2]) == pytest.approx(run.metrics["pjm_composite"])
    assert "p1" in out and "p2" in out and "mean" in out   # the sites' describe() table
