"""The fast horizon linearization (reverse mode, hoisted invariants) computes what the plain one does.

Oracles: the unprocessed CasADi expressions of the field and its Jacobians (no common-subexpression
merging, no hoisting), and the RK4 map differentiated in forward mode step by step in numpy (the
variational equation integrated by the same RK4), independent of the compiled reverse sweep.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from districtfr.controllers.ltv_mpc import linearize as L
from districtfr.controllers.ltv_mpc.linearize import HorizonLinearizer
from districtfr.controllers.ltv_mpc.transform import (
    inner_loop_symbols,
    outer_model,
    phi_jacobian_function,
    selection_matrix,
)
from districtfr.models.twosite.equilibrium import equilibrium
from districtfr.models.twosite.params import TwoSiteParams

TS = 2.0
PV = np.asarray(TwoSiteParams().vector())
GAINS = outer_model(TS).gains


def _point(seed=3):
    rng = np.random.default_rng(seed)
    x0 = equilibrium()[0] * (1 + 0.02 * rng.standard_normal(13)) + 0.01 * rng.standard_normal(13)
    V = np.array([1.0, 1.68]) + np.array([0.1, 0.08]) * rng.standard_normal((5, 2))
    return x0, V


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("open_chain", [False, True])
def test_hoisted_kernels_equal_the_plain_expressions(open_chain):
    s = inner_loop_symbols()
    if open_chain:
        sig = ca.Function("sig", [s.x, s.v, s.p, s.c], [s.sigma])(s.x, s.v, s.p, s.c)
        fs = ca.Function("fs", [s.x, s.sig, s.p], [s.xdot_sigma, ca.jacobian(s.xdot_sigma, s.x),
                                                  ca.jacobian(s.xdot_sigma, s.sig)])
        plain = ca.Function("plain", [s.x, s.v, s.p, s.c], fs(s.x, sig, s.p))
    else:
        plain = ca.Function("plain", [s.x, s.v, s.p, s.c],
                            [s.xdot_cl, ca.jacobian(s.xdot_cl, s.x), ca.jacobian(s.xdot_cl, s.v)])
    kern, prep = L.hoist_invariants(L._field_jacobians(open_chain), 2, "k")
    K = prep(PV, GAINS)
    for seed in range(5):
        x, V = _point(seed)
        got = kern(x, V[0], K)
        want = plain(x, V[0], PV, GAINS)
        for g, w in zip(got, want):
            assert _rel(ca.DM(g).full(), ca.DM(w).full()) < 1e-13


def _forward_mode_reference(x0, V, open_chain, h=0.05, n_sub=40):
    """Nominal and S·M_x, S·M_v per stage: RK4 of the state and of its tangents, in numpy."""
    s = inner_loop_symbols()
    if open_chain:
        sig = ca.Function("sig", [s.x, s.v, s.p, s.c], [s.sigma])
        fs = ca.Function("fs", [s.x, s.sig, s.p], [s.xdot_sigma, ca.jacobian(s.xdot_sigma, s.x),
                                                  ca.jacobian(s.xdot_sigma, s.sig)])

        def fjb(x, v):
            return fs(x, sig(x, v, PV, GAINS), PV)
    else:
        fc = ca.Function("fc", [s.x, s.v, s.p, s.c],
                         [s.xdot_cl, ca.jacobian(s.xdot_cl, s.x), ca.jacobian(s.xdot_cl, s.v)])

        def fjb(x, v):
            return fc(x, v, PV, GAINS)

    def ev(x, v):
        f, J, B = fjb(x, v)
        return np.asarray(f).ravel(), np.asarray(J), np.asarray(B)

    S, Z13 = selection_matrix(), np.zeros((13, 13))
    X, SMx, SMv = [x0.copy()], [], []
    x = x0.copy()
    for v in V:
        M = np.hstack([np.eye(13), np.zeros((13, 2))])
        for _ in range(n_sub):
            f1, J1, B1 = ev(x, v)
            K1 = J1 @ M + np.hstack([Z13, B1])
            f2, J2, B2 = ev(x + h / 2 * f1, v)
            K2 = J2 @ (M + h / 2 * K1) + np.hstack([Z13, B2])
            f3, J3, B3 = ev(x + h / 2 * f2, v)
            K3 = J3 @ (M + h / 2 * K2) + np.hstack([Z13, B3])
            f4, J4, B4 = ev(x + h * f3, v)
            K4 = J4 @ (M + h * K3) + np.hstack([Z13, B4])
            x = x + h / 6 * (f1 + 2 * f2 + 2 * f3 + f4)
            M = M + h / 6 * (K1 + 2 * K2 + 2 * K3 + K4)
        X.append(x.copy())
        SMx.append(S @ M[:, :13])
        SMv.append(S @ M[:, 13:])
    return np.array(X), np.array(SMx), np.array(SMv)


@pytest.mark.parametrize("open_chain", [False, True])
def test_reverse_sweep_equals_forward_mode_of_the_rk4_map(open_chain):
    """Same numbers as the variational equation integrated by the same RK4 (round-off: the
    relative differences measured: 1e-15, and 2e-12 for the open-chain F_w)."""
    x0, V = _point()
    lin = HorizonLinearizer(5, TS, PV, GAINS, authors_open_chain=open_chain)(x0, V)
    X, SMx, SMv = _forward_mode_reference(x0, V, open_chain)
    dphi = phi_jacobian_function()
    assert lin.finite
    assert _rel(lin.X, X) < 1e-13
    for l in range(5):
        T = np.asarray(dphi(X[l], PV)[2])
        FzFw = np.linalg.solve(T.T, SMx[l].T).T
        assert _rel(np.hstack([lin.Fz[l], lin.Fw[l]]), FzFw) < 1e-10, f"stage {l}"
        assert _rel(lin.Gw[l], SMv[l]) < 1e-10, f"stage {l}"
        wt = lin.w[l + 1] - FzFw @ np.r_[lin.z[l], lin.w[l]] - SMv[l] @ V[l]
        assert np.max(np.abs(lin.w_tilde[l] - wt)) < 1e-10 * max(1.0, np.max(np.abs(lin.w)))


def test_virtual_machine_fallback_equals_the_compiled_function():
    x0, V = _point(7)
    a = HorizonLinearizer(5, TS, PV, GAINS)(x0, V)
    b = HorizonLinearizer(5, TS, PV, GAINS, compiled=False)(x0, V)
    for k in ("X", "z", "w", "Fz", "Fw", "Gw", "w_tilde"):
        assert _rel(getattr(b, k), getattr(a, k)) < 1e-11, k
    assert abs(a.min_abs_det_A - b.min_abs_det_A) <= 1e-12 * a.min_abs_det_A


def test_instruction_budget_per_substep():
    """The work per RK4 sub-step (nominal, four field + Jacobian evaluations, backward
    recursion): 11.2k CasADi instructions; the forward-mode build it replaced had 23.5k."""
    h = 0.05
    nom, _ = L.hoist_invariants(L._nominal_substep(h), 2, "n")
    fjb, _ = L.hoist_invariants(L._field_jacobians(False), 2, "f")
    comb = L._adjoint_combine(h, fjb.sparsity_out(1), fjb.sparsity_out(2))
    total = nom.n_instructions() + 4 * fjb.n_instructions() + comb.n_instructions()
    assert total < 12500, total
    # parameter-only divisions left in the field: none of the varying ones
    assert sum(fjb.instruction_id(k) == ca.OP_DIV for k in range(fjb.n_instructions())) < 60
