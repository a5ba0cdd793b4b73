"""lerobot-train / lerobot-eval as real subprocesses on a LeRobotDataset written here and LeRobot's PushT env."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import TASK, write_tiny_dataset
from safetensors.torch import load_file

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
TINY = [
    "--policy.type=cfvla",
    "--policy.backbone=lite",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.chunk_size=8",
    "--policy.n_action_steps=8",
    "--policy.lite_dim=32",
    "--policy.lite_heads=2",
    "--policy.lite_encoder_layers=1",
    "--policy.lite_expert_layers=1",
    "--policy.lite_image_size=32",
    "--policy.phase1_steps=3",
    f"--policy.task_when_missing={TASK}",
]


def _run(args: list[str], cwd: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{args[0]} failed:\n{output[-6000:]}"
    return output


def _trained_steps(pretrained_dir: Path) -> int:
    return int(load_file(str(pretrained_dir / "model.safetensors"))["model.trained_steps"])


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e")
    write_tiny_dataset(work / "dataset", episodes=3, frames=24)
    out_dir = work / "train"
    train = [
        str(BIN / "lerobot-train"),
        *TINY,
        "--dataset.repo_id=local/cfvla_tiny",
        f"--dataset.root={work / 'dataset'}",
        f"--output_dir={out_dir}",
        "--steps=2",
        "--save_freq=2",
        "--log_freq=1",
        "--batch_size=4",
        "--num_workers=0",
        "--seed=0",
    ]
    first = _run(train, work)
    config_path = out_dir / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    resumed = _run(
        [
            str(BIN / "lerobot-train"),
            "--resume=true",
            f"--config_path={config_path}",
            "--steps=4",
            "--save_freq=2",
            "--log_freq=1",
        ],
        work,
    )
    return work, out_dir, first, resumed


def test_train_writes_checkpoints_logs_phases_and_resumes_across_the_switch(trained_run):
    _work, out_dir, first, resumed = trained_run
    for step, expected_counter in (("000002", 2), ("000004", 4)):
        pretrained = out_dir / "checkpoints" / step / "pretrained_model"
        for name in (
            "config.json",
            "model.safetensors",
            "policy_preprocessor.json",
            "policy_postprocessor.json",
        ):
            assert (pretrained / name).is_file(), name
        assert _trained_steps(pretrained) == expected_counter
        assert json.loads((pretrained / "config.json").read_text())["type"] == "cfvla"
    # Phase I for optimizer steps 0..2, Phase II from step 3 on (phase1_steps=3), split across the resume.
    assert "loss_endpoint" in first and "loss_proxy" in first and "loss_fine" not in first
    assert "loss_fine" in resumed and "loss_kl" in resumed
    assert re.search(r"Phase I warm-up done after 3 steps", resumed)


def test_checkpoint_reloads_and_predicts(trained_run):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_cfvla import CFVLAPolicy

    _, out_dir, _, _ = trained_run
    pretrained = out_dir / "checkpoints" / "000004" / "pretrained_model"
    policy = CFVLAPolicy.from_pretrained(pretrained)
    assert policy.trained_steps == 4 and policy.phase == 2
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(pretrained))
    obs = {
        "observation.image": torch.rand(1, 3, 384, 384),
        "observation.state": torch.tensor([[200.0, 300.0]]),
        "task": [""],
    }
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 2) and torch.isfinite(action).all()


def test_eval_runs_an_episode_in_pusht(trained_run):
    work, out_dir, _, _ = trained_run
    pretrained = out_dir / "checkpoints" / "000004" / "pretrained_model"
    eval_dir = work / "eval"
    _run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={pretrained}",
            "--policy.device=cpu",
            "--env.type=pusht",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={eval_dir}",
            "--seed=0",
        ],
        work,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 1
    assert overall["pc_success"] in (0.0, 100.0)  # one episode: either it succeeded or not
    assert overall["avg_max_reward"] > 0.0  # the policy moved the agent: PushT rewards block coverage
    assert [task["task_group"] for task in info["per_task"]] == ["pusht"]
    assert all(Path(p).is_file() and Path(p).stat().st_size > 0 for p in overall["video_paths"])


def test_multi_process_training_with_accelerate(tmp_path):
    """`accelerate launch` (2 CPU processes, DDP over gloo) trains across the phase switch and checkpoints."""
    write_tiny_dataset(tmp_path / "dataset", episodes=2, frames=16)
    out_dir = tmp_path / "train"
    log = _run(
        [
            str(BIN / "accelerate"),
            "launch",
            "--cpu",
            "--num_processes=2",
            "--num_machines=1",
            "--mixed_precision=no",
            "--dynamo_backend=no",
            str(BIN / "lerobot-train"),
            *[arg.replace("phase1_steps=3", "phase1_steps=2") for arg in TINY],
            "--dataset.repo_id=local/cfvla_tiny",
            f"--dataset.root={tmp_path / 'dataset'}",
            f"--output_dir={out_dir}",
            "--steps=4",
            "--save_freq=4",
            "--log_freq=1",
            "--batch_size=2",
            "--num_workers=0",
        ],
        tmp_path,
    )
    assert "loss_proxy" in log and "loss_fine" in log
    assert _trained_steps(out_dir / "checkpoints" / "000004" / "pretrained_model") == 4
