"""The NMPC baseline's problem written as a do-mpc MPC (orthogonal collocation + IPOPT).

do-mpc (https://www.do-mpc.com) is the Python MPC framework of this field: CasADi models, orthogonal
collocation on finite elements, IPOPT. This module states :mod:`districtfr.controllers.nmpc`'s problem in it,
so that both tools are measured on one problem, in one process (``cosim bench compare``). Needs the
optional extra: ``pip install -e '.[peers]'``.

The same problem as the NMPC (its module docstring):

* **plant**: the one symbolic model (:func:`districtfr.models.twosite.equations.rhs_function`) with the
  scenario's parameters, as a continuous do-mpc model, state x (13), input u (2);
* **horizon** N stages of Ts;
* **cost**: do-mpc's stage term at each interval start k = 0…N−1,
  ``lterm = ‖ξ(x_k) − z_d,k‖²_Q + ‖M u_k + c − v_d,k‖²_R`` (the k = 0 state term is a constant,
  x_0 being the measurement, so this is the NMPC's Σ_{l=1}^{N−1}), and the terminal term
  ``mterm = ‖ξ(x_N) − z_d,N‖²_P`` with the NMPC's P; z_d, v_d as do-mpc time-varying parameters
  from the same :func:`~districtfr.controllers.tracking.reference_trajectory`; no Δu term
  (do-mpc's ``rterm`` left at 0);
* **constraints**: the input box as bounds on u; the pressure band (if any) as two soft
  nonlinear constraints with do-mpc's per-stage slacks and the NMPC's L1 penalty ρ per kPa.
  do-mpc places them at the interval starts k = 0…N−1 (the NMPC at l = 1…N: do-mpc has no terminal
  path constraint; its k = 0 row only moves a slack, x_0 being fixed);
* **applied input**: u_0, held over the step; a failed solve holds the last applied input
  (status FALLBACK, reason ``solver_failed``).

What differs is the tool's own machinery, chosen by ``preset``:

* ``"defaults"``: do-mpc's discretization defaults (Radau collocation of degree 2, one finite element
  per 2-s interval) and IPOPT's defaults through do-mpc (only its output suppressed), do-mpc's
  warm start (the previous solution, unshifted) and bookkeeping (multipliers stored every step);
* ``"tuned"``: its documented levers for this plant: collocation degree 3 on 8 finite elements per
  interval (0.25 s: the NMPC's RK4 uses 0.1 s; the 0.95-Hz swing mode needs h·ω ≲ 1.5 for a
  degree-3 Radau element), multipliers not stored. do-mpc's documented speed-ups that do not
  apply here: the HSL solver MA27 (``set_linear_solver``; not in CasADi's IPOPT on this machine,
  ``Invalid_Option``) and ``compile_nlp`` (gcc -O1 of the exact-Hessian NLP, minutes per build,
  as the NMPC's ``compile`` documents).

``collocation_deg`` / ``collocation_ni`` / ``ipopt`` (a table of IPOPT options) override a preset.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from districtfr.controllers.estimation import EstimatorChoice, OwnEstimatorStage
from districtfr.controllers.tracking import (
    DEFAULT_Q_Z,
    DEFAULT_R,
    default_penalty_per_kpa,
    reference_trajectory,
    terminal_weight,
)
from districtfr.core.contract import (
    TS_S,
    Constraints,
    ControllerContext,
    Decision,
    Measurement,
    Preview,
    SolveStatus,
)
from districtfr.core.schema import parse_settings as parse_schema_settings
from districtfr.core.schema import setting, settings_section
from districtfr.models.twosite.equations import NU, NX, outputs_function, rhs_function
from districtfr.models.twosite.equilibrium import steady_output_map
from districtfr.models.twosite.params import TwoSiteParams, derived
from districtfr.models.twosite.plant import PLANT
from districtfr.models.twosite.structure import structure

NZ = 9
PRESETS = {"defaults": {"collocation_deg": 2, "collocation_ni": 1, "store_lagr_multiplier": True},
           "tuned": {"collocation_deg": 3, "collocation_ni": 8, "store_lagr_multiplier": False}}
_IPOPT_QUIET = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}


def require_dompc():
    """The ``do_mpc`` module, or an ImportError that says how to install it."""
    try:
        with warnings.catch_warnings():
            # do-mpc announces its optional features (OPC UA, PyTorch, ONNX) on import: not used here
            warnings.filterwarnings("ignore", message=r".*(opcua|approximateMPC|PyTorch|ONNX).*")
            import do_mpc
    except ImportError as exc:   # the optional extra is missing
        raise ImportError("the do-mpc peer needs do-mpc: pip install -e '.[peers]'") from exc
    return do_mpc


def dompc_available() -> bool:
    try:
        require_dompc()
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class DoMPCSettings(EstimatorChoice):
    """Settings of the do-mpc peer (``[controller] type = "dompc"``), weights as the NMPC's."""

    horizon: int = setting(5, "int", min=1, doc="N, prediction stages of Ts")
    Q_z: tuple[float, ...] = setting(DEFAULT_Q_Z, "floats", length=NZ, min=0.0, doc="diagonal weight on ξ")
    R: tuple[float, ...] = setting(DEFAULT_R, "floats", length=NU, scalar=True, min=0.0, min_exclusive=True,
                                   doc="diagonal weight on (M u + c − v_d); one number: R·I")
    penalty_per_kpa: float | None = setting(None, "float", unit="1/kPa", min=0.0, min_exclusive=True,
                                            doc="ρ of the soft band (default: the NMPC's)")
    preset: str = setting("tuned", "str", choices=tuple(PRESETS), doc="do-mpc discretization preset")
    collocation_deg: int | None = setting(None, "int", min=1, doc="collocation degree (default: the preset's)")
    collocation_ni: int | None = setting(None, "int", min=1,
                                         doc="collocation intervals per stage (default: the preset's)")
    ipopt: dict = setting(None, "table", doc="extra IPOPT options (names without the ipopt. prefix)")

    def __post_init__(self) -> None:
        if self.ipopt is None:
            object.__setattr__(self, "ipopt", {})

    def resolved(self) -> dict:
        p = dict(PRESETS[self.preset])
        if self.collocation_deg is not None:
            p["collocation_deg"] = int(self.collocation_deg)
        if self.collocation_ni is not None:
            p["collocation_ni"] = int(self.collocation_ni)
        return p


