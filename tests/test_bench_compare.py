"""``cosim bench compare`` on a short run: the table and the JSON it writes.

200 s from t = −180 s (100 steps, the last 10 at t ≥ 0 so that the quality metrics exist; no 5-min
PJM window): long enough to exercise every column, short enough for the test suite. The numbers
themselves are machine-dependent; what is checked is that each is there, is consistent with the
others, and that the verdicts follow from them.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from districtfr.controllers.ltv_mpc.problem import QP_PATHS
from districtfr.controllers.peers.dompc import dompc_available
from districtfr.cosim.bench.compare import TARGETS, latency_ms, verdicts
from districtfr.cosim.cli.main import main as cli_main

pytestmark = pytest.mark.slow

DURATION_S = 20.0   # t = −180 … 20 s


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "compare.json"
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        # (do-mpc with its defaults only: the tuned preset's collocation takes ≈ 0.25 s a step)
        rc = cli_main(["bench", "compare", "--duration-s", str(DURATION_S), "--dompc-presets", "defaults",
                       "--json", str(out)])
    return rc, buf.getvalue(), json.loads(out.read_text())


def test_runs_every_controller_through_the_master(report):
    rc, text, data = report
    assert rc == 0
    assert list(data["entries"]) == [*QP_PATHS, "direct_avg", "nmpc"] + (
        ["dompc_defaults"] if dompc_available() else [])
    n_steps = int((DURATION_S + 180.0) / 2.0)
    for key, e in data["entries"].items():
        assert e["complete"] and e["steps"] == n_steps, key
        assert e["plant"] == "fmu"
        L = e["latency_ms"]
        assert L["n"] == n_steps
        assert 0 < L["median"] <= L["p95"] <= L["p99"] <= L["max"]
        # the decisions' solve times are the decide calls the master timed (minus its call overhead)
        assert L["median"] <= e["decide_wall_ms"]["median"] + 1e-9
        q = e["quality"]
        for k in ("y1_err_rms_mw", "y2_dev_rms_mjps", "pressure_max_excursion_kpa"):
            assert np.isfinite(q[k]) and q[k] >= 0, (key, k)
    assert data["entries"]["nmpc"]["controller"] == "nmpc"
    assert "fig4_nmpc.toml" in data["entries"]["nmpc"]["scenario"]
    # the peers' scenarios match fig5's plant, signal, run, limits; do-mpc's absence is said plainly
    assert data["notes"] == ([] if dompc_available() else
                             ["do-mpc is not installed: its rows are left out (pip install -e '.[peers]')"])


def test_breakdown_adds_up_for_the_proposed_controller(report):
    _, _, data = report
    for key in ("direct", "cvxpy", "direct_avg"):
        e = data["entries"][key]
        parts = sum(e["breakdown_ms"][k]["mean"] for k in e["breakdown_ms"])
        # overhead is defined as the remainder of the step: the parts sum to the step time
        assert parts == pytest.approx(e["latency_ms"]["mean"], rel=1e-6)
    assert "breakdown_ms" not in data["entries"]["nmpc"]


def test_ratios_and_verdicts_follow_from_the_numbers(report):
    _, text, data = report
    E = data["entries"]
    r = data["verdicts"]["ratios"]
    peers = ["nmpc"] + (["dompc_defaults"] if dompc_available() else [])
    for key in (*QP_PATHS, "direct_avg"):
        for p in peers:
            assert r[f"{p}/{key}"]["median"] == pytest.approx(
                E[p]["latency_ms"]["median"] / E[key]["latency_ms"]["median"])
    fastest = min(QP_PATHS, key=lambda k: E[k]["latency_ms"]["median"])
    assert data["verdicts"]["fastest"] == fastest
    assert V_(data, "fastest_p99_le_1ms") == (E[fastest]["latency_ms"]["p99"] <= 1.0)
    V = data["verdicts"]["targets"]
    assert V["direct_median_le_1ms"] == (E["direct"]["latency_ms"]["median"] <= 1.0)
    assert V["cvxpy_median_le_3ms"] == (E["cvxpy"]["latency_ms"]["median"] <= 3.0)
    assert V["nmpc_ratio_ge_10"] == (r["nmpc/direct"]["median"] >= 10.0)
    assert V["tracking_equal_or_better"] == (
        E["direct"]["quality"]["y1_err_rms_mw"] <= 1.01 * E["nmpc"]["quality"]["y1_err_rms_mw"])
    assert V["direct_median_le_1ms_avg"] == (E["direct_avg"]["latency_ms"]["median"] <= 1.0)
    assert V["nmpc_ratio_ge_10_avg"] == (r["nmpc/direct_avg"]["median"] >= 10.0)
    assert V["tracking_equal_or_better_avg"] == (
        E["direct_avg"]["quality"]["y1_err_rms_mw"] <= 1.01 * E["nmpc"]["quality"]["y1_err_rms_mw"])
    # both QP paths solve the same QP: the same closed loop
    assert E["direct"]["quality"]["y1_err_rms_mw"] == pytest.approx(
        E["cvxpy"]["quality"]["y1_err_rms_mw"], abs=1e-6)
    for word in ("median", "p95", "p99", "max", "NMPC/x", "y1 RMS", "PJM", "y2 RMS", "p exc",
                 "proposed (direct)", "proposed (cvxpy)", "proposed (avg u)", "NMPC (IPOPT)", "linearization",
                 "QP update", "solve", "overhead", "Targets", "<= 1 ms", "<= 3 ms", ">= 10x",
                 "every path side by side", "fastest path", "<= 0.3 ms"):
        assert word in text, word


def V_(data, key):
    return data["verdicts"]["targets"][key]


def test_verdicts_without_metrics_are_not_claimed():
    """A run too short for metrics gives no tracking verdict (rather than a false "missed")."""
    e = {"latency_ms": latency_ms([1e-3, 2e-3]), "quality": {}}
    n = {"latency_ms": latency_ms([20e-3, 30e-3]), "quality": {}}
    v = verdicts({"direct": e, "nmpc": n})
    assert v["ratios"]["nmpc/direct"]["median"] == pytest.approx(25 / 1.5)
    assert v["targets"]["nmpc_ratio_ge_10"] and "tracking_equal_or_better" not in v["targets"]
    assert TARGETS["direct_median_ms"] == 1.0
