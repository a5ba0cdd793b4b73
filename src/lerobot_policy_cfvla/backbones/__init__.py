"""Backbones: networks that encode an observation once and predict velocities at (context, x, t)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .base import Backbone

if TYPE_CHECKING:
    from ..configuration_cfvla import CFVLAConfig

__all__ = ["Backbone", "make_backbone"]


def make_backbone(config: CFVLAConfig, action_dim: int) -> Backbone:
    """Build the backbone named by ``config.backbone`` for chunks of ``action_dim``-dimensional actions."""
    log_var_init = math.log(config.noise_variance) if config.uses_log_variance else None
    if config.backbone == "lite":
        from .lite import LiteBackbone

        return LiteBackbone(config, action_dim=action_dim, log_var_init=log_var_init)
    raise ValueError(f"Unknown backbone {config.backbone!r}.")
