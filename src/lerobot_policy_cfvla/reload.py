"""Which config fields of a saved CF-VLA checkpoint may change when it is loaded again, and which may not.

LeRobot builds the config of ``--policy.path=<checkpoint>`` from the saved ``config.json`` plus the command
line's ``--policy.<field>=`` overrides, so a difference from the saved value is always something the user asked
for. Three kinds of field:

* ``STRUCTURAL_FIELDS`` shape the network: another value cannot load the saved weights. Refused at load, with
  the saved value named, for evaluation and fine-tuning alike.
* ``TRAINED_FOR_FIELDS`` change what the trained network's outputs mean to the sampler (the CF times, the
  coarse input, the phase schedule, the shortcut steps learnt, ...). A checkpoint sampled with another value
  samples garbage, so a policy loaded with one refuses to sample until it has been trained with it (fine-tuning
  with new values is fine). Only the fields its method and backbone read count
  (``trained_for_fields``). A flow checkpoint's ``phase1_steps`` means nothing to it.
* Every other field may change at load: the inference settings (``num_inference_steps``, ``sampling_noise_scale``,
  ``coarse_inference``, ``fine_step_size``, ``refinement``, ``n_action_steps``, ``device``, compilation), and the
  training-only settings (optimiser, loss weights, shortcut targets) that a fine-tuning run may set anew.
  ``ema_decay=null`` samples a checkpoint trained with an EMA with its trained weights.

``method`` is handled by the policy: another method fine-tunes the checkpoint's shared weights (see
``CFVLAPolicy._adopt``) and refuses to sample until trained.
"""

from __future__ import annotations

from typing import Any

from .configuration_cfvla import METHOD_FIELD_READERS, PI05_SIZE_FIELDS, backbone_of

STRUCTURAL_FIELDS = (
    "backbone",
    "chunk_size",
    "max_action_dim",
    "variance_modeling",
    "lite_dim",
    "lite_heads",
    "lite_encoder_layers",
    "lite_expert_layers",
    "lite_mlp_ratio",
    "lite_image_size",
    "lite_vision_encoder",
    "lite_max_task_tokens",
    *PI05_SIZE_FIELDS,
    "pi05_empty_cameras",
)

TRAINED_FOR_FIELDS = (
    "coarse_input",
    "noise_variance",
    "log_var_min",
    "log_var_max",
    "fine_time",
    "phase1_steps",
    "force_phase",
    "mip_fine_time",
    # the shortcut steps it learnt: another grid, map share or NFE would sample steps it never learnt
    "shortcut_grid",
    "shortcut_map_fraction",
    "shortcut_map_nfe",
    "pi05_min_period",
    "pi05_max_period",
)


def trained_for_fields(config: Any) -> tuple[str, ...]:
    """Return the ``TRAINED_FOR_FIELDS`` that ``config``'s method and backbone read (not another one's)."""
    of_method = tuple(
        name
        for name in TRAINED_FOR_FIELDS
        if config.method in METHOD_FIELD_READERS.get(name, (config.method,))
    )
    return _of_backbone(of_method, config.backbone)


# Read by the saved processors (policy_preprocessor.json), which LeRobot reloads as saved: an override of one of
# these on --policy would not be applied, so it is refused (with where to change it instead).
PROCESSOR_FIELDS = (
    "task_when_missing",
    "normalization_mapping",
    "pi05_tokenizer_name_or_path",
    "pi05_tokenizer_max_length",
)


def _normal(value: Any) -> Any:
    """Return the value as JSON stores it (tuples are lists, enums their values)."""
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):
        return {k: _normal(v) for k, v in value.items()}
    return getattr(value, "value", value)


def changed_fields(saved: dict[str, Any], config: Any, fields: tuple[str, ...]) -> dict[str, tuple[Any, Any]]:
    """``{field: (saved value, value now)}`` for the ``fields`` that differ (fields the save lacks are skipped)."""
    return {
        name: (saved[name], getattr(config, name))
        for name in fields
        if name in saved and _normal(saved[name]) != _normal(getattr(config, name))
    }


def describe(changes: dict[str, tuple[Any, Any]]) -> str:
    """``field=now (saved: value)`` for each change, comma-separated."""
    return ", ".join(f"{name}={now!r} (saved: {was!r})" for name, (was, now) in changes.items())


def _of_backbone(names: tuple[str, ...], backbone: str) -> tuple[str, ...]:
    """Return the ``names`` that are not another backbone's fields (``<backbone>_*``)."""
    return tuple(name for name in names if backbone_of(name) in (None, backbone))


def check_structure(saved: dict[str, Any], config: Any, path: str) -> None:
    """Refuse a change of a field that shapes the network (the saved weights could not load), or of ``recipe``.

    Another backbone's sizes shape nothing, so they may change (back to their defaults, say).
    """
    changes = changed_fields(
        saved, config, _of_backbone(STRUCTURAL_FIELDS, saved.get("backbone", config.backbone))
    )
    if changes:
        raise ValueError(
            f"The checkpoint {path} was saved with other network sizes than this config asks for: "
            f"{describe(changes)}. Its weights fit only the saved values: drop these overrides "
            "(--policy.path reuses the sizes saved in its config.json; from Python, load without a config)."
        )
    recipe = changed_fields(saved, config, ("recipe",))
    if recipe:
        raise ValueError(
            f"{describe(recipe)}: a recipe only fills the fields left unset when a config is created, and the "
            f"checkpoint's config.json already holds them (coarse_input={saved.get('coarse_input')!r}, "
            f"coarse_inference={saved.get('coarse_inference')!r}, fine_step_size={saved.get('fine_step_size')!r}), "
            "so it would change nothing. Set the fields instead: the release's inference is "
            f"--policy.coarse_inference=mean --policy.fine_step_size={saved.get('fine_time')}."
        )


def check_processor_settings(saved: dict[str, Any], config: Any, path: str, training: bool = False) -> None:
    """Refuse an override of a setting the saved processors hold (it would be silently ignored).

    ``lerobot-train`` does apply ``normalization_mapping`` to reloaded processors (it overrides their ``norm_map``),
    so it may change there; ``lerobot-eval`` and the Python API reload the saved processors as they are.
    """
    fields = tuple(f for f in PROCESSOR_FIELDS if not (training and f == "normalization_mapping"))
    changes = changed_fields(saved, config, fields)
    if changes:
        raise ValueError(
            f"{describe(changes)}: these settings live in the checkpoint's saved processors, which LeRobot "
            f"reloads as saved, so a --policy.<field> override would be ignored. Drop the override and edit the "
            f"field of that step in {path}/policy_preprocessor.json instead (task_when_missing: the "
            "cfvla_byte_task_tokenizer or cfvla_fill_missing_task step; the tokenizer: a copy is saved in the "
            "checkpoint (cfvla_pi05_tokenizer step; tokenizer_name of the tokenizer_processor step in checkpoints "
            "written before it); normalisation: the normalizer_processor step)."
        )


__all__ = [
    "PROCESSOR_FIELDS",
    "STRUCTURAL_FIELDS",
    "TRAINED_FOR_FIELDS",
    "changed_fields",
    "check_processor_settings",
    "check_structure",
    "describe",
    "trained_for_fields",
]
