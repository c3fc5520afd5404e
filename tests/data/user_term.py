"""A user's own formulation term, named in a scenario by its import path (tests.data.user_term:y1_cap)."""
from districtfr.controllers.terms import Term, TermParts


def y1_cap(max_mw: float) -> Term:
    """y1[k+l|k] ≤ max_mw at l = 1…N (hard)."""
    cap = float(max_mw)
    return Term("y1_cap", qp=lambda m: TermParts(constraints=[m.y1_mw <= cap]), settings={"max_mw": cap})
