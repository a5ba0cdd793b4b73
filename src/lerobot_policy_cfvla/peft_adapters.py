"""LoRA / PEFT for CF-VLA through LeRobot's own path (``lerobot-train --peft.*``), from a pi0.5 or CF-VLA checkpoint.

LeRobot wraps the policy with ``PreTrainedPolicy.wrap_with_peft`` and reloads an adapter by building the policy from
the adapter's ``base_model_name_or_path`` and loading the adapter on it. Three things make that work for CF-VLA:

- the base is the checkpoint the run started from: ``--policy.pretrained_path`` (a CF-VLA checkpoint) or, for a run
  started from pi0.5, the pi0.5 checkpoint (``pi05_weights``; LeRobot would see no ``pretrained_path`` there);
- the parameters the method adds to that base (CF's log-variance head, the shortcut's step-size embedding) are not
  in it, so they train in full (PEFT's ``modules_to_save``) and travel in the adapter; an adapter without them is
  refused, as its reload would sample with freshly initialised ones;
- the adapter files hold no step counter, so the config carries it (``trained_steps``) and a reload restores it,
  so CF's phase and a resumed run's schedule are right.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .modeling_cfvla import CFVLAPolicy

PREFIX = "model.backbone."  # where the backbone sits in the policy's module tree


def adapted_checkpoint(policy: CFVLAPolicy) -> str | None:
    """Return the checkpoint an adapter of ``policy`` adapts: its ``pretrained_path``, else its pi0.5 weights.

    A local directory is made absolute: the adapter records it, and is loaded later from anywhere.
    """
    from .backbones import BACKBONES

    config = policy.config
    field = BACKBONES[config.backbone].weights_field
    value = config.pretrained_path or (getattr(config, field) if field else None)
    if not value:
        return None
    return str(Path(value).resolve()) if Path(value).is_dir() else str(value)


def full_training_modules(policy: CFVLAPolicy) -> list[str]:
    """Full names of the modules the method adds to its base network (trained in full, saved in the adapter)."""
    return [PREFIX + name for name in policy.model.backbone.method_specific_modules()]


def default_peft_targets(policy: CFVLAPolicy) -> dict[str, Any] | None:
    """LeRobot's default PEFT targets for CF-VLA: the backbone's LoRA layers, plus the method's own modules."""
    inner = policy.model.backbone.peft_target_modules()
    if inner is None:
        return None
    return {"target_modules": re.escape(PREFIX) + inner, "modules_to_save": full_training_modules(policy)}


def _saved(name: str, modules_to_save: Any) -> bool:
    """Whether PEFT's ``modules_to_save`` (module-name suffixes) covers module ``name``."""
    return any(name == m or name.endswith("." + m) for m in modules_to_save or ())


def validate_peft_config(policy: CFVLAPolicy, peft_config: Any) -> None:
    """Refuse an adapter that would reload wrongly: no base checkpoint, or the method's new modules left out."""
    if adapted_checkpoint(policy) is None:
        raise ValueError(
            "LoRA/PEFT adapts a trained checkpoint, and this CF-VLA policy starts from random weights. Start it from "
            "one: --policy.pretrained_path=<pi0.5 checkpoint> (with --policy.backbone=pi05) or --policy.path=<CF-VLA "
            "checkpoint>."
        )
    _refuse_ineffective_targets(policy, peft_config)
    if not policy.__dict__.get("_fresh_modules"):
        return  # the method's modules come from the base checkpoint: adapting them is the user's choice
    left_out = [m for m in full_training_modules(policy) if not _saved(m, peft_config.modules_to_save)]
    if left_out:
        given = list(peft_config.modules_to_save or [])
        fix = json.dumps([*given, *left_out])
        raise ValueError(
            f"--peft.full_training_modules={given} leaves out {left_out}, which method={policy.config.method} adds "
            f"to {adapted_checkpoint(policy)} (they start freshly initialised, so they must train in full and be "
            f"saved with the adapter). Add them, e.g. --peft.full_training_modules='{fix}', or "
            "leave the option unset for the defaults."
        )


def _refuse_ineffective_targets(policy: CFVLAPolicy, peft_config: Any) -> None:
    """Refuse target modules that an adapter would wrap without ever changing an output (its LoRA would not train)."""
    if getattr(peft_config, "target_modules", None) is None:
        return
    from peft.tuners.tuners_utils import check_target_module_exists

    ineffective = policy.model.backbone.peft_ineffective_targets()
    hits = {
        name: why
        for name, why in ineffective.items()
        if check_target_module_exists(peft_config, PREFIX + name)
    }
    if hits:
        first = next(iter(hits))
        defaults = default_peft_targets(policy)
        unset = f" for the defaults ({defaults['target_modules']!r})" if defaults else ""
        raise ValueError(
            f"--peft.target_modules={peft_config.target_modules!r} selects {sorted(PREFIX + n for n in hits)}, "
            f"which an adapter would wrap to no effect ({PREFIX + first}: {hits[first]}). Leave them out, or "
            f"leave --peft.target_modules unset{unset}."
        )


def check_adapter_covers_new_modules(policy: CFVLAPolicy, adapter_path: str, revision: str | None) -> None:
    """Before an adapter loads on a fresh base: it must hold the modules the method adds, or sampling is wrong."""
    config_file = _adapter_file(adapter_path, "adapter_config.json", revision)
    saved = json.loads(Path(config_file).read_text()).get("modules_to_save")
    left_out = [m for m in full_training_modules(policy) if not _saved(m, saved)]
    if left_out:
        raise ValueError(
            f"The adapter {adapter_path} does not hold {left_out} (its modules_to_save: {saved}), which "
            f"method={policy.config.method} adds to its base checkpoint: loading it would sample with freshly "
            "initialised ones. Train the adapter again with the default --peft.full_training_modules."
        )


def _adapter_file(path: str, name: str, revision: str | None) -> str:
    local = Path(path) / name
    if local.is_file():
        return str(local)
    from huggingface_hub import hf_hub_download

    return hf_hub_download(repo_id=str(path), filename=name, revision=revision)
