"""A second model for the generic FMU builder: the Van der Pol oscillator with a forcing input.

    x1' = x2,   x2' = mu (1 - x1²) x2 - x1 + u,   y = x1

Build it as any model: ``cosim fmu build --model districtfr.fmus.vanderpol:model -o VanDerPol.fmu``.
Start values (x1, x2) = (2, 0) and mu = 1 as in the Modelica Reference FMU ``VanDerPol``.
"""
from __future__ import annotations

from pathlib import Path

from districtfr.core.model import ModelSpec, Param, Var

__all__ = ["model"]


def model() -> ModelSpec:
    import casadi as ca
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    p = ca.SX.sym("p", 1)
    mu = p[0]
    xdot = ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0] + u[0])
    return ModelSpec(
        identifier="VanDerPolCasADi",
        description="Van der Pol oscillator with forcing input u (CasADi, fmus/vanderpol.py)",
        states=(Var("x1", "1", "position", start=2.0), Var("x2", "1", "velocity", start=0.0)),
        inputs=(Var("u", "1", "forcing", start=0.0),),
        outputs=(Var("y", "1", "position x1"),),
        parameters=(Param("mu", 1.0, "1", "damping", lo=0.0),),
        rhs=ca.Function("vdp_rhs", [x, u, p], [xdot]),
        outputs_fn=ca.Function("vdp_y", [x, u, p], [x[0]]),
        default_substep_s=1e-3, default_experiment=(0.0, 20.0, 0.1),
        source_files=(Path(__file__).resolve(),),
    )
