"""Backbones: networks that encode an observation once and predict velocities at (context, x, t)."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .base import Backbone, BoundExpert

if TYPE_CHECKING:
    from ..configuration_cfvla import CFVLAConfig
    from ..methods.base import ExpertSpec

__all__ = [
    "Backbone",
    "BoundExpert",
    "adopt_initialisation_checkpoint",
    "loading_checkpoint",
    "make_backbone",
]

# The LeRobot pi05 internals the pi05 backbone composes (checked when one is built, with the fix in the message).
PI05_LEROBOT_API = (
    ("lerobot.policies.pi05.modeling_pi05", "PaliGemmaWithExpertModel"),
    ("lerobot.policies.pi05.modeling_pi05", "PI05Pytorch"),
    ("lerobot.policies.pi05.modeling_pi05", "GemmaConfig"),
    ("lerobot.policies.pi05.modeling_pi05", "PI05Policy"),
    ("lerobot.policies.pi_gemma", "PaliGemmaForConditionalGenerationWithPiGemma"),
    ("lerobot.policies.pi_gemma", "PiGemmaForCausalLM"),
    ("lerobot.policies.common.vla_utils", "clone_past_key_values"),
    ("lerobot.policies.common.vla_utils", "create_sinusoidal_pos_embedding"),
    ("lerobot.policies.common.vla_utils", "resize_with_pad_torch"),
)

# Set while a CF-VLA checkpoint is being loaded: its weights replace every initial weight, so a backbone
# skips reading its initialisation checkpoint (pi05_weights), which may not even exist on this machine.
_LOADING_CHECKPOINT: ContextVar[bool] = ContextVar("cfvla_loading_checkpoint", default=False)
logger = logging.getLogger(__name__)
# A pi05 network bigger than this (parameters) is refused from random weights unless pi05_from_scratch is set.
RANDOM_PI05_LIMIT = 1_000_000_000


@contextmanager
def loading_checkpoint() -> Iterator[None]:
    """Backbones built inside this block skip their initialisation checkpoint (a checkpoint follows)."""
    token = _LOADING_CHECKPOINT.set(True)
    try:
        yield
    finally:
        _LOADING_CHECKPOINT.reset(token)


def _lite(config: CFVLAConfig, action_dim: int, spec: ExpertSpec) -> Backbone:
    from .lite import LiteBackbone

    # ImageNet weights only for a fresh model: a checkpoint's weights replace them (and loading stays offline).
    return LiteBackbone(
        config, action_dim=action_dim, spec=spec, load_initial_weights=not _LOADING_CHECKPOINT.get()
    )


def _pi05(config: CFVLAConfig, action_dim: int, spec: ExpertSpec) -> Backbone:
    from .._compat import check_lerobot_api

    check_lerobot_api(PI05_LEROBOT_API)
    from .pi05 import Pi05Backbone, pi05_sizes

    fresh = not _LOADING_CHECKPOINT.get()
    if fresh and not config.pi05_weights:
        size = pi05_sizes(config).parameter_estimate()
        if size > RANDOM_PI05_LIMIT and not config.pi05_from_scratch:
            raise ValueError(
                f"backbone=pi05 at these sizes (~{size / 1e9:.1f}B parameters; pi0.5's full size is ~4.1B) with no "
                "pi05_weights would train from random weights, which is almost never meant. Start from pi0.5 with "
                "--policy.pi05_weights=lerobot/pi05_base (a hub id or a local checkpoint directory), train the "
                "small backbone with --policy.backbone=lite, or, to train this network from scratch on purpose, "
                "pass --policy.pi05_from_scratch=true."
            )
        logger.info(
            f"backbone=pi05 with no pi05_weights: its ~{size:,} parameters start from random weights."
        )
    return Pi05Backbone(config, action_dim=action_dim, spec=spec, load_initial_weights=fresh)


@dataclass(frozen=True)
class BackboneEntry:
    """A registered backbone: how to build it, and the policy type whose checkpoints can initialise it."""

    build: Callable[[CFVLAConfig, int, ExpertSpec], Backbone]
    initialised_from: str | None = None  # a LeRobot policy type (config.json "type"), e.g. "pi05"
    weights_field: str | None = None  # the config field that names such a checkpoint


# backbone name -> entry (the builders import their modules lazily: pi05 pulls in transformers)
BACKBONES = {
    "lite": BackboneEntry(_lite),
    "pi05": BackboneEntry(_pi05, initialised_from="pi05", weights_field="pi05_weights"),
}


def make_backbone(config: CFVLAConfig, action_dim: int, spec: ExpertSpec) -> Backbone:
    """Build the backbone named by ``config.backbone`` for ``action_dim``-dim actions, with what ``spec`` asks."""
    if config.backbone not in BACKBONES:
        raise ValueError(f"Unknown backbone {config.backbone!r}; choose one of {sorted(BACKBONES)}.")
    return BACKBONES[config.backbone].build(config, action_dim, spec)


def adopt_initialisation_checkpoint(
    config: CFVLAConfig, path: str | os.PathLike, revision: str | None = None
) -> bool:
    """Whether ``path`` is a checkpoint of the policy the backbone is built on (pi0.5 for ``pi05``).

    If it is, the config is turned into a fresh run initialised from it (e.g. ``pi05_weights = path``,
    ``pretrained_path = None``), which is what ``--policy.pretrained_path=<pi0.5 checkpoint>`` means.
    """
    entry = BACKBONES[config.backbone]
    if entry.initialised_from is None:
        return False
    from .pi05_checkpoint import checkpoint_type

    if checkpoint_type(path, revision) != entry.initialised_from:
        return False
    setattr(config, entry.weights_field, str(path))
    config.pretrained_path = None
    return True
