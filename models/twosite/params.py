"""Physical parameters of the two-site benchmark and the normalized coefficients derived from them.

Every physical parameter is a field of :class:`TwoSiteParams` in physical units. The model's
normalized coefficients (time constants ``t_h1``, ``t_h2``, ``t_h3``, the heat-flow gain ``k_Q``,
the friction factor ``k_F``, the reference velocity and pressure) are *computed* from them by
:func:`derived`, which works on floats and on CasADi symbols alike, so the symbolic model, the
C code inside the FMU and the Python plant all share the same derivation.

Scaling: heat flows are in units of ``Q_r`` (1 MJ/s), steam
velocity in units of ``w_r = Q_r / (d² h_r ρ_r)``, pressure deviations in units of
``p_r = ρ_r w_r²`` around ``p_origin``; electric power in p.u. of ``P_base`` (5 MW).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

FRICTION_LAWS = ("authors", "physical")


def _p(default: float, unit: str, description: str, *, positive: bool = True) -> Any:
    return field(default=default, metadata={"unit": unit, "description": description,
                                            "positive": positive})


@dataclass(frozen=True)
class TwoSiteParams:
    """Parameters of the two-site plant, physical units, defaults from the paper authors' model.

    Construct with keyword overrides, e.g. ``TwoSiteParams(Q_L2=5.5)``; values are checked
    (finite; positive where the physics requires it) and a :class:`ValueError` names the field.
    ``friction_law`` selects the pipe friction term: ``"authors"`` uses k_F·U·U as the paper's
    authors do (default, for replication); ``"physical"`` uses k_F·U·|U|, which keeps friction
    opposing the flow when the steam flow reverses.
    """

    # Gas turbines (Rowen-type lags), site 1 and 2
    t_v1: float = _p(0.05, "s", "GT1 valve-positioner time constant")
    t_v2: float = _p(0.05, "s", "GT2 valve-positioner time constant")
    t_f1: float = _p(0.4, "s", "GT1 fuel-system time constant")
    t_f2: float = _p(0.4, "s", "GT2 fuel-system time constant")
    t_cd1: float = _p(0.1, "s", "GT1 compressor-discharge time constant")
    t_cd2: float = _p(0.1, "s", "GT2 compressor-discharge time constant")
    alpha1: float = _p(0.23, "1", "GT1 no-load fuel (p.u.)")
    alpha2: float = _p(0.23, "1", "GT2 no-load fuel (p.u.)")
    beta1: float = _p(0.0, "1", "GT1 heat-recovery offset beta", positive=False)
    beta2: float = _p(0.0, "1", "GT2 heat-recovery offset beta", positive=False)
    k_e1: float = _p(1.5, "1", "GT1 mechanical power at full fuel, p.u. of P_base")
    k_e2: float = _p(0.6, "1", "GT2 mechanical power at full fuel, p.u. of P_base")
    k_h1: float = _p(6.0, "MJ/s", "GT1 heat to the boiler at full fuel")
    k_h2: float = _p(6.0, "MJ/s", "GT2 heat to the boiler at full fuel")
    # Generators and network (classical swing model, lossless)
    t_e1: float = _p(0.23, "s", "generator 1 inertia time constant")
    t_e2: float = _p(0.23, "s", "generator 2 inertia time constant")
    D_a1: float = _p(0.05, "1", "generator 1 damping", positive=False)
    D_a2: float = _p(0.05, "1", "generator 2 damping", positive=False)
    E0: float = _p(1.0, "1", "infinite-bus voltage, p.u.")
    E1: float = _p(1.0, "1", "generator 1 internal voltage, p.u.")
    E2: float = _p(1.0, "1", "generator 2 internal voltage, p.u.")
    B10: float = _p(1.0, "1", "susceptance site 1 - infinite bus, p.u. on P_base")
    B20: float = _p(1.0, "1", "susceptance site 2 - infinite bus, p.u. on P_base")
    B12: float = _p(0.5, "1", "susceptance site 1 - site 2, p.u. on P_base")
    # Steam network
    Q_L1: float = _p(2.0, "MJ/s", "heat demand at site 1")
    Q_L2: float = _p(5.0, "MJ/s", "heat demand at site 2")
    e1: float = _p(3800.0, "J/Pa", "energy stored per pascal at site 1 (network storage)")
    e2: float = _p(3800.0, "J/Pa", "energy stored per pascal at site 2 (network storage)")
    L: float = _p(200.0, "m", "pipe length")
    d: float = _p(0.2, "m", "pipe diameter")
    lam: float = _p(0.016, "1", "pipe friction coefficient lambda")
    h_c: float = _p(2047.0e3, "J/kg", "latent heat of the steam")
    rho_s: float = _p(4.16, "kg/m3", "steam density")
    p_origin: float = _p(780.0e3, "Pa", "pressure at scaled pressure 0")
    # Scaling references (change the model's units, not its physics)
    Q_r: float = _p(1.0e6, "W", "reference heat flow (scaled heat-flow unit)")
    rho_r: float = _p(4.16, "kg/m3", "reference density")
    h_r: float = _p(800.0e3 / 4.16, "J/kg", "reference specific enthalpy")
    P_base: float = _p(5.0e6, "W", "electric power base (1 p.u.)")
    # Safety valves of the headers (one per site): above the set pressure a valve vents steam, a heat
    # flow k_relief·(p − p_relief) out of the site's storage; exactly 0 below it. The paper's plant
    # has none (k_relief = 0, the default, keeps every published trajectory: the authors' open-loop
    # run reaches 875 kPa). k_relief = 600 W/Pa vents the largest surplus one site can make (full
    # fuel, least demand: 6 − 2 = 4 MJ/s) within 7 kPa: no header then passes 860 kPa whatever the
    # inputs (scenarios/real_plant.toml).
    p_relief: float = _p(850.0e3, "Pa", "safety-valve set pressure of each site's header")
    k_relief: float = _p(0.0, "W/Pa", "safety-valve relief heat flow per pascal above the set pressure "
                         "(0: no valves, the paper's plant)", positive=False)
    friction_law: str = field(default="authors", metadata={
        "unit": "", "description": "'authors' (k_F*U*U) or 'physical' (k_F*U*|U|)"})

    def __post_init__(self) -> None:
        bad = []
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "friction_law":
                if v not in FRICTION_LAWS:
                    bad.append(f"friction_law={v!r} (expected one of {FRICTION_LAWS})")
                continue
            try:
                fv = float(v)
            except (TypeError, ValueError):
                bad.append(f"{f.name}={v!r} is not a number")
                continue
            if not math.isfinite(fv):
                bad.append(f"{f.name}={v!r} is not finite")
            elif f.metadata["positive"] and fv <= 0.0:
                bad.append(f"{f.name}={v!r} must be > 0 [{f.metadata['unit']}]")
        if isinstance(self.k_relief, (int, float)) and math.isfinite(self.k_relief) and self.k_relief < 0:
            bad.append(f"k_relief={self.k_relief!r} must be >= 0 [W/Pa]")
        for a in ("alpha1", "alpha2"):
            v = getattr(self, a)
            if isinstance(v, (int, float)) and math.isfinite(v) and v >= 1.0:
                bad.append(f"{a}={v!r} must be < 1")
        if bad:
            raise ValueError("invalid plant parameters: " + "; ".join(bad))

    @property
    def base_mw(self) -> float:
        """The electric power base in MW (1 p.u. of y1)."""
        return self.P_base / 1e6

    def replace(self, **changes: Any) -> "TwoSiteParams":
        """A copy with some fields changed; unknown names raise, listing them all."""
        unknown = sorted(set(changes) - set(numeric_names()) - {"friction_law"})
        if unknown:
            raise ValueError(f"unknown plant parameter(s): {', '.join(unknown)}")
        return dataclasses.replace(self, **changes)

    def vector(self) -> list[float]:
        """Numeric parameter vector in :func:`numeric_names` order (the model functions' ``p``)."""
        v = [float(getattr(self, n)) for n in numeric_names()[:-1]]
        v.append(1.0 if self.friction_law == "physical" else 0.0)
        return v


def numeric_names() -> tuple[str, ...]:
    """Names of the entries of the parameter vector ``p``; the last, ``friction_abs``, is 0 or 1."""
    return tuple(f.name for f in fields(TwoSiteParams) if f.name != "friction_law") + ("friction_abs",)


def describe() -> list[dict[str, Any]]:
    """name, unit, default and description of every entry of ``p`` (for the FMU's model description)."""
    default = TwoSiteParams()
    out = []
    for f, val in zip([f for f in fields(TwoSiteParams) if f.name != "friction_law"], default.vector()):
        out.append({"name": f.name, "unit": f.metadata["unit"], "start": val,
                    "description": f.metadata["description"]})
    out.append({"name": "friction_abs", "unit": "", "start": default.vector()[-1],
                "description": "friction law: 0 = authors' k_F*U*U, 1 = physical k_F*U*|U|"})
    return out


class Derived:
    """Normalized coefficients derived from the physical parameters (floats or CasADi symbols).

    ``P`` maps names to values (a :class:`TwoSiteParams` or a dict of symbols).
    Heat subsystem in dimensional form: ``e·dp_i/dt = Q_i − Q_L,i ∓ Q_n``,
    ``Q_n = h_c·ρ_s·(π d²/4)·v`` and ``ρ_s·L·dv/dt = (p_1 − p_2) − λ(L/d)(ρ_s/2)v²``; scaling
    v = w_r·U, p = p_origin + p_r·p̃, Q = Q_r·Q̃ gives the coefficients below.
    """

    def __init__(self, P: Any) -> None:
        g = (lambda n: P[n]) if isinstance(P, dict) else (lambda n: getattr(P, n))
        d, L, rho_r, rho_s, h_r, Q_r = g("d"), g("L"), g("rho_r"), g("rho_s"), g("h_r"), g("Q_r")
        #: reference velocity w_r = Q_r/(d² h_r ρ_r) [m/s]
        self.w_r = Q_r / (d**2 * h_r * rho_r)
        #: reference pressure p_r = ρ_r w_r² [Pa]; scaled pressure unit
        self.p_r = rho_r * self.w_r**2
        #: storage time constants t_h,i = e_i p_r / Q_r [s]
        self.t_h1 = g("e1") * self.p_r / Q_r
        self.t_h2 = g("e2") * self.p_r / Q_r
        #: pipe momentum time constant t_h3 = ρ_s L / (ρ_r w_r) [s]
        self.t_h3 = rho_s * L / (rho_r * self.w_r)
        #: heat-flow gain k_Q = (π/4)(h_c/h_r)(ρ_s/ρ_r): Q_n [Q_r] = k_Q·U
        self.k_Q = (math.pi / 4.0) * (g("h_c") / h_r) * (rho_s / rho_r)
        #: friction factor k_F = λ L ρ_s / (2 d ρ_r)
        self.k_F = g("lam") * L * rho_s / (2.0 * d * rho_r)
        #: heat demands and boiler heat gains in units of Q_r (they are given in MJ/s)
        self.q_L1 = g("Q_L1") * 1e6 / Q_r
        self.q_L2 = g("Q_L2") * 1e6 / Q_r
        self.q_h1 = g("k_h1") * 1e6 / Q_r
        self.q_h2 = g("k_h2") * 1e6 / Q_r
        #: heat-flow unit in MJ/s (1 for the default Q_r = 1e6 W)
        self.q_unit_mjps = Q_r / 1e6
        #: pressure origin in scaled units is 0; physical origin [Pa]
        self.p_origin = g("p_origin")


def derived(P: Any) -> Derived:
    """The normalized coefficients of ``P`` (see :class:`Derived`)."""
    return Derived(P)
