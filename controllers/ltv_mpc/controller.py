"""The proposed controller's step (paper Sec. III-C, algorithm steps 1–4): measurement → decision.

Each decision at t_k:

1. reference preview → z_d,i (i = 0…N) and v_d,i (i = 0…N−1) (:func:`reference_trajectory`);
2. the previous plan shifted by one (last element repeated; v_d at the first step) is the nominal
   plan; integrate the plant with the inner loop from x_k and linearize w along it
   (:class:`~districtfr.controllers.ltv_mpc.linearize.HorizonLinearizer`); a non-finite nominal or one on which
   Φ loses regularity (|det A| below ``det_min``) is restarted from x_k with v_d, and counted;
3. solve the QP (:class:`~districtfr.controllers.ltv_mpc.problem.MPCProblem`) and verify the plan;
4. apply u = A(x_k)⁻¹(−b(x_k) + s(z_k, v̂[k|k])), held for Ts and saturated to [u_min, u_max], as
   the authors apply it. A failed or unverifiable solve applies the shifted previous plan instead.
"""
from __future__ import annotations

import functools
import gc
import math
import time

import numpy as np

from districtfr.controllers.estimation import OwnEstimatorStage
from districtfr.controllers.tracking import (  # noqa: F401
    DEFAULT_Q_Z,
    DEFAULT_R,
    _difference_operator,
    default_penalty_per_kpa,
    reference_trajectory,
)
from districtfr.core.contract import (
    TS_S,
    Constraints,
    Decision,
    Measurement,
    Preview,
    SolveStatus,
    check_preview_spacing,
)
from districtfr.core.native import BufferFunction, compile_function
from districtfr.models.twosite.equilibrium import (
    equilibrium,
    equilibrium_heat_flow_mjps,
    input_limit_halfplanes,
    steady_output_map,
    steady_targets_function,
)
from districtfr.models.twosite.params import TwoSiteParams, derived, numeric_names
from districtfr.models.twosite.plant import PLANT

from .extensions import min_heat_flow
from .linearize import HorizonLinearizer
from .problem import MPCProblem, QPSettings, StageData, Units
from .settings import LTVMPCSettings
from .transform import (
    NV,
    NZ,
    dare,
    inner_law_function,
    outer_model,
    stage_average_law_function,
)


@functools.lru_cache(maxsize=None)
def _reference_maps(n_stages: int, ts_s: float, r: tuple[int, int], n_preview: int):
    """(M1, M2) with z_d = (M1 @ y1 + M2 @ y2).reshape(N+1, 9) for previews of ``n_preview``
    samples: :func:`reference_trajectory` (padding with the last sample, forward differences) is
    linear in the previews, so one product each gives it (read-only arrays)."""
    n = max(2 * n_stages + 1, n_stages + max(r))
    pad = np.zeros((n, n_preview))           # s = pad @ preview: the samples, then the last held
    for i in range(n):
        pad[i, min(i, n_preview - 1)] = 1.0
    D1 = _difference_operator(n_stages, ts_s, r[0], n)
    D2 = _difference_operator(n_stages, ts_s, r[1], n)
    M = np.zeros((2, n_stages + 1, r[0] + r[1], n_preview))
    M[0, :, :r[0]] = D1 @ pad
    M[1, :, r[0]:] = D2 @ pad
    M = M.reshape(2, -1, n_preview)
    M.setflags(write=False)
    return M[0], M[1]


def _model_problems(params, settings, ts_s: float) -> list[str]:
    """What the settings' own schema cannot check because it depends on the model and the sampling
    period: Ts itself, and the prediction sub-step (at most Ts and at most the model's stable RK4 step,
    :func:`~districtfr.models.twosite.equilibrium.max_stable_rk4_step_s`)."""
    from districtfr.core.schema import is_finite_number
    from districtfr.models.twosite.equilibrium import max_stable_rk4_step_s

    if not (is_finite_number(ts_s) and ts_s > 0):
        return [f"ts_s must be a positive finite number, got {ts_s!r}"]
    h, h_max = settings.substep_s, max_stable_rk4_step_s(params)
    if h > h_max:
        return [f"substep_s = {h:g} s exceeds the model's stable RK4 step {h_max:.3g} s "
                f"(the prediction would diverge)"]
    if h > ts_s:
        return [f"substep_s = {h:g} s exceeds the sampling period Ts = {ts_s:g} s"]
    return []


