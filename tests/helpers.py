"""Test helpers: tiny configs, oracle experts, and real LeRobotDatasets written locally."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import CFVLAConfig
from lerobot_policy_cfvla.methods import Prediction

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(2)

STATE_DIM = 2
ACTION_DIM = 2
CHUNK = 8
TASK = "Push the T-shaped block onto the T-shaped target."


def tiny_features(image_size: int = 32) -> tuple[dict, dict]:
    inputs = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return inputs, outputs


def tiny_config(**overrides) -> CFVLAConfig:
    inputs, outputs = tiny_features()
    fields = {
        "input_features": inputs,
        "output_features": outputs,
        "device": "cpu",
        "chunk_size": CHUNK,
        "n_action_steps": CHUNK,
        "lite_dim": 32,
        "lite_heads": 2,
        "lite_encoder_layers": 1,
        "lite_expert_layers": 1,
        "lite_image_size": 32,
        "lite_max_task_tokens": 16,
        "phase1_steps": 2,
        "push_to_hub": False,
    }
    fields.update(overrides)
    return CFVLAConfig(**fields)


def tiny_stats() -> dict:
    ones = np.ones(STATE_DIM, dtype=np.float32)
    return {
        "observation.state": {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones},
        "action": {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones},
    }


def raw_batch(batch_size: int = 4, with_actions: bool = True, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.image": torch.rand(batch_size, 3, 32, 32, generator=g),
        "observation.state": torch.randn(batch_size, STATE_DIM, generator=g),
        "task": [TASK] * batch_size,
    }
    if with_actions:
        batch["action"] = torch.randn(batch_size, CHUNK, ACTION_DIM, generator=g)
        batch["action_is_pad"] = torch.zeros(batch_size, CHUNK, dtype=torch.bool)
    return batch


class OracleExpert:
    """A perfect expert for a known target ``a``: velocity ``(x - a) / step(t)``, fixed log-variance.

    ``(x - a) / t`` is the flow-matching velocity of the straight path that ends at ``a``; CF's fine pass
    predicts the residual ``x - a`` scaled by the inverse of its update step.
    """

    def __init__(
        self,
        target: torch.Tensor,
        log_var: float = -4.0,
        fine_time: float | None = None,
        fine_step: float = 1.0,
    ):
        self.target = target
        self.log_var = log_var
        self.fine_time = fine_time
        self.fine_step = fine_step
        self.calls: list[float] = []

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> Prediction:
        time = float(t[0])
        self.calls.append(round(time, 6))
        scale = t.to(x.dtype)[:, None, None]
        if self.fine_time is not None:
            is_fine = (scale - self.fine_time).abs() < 1e-6
            scale = torch.where(is_fine, torch.full_like(scale, self.fine_step), scale)
        return Prediction(velocity=(x - self.target) / scale, log_var=torch.full_like(x, self.log_var))


def write_tiny_dataset(root: Path, episodes: int = 3, frames: int = 24, image_size: int = 384, seed: int = 0):
    """A PushT-shaped LeRobotDataset (image HxW = PushT env's, 2-d state and action) written with LeRobot's API."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["x", "y"]},
    }
    dataset = LeRobotDataset.create(
        repo_id="local/cfvla_tiny", fps=10, root=root, features=features, use_videos=False
    )
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        start = rng.uniform(100, 400, size=2)
        goal = rng.uniform(100, 400, size=2)
        for i in range(frames):
            pos = start + (goal - start) * i / frames
            image = np.full((image_size, image_size, 3), 255, dtype=np.uint8)
            px = (pos / 512 * image_size).astype(int).clip(0, image_size - 8)
            image[px[1] : px[1] + 8, px[0] : px[0] + 8] = (0, 0, 255)
            dataset.add_frame(
                {
                    "observation.image": image,
                    "observation.state": pos.astype(np.float32),
                    "action": (start + (goal - start) * (i + 1) / frames).astype(np.float32),
                    "task": TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return dataset
