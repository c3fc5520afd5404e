"""The controller's per-step shortcuts compute what the plain computations do.

Oracles: RK4's fourth order (the coarse sensitivities against exact ones of a finer map),
:func:`reference_trajectory` (padding and forward differences), fresh output arrays.
"""
from __future__ import annotations

import numpy as np
import pytest

from districtfr.controllers.ltv_mpc import LTVMPCSettings
from districtfr.controllers.ltv_mpc.controller import LTVMPC, _reference_maps, reference_trajectory
from districtfr.controllers.ltv_mpc.linearize import (
    DEFAULT_SENS_SUBSTEP_S,
    HorizonLinearizer,
    substep_counts,
)
from districtfr.controllers.ltv_mpc.transform import outer_model
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams
from tests.helpers import preview

TS = 2.0
PV = np.asarray(TwoSiteParams().vector())
GAINS = outer_model(TS).gains


def _point(seed=5):
    rng = np.random.default_rng(seed)
    x0 = equilibrium()[0] * (1 + 0.02 * rng.standard_normal(13)) + 0.01 * rng.standard_normal(13)
    V = np.array([1.0, 1.68]) + np.array([0.1, 0.08]) * rng.standard_normal((5, 2))
    return x0, V


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def test_substep_counts():
    assert substep_counts(2.0, 0.05, None) == (40, 40)
    assert substep_counts(2.0, 0.05, 0.1) == (40, 20)
    assert substep_counts(2.0, 0.05, 2 / 15) == (45, 15)   # the nominal refined to a multiple
    assert substep_counts(2.0, 0.05, 0.125) == (48, 16)


def test_coarse_sensitivities_converge_with_fourth_order_and_leave_the_nominal_alone():
    """Sensitivity RK4 steps of 0.1 and 0.05 s along a nominal at 0.025 s, against the exact
    derivatives of the 0.025-s map: errors in the ratio 2⁴ = 16 (measured 15–17; bounds 10–24),
    the 0.1-s one below 3e-2 of the largest entry (measured ≈ 1e-2); nominal, z, w identical."""
    x0, V = _point()
    exact = HorizonLinearizer(5, TS, PV, GAINS, substep_s=0.025, compiled=False)(x0, V)
    a = HorizonLinearizer(5, TS, PV, GAINS, substep_s=0.025, sens_substep_s=0.1, compiled=False)(x0, V)
    b = HorizonLinearizer(5, TS, PV, GAINS, substep_s=0.025, sens_substep_s=0.05, compiled=False)(x0, V)
    for c in (a, b):
        for k in ("X", "z", "w"):
            assert _rel(getattr(c, k), getattr(exact, k)) < 1e-14, k
    for k in ("Fz", "Fw", "Gw"):
        ea, eb = _rel(getattr(a, k), getattr(exact, k)), _rel(getattr(b, k), getattr(exact, k))
        assert ea < 3e-2, (k, ea)
        assert 10 < ea / eb < 24, (k, ea, eb)
    # the remainder keeps the LTV prediction exact at the nominal plan whatever the sensitivities
    for l in range(5):
        w_next = a.Fz[l] @ a.z[l] + a.Fw[l] @ a.w[l] + a.Gw[l] @ V[l] + a.w_tilde[l]
        np.testing.assert_allclose(w_next, a.w[l + 1], atol=1e-12)


def test_reused_buffers_give_the_fresh_arrays_values():
    x0, V = _point()
    fresh = HorizonLinearizer(5, TS, PV, GAINS)
    reused = HorizonLinearizer(5, TS, PV, GAINS, reuse_buffers=True)
    first = reused(x0, V)
    X_first = first.X.copy()
    for x, v in ((x0, V), (x0 * 1.001, V + 0.01)):
        r, f = reused(x, v), fresh(x, v)
        for k in ("X", "z", "w", "Fz", "Fw", "Gw", "w_tilde"):
            np.testing.assert_array_equal(getattr(r, k), getattr(f, k))
        assert r.min_abs_det_A == f.min_abs_det_A and r.finite and f.finite
    assert not np.array_equal(first.X, X_first)   # documented: overwritten by the next call
    bad = reused(np.full(13, np.nan), V)
    assert not bad.finite


@pytest.mark.parametrize("L", [1, 3, 6, 12])
def test_reference_maps_equal_padding_and_differences(L):
    rng = np.random.default_rng(L)
    y1, y2 = 1.0 + 0.3 * rng.standard_normal(L), 1.7 + 0.1 * rng.standard_normal(L)
    M1, M2 = _reference_maps(5, TS, (5, 4), L)
    zd, _ = reference_trajectory(y1, y2, 5, TS, (5, 4))
    np.testing.assert_allclose((M1 @ y1 + M2 @ y2).reshape(6, 9), zd, rtol=1e-12, atol=1e-12)