def _fresh(*arrays) -> list[np.ndarray]:
    """Contiguous float copies: the memory a :class:`BufferFunction` owns (never a caller's array)."""
    return [np.ascontiguousarray(a, dtype=float).copy() for a in arrays]


class LTVMPC(OwnEstimatorStage):
    """Feedback linearization + successive linearization + LTV-MPC (the paper's controller).

    ``LTVMPC(params, ts_s, settings)``: the prediction model's parameters (default the nominal
    two-site plant), the sampling period Ts [s] and an :class:`~.settings.LTVMPCSettings` (every
    option, its scenario key's name and meaning; default: the paper's Fig. 6 controller with the
    two-site plant's band and input range). Beside the settings, what only Python can hand over:
    ``constraints`` the context's limits (:class:`~districtfr.core.contract.Constraints`) that the
    settings' ``pressure_band_kpa``, ``u_min``, ``u_max`` default to; ``terms`` formulation terms
    (:class:`~districtfr.controllers.terms.Term`, e.g. ``make_term("min_heat_flow", {"floor_mjps":
    1.2})``) and ``extra_cost``, ``extra_constraints`` (hook callables or terms), see
    :mod:`districtfr.controllers.terms` and :mod:`districtfr.controllers.ltv_mpc.problem`;
    ``parametric_limits`` makes the input-limit half-planes Parameters
    (``qp.set_parameter("input_limits.coef"/".rhs", …)`` per step); ``solver_settings`` the condensed /
    sparse solver's options; ``base_mw`` the power base (default the model's).

    The QP path (``settings.qp_path``): ``"condensed"`` (the default: predicted states eliminated,
    ``qp_solver`` = ``"daqp"`` with a warm active set, :mod:`districtfr.controllers.ltv_mpc.condensed`;
    a failed solve is repeated on the direct path), ``"direct"`` (OSQP driven directly on CVXPY's
    tabulated data map), ``"cvxpy"`` (``problem.solve``) or ``"sparse"`` (the full QP on
    ``qp_solver``). ``applied_input``: ``"sampled"`` (as the paper's authors apply it: the inner law
    at the sampled state) or ``"stage_average"`` (its mean over the step along the predicted
    continuous inner loop, :func:`~districtfr.controllers.ltv_mpc.transform.stage_average_law_function`,
    which the held input follows much more closely; both saturated to [u_min, u_max]).

    **What it measures.** The loop's estimator stage gives the state (``Measurement.x``) and, for the
    EKF (``settings.estimator = "ekf"``, :class:`~districtfr.controllers.estimation.TwoSiteEKF`), the
    estimated parameters (``Measurement.estimate``). With the EKF and ``offset_free`` (default) each
    step writes the estimated parameters θ + E·d̂ into the prediction model (linearization, inner
    law), moves the y2 set-point by the estimated model's equilibrium shift (y2 on the estimated
    equilibrium line at ``nominal_y1_pu`` minus the nominal one), and tightens the band by
    ``backoff_sigma`` (default 3 with the EKF, 0 otherwise) times the estimate's mean-pressure σ, on
    top of ``backoff_kpa``. Without a stage it reads the plant's state (the paper's assumption).

    Fallbacks (:attr:`Decision.reason`): ``nominal_restart`` (the nominal trajectory diverged:
    restarted from the measured state, the QP solved), ``solver_failed`` and ``stale`` (no usable or
    verifiable solution: the shifted previous plan applied), ``nominal_irregular`` (irregular even
    from the measured state: the reference set-points applied, no QP solved), ``input_nonfinite``
    (the law gave a non-finite input: the previous input held).
    """

    name = "ltv_mpc"
    #: :attr:`Decision.reason` of each fallback, in the words a user reads
    REASONS = {
        "solver_failed": "solver failed: applied the shifted previous plan",
        "stale": "solution failed verification against this step's data: applied the shifted previous plan",
        "nominal_restart": "nominal trajectory diverged: restarted from the measured state",
        "nominal_irregular": ("nominal trajectory irregular even from the measured state: applied the "
                              "reference set-points, no QP solved"),
        "input_nonfinite": "the control law gave a non-finite input: held the previous input",
    }

    def __init__(self, params: TwoSiteParams | None = None, ts_s: float = TS_S,
                 settings: LTVMPCSettings | None = None, *, constraints: Constraints | None = None,
                 terms=(), extra_cost=(), extra_constraints=(), parametric_limits: bool = False,
                 solver_settings: dict | None = None, base_mw: float | None = None) -> None:
        from .settings import FROM_CONTEXT

        self.params = params if params is not None else TwoSiteParams()
        self.settings = st = settings if settings is not None else LTVMPCSettings()
        problems = _model_problems(self.params, st, ts_s)
        if problems:
            raise ValueError("invalid ltv_mpc settings: " + "; ".join(problems))
        c = (constraints if constraints is not None else PLANT.default_constraints).for_inputs(PLANT.inputs)
        pressure_band_kpa = c.pressure_band_kpa if st.pressure_band_kpa == FROM_CONTEXT else st.pressure_band_kpa
        u_min = c.u_min if st.u_min == FROM_CONTEXT else st.u_min
        u_max = c.u_max if st.u_max == FROM_CONTEXT else st.u_max
        replication = st.replication()
        horizon, substep_s = st.horizon, st.substep_s
        terms = ([min_heat_flow(st.y2_min_mjps)] if st.y2_min_mjps is not None else []) + list(terms)
        self.ts_s, self.N = float(ts_s), int(horizon)
        self.Q_z = np.asarray(st.Q_z, dtype=float)
        self.R = np.broadcast_to(np.asarray(st.R, dtype=float), (NV,)).copy()
        self.replication = replication
        self.u_min, self.u_max = np.asarray(u_min, float), np.asarray(u_max, float)
        self._u_lo, self._u_hi = self.u_min.tolist(), self.u_max.tolist()   # (the step's clip)
        self.band_kpa = None if pressure_band_kpa is None else tuple(map(float, pressure_band_kpa))
        self.backoff_kpa = float(st.backoff_kpa)
        if self.band_kpa is not None and self.band_kpa[1] - self.band_kpa[0] < 2 * self.backoff_kpa:
            raise ValueError(f"back-off {st.backoff_kpa} kPa leaves no band inside {self.band_kpa}")
        self.penalty_per_kpa = (default_penalty_per_kpa(self.Q_z) if st.penalty_per_kpa is None
                                else float(st.penalty_per_kpa))

        D = derived(self.params)
        base_mw = self.params.base_mw if base_mw is None else float(base_mw)
        self.units = Units(q_unit_mjps=D.q_unit_mjps, base_mw=base_mw, p_r_pa=D.p_r,
                           p_origin_pa=D.p_origin)
        self.outer = outer_model(self.ts_s, st.poles_e, st.poles_h)
        self.P_z = dare(self.outer.F, self.outer.G, np.diag(self.Q_z), np.diag(self.R))
        hps = input_limit_halfplanes(tuple(self.u_min), tuple(self.u_max), self.params)
        if replication.upper_limits_only:
            hps = [h for h in hps if h.upper_limit]
        self.halfplanes = hps
        self._p = np.asarray(self.params.vector(), dtype=float)
        # (reused buffers: a step is done with its linearization before the next one is computed)
        self.lin = HorizonLinearizer(self.N, self.ts_s, self._p, self.outer.gains,
                                     substep_s=substep_s, sens_substep_s=st.sens_substep_s,
                                     authors_open_chain=replication.open_chain_sensitivities,
                                     compiled=st.compiled, reuse_buffers=True)
        qs = QPSettings(Q_z=self.Q_z, R=self.R, P_z=self.P_z, halfplanes=hps,
                        pressure_band=self.band_kpa is not None,
                        soft_band=not replication.hard_constraints,
                        penalty_per_kpa=self.penalty_per_kpa,
                        authors_input_weight_sign=replication.input_weight_sign,
                        extra_cost=tuple(extra_cost), extra_constraints=tuple(extra_constraints),
                        terms=tuple(terms), qp_path=st.qp_path,
                        # the half-planes follow the estimated model when the EKF feeds the prediction
                        parametric_limits=parametric_limits or (st.estimator == "ekf" and st.offset_free),
                        qp_solver=st.qp_solver, solver_settings=solver_settings,
                        compiled_condensing=st.compiled)
        if st.osqp:
            qs.osqp.update(st.osqp)
        self.qp = MPCProblem(self.N, self.ts_s, self.outer.F, self.outer.G, self.units, qs)
        self.applied_input = st.applied_input
        self._stage_average = None
        if st.applied_input == "stage_average":
            f = stage_average_law_function(self.ts_s, float(substep_s))
            f = compile_function(f, kind="ltv_mpc") if st.compiled else f
            self._stage_average = BufferFunction(f, _fresh(np.zeros(13), np.zeros(NV), self._p, self.outer.gains))
        self._inner = inner_law_function()
        # evaluated on numpy buffers, without CasADi's argument and result conversion
        # (measured 2.5 µs a call instead of 59 µs)
        self._inner_call = BufferFunction(self._inner, _fresh(np.zeros(13), np.zeros(NV), self._p,
                                                              self.outer.gains))
        x_eq = equilibrium(P=self.params)[0]
        det_eq = abs(float(self._inner(x_eq, [1.0, 0.0], self._p, self.outer.gains)[3]))
        self.det_min = 0.01 * det_eq if st.det_min is None else float(st.det_min)
        self.preview_length = self.N + 1
        self._steady_map = steady_output_map(self.params)
        self._w4_band_cache = None
        self._setup_estimator(st.estimator, st.backoff_sigma, st.offset_free, st.nominal_y1_pu)
        self._plan: np.ndarray | None = None
        self._u_prev: np.ndarray | None = None
        self.n_restarts = 0
        self.n_fallbacks = 0

    # ----------------------------------------------------------------- estimation
    def _setup_estimator(self, estimator, backoff_sigma, offset_free, nominal_y1_pu) -> None:
        """How the controller uses the loop's estimate: the EKF's parameters into the prediction
        (offset-free) and its σ as a back-off (the stage itself is the loop's, see
        :func:`districtfr.controllers.estimation.make_estimator`)."""
        self.backoff_sigma = (3.0 if estimator == "ekf" else 0.0) if backoff_sigma is None \
            else float(backoff_sigma)
        self.offset_free = bool(offset_free) and estimator == "ekf"
        self.nominal_y1_pu = float(nominal_y1_pu)
        self._p_nominal = self._p.copy()
        self._param_names = numeric_names()
        self._y2_eq_nominal = equilibrium_heat_flow_mjps(self.nominal_y1_pu, self.params)
        self._targets = None
        if self.offset_free:
            tg = self._ensure_targets()
            tg.inputs[0][:] = self._p_nominal
            tg.call()
            self._y2_eq_nominal = float(tg.outputs[0][0])
        self._y2_shift_mjps = 0.0
        self._backoff_now = self.backoff_kpa
        self.info_keys = tuple(type(self).info_keys) + ("y2_target_shift_mjps", "backoff_now_kpa")

    def _use_estimate(self, est) -> None:
        """Write the estimated model into the prediction (offset-free) and set the back-off."""
        self._backoff_now = self.backoff_kpa + self.backoff_sigma * est.sigma_pressure_kpa
        if self.band_kpa is not None:
            self._backoff_now = min(self._backoff_now, 0.25 * (self.band_kpa[1] - self.band_kpa[0]))
        if not self.offset_free or est.params_vector is None:
            return
        self._write_model(est.params_vector)

    def set_model_params(self, changed) -> None:
        """The prediction model's parameters ``changed`` (name -> value) take new values now, as
        the plant's do: the perfect-model reference of a run with ``[disturbances] told = true`` (a
        real controller is not told; it estimates them)."""
        import dataclasses as _dc

        self.params = _dc.replace(self.params, **{k: float(v) for k, v in changed.items()})
        self._p[:] = self.params.vector()
        self._ensure_targets()
        self._write_model(self._p)

    def _ensure_targets(self):
        """The y2 target and input-limit half-planes of a parameter vector, one compiled call
        (:func:`districtfr.models.twosite.equilibrium.steady_targets_function`), built on first need."""
        if self._targets is None:
            self._targets = BufferFunction(compile_function(steady_targets_function(
                tuple(self.u_min), tuple(self.u_max), self.nominal_y1_pu), kind="ltv_mpc"), shaped=True)
            # input_limit_halfplanes' order: u1 <= max, u1 >= min, u2 <= max, u2 >= min
            self._hp_rows = [0, 2] if self.replication.upper_limits_only else [0, 1, 2, 3]
        return self._targets

    def _write_model(self, pv) -> None:
        """Parameters ``pv`` (n_p,) into the prediction (linearization, inner law), the y2 target
        (the equilibrium line of that model) and the input-limit half-planes."""
        self.lin.p[:] = pv
        self._inner_call.inputs[2][:] = pv
        if self._stage_average is not None:
            self._stage_average.inputs[2][:] = pv
        # y2 on the estimated equilibrium line and the estimated input-limit half-planes
        # (districtfr.models.twosite.equilibrium.steady_targets_function, generated C)
        tg = self._targets
        tg.inputs[0][:] = pv
        tg.call()
        y2 = float(tg.outputs[0][0])
        if math.isfinite(y2):    # else an estimate outside the physical range: keep the last target
            self._y2_shift_mjps = y2 - self._y2_eq_nominal
        if self.halfplanes and "input_limits.rhs" in self.qp.term_parameters:
            rows = tg.outputs[1][self._hp_rows]
            rows[:, 1] *= self.units.q_unit_mjps
            rhs = tg.outputs[2][self._hp_rows]
            if math.isfinite(float(rows.sum() + rhs.sum())):
                self.qp.set_parameter("input_limits.coef", rows)
                self.qp.set_parameter("input_limits.rhs", rhs)

    # ----------------------------------------------------------------- helpers
    def w4_band(self) -> tuple[float, float]:
        """The (backed-off) band in w4 units; a huge band when there is none (cached per band)."""
        backoff = getattr(self, "_backoff_now", self.backoff_kpa)
        key = (self.band_kpa, backoff)
        if self._w4_band_cache is not None and self._w4_band_cache[0] == key:
            return self._w4_band_cache[1]
        if self.band_kpa is None:
            band = (-1e6, 1e6)
        else:
            lo, hi = self.band_kpa[0] + backoff, self.band_kpa[1] - backoff
            band = (float(self.units.w4_of_kpa(lo)), float(self.units.w4_of_kpa(hi)))
        self._w4_band_cache = (key, band)
        return band

    def references(self, preview: Preview) -> tuple[np.ndarray, np.ndarray]:
        """(z_d (N+1, 9), v_d (N, 2)) of :func:`reference_trajectory` for this preview, as two
        precomputed linear maps of it (10 µs less a step than padding and differencing)."""
        y1 = np.asarray(preview.y1_mw, float) / self.units.base_mw
        y2 = (np.asarray(preview.y2_mjps, float) + self._y2_shift_mjps) / self.units.q_unit_mjps
        L, N = len(y1), self.N
        if L < 1 or len(y2) != L:
            return reference_trajectory(y1, y2, N, self.ts_s, self.outer.r)
        M1, M2 = _reference_maps(N, self.ts_s, self.outer.r, L)
        zd = (M1 @ y1 + M2 @ y2).reshape(N + 1, NZ)
        vd = np.empty((N, NV))
        m = min(N, L)
        vd[:m, 0], vd[:m, 1] = y1[:m], y2[:m]
        vd[m:, 0], vd[m:, 1] = y1[-1], y2[-1]
        return zd, vd

    def inner_law(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """u = A(x)⁻¹(−b(x) + s(z(x), v)) at the sampled state, unsaturated (2,)."""
        return self._inner_call(x, v)

    def applied_law(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The input (2,) to hold over the step for set-point ``v`` from the sampled state ``x``,
        unsaturated (see ``applied_input``)."""
        if self._stage_average is None:
            return self.inner_law(x, v)
        return self._stage_average(x, v)

    def steady_input(self, v: np.ndarray) -> np.ndarray:
        """The input (2,) whose quasi-steady flows are v = (y1 [p.u.], y2 [QP units]), unsaturated:
        the inverse of the model's steady output map (no division by det A(x))."""
        M, c = self._steady_map
        return np.linalg.solve(M, np.array([v[0], v[1] * self.units.q_unit_mjps]) - c)

    def _nominal_ok(self, lin) -> bool:
        if not (lin.finite and lin.min_abs_det_A >= self.det_min):
            return False
        X = lin.X
        return max(X.max(), -X.min()) < 1e6

    # ----------------------------------------------------------------- protocol
    #: decision-info keys, in the order the master records them as columns
    info_keys = ("t_lin_s", "t_qp_update_s", "t_solve_s", "t_overhead_s", "slack_kpa",
                 "pred_pressure_kpa", "pred_pressure_min_kpa", "pred_pressure_max_kpa",
                 "min_abs_det_A", "nominal_restart", "nominal_restarts", "fallbacks", "qp_status",
                 "osqp_status", "qp_iter", "qp_residual", "objective", "v1_pu", "v2_mjps",
                 "u1_unsat", "u2_unsat", "saturated", "qp_backend", "qp_backend_fallbacks")

    def get_state(self) -> dict:
        """What a resumed run needs to continue exactly: the plan, the last input, the counters."""
        return {"plan": None if self._plan is None else self._plan.copy(),
                "u_prev": None if self._u_prev is None else self._u_prev.copy(),
                "n_restarts": self.n_restarts, "n_fallbacks": self.n_fallbacks}

    def set_state(self, state: dict) -> None:
        self._plan = None if state["plan"] is None else np.array(state["plan"], dtype=float)
        self._u_prev = None if state["u_prev"] is None else np.array(state["u_prev"], dtype=float)
        self.n_restarts, self.n_fallbacks = int(state["n_restarts"]), int(state["n_fallbacks"])

    #: after the warm-up in :meth:`reset`, collect garbage once and move every object alive then
    #: (the models, CasADi functions, the CVXPY problem, the caller's data) into Python's permanent
    #: generation (``gc.freeze``), so a full collection during the run does not traverse them. A
    #: full collection of this process's heap takes 50–70 ms, and when one falls inside ``decide``
    #: (the CVXPY path allocates thousands of objects a step, so it triggers them) it is the whole
    #: step's maximum: the 60–68 ms outliers of ``cosim bench compare``. Process-wide and harmless
    #: for a real-time controller (objects alive at the freeze are never collected; set False to
    #: leave the collector alone).
    freeze_gc_after_warmup: bool = True

    def reset(self, measurement: Measurement) -> None:
        """Forget the plan; warm up (compile the QP, load the linearization) at the measurement (its
        ``x``: the plant's state, or the estimator's prior)."""
        self._plan, self._u_prev = None, None
        self.n_restarts = self.n_fallbacks = 0
        self._restore_nominal_model()
        n = self.preview_length
        pv = Preview(t_s=measurement.t_s, dt_s=self.ts_s, signal=np.zeros(n),
                     references={"y1_mw": np.full(n, measurement.y1_mw), "y2_mjps": np.full(n, measurement.y2_mjps)})
        self.decide(measurement, pv)
        self._plan, self._u_prev = None, None
        self.n_restarts = self.n_fallbacks = 0
        self._restore_nominal_model()
        if self.freeze_gc_after_warmup:
            gc.collect()
            gc.freeze()

    def _restore_nominal_model(self) -> None:
        """Back to the controller's own model (before and after the warm-up)."""
        self.lin.p[:] = self._p_nominal
        self._inner_call.inputs[2][:] = self._p_nominal
        if self._stage_average is not None:
            self._stage_average.inputs[2][:] = self._p_nominal
        self._y2_shift_mjps = 0.0
        self._backoff_now = self.backoff_kpa
        if self.halfplanes and "input_limits.rhs" in self.qp.term_parameters:
            q = self.units.q_unit_mjps
            self.qp.set_parameter("input_limits.coef", np.array([[h.a, h.b * q] for h in self.halfplanes]))
            self.qp.set_parameter("input_limits.rhs", np.array([h.c for h in self.halfplanes]))

    def decide(self, measurement: Measurement, preview: Preview) -> Decision:
        perf = time.perf_counter
        t_start = perf()
        if preview.dt_s != self.ts_s:   # exact equality first: the check costs nothing per step
            check_preview_spacing(self.ts_s, preview, self.name)
        est = measurement.estimate
        if est is not None:
            self._use_estimate(est)
        x = measurement.x
        if x is None:
            raise ValueError("the LTV-MPC needs a state: the plant's, or an estimator stage's "
                             "(controller.estimator = \"ekf\")")
        zd, vd = self.references(preview)
        if self._plan is None:
            shifted = vd.copy()
        else:
            shifted = np.empty_like(self._plan)
            shifted[:-1], shifted[-1] = self._plan[1:], self._plan[-1]
        t0 = perf()
        nominal_plan = shifted
        lin = self.lin(x, shifted)
        restarted = not self._nominal_ok(lin)
        regular = not restarted
        if restarted:
            self.n_restarts += 1
            nominal_plan = vd
            lin = self.lin(x, vd)
            regular = self._nominal_ok(lin)
        t_lin = perf() - t0
        info = {"nominal_restart": restarted, "nominal_restarts": self.n_restarts,
                "min_abs_det_A": lin.min_abs_det_A}

        result = None
        t_upd = t_solve = 0.0
        if regular:
            self.qp.term_step(lin)
            t_upd = self.qp.set_data(StageData(z0=lin.z[0], w0=lin.w[0], zd=zd, vd=vd, Fz=lin.Fz,
                                               Fw=lin.Fw, Gw=lin.Gw, wt=lin.w_tilde,
                                               w4_band=self.w4_band()))
            result = self.qp.solve()
            t_upd += result.t_update_s
            t_solve = result.t_solve_s
        nan = float("nan")
        if result is not None and result.ok:
            plan = np.asarray(result.v)
            status, reason = (SolveStatus.FALLBACK, "nominal_restart") if restarted else (
                SolveStatus.OK if result.status == "solved" else SolveStatus.OK_INACCURATE, "")
            w_pred = result.w[1:, 3].tolist()
            # kPa of w4 (Units.kpa_of_w4) on plain floats
            po, pr = self.units.p_origin_pa / 1e3, self.units.p_r_pa / 2e3
            sl = result.slack_kpa
            info.update(slack_kpa=0.0 if sl is None else float(np.max(sl)),
                        pred_pressure_kpa=po + pr * w_pred[0],
                        pred_pressure_min_kpa=po + pr * min(w_pred),
                        pred_pressure_max_kpa=po + pr * max(w_pred),
                        objective=result.objective)
        else:
            # the plan the accepted nominal was computed for (after a restart: v_d, not the
            # shifted plan that was just rejected)
            self.n_fallbacks += 1
            plan = nominal_plan
            status = SolveStatus.FALLBACK
            reason = ("nominal_irregular" if result is None else "stale" if result.status == "stale"
                      else "solver_failed")
            info.update(slack_kpa=nan, pred_pressure_kpa=nan, pred_pressure_min_kpa=nan,
                        pred_pressure_max_kpa=nan, objective=nan)
        self._plan = plan
        if result is None:
            # No regular nominal even from the measured state: the inner law A(x)⁻¹(−b + s) is
            # not to be trusted here (|det A| small along the horizon, z(x) far from the plan), and
            # evaluating it anyway gave |u| of 10²–10⁵ that saturation turned into 0↔1 chatter,
            # which pumped the rotors out of synchronism and kept the nominal irregular. Apply the
            # steady-state input whose quasi-steady flows are the plan's (v1, v2) instead.
            u_raw = self.steady_input(plan[0])
        else:
            u_raw = self.applied_law(x, plan[0])
        r1, r2 = float(u_raw[0]), float(u_raw[1])
        if not (math.isfinite(r1) and math.isfinite(r2)):
            self.n_fallbacks += 1
            status, reason = SolveStatus.FALLBACK, "input_nonfinite"
            u_raw = self._u_prev if self._u_prev is not None else 0.5 * (self.u_min + self.u_max)
            r1, r2 = float(u_raw[0]), float(u_raw[1])
        lo, hi = self._u_lo, self._u_hi
        a1, a2 = min(max(r1, lo[0]), hi[0]), min(max(r2, lo[1]), hi[1])
        u = np.array((a1, a2))
        self._u_prev = u
        t_total = perf() - t_start
        v0 = plan[0].tolist()
        info.update(qp_backend="" if result is None else (
                        result.backend + (f" (after {result.fallback_from})" if result.fallback_from else "")),
                    qp_backend_fallbacks=self.qp.n_backend_fallbacks,
                    qp_status="not solved" if result is None else result.status,
                    osqp_status="" if result is None else result.osqp_status,
                    qp_iter=0 if result is None else result.iterations,
                    qp_residual=nan if result is None else float(result.residual),
                    fallbacks=self.n_fallbacks, v1_pu=v0[0],
                    v2_mjps=v0[1] * self.units.q_unit_mjps,
                    u1_unsat=r1, u2_unsat=r2, saturated=(a1 != r1 or a2 != r2),
                    t_lin_s=t_lin, t_qp_update_s=t_upd, t_solve_s=t_solve,
                    t_overhead_s=max(0.0, t_total - t_lin - t_upd - t_solve),
                    y2_target_shift_mjps=self._y2_shift_mjps,
                    backoff_now_kpa=self._backoff_now)
        return Decision(u=u, status=status, solve_time_s=t_total, info=info, reason=reason)
