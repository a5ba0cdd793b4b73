"""The tier's demonstrations: MetaWorld scripted experts recorded once per profile with the plugin's recorder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from lerobot_policy_cfvla.data.metaworld_demos import record_metaworld_demos
from lerobot_policy_cfvla.envs import PIXELS_OBS

from ..common.locks import exclusive
from ..common.results import config_key
from .profile import SimProfile

REPO_ID = "local/cfvla_bench_metaworld"
MARKER = "cfvla_bench_dataset.json"


def dataset_settings(profile: SimProfile) -> dict:
    """The settings a recording depends on (its cache identity; ``obs_type`` only when not the image)."""
    return {
        "tasks": list(profile.tasks),
        "demos_per_task": profile.demos_per_task,
        "demo_seed": profile.demo_seed,
        "demo_noise_std": profile.demo_noise_std,
        "render": profile.render.as_dict(),
    } | ({"obs_type": profile.obs_type} if profile.obs_type != PIXELS_OBS else {})


def ensure_dataset(profile: SimProfile, work_dir: Path, progress: bool = True) -> tuple[Path, dict]:
    """Record the profile's demos under ``work_dir`` unless a finished recording with its settings is there.

    Returns the dataset root and the recording summary (episodes, frames, expert success per task). A
    recording interrupted before its marker file was written is removed and redone. The check and the recording
    hold a file lock, so a run started beside another on the same cache waits for its recording.
    """
    settings = dataset_settings(profile)
    root = Path(work_dir) / "datasets" / config_key(settings)
    with exclusive(root, on_wait=print if progress else None):
        return record_once(profile, root, settings, progress)


def record_once(profile: SimProfile, root: Path, settings: dict, progress: bool) -> tuple[Path, dict]:
    """``ensure_dataset``'s work, with its lock held: the finished recording at ``root``, or a new one."""
    marker = root / MARKER
    if marker.is_file():
        return root, json.loads(marker.read_text())["summary"]
    if root.exists():
        shutil.rmtree(root)
    dataset = record_metaworld_demos(
        tasks=list(profile.tasks),
        episodes_per_task=profile.demos_per_task,
        root=root,
        repo_id=REPO_ID,
        seed=profile.demo_seed,
        action_noise_std=profile.demo_noise_std,
        progress=progress,
        render=profile.render,
        obs_type=profile.obs_type,
    )
    summary = {
        "episodes": dataset.meta.total_episodes,
        "frames": dataset.meta.total_frames,
        "repo_id": REPO_ID,
    }
    marker.write_text(json.dumps({"settings": settings, "summary": summary}, indent=1))
    return root, summary
