"""One training run: a ``lerobot-train`` subprocess on the tier's dataset, with the row's policy settings."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path

from ..common.results import ResultCache, RunSpec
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
    log_freq = int(command_value(command, "log_freq") or 1)
    parts = re.split(rf"^{re.escape(RESUME_MARK)}(\d+):.*$", log_text, flags=re.MULTILINE)
    losses = [(step, float(loss)) for step, loss in LOSS_RE.findall(parts[0])]
    for resumed_from, segment in zip(parts[1::2], parts[2::2], strict=True):
        kept = losses[: int(resumed_from) // log_freq]
        losses = kept + [(step, float(loss)) for step, loss in LOSS_RE.findall(segment)]
    return losses


def _read_json(path: Path) -> dict | None:
    """``path``'s JSON object, or ``None`` when it is missing or damaged (a write cut short)."""
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def saved_step(pretrained_dir: Path) -> int | None:
    """The training step a checkpoint's ``pretrained_model`` folder was saved at (its ``training_state``), if any."""
    state = _read_json(Path(pretrained_dir).parent / "training_state" / "training_step.json")
    if state is None or not (Path(pretrained_dir) / "config.json").is_file():
        return None
    step = state.get("step")
    return step if isinstance(step, int) else None


def command_value(command: list[str], flag: str) -> str | None:
    """The value of ``--<flag>=...`` in ``command``, if given."""
    prefix = f"--{flag}="
    return next((a[len(prefix) :] for a in command if a.startswith(prefix)), None)


def finished_training(record: dict | None, row: SimRow, profile_steps: int) -> bool:
    """A cached training record whose checkpoint is on disk, saved at the training's last step."""
    return record is not None and saved_step(record["result"]["checkpoint"]) == row.train_steps(profile_steps)


def same_losses(training: dict, record: dict) -> bool:
    """Whether a new training logged the cached ``record``'s losses (compared as the cache stores them, JSON)."""
    return json.loads(json.dumps(training["logged_losses"])) == record["result"]["logged_losses"]


def store_training(
    cache: ResultCache,
    spec: RunSpec,
    recorded: dict | None,
    again: dict,
    stale: Callable[[], Iterable[Path]],
    provenance: dict,
    same_data: bool = True,
) -> tuple[dict, bool]:
    """Store the training ``again`` under ``spec``; return (its record, whether it is ``recorded``'s training).

    A retraining of ``recorded`` (its checkpoint gone or unfinished) that logged its losses on the same data is the
    same training: its evaluations stand, and the record keeps its result, commit and time
    (``ResultCache.put_retraining``). One that did not is another checkpoint: the cached evaluations of the old one
    (``stale()``, their files) are deleted and the new training replaces the record. A first training
    (``recorded`` None) is stored as it is.
    """
    if recorded is not None and same_data and same_losses(again, recorded):
        return cache.put_retraining(spec, recorded, again, provenance), True
    if recorded is not None:
        for path in stale():
            path.unlink(missing_ok=True)
    return cache.put(spec, again, **provenance), recorded is None


def fine_tuning_base(
    row: SimRow,
    seed: int,
    base: dict | None,
    evaluated: bool,
    profile_steps: int,
    base_row: SimRow,
    retrain: Callable[[dict], tuple[dict, bool]],
    role: str,
) -> dict:
    """The training record ``base`` of the row ``row`` builds on (``base_row``: its ``init_from``, or the row whose
    episodes it records), retrained if its checkpoint is lost; ``role`` says how, in the errors.

    ``retrain(base)`` trains the base again from step 0 and returns (record, whether it logged the recorded
    losses). One that did not is another checkpoint, whose cached evaluations ``retrain`` has dropped: an error
    says so, so that nothing builds on an unevaluated base.
    """
    name = base_row.id
    if base is None:
        raise RuntimeError(
            f"row {row.id} {role} the {name} checkpoint of seed {seed}, which is not trained yet: "
            f"put {name} before it in --rows."
        )
    if not evaluated:
        raise RuntimeError(
            f"row {row.id} {role} the {name} checkpoint of seed {seed}, which has no evaluation: put "
            f"{name} before it in --rows, so that the base is evaluated first."
        )
    if finished_training(base, base_row, profile_steps):
        return base
    base, same = retrain(base)
    if not same:
        raise RuntimeError(
            f"retraining the {name} checkpoint of seed {seed} gave other losses than the recorded "
            f"training, so its cached evaluations no longer describe it: they were deleted. Run again to "
            f"re-evaluate {name} before {row.id}."
        )
    return base


