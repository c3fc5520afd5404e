"""The two-site plant (``districtfr.models.twosite``) as a :class:`districtfr.core.model.ModelSpec`: the first user of
the generic FMU builder.

Variables: the 13 states (normalized units, ``STATE_DESCRIPTIONS``; outputs with
``initial="exact"`` — or locals in the measured-only variant), ``u1``, ``u2`` in [0, 1], the outputs
``y1_mw`` [MW], ``y2_mjps`` [MJ/s], ``pressure_kpa`` [kPa] (the paper's y1, y2 and the model's y3)
and their scaled forms ``y1_pu``, ``y2_scaled``, ``y3_scaled`` (locals), and every entry of
``districtfr.models.twosite.params.numeric_names()`` as a parameter (scaling references fixed, the rest
tunable). Start values are the nominal equilibrium computed by the Python model at build time;
the co-simulation sub-step is ``districtfr.models.twosite.equations.rk4_step_function``, the one
``PythonPlant`` takes, so the two agree bit for bit.
"""
from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from xml.sax.saxutils import escape

from districtfr.core.contract import TS_S
from districtfr.core.model import ModelSpec, Param, Var

__all__ = ["MODEL_IDENTIFIER", "FIXED_PARAMETERS", "model", "measured_only"]

MODEL_IDENTIFIER = "TwoSiteDHC"

# Scaling references change the units the states are expressed in, not the physics: a change during
# a run would silently reinterpret the state, so they are fixed after initialization.
FIXED_PARAMETERS = frozenset({"p_origin", "Q_r", "rho_r", "h_r", "P_base"})

OUTPUTS = (("y1_mw", "MW", "active power into the infinite bus (the paper's y1)"),
           ("y2_mjps", "MJ/s", "heat transfer rate site 1 -> site 2 through the pipe (the paper's y2)"),
           ("pressure_kpa", "kPa", "mean steam pressure (p1 + p2)/2 (the model's y3)"))
SCALED = (("y1_pu", "y1 in p.u. of P_base"),
          ("y2_scaled", "y2 in units of Q_r"),
          ("y3_scaled", "mean pressure, scaled (p - p_origin)/p_r"))


def _parameters() -> tuple[Param, ...]:
    from districtfr.models.twosite.params import TwoSiteParams, describe
    meta = {f.name: f.metadata for f in fields(TwoSiteParams)}
    out = []
    for d in describe():
        name = d["name"]
        positive = bool(meta[name]["positive"]) if name in meta else False
        kw = {}
        if positive:
            kw.update(lo=0.0, lo_strict=True)
        if name in ("alpha1", "alpha2"):  # TwoSiteParams requires alpha < 1 (P_m divides by 1 - alpha)
            kw.update(hi=1.0, hi_strict=True)
        if name == "friction_abs":  # blends the two friction laws: only 0 ... 1 is meaningful
            kw.update(lo=0.0, hi=1.0)
        out.append(Param(name=name, start=float(d["start"]), unit=d["unit"] or "",
                         description=d["description"], tunable=name not in FIXED_PARAMETERS, **kw))
    return tuple(out)


