"""The frozen flow teacher of ``method=shortcut`` with ``shortcut_targets=distill`` and a ``shortcut_teacher_path``.

The teacher is a ``method=flow`` CF-VLA checkpoint, or (``backbone=pi05``) a pi0.5 checkpoint. It is read when
training starts (never at evaluation: the flow-map student does not need it), kept out of the student's
state dict, frozen, and run on the student's preprocessed batch, so it must have been trained on the same
dataset (same normalisation statistics) with the same observation and action features.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors.torch import load_file
from torch import Tensor

from .backbones.pi05_checkpoint import (
    CheckpointUnreachableError,
    checkpoint_config,
    fetch_file,
    read_json_file,
)

EMPTY_CAMERA = "empty_camera"  # pi05_empty_cameras adds these padding-only cameras to the features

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


def teacher_checkpoint(config: CFVLAConfig) -> dict:
    """Return the saved config of ``config.shortcut_teacher_path`` once it is known to be a usable teacher's.

    Reads config.json only: the checks that need no weights, so that ``lerobot-train`` can make them before it
    builds the policy (``load_teacher`` makes them again, then loads it).
    """
    path = config.shortcut_teacher_path
    fix = (
        "point it at a method=flow CF-VLA checkpoint (checkpoints/<step>/pretrained_model) or a pi0.5 "
        "checkpoint, or set it to null to distil from the policy's own smallest-step prediction."
    )
    try:
        saved = checkpoint_config(path)
    except CheckpointUnreachableError as e:
        raise FileNotFoundError(f"shortcut_teacher_path={path!r} could not be read ({e}): {fix}") from e
    if saved is None:
        raise FileNotFoundError(f"shortcut_teacher_path={path!r} has no config.json: {fix}")
    if saved.get("type") == "pi05":
        if config.backbone != "pi05":
            raise ValueError(f"The teacher {path} is a pi0.5 checkpoint: it needs backbone=pi05.")
        _check_features(config, saved, path)
    elif saved.get("type") == "cfvla":
        if saved.get("method") != "flow":
            raise ValueError(
                f"The teacher {path} was trained with method={saved.get('method')}; the distillation teacher must "
                "be a method=flow checkpoint (its velocity field is integrated over each step)."
            )
    else:
        raise ValueError(
            f"The teacher {path} is a {saved.get('type')!r} checkpoint; use a cfvla or pi05 one."
        )
    return saved


def load_teacher(config: CFVLAConfig, device: torch.device, dataset_stats: dict | None = None) -> CFVLAPolicy:
    """Build the frozen teacher named by ``config.shortcut_teacher_path`` on ``device``.

    It must read the student's batch as its own: same features and chunks (compared with its saved config), same
    normalisation modes, and the same normalisation statistics as ``dataset_stats`` (compared with the
    statistics saved in its preprocessor, from a local checkpoint directory or the hub).
    """
    from lerobot.configs.policies import PreTrainedConfig

    from .modeling_cfvla import CFVLAPolicy

    path = config.shortcut_teacher_path
    if teacher_checkpoint(config).get("type") == "pi05":
        teacher_config = copy.deepcopy(config)
        teacher_config.method = "flow"
        teacher_config.pi05_weights = str(path)
        teacher_config.pretrained_path = None
        teacher_config.pi05_compile_sampler = False
        teacher_config.pi05_int8_prefix = False  # the teacher's targets are float, as in training
        teacher_config.pi05_vision_dtype = "float32"
        teacher_config.ema_decay = None  # the student's setting: a frozen teacher has nothing to average
        teacher = CFVLAPolicy(teacher_config)
    else:
        teacher_config = PreTrainedConfig.from_pretrained(
            str(path),
            cli_overrides=[
                "--pi05_compile_sampler=false",
                "--pi05_int8_prefix=false",
                "--pi05_vision_dtype=float32",  # float targets, as in training
            ],
        )
        teacher = CFVLAPolicy.from_pretrained(path, config=teacher_config)
        check_compatible(config, teacher.config, path)
    check_statistics(config, dataset_stats, path)
    teacher.to(device).eval()
    teacher.model.keep_only_average()  # a teacher trained with an EMA teaches with it, as it is evaluated
    teacher.requires_grad_(False)
    if hasattr(teacher.model.backbone, "reuse_time_conditioning"):
        teacher.model.backbone.reuse_time_conditioning = (
            False  # its targets' times are random: nothing repeats
        )
    logger.info(f"shortcut: flow-map targets distilled from the frozen flow teacher {path}.")
    return teacher


def _shapes(features: dict | None) -> dict[str, tuple]:
    """``{key: shape}`` of features given as ``PolicyFeature`` objects or as saved JSON dicts."""
    out = {}
    for key, feature in (features or {}).items():
        shape = feature["shape"] if isinstance(feature, dict) else feature.shape
        out[key] = tuple(shape)
    return out


def _modes(mapping: dict | None) -> dict[str, str]:
    return {str(k): getattr(v, "value", v) for k, v in (mapping or {}).items()}


def _feature_mismatches(student: CFVLAConfig, inputs: Any, outputs: Any, mapping: Any) -> list[str]:
    wrong = []
    for side, theirs in (("input_features", inputs), ("output_features", outputs)):
        mine = {k: v for k, v in _shapes(getattr(student, side)).items() if EMPTY_CAMERA not in k}
        theirs = {k: v for k, v in _shapes(theirs).items() if EMPTY_CAMERA not in k}
        if mine != theirs:
            wrong.append(f"{side}: student {mine}, teacher {theirs}")
    if _modes(student.normalization_mapping) != _modes(mapping):
        wrong.append(
            f"normalization_mapping: student {_modes(student.normalization_mapping)}, teacher {_modes(mapping)}"
        )
    return wrong


def _refuse(path: Any, wrong: list[str]) -> None:
    if wrong:
        raise ValueError(
            f"The teacher {path} does not fit this policy: "
            + "; ".join(wrong)
            + ". The distillation teacher must "
            "be trained on this dataset with the same features and normalisation (or set "
            "--policy.shortcut_teacher_path=null to distil from the policy's own smallest-step prediction)."
        )


def _check_features(student: CFVLAConfig, saved: dict, path: Any) -> None:
    """Refuse a pi0.5 checkpoint whose saved features or normalisation modes differ from the student's."""
    _refuse(
        path,
        _feature_mismatches(
            student,
            saved.get("input_features"),
            saved.get("output_features"),
            saved.get("normalization_mapping"),
        ),
    )


