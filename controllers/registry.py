"""Controllers by name, for scenario files: ``[controller] type = "ltv_mpc"``.

Each entry names a factory ``from_settings(settings: dict, ctx: ControllerContext) -> Controller``
that validates its settings (unknown keys and wrong types are errors that list every problem); the
factory's module exposes ``SETTINGS``, the settings dataclass declared with
:mod:`districtfr.core.schema`, which the scenario parser validates ``[controller]`` against in the same
pass as every other section. A controller of one's own is named by its import path,
``type = "my_package.my_controller:from_settings"``. Imports are lazy so that a scenario using one
controller does not load the others' solvers.

A settings class with the fields ``estimator`` and ``estimator_settings`` asks for an estimator
stage in front of the controller (:func:`make_estimator`; the loop runs measure → estimate →
decide).
"""
from __future__ import annotations

import importlib
from typing import Any

from districtfr.core.contract import Controller, ControllerContext

__all__ = ["REGISTRY", "known_controller", "settings_class", "make_controller", "make_estimator"]

REGISTRY = {
    "feedforward": "districtfr.controllers.feedforward:from_settings",
    "ltv_mpc": "districtfr.controllers.ltv_mpc:from_settings",
    "nmpc": "districtfr.controllers.nmpc:from_settings",
    "dompc": "districtfr.controllers.peers.dompc:from_settings",   # optional extra [peers] (do-mpc)
}


def _ref(kind: str) -> tuple[str, str]:
    ref = REGISTRY.get(kind, kind)
    mod, sep, func = str(ref).partition(":")
    if not sep or not mod or not func:
        raise ValueError(f"unknown controller type {kind!r}; known: {', '.join(sorted(REGISTRY))} "
                         f"(or \"module:factory\")")
    return mod, func


def known_controller(kind) -> str | None:
    """None if ``kind`` names a controller (a registry name, or ``"module:factory"`` whose module
    imports and has the factory), else the problem. Looked up when validating, not when importing:
    a registry entry added at run time counts."""
    if kind in REGISTRY:
        return None
    if not isinstance(kind, str) or ":" not in kind:
        return f"unknown controller {kind!r} (one of {', '.join(sorted(REGISTRY))}, or \"module:factory\")"
    mod, func = _ref(kind)
    try:
        getattr(importlib.import_module(mod), func)
    except (ImportError, AttributeError) as exc:
        return f"controller {kind!r} cannot be loaded: {exc}"
    return None


def settings_class(kind: str):
    """The settings dataclass (``SETTINGS``) of controller ``kind``, or None if its module has none."""
    mod, _ = _ref(kind)
    return getattr(importlib.import_module(mod), "SETTINGS", None)


def make_controller(kind: str, settings: dict[str, Any], ctx: ControllerContext) -> Controller:
    mod, func = _ref(kind)
    return getattr(importlib.import_module(mod), func)(dict(settings), ctx)


def make_estimator(kind: str, settings: dict[str, Any], ctx: ControllerContext):
    """The estimator stage controller ``kind`` asks for with ``settings`` (its ``estimator`` and
    ``estimator_settings`` keys), or None (the controller reads the plant's state). See
    :func:`districtfr.controllers.estimation.make_estimator`."""
    cls = settings_class(kind)
    if cls is None or "estimator" not in getattr(cls, "__dataclass_fields__", {}):
        return None
    from districtfr.core.schema import parse_settings
    st, problems = parse_settings(cls, settings)
    if problems:
        raise ValueError(f"invalid {kind} settings: " + "; ".join(problems))
    return st.estimator_stage(ctx)
