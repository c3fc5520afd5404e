"""The standard nonlinear MPC baseline (paper Sec. IV-B).

At each sampling instant t_k the controller solves, with CasADi + IPOPT (exact Hessian),

    min  Σ_{l=1}^{N−1} ‖ξ(x_l) − z_d,l‖²_Q + ‖ξ(x_N) − z_d,N‖²_P
         + Σ_{l=0}^{N−1} ‖(M u_l + c) − v_d,l‖²_R + ρ Σ_{l=1}^{N} σ_l
    s.t. x_0 = x_k (measured),  x_{l+1} = F(x_l, u_l)          (multiple shooting, l = 0..N−1)
         u_min ≤ u_l ≤ u_max                                    (input box, directly)
         p_lo − σ_l ≤ p(x_l) ≤ p_hi + σ_l,  σ_l ≥ 0 [kPa]       (only when a pressure band is given)

and applies u_0 for the whole step (zero-order hold).

* ``F`` is ``n_substeps`` classical RK4 steps of Ts/n_substeps of the plant's one symbolic right-hand
  side (:func:`districtfr.models.twosite.equations.rhs_function`, through
  :func:`~districtfr.models.twosite.equations.rk4_expr`).
* ξ(x) (9,) are the Lie-derivative coordinates of (y1, y2) (:func:`districtfr.models.twosite.structure.structure`),
  so the state cost is the proposed controller's cost (paper Eq. (cost_function)) evaluated on the
  nonlinear prediction instead of the linearized one. The l = 0 term is a constant and is dropped.
* P (9×9) is the proposed controller's terminal weight: the DARE solution of the ZOH-discretized inner
  closed-loop chain (:func:`terminal_weight`).
* **Input term.** The proposed controller penalizes v − v_d, v being the inner loop's output set-point;
  the NMPC has no v. Its natural equivalent is the set-point that the held input u would settle at,
  the quasi-steady outputs (y1, y2) = M u + c (:func:`districtfr.models.twosite.equilibrium.steady_output_map`):
  in steady state v = (y1, y2) = M u + c, so the two terms agree at every equilibrium, and the term
  weights the same quantity (in p.u. and units of Q_r) with the same R.
* p(x) is the mean pressure in kPa from the model's physical output map (y_phys[2]); the slack σ_l is in
  kPa with an exact L1 penalty ρ per kPa (default 10 × max diag Q for the soft band,
  :func:`~districtfr.controllers.tracking.default_penalty_per_kpa`).

Reference (built as in the proposed controller's QP, :func:`~districtfr.controllers.tracking.reference_trajectory`):
the preview (6 samples r₀…r₅ from t_k on, Ts apart) is padded with r₅ and
z_d,i = (s_i, Δs_i/Ts, Δ²s_i/Ts², Δ³s_i/Ts³, Δ⁴s_i/Ts⁴, Y2_i, Δ(Y2)_i/Ts, Δ²/Ts², Δ³/Ts³), v_d,i = (s_i, Y2_i)
with forward differences, i = 0..N (s in p.u. of the power base, Y2 in units of Q_r). For a constant
heat-flow reference this is (…, Y2, 0, 0, 0); differencing the y2 preview too keeps z_d
consistent should a scenario ever vary it.

Warm start: the previous solution shifted by one stage (primal, and the IPOPT multipliers lam_x/lam_g),
the new last stage simulated from the old last state with the old last input. A failed solve applies
the shifted previous plan's first input (status FALLBACK, reason ``solver_failed``).

Compilation (setting ``compile``): the NLP functions can be generated as C and built with the system
C compiler into a shared library that IPOPT then calls; the library is cached on disk by the hash
of its source (``$DISTRICTFR_CACHE`` or the user cache, ``districtfr/nmpc``), so the
compiler runs once per formulation.
``"auto"`` compiles if a compiler is found and falls back to CasADi's virtual machine otherwise (or
if the build fails); ``true`` insists. The default is ``false``: the fully expanded exact-Hessian code
is ~21 MB of C, which gcc builds in ≈ 40 s at -O0 (no faster than the virtual machine), ≈ 4 min at
-O1 and ≈ 8.5 min at -O2. Measured on a 40-min run with a 730–830 kPa band (2 shared cores), per-step
IPOPT time median / p99 / max: virtual machine 11.6 / 25 / 38 ms, -O1 library 6.8 / 12 / 30 ms
(same iterates). So -O1 (:data:`COMPILE_FLAGS`) is worth it for benchmarking once the cache is warm,
not for a first run on a clean machine.
"""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from districtfr.controllers.estimation import EstimatorChoice, OwnEstimatorStage
from districtfr.controllers.terms import NLPVariables, Term, make_term
from districtfr.controllers.tracking import (  # noqa: F401
    DEFAULT_Q_Z,
    DEFAULT_R,
    default_penalty_per_kpa,
    reference_trajectory,
    terminal_weight,
)