def check_compatible(student: CFVLAConfig, teacher: CFVLAConfig, path: Any) -> None:
    """Refuse a teacher that would read the student's batch or chunks differently."""
    wrong = [
        f"{name}: student {getattr(student, name)!r}, teacher {getattr(teacher, name)!r}"
        for name in SHARED_FIELDS
        if getattr(student, name) != getattr(teacher, name)
    ]
    wrong += _feature_mismatches(
        student, teacher.input_features, teacher.output_features, teacher.normalization_mapping
    )
    _refuse(path, wrong)


# The statistics each normalisation mode reads.
MODE_STATS = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99")}
MODE_STATS["QUANTILE10"] = ("q10", "q90")


PREPROCESSOR_FILE = "policy_preprocessor.json"


def saved_normaliser(path: Any) -> Path | None:
    """Return the teacher's saved normaliser statistics file (local, or from the hub through its cache), if any.

    The preprocessor's JSON names the normaliser step's state file; a checkpoint saved without its processors
    (``policy.save_pretrained`` alone) has none.
    """
    spec = read_json_file(path, PREPROCESSOR_FILE)
    if spec is None:
        return None
    if not isinstance(spec.get("steps", []), list):
        raise ValueError(
            f"The teacher {path}'s {PREPROCESSOR_FILE} is not a processor pipeline (no steps list)."
        )
    for step in spec.get("steps", []):
        if step.get("registry_name") == "normalizer_processor" and step.get("state_file"):
            return fetch_file(path, step["state_file"])
    return None


def check_statistics(student: CFVLAConfig, dataset_stats: dict | None, path: Any) -> None:
    """Refuse a teacher whose saved normalisation statistics differ from, or lack, this dataset's."""
    file = saved_normaliser(path)
    if dataset_stats is None or file is None:
        why = (
            "the policy was built without dataset statistics"
            if dataset_stats is None
            else "it holds no saved normaliser statistics (a checkpoint saved without its processors)"
        )
        logger.warning(
            f"shortcut: could not compare the teacher {path}'s normalisation statistics with this dataset's: "
            f"{why}. It must have been trained on this dataset."
        )
        return
    saved = load_file(str(file))
    modes = _modes(student.normalization_mapping)
    features = {**(student.input_features or {}), **(student.output_features or {})}
    wrong = []
    for key, feature in features.items():
        for stat in MODE_STATS.get(modes.get(feature.type.value, "IDENTITY"), ()):
            name = f"{key}.{stat}"
            if key not in dataset_stats or stat not in dataset_stats[key]:
                continue
            if name not in saved:  # the teacher's normaliser passed this feature through unnormalised
                wrong.append(f"{name} is missing from the teacher's statistics")
                continue
            ours = torch.as_tensor(dataset_stats[key][stat], dtype=torch.float32).flatten()
            theirs = saved[name].to(torch.float32).flatten()
            if ours.shape != theirs.shape or not torch.allclose(ours, theirs, rtol=1e-4, atol=1e-6):
                wrong.append(f"{name} differs")
    _refuse(path, wrong)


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
