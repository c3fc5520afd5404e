"""The units the project's variables are declared in, as FMI unit definitions: SI base-unit exponents
and a factor (FMI 2.0 §2.2.2, FMI 3.0 §2.4.3). The FMU builder declares them in a model description;
the FMU plant adapter reads an FMU's own definitions and converts a compatible unit (W read as MW ×
1e-6). A unit string a model uses must be here (add one line for a new unit).
"""
from __future__ import annotations

__all__ = ["UNITS", "SI_BASE"]

#: the SI base units whose exponents a definition gives (rad is dimensionless in SI: not compared)
SI_BASE = ("kg", "m", "s", "A", "K", "mol", "cd")

#: SI exponents and factor of each unit string
UNITS: dict[str, dict[str, float]] = {
    "1": {},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "m": {"m": 1},
    "Pa": {"kg": 1, "m": -1, "s": -2},
    "kPa": {"kg": 1, "m": -1, "s": -2, "factor": 1e3},
    "W": {"kg": 1, "m": 2, "s": -3},
    "MW": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "MJ/s": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "J/Pa": {"m": 3},
    "W/Pa": {"m": 3, "s": -1},
    "J/kg": {"m": 2, "s": -2},
    "kg/m3": {"kg": 1, "m": -3},
    "Hz": {"s": -1},
    "m/s": {"m": 1, "s": -1},
}
