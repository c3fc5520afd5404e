"""The tracking cost both MPCs minimize (paper Eq. (9)): reference, weights, terminal weight.

One definition for the proposed LTV-MPC (:mod:`districtfr.controllers.ltv_mpc`) and the NMPC baseline
(:mod:`districtfr.controllers.nmpc`), so that "the same cost" is true by construction:

* the **reference** z_d (N+1, 9) and v_d (N, 2) from the preview (:func:`reference_trajectory`);
* the default **weights** Q_z on z = ξ and R on v (the paper's Fig. 6 setting);
* the **terminal weight** P_z: the DARE solution for the ZOH of the inner closed-loop chain
  (:func:`outer_model`, :func:`terminal_weight`);
* the soft band's exact-penalty weight (:func:`default_penalty_per_kpa`).

Units: the model's scaled units (y1 in p.u. of the power base, y2 in units of Q_r), time in s.
Layering: numpy/scipy and the model's structure only (no controller imports).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from math import comb

import numpy as np
import scipy.linalg

from districtfr.core.contract import TS_S
from districtfr.models.twosite.structure import structure

NZ, NW, NV = 9, 4, 2
#: default inner-loop poles [1/s]: (s+5)⁵ for ξ_e and (s+1)⁴ for ξ_h (the authors' choice)
DEFAULT_POLES_E = (-5.0,) * 5
DEFAULT_POLES_H = (-1.0,) * 4
#: the Fig. 6 weights of the paper (Eq. (19)); the default when none are given
DEFAULT_Q_Z = (10.0, 1.0, 1.0, 1.0, 1.0, 10.0, 1.0, 1.0, 1.0)
DEFAULT_R = (0.01, 0.01)


def default_penalty_per_kpa(Q_z) -> float:
    """ρ of the soft band [cost per kPa]: 10·max diag Q_z. The L1 penalty is exact above the largest
    band multiplier, which scales with Q_z (≈ 0.6–0.7·max Q_z per kPa on the paper's runs);
    10·max Q_z is ≥ 10× that margin."""
    return 10.0 * float(np.max(np.asarray(Q_z, dtype=float)))


# ------------------------------------------------------------------------------- reference
@functools.lru_cache(maxsize=None)
def _difference_operator(n_stages: int, ts_s: float, r: int, n: int) -> np.ndarray:
    """D (N+1, r, n) with (D @ s)[i, k] = Δᵏs_i / Tsᵏ (so the reference costs one product)."""
    D = np.zeros((n_stages + 1, r, n))
    for i in range(n_stages + 1):
        for k in range(r):
            for j in range(k + 1):
                D[i, k, i + j] = (-1) ** (k - j) * comb(k, j) / ts_s ** k
    return D


def reference_trajectory(y1_pu: np.ndarray, y2: np.ndarray, n_stages: int, ts_s: float,
                         r: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(z_d (N+1, 9), v_d (N, 2)) from reference previews.

    ``y1_pu`` and ``y2`` are the preview samples (now, now + Ts, …) in the QP's units; both are padded
    with their last sample to 2N+1 (at least N + r₁) samples, i.e. the reference is held past the
    preview. z_d,i = (s_i, Δ¹s_i/Ts, …, Δ^{r₁−1}s_i/Ts^{r₁−1}, y2_i, Δ¹y2_i/Ts, …) — the y2 differences
    vanish for the constant set-point of the paper; v_d,i = (s_i, y2_i).
    """
    n = max(2 * n_stages + 1, n_stages + max(r))
    y1_pu, y2 = np.asarray(y1_pu, float), np.asarray(y2, float)
    s = np.concatenate([y1_pu[:n], np.full(max(0, n - len(y1_pu)), y1_pu[-1])])
    q = np.concatenate([y2[:n], np.full(max(0, n - len(y2)), y2[-1])])
    zd = np.concatenate([_difference_operator(n_stages, ts_s, r[0], n) @ s,
                         _difference_operator(n_stages, ts_s, r[1], n) @ q], axis=1)
    vd = np.column_stack([s[:n_stages], q[:n_stages]])
    return zd, vd


# ------------------------------------------------------------------------------- the linear chain
def char_poly_gains(poles) -> np.ndarray:
    """Coefficients (c₀, …, c_{r−1}) of Π(s − pᵢ) = sʳ + c_{r−1}sʳ⁻¹ + … + c₀ (shape (r,)).

    Complex poles must come in conjugate pairs (the coefficients must be real).
    """
    coeffs = np.poly(np.asarray(poles, dtype=complex))  # leading 1 first
    if np.max(np.abs(coeffs.imag)) > 1e-9 * max(1.0, np.max(np.abs(coeffs.real))):
        raise ValueError(f"poles {poles!r} are not closed under conjugation")
    return coeffs.real[1:][::-1].copy()


def companion(gains: np.ndarray) -> np.ndarray:
    """Companion matrix (r, r) of the chain ξ̇_j = ξ_{j+1}, ξ̇_r = −Σ c_j ξ_{j+1}."""
    r = len(gains)
    A = np.zeros((r, r))
    A[:-1, 1:] = np.eye(r - 1)
    A[-1, :] = -np.asarray(gains)
    return A


def zoh(A: np.ndarray, B: np.ndarray, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) = (e^{A Ts}, ∫₀^Ts e^{Aτ}B dτ) from exp([[A, B], [0, 0]]·Ts) (paper Eq. (7)–(8))."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * ts_s)
    return E[:n, :n], E[:n, n:]


def dare(F, G, Q, R) -> np.ndarray:
    """P_z solving P = FᵀPF − FᵀPG(R + GᵀPG)⁻¹GᵀPF + Q (the terminal weight of paper Eq. (9))."""
    P = scipy.linalg.solve_discrete_are(F, G, Q, R)
    return 0.5 * (P + P.T)


@dataclass(frozen=True)
class OuterModel:
    """The linear outer model of the closed inner loop.

    ``gains`` (9,) = (c_e (5), c_h (4)); ``A_z`` (9, 9), ``B_z`` (9, 2) continuous;
    ``F`` (9, 9), ``G`` (9, 2) its ZOH discretization at ``ts_s``; ``r`` the relative degrees.
    """

    gains: np.ndarray
    A_z: np.ndarray
    B_z: np.ndarray
    F: np.ndarray
    G: np.ndarray
    ts_s: float
    r: tuple[int, int]


def outer_model(ts_s: float, poles_e=DEFAULT_POLES_E, poles_h=DEFAULT_POLES_H) -> OuterModel:
    """A_z, B_z (paper Eq. (5a,b) closed by the inner loop) and their ZOH (F, G) at ``ts_s`` [s]."""
    r = structure().normal_form.relative_degree
    if len(poles_e) != r[0] or len(poles_h) != r[1]:
        raise ValueError(f"need {r[0]} poles for y1 and {r[1]} for y2 (the relative degrees), "
                         f"got {len(poles_e)} and {len(poles_h)}")
    if any(np.real(p) >= 0 for p in (*poles_e, *poles_h)):
        raise ValueError("inner-loop poles must have negative real parts")
    ce, ch = char_poly_gains(poles_e), char_poly_gains(poles_h)
    A_z = scipy.linalg.block_diag(companion(ce), companion(ch))
    E = np.zeros((NZ, NV))
    E[0, 0], E[r[0], 1] = 1.0, 1.0
    B_z = -A_z @ E
    F, G = zoh(A_z, B_z, ts_s)
    return OuterModel(np.concatenate([ce, ch]), A_z, B_z, F, G, float(ts_s), tuple(r))


def terminal_weight(q_diag, r_diag, ts_s: float = TS_S, poles_e=DEFAULT_POLES_E,
                    poles_h=DEFAULT_POLES_H) -> np.ndarray:
    """Terminal weight P_z (9,9): the DARE solution for the ZOH of the inner closed loop
    (:func:`outer_model`, poles (s+5)⁵ and (s+1)⁴ by default) with weights ``q_diag`` (9,) on z and
    ``r_diag`` (2,) on v, Ts in s. Both MPCs use it, so that they minimize one cost."""
    om = outer_model(ts_s, poles_e, poles_h)
    return dare(om.F, om.G, np.diag(np.asarray(q_diag, float)), np.diag(np.asarray(r_diag, float)))
