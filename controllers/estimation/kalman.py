"""A discrete-time extended Kalman filter on compiled CasADi functions, evaluated on numpy buffers.

Model (θ a constant parameter vector, w_k ~ N(0, Q), v_k ~ N(0, R)):

    x_{k+1} = F(x_k, u_k, θ) + w_k,     F = n_sub applications of ``f_sub(x, u, θ)``
    y_k     = h(x_k, θ) + v_k

One :meth:`ExtendedKalmanFilter.step` at t_k takes the input applied over [t_{k−1}, t_k] and the
reading y_k: the prediction x̂_{k|k−1} = F(x̂_{k−1|k−1}, u_{k−1}), P_{k|k−1} = A P Aᵀ + Q with
A = ∂F/∂x (exact derivative of the discrete map, propagated through the sub-steps by CasADi's
automatic differentiation), then the correction with C = ∂h/∂x:
S = C P Cᵀ + R, K = P Cᵀ S⁻¹, x̂ += K (y − h(x̂)), P = (I − KC) P (I − KC)ᵀ + K R Kᵀ (Joseph form,
symmetric and positive whatever the round-off).

One step (prediction, its Jacobian through the sub-steps, the covariance propagation, the
measurement Jacobian, the gain and the Joseph-form update) is ONE generated-C function, cached like
the controller's code and evaluated on fixed numpy buffers: a single native call per sampling
instant. A reading with a non-finite entry (a sensor outage) takes the numpy path instead, which
drops those rows; :meth:`ExtendedKalmanFilter.predict` / :meth:`~ExtendedKalmanFilter.correct` are
that path's two halves.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from districtfr.core.native import BufferFunction, compile_function


def discrete_map(f_sub: ca.Function, n_sub: int, name: str) -> ca.Function:
    """``name(x, u, θ) -> (x_next, A = ∂x_next/∂x)`` for ``n_sub`` applications of ``f_sub``.

    The Jacobian is propagated sub-step by sub-step (A ← J_i·A with J_i the sub-step's Jacobian, an
    SX function called ``n_sub`` times), the same numbers as differentiating the composed map."""
    nx = f_sub.size1_in(0)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", f_sub.size1_in(1))
    th = ca.SX.sym("th", f_sub.size1_in(2))
    xn = f_sub(x, u, th)
    sub = ca.Function(name + "_sub", [x, u, th], [xn, ca.jacobian(xn, x)])
    X = ca.MX.sym("x", nx)
    U = ca.MX.sym("u", u.shape[0])
    TH = ca.MX.sym("th", th.shape[0])
    xk, A = X, ca.MX.eye(nx)
    for _ in range(int(n_sub)):
        xk, J = sub(xk, U, TH)
        A = ca.mtimes(J, A)
    return ca.Function(name, [X, U, TH], [xk, ca.densify(A)], ["x", "u", "th"], ["x_next", "A"])


def measurement_map(h: ca.Function, name: str) -> ca.Function:
    """``name(x, θ) -> (y, C = ∂y/∂x)``."""
    x = ca.SX.sym("x", h.size1_in(0))
    th = ca.SX.sym("th", h.size1_in(1))
    y = h(x, th)
    return ca.Function(name, [x, th], [y, ca.densify(ca.jacobian(y, x))], ["x", "th"], ["y", "C"])


def kalman_update_function(h: ca.Function, name: str) -> ca.Function:
    """``name(x⁻, P⁻, y, θ, R) -> (x⁺, P⁺, innovation, diag S)``: the correction of the module
    docstring (S = C P Cᵀ + R, K = P Cᵀ S⁻¹, Joseph form, symmetrized) in SX, C = ∂h/∂x at x⁻."""
    n, m = h.size1_in(0), h.size1_out(0)
    x = ca.SX.sym("x", n)
    P = ca.SX.sym("P", n, n)
    y = ca.SX.sym("y", m)
    th = ca.SX.sym("th", h.size1_in(1))
    R = ca.SX.sym("R", m, m)
    yh = h(x, th)
    C = ca.jacobian(yh, x)
    innov = y - yh
    PCt = ca.mtimes(P, C.T)
    S = ca.mtimes(C, PCt) + R
    K = ca.solve(S, PCt.T).T        # S symmetric: K = P Cᵀ S⁻¹
    IKC = ca.SX.eye(n) - ca.mtimes(K, C)
    Pn = ca.mtimes(ca.mtimes(IKC, P), IKC.T) + ca.mtimes(ca.mtimes(K, R), K.T)
    Pn = 0.5 * (Pn + Pn.T)
    return ca.Function(name, [x, P, y, th, R],
                       [x + ca.mtimes(K, innov), ca.densify(Pn), innov, ca.densify(ca.diag(S))],
                       ["x", "P", "y", "th", "R"], ["x_post", "P_post", "innov", "S_diag"])


def kalman_step_function(fmap: ca.Function, update: ca.Function, name: str) -> ca.Function:
    """``name(x, P, u, y, θ, Q, R) -> (x⁺, P⁺, innovation, diag S)``: predict with ``fmap``
    (:func:`discrete_map`: x⁻ = F(x, u, θ), P⁻ = A P Aᵀ + Q), then ``update``
    (:func:`kalman_update_function`) — one function, so one native call per step."""
    n, m = fmap.size1_in(0), update.size1_in(2)
    X, P, U = ca.MX.sym("x", n), ca.MX.sym("P", n, n), ca.MX.sym("u", fmap.size1_in(1))
    Y, TH = ca.MX.sym("y", m), ca.MX.sym("th", fmap.size1_in(2))
    Q, R = ca.MX.sym("Q", n, n), ca.MX.sym("R", m, m)
    xp, A = fmap(X, U, TH)
    Pp = ca.mtimes(ca.mtimes(A, P), A.T) + Q
    xn, Pn, innov, sd = update(xp, Pp, Y, TH, R)
    return ca.Function(name, [X, P, U, Y, TH, Q, R], [xn, Pn, innov, sd],
                       ["x", "P", "u", "y", "th", "Q", "R"], ["x_post", "P_post", "innov", "S_diag"])


@dataclass
class KalmanStep:
    """What one step produced: x̂_{k|k} (n,), the innovation y − h(x̂_{k|k−1}) (m,), its covariance
    diagonal (m,), P_{k|k}'s diagonal (n,)."""

    x: np.ndarray
    innovation: np.ndarray
    innovation_var: np.ndarray
    P_diag: np.ndarray


