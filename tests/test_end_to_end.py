"""lerobot-train / lerobot-eval as real subprocesses on a LeRobotDataset written here and LeRobot's PushT env."""

from __future__ import annotations

import json
import re

import pytest
import torch
from helpers import (
    BIN,
    TINY_LITE_ARGS,
    eval_pusht_episode,
    resume_training,
    run_cli,
    train_args,
    trained_steps,
    write_tiny_dataset,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e")
    write_tiny_dataset(work / "dataset", episodes=3, frames=24)
    out_dir = work / "train"
    train = [
        str(BIN / "lerobot-train"),
        *TINY_LITE_ARGS,
        "--policy.ema_decay=0.9",
        *train_args(work / "dataset", out_dir, 2, 2, batch_size=4),
    ]
    first = run_cli(train, work)
    resumed = resume_training(out_dir, from_step=2, steps=4, cwd=work)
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
        assert trained_steps(pretrained) == expected_counter
        assert ema_updates(pretrained) == expected_counter  # the EMA is saved and continues on resume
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
    overall = eval_pusht_episode(pretrained, work / "eval", work)
    assert overall["avg_max_reward"] > 0.0  # the policy moved the agent: PushT rewards block coverage


def test_multi_process_training_with_accelerate(tmp_path):
    """`accelerate launch` (2 CPU processes, DDP over gloo) trains across the phase switch and checkpoints."""
    write_tiny_dataset(tmp_path / "dataset", episodes=2, frames=16)
    out_dir = tmp_path / "train"
    log = run_cli(
        [
            str(BIN / "accelerate"),
            "launch",
            "--cpu",
            "--num_processes=2",
            "--num_machines=1",
            "--mixed_precision=no",
            "--dynamo_backend=no",
            str(BIN / "lerobot-train"),
            *[arg.replace("phase1_steps=3", "phase1_steps=2") for arg in TINY_LITE_ARGS],
            "--policy.ema_decay=0.9",  # its buffers are left out of DDP's broadcasts
            *train_args(tmp_path / "dataset", out_dir, 4, 4, batch_size=2, seed=None),
        ],
        tmp_path,
    )
    assert "loss_proxy" in log and "loss_fine" in log
    assert trained_steps(out_dir / "checkpoints" / "000004" / "pretrained_model") == 4
    assert ema_updates(out_dir / "checkpoints" / "000004" / "pretrained_model") == 4


def ema_updates(pretrained) -> int:
    """Optimizer steps averaged into the checkpoint's EMA of the weights."""
    from safetensors.torch import load_file

    return int(load_file(pretrained / "model.safetensors")["model.ema.updates"])
