"""Detectability of a linearized discrete-time model by the Hautus (PBH) test.

(A, C) is detectable iff rank [λI − A; C] = n for every eigenvalue λ of A with |λ| ≥ 1 − margin
(a mode that decays within a few samples needs no measurement). Each such λ is tested once (the
eigenvalues are clustered, so an integrator's repeated eigenvalue 1 is tested at its cluster's
mean): a singular value of [λI − A; C] below ``rtol``·σ_max is an unobservable slow mode.

The names of what cannot be estimated come from the unobservable subspace itself (the largest
A-invariant subspace inside ker C, computed by the usual recursion V ← {v ∈ V : Av ∈ V}), not
only from the eigenvectors: a disturbance that drives an unmeasured integrator (a heat demand without
the pressures) is a generalized eigenvector of the slow mode. Its slow part (ordered Schur form of A
restricted to it) is the span the coordinates are projected on; a coordinate takes part when its
projection is ≥ ``involvement`` (structurally zero coordinates come out at round-off; coordinates
pre-scaled by ``scale`` so that they are comparable,
e.g. by the prior standard deviations; outputs whitened by the noise, e.g. R^{-1/2}).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Detectability:
    """``ok`` whether every slow mode is observable; ``unobservable`` the names of the coordinates
    taking part in an unobservable slow mode; ``modes`` (λ, null-space dimension, names) each;
    ``min_sigma`` the smallest relative singular value met (the margin to the tolerance)."""

    ok: bool
    unobservable: list[str] = field(default_factory=list)
    modes: list[tuple[complex, int, list[str]]] = field(default_factory=list)
    min_sigma: float = np.inf


def hautus(A, C, names, *, scale=None, margin: float = 0.5, rtol: float = 1e-7,
           involvement: float = 1e-6) -> Detectability:
    """Hautus test of (A (n, n), C (m, n)); ``names`` (n) label the coordinates (see module)."""
    A, C = np.asarray(A, float), np.asarray(C, float)
    n = A.shape[0]
    s = np.ones(n) if scale is None else np.asarray(scale, float)
    As = A * s[None, :] / s[:, None]
    Cs = C * s[None, :]
    lams = np.linalg.eigvals(As)
    slow = [lam for lam in lams if abs(lam) >= 1.0 - margin]
    clusters: list[list[complex]] = []
    for lam in sorted(slow, key=lambda z: (z.real, z.imag)):
        for c in clusters:
            if abs(lam - np.mean(c)) < 1e-4:
                c.append(lam)
                break
        else:
            clusters.append([lam])
    res = Detectability(ok=True)
    for c in clusters:
        lam = complex(np.mean(c))
        M = np.vstack([lam * np.eye(n) - As, Cs.astype(complex)])
        sv = np.linalg.svd(M, compute_uv=False)
        rel = sv / sv[0]
        res.min_sigma = min(res.min_sigma, float(rel[-1]))
        r = int(np.sum(rel < rtol))
        if r:
            res.ok = False
            res.modes.append((lam, r, []))
    if res.ok:
        return res
    W = _slow_unobservable_basis(As, Cs, margin, rtol)
    part = np.linalg.norm(W, axis=1) if W.size else np.zeros(n)
    res.unobservable = [names[i] for i in range(n) if part[i] >= involvement]
    res.modes = [(lam, r, list(res.unobservable)) for lam, r, _ in res.modes]
    return res


def _null(M, rtol, ref=None):
    """Orthonormal basis (columns) of the numerical null space of M (singular values below
    ``rtol``·``ref``; ``ref`` default M's largest)."""
    if M.shape[0] == 0:
        return np.eye(M.shape[1])
    _, sv, Vh = np.linalg.svd(M)
    big = ref if ref is not None else (sv[0] if sv.size and sv[0] > 0 else 1.0)
    rank = int(np.sum(sv > rtol * big))
    return Vh[rank:].conj().T


def _slow_unobservable_basis(A, C, margin, rtol):
    """Orthonormal basis of the slow part of the unobservable subspace of (A, C)."""
    from scipy.linalg import schur

    n = A.shape[0]
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(C, 2), 1.0)
    V = _null(C, rtol)
    for _ in range(n):
        if V.shape[1] == 0:
            return V
        # keep the v = V a with A V a inside span V: (I − V Vᴴ) A V a = 0
        R = A @ V - V @ (V.conj().T @ A @ V)
        a = _null(R, rtol, scale)
        if a.shape[1] == V.shape[1]:
            break
        V = V @ a
        V, _ = np.linalg.qr(V)
    if V.shape[1] == 0:
        return V
    Ar = V.conj().T @ A @ V
    T, Z, k = schur(Ar, output="complex", sort=lambda z: abs(z) >= 1.0 - margin)
    return V @ Z[:, :k]


