"""The LTV-MPC's QP paths and solvers by name: one explicit map (CVXPY's ``defines.py`` habit), read
when a problem is built; no path or solver registers itself on import.

* :data:`QP_PATHS` — ``controller.qp_path``: the back-end that solves the QP
  (:class:`~districtfr.controllers.ltv_mpc.backends.Backend`);
* :data:`CONDENSED_SOLVERS` — ``controller.qp_solver`` on the condensed path: a dense solver of
  min ½yᵀHy + fᵀy s.t. C y ≤ b (a class of :mod:`~districtfr.controllers.ltv_mpc.condensed`);
* :data:`SPARSE_SOLVERS` — ``controller.qp_solver`` on the sparse path (the full QP).

A new dense solver is its class beside the others in ``condensed.py`` and one line here. Entries are
``"module:attribute"`` (relative to this package), imported only when chosen.
"""
from __future__ import annotations

import importlib

__all__ = ["QP_PATHS", "CONDENSED_SOLVERS", "SPARSE_SOLVERS", "resolve"]

QP_PATHS = {
    "condensed": "condensed:CondensedBackend",
    "direct": "backends:OSQPDirect",
    "cvxpy": "backends:CVXPYSolve",
    "sparse": "sparse:SparseBackend",
}
CONDENSED_SOLVERS = {
    "daqp": "condensed:_DAQP",
    "proxsuite": "condensed:_ProxSuite",
    "piqp": "condensed:_PIQP",
    "clarabel": "condensed:_Clarabel",
    "osqp": "condensed:_OSQPCondensed",
}
#: the sparse path's solvers (handled in ``sparse.SparseBackend`` itself)
SPARSE_SOLVERS = {name: "sparse:SparseBackend" for name in ("piqp", "clarabel", "qpalm", "proxsuite")}


def resolve(ref: str):
    """The class an entry of the maps names."""
    mod, _, attr = ref.partition(":")
    return getattr(importlib.import_module(f"{__package__}.{mod}"), attr)
