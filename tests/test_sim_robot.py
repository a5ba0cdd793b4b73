"""lerobot-rollout on the plugin's simulated robot: a cfvla checkpoint drives it through its saved processors.

The dataset is recorded from the robot itself (its own feature names, as lerobot-record would store them), a lite
checkpoint is trained on it with lerobot-train, and lerobot-rollout runs it; the robot logs every command, which
must equal what the checkpoint's select_action gives through its saved processors on the same observations.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import BIN, run_cli, train_args

from lerobot_policy_cfvla.bypass import TASK, expert_action
from lerobot_policy_cfvla.sim_robot import ROBOT_TYPE, CFVLABypassRobot, CFVLABypassRobotConfig

REPO_ID = "local/cfvla_sim_robot"


def record_from_robot(root, episodes: int = 4, frames: int = 24) -> None:
    """Drive the robot with the bypass expert (alternating sides) and store what it observes and is sent."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    robot = CFVLABypassRobot(CFVLABypassRobotConfig(image_size=32))
    features = hw_to_dataset_features(robot.observation_features, "observation", use_video=False)
    features |= hw_to_dataset_features(robot.action_features, "action")
    dataset = LeRobotDataset.create(
        REPO_ID, fps=10, root=root, robot_type=robot.name, features=features, use_videos=False
    )
    for episode in range(episodes):
        robot.config.seed = episode
        robot.connect()
        for _ in range(frames):
            observation = robot.get_observation()
            velocity = expert_action(
                np.array([observation["x.pos"], observation["y.pos"]]), 1 - 2 * (episode % 2)
            )
            action = {"x.vel": float(velocity[0]), "y.vel": float(velocity[1])}
            frame = build_dataset_frame(features, observation, "observation")
            frame |= build_dataset_frame(features, action, "action")
            dataset.add_frame({**frame, "task": TASK})
            robot.send_action(action)
        dataset.save_episode()
        robot.disconnect()
    dataset.finalize()


def test_the_robot_steps_by_velocity_and_towards_positions_and_refuses_other_commands():
    robot = CFVLABypassRobot(CFVLABypassRobotConfig(image_size=16))
    with pytest.raises(ConnectionError, match="connect"):
        robot.get_observation()
    robot.connect()
    start = robot.get_observation()
    assert start["top"].shape == (16, 16, 3) and start["top"].dtype == np.uint8
    robot.send_action({"x.vel": 0.0, "y.vel": 1.0})
    moved = robot.get_observation()
    assert moved["y.pos"] > start["y.pos"] and moved["x.pos"] == pytest.approx(start["x.pos"])
    robot.send_action({"x.pos": start["x.pos"], "y.pos": start["y.pos"]})  # lerobot-rollout's return to start
    back = robot.get_observation()
    assert (back["x.pos"], back["y.pos"]) == pytest.approx((start["x.pos"], start["y.pos"]))
    with pytest.raises(ValueError, match=r"x\.vel and y\.vel"):
        robot.send_action({"gripper.pos": 1.0})
    with pytest.raises(ValueError, match="image_size"):
        CFVLABypassRobotConfig(image_size=4)


@pytest.mark.slow
def test_lerobot_rollout_drives_the_simulated_robot_with_the_checkpoints_select_action(tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference

    record_from_robot(tmp_path / "dataset")
    # MIP samples without noise, so the rollout's actions can be reproduced exactly here
    run_cli(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=cfvla",
            "--policy.backbone=lite",
            "--policy.method=mip",
            "--policy.lite_image_size=32",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=4",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            *train_args(tmp_path / "dataset", tmp_path / "train", 2, 2, batch_size=4),
        ],
        tmp_path,
    )
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    log = tmp_path / "commands.jsonl"
    output = run_cli(
        [
            str(BIN / "lerobot-rollout"),
            "--strategy.type=base",
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            f"--robot.type={ROBOT_TYPE}",
            f"--robot.log_path={log}",
            f"--task={TASK}",
            "--fps=20",
            "--duration=3",  # >= 8 policy steps even on a loaded machine (7 in 1.5 s under two trainings)
            "--play_sounds=false",
        ],
        tmp_path,
    )
    assert "Rollout finished" in output
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    policy_steps = [line for line in lines if "x.vel" in line["command"]]
    assert len(policy_steps) >= 8  # two chunks of n_action_steps at least
    assert any(
        "x.pos" in line["command"] for line in lines[len(policy_steps) :]
    )  # the return to the start pose

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.pretrained_path = checkpoint
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata(REPO_ID, root=tmp_path / "dataset"))
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    policy.reset()
    robot = CFVLABypassRobot(CFVLABypassRobotConfig(image_size=32))
    for line in policy_steps:
        robot.connect()
        robot._env.pos = np.array(line["position"])  # the observation the rollout saw before this command
        raw = robot.get_observation()
        frame = {
            "observation.state": np.array([raw["x.pos"], raw["y.pos"]], dtype=np.float32),
            "observation.images.top": raw["top"],
        }
        with torch.inference_mode():
            batch = pre(prepare_observation_for_inference(frame, torch.device("cpu"), TASK, ROBOT_TYPE))
            action = post(policy.select_action(batch)).squeeze(0)
        sent = torch.tensor([line["command"]["x.vel"], line["command"]["y.vel"]])
        torch.testing.assert_close(action.float(), sent, atol=1e-5, rtol=1e-5)
