"""The model card a pushed cfvla checkpoint carries: what it is, what it started from, and what loading needs.

LeRobot's own card (``PreTrainedPolicy.generate_model_card``) would tell a reader to load the checkpoint with
plain LeRobot, which cannot (the policy type lives in this plugin), and to fine-tune with
``--policy.path=<base model>``, which is not how cfvla starts from pi0.5. This card keeps LeRobot's metadata
(license, ``library_name: lerobot``, ``pipeline_tag: robotics``, dataset, training settings, features, from
LeRobot's own ``_build_card_context``) and says instead:

- that loading needs ``pip install lerobot_policy_cfvla==<version>`` (with the LeRobot version it was built on);
- the method and its network evaluations per action chunk (NFE), the backbone and its size;
- the pi0.5 checkpoint it was initialised from (``pi05_weights``): as the hub ``base_model`` when it is a hub
  id, named in the text when it was a local directory (the hub's ``base_model`` must be a hub repo);
- the steps it was trained for and, for CF, the phase of its last step.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData

if TYPE_CHECKING:
    from .modeling_cfvla import CFVLAPolicy

PLUGIN = "lerobot_policy_cfvla"
METHOD_NAMES = {
    "cf": "CF-VLA coarse-to-fine (coarse Gaussian posterior at t=1, one fine pass at fine_time)",
    "flow": "flow matching (pi0.5's objective), Euler sampling",
    "mip": "MIP (two-step regression baseline)",
    "shortcut": "shortcut model (flow map: steps of any size, few-step sampling that keeps the modes)",
}

TEMPLATE = """---
{{ card_data }}
---

# {{ title }}

A policy of the LeRobot plugin `{{ plugin }}` (CF-VLA, coarse-to-fine action generation for
vision-language-action policies): {{ method_name }}, {{ nfe }} network evaluation{{ "s" if nfe != 1 else "" }}
per action chunk.

**Loading needs the plugin** (plain LeRobot does not know the `cfvla` policy type):

```bash
pip install {{ plugin }}=={{ plugin_version }}   # built on lerobot {{ lerobot_version }}
```

## Model

| | |
| --- | --- |
| Policy type | `cfvla` (`{{ plugin }}` {{ plugin_version }}) |
| Method | `{{ method }}`{% if recipe %} (recipe `{{ recipe }}`){% endif %} |
| Network evaluations per chunk (NFE) | {{ nfe }} |
| Backbone | {{ backbone }} |
| Action chunk | {{ chunk_size }} steps, {{ n_action_steps }} executed per chunk |
| Trained | {{ trained_steps }} optimizer steps
{%- if trained_phase %} (last step in CF phase {{ trained_phase }}){% endif %} |
{% if ema_decay and ema_updates %}| Sampled weights | EMA of the trained weights (`ema_decay={{ ema_decay }}`, \
{{ ema_updates }} steps averaged); `--policy.ema_decay=null` samples the trained weights |
{% endif %}| Initialised from | {{ init_from }} |

{% if input_features or output_features %}## Inputs and outputs

| Feature | Type | Shape |
| --- | --- | --- |
{% for name, feature in input_features.items() -%}
| `{{ name }}` (input) | {{ feature.type.value }} | `{{ feature.shape }}` |
{% endfor %}{% for name, feature in output_features.items() -%}
| `{{ name }}` (output) | {{ feature.type.value }} | `{{ feature.shape }}` |
{% endfor %}{% endif %}
{% if dataset %}## Training data

