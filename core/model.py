"""What ``fmus/build.py`` needs to know of a model: a description object any CasADi model can fill.

A :class:`ModelSpec` names the model's continuous states, inputs, outputs and parameters (with
units, start values, bounds) and gives its CasADi functions:

* ``rhs(x, u, p) -> xdot`` — the ODE right-hand side, shapes (nx,), (nu,), (np,) → (nx,);
* ``outputs(x, u, p) -> y`` — every computed variable (:attr:`Var.causality` ``"output"`` or
  ``"local"``), in the order of :attr:`ModelSpec.outputs`;
* ``step(x, u, p, h) -> x_next`` — one sub-step of the co-simulation integrator, optional (default:
  classical RK4 of ``rhs``, :func:`rk4_step`); pass the function the Python simulation uses to make
  the co-simulation FMU agree with it bit for bit.

The Jacobian d(xdot, y)/d(x, u) for directional derivatives and the dependency structure of the
model description are derived from ``rhs`` and ``outputs`` by the builder. Units are strings
``districtfr.fmus.build.UNITS`` knows (SI exponents and factor; add one there for a new unit).

A model module exposes a function returning its spec, e.g. ``districtfr.fmus.vanderpol:model``; the build
command takes it as ``--model MODULE:FUNCTION``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Var", "Param", "ModelSpec", "rk4_step", "load_spec"]


@dataclass(frozen=True)
class Var:
    """A state, input or computed variable. ``start`` is required for states and inputs;
    ``min``/``max`` (inclusive) are declared in the model description and, for inputs, produce a
    warning (not an error) when exceeded. ``causality`` applies to computed variables only."""

    name: str
    unit: str = "1"
    description: str = ""
    start: float | None = None
    min: float | None = None
    max: float | None = None
    nominal: float | None = None
    causality: str = "output"


@dataclass(frozen=True)
class Param:
    """A parameter. Values outside ``(lo, hi)`` are refused by the FMU (``lo_strict``/``hi_strict``
    make the bound exclusive; inclusive bounds are declared as min/max in the model description).
    ``tunable=False`` means it can only be set before initialization ends."""

    name: str
    start: float
    unit: str = "1"
    description: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_strict: bool = False
    hi_strict: bool = False
    tunable: bool = True


@dataclass(frozen=True)
class ModelSpec:
    """A CasADi model to export as an FMU (see the module docstring)."""

    identifier: str
    description: str
    states: tuple[Var, ...]
    inputs: tuple[Var, ...]
    outputs: tuple[Var, ...]
    parameters: tuple[Param, ...]
    rhs: Any
    outputs_fn: Any
    step: Any = None
    default_substep_s: float = 0.01
    max_substeps: float = 1e7
    default_experiment: tuple[float, float, float] = (0.0, 10.0, 0.1)
    states_exposed: bool = True
    documentation: str = ""
    source_files: tuple[Path, ...] = field(default=())

    def __post_init__(self) -> None:
        names = [v.name for v in self.states + self.inputs + self.outputs] + [p.name for p in self.parameters]
        names += [f"der({v.name})" for v in self.states] + ["substep_s", "time"]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"model {self.identifier}: duplicate variable names {dup}")
        if not self.identifier.isidentifier():
            raise ValueError(f"model identifier {self.identifier!r} must be a C identifier")
        for v in self.states + self.inputs:
            if v.start is None:
                raise ValueError(f"model {self.identifier}: {v.name} needs a start value")
        for v in self.outputs:
            if v.causality not in ("output", "local"):
                raise ValueError(f"model {self.identifier}: {v.name}: causality must be output or local")
        nx, nu, ny, n_p = len(self.states), len(self.inputs), len(self.outputs), len(self.parameters)
        for fn, what, n_in, n_out in ((self.rhs, "rhs", (nx, nu, n_p), nx),
                                      (self.outputs_fn, "outputs", (nx, nu, n_p), ny)):
            sizes = tuple(fn.nnz_in(i) if fn.sparsity_in(i).is_dense() else -1 for i in range(fn.n_in()))
            if sizes != n_in or fn.n_out() != 1 or fn.numel_out(0) != n_out:
                raise ValueError(f"model {self.identifier}: {what} must map (x[{nx}], u[{nu}], p[{n_p}]) "
                                 f"to one vector of {n_out}; got inputs {sizes}, outputs "
                                 f"{[fn.numel_out(i) for i in range(fn.n_out())]}")

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def ny(self) -> int:
        return len(self.outputs)

    @property
    def np(self) -> int:
        return len(self.parameters)


def rk4_step(rhs):
    """``step(x, u, p, h)``: one classical RK4 step of ``rhs`` (CasADi Function)."""
    import casadi as ca
    x = ca.SX.sym("x", rhs.numel_in(0))
    u = ca.SX.sym("u", rhs.numel_in(1))
    p = ca.SX.sym("p", rhs.numel_in(2))
    h = ca.SX.sym("h")
    k1 = rhs(x, u, p)
    k2 = rhs(x + (h / 2) * k1, u, p)
    k3 = rhs(x + (h / 2) * k2, u, p)
    k4 = rhs(x + h * k3, u, p)
    return ca.Function("rk4", [x, u, p, h], [x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)])


def load_spec(ref: str, **kwargs) -> ModelSpec:
    """The spec named ``MODULE:FUNCTION`` (e.g. ``districtfr.fmus.vanderpol:model``), called with ``kwargs``."""
    import importlib
    mod, sep, fn = ref.partition(":")
    if not sep or not mod or not fn:
        raise ValueError(f"model {ref!r}: expected MODULE:FUNCTION, e.g. districtfr.fmus.vanderpol:model")
    try:
        factory = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"model {ref!r}: {exc}") from None
    spec = factory(**kwargs)
    if not isinstance(spec, ModelSpec):
        raise ValueError(f"model {ref!r} returned {type(spec).__name__}, not a ModelSpec")
    return spec
