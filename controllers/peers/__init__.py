"""Other tools' MPCs on our problem, for side-by-side measurement (optional extra ``[peers]``).

:mod:`.dompc`: the NMPC baseline's problem (:mod:`districtfr.controllers.nmpc`) written as a do-mpc MPC.
"""
