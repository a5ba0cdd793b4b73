"""On-policy distillation data: a policy's closed-loop bypass episodes added to the demos, as one LeRobotDataset.

A flow-map student distilled from a frozen flow teacher learns from observations and the teacher's targets, so
it can learn on the states it visits itself, where the expert never went (DAgger's idea, with the teacher as
the labeller): at ``shortcut_map_nfe=1`` and ``shortcut_map_fraction=1`` the training never reads an action
(its one step starts from noise at t = 1); at NFE 2 the second step's start ``x_1/2 = (eps + a) / 2`` reads the
recorded action, which for a rollout frame is the action the policy executed there.

The union is written with LeRobot's own API (``LeRobotDataset.create`` for the episodes, ``merge_datasets`` to
join them to the demos) and carries the **demos'** normalisation statistics (``meta/stats.json`` copied over
the merged one): the teacher was trained with them and checks that the student's batch is normalised the same
way, so the student keeps the teacher's normalisation rather than one shifted by its own failures.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_policy_cfvla.bypass import TASK
from lerobot_policy_cfvla.data.bypass_demos import ENV_STATE, create_dataset, observation_frame

from ..sim.dataset import REPO_ID

STATS = Path("meta") / "stats.json"


def split_episodes(data: dict[str, Any], episodes: int) -> list[dict[str, np.ndarray]]:
    """The first ``episodes`` episodes of ``eval_policy``'s episode data, each as the demos record one:
    ``{"pixels": (T, H, W, 3) uint8, "state", "action"}`` (and ``"environment_state"`` when the env has one, the
    gates' flags), the observation and the action the env executed from it.

    - Its images are the env's pixels scaled to [0, 1] channel-first (``preprocess_observation``); they go back to
      the env's uint8 pixels exactly (each is k / 255 in float32).
    - Its actions are the policy's; the env clips them to [-1, 1] (``BypassEnv.step``), so they are clipped here.
    - Each of its episodes ends with the observation after the last step, its action a copy of the one before
      (``_compile_episode_data``); no action was taken there, so that frame is dropped.
    - It holds whole batches of envs, so it may hold more episodes than were asked for; those are dropped.
    """
    index = data["episode_index"].numpy()
    images = data["observation.image"]
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected channel-first images (N, 3, H, W), got {tuple(images.shape)}")
    ids = np.unique(index)
    if len(ids) < episodes:
        raise ValueError(f"the episode data holds {len(ids)} episodes, fewer than the {episodes} asked for")
    pixels = torch.round(images.permute(0, 2, 3, 1) * 255).clamp(0, 255).to(torch.uint8).numpy()
    states, actions = data["observation.state"].numpy(), np.clip(data["action"].numpy(), -1.0, 1.0)
    env_states = data[ENV_STATE].numpy() if ENV_STATE in data else None
    out = []
    for i in ids[:episodes]:
        taken = np.flatnonzero(index == i)[:-1]  # every frame but the final observation
        out.append({"pixels": pixels[taken], "state": states[taken], "action": actions[taken]})
        if env_states is not None:
            out[-1]["environment_state"] = env_states[taken]
    return out


def write_rollouts(
    episodes: list[dict[str, np.ndarray]],
    root: Path,
    image_size: int,
    task: str = TASK,
    env_state_names: list[str] | tuple[str, ...] = (),
) -> None:
    """The episodes as a new LeRobotDataset at ``root``, in the demos' features (``env_state_names``: their
    ``observation.environment_state`` entries, if any), frame rate and ``task``."""
    if not episodes:
        raise ValueError("no episodes to write")
    if bool(env_state_names) != ("environment_state" in episodes[0]):
        raise ValueError(
            f"the demos record {ENV_STATE} {list(env_state_names)} but the episodes do not, or the reverse: "
            "roll out in the env the demos were recorded in"
        )
    dataset = create_dataset(root, image_size, REPO_ID, env_state_names)
    for episode in episodes:
        for i, action in enumerate(episode["action"]):
            observation = {
                "pixels": episode["pixels"][i],
                "agent_pos": episode["state"][i].astype(np.float32),
            }
            if env_state_names:
                observation["environment_state"] = episode["environment_state"][i].astype(np.float32)
            dataset.add_frame(observation_frame(observation, action.astype(np.float32), task))
        dataset.save_episode()
    dataset.finalize()


def write_union(
    demos_root: Path, episodes: list[dict[str, np.ndarray]], root: Path, image_size: int
) -> dict[str, int]:
    """Demos plus ``episodes`` as one new dataset at ``root`` with the demos' statistics; return its counts."""
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists: write the union into a new folder")
    parts = root.with_name(root.name + ".rollouts")
    shutil.rmtree(parts, ignore_errors=True)
    demos = LeRobotDataset(REPO_ID, root=demos_root)
    tasks = list(demos.meta.tasks.index)
    if len(tasks) != 1:
        raise ValueError(
            f"the demos at {demos_root} hold {len(tasks)} tasks {tasks}; a route task's demos hold one"
        )
    task = tasks[0]  # the env's one task string
    write_rollouts(
        episodes, parts, image_size, task, demos.meta.features.get(ENV_STATE, {}).get("names") or ()
    )
    merged = merge_datasets(
        [demos, LeRobotDataset(REPO_ID, root=parts)], output_repo_id=REPO_ID, output_dir=root
    )
    shutil.copyfile(Path(demos_root) / STATS, root / STATS)
    shutil.rmtree(parts)
    counts = {
        "episodes": merged.meta.total_episodes,
        "frames": merged.meta.total_frames,
        "demo_episodes": demos.meta.total_episodes,
        "demo_frames": demos.meta.total_frames,
    }
    if counts["frames"] != counts["demo_frames"] + sum(len(e["state"]) for e in episodes):
        raise RuntimeError(f"the merged dataset at {root} lost frames: {counts}")
    return counts


def read_stats(root: Path) -> dict[str, Any]:
    """A dataset's ``meta/stats.json``."""
    return json.loads((Path(root) / STATS).read_text())
