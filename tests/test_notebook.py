"""docs/quickstart.ipynb, executed as a user would run it (a fresh kernel, in an empty folder): every
cell runs, and what it shows is checked against the run's own files."""
import json
from pathlib import Path

import pytest

from districtfr.cosim import api

NOTEBOOK = Path(__file__).resolve().parents[1] / "docs" / "quickstart.ipynb"

pytestmark = pytest.mark.slow


def test_the_quickstart_notebook_runs_and_shows_the_run_it_made(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert not any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), \
        "the notebook is stored without outputs (its outputs are made by running it)"
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    runs = sorted((tmp_path / "runs" / "notebook").glob("fig6-*"))
    assert len(runs) == 1
    saved = api.open_run(runs[0])
    assert saved.ok and len(saved.trajectory) == 240
    metrics = json.loads((runs[0] / "metrics.json").read_text())
    shown = "\n".join(o["data"]["text/plain"] for c in nb.cells if c.cell_type == "code"
                      for o in c.outputs if "data" in o and "text/plain" in o["data"])
    # the summary cell shows the table's labels with the numbers metrics.json holds
    assert "PJM composite" in shown and f"{metrics['pjm_composite']:.6f}" in shown
    assert "p1 max [kPa]" in shown
    sweep = api.load_study({"name": "amplitude", "base": "fig6.toml", "set": ["run.duration_s=300"],
                            "grid": {"signal.amplitude_mw": [0.5, 1.0, 1.5]}})
    res = __import__("pandas").read_parquet(tmp_path / "runs" / "notebook" / "amplitude" / "results.parquet")
    assert sorted(res["case_id"]) == sorted(c.id for c in sweep.cases)
    assert (res["status"] == "complete").all()