# the tracking cost (reference construction, default weights, terminal weight) is the proposed
# controller's, from the shared tracking module; the cost is built from the same terms
from districtfr.core.cache import build_shared
from districtfr.core.contract import (
    TS_S,
    Constraints,
    ControllerContext,
    Decision,
    Measurement,
    Preview,
    SolveStatus,
    check_preview_spacing,
)
from districtfr.core.schema import array_of_tables, setting, settings_section
from districtfr.core.schema import parse_settings as parse_schema_settings
from districtfr.models.twosite.equations import NU, NX, outputs_function, rhs_function, rk4_expr
from districtfr.models.twosite.equilibrium import steady_output_map
from districtfr.models.twosite.params import TwoSiteParams, derived
from districtfr.models.twosite.plant import PLANT
from districtfr.models.twosite.structure import structure

NZ = 9
#: the Figs. 4–5 weights (authors' script): on z = ξ, and R on v
FIG5_Q_DIAG = (500.0, 1.0, 1.0, 1.0, 1.0, 500.0, 1.0, 1.0, 1.0)
FIG5_R_DIAG = (1.0, 1.0)

#: IPOPT options of the warm-started solver: start from the given primal-dual point, pushed only
#: slightly into the interior, with a small initial barrier (the shifted plan is nearly optimal).
WARM_START_IPOPT = {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                    "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9,
                    "warm_start_slack_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9,
                    "mu_init": 1e-9}

# IPOPT return statuses that count as a solution; anything else triggers the fallback.
_STATUS_OK = {"Solve_Succeeded": SolveStatus.OK,
              "Solved_To_Acceptable_Level": SolveStatus.OK_INACCURATE}


# --------------------------------------------------------------------------------------------------
# The cost data are the proposed controller's, by construction
# --------------------------------------------------------------------------------------------------

def rk4_amplification(params: TwoSiteParams, step_s: float) -> float:
    """max |R(hλ)| over the eigenvalues λ of ∂f/∂x at the nominal equilibrium, R(z) = Σ_{k≤4} z^k/k!.

    Above 1 the prediction's RK4 step h = ``step_s`` [s] amplifies a mode the plant damps (the
    −20 1/s gas-turbine lags need h < 0.139 s, i.e. n_substeps ≥ 15 at Ts = 2 s).
    """
    from districtfr.models.twosite.equations import symbolic_model
    from districtfr.models.twosite.equilibrium import equilibrium
    m = symbolic_model()
    x_eq, u_eq = equilibrium(P=params)
    jac = ca.Function("nmpc_jac", [m.x, m.u, m.p], [ca.jacobian(m.xdot, m.x)])
    lam = np.linalg.eigvals(np.asarray(jac(x_eq, u_eq, params.vector())))
    z = step_s * lam
    return float(np.max(np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)))


# --------------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------------

def _compile_choice(v) -> str | None:
    if v is True or v is False or v == "auto":
        return None
    return f'must be true, false or "auto", got {v!r}'


