"""One training run: a ``lerobot-train`` subprocess on the tier's dataset, with the row's policy settings."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from .dataset import REPO_ID
from .profile import SimProfile
from .rows import SimRow, cli_fields, policy_fields

LOSS_RE = re.compile(r"step:\s*(\S+).*?loss:\s*([-+0-9.eE]+)")


def lerobot_train_bin() -> str:
    """``lerobot-train`` next to the running interpreter (the venv's), else on ``PATH``."""
    candidate = Path(sys.executable).with_name("lerobot-train")
    return str(candidate) if candidate.exists() else "lerobot-train"


def train_command(
    row: SimRow, profile: SimProfile, dataset_root: Path, out_dir: Path, seed: int
) -> list[str]:
    """The ``lerobot-train`` command line of ``row`` for training seed ``seed``."""
    return [
        lerobot_train_bin(),
        f"--policy.type={row.policy_type}",
        *cli_fields(policy_fields(row, profile)),
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={out_dir}",
        f"--steps={profile.steps}",
        f"--save_freq={profile.save_freq}",
        f"--log_freq={max(profile.steps // 10, 1)}",
        f"--batch_size={profile.batch_size}",
        f"--num_workers={profile.num_workers}",
        f"--dataloader_multiprocessing_context={profile.dataloader_start_method}",
        f"--seed={seed}",
        "--wandb.enable=false",
    ]


def finetune_command(
    row: SimRow, profile: SimProfile, dataset_root: Path, out_dir: Path, seed: int, base: str
) -> list[str]:
    """``lerobot-train --policy.path=<base>`` plus the row's fields (FLOW_TEACHER -> base).

    It runs ``init_steps`` steps, or the profile's steps when those are fewer (a smoke profile).
    """
    from ..common.rows import FLOW_TEACHER

    profile = replace(profile, steps=row.train_steps(profile.steps), curve_points=1)
    run_args = [
        a
        for a in train_command(row, profile, dataset_root, out_dir, seed)[1:]
        if not a.startswith("--policy.")
    ]
    fields = {k: (base if v == FLOW_TEACHER else v) for k, v in row.train.items()}
    return [lerobot_train_bin(), f"--policy.path={base}", *cli_fields(fields), *run_args]


def checkpoint_dir(out_dir: Path, step: int | None = None, total_steps: int | None = None) -> Path:
    """The ``pretrained_model`` folder of the run's last checkpoint, or of the one saved at ``step``."""
    if step is None:
        return Path(out_dir) / "checkpoints" / "last" / "pretrained_model"
    from lerobot.common.train_utils import get_step_identifier

    return Path(out_dir) / "checkpoints" / get_step_identifier(step, total_steps or step) / "pretrained_model"


def run_training(
    row: SimRow,
    profile: SimProfile,
    dataset_root: Path,
    out_dir: Path,
    seed: int,
    command: list[str] | None = None,
) -> dict:
    """Train (replacing an unfinished ``out_dir``); return the checkpoint, wall seconds and logged losses.

    ``command`` replaces the row's ``train_command`` (e.g. a ``finetune_command``).

    Raises ``RuntimeError`` with the log's tail when lerobot-train fails.
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        shutil.rmtree(out_dir)  # lerobot-train refuses an existing output_dir without --resume
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    command = command or train_command(row, profile, dataset_root, out_dir, seed)
    log_path = out_dir.with_name(out_dir.name + ".log")
    start = time.perf_counter()
    with log_path.open("w") as log:
        proc = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, text=True, check=False)
    seconds = time.perf_counter() - start
    text = log_path.read_text()
    if proc.returncode != 0 or not (checkpoint_dir(out_dir) / "config.json").is_file():
        tail = "\n".join(text.splitlines()[-30:])
        raise RuntimeError(f"lerobot-train failed for {row.id} seed {seed} (log {log_path}):\n{tail}")
    losses = [(step, float(loss)) for step, loss in LOSS_RE.findall(text)]
    return {
        "checkpoint": str(checkpoint_dir(out_dir)),
        "train_seconds": seconds,
        "logged_losses": losses,
        "command": command,
    }
