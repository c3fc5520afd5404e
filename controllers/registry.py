"""Controllers by name, for scenario files: ``[controller] type = "ltv_mpc"``.

Each entry names a factory ``from_settings(settings: dict, ctx: ControllerContext) -> Controller``
that validates its settings (unknown keys and wrong types are errors that list every problem); the
factory's module exposes ``SETTINGS``, the settings dataclass declared with :mod:`districtfr.core.schema`,
which the scenario parser validates ``[controller]`` against in the same pass as every other section.
Imports are lazy so that a scenario using one controller does not load the others' solvers.
"""
from __future__ import annotations

import importlib
from typing import Any

from districtfr.core.contract import Controller, ControllerContext

REGISTRY = {
    "feedforward": "districtfr.controllers.feedforward:from_settings",
    "ltv_mpc": "districtfr.controllers.ltv_mpc:from_settings",
    "nmpc": "districtfr.controllers.nmpc:from_settings",
    "dompc": "districtfr.controllers.peers.dompc:from_settings",   # optional extra [peers] (do-mpc)
}


def settings_class(kind: str):
    """The settings dataclass (``SETTINGS``) of controller ``kind``, or None if its module has none."""
    if kind not in REGISTRY:
        raise ValueError(f"unknown controller type {kind!r}; known: {', '.join(sorted(REGISTRY))}")
    return getattr(importlib.import_module(REGISTRY[kind].split(":")[0]), "SETTINGS", None)


def make_controller(kind: str, settings: dict[str, Any], ctx: ControllerContext) -> Controller:
    if kind not in REGISTRY:
        raise ValueError(f"unknown controller type {kind!r}; known: {', '.join(sorted(REGISTRY))}")
    module, func = REGISTRY[kind].split(":")
    return getattr(importlib.import_module(module), func)(dict(settings), ctx)
