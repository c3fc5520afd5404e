"""Formulation experiments: small terms that add constraints or costs to the MPC problem.

They are :class:`~districtfr.controllers.terms.Term` objects (registered by name, see
:mod:`districtfr.controllers.terms`); pass them as ``LTVMPC(terms=[...])`` (or in
``extra_constraints``/``extra_cost``, which also take plain callables receiving
:class:`~districtfr.controllers.ltv_mpc.problem.MPCVariables`). Keep the problem DPP: Parameters only in
affine positions, quadratic costs as ``cp.sum_squares`` of constant matrices times affine expressions.

Worked example (the paper names steam stagnation and water hammer as the safety risk of a small
inter-site flow)::

    ctrl = LTVMPC(terms=[min_heat_flow(1.0)])      # y2 ≥ 1.0 MJ/s at l = 1…N
"""
from __future__ import annotations

from districtfr.controllers.terms import input_rate_penalty, min_heat_flow

__all__ = ["min_heat_flow", "input_rate_penalty"]
