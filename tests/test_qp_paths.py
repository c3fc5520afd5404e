"""The proposed controller's QP paths: OSQP driven directly on CVXPY's tabulated data map
("direct", the default) against the plain CVXPY route ("cvxpy", ``problem.solve``).

The window: the Fig. 6 run (``scenarios/fig6.toml``, FMU plant) from t = 420 s for 150 steps (5 min).
It is chosen because constraints matter there: the pressure band's upper edge starts binding on the
prediction at t ≈ 506 s and stays binding to the end of the window (≈ 100 of the 150 steps; asserted
below), while the first 5 minutes from t = −180 s only follow the reference with no constraint active.
The run reaches t = 420 s with the default controller and is resumed from that checkpoint (state
vector and plan) for each comparison.

Tolerances: both paths hand OSQP the same data at eps_abs = eps_rel = 1e-7 with polishing, and the
QP is well conditioned in v, so the plans agree to solver accuracy, 1e-6 (measured 3e-14: polishing
returns the exact solution of the identified active set, so even the one cold start at the resume
leaves no trace; unpolished, the plans would differ by up to ≈ 1e-7). Closed loop, the plant
integrates the inputs for 2 s a step, so the outputs agree to the input tolerance times the plant's
gain (≈ 5 MW per unit input): 1e-5 MW, 1e-5 MJ/s, 1e-4 kPa (measured 4e-14 MW, 1e-13 kPa).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from districtfr.controllers.ltv_mpc import LTVMPC, LTVMPCSettings, from_settings
from districtfr.controllers.ltv_mpc.backends import QPDataLengthError
from districtfr.core.contract import ControllerContext, SolveStatus
from districtfr.core.paths import REPO
from districtfr.cosim.loop.master import run
from districtfr.cosim.prepare import prepare
from districtfr.cosim.scenario import load_scenario
from districtfr.models.twosite.equations import outputs_function
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from tests.doubles import inject
from tests.helpers import measurement, preview

SCEN = REPO / "scenarios" / "fig6.toml"
K_START = 300          # t = −180 + 2·300 = 420 s
N_WINDOW = 150         # 5 minutes of 2-s steps
BAND_HI_KPA = 830.0
TOL_V = 1e-6           # plan and applied input (scaled units / [-])
Y2 = 1.6866666666666668


class Lockstep:
    """Drives the plant with ``lead``'s decisions; ``follow`` (and each of ``others``) decides on the
    same measurements (and keeps its own plan), so a difference between them cannot compound."""

    def __init__(self, lead, follow, *others) -> None:
        self.lead, self.follow, self.others = lead, follow, others
        self.preview_length = lead.preview_length
        self.info_keys = lead.info_keys
        self.pairs = []
        self.other_pairs = [[] for _ in others]

    def _all(self):
        return (self.lead, self.follow, *self.others)

    def reset(self, m) -> None:
        for c in self._all():
            c.reset(m)

    def get_state(self):
        return self.lead.get_state()

    def set_state(self, state) -> None:
        for c in self._all():
            c.set_state(state)

    def decide(self, m, p):
        a = self.lead.decide(m, p)
        b = self.follow.decide(m, p)
        self.pairs.append((a, b, self.lead._plan.copy(), self.follow._plan.copy()))
        for c, out in zip(self.others, self.other_pairs):
            out.append((a, c.decide(m, p), self.lead._plan.copy(), c._plan.copy()))
        return a


def _prepared(path):
    """The Fig. 6 scenario, long enough for the window, with the QP path ``path``."""
    return prepare(load_scenario(SCEN, (f"run.duration_s={2.0 * (K_START + N_WINDOW) - 180.0}",
                                        f"controller.qp_path={path}")))


@functools.lru_cache(maxsize=None)
def _lockstep():
    """(lockstep pairs direct/CVXPY, pairs direct/condensed, lockstep trajectory = the direct path's
    closed loop, the CVXPY path's own closed loop from the same checkpoint)."""
    prep = _prepared("direct")
    try:
        first = run(prep.plant, prep.controller, prep.reference,
                    dataclasses.replace(prep.settings, stop_after=K_START))
        start = dataclasses.replace(first.checkpoint, plant_state=None)
        cv, cd = _prepared("cvxpy"), _prepared("condensed")
        cv.plant.close()
        cd.plant.close()
        lock = Lockstep(prep.controller, cv.controller, cd.controller)
        both = run(prep.plant, lock, prep.reference, prep.settings, start=start)
        alone = run(prep.plant, cv.controller, prep.reference, prep.settings, start=start)
    finally:
        prep.plant.close()
    assert both.complete and alone.complete
    return lock.pairs, lock.other_pairs[0], both.trajectory(), alone.trajectory()


def _runs():
    pairs, _, both, alone = _lockstep()
    return pairs, both, alone


def test_the_window_has_the_band_binding():
    """The comparison is only worth something where constraints shape the decision."""
    pairs, _, _ = _runs()
    assert len(pairs) == N_WINDOW
    binding = [a.info["pred_pressure_max_kpa"] > BAND_HI_KPA - 1e-3 for a, _, _, _ in pairs]
    assert sum(binding) >= 60
    assert not binding[0]          # and it starts before the band becomes active


def test_direct_path_decides_as_the_cvxpy_path_in_lockstep():
    pairs, _, _ = _runs()
    for k, (a, b, plan_a, plan_b) in enumerate(pairs):
        assert a.status is SolveStatus.OK and b.status is SolveStatus.OK, (k, a.status, b.status)
        np.testing.assert_allclose(b.u, a.u, atol=TOL_V, rtol=0, err_msg=f"u at step {k}")
        np.testing.assert_allclose(plan_b, plan_a, atol=TOL_V, rtol=0, err_msg=f"plan at step {k}")
        # the same QP solved: the same objective (no constant offset on either path) and predictions
        assert abs(b.info["objective"] - a.info["objective"]) <= 1e-6 * max(1.0, abs(a.info["objective"]))
        assert abs(b.info["pred_pressure_max_kpa"] - a.info["pred_pressure_max_kpa"]) <= 1e-4
        assert abs(b.info["slack_kpa"] - a.info["slack_kpa"]) <= 1e-4


def test_condensed_path_decides_as_the_polished_direct_path_to_1e_8():
    """The condensed QP (predicted states eliminated, DAQP with a warm active set) against the
    polished OSQP path, step by step in lockstep over the band-binding window: plans and applied
    inputs to 1e-8 (both return the exact solution of the same active set; measured ≈ 1e-13),
    the same objective and band slack, and no fallback to OSQP."""
    _, pairs, _, _ = _lockstep()
    assert len(pairs) == N_WINDOW
    for k, (a, b, plan_a, plan_b) in enumerate(pairs):
        assert a.status is SolveStatus.OK and b.status is SolveStatus.OK, (k, a.status, b.status)
        assert b.info["qp_backend"] == "condensed/daqp" and b.info["qp_backend_fallbacks"] == 0
        np.testing.assert_allclose(plan_b, plan_a, atol=1e-8, rtol=0, err_msg=f"plan at step {k}")
        np.testing.assert_allclose(b.u, a.u, atol=1e-8, rtol=0, err_msg=f"u at step {k}")
        assert abs(b.info["objective"] - a.info["objective"]) <= 1e-8 * max(1.0, abs(a.info["objective"]))
        assert abs(b.info["slack_kpa"] - a.info["slack_kpa"]) <= 1e-8


def test_closed_loop_trajectories_agree():
    _, direct, cvx = _runs()
    assert len(direct) == len(cvx) == N_WINDOW
    assert (cvx["status"] == "OK").all()
    for col, tol in (("u1", 1e-5), ("u2", 1e-5), ("y1_mw", 1e-5), ("y2_mjps", 1e-5),
                     ("pressure_kpa", 1e-4)):
        np.testing.assert_allclose(cvx[col].to_numpy(), direct[col].to_numpy(), atol=tol, rtol=0,
                                   err_msg=col)
    # the band holds on the plant on both (within the 0.5-kPa tolerance for the ZOH input of test_paper_scenarios)
    assert cvx["pressure_kpa"].max() <= BAND_HI_KPA + 0.5


# --------------------------------------------------------------------------- length checks
def _measurement(x, k=0, t=0.0):
    y = np.asarray(outputs_function()(x, TwoSiteParams().vector())[1]).ravel()
    return measurement(k, t, x, y[0], y[1], y[2])


def _preview(y1_mw, n=6, t=0.0):
    y1 = np.full(n, float(y1_mw))
    return preview(t, 2.0, y1, np.full(n, Y2), (y1 - 5.0) / 2.0)


@pytest.fixture(scope="module")
def solved_direct():
    c = LTVMPC(settings=LTVMPCSettings(qp_path="direct"))
    x = equilibrium()[0]
    c.reset(_measurement(x))
    assert c.decide(_measurement(x), _preview(5.5)).status is SolveStatus.OK
    return c, x


@pytest.mark.parametrize("which", ["q", "Ax", "l", "u"])
def test_direct_path_detects_a_length_mismatch_before_updating(solved_direct, monkeypatch, which):
    """One entry too few (or too many) in any vector handed to OSQP is refused before OSQP sees it
    (OSQP 1.x would keep its old data and report "solved"), and the instance stays usable."""
    c, x = solved_direct
    qp = c.qp.backend
    solver = qp._osqp
    right = qp._data_now

    def wrong():
        data = dict(zip(("q", "Ax", "l", "u"), right()))
        data[which] = data[which][:-1] if which in ("q", "l") else np.r_[data[which], 0.0]
        return data["q"], data["Ax"], data["l"], data["u"]

    monkeypatch.setattr(qp, "_data_now", wrong)
    with pytest.raises(QPDataLengthError, match="shape"):
        c.decide(_measurement(x, 1, 2.0), _preview(6.0))
    assert qp._osqp is solver and qp.n_setups == 1          # nothing was set up anew either
    monkeypatch.setattr(qp, "_data_now", right)
    assert c.decide(_measurement(x, 2, 4.0), _preview(6.0)).status is SolveStatus.OK


def test_length_check_also_guards_the_first_setup(monkeypatch):
    c = LTVMPC(settings=LTVMPCSettings(pressure_band_kpa=None, qp_path="direct"))
    qp = c.qp.backend
    right = qp._data_now
    monkeypatch.setattr(qp, "_data_now", lambda: (lambda q, A, l, u: (q, A[:-3], l, u))(*right()))
    x = equilibrium()[0]
    with pytest.raises(QPDataLengthError):
        c.reset(_measurement(x))
    assert qp._osqp is None


# --------------------------------------------------------------------------- the CVXPY path's guard
@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")  # CVXPY on the forced failure
def test_cvxpy_path_forced_failure_and_stale_solution_take_the_fallback():
    """The plain CVXPY route cannot prevent OSQP's stale-data failure, only detect it: a solve that
    returns the previous step's solution fails verification against this step's data."""
    c = LTVMPC(settings=LTVMPCSettings(qp_path="cvxpy"))
    x = equilibrium()[0]
    c.reset(_measurement(x))
    assert c.decide(_measurement(x), _preview(5.0)).status is SolveStatus.OK
    plan = c._plan.copy()
    inject(c.qp, "solver_failure")
    d = c.decide(_measurement(x, 1, 2.0), _preview(6.0))
    assert d.status is SolveStatus.FALLBACK and d.info["fallbacks"] == 1
    np.testing.assert_allclose(c._plan, np.vstack([plan[1:], plan[-1:]]))
    assert c.decide(_measurement(x, 2, 4.0), _preview(6.0)).status is SolveStatus.OK
    plan = c._plan.copy()
    inject(c.qp, "stale")
    d = c.decide(_measurement(x, 3, 6.0), _preview(4.0))
    assert d.status is SolveStatus.FALLBACK and d.reason == "stale" and d.info["qp_residual"] > 1.0
    np.testing.assert_allclose(c._plan, np.vstack([plan[1:], plan[-1:]]))
    assert c.decide(_measurement(x, 4, 8.0), _preview(4.0)).status is SolveStatus.OK


def test_qp_path_setting_is_validated():
    ctx = ControllerContext(params=TwoSiteParams())
    assert from_settings({"qp_path": "cvxpy"}, ctx).qp.qp_path == "cvxpy"
    assert from_settings({}, ctx).qp.qp_path == "condensed"
    assert from_settings({"qp_path": "direct"}, ctx).qp.qp_path == "direct"
    with pytest.raises(ValueError, match="qp_path"):
        from_settings({"qp_path": "fast"}, ctx)
