"""Nominal trajectory and stage sensitivities for the whole horizon in one compiled call (paper Sec. III-B).

From the measured state x_k and a plan v̄_0 … v̄_{N−1} (held per stage of Ts), integrate the plant with
the inner loop active continuously (ẋ = f(x) + G(x)·A(x)⁻¹(−b(x) + s(z(x), v̄_l))) by classical RK4
at sub-steps of ``substep_s``, and differentiate that RK4 map exactly.

Only S·M_x and S·M_v are needed per stage (S selects w = (x3, x8, x7, x11 + x12); M_x = ∂x(Ts)/∂x(0),
M_v = ∂x(Ts)/∂v of the discrete map), so the derivative is taken in reverse mode: 4 adjoints
λ (4 × 13) swept backwards through the stage's sub-steps, not 15 tangents forwards. For one RK4 step
k₁ = f(x), k₂ = f(x + h/2·k₁), k₃ = f(x + h/2·k₂), k₄ = f(x + h·k₃),
x⁺ = x + h/6·(k₁ + 2k₂ + 2k₃ + k₄), with J_i, B_i the Jacobians of the field at the i-th stage
point, the transpose of its tangent map is

    k̄₄ = h/6·λ,              ȳ₄ = k̄₄J₄,
    k̄₃ = h/3·λ + h·ȳ₄,       ȳ₃ = k̄₃J₃,
    k̄₂ = h/3·λ + h/2·ȳ₃,     ȳ₂ = k̄₂J₂,
    k̄₁ = h/6·λ + h/2·ȳ₂,     ȳ₁ = k̄₁J₁,
    λ⁻ = λ + ȳ₁ + ȳ₂ + ȳ₃ + ȳ₄,   v̄ += Σ k̄_i B_i,

started from λ = S at the stage end and v̄ = 0; at the stage start λ = S·M_x and v̄ = S·M_v, the same
numbers as forward-mode differentiation of the RK4 map (the variational equation integrated by the
same RK4) up to round-off. The nominal (13 states) runs first over the whole horizon; each stage's
backward sweep re-evaluates (f, J, B) at its stage points from the stored sub-step starts.

* default (correct): J = ∂f_cl/∂x, B = ∂f_cl/∂v, the sensitivities of the closed-loop nominal;
* ``authors_open_chain=True`` (replication of a defect of the authors' code): the z-block is
  linearized as the *open* integrator chains. In x coordinates that is the flow of
  ẋ = f(x) + G·A⁻¹(−b + σ) with σ(t) = s(z̄(t), v̄) frozen along the nominal and δσ = δv:
  J = ∂f_σ/∂x, B = ∂f_σ/∂σ at each stage point (the z-rows then obey δż = A_o δz + B_o δv, their
  equation). The sweep above is the transpose of the same linear recursion, so it gives their
  numbers too.

Per stage the paper's matrices (Eq. (11)) follow as [F_z F_w] = S·M_x·T⁻¹ with T = ∂Φ/∂x at the
stage start and G_w = S·M_v; the remainder w̃_{l+1} = w̄_{l+1} − F_z z̄_l − F_w w̄_l − G_w v̄_l
(Eq. (13)).

Cost (N = 5, Ts = 2 s, h = 0.05 s; :func:`benchmark` times a call): the previous forward-mode
build took 23.5k CasADi instructions a sub-step (f, J, B and J·[M_x M_v] for 13 + 169 + 26 states
at four stage points) and 0.68 ms a horizon (compiled call, median); this one takes 11.2k
(nominal 1.9k, four (f, J, B) 4 × 1.7k, backward recursion 2.5k) and 0.28 ms. Each step measured
in one process against the previous build:

* (f, J, B) as one small C function called four times a sub-step: inlining four copies into the
  sub-step (128 kB of code, past the instruction cache) cost 0.63 ms against 0.32 ms;
* reverse instead of forward mode, both with that shared function: 0.32 against 0.56 ms;
* parameter-only subexpressions hoisted out of the sub-step loop, divisions by them becoming
  products with a reciprocal computed once (288 of 298 divisions): 0.72 → 0.65 ms (inlined build);
* common subexpressions of the field merged before differentiating (the Lie derivatives repeat
  sin/cos and products), then the cheaper of CasADi's forward/reverse-coloured Jacobians
  (f, J, B: 3958 → 1694 instructions): 0.32 → 0.28 ms;
* the solves for [F_z F_w] and the remainders in the same C call: 27 µs of numpy less a step.

Tried and not kept: storing J, B on the forward pass instead of re-evaluating them backwards
(0.31 ms); the (f, J, B) calls as SX call nodes instead of MX (−1.5 %); the stages' sweeps on the
two cores (OpenMP map in the generated C 0.20–0.23 ms on an idle machine, but 6–12 ms median while
one other process keeps a core busy; CasADi's thread map 0.36 ms).

The whole horizon is one CasADi function; it is compiled to C once and cached on disk (the
generated code takes the parameter vector and the inner-loop gains as inputs, so one build serves
every setting).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from districtfr.core.contract import TS_S
from districtfr.core.native import BufferFunction, compile_function

from .transform import NV, NW, NZ, inner_loop_symbols, phi_jacobian_function, selection_matrix

NX = 13
#: RK4 sub-step of the prediction [s]: the 0.95-Hz zero-dynamics mode and the −20 1/s lags need
#: h ≲ 0.1 s; 0.05 s gives ≈ 3e-5 error per 2-s stage
DEFAULT_SUBSTEP_S = 0.05
#: RK4 sub-step of the controller's sensitivities [s] (the nominal keeps DEFAULT_SUBSTEP_S; a
#: :class:`HorizonLinearizer` differentiates its own RK4 map exactly unless given one). Measured
#: in closed loop through the FMU, against exact sensitivities (0.05 s): the Fig. 6 and Figs. 8–9
#: (u1 ≤ 0.6) runs' metrics (y1 RMS, y2 RMS, PJM, band excursion and time outside) equal to 5
#: digits, y1 within 1.5e-5 MW and u within 2.1e-6 at 0.1 s (4.7e-5 MW, 1.4e-5 at 2/15 s); the
#: linearization 0.33 → 0.22 ms (0.20 ms at 2/15 s). 0.1 s keeps a margin to RK4's stability
#: limit for the −20 1/s modes (2.785/20 = 0.139 s); the sensitivities move by ≈ 1e-2 of their
#: largest entry (16× the exact ones' own RK4 error: fourth order)
DEFAULT_SENS_SUBSTEP_S = 0.1
#: the horizon function's flags (then without -march=native). Measured (N = 5, one process,
#: interleaved, µs a call): -O2 183, -O3 172, -O3 -fno-semantic-interposition 164 (the generated
#: sub-functions are exported symbols of a shared library, so without it calls between them cannot
#: be inlined), -funroll-loops or -fipa-pta nothing more; outputs equal to round-off (≤ 2e-15 of
#: each output's largest entry, 2e-13 for z)
HORIZON_FLAGS = (("-O3", "-march=native", "-fno-semantic-interposition"), ("-O3", "-fno-semantic-interposition"),
                 ("-O3",))
_NADJ = NW * NX + NW * NV   # adjoint state of a backward sweep: vec(λ) (4 × 13), vec(v̄) (4 × 2)


def hoist_invariants(fun: ca.Function, n_var: int, name: str) -> tuple[ca.Function, ca.Function]:
    """Split the SX function ``fun(var_1…var_n, const…)`` into ``kernel(var_1…var_n, K)`` and
    ``prep(const…) -> K``.

    Every subexpression of the constant inputs only (parameters, gains) that a varying operation
    uses is computed once, in ``prep``, instead of at every call of the kernel; a division of a
    varying value by such a subexpression becomes a product with its reciprocal (also in ``prep``).
    The operations are otherwise those of ``fun``, in its order: results equal to round-off.
    """
    ins = [ca.SX.sym(fun.name_in(i), fun.nnz_in(i)) for i in range(fun.n_in())]
    outs = [[ca.SX(0)] * fun.nnz_out(i) for i in range(fun.n_out())]
    regs = {}          # work register -> (expr, varying, defining instruction, numeric constant)
    k_expr, k_sym, k_idx = [], [], {}

    def hoisted(key, expr):
        if key not in k_idx:
            k_idx[key] = len(k_expr)
            k_expr.append(expr)
            k_sym.append(ca.SX.sym(f"k{len(k_sym)}"))
        return k_sym[k_idx[key]]

    def use(r):
        e, varying, d, num = regs[r]
        return e if (varying or num) else hoisted(d, e)

    for k in range(fun.n_instructions()):
        op, i, o = fun.instruction_id(k), fun.instruction_input(k), fun.instruction_output(k)
        if op == ca.OP_INPUT:
            regs[o[0]] = (ins[i[0]][i[1]], i[0] < n_var, k, False)
        elif op == ca.OP_OUTPUT:
            outs[o[0]][o[1]] = use(i[0])
        elif op == ca.OP_CONST:
            regs[o[0]] = (ca.SX(fun.instruction_constant(k)), False, k, True)
        elif op == ca.OP_CALL or len(i) not in (1, 2):
            raise NotImplementedError(f"{fun.name()}: operation {op} cannot be hoisted")
        else:
            args = [regs[j] for j in i]
            if not any(a[1] for a in args):          # constant: stays symbolic in the inputs
                e = (ca.SX.unary(op, args[0][0]) if len(i) == 1
                     else ca.SX.binary(op, args[0][0], args[1][0]))
                regs[o[0]] = (e, False, k, False)
                continue
            if op == ca.OP_DIV and args[0][1] and not args[1][1] and not args[1][3]:
                e = args[0][0] * hoisted(("1/", args[1][2]), 1 / args[1][0])
            elif len(i) == 1:
                e = ca.SX.unary(op, use(i[0]))
            else:
                e = ca.SX.binary(op, use(i[0]), use(i[1]))
            regs[o[0]] = (e, True, k, False)
    K = ca.vertcat(*k_sym) if k_sym else ca.SX(0, 1)
    kernel = ca.Function(name, ins[:n_var] + [K],
                         [ca.SX(fun.sparsity_out(j), ca.vertcat(*nz)) if nz else ca.SX(fun.sparsity_out(j))
                          for j, nz in enumerate(outs)],
                         [fun.name_in(i) for i in range(n_var)] + ["K"],
                         [fun.name_out(j) for j in range(fun.n_out())])
    prep = ca.Function(name + "_prep", ins[n_var:], [ca.vertcat(*k_expr) if k_expr else ca.SX(0, 1)],
                       [fun.name_in(i) for i in range(n_var, fun.n_in())], ["K"])
    return kernel, prep


def _field_jacobians(authors_open_chain: bool) -> ca.Function:
    """``(x, v, p, c) -> (f, J, B)``: the closed-loop field and the Jacobians the sensitivities use.

    Common subexpressions are merged before differentiating; of CasADi's forward- and reverse-
    coloured Jacobians the one with fewer instructions is taken (same values to round-off).
    """
    s = inner_loop_symbols()
    if authors_open_chain:
        field, arg = ca.cse(s.xdot_sigma), ca.vertcat(s.x, s.sig)
        at = ca.vertcat(s.x, ca.Function("sigma", [s.x, s.v, s.p, s.c], [s.sigma])(s.x, s.v, s.p, s.c))
    else:
        field, arg = ca.cse(s.xdot_cl), ca.vertcat(s.x, s.v)
        at = arg
    best = None
    for w in (0.0, 1.0):
        g = ca.Function("g", [arg, s.p, s.c], [field], {"ad_weight": w, "ad_weight_sp": w})
        a = ca.SX.sym("a", arg.numel())
        jac = g.jacobian()(a, s.p, s.c, 0)[0]
        cand = ca.Function("fj", [a, s.p, s.c], ca.cse([g(a, s.p, s.c), jac]))
        if best is None or cand.n_instructions() < best.n_instructions():
            best = cand
    f, JJ = best(at, s.p, s.c)
    return ca.Function("fJB", [s.x, s.v, s.p, s.c], ca.cse([f, JJ[:, :NX], JJ[:, NX:]]),
                       ["x", "v", "p", "c"], ["f", "J", "B"])


def _nominal_substep(h: float) -> ca.Function:
    """One RK4 step of the nominal: ([x; m], v, p, c) -> [x⁺; min(m, |det A(x)|)]."""
    s = inner_loop_symbols()
    f = ca.Function("f", [s.x, s.v, s.p, s.c], [s.xdot_cl])
    detA = ca.Function("detA", [s.x, s.p], [s.detA])
    a = ca.SX.sym("a", NX + 1)
    v, p, c = ca.SX.sym("v", NV), ca.SX.sym("p", s.p.numel()), ca.SX.sym("c", s.c.numel())
    x = a[:NX]
    k1 = f(x, v, p, c)
    k2 = f(x + h / 2 * k1, v, p, c)
    k3 = f(x + h / 2 * k2, v, p, c)
    k4 = f(x + h * k3, v, p, c)
    nxt = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # regularity of Φ: |det A| at the sub-step start, folded into a running minimum
    mind = ca.fmin(a[NX], ca.fabs(detA(x, p)))
    return ca.Function("nominal", [a, v, p, c], ca.cse([ca.vertcat(nxt, mind)]))


def _adjoint_combine(h: float, J_sp: ca.Sparsity, B_sp: ca.Sparsity) -> ca.Function:
    """The backward RK4 recursion of the module docstring:
    (vec(λ), vec(v̄), J₁…J₄, B₁…B₄) -> (vec(λ⁻), vec(v̄ + Σ k̄_i B_i)), structural zeros of J, B
    skipped."""
    acc = ca.SX.sym("acc", _NADJ)
    J = [ca.SX.sym(f"J{i + 1}", J_sp) for i in range(4)]
    B = [ca.SX.sym(f"B{i + 1}", B_sp) for i in range(4)]
    lam = ca.reshape(acc[:NW * NX], NW, NX)
    vbar = ca.reshape(acc[NW * NX:], NW, NV)
    kb4 = h / 6 * lam
    y4 = ca.mtimes(kb4, J[3])
    kb3 = h / 3 * lam + h * y4
    y3 = ca.mtimes(kb3, J[2])
    kb2 = h / 3 * lam + h / 2 * y3
    y2 = ca.mtimes(kb2, J[1])
    kb1 = h / 6 * lam + h / 2 * y2
    y1 = ca.mtimes(kb1, J[0])
    lam_prev = lam + y1 + y2 + y3 + y4
    vbar_prev = vbar + sum(ca.mtimes(kb, Bi) for kb, Bi in zip((kb1, kb2, kb3, kb4), B))
    return ca.Function("ltv_adjoint_rk4", [acc, *J, *B],
                       ca.cse([ca.densify(ca.vertcat(ca.vec(lam_prev), ca.vec(vbar_prev)))]))


def substep_counts(ts_s: float, substep_s: float, sens_substep_s: float | None) -> tuple[int, int]:
    """(nominal sub-steps, sensitivity sub-steps) per stage of ``ts_s``.

    The sensitivity sub-steps start at nominal sub-step starts, so their number must divide the
    nominal's: the nominal gets the smallest multiple of it not coarser than ``substep_s``.
    """
    n_sub = max(1, math.ceil(ts_s / substep_s - 1e-9))
    if sens_substep_s is None:
        return n_sub, n_sub
    n_sens = max(1, math.ceil(ts_s / sens_substep_s - 1e-9))
    return n_sens * math.ceil(n_sub / n_sens - 1e-9), n_sens


def build_horizon_function(n_stages: int, ts_s: float, substep_s: float = DEFAULT_SUBSTEP_S,
                           authors_open_chain: bool = False,
                           sens_substep_s: float | None = None) -> ca.Function:
    """``ltv_horizon(x0[13], V[2×N], p, c[9]) -> (X[13×(N+1)], FzFwT[13×4N], GwT[2×4N],
    w_tilde[4×N], min_det, Z[9×(N+1)], W[4×(N+1)])``.

    X holds the nominal states at the stage boundaries; per stage l, columns 4l…4l+3 of FzFwT and
    GwT are [F_z F_w]ᵀ = T⁻ᵀ·(S·∂x(Ts)/∂x(0))ᵀ (T = ∂Φ/∂x at the stage start, solved by QR) and
    G_wᵀ = (S·∂x(Ts)/∂v)ᵀ, column l of w_tilde the remainder w̃_{l+1}; min_det is the minimum
    |det A(x)| over all sub-step starts (the regularity of Φ along the nominal); Z, W are Φ(X) = (z, w)
    at the stage boundaries (node l in column l). All in one compiled call: CasADi's virtual machine
    took 60 µs for Φ, numpy 27 µs for the solves and remainders.

    ``sens_substep_s`` (default: ``substep_s``) is the RK4 step of the sensitivities: a coarser one
    differentiates RK4 steps of that length started at every r-th nominal sub-step start (r the
    ratio), i.e. the derivatives of a coarser integration of the same field along the same nominal
    (O(h_s⁴) from the exact ones; the nominal, the remainders w̃ and so the prediction at the
    nominal plan are unchanged). The nominal's sub-step is refined if needed so that r is an
    integer (:func:`substep_counts`).
    """
    n_sub, n_sens = substep_counts(ts_s, substep_s, sens_substep_s)
    h, r = ts_s / n_sub, n_sub // n_sens
    hs = ts_s / n_sens
    s = inner_loop_symbols()
    nom, nom_prep = hoist_invariants(_nominal_substep(h), 2, "ltv_nominal_rk4")
    fjb, fjb_prep = hoist_invariants(_field_jacobians(authors_open_chain), 2, "ltv_field_jac")
    comb = _adjoint_combine(hs, fjb.sparsity_out(1), fjb.sparsity_out(2))

    # one backward sub-step: (f, J, B) at the four stage points from the sub-step start x
    acc, x = ca.MX.sym("acc", _NADJ), ca.MX.sym("x", NX)
    v, K = ca.MX.sym("v", NV), ca.MX.sym("K", fjb.nnz_in(2))
    f1, J1, B1 = fjb(x, v, K)
    f2, J2, B2 = fjb(x + hs / 2 * f1, v, K)
    f3, J3, B3 = fjb(x + hs / 2 * f2, v, K)
    _, J4, B4 = fjb(x + hs * f3, v, K)
    back = ca.Function("ltv_adjoint_substep", [acc, x, v, K],
                       [comb(acc, J1, J2, J3, J4, B1, B2, B3, B4)])
    # one stage's sweep, from its n_sens sensitivity sub-step starts (last first) among its n_sub
    # nominal ones; λ = S at the stage end
    Xst, vst, Kst = ca.MX.sym("Xst", NX, n_sub), ca.MX.sym("v", NV), ca.MX.sym("K", fjb.nnz_in(2))
    S = selection_matrix()
    seed = np.concatenate([S.ravel(order="F"), np.zeros(NW * NV)])
    sweep = back.mapaccum("ltv_adjoint_sweep", n_sens)(
        seed, Xst[:, list(range(r * (n_sens - 1), -1, -r))], vst, Kst)
    stage = ca.Function("ltv_adjoint_stage", [Xst, vst, Kst], [sweep[:, -1]])

    x0 = ca.MX.sym("x0", NX)
    V = ca.MX.sym("V", NV, n_stages)
    p = ca.MX.sym("p", s.p.numel())
    c = ca.MX.sym("c", s.c.numel())
    # the nominal over the whole horizon, every sub-step start kept
    Vsub = ca.horzcat(*[ca.repmat(V[:, l], 1, n_sub) for l in range(n_stages)])
    A = nom.mapaccum("ltv_nominal", n_stages * n_sub)(ca.vertcat(x0, np.inf), Vsub, nom_prep(p, c))
    Xall = ca.horzcat(x0, A[:NX, :])
    mind = A[NX, -1]
    R = stage.map(n_stages)(Xall[:, :n_stages * n_sub], V, fjb_prep(p, c))      # (_NADJ, N)
    Xs = Xall[:, [l * n_sub for l in range(n_stages + 1)]]
    Z, W, T = phi_jacobian_function().map(n_stages + 1)(Xs, p)
    FzFwT, GwT, w_tilde = [], [], []
    for l in range(n_stages):
        SMx = ca.reshape(R[:NW * NX, l], NW, NX)          # S·M_x
        SMv = ca.reshape(R[NW * NX:, l], NW, NV)          # S·M_v = G_w
        # [F_z F_w] = S·M_x·T⁻¹  ⇔  Tᵀ·[F_z F_w]ᵀ = (S·M_x)ᵀ
        FT = ca.solve(T[:, NX * l:NX * (l + 1)].T, SMx.T, "qr")
        FzFwT.append(FT)
        GwT.append(SMv.T)
        w_tilde.append(W[:, l + 1] - ca.mtimes(FT.T, ca.vertcat(Z[:, l], W[:, l]))
                       - ca.mtimes(SMv, V[:, l]))
    name = "ltv_horizon_adj_open" if authors_open_chain else "ltv_horizon_adj"
    if n_sens != n_sub:
        name += f"_s{n_sens}"
    # dense outputs: the buffer interface below writes an output's stored entries only
    outs = [ca.densify(o) for o in (Xs, ca.horzcat(*FzFwT), ca.horzcat(*GwT), ca.horzcat(*w_tilde),
                                    mind, Z, W)]
    return ca.Function(name, [x0, V, p, c], outs, ["x0", "V", "p", "c"],
                       ["X", "FzFwT", "GwT", "w_tilde", "min_det", "Z", "W"])


@functools.lru_cache(maxsize=None)
def horizon_function(n_stages: int, ts_s: float, substep_s: float = DEFAULT_SUBSTEP_S,
                     authors_open_chain: bool = False, compiled: bool = True,
                     sens_substep_s: float | None = None) -> ca.Function:
    """The (cached, by default compiled) horizon function of :func:`build_horizon_function`."""
    f = build_horizon_function(n_stages, ts_s, substep_s, authors_open_chain, sens_substep_s)
    return compile_function(f, kind="ltv_mpc", flag_sets=HORIZON_FLAGS) if compiled else f


@dataclass
class Linearization:
    """Nominal trajectory and the LTV model of w along it, for stages l = 0…N−1.

    Shapes: ``X`` (N+1, 13) nominal states; ``z`` (N+1, 9), ``w`` (N+1, 4) their coordinates;
    ``V`` (N, 2) the plan it was integrated with; ``Fz`` (N, 4, 9), ``Fw`` (N, 4, 4), ``Gw`` (N, 4, 2)
    (paper Eq. (11)); ``w_tilde`` (N, 4) the remainder w̃_{l+1} (Eq. (13)); ``min_abs_det_A`` the
    smallest |det A(x)| along the nominal; ``finite`` whether everything is finite.
    """

    X: np.ndarray
    z: np.ndarray
    w: np.ndarray
    V: np.ndarray
    Fz: np.ndarray
    Fw: np.ndarray
    Gw: np.ndarray
    w_tilde: np.ndarray
    min_abs_det_A: float
    finite: bool


class HorizonLinearizer:
    """Evaluates the nominal and its sensitivities: ``lin = HorizonLinearizer(...)(x0, V)``.

    ``params_vector`` is the prediction model's parameter vector, ``gains`` (9,) the inner-loop gains.
    ``reuse_buffers=True`` writes every call's results into the same preallocated memory (the
    arrays of a returned :class:`Linearization` are overwritten by the next call: for a caller that
    is done with a linearization before asking for the next, as the controller's step is); by
    default each call returns fresh arrays.
    """

    def __init__(self, n_stages: int, ts_s: float, params_vector, gains, *,
                 substep_s: float = DEFAULT_SUBSTEP_S, authors_open_chain: bool = False,
                 compiled: bool = True, sens_substep_s: float | None = None,
                 reuse_buffers: bool = False) -> None:
        self.n_stages = N = int(n_stages)
        self.fun = horizon_function(self.n_stages, float(ts_s), float(substep_s),
                                    bool(authors_open_chain), bool(compiled),
                                    None if sens_substep_s is None else float(sens_substep_s))
        self.p = np.ascontiguousarray(params_vector, dtype=float)
        self.c = np.ascontiguousarray(gains, dtype=float)
        self.S = selection_matrix()
        # CasADi's buffer interface: the function reads and writes numpy memory directly
        # (0.2 µs a call instead of ≈ 16 µs of argument conversion plus ≈ 10 µs per output)
        for i in range(self.fun.n_out()):
            if not self.fun.sparsity_out(i).is_dense():
                raise RuntimeError(f"{self.fun.name()}: output {i} is not dense")
        self._x0 = np.zeros(NX)
        self._V = np.zeros((self.n_stages, NV))
        self._inputs = [self._x0, self._V, self.p, self.c]
        self._native = None
        # all outputs in one block of memory, in output order: X (N+1, 13), [F_z F_w] (N, 4, 13),
        # G_w (N, 4, 2), w̃ (N, 4), min_det (1,), z (N+1, 9), w (N+1, 4) — each the C-order view of
        # the function's column-major output; X … w̃ are contiguous, so one isfinite covers them
        self._shapes = ((N + 1, NX), (N, NW, NX), (N, NW, NV), (N, NW), (1,), (N + 1, NZ), (N + 1, NW))
        self._offsets = np.cumsum([0] + [math.prod(sh) for sh in self._shapes]).tolist()
        self._reuse = bool(reuse_buffers)
        self._out = self._new_outputs() if self._reuse else None

    def _new_outputs(self):
        flat = np.empty(self._offsets[-1])
        views = tuple(flat[a:b].reshape(sh) for a, b, sh in
                      zip(self._offsets, self._offsets[1:], self._shapes))
        if self._native is None:
            self._native = BufferFunction(self.fun, self._inputs, views)
        else:
            self._native.bind_outputs(views)
        return flat, views

    def _call(self, x0, V):
        """(flat block, the outputs as arrays viewing it) after one evaluation at (x0, V)."""
        self._x0[:] = x0
        self._V[:] = V            # (N, 2) in C order = V[2×N] column-major
        out = self._out if self._reuse else self._new_outputs()
        self._native.call()
        return out

    def __call__(self, x0, V) -> Linearization:
        N = self.n_stages
        V = np.asarray(V, dtype=float).reshape(N, NV)
        flat, (X, FzFw, Gw, w_tilde, mind, z, w) = self._call(x0, V)
        mind = float(mind[0])
        finite = bool(np.isfinite(flat[:self._offsets[4]]).all())
        if not finite:
            nan = np.full
            return Linearization(X, nan((N + 1, NZ), np.nan), nan((N + 1, NW), np.nan), V,
                                 nan((N, NW, NZ), np.nan), nan((N, NW, NW), np.nan),
                                 nan((N, NW, NV), np.nan), nan((N, NW), np.nan), mind, False)
        return Linearization(X, z, w, V, FzFw[:, :, :NZ], FzFw[:, :, NZ:], Gw, w_tilde, mind, True)


def benchmark(n_calls: int = 1000, n_stages: int = 5, ts_s: float = TS_S,
              authors_open_chain: bool = False) -> dict[str, float]:
    """Median and p99 [µs] of one :class:`HorizonLinearizer` call near the nominal equilibrium
    (default parameters and inner-loop poles). A shared machine: compare ratios in one process."""
    import time

    from districtfr.models.twosite.equilibrium import equilibrium
    from districtfr.models.twosite.params import TwoSiteParams

    from .transform import outer_model

    lin = HorizonLinearizer(n_stages, ts_s, np.asarray(TwoSiteParams().vector()),
                            outer_model(ts_s).gains, authors_open_chain=authors_open_chain)
    x0 = equilibrium()[0] * (1.0 + 1e-3 * np.sin(np.arange(NX)))
    V = np.tile([1.05, 1.69], (n_stages, 1))
    for _ in range(20):
        lin(x0, V)
    t = np.empty(n_calls)
    for i in range(n_calls):
        t0 = time.perf_counter()
        lin(x0, V)
        t[i] = time.perf_counter() - t0
    return {"median_us": float(np.median(t) * 1e6), "p99_us": float(np.percentile(t, 99) * 1e6)}