@dataclass(frozen=True)
class NMPCSettings(EstimatorChoice):
    """Settings of :class:`NMPC` (scenario ``[controller]`` keys are the field names).

    The weight names follow the proposed controller's (``districtfr.controllers.ltv_mpc``); each field is
    declared once with its kind, bounds and meaning (:mod:`districtfr.core.schema`), which is what
    :func:`parse_settings` validates and the key table of the docs lists.
    """

    horizon: int = setting(5, "int", min=1, doc="N, prediction stages of Ts")
    n_substeps: int = setting(20, "int", min=1,
                              doc="RK4 steps per stage (15 is the stability minimum for the plant's "
                                  "−20 1/s modes at Ts = 2 s)")
    Q_z: tuple[float, ...] = setting(DEFAULT_Q_Z, "floats", length=NZ, min=0.0, doc="diagonal weight on ξ")
    R: tuple[float, ...] = setting(DEFAULT_R, "floats", length=NU, scalar=True, min=0.0, min_exclusive=True,
                                   doc="diagonal weight on (M u + c − v_d) in (p.u., units of Q_r); "
                                       "one number: R·I (the DARE needs R > 0)")
    penalty_per_kpa: float | None = setting(None, "float", unit="1/kPa", min=0.0, min_exclusive=True,
                                            doc="L1 penalty on the pressure slack (default 10 × max Q_z)")
    compile: bool | str = setting(False, "any", check=_compile_choice,
                                  doc='true | false | "auto": the NLP as compiled C (module docstring)')
    max_iter: int = setting(100, "int", min=1, doc="IPOPT's max_iter")
    tol: float = setting(1e-8, "float", min=0.0, min_exclusive=True, doc="IPOPT's tol")
    acceptable_tol: float = setting(1e-6, "float", min=0.0, min_exclusive=True, doc="IPOPT's acceptable_tol")
    warm_start: bool = setting(True, "bool", doc="shift the previous primal-dual solution (false: every "
                                                 "step starts cold, for comparison)")
    terms: tuple | None = setting(None, "any", check=array_of_tables,
                                  doc="formulation terms, [[controller.terms]] tables, as for the LTV-MPC "
                                      "(terms with an NMPC form only; built by from_settings)")

    @property
    def rho(self) -> float:
        return (float(self.penalty_per_kpa) if self.penalty_per_kpa is not None
                else default_penalty_per_kpa(self.Q_z))


#: the settings class the scenario parser validates ``[controller] type = "nmpc"`` against
SETTINGS = NMPCSettings
if __doc__ is not None:   # the key table, from the schema (python -OO strips docstrings)
    __doc__ += ("\nScenario settings (``[controller] type = \"nmpc\"``; generated from "
                ":class:`NMPCSettings`):\n\n" + settings_section(NMPCSettings).doc_table() + "\n")


def parse_settings(settings: dict[str, Any]) -> NMPCSettings:
    """Validate scenario settings; every problem (unknown key, wrong type or value) is listed at once."""
    st, problems = parse_schema_settings(NMPCSettings, settings)
    if problems:
        raise ValueError("invalid nmpc settings: " + "; ".join(problems))
    return st


# --------------------------------------------------------------------------------------------------
# Compilation of the NLP functions
# --------------------------------------------------------------------------------------------------

#: C compiler flags for ``compile``: -O1 cuts the solve time by ≈ 40 %; -O2 doubles the build time
#: (≈ 8.5 min), -O0 builds in ≈ 40 s but is no faster than CasADi's virtual machine.
COMPILE_FLAGS = ("-O1",)


def _compile_nlp(probe: ca.Function) -> str | None:
    """Generate C for the NLP functions of solver ``probe``, build a shared library; its path or None.

    The library is cached by the hash of its C source and flags (:func:`districtfr.core.cache.build_shared`),
    so a formulation is compiled once per machine (gcc -O1 on the full-Hessian code takes minutes).
    None if no compiler or the build failed.
    """
    try:
        with tempfile.TemporaryDirectory() as tmp:
            old = os.getcwd()
            os.chdir(tmp)   # generate_dependencies writes into the working directory
            try:
                probe.generate_dependencies("nmpc_nlp.c")
            finally:
                os.chdir(old)
            src = (Path(tmp) / "nmpc_nlp.c").read_text()
    except (OSError, RuntimeError):
        return None
    lib = build_shared("nmpc", "nmpc_nlp", src, tuple(COMPILE_FLAGS), timeout_s=600)
    return None if lib is None else str(lib)


# --------------------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------------------

