"""Kept for compatibility: the contract now lives in :mod:`models.contract`.

New code imports ``from models.contract import …``; this module only re-exports those names so that
existing user scripts keep working.
"""
from models.contract import (
                             Constraints,
                             Controller,
                             ControllerContext,
                             Decision,
                             Measurement,
                             Plant,
                             Preview,
                             SolveStatus,
)

__all__ = ["Constraints", "Controller", "ControllerContext", "Decision", "Measurement", "Plant",
           "Preview", "SolveStatus"]
