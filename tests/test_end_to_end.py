"""lerobot-train / lerobot-eval as real subprocesses on a LeRobotDataset written here and LeRobot's PushT env."""

from __future__ import annotations

import json
import re

import pytest
import torch
from helpers import (
    BIN,
    TASK,
    eval_pusht_episode,
    resume_training,
    run_cli,
    train_args,
    trained_steps,
    write_tiny_dataset,
)

pytestmark = pytest.mark.slow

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


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e")
    write_tiny_dataset(work / "dataset", episodes=3, frames=24)
    out_dir = work / "train"
    train = [str(BIN / "lerobot-train"), *TINY, *train_args(work / "dataset", out_dir, 2, 2, batch_size=4)]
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
            *[arg.replace("phase1_steps=3", "phase1_steps=2") for arg in TINY],
            *train_args(tmp_path / "dataset", out_dir, 4, 4, batch_size=2, seed=None),
        ],
        tmp_path,
    )
    assert "loss_proxy" in log and "loss_fine" in log
    assert trained_steps(out_dir / "checkpoints" / "000004" / "pretrained_model") == 4


def test_flow_checkpoint_fine_tuned_into_a_shortcut_policy_trains_and_evaluates(tmp_path):
    """Turn a flow policy into a two-step one: lerobot-train --policy.path=<flow ckpt> --policy.method=shortcut."""
    write_tiny_dataset(tmp_path / "dataset", episodes=2, frames=16)
    flow_args = [*TINY, "--policy.method=flow"]
    run_cli(
        [
            str(BIN / "lerobot-train"),
            *flow_args,
            *train_args(tmp_path / "dataset", tmp_path / "flow", 2, 2, 4),
        ],
        tmp_path,
    )
    flow = tmp_path / "flow" / "checkpoints" / "000002" / "pretrained_model"
    log = run_cli(
        [
            str(BIN / "lerobot-train"),
            f"--policy.path={flow}",
            "--policy.method=shortcut",
            "--policy.num_inference_steps=2",
            f"--policy.shortcut_teacher_path={flow}",
            "--policy.shortcut_map_fraction=0.5",
            *train_args(tmp_path / "dataset", tmp_path / "shortcut", 2, 2, 4),
        ],
        tmp_path,
    )
    assert "initialised from the method=flow checkpoint" in log and "step_mlp.2.weight (zeros)" in log
    assert "distilled from the frozen flow teacher" in log and "loss_map" in log
    pretrained = tmp_path / "shortcut" / "checkpoints" / "000002" / "pretrained_model"
    saved = json.loads((pretrained / "config.json").read_text())
    assert saved["method"] == "shortcut" and saved["num_inference_steps"] == 2
    assert trained_steps(pretrained) == 2  # counted from the start of the fine-tuning run
    overall = eval_pusht_episode(pretrained, tmp_path / "eval", tmp_path)
    assert overall["avg_max_reward"] > 0.0


def test_lerobot_eval_runs_the_bypass_env_type(tmp_path):
    """`lerobot-eval --env.type=cfvla_bypass` on a lite checkpoint trained on the recorded bypass demos."""
    from lerobot_policy_cfvla.data.bypass_demos import record_bypass_demos

    record_bypass_demos(tmp_path / "dataset", episodes=4, image_size=16, repo_id="local/cfvla_tiny")
    args = [a for a in TINY if "task_when_missing" not in a and "image_size" not in a]
    run_cli(
        [
            str(BIN / "lerobot-train"),
            *args,
            "--policy.method=shortcut",
            "--policy.lite_image_size=16",
            *train_args(tmp_path / "dataset", tmp_path / "train", 2, 2, 4),
        ],
        tmp_path,
    )
    pretrained = tmp_path / "train" / "checkpoints" / "000002" / "pretrained_model"
    run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={pretrained}",
            "--policy.device=cpu",
            "--env.type=cfvla_bypass",
            "--env.image_size=16",
            "--env.max_episode_steps=20",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=true",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and [t["task_group"] for t in info["per_task"]] == ["bypass"]
