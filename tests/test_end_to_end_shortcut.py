"""lerobot-train / lerobot-eval subprocesses for the shortcut method: a flow checkpoint fine-tuned into a two-step
policy, and a shortcut policy evaluated on the plugin's bypass env type."""

from __future__ import annotations

import json

import pytest
from helpers import (
    BIN,
    TINY_LITE_ARGS,
    eval_pusht_episode,
    run_cli,
    train_args,
    trained_steps,
    write_tiny_dataset,
)

pytestmark = pytest.mark.slow


def test_flow_checkpoint_fine_tuned_into_a_shortcut_policy_trains_and_evaluates(tmp_path):
    """Turn a flow policy into a two-step one: lerobot-train --policy.path=<flow ckpt> --policy.method=shortcut."""
    write_tiny_dataset(tmp_path / "dataset", episodes=2, frames=16)
    flow_args = [*TINY_LITE_ARGS, "--policy.method=flow"]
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
    args = [a for a in TINY_LITE_ARGS if "task_when_missing" not in a and "image_size" not in a]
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


def test_lerobot_eval_runs_the_gates_env_with_closed_gates_and_names_the_flag_when_it_is_missing(tmp_path):
    """A lite policy trained on closed-gates demos reads the gate flags (observation.environment_state) and
    `lerobot-eval --env.type=cfvla_gates --env.closure_prob=1` runs it; the env without closures does not give the
    flags, nor does it with hidden closures (``--env.closure_hidden=true``), and the run fails with a message that
    says which feature is missing and which option gives it."""
    import os
    import subprocess

    from lerobot_policy_cfvla.data.bypass_demos import record_bypass_demos

    record_bypass_demos(
        tmp_path / "dataset", 4, image_size=16, repo_id="local/cfvla_tiny", task="gates", closure_prob=1.0
    )
    args = [a for a in TINY_LITE_ARGS if "task_when_missing" not in a and "image_size" not in a]
    run_cli(
        [
            str(BIN / "lerobot-train"),
            *args,
            "--policy.lite_image_size=16",
            *train_args(tmp_path / "dataset", tmp_path / "train", 2, 2, 4),
        ],
        tmp_path,
    )
    pretrained = tmp_path / "train" / "checkpoints" / "000002" / "pretrained_model"
    config = json.loads((pretrained / "config.json").read_text())
    assert config["input_features"]["observation.environment_state"]["shape"] == [4]
    evaluate = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={pretrained}",
        "--policy.device=cpu",
        "--env.type=cfvla_gates",
        "--env.image_size=16",
        "--env.max_episode_steps=20",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
    ]
    run_cli([*evaluate, "--env.closure_prob=1.0", f"--output_dir={tmp_path / 'eval'}"], tmp_path)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [*evaluate, f"--output_dir={tmp_path / 'eval_open'}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0
    assert "observation.environment_state" in proc.stderr and "--env.closure_prob" in proc.stderr
    # hidden closures reach the env through the command line: the flags are gone (and a bad pair is refused)
    hidden = ["--env.closure_prob=1.0", "--env.closed_pair=inner", "--env.closure_hidden=true"]
    proc = subprocess.run(
        [*evaluate, *hidden, f"--output_dir={tmp_path / 'eval_hidden'}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0 and "observation.environment_state" in proc.stderr
    proc = subprocess.run(
        [
            *evaluate,
            "--env.closure_prob=1.0",
            "--env.closed_pair=left",
            f"--output_dir={tmp_path / 'eval_bad'}",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode != 0 and "--env.closed_pair must be one of" in proc.stderr
