"""Plant packages: each one the physics of a plant and the object that describes it
(:class:`districtfr.core.plant.PlantModel`), found by name here.

``PLANTS`` maps a registry name to ``"module:attribute"``; a scenario names its plant as
``[plant] model = "twosite"`` or by an import path of its own (``"my_package.my_plant:PLANT"``).
Imports are lazy, so naming one plant does not load the others.
"""
from __future__ import annotations

import importlib

__all__ = ["PLANTS", "DEFAULT_PLANT", "plant_model"]

PLANTS = {
    "twosite": "districtfr.models.twosite:PLANT",
}
DEFAULT_PLANT = "twosite"


def plant_model(name: str = DEFAULT_PLANT):
    """The plant description named ``name`` (a key of :data:`PLANTS`, or ``"module:attribute"``).

    Raises ValueError naming the registered plants for an unknown name, or what failed to import."""
    ref = PLANTS.get(name, name)
    mod, sep, attr = str(ref).partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"unknown plant model {name!r} (one of {', '.join(sorted(PLANTS))}, or "
                         f"\"module:attribute\")")
    try:
        return getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"plant model {name!r}: {exc}") from None