[{{ dataset.repo_id }}](https://huggingface.co/datasets/{{ dataset.repo_id }}): {{ dataset.episodes }} episodes,
{{ dataset.frames }} frames at {{ dataset.fps }} FPS
{%- if dataset.tasks %}; tasks: {% for task in dataset.tasks -%}
"{{ task }}"{% if not loop.last %}, {% endif %}
{%- endfor %}{% endif %}.
{% endif %}
{% if training %}## Training run

{{ training.steps }} steps at batch size {{ training.batch_size }}
{%- if training.optimizer %}, {{ training.optimizer }}{% endif %}
{%- if training.lr %} (lr {{ training.lr }}){% endif %}
{%- if training.seed is not none %}, seed {{ training.seed }}{% endif %}, lerobot {{ training.lerobot_version }}.
{% endif %}
## Use it

Evaluate in simulation or roll out on a robot with LeRobot's own commands, once the plugin is installed:

```bash
lerobot-eval --policy.path={{ repo_id }} --env.type=<env> --eval.n_episodes=50
lerobot-record --policy.path={{ repo_id }} --robot.type=<robot> ...   # runs select_action with the saved processors
```

From Python:

```python
from lerobot_policy_cfvla import CFVLAPolicy

policy = CFVLAPolicy.from_pretrained("{{ repo_id }}")
```

Settings that may change at evaluation (the NFE of flow and shortcut, unless trained for one NFE, their
`sampling_noise_scale`, `coarse_inference`, `refinement`, `ema_decay`, the device) are `--policy.<field>=...`
overrides; settings the weights were trained for are refused with the saved value named. Train your own:

```bash
lerobot-train --policy.type=cfvla --policy.method={{ method }} {{ train_init -}}
--dataset.repo_id=<dataset> \\
  --policy.repo_id=<you>/<name>
```
"""


def _looks_like_hub_id(name: str) -> bool:
    """Tell whether ``name`` is an ``owner/name`` string that is not an existing local path."""
    parts = name.split("/")
    return len(parts) == 2 and all(parts) and not Path(name).expanduser().exists()


def card_fields(policy: CFVLAPolicy) -> dict[str, Any]:
    """Collect the values the card shows (method, NFE, backbone, base checkpoint, training progress)."""
    from . import __version__

    config = policy.config
    weights = config.pi05_weights
    parent = (
        str(config.pretrained_path) if config.pretrained_path else None
    )  # fine-tuned from a cfvla checkpoint
    source = parent or (str(weights) if weights else None)
    base_model = source if source and _looks_like_hub_id(source) else None
    kind = "cfvla" if parent else "pi0.5"
    if base_model:
        init_from = f"[{source}](https://huggingface.co/{source}) ({kind})"
    elif source:
        init_from = f"a local {kind} checkpoint (`{Path(source).name}`)"
    else:
        init_from = "random initialisation (trained from scratch)"
    if parent:
        init_from += "; the steps below are this fine-tuning's"
    if config.backbone == "pi05":
        size = "pi0.5's full size" if config.pi05_full_size else "reduced sizes"
        backbone = f"`pi05` (PaliGemma VLM + action expert, {size})"
        train_init = (
            f"--policy.backbone=pi05 --policy.pi05_weights={weights} "
            if weights
            else "--policy.backbone=pi05 "
        )
    else:
        backbone = (
            f"`{config.backbone}` ({sum(p.numel() for p in policy.parameters()) / 1e6:.1f}M parameters)"
        )
        train_init = f"--policy.backbone={config.backbone} "
    try:
        from lerobot import __version__ as lerobot_version
    except ImportError:  # pragma: no cover - lerobot is a dependency
        lerobot_version = "?"
    return {
        "plugin": PLUGIN,
        "plugin_version": __version__,
        "lerobot_version": lerobot_version,
        "method": config.method,
        "method_name": METHOD_NAMES.get(config.method, config.method),
        "recipe": getattr(config, "recipe", None) if config.method == "cf" else None,
        "nfe": int(policy.method.num_evaluations(policy.trained_steps)),
        "backbone": backbone,
        "chunk_size": config.chunk_size,
        "n_action_steps": config.n_action_steps,
        "trained_steps": policy.trained_steps,
        "trained_phase": policy.trained_phase,
        "ema_decay": config.ema_decay,
        "ema_updates": int(policy.model.ema.updates) if policy.model.ema is not None else 0,
        "base_model": base_model,
        "init_from": init_from,
        "train_init": train_init,
    }


def make_model_card(
    policy: CFVLAPolicy,
    dataset_repo_id: str | None,
    license: str | None,
    tags: list[str] | None,
    cfg: Any = None,
    dataset_meta: Any = None,
) -> ModelCard:
    """Build the card ``push_model_to_hub`` saves as ``README.md`` (see the module docstring)."""
    from lerobot.policies.pretrained import _build_card_context

    fields = card_fields(policy)
    config = policy.config
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | {"robotics", "lerobot", "cfvla", PLUGIN, f"cfvla-{config.method}"}),
        model_name="cfvla",
        datasets=dataset_repo_id,
        base_model=fields["base_model"],
    )
    context = _build_card_context(cfg, dataset_meta, config.input_features, config.output_features)
    repo_id = getattr(config, "repo_id", None) or "<hf_user>/<repo>"
    title = f"cfvla ({config.method}, NFE {fields['nfe']})"
    card = ModelCard.from_template(
        card_data, template_str=TEMPLATE, title=title, repo_id=repo_id, **context, **fields
    )
    card.validate()
    return card