@dataclass
class Identifiability:
    """``ok`` whether the window teaches something about every direction of the parameters;
    ``unidentified`` the names of the parameters taking part in a direction it does not;
    ``ratio`` name -> posterior σ / prior σ after the window (1: nothing learned, 0: known
    exactly); ``information`` the whitened, scaled information matrix (n, n); ``least_learned``
    the smallest fraction of prior variance the window removes along any parameter direction
    (the margin to ``learned``)."""

    ok: bool
    unidentified: list[str]
    ratio: dict[str, float]
    information: np.ndarray
    least_learned: float


def excited_identifiability(A_seq, C_seq, names, params, *, scale=None, learned: float = 0.01,
                            involvement: float = 0.1) -> Identifiability:
    """What a window of measurements along a trajectory teaches about the initial state.

    For the linearization x_{k+1} = A_k x_k, y_k = C_k x_k (k = 0…K−1; C_k whitened by the noise)
    the information matrix of x_0 is J = Σ_k Φ_kᵀ C_kᵀ C_k Φ_k with Φ_0 = I, Φ_{k+1} = A_k Φ_k, in
    coordinates scaled by the prior standard deviations ``scale``, so that the prior covariance is
    I and the posterior (J + I)⁻¹. Its block of the coordinates ``params`` (names), the states
    marginalized, has eigenvalues 1 − (fraction of prior variance learned): a direction that
    learns less than ``learned`` is not identified along the window, and a parameter takes part in
    it when its component there is ≥ ``involvement``. ``ratio`` is the square root of the
    posterior's diagonal.

    A parameter held constant by its model (a random walk) that only shows when the plant moves
    — a storage coefficient multiplying dp/dt, a boiler gain aliasing at rest with a heat demand —
    fails the Hautus test at an equilibrium and passes here when the trajectory moves the
    Jacobians it enters through."""
    n = np.asarray(A_seq[0]).shape[0]
    s = np.ones(n) if scale is None else np.asarray(scale, float)
    Phi = np.diag(s)
    J = np.zeros((n, n))
    for A, C in zip(A_seq, C_seq):
        M = np.asarray(C, float) @ Phi
        J += M.T @ M
        Phi = np.asarray(A, float) @ Phi
    J = 0.5 * (J + J.T)
    post = np.linalg.inv(J + np.eye(n))
    idx = [names.index(p) for p in params]
    w, V = np.linalg.eigh(0.5 * (post[np.ix_(idx, idx)] + post[np.ix_(idx, idx)].T))
    blind = V[:, w > 1.0 - learned]
    part = np.linalg.norm(blind, axis=1) if blind.size else np.zeros(len(idx))
    unidentified = [p for p, a in zip(params, part) if a >= involvement]
    ratio = np.sqrt(np.clip(np.diag(post), 0.0, None))
    return Identifiability(ok=not unidentified, unidentified=unidentified,
                           ratio=dict(zip(names, ratio.tolist())), information=J,
                           least_learned=float(1.0 - w[-1]) if w.size else 1.0)
