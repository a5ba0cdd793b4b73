"""Simulator-tier rows: the plugin's rows of the paper's tables plus LeRobot's ACT and diffusion as peers."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from ..common.rows import FLOW_TEACHER, ROWS, Row
from .profile import SimProfile


@dataclass(frozen=True)
class SimRow(Row):
    """A ``Row`` of any LeRobot policy type (``cfvla`` for the plugin's rows)."""

    policy_type: str = "cfvla"
    # Fine-tune this row's checkpoint (a row id of the same tier and seed) instead of training from scratch, for
    # ``init_steps`` steps; FLOW_TEACHER in ``train`` then names that checkpoint too.
    init_from: str | None = None
    init_steps: int | None = None
    # Evaluate the training's earlier checkpoints for the learning curve (a fine-tuning never: its base has them).
    curve: bool = True

    def train_steps(self, profile_steps: int) -> int:
        """Steps this row trains: the profile's, or ``init_steps`` of a fine-tuning when fewer (smoke profiles)."""
        return min(self.init_steps or profile_steps, profile_steps)

    @property
    def train_id(self) -> str:
        """Rows with the same policy type and training fields share one trained checkpoint."""
        start = f"from={self.init_from}@{self.init_steps}:" if self.init_from else ""
        return f"{self.policy_type}:{start}{super().train_id}"


# The plugin's flow -> shortcut recipe (README, Shortcut): the flow row's checkpoint fine-tuned as a shortcut model
# for FINETUNE_STEPS more steps, distilled from that flow checkpoint as a frozen teacher.
FINETUNE_STEPS = 1000
FINETUNE = {"method": "shortcut", "num_inference_steps": 2, "shortcut_teacher_path": FLOW_TEACHER}


def finetune_rows(
    name: str,
    nfes: tuple[int, ...],
    train: dict[str, Any] = FINETUNE,
    steps: int = FINETUNE_STEPS,
    detail: str = "",
    base: str = "flow10",
) -> tuple[SimRow, ...]:
    """Rows ``<name><k>`` for each NFE k: the ``base`` row's checkpoint fine-tuned with ``train`` for ``steps``
    steps (one training), sampled with k steps; ``detail`` names what differs from the recipe in the label."""
    return tuple(
        SimRow(
            f"{name}{k}",
            f"shortcut fine-tuned from flow ({steps} steps, flow teacher{detail}), NFE {k}",
            train,
            {"num_inference_steps": k},
            init_from=base,
            init_steps=steps,
        )
        for k in nfes
    )


# NFE 8 = shortcut_grid: every step is the flow-matching step (no flow-map step)
FINETUNE_ROWS = finetune_rows("shortcut_ft", (1, 2, 4, 8))
# The same fine-tuning at a tenth of lite's learning rate (3e-5 after 100 warm-up steps, decaying to 3e-6): does a
# gentler fine-tuning keep the base's success where the default one lost it (state tier, 2026-12-17)?
GENTLE_FINETUNE_ROWS = finetune_rows(
    "shortcut_ftlow",
    (2, 8),
    {**FINETUNE, "optimizer_lr": 3e-5, "scheduler_warmup_steps": 100, "scheduler_decay_lr": 3e-6},
    detail=", lr 3e-5",
)
# The same fine-tuning with one teacher Euler step per flow-map target: the target of a step d is then the
# teacher's velocity at its start, so the flow map learns the coarse Euler step of flow NFE 1/d rather than the
# accurate ODE solution (tests whether the accurate targets, not the fine-tuning, cost the success; 2026-12-17).
COARSE_TARGET_ROWS = finetune_rows(
    "shortcut_ftcoarse", (2,), {**FINETUNE, "shortcut_teacher_steps": 1}, detail=", 1 teacher step per target"
)


def noise_scale_rows(rows: tuple[SimRow, ...], scales: tuple[float, ...]) -> tuple[SimRow, ...]:
    """Each row's checkpoint sampled from scaled starting noise: ``<id>_noise<100 x scale>``, the evaluation
    override ``sampling_noise_scale`` (flow and shortcut rows; 1 is the trained distribution), final checkpoint
    only (no learning curve of its own)."""
    if any(abs(100 * scale - round(100 * scale)) > 1e-9 for scale in scales):
        raise ValueError(f"noise scales name their rows in hundredths: {scales} must be multiples of 0.01")
    return tuple(
        replace(
            row,
            id=f"{row.id}_noise{round(100 * scale):03d}",
            label=f"{row.label}, noise scale {scale:g}",
            infer={**row.infer, "sampling_noise_scale": scale},
            curve=False,
        )
        for row in rows
        for scale in scales
    )


# One learning curve per shortcut training, its NFE 2 row's (the tier's main shortcut row).
_BASE_ROWS = tuple(
    SimRow(r.id, r.label, r.train, r.infer, curve=r.id not in ("shortcut1", "shortcut4")) for r in ROWS
)
_BY_ID = {row.id: row for row in (*_BASE_ROWS, *FINETUNE_ROWS)}
# Half-scale starting noise (a sampling temperature) on the state tier, whose demos carry action noise. On the
# bypass tier's seed 2 it lifted flow NFE 10 and the fine-tuned shortcut; seeds 0-1 did not repeat it (2026-12-17).
NOISE_SCALE_ROWS = noise_scale_rows(
    tuple(_BY_ID[i] for i in ("flow10", "flow2", "shortcut2", "shortcut_ft2")), (0.5,)
)
SIM_ROWS: tuple[SimRow, ...] = (
    *_BASE_ROWS,
    SimRow("act", "LeRobot ACT", {}, policy_type="act"),
    SimRow("diffusion", "LeRobot diffusion (DDIM, 10 steps)", {}, policy_type="diffusion"),
    *FINETUNE_ROWS,
    *GENTLE_FINETUNE_ROWS,
    *COARSE_TARGET_ROWS,
    *NOISE_SCALE_ROWS,
)
SIM_ROWS_BY_ID = {row.id: row for row in SIM_ROWS}
REFERENCE_ROW = "flow10"
# The rows a profile runs when --rows is not given (every row otherwise), in the order they train: the rows the
# issue's comparison needs first, so that a partial run holds them.
PROFILE_ROWS = {
    "state": (
        "flow10",
        "flow2",
        "cf",
        "shortcut_ft1",
        "shortcut_ft2",
        "shortcut_ft4",
        "shortcut_ft8",
        "shortcut_ftlow2",
        "shortcut_ftlow8",
        "shortcut_ftcoarse2",
        "mip",
        "act",
        "diffusion",
        # the shortcut from scratch before the two cf ablations: the fine-tuned shortcut lost success on this tier
        "shortcut1",
        "shortcut2",
        "shortcut4",
        # the noise-scale rows evaluate checkpoints above (no training of their own)
        "flow10_noise050",
        "flow2_noise050",
        "shortcut2_noise050",
        "shortcut_ft2_noise050",
        "cf_release",
        "cf_no_phase1",
    ),
    # The smoke runs: one training of each kind this tier adds (flow, sampled at NFE 10 and 2; cf; the shortcut),
    # so that run_benchmark.py --profile quick stays within 15 minutes on 2 cores; the state smoke run trains ACT.
    "quick": ("flow10", "flow2", "cf", "shortcut2"),
    "state_quick": ("flow10", "cf", "act"),
}


def policy_fields(row: SimRow, profile: SimProfile) -> dict[str, Any]:
    """``--policy.<field>`` values of ``row``'s training: shared budget fields, then the row's own."""
    common = {"device": "cpu", "push_to_hub": False}
    if row.policy_type == "cfvla":
        base = {
            "backbone": "lite",
            "chunk_size": profile.chunk_size,
            "n_action_steps": profile.n_action_steps,
            "lite_image_size": profile.image_size,
            "phase1_steps": profile.phase1_steps,
        }
    elif row.policy_type == "act":
        # 12M-parameter ACT (the calibration of notes/environment.md): from-scratch ResNet-18 (offline), the
        # backbone trained at the transformer's lr (ACT's 1e-5 backbone default is meant for ImageNet weights).
        base = {
            "chunk_size": profile.chunk_size,
            "n_action_steps": profile.n_action_steps,
            "pretrained_backbone_weights": None,
            "dim_model": 128,
            "dim_feedforward": 512,
            "optimizer_lr": 1e-4,
            "optimizer_lr_backbone": 1e-4,
        }
    elif row.policy_type == "diffusion":
        # A small U-Net (down_dims 64/128/256) with group norm (from scratch), DDIM with 10 sampling steps.
        base = {
            "horizon": 16,
            "n_action_steps": 8,
            "pretrained_backbone_weights": None,
            "use_group_norm": True,
            "down_dims": [64, 128, 256],
            "noise_scheduler_type": "DDIM",
            "num_inference_steps": 10,
            "scheduler_warmup_steps": max(profile.steps // 10, 1),
        }
    else:
        raise ValueError(f"unknown policy type {row.policy_type!r} in row {row.id!r}")
    return common | base | row.train


def cli_value(value: Any) -> str:
    """A value as draccus parses it on LeRobot's command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(cli_value(v) for v in value) + "]"
    return str(value)


def cli_fields(fields: dict[str, Any], prefix: str = "--policy.") -> list[str]:
    """``--policy.<k>=<v>`` arguments for ``fields``."""
    return [f"{prefix}{k}={cli_value(v)}" for k, v in fields.items()]
