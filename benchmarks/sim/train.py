"""One training run: a ``lerobot-train`` subprocess on the tier's dataset, with the row's policy settings."""

from __future__ import annotations

import json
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

RESUME_MARK = "[sim tier] resuming from step "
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


def logged_losses(log_text: str, command: list[str]) -> list[tuple[str, float]]:
    """The (step label, loss) pairs lerobot-train logged, in order; after each resume, the run's own again.

    A resumed run repeats the steps its killed predecessor logged after the checkpoint; those are dropped (the
    labels, e.g. "2K", are rounded, so it counts entries: ``--log_freq`` steps each).
    """
    log_freq = int(next(a for a in command if a.startswith("--log_freq=")).split("=", 1)[1])
    parts = re.split(rf"^{re.escape(RESUME_MARK)}(\d+):.*$", log_text, flags=re.MULTILINE)
    losses = [(step, float(loss)) for step, loss in LOSS_RE.findall(parts[0])]
    for resumed_from, segment in zip(parts[1::2], parts[2::2], strict=True):
        kept = losses[: int(resumed_from) // log_freq]
        losses = kept + [(step, float(loss)) for step, loss in LOSS_RE.findall(segment)]
    return losses


def saved_step(pretrained_dir: Path) -> int | None:
    """The training step a checkpoint's ``pretrained_model`` folder was saved at (its ``training_state``), if any."""
    step_path = Path(pretrained_dir).parent / "training_state" / "training_step.json"
    if not (Path(pretrained_dir) / "config.json").is_file() or not step_path.is_file():
        return None
    return int(json.loads(step_path.read_text())["step"])


def resumable_step(out_dir: Path, command: list[str]) -> int | None:
    """The step of ``out_dir``'s last checkpoint when an interrupted run of ``command`` can resume from it.

    That needs the checkpoint's training state and a saved config with the same ``--steps`` and ``--seed`` as
    ``command`` (the output folder is keyed by everything else) and a step short of the total; else ``None``.
    """
    config_path = checkpoint_dir(out_dir) / "train_config.json"
    step = saved_step(checkpoint_dir(out_dir))
    if step is None or not config_path.is_file():
        return None
    saved = json.loads(config_path.read_text())
    wanted = {a.split("=", 1)[0][2:]: a.split("=", 1)[1] for a in command if a.startswith("--") and "=" in a}
    same = str(saved.get("steps")) == wanted.get("steps") and str(saved.get("seed")) == wanted.get("seed")
    return step if same and 0 < step < int(saved["steps"]) else None


def run_training(
    row: SimRow,
    profile: SimProfile,
    dataset_root: Path,
    out_dir: Path,
    seed: int,
    command: list[str] | None = None,
) -> dict:
    """Train, resuming an interrupted run from its last checkpoint; return the checkpoint, seconds and losses.

    ``command`` replaces the row's ``train_command`` (e.g. a ``finetune_command``). An ``out_dir`` left by a run
    that was stopped after saving a checkpoint continues with ``lerobot-train --resume=true`` (optimizer,
    scheduler and RNG state restored; the record's ``resumed_from_step`` says so, and ``train_seconds`` counts
    this invocation only); any other leftover ``out_dir`` is replaced.

    Raises ``RuntimeError`` with the log's tail when lerobot-train fails.
    """
    out_dir = Path(out_dir)
    command = command or train_command(row, profile, dataset_root, out_dir, seed)
    log_path = out_dir.with_name(out_dir.name + ".log")
    resumed_from = resumable_step(out_dir, command)
    if resumed_from is None:
        if out_dir.exists():
            shutil.rmtree(out_dir)  # lerobot-train refuses an existing output_dir without --resume
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        run, mode = command, "w"
    else:
        config_path = out_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        run, mode = [lerobot_train_bin(), "--resume=true", f"--config_path={config_path}"], "a"
    start = time.perf_counter()
    with log_path.open(mode) as log:
        if resumed_from is not None:
            log.write(f"\n{RESUME_MARK}{resumed_from}: {' '.join(run)}\n")
            log.flush()
        proc = subprocess.run(run, stdout=log, stderr=subprocess.STDOUT, text=True, check=False)
    seconds = time.perf_counter() - start
    text = log_path.read_text()
    if proc.returncode != 0 or not (checkpoint_dir(out_dir) / "config.json").is_file():
        tail = "\n".join(text.splitlines()[-30:])
        raise RuntimeError(f"lerobot-train failed for {row.id} seed {seed} (log {log_path}):\n{tail}")
    losses = logged_losses(text, command)
    return {
        "checkpoint": str(checkpoint_dir(out_dir)),
        "train_seconds": seconds,
        "logged_losses": losses,
        "command": command,
        "resumed_from_step": resumed_from,
    }