def test_controller_uses_coarse_sensitivities_and_its_references_equal_the_plain_ones():
    c = LTVMPC(settings=LTVMPCSettings(compiled=False))
    assert DEFAULT_SENS_SUBSTEP_S is not None and c.lin.fun.name().endswith("_s20")
    rng = np.random.default_rng(1)
    for L in (6, 2):
        pv = preview(0.0, TS, 5 + rng.standard_normal(L), 1.68 + 0 * np.ones(L), np.zeros(L))
        zd, vd = c.references(pv)
        zr, vr = reference_trajectory(np.asarray(pv.y1_mw) / c.units.base_mw,
                                      np.asarray(pv.y2_mjps) / c.units.q_unit_mjps, 5, TS, c.outer.r)
        np.testing.assert_allclose(zd, zr, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(vd, vr)


# ------------------------------------------------------------------ plan verification, compiled
def _solved_problem():
    from districtfr.controllers.ltv_mpc.problem import StageData

    ctl = LTVMPC(settings=LTVMPCSettings(horizon=5, qp_path="condensed"))
    x0, V = _point(7)
    lin = ctl.lin(x0, V)
    zd, vd = ctl.references(_preview(ctl, x0))
    qp = ctl.qp
    qp.set_data(StageData(z0=lin.z[0], w0=lin.w[0], zd=zd, vd=vd, Fz=lin.Fz, Fw=lin.Fw, Gw=lin.Gw,
                          wt=lin.w_tilde, w4_band=ctl.w4_band()))
    res = qp.solve()
    assert res.ok
    return qp, res


def _preview(ctl, x0):
    n = ctl.preview_length
    return preview(0.0, TS, np.linspace(5.0, 5.6, n), np.full(n, 1.7), np.zeros(n))


def test_compiled_dynamics_residual_equals_the_numpy_one():
    """The verifier's compiled residual against its numpy reference: the solved plan, perturbed
    plans (residuals from 1e-3 to 1e3 tolerances), and a NaN anywhere is never accepted."""
    from districtfr.controllers.ltv_mpc.verify import Plan
    qp, res = _solved_problem()
    ver = qp.verifier
    assert ver._fun is not None
    FG = qp.datamap.stage_FG(qp.data)
    plan = Plan(res.v, res.z, res.w, res.slack_kpa)
    rng = np.random.default_rng(3)
    for scale in (0.0, 1e-9, 1e-7, 1e-5, 1e-2):
        p = Plan(plan.v + scale * rng.standard_normal(plan.v.shape),
                 plan.z + scale * rng.standard_normal(plan.z.shape),
                 plan.w + scale * rng.standard_normal(plan.w.shape), plan.slack_kpa)
        a, b = ver.dynamics(p, qp.data, FG), ver.dynamics_numpy(p, qp.data, FG)
        # in units of the acceptance tolerance (1 accepts): agreement to 1e-9 of it; the solved plan's
        # residual (≈ 3e-5) is a difference of O(1) terms, whose last bits depend on numpy's summation
        # order (2.4 and 2.5 differ by 2e-12 here)
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9)
    assert ver.dynamics(plan, qp.data, FG) <= 1.0 < ver.dynamics(
        plan._replace(z=plan.z + 1e-2), qp.data, FG)
    for field in ("v", "z", "w"):
        bad = getattr(plan, field).copy()
        bad[1, 1] = np.nan
        assert not ver.dynamics(plan._replace(**{field: bad}), qp.data, FG) <= 1.0