#: the settings class the scenario parser validates ``[controller] type = "dompc"`` against
SETTINGS = DoMPCSettings
if __doc__ is not None:   # the key table, from the schema (python -OO strips docstrings)
    __doc__ += ("\nScenario settings (generated from :class:`DoMPCSettings`):\n\n"
                + settings_section(DoMPCSettings).doc_table() + "\n")


def parse_settings(settings: dict[str, Any]) -> DoMPCSettings:
    """Validate scenario settings; every problem is listed at once (ValueError)."""
    st, problems = parse_schema_settings(DoMPCSettings, settings)
    if problems:
        raise ValueError("invalid dompc settings: " + "; ".join(problems))
    return st


class DoMPC(OwnEstimatorStage):
    """The NMPC's problem as a do-mpc MPC (module docstring). Controller protocol; built at
    :meth:`reset` (do-mpc's ``setup``), once."""

    name = "dompc"
    info_keys = ("ipopt_iter", "return_status", "t_solve_s", "slack_kpa", "fallbacks")

    def __init__(self, settings: DoMPCSettings = DoMPCSettings(), params: TwoSiteParams | None = None,
                 ts_s: float = TS_S, constraints: Constraints | None = None,
                 base_mw: float | None = None) -> None:
        constraints = constraints if constraints is not None else PLANT.default_constraints
        self.settings = settings
        self.params = params if params is not None else TwoSiteParams()
        self.ts_s = float(ts_s)
        self.base_mw = self.params.base_mw if base_mw is None else float(base_mw)
        self.N = int(settings.horizon)
        self.preview_length = self.N + 1
        self.P = terminal_weight(settings.Q_z, settings.R, self.ts_s)
        self.rho = (float(settings.penalty_per_kpa) if settings.penalty_per_kpa is not None
                    else default_penalty_per_kpa(settings.Q_z))
        self._r = structure().normal_form.relative_degree
        self._p = np.asarray(self.params.vector(), dtype=float)
        M, c = steady_output_map(self.params)
        self._q_unit = derived(self.params).q_unit_mjps
        # (y1, y2) in p.u. and units of Q_r, as the NMPC's input term
        self._M = M / np.array([[1.0], [self._q_unit]])
        self._c = c / np.array([1.0, self._q_unit])
        limits = constraints.for_inputs(PLANT.inputs)
        self.u_min = np.asarray(limits.u_min, dtype=float)
        self.u_max = np.asarray(limits.u_max, dtype=float)
        self.band = constraints.pressure_band_kpa
        self.mpc = None
        self._u_prev: np.ndarray | None = None
        self.n_fallbacks = 0

    # ---- construction ----------------------------------------------------------------------
    def _build(self) -> None:
        do_mpc = require_dompc()
        st, N = self.settings, self.N
        model = do_mpc.model.Model("continuous", "SX")
        x = model.set_variable("_x", "x", shape=(NX, 1))
        u = model.set_variable("_u", "u", shape=(NU, 1))
        zd = model.set_variable("_tvp", "zd", shape=(NZ, 1))
        vd = model.set_variable("_tvp", "vd", shape=(NU, 1))
        p = ca.DM(self._p)
        model.set_expression("p_kpa", outputs_function()(x, p)[1][2])
        model.set_rhs("x", rhs_function()(x, u, p))
        model.setup()
        # the cost in the set-up model's own symbols (do-mpc rebuilds its variable structures)
        x, u, zd, vd = model.x["x"], model.u["u"], model.tvp["zd"], model.tvp["vd"]
        xi = structure().phi(x, p)[0]

        mpc = do_mpc.controller.MPC(model)
        res = st.resolved()
        mpc.settings.n_horizon = N
        mpc.settings.t_step = self.ts_s
        mpc.settings.n_robust = 0
        mpc.settings.state_discretization = "collocation"
        mpc.settings.collocation_type = "radau"
        mpc.settings.collocation_deg = res["collocation_deg"]
        mpc.settings.collocation_ni = res["collocation_ni"]
        mpc.settings.store_full_solution = False
        mpc.settings.store_lagr_multiplier = res["store_lagr_multiplier"]
        mpc.settings.nlpsol_opts = dict(_IPOPT_QUIET, **{f"ipopt.{k}": v for k, v in st.ipopt.items()})
        Lq = np.sqrt(np.asarray(st.Q_z))
        Lr = np.sqrt(np.asarray(st.R))
        lterm = (ca.sumsqr(Lq * (xi - zd))
                 + ca.sumsqr(Lr * (ca.mtimes(ca.DM(self._M), u) + ca.DM(self._c) - vd)))
        e = xi - zd
        mterm = ca.bilin(ca.DM(self.P), e, e)
        mpc.set_objective(mterm=mterm, lterm=lterm)
        mpc.set_rterm(u=np.zeros(NU))   # no Δu term, as the NMPC (said, not left to a default)
        mpc.bounds["lower", "_u", "u"] = self.u_min
        mpc.bounds["upper", "_u", "u"] = self.u_max
        if self.band is not None:
            lo, hi = (float(b) for b in self.band)
            pk = model.aux["p_kpa"]
            mpc.set_nl_cons("p_hi", pk, ub=hi, soft_constraint=True, penalty_term_cons=self.rho)
            mpc.set_nl_cons("p_lo", -pk, ub=-lo, soft_constraint=True, penalty_term_cons=self.rho)
        self._tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda t_now: self._tvp)
        with warnings.catch_warnings():
            # do-mpc's setup calls numpy functions on CasADi values (CasADi's legacy-mode notice)
            warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
            mpc.setup()
        self.mpc = mpc

    def _references(self, preview: Preview):
        y1 = np.asarray(preview.y1_mw, dtype=float) / self.base_mw
        y2 = np.asarray(preview.y2_mjps, dtype=float) / self._q_unit
        return reference_trajectory(y1, y2, self.N, self.ts_s, self._r)

    def _steady_input(self, vd0: np.ndarray) -> np.ndarray:
        return np.clip(np.linalg.solve(self._M, vd0 - self._c), self.u_min, self.u_max)

    # ---- Controller protocol -----------------------------------------------------------------
    def reset(self, measurement: Measurement) -> None:
        """Build (once) and start from the measured state with the quasi-steady input of its
        outputs as do-mpc's initial guess (all collocation points at x, all inputs at u)."""
        if self.mpc is None:
            self._build()
        x = np.asarray(measurement.x, dtype=float).reshape(-1, 1)
        v0 = np.array([measurement.y1_mw / self.base_mw, measurement.y2_mjps / self._q_unit])
        u0 = self._steady_input(v0)
        self.mpc.reset_history()
        self.mpc.x0 = x
        self.mpc.u0 = u0.reshape(-1, 1)
        self.mpc.set_initial_guess()
        self._u_prev = u0
        self.n_fallbacks = 0

    def decide(self, measurement: Measurement, preview: Preview) -> Decision:
        t_start = time.perf_counter()
        if self.mpc is None:
            self.reset(measurement)
        zd, vd = self._references(preview)
        N = self.N
        for k in range(N + 1):
            self._tvp["_tvp", k, "zd"] = zd[k]
            self._tvp["_tvp", k, "vd"] = vd[min(k, N - 1)]
        x0 = np.asarray(measurement.x, dtype=float).reshape(-1, 1)
        t0 = time.perf_counter()
        try:
            u = np.asarray(self.mpc.make_step(x0), dtype=float).ravel()
            stats = self.mpc.solver_stats
            ret, iters = str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1))
        except RuntimeError as exc:   # an evaluation error inside CasADi: a failed solve
            u, ret, iters = None, f"exception: {exc}".splitlines()[0][:120], -1
        t_solve = time.perf_counter() - t0
        status = {"Solve_Succeeded": SolveStatus.OK,
                  "Solved_To_Acceptable_Level": SolveStatus.OK_INACCURATE}.get(
                      ret, SolveStatus.FALLBACK)
        info: dict[str, Any] = {"ipopt_iter": iters, "return_status": ret, "t_solve_s": t_solve}
        if u is None or u.shape != (NU,) or not np.all(np.isfinite(u)):
            status = SolveStatus.FALLBACK
        if status.is_fallback:
            self.n_fallbacks += 1
            u = self._u_prev if self._u_prev is not None else self._steady_input(vd[0])
            info["slack_kpa"] = float("nan")
        else:
            eps = (np.asarray(ca.vertcat(*self.mpc.opt_x_num["_eps", :, 0])).ravel()
                   if self.band is not None else np.zeros(0))
            info["slack_kpa"] = float(np.max(eps)) if eps.size else 0.0
        info["fallbacks"] = self.n_fallbacks
        u = np.clip(u, self.u_min, self.u_max)
        self._u_prev = u
        return Decision(u=u, status=status, solve_time_s=time.perf_counter() - t_start, info=info,
                        reason="solver_failed" if status.is_fallback else "")


def from_settings(settings: dict, ctx: ControllerContext) -> DoMPC:
    """Scenario factory (``[controller] type = "dompc"``); keys: the fields of :class:`DoMPCSettings`.
    The input box and pressure band come from ``ctx.constraints``, the model from ``ctx.params``."""
    st = parse_settings(dict(settings))
    require_dompc()
    params = ctx.params if ctx.params is not None else TwoSiteParams()
    return DoMPC(st, params, float(ctx.ts_s), ctx.constraints,
                 None if ctx.base_mw is None else float(ctx.base_mw))
