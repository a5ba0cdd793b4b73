"""LeRobot's LIBERO offline: a lite checkpoint trained on a LIBERO-shaped dataset runs in lerobot-eval.

Runs in the environment of ``pip install -e ".[libero]"`` (``scripts/test.sh`` builds it as ``.venv-libero``, since
hf-libero pins another MuJoCo than the MetaWorld benchmarks use); skipped in any environment without hf-libero.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import BIN, run_cli, train_args

pytest.importorskip(
    "libero", reason='LIBERO tests run in the ".[libero]" environment (scripts/test.sh: .venv-libero)'
)

pytestmark = pytest.mark.slow
TASK = "pick up the alphabet soup and place it in the basket"


def write_libero_shaped_dataset(root: Path, image_size: int, episodes: int = 2, frames: int = 16) -> None:
    """Two cameras ``image`` / ``image2``, 8-dim state, 7-dim action: the features of LeRobot's LIBERO datasets."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    camera = {
        "dtype": "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channels"],
    }
    features = {
        "observation.images.image": camera,
        "observation.images.image2": camera,
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    dataset = LeRobotDataset.create(
        "local/cfvla_tiny", fps=20, root=root, features=features, use_videos=False
    )
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for _ in range(frames):
            image = rng.integers(0, 255, (image_size, image_size, 3), dtype=np.uint8)
            dataset.add_frame(
                {
                    "observation.images.image": image,
                    "observation.images.image2": image[::-1].copy(),
                    "observation.state": rng.normal(size=8).astype(np.float32),
                    "action": rng.uniform(-0.5, 0.5, size=7).astype(np.float32),
                    "task": TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()


def test_the_plugin_points_hf_libero_at_the_pypi_assets():
    import libero.libero

    assets = Path(libero.libero.get_assets_path())
    assert (
        assets / "scenes" / "libero_floor_base_style.xml"
    ).is_file()  # what hf-libero fails on without them
    assert Path(os.path.dirname(libero.libero.__file__), "assets").resolve() == assets.resolve()


def test_a_lite_checkpoint_runs_in_lerobot_eval_on_libero_offline_and_other_frame_sizes_are_warned(
    tmp_path, monkeypatch
):
    monkeypatch.setenv(
        "LIBERO_CONFIG_PATH", str(tmp_path / "libero_config")
    )  # written by the plugin, no prompt
    write_libero_shaped_dataset(tmp_path / "dataset", image_size=64)
    run_cli(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=cfvla",
            "--policy.backbone=lite",
            "--policy.lite_image_size=32",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=8",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            *train_args(tmp_path / "dataset", tmp_path / "train", 2, 2, batch_size=4),
        ],
        tmp_path,
    )
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    output = run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=libero",
            "--env.task=libero_object",
            "--env.task_ids=[0]",
            "--env.episode_length=16",
            "--env.observation_height=96",
            "--env.observation_width=96",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert [task["task_group"] for task in info["per_task"]] == ["libero_object"]
    assert "observation.images.image frames are 96x96, but this checkpoint was trained on 64x64" in output
    assert (tmp_path / "libero_config" / "config.yaml").is_file()
