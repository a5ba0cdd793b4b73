"""The frozen flow teacher of ``method=shortcut`` with ``shortcut_targets=distill`` and a ``shortcut_teacher_path``.

The teacher is a ``method=flow`` CF-VLA checkpoint, or (``backbone=pi05``) a pi0.5 checkpoint. It is read when
training starts (never at evaluation: the flow-map student does not need it), kept out of the student's
state dict, frozen, and run on the student's preprocessed batch, so it must have been trained on the same
dataset (same normalisation statistics) with the same observation and action features.
"""

from __future__ import annotations

import copy
import logging
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .backbones.pi05_checkpoint import checkpoint_config

if TYPE_CHECKING:
    from .configuration_cfvla import CFVLAConfig
    from .modeling_cfvla import CFVLAPolicy

logger = logging.getLogger(__name__)

# Student and teacher must agree on these (they read the same preprocessed batch and chunks).
SHARED_FIELDS = (
    "backbone",
    "chunk_size",
    "max_action_dim",
    "lite_max_task_tokens",
    "pi05_tokenizer_max_length",
)


def load_teacher(config: CFVLAConfig, device: torch.device) -> CFVLAPolicy:
    """Build the frozen teacher named by ``config.shortcut_teacher_path`` on ``device``."""
    from .modeling_cfvla import CFVLAPolicy

    path = config.shortcut_teacher_path
    saved = checkpoint_config(path)
    if saved is None:
        raise FileNotFoundError(
            f"shortcut_teacher_path={path!r} has no readable config.json: point it at a method=flow CF-VLA "
            "checkpoint (checkpoints/<step>/pretrained_model) or a pi0.5 checkpoint, or set it to null to "
            "distil from the policy's own smallest-step prediction."
        )
    if saved.get("type") == "pi05":
        if config.backbone != "pi05":
            raise ValueError(f"The teacher {path} is a pi0.5 checkpoint: it needs backbone=pi05.")
        teacher_config = copy.deepcopy(config)
        teacher_config.method = "flow"
        teacher_config.pi05_weights = str(path)
        teacher_config.pretrained_path = None
        teacher_config.pi05_compile_sampler = False
        teacher = CFVLAPolicy(teacher_config)
    elif saved.get("type") == "cfvla":
        if saved.get("method") != "flow":
            raise ValueError(
                f"The teacher {path} was trained with method={saved.get('method')}; the distillation teacher must "
                "be a method=flow checkpoint (its velocity field is integrated over each step)."
            )
        teacher = CFVLAPolicy.from_pretrained(path)
        check_compatible(config, teacher.config, path)
    else:
        raise ValueError(
            f"The teacher {path} is a {saved.get('type')!r} checkpoint; use a cfvla or pi05 one."
        )
    teacher.to(device).eval()
    teacher.requires_grad_(False)
    logger.info(f"shortcut: flow-map targets distilled from the frozen flow teacher {path}.")
    return teacher


def check_compatible(student: CFVLAConfig, teacher: CFVLAConfig, path: Any) -> None:
    """Refuse a teacher that would read the student's batch or chunks differently."""
    wrong = [
        f"{name}: student {getattr(student, name)!r}, teacher {getattr(teacher, name)!r}"
        for name in SHARED_FIELDS
        if getattr(student, name) != getattr(teacher, name)
    ]
    for side in ("input_features", "output_features"):
        mine = {k: tuple(v.shape) for k, v in (getattr(student, side) or {}).items()}
        theirs = {k: tuple(v.shape) for k, v in (getattr(teacher, side) or {}).items()}
        if mine != theirs:
            wrong.append(f"{side}: student {mine}, teacher {theirs}")
    if wrong:
        raise ValueError(f"The teacher {path} does not fit this policy: " + "; ".join(wrong))


def rows_of(batch: dict[str, Any], index: Tensor, size: int) -> dict[str, Any]:
    """Select the rows ``index`` of every per-sample entry (tensors, lists of length ``size``) of a batch."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.ndim and value.shape[0] == size:
            out[key] = value[index]
        elif isinstance(value, list) and len(value) == size:
            out[key] = [value[i] for i in index.tolist()]
        else:
            out[key] = value
    return out