def resumable_step(out_dir: Path, command: list[str]) -> int | None:
    """The step of ``out_dir``'s last checkpoint when a run of ``command`` left it there, else ``None``.

    The saved config must name this ``out_dir`` and the same ``--steps`` and ``--seed`` (the folder is keyed by
    everything else), and the checkpoint must carry its training state. A fine-tuning (``--policy.path``) never
    resumes: its base may have been retrained since. The step may equal the total (a finished run whose record
    was not written).
    """
    if command_value(command, "policy.path") is not None:
        return None
    step = saved_step(checkpoint_dir(out_dir))
    saved = _read_json(checkpoint_dir(out_dir) / "train_config.json")
    if step is None or saved is None:
        return None
    same = (
        str(saved.get("output_dir")) == str(out_dir)
        and str(saved.get("steps")) == command_value(command, "steps")
        and str(saved.get("seed")) == command_value(command, "seed")
    )
    return step if same and 0 < step <= int(saved["steps"]) else None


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
    of the same command that was stopped after saving a checkpoint continues with ``lerobot-train --resume=true``
    (optimizer, scheduler, RNG state and data order restored, yet the weights are not bit-identical to an
    uninterrupted run's: tests/benchmarks/test_sim_runner_state.py); the record's ``resumed_from_step`` says so, and
    its ``train_seconds`` counts this invocation only. A run that had already finished is not run again
    (``resumed_from_step`` equals the total, ``train_seconds`` is 0). Any other leftover ``out_dir`` is replaced.

    Raises ``RuntimeError`` with the log's tail when lerobot-train fails or stops short of ``--steps``.
    """
    out_dir = Path(out_dir)
    command = command or train_command(row, profile, dataset_root, out_dir, seed)
    total = int(command_value(command, "steps") or 0)
    log_path = out_dir.with_name(out_dir.name + ".log")
    resumed_from = resumable_step(out_dir, command)
    start = time.perf_counter()
    failed = False
    if resumed_from != total or not log_path.is_file():  # else: finished before, checkpoint and log are there
        if resumed_from in (None, total):
            resumed_from = None
            if out_dir.exists():
                shutil.rmtree(out_dir)  # lerobot-train refuses an existing output_dir without --resume
            out_dir.parent.mkdir(parents=True, exist_ok=True)
            run = command
        else:
            config_path = checkpoint_dir(out_dir) / "train_config.json"
            run = [
                lerobot_train_bin(),
                "--resume=true",
                f"--config_path={config_path}",
                f"--output_dir={out_dir}",
            ]
        with log_path.open("w" if resumed_from is None else "a") as log:
            if resumed_from is not None:
                log.write(f"\n{RESUME_MARK}{resumed_from}: {' '.join(run)}\n")
                log.flush()
            proc = subprocess.run(run, stdout=log, stderr=subprocess.STDOUT, text=True, check=False)
        failed = proc.returncode != 0
    seconds = time.perf_counter() - start
    text = log_path.read_text()
    if failed or saved_step(checkpoint_dir(out_dir)) != total:
        tail = "\n".join(text.splitlines()[-30:])
        raise RuntimeError(
            f"lerobot-train failed or stopped before step {total} for {row.id} seed {seed} (log {log_path}):\n{tail}"
        )
    return {
        "checkpoint": str(checkpoint_dir(out_dir)),
        "train_seconds": seconds,
        "logged_losses": logged_losses(text, command),
        "command": command,
        "resumed_from_step": resumed_from,
    }
