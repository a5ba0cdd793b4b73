"""Backbone-agnostic objectives and samplers (CF, flow matching, MIP, shortcut).

Each method is a class with a ``settings_class`` dataclass whose field names are the config fields it reads
(its defaults are the config's defaults: they are written once, there). Adding a method is a new module plus
one line in ``METHODS``.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from .base import Expert, ExpertSpec, LossOutput, Method, Prediction, Predictor, SubsetExpert
from .cf import CFMethod, CFSettings
from .flow import FlowMethod, FlowSettings
from .mip import MIPMethod, MIPSettings
from .shortcut import ShortcutMethod, ShortcutSettings

# method name -> (method class, settings dataclass)
METHODS: dict[str, tuple[type, type]] = {
    "cf": (CFMethod, CFSettings),
    "flow": (FlowMethod, FlowSettings),
    "mip": (MIPMethod, MIPSettings),
    "shortcut": (ShortcutMethod, ShortcutSettings),
}

__all__ = [
    "METHODS",
    "CFMethod",
    "CFSettings",
    "Expert",
    "ExpertSpec",
    "FlowMethod",
    "FlowSettings",
    "LossOutput",
    "MIPMethod",
    "MIPSettings",
    "Method",
    "Prediction",
    "Predictor",
    "ShortcutMethod",
    "ShortcutSettings",
    "SubsetExpert",
    "make_method",
    "settings_from",
]


def settings_from(settings_class: type, config: Any) -> Any:
    """Fill a settings dataclass from the config attributes of the same names."""
    return settings_class(**{f.name: getattr(config, f.name) for f in fields(settings_class)})


def make_method(config: Any) -> Method:
    """Build the method named by ``config.method`` from the config's fields."""
    if config.method not in METHODS:
        raise ValueError(f"Unknown method {config.method!r}; choose one of {sorted(METHODS)}.")
    method_class, settings_class = METHODS[config.method]
    return method_class(settings_from(settings_class, config))