def _documentation() -> str:
    from districtfr.models.twosite.equations import STATE_DESCRIPTIONS, STATE_NAMES
    rows = "\n".join(f"<tr><td>{escape(n)}</td><td>{escape(d)}</td></tr>"
                     for n, d in zip(STATE_NAMES, STATE_DESCRIPTIONS))
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{MODEL_IDENTIFIER}</title></head><body>
<h1>{MODEL_IDENTIFIER}: two-site district-energy plant</h1>
<p>Two CHP sites (gas turbine, synchronous generator, heat-recovery boiler) tied by a distribution
line and a steam pipe, both tied to an infinite bus. Equations: Eq. (1) of Hoshino, Koo, Chu and Susuki,
<i>Model Predictive Control of Smart Districts Participating in Frequency Regulation Market</i>
(arXiv 2305.07198); C code generated with CasADi from models/twosite/equations.py.</p>
<p>Co-simulation: fixed-step classical RK4 inside the step function, n = ceil(dt/substep_s)
sub-steps of dt/n, inputs held. Model exchange: 13 continuous states, no events.</p>
<p>Start values: the nominal equilibrium (5.0 MW, 1.687 MJ/s, 780 kPa). After changing a parameter,
set the states' start values to the equilibrium of the changed model before initialization.</p>
<table><tr><th>state</th><th>meaning</th></tr>
{rows}
</table></body></html>
"""


def _sensors():
    """(signals, CasADi (x, p) -> y) of ``districtfr.models.twosite.sensors`` where that module exists."""
    try:
        from districtfr.models.twosite.sensors import MEASURED_SIGNALS, measured_signals_function
    except ImportError:
        return None
    return MEASURED_SIGNALS, measured_signals_function()


def model(measured_only: bool = False) -> ModelSpec:
    """The two-site plant's spec; ``measured_only`` declares the states as locals (not outputs) and
    the outputs as the measured signals of ``districtfr.models.twosite.sensors`` (where it exists; else
    y1_mw, y2_mjps, pressure_kpa), so the FMU's interface is the inputs and measured outputs only."""
    import casadi as ca

    from districtfr.models.twosite.equations import (
        DEFAULT_SUBSTEP_S,
        INPUT_NAMES,
        MAX_SUBSTEPS,
        STATE_DESCRIPTIONS,
        STATE_NAMES,
        rhs_function,
        rk4_step_function,
        symbolic_model,
    )
    from districtfr.models.twosite.equilibrium import equilibrium
    from districtfr.models.twosite.params import TwoSiteParams

    x0, u0 = equilibrium(P=TwoSiteParams())
    m = symbolic_model()
    states = tuple(Var(n, "rad" if "[rad]" in d else "1", d, start=float(v), nominal=1.0)
                   for n, d, v in zip(STATE_NAMES, STATE_DESCRIPTIONS, x0))
    inputs = tuple(Var(n, "1", f"normalized fuel reference of GT{i + 1}; valve command "
                               f"alpha{i + 1} + (1 - alpha{i + 1})*u{i + 1}",
                       start=float(u0[i]), min=0.0, max=1.0)
                   for i, n in enumerate(INPUT_NAMES))
    outputs = tuple(Var(n, u, d) for n, u, d in OUTPUTS) + \
        tuple(Var(n, "1", d, causality="local") for n, d in SCALED)
    y = ca.Function("twosite_y", [m.x, m.u, m.p], [ca.vertcat(m.y_phys, m.h)])
    sensors = _sensors() if measured_only else None
    if sensors is not None:  # the instrument set of a real site (districtfr.models.twosite.sensors)
        signals, fun = sensors
        outputs = tuple(Var(sg.name, sg.unit, sg.description) for sg in signals)
        y = ca.Function("twosite_measured", [m.x, m.u, m.p], [fun(m.x, m.p)])
    return ModelSpec(
        identifier=MODEL_IDENTIFIER + ("Measured" if measured_only else ""),
        description=("Two-site district-energy plant (two CHP sites, distribution line, steam pipe, "
                     "infinite bus); 13 states, 2 inputs; equations: Hoshino et al. (arXiv 2305.07198), Eq. (1)"
                     + ("; measured outputs only" if measured_only else "")),
        states=states, inputs=inputs, outputs=outputs, parameters=_parameters(),
        rhs=rhs_function(), outputs_fn=y, step=rk4_step_function(),
        default_substep_s=DEFAULT_SUBSTEP_S, max_substeps=float(MAX_SUBSTEPS),
        default_experiment=(0.0, 2580.0, TS_S), states_exposed=not measured_only,
        documentation=_documentation(),
        source_files=tuple(sorted(Path(__file__).resolve().parent.rglob("*.py")))
        + (Path(__file__).resolve(),),
    )


def measured_only() -> ModelSpec:
    """``model(measured_only=True)`` (for ``--model districtfr.models.twosite.fmu:measured_only``)."""
    return model(measured_only=True)