# ------------------------------------------------------------------ data map on disk
def test_the_data_map_is_reused_from_disk_only_where_it_reproduces_the_problem(tmp_path, monkeypatch):
    """A second build of the same problem loads the tabulated map (bit for bit the fresh one); an
    entry with a valid recorded hash but other numbers is refused by the probe check and rebuilt;
    another problem (other weights) gets its own entry."""
    import hashlib
    import warnings

    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path))

    def build(R=0.01):
        return LTVMPC(settings=LTVMPCSettings(horizon=2, R=R, qp_path="direct", compiled=False)).qp.datamap

    first = build()
    assert not first.from_cache
    entries = sorted((tmp_path / "districtfr" / "datamap").glob("datamap_*.npz"))
    assert len(entries) == 1
    second = build()
    assert second.from_cache
    assert np.array_equal(second.d, first.d, equal_nan=True)
    assert (second.M != first.M).nnz == 0 and second.M.shape == first.M.shape
    # a planted entry: other numbers, its hash recorded as if it were genuine
    with np.load(entries[0]) as z:
        data = {k: z[k] for k in z.files}
    data["M_data"] = data["M_data"] * 1.001
    with open(entries[0], "wb") as fh:
        np.savez(fh, **data)
    digest = hashlib.sha256(entries[0].read_bytes()).hexdigest()
    entries[0].with_name(entries[0].name + ".sha256").write_text(f"{digest}  {entries[0].name}\n")
    with pytest.warns(RuntimeWarning, match="does not reproduce"):
        third = build()
    assert not third.from_cache and (third.M != first.M).nnz == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert build().from_cache            # the rebuilt entry replaced the planted one
    other = build(R=0.02)
    assert not other.from_cache
    assert len(list((tmp_path / "districtfr" / "datamap").glob("datamap_*.npz"))) == 2


def test_the_built_in_terms_residuals_on_floats_equal_the_array_formulas():
    """The input-limit and band residuals (plain-float loops) against the array formulas of the
    rows they check, on perturbed plans (violations from none to large), with CVXPY's own
    violation() of the same constraints as a sign check; NaN anywhere gives NaN."""
    from districtfr.controllers.tracking import NZ
    qp, res = _solved_problem()
    il, band = qp.parts("input_limits").residual, qp.parts("pressure_band").residual
    A, c, kappa, ta, tr = qp.hp_rows, qp.hp_rhs, qp.units.w4_per_kpa, 1e-4, 1e-4
    lo, hi = qp.data.w4_band
    rng = np.random.default_rng(4)
    from districtfr.controllers.ltv_mpc.verify import Plan
    base = Plan(res.v, res.z, res.w, res.slack_kpa)
    for i in range(200):
        s = 10 ** rng.uniform(-8, 0)
        p = Plan(base.v, base.z + s * rng.standard_normal(base.z.shape),
                 base.w + s * rng.standard_normal(base.w.shape),
                 np.maximum(base.slack_kpa + s * rng.standard_normal(base.slack_kpa.shape), 0.0))
        g = p.z[1:, [0, NZ - 4]] @ A.T - c
        want_il = float((np.maximum(g, 0.0) / (ta + tr * np.abs(c))).max())
        w, ks = p.w[1:, 3], kappa * p.slack_kpa
        viol = np.maximum(np.maximum(w - hi - ks, lo - ks - w), 0.0)
        want_band = float((viol / (ta + tr * (np.abs(w) + 1.0))).max())
        assert il(p, qp.data, ta, tr) == pytest.approx(want_il, rel=1e-12, abs=1e-12)
        assert band(p, qp.data, ta, tr) == pytest.approx(want_band, rel=1e-12, abs=1e-12)
        if i % 40 == 0:   # CVXPY's own check of the same rows agrees on whether they hold
            qp.write_params(clear_solution=True)
            v = qp.variables_raw
            v.z.value, v.w.value, v.slack.value = p.z, p.w, p.slack_kpa
            cv_il = max(float(np.max(k.violation())) for k in qp.parts("input_limits").constraints)
            cv_band = max(float(np.max(k.violation())) for k in qp.parts("pressure_band").constraints[1:])
            assert (cv_il > 1e-12) == (want_il > 1e-8) or abs(cv_il) < 1e-6
            assert (cv_band > 1e-12) == (want_band > 1e-8) or abs(cv_band) < 1e-6
    zn, wn = base.z.copy(), base.w.copy()
    zn[2, 5] = np.nan
    wn[3, 3] = np.nan
    assert np.isnan(il(base._replace(z=zn), qp.data, ta, tr))
    assert np.isnan(band(base._replace(w=wn), qp.data, ta, tr))


def test_an_unusable_cache_directory_only_costs_the_tabulation(tmp_path, monkeypatch):
    """The data map cache is an optimization: a cache path that cannot be a directory gives the
    same map, tabulated, and no error."""
    (tmp_path / "afile").write_text("not a directory")
    monkeypatch.setenv("DISTRICTFR_CACHE", str(tmp_path / "afile" / "sub"))
    dm = LTVMPC(settings=LTVMPCSettings(horizon=2, qp_path="direct", compiled=False)).qp.datamap
    assert not dm.from_cache and dm.M.shape[0] == len(dm.d)