class ExtendedKalmanFilter:
    """EKF of the model in the module docstring.

    ``f_sub(x, u, θ) -> x⁺`` one sub-step (CasADi), ``n_sub`` sub-steps per sampling period;
    ``h(x, θ) -> y``; ``theta`` (n_θ,); ``Q`` (n, n) process and ``R`` (m, m) measurement noise
    covariance per step; ``x0``, ``P0`` the prior at the first reading. ``compiled=False`` evaluates
    CasADi's virtual machine instead of generated C (tests, no compiler).
    """

    def __init__(self, f_sub: ca.Function, n_sub: int, h: ca.Function, theta, Q, R, x0, P0, *,
                 compiled: bool = True, name: str = "ekf") -> None:
        fmap, hmap = discrete_map(f_sub, n_sub, name + "_F"), measurement_map(h, name + "_H")
        upd = kalman_update_function(h, name + "_upd")
        stepf = kalman_step_function(fmap, upd, name + "_step")
        if compiled:
            fmap, hmap, upd, stepf = (compile_function(f, kind="estimation") for f in (fmap, hmap, upd, stepf))
        self._F, self._H = BufferFunction(fmap, shaped=True), BufferFunction(hmap, shaped=True)
        self._step, self._upd = BufferFunction(stepf, shaped=True), BufferFunction(upd, shaped=True)
        self.n, self.m = f_sub.size1_in(0), h.size1_out(0)
        self.theta = np.asarray(theta, dtype=float).copy()
        self.Q, self.R = Q, R
        self._eye = np.eye(self.n)
        self.reset(x0, P0)

    # Q and R are written into the one-call functions' buffers when set, not at every step.
    @property
    def Q(self) -> np.ndarray:
        """Process-noise covariance per step (n, n); assign to change it."""
        return self._Q

    @Q.setter
    def Q(self, value) -> None:
        self._Q = np.asarray(value, dtype=float).reshape(self.n, self.n).copy()
        self._Q.setflags(write=False)
        self._step.inputs[5][:] = self._Q.ravel(order="F")

    @property
    def R(self) -> np.ndarray:
        """Measurement-noise covariance (m, m); assign to change it."""
        return self._R

    @R.setter
    def R(self, value) -> None:
        self._R = np.asarray(value, dtype=float).reshape(self.m, self.m).copy()
        self._R.setflags(write=False)
        self._step.inputs[6][:] = self._R.ravel(order="F")
        self._upd.inputs[4][:] = self._R.ravel(order="F")

    def reset(self, x0, P0) -> None:
        """Prior of the first reading: x̂ = ``x0`` (n,), P = ``P0`` (n, n)."""
        self.x = np.asarray(x0, dtype=float).reshape(self.n).copy()
        self.P = np.asarray(P0, dtype=float).reshape(self.n, self.n).copy()
        self.first = True

    def predict(self, u) -> None:
        """x̂ ← F(x̂, u, θ), P ← A P Aᵀ + Q (``u`` held over the sampling period)."""
        F = self._F
        F.inputs[0][:] = self.x
        F.inputs[1][:] = u
        F.inputs[2][:] = self.theta
        F.call()
        A = F.outputs[1]
        self.x = F.outputs[0].copy()
        self.P = A @ self.P @ A.T + self.Q

    def correct(self, y) -> KalmanStep:
        """Correction with the reading ``y`` (m,); a non-finite entry is skipped (sensor outage)."""
        H = self._H
        H.inputs[0][:] = self.x
        H.inputs[1][:] = self.theta
        H.call()
        y = np.asarray(y, dtype=float)
        innov = y - H.outputs[0]
        C = H.outputs[1]
        ok = np.isfinite(innov)
        if not ok.all():
            C, innov_o, R = C[ok], innov[ok], self.R[np.ix_(ok, ok)]
        else:
            innov_o, R = innov, self.R
        PCt = self.P @ C.T
        S = C @ PCt + R
        K = np.linalg.solve(S, PCt.T).T          # S symmetric: K = P Cᵀ S⁻¹
        self.x = self.x + K @ innov_o
        IKC = self._eye - K @ C
        P = IKC @ self.P @ IKC.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        s_diag = np.full(self.m, np.nan)
        s_diag[ok] = np.diag(S)
        return KalmanStep(self.x.copy(), innov, s_diag, np.diag(self.P).copy())

    def step(self, u_prev, y) -> KalmanStep:
        """One sampling instant: predict with the input applied since the last reading (skipped at
        the first reading, whose prior is x0), then correct with ``y`` — one native call (a reading
        with a non-finite entry: :meth:`predict` then :meth:`correct`, which skips those rows)."""
        y = np.asarray(y, dtype=float)
        predict = not self.first
        self.first = False
        if not math.isfinite(float(y.sum())):
            if predict:
                self.predict(u_prev)
            return self.correct(y)
        # P is symmetric: its C-order memory is its column-major (CasADi) memory
        if predict:
            f = self._step
            ins = f.inputs
            ins[0][:] = self.x
            ins[1][:] = self.P.reshape(-1)
            ins[2][:] = u_prev
            ins[3][:] = y
            ins[4][:] = self.theta
        else:
            f = self._upd
            ins = f.inputs
            ins[0][:] = self.x
            ins[1][:] = self.P.reshape(-1)
            ins[2][:] = y
            ins[3][:] = self.theta
        f.call()
        x, P, innov, s_diag = f.outputs
        self.x = x.copy()
        self.P = P.T.copy()       # P.T: the C-order view of the symmetric result (a plain copy)
        return KalmanStep(self.x.copy(), innov.copy(), s_diag.copy(), self.P.diagonal().copy())

    def jacobians(self, x, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_next, A, C) at (x, u) with the filter's θ (copies; for analyses such as observability)."""
        F, H = self._F, self._H
        F.inputs[0][:] = x
        F.inputs[1][:] = u
        F.inputs[2][:] = self.theta
        F.call()
        H.inputs[0][:] = x
        H.inputs[1][:] = self.theta
        H.call()
        return F.outputs[0].copy(), F.outputs[1].copy(), H.outputs[1].copy()
