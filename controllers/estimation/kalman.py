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

Prediction and measurement (values and Jacobians) are one generated-C function each, cached like the
controller's code; the covariance algebra is a handful of small dense numpy products.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from controllers.cache import build_shared

NATIVE_FLAGS = ("-O2", "-march=native")
PORTABLE_FLAGS = ("-O2",)


def compile_function(fun: ca.Function) -> ca.Function:
    """``fun`` as generated C in a cached shared library; ``fun`` itself without a C compiler."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{fun.name()}.c", {"with_header": False})
        cg.add(fun)
        cg.generate(tmp + os.sep)
        src = (Path(tmp) / f"{fun.name()}.c").read_text()
    for flags in (NATIVE_FLAGS, PORTABLE_FLAGS):
        lib = build_shared("estimation", fun.name(), src, flags)
        if lib is not None:
            return ca.external(fun.name(), str(lib))
    return fun


class BufferFunction:
    """A CasADi function evaluated on fixed numpy buffers (no argument conversion per call).

    ``inputs[i][:] = …`` then ``call()``; the outputs are ``outputs[i]`` (dense, column-major
    memory reshaped to the output's shape; overwritten by the next call)."""

    def __init__(self, fun: ca.Function) -> None:
        self.fun = fun
        self._buf, self._eval = fun.buffer()
        self.inputs = [np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())]
        self.outputs = []
        for i in range(fun.n_out()):
            sp = fun.sparsity_out(i)
            if not sp.is_dense():
                raise ValueError(f"{fun.name()}: output {i} must be dense")
            flat = np.zeros(sp.nnz())
            self._buf.set_res(i, memoryview(flat))
            # column-major memory: the transpose view of a (cols, rows) C array is (rows, cols)
            self.outputs.append(flat.reshape(sp.size2(), sp.size1()).T if sp.size2() > 1 else flat)
        for i, a in enumerate(self.inputs):
            self._buf.set_arg(i, memoryview(a))

    def call(self) -> None:
        self._eval()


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
        if compiled:
            fmap, hmap = compile_function(fmap), compile_function(hmap)
        self._F, self._H = BufferFunction(fmap), BufferFunction(hmap)
        self.n, self.m = f_sub.size1_in(0), h.size1_out(0)
        self.theta = np.asarray(theta, dtype=float).copy()
        self.Q = np.asarray(Q, dtype=float).reshape(self.n, self.n).copy()
        self.R = np.asarray(R, dtype=float).reshape(self.m, self.m).copy()
        self._eye = np.eye(self.n)
        self.reset(x0, P0)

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
        the first reading, whose prior is x0), then correct with ``y``."""
        if self.first:
            self.first = False
        else:
            self.predict(u_prev)
        return self.correct(y)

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