@dataclass
class _Plan:
    """The last solution: primal w (n_w,), multipliers lam_x (n_w,), lam_g (n_g,)."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray


@dataclass
class NMPC(OwnEstimatorStage):
    """Multiple-shooting NMPC on the two-site plant (module docstring for the formulation).

    ``params`` the prediction model's :class:`TwoSiteParams`; ``ts_s`` the sampling period [s];
    ``constraints`` the input box and optional pressure band [kPa]; ``base_mw`` the power base [MW]
    (default: the model's P_base);
    ``terms`` user terms (:class:`districtfr.controllers.terms.Term` with an NLP builder, e.g.
    ``make_term("min_heat_flow", {"floor_mjps": 1.2})``), added after the built-in ``tracking``,
    ``terminal`` and ``input`` terms (the same terms as the proposed controller's cost).
    The heat-flow reference comes from the preview. Call :meth:`reset` (or :meth:`set_state`) before
    :meth:`decide`; the NLP is built (and compiled, if selected) there, once.
    """

    settings: NMPCSettings = NMPCSettings()
    params: TwoSiteParams = field(default_factory=TwoSiteParams)
    ts_s: float = TS_S
    constraints: Constraints = PLANT.default_constraints
    base_mw: float | None = None
    terms: tuple = ()
    name: str = "nmpc"
    preview_length: int = field(init=False, default=0)   # horizon + 1, set in __post_init__
    #: the Decision.info keys, in the order the master records them
    info_keys = ("ipopt_iter", "return_status", "t_solve_s", "slack_kpa", "cost", "warm", "fallbacks")

    def __post_init__(self) -> None:
        h = self.ts_s / self.settings.n_substeps
        amp = rk4_amplification(self.params, h)
        if amp > 1.0 + 1e-9:   # the prediction would blow up where the plant is stable
            raise ValueError(f"invalid nmpc settings: n_substeps={self.settings.n_substeps} gives an RK4 "
                             f"step of {h:g} s, unstable for the plant's fastest modes (|R(hλ)| = "
                             f"{amp:.3g} > 1); use a larger n_substeps")
        self.P = terminal_weight(self.settings.Q_z, self.settings.R, self.ts_s)
        #: the cost as terms: the built-in tracking, terminal and input terms, then the user's
        self.cost_terms: list[Term] = [make_term("tracking", {"Q_z": self.settings.Q_z}),
                                       make_term("terminal", {"P_z": self.P}),
                                       make_term("input", {"R": self.settings.R})] + list(self.terms)
        names = [t.name for t in self.cost_terms]
        bad = [t.name for t in self.cost_terms if t.nlp is None]
        if bad:
            raise ValueError(f"invalid nmpc settings: term(s) {', '.join(bad)} have no meaning for the "
                             "NMPC (no NLP builder)")
        if len(set(names)) != len(names):
            raise ValueError(f"invalid nmpc settings: term names must be unique, got {names}")
        self._r = structure().normal_form.relative_degree
        if self.base_mw is None:
            self.base_mw = self.params.base_mw
        # the reference now and at every stage boundary of the horizon, as the proposed controller's
        self.preview_length = self.settings.horizon + 1
        self._p = np.array(self.params.vector())
        self._M, self._c = steady_output_map(self.params)
        self._q_unit = derived(self.params).q_unit_mjps
        # y2 is in units of Q_r inside the model; the steady map gives MJ/s
        self._M_s = self._M / np.array([[1.0], [self._q_unit]])
        self._c_s = self._c / np.array([1.0, self._q_unit])
        limits = self.constraints.for_inputs(PLANT.inputs)
        self.u_min = np.asarray(limits.u_min, dtype=float)
        self.u_max = np.asarray(limits.u_max, dtype=float)
        self.band = self.constraints.pressure_band_kpa
        self._built = False
        self._plan: _Plan | None = None
        self.compiled = False
        self.n_fallbacks = 0

    # ---- construction of the NLP ------------------------------------------------------------
    @property
    def _n_sigma(self) -> int:
        return 1 if self.band is not None else 0

    @property
    def _n_band_rows(self) -> int:
        return 2 if self.band is not None else 0

    @property
    def block_w(self) -> int:
        """Decision variables per stage: u_l (2), x_{l+1} (13), σ_{l+1} (1 with a band)."""
        return NU + NX + self._n_sigma

    @property
    def block_g(self) -> int:
        """Constraints per stage: continuity (13) and the two band rows (with a band)."""
        return NX + self._n_band_rows

    def _build(self) -> None:
        st, N = self.settings, self.settings.horizon
        p = ca.DM(self._p)
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        xe = x
        for _ in range(st.n_substeps):
            xe = rk4_expr(rhs_function(), xe, u, p, self.ts_s / st.n_substeps)
        self.F = ca.Function("nmpc_stage", [x, u], [xe], ["x", "u"], ["x_next"])
        xi_fun = structure().phi
        y_fun = outputs_function()

        # Parameters: measured state, z_d,1..N, v_d,0..N−1 (row-major).
        x0 = ca.SX.sym("x0", NX)
        zd = ca.SX.sym("zd", N * NZ)
        vd = ca.SX.sym("vd", N * NU)
        M, c = ca.DM(self._M_s), ca.DM(self._c_s)

        w, g = [], []
        xl = x0
        X, U, XI, VE, Y1, Y2, PK, SIG = [], [], [], [], [], [], [], []
        for l in range(N):
            ul = ca.SX.sym(f"u{l}", NU)
            xn = ca.SX.sym(f"x{l + 1}", NX)
            w += [ul, xn]
            g.append(xn - self.F(xl, ul))
            y = y_fun(xn, p)[1]
            X.append(xn)
            U.append(ul)
            XI.append(xi_fun(xn, p)[0])
            VE.append(ca.mtimes(M, ul) + c)
            Y1.append(y[0])
            Y2.append(y[1])
            PK.append(y[2])
            if self.band is not None:
                sig = ca.SX.sym(f"sigma{l + 1}")
                w.append(sig)
                g += [y[2] + sig, y[2] - sig]   # ≥ p_lo and ≤ p_hi
                SIG.append(sig)
            xl = xn
        m = NLPVariables(x0=x0, x=X, u=U, xi=XI, v_equiv=VE, y1_mw=Y1, y2_mjps=Y2, pressure_kpa=PK,
                         zd=[None] + [zd[l * NZ:(l + 1) * NZ] for l in range(N)],
                         vd=[vd[l * NU:(l + 1) * NU] for l in range(N)], n_stages=N, ts_s=self.ts_s)
        J = 0
        extra_g, self._extra_lbg, self._extra_ubg = [], [], []
        for t in self.cost_terms:
            parts = t.nlp(m)
            if parts.cost is not None:
                J = J + parts.cost
            for expr, lo, hi in parts.constraints:
                extra_g.append(expr)
                self._extra_lbg.append(float(lo))
                self._extra_ubg.append(float(hi))
        if SIG:   # the soft band's exact L1 penalty (its slacks are NLP variables)
            J = J + self.settings.rho * sum(SIG)
        g += extra_g
        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(x0, zd, vd), "f": J, "g": ca.vertcat(*g)}

        ipopt = {"hessian_approximation": "exact", "print_level": 0, "sb": "yes",
                 "tol": st.tol, "acceptable_tol": st.acceptable_tol, "max_iter": st.max_iter,
                 # Keep the box exact: IPOPT otherwise relaxes bounds by 1e-8 relative.
                 "bound_relax_factor": 0.0}
        warm = dict(ipopt, **WARM_START_IPOPT)
        base = {"print_time": False, "error_on_fail": False}
        cold_solver = ca.nlpsol("nmpc_cold", "ipopt", nlp, dict(base, ipopt=ipopt))
        source: Any = nlp
        if st.compile in (True, "auto"):
            lib = _compile_nlp(cold_solver)
            if lib is None and st.compile is True:
                raise RuntimeError("nmpc: compile=true but the NLP functions could not be compiled "
                                   "(no C compiler, or the build failed); use compile=\"auto\" or false")
            if lib is not None:
                source, self.compiled = lib, True
                cold_solver = ca.nlpsol("nmpc_cold", "ipopt", source, dict(base, ipopt=ipopt))
        self._cold = cold_solver
        self._warm = ca.nlpsol("nmpc_warm", "ipopt", source, dict(base, ipopt=warm))
        self.n_w, self.n_g = nlp["x"].shape[0], nlp["g"].shape[0]
        self._bnds = self._bounds()   # constant for the run: not rebuilt in every decide
        self._built = True

    # ---- bounds and guesses ----------------------------------------------------------------
    def _bounds(self):
        N = self.settings.horizon
        lbw = np.concatenate([self.u_min, np.full(NX, -np.inf), np.zeros(self._n_sigma)])
        ubw = np.concatenate([self.u_max, np.full(NX, np.inf), np.full(self._n_sigma, np.inf)])
        lbg_b, ubg_b = np.zeros(NX), np.zeros(NX)
        if self.band is not None:
            lo, hi = self.band
            lbg_b = np.concatenate([lbg_b, [lo, -np.inf]])
            ubg_b = np.concatenate([ubg_b, [np.inf, hi]])
        return (np.tile(lbw, N), np.tile(ubw, N), np.concatenate([np.tile(lbg_b, N), self._extra_lbg]),
                np.concatenate([np.tile(ubg_b, N), self._extra_ubg]))

    def _cold_guess(self, x0: np.ndarray, vd: np.ndarray) -> np.ndarray:
        """Inputs whose quasi-steady outputs are v_d (clipped to the box), states simulated from x0."""
        blocks, x = [], x0
        for l in range(self.settings.horizon):
            u = np.clip(np.linalg.solve(self._M_s, vd[l] - self._c_s), self.u_min, self.u_max)
            x = np.asarray(self.F(x, u)).ravel()
            blocks.append(np.concatenate([u, x, self._sigma_guess(x)]))
        return np.concatenate(blocks)

    def _sigma_guess(self, x: np.ndarray) -> np.ndarray:
        if self.band is None:
            return np.zeros(0)
        pk = float(np.asarray(outputs_function()(x, self._p)[1])[2, 0])
        lo, hi = self.band
        return np.array([max(0.0, lo - pk, pk - hi)])

    def _shift(self, plan: _Plan) -> _Plan:
        """The plan moved one stage ahead; the new last stage repeats the old last input."""
        bw, bg = self.block_w, self.block_g
        w = plan.w.reshape(-1, bw)
        u_last, x_last = w[-1, :NU], w[-1, NU:NU + NX]
        x_new = np.asarray(self.F(x_last, u_last)).ravel()
        last = np.concatenate([u_last, x_new, self._sigma_guess(x_new)])
        ws = np.vstack([w[1:], last]).ravel()
        lx = plan.lam_x.reshape(-1, bw)
        n_stage_g = self.settings.horizon * bg
        lg = plan.lam_g[:n_stage_g].reshape(-1, bg)   # then the terms' rows, kept as they are
        return _Plan(ws, np.vstack([lx[1:], lx[-1:]]).ravel(),
                     np.concatenate([np.vstack([lg[1:], lg[-1:]]).ravel(), plan.lam_g[n_stage_g:]]))

    # ---- Controller protocol -----------------------------------------------------------------
    def reset(self, measurement: Measurement) -> None:
        """Build (and, if selected, compile) the NLP once; forget the previous plan."""
        if not self._built:
            self._build()
        self._plan = None
        self.n_fallbacks = 0

    def get_state(self) -> dict:
        """What a resumed run needs to continue exactly: the last primal-dual plan and the counter."""
        plan = None if self._plan is None else {"w": self._plan.w.copy(), "lam_x": self._plan.lam_x.copy(),
                                                "lam_g": self._plan.lam_g.copy()}
        return {"plan": plan, "n_fallbacks": self.n_fallbacks}

    def set_state(self, state: dict) -> None:
        """Continue from :meth:`get_state` (builds the NLP if needed, instead of :meth:`reset`)."""
        if not self._built:
            self._build()
        plan = state["plan"]
        self._plan = None if plan is None else _Plan(*(np.array(plan[k], dtype=float)
                                                       for k in ("w", "lam_x", "lam_g")))
        self.n_fallbacks = int(state["n_fallbacks"])

    def decide(self, measurement: Measurement, preview: Preview) -> Decision:
        """u (2,) to hold over [t_k, t_k + Ts]; ``info``: ipopt_iter, return_status, t_solve_s,
        slack_kpa (largest σ_l of the solution, 0 without a band), cost (the NLP objective)."""
        t_start = time.perf_counter()
        if preview.dt_s != self.ts_s:   # exact equality first: the check costs nothing per step
            check_preview_spacing(self.ts_s, preview, self.name)
        if not self._built:
            self._build()
        N = self.settings.horizon
        x0 = np.asarray(measurement.x, dtype=float).ravel()
        y1_pu = np.asarray(preview.y1_mw, dtype=float) / self.base_mw
        y2_s = np.asarray(preview.y2_mjps, dtype=float) / self._q_unit
        zd, vd = reference_trajectory(y1_pu, y2_s, N, self.ts_s, self._r)
        par = np.concatenate([x0, zd[1:N + 1].ravel(), vd[:N].ravel()])
        lbw, ubw, lbg, ubg = self._bnds

        shifted = self._shift(self._plan) if self._plan is not None else None
        if shifted is not None and self.settings.warm_start:
            solver = self._warm
            args = dict(x0=shifted.w, lam_x0=shifted.lam_x, lam_g0=shifted.lam_g)
        else:
            solver = self._cold
            args = dict(x0=self._cold_guess(x0, vd))
        args["x0"] = np.clip(args["x0"], lbw, ubw)   # a guess inside the box (the shift keeps it)

        t_solve = time.perf_counter()
        try:
            sol = solver(p=par, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg, **args)
            stats = solver.stats()
            ret = stats.get("return_status", "unknown")
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:   # an evaluation error inside CasADi: treat as a failed solve
            sol, ret, iters = None, f"exception: {exc}".splitlines()[0][:120], -1
        t_solve = time.perf_counter() - t_solve

        status = _STATUS_OK.get(ret, SolveStatus.FALLBACK)
        info: dict[str, Any] = {"ipopt_iter": iters, "return_status": ret, "t_solve_s": t_solve,
                                "warm": solver is self._warm}
        w = None if sol is None else np.asarray(sol["x"]).ravel()
        if w is not None and not np.all(np.isfinite(w)):
            status = SolveStatus.FALLBACK
        if status.is_fallback:
            self.n_fallbacks += 1
            if shifted is not None:
                self._plan = shifted          # keep shifting the last good plan
                u = shifted.w[:NU].copy()
            else:   # failure at the very first step: the quasi-steady input of v_d,0
                self._plan = None
                u = np.linalg.solve(self._M_s, vd[0] - self._c_s)
            info.update(slack_kpa=float("nan"), cost=float("nan"))
        else:
            self._plan = _Plan(w, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
            u = w[:NU].copy()
            wb = w.reshape(-1, self.block_w)
            info.update(slack_kpa=float(wb[:, -1].max()) if self.band is not None else 0.0,
                        cost=float(sol["f"]))
        info["fallbacks"] = self.n_fallbacks
        # The box is a hard limit of the actuator: clip round-off (bound_relax_factor is 0 anyway).
        u = np.clip(u, self.u_min, self.u_max)
        return Decision(u=u, status=status, solve_time_s=time.perf_counter() - t_start, info=info,
                        reason="solver_failed" if status.is_fallback else "")


def from_settings(settings: dict, ctx: ControllerContext) -> NMPC:
    """Scenario factory (``[controller] type = "nmpc"``); keys: the fields of :class:`NMPCSettings`,
    and ``terms`` (``[[controller.terms]]``, as for the LTV-MPC: terms with an NMPC form only).

    Unknown keys and wrong values raise one ValueError listing them all. The input box and the
    pressure band come from ``ctx.constraints``, the model from ``ctx.params``.
    """
    settings = dict(settings)
    entries = settings.pop("terms", None)
    params = ctx.params if ctx.params is not None else TwoSiteParams()
    terms = ()
    if entries is not None:
        from districtfr.controllers.regulation import scenario_terms
        made, problems = scenario_terms(entries, params=params, band_kpa=ctx.constraints.pressure_band_kpa)
        made_names = [t.name for t in made if t.nlp is None]
        problems += [f"term {n!r} has no NMPC form" for n in made_names]
        if problems:
            raise ValueError("invalid nmpc settings: " + "; ".join(problems))
        terms = tuple(made)
    st = parse_settings(settings)
    return NMPC(settings=st, params=params, ts_s=float(ctx.ts_s), constraints=ctx.constraints,
                base_mw=float(ctx.base_mw), terms=terms)
