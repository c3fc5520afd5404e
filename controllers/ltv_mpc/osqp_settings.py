"""OSQP settings checked before a run, so that ``cosim run --check`` and the run agree.

:func:`osqp_problems` lists every problem of a settings table: unknown names (the names are those
of the installed OSQP), ill-typed values (booleans, integers, finite numbers) and values outside the
ranges OSQP's own ``validate_settings`` enforces; what passes is finally handed to OSQP on a 1×1
problem, so anything this table does not know is still refused before the run, not in its first
step.
"""
from __future__ import annotations

import functools
import math

from districtfr.core.schema import is_finite_number

__all__ = ["osqp_problems"]

_FLAGS = {"adaptive_rho", "polishing", "verbose", "scaled_termination", "warm_starting",
          "rho_is_vec", "check_dualgap"}
_INTS = {"max_iter", "scaling", "check_termination", "polish_refine_iter", "adaptive_rho_interval",
         "cg_max_iter", "cg_tol_reduction"}
#: (lower, lower inclusive, upper, upper inclusive), as OSQP's validate_settings has them
_RANGES = {
    "rho": (0.0, False, math.inf, False), "sigma": (0.0, False, math.inf, False),
    "alpha": (0.0, False, 2.0, False), "delta": (0.0, False, math.inf, False),
    "eps_abs": (0.0, True, math.inf, False), "eps_rel": (0.0, True, math.inf, False),
    "eps_prim_inf": (0.0, True, math.inf, False), "eps_dual_inf": (0.0, True, math.inf, False),
    "max_iter": (1, True, math.inf, False), "scaling": (0, True, math.inf, False),
    "check_termination": (0, True, math.inf, False), "polish_refine_iter": (0, True, math.inf, False),
    "adaptive_rho_interval": (0, True, math.inf, False),
    "adaptive_rho_fraction": (0.0, False, math.inf, False),
    "adaptive_rho_tolerance": (1.0, True, math.inf, False),
    "time_limit": (0.0, True, math.inf, True), "cg_max_iter": (1, True, math.inf, False),
    "cg_tol_reduction": (1, True, math.inf, False), "cg_tol_fraction": (0.0, False, 1.0, True),
}


@functools.lru_cache(maxsize=1)
def _known() -> frozenset[str]:
    """The setting names of the installed OSQP (read from a solver set up on a 1×1 problem)."""
    st = _setup({}).settings
    return frozenset(a for a in dir(st) if not a.startswith("_"))


def _setup(opts: dict):
    import numpy as np
    import osqp
    import scipy.sparse as sp
    s = osqp.OSQP()
    one = sp.csc_matrix(np.eye(1))
    s.setup(one, np.zeros(1), one, -np.ones(1), np.ones(1), **{"verbose": False, **opts})
    return s


def osqp_problems(opts, path: str = "osqp.") -> list[str]:
    """Every problem of the OSQP settings table ``opts`` as ``"<path><name>: …"`` (empty if fine)."""
    if not isinstance(opts, dict):
        return [f"{path.rstrip('.')}: must be a table of OSQP settings, got {str(opts)[:80]!r}"]
    problems = []
    known = _known()
    for name, v in opts.items():
        where = f"{path}{name}"
        if name not in known:
            problems.append(f"{where}: unknown OSQP setting (known: {', '.join(sorted(known))})")
            continue
        if name in _FLAGS:
            if not isinstance(v, bool) and v not in (0, 1):
                problems.append(f"{where}: must be true or false, got {str(v)[:80]!r}")
            continue
        if name in _RANGES or name in _INTS:
            if not is_finite_number(v) and not (name == "time_limit" and v == math.inf):
                problems.append(f"{where}: must be a finite number, got {str(v)[:80]!r}")
                continue
            if name in _INTS and float(v) != int(v):
                problems.append(f"{where}: must be an integer, got {v!r}")
                continue
            lo, lo_in, hi, hi_in = _RANGES.get(name, (-math.inf, True, math.inf, True))
            if not ((v >= lo) if lo_in else (v > lo)) or not ((v <= hi) if hi_in else (v < hi)):
                lo_t = f"{'[' if lo_in else '('}{lo:g}"
                hi_t = f"{hi:g}{']' if hi_in else ')'}"
                problems.append(f"{where}: must be in {lo_t}, {hi_t}, got {v!r}")
    if not problems and opts.get("eps_abs", 1) == 0 and opts.get("eps_rel", 1) == 0:
        problems.append(f"{path}eps_abs, {path}eps_rel: cannot both be 0")
    if not problems and opts:
        try:
            _setup({k: (int(v) if k in _INTS else v) for k, v in opts.items()})
        except Exception as exc:   # what this table does not know, OSQP itself refuses
            problems.append(f"{path.rstrip('.')}: OSQP refuses these settings ({type(exc).__name__}: "
                            f"{str(exc)[:160]})")
    return problems
