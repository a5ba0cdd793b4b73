"""Record MetaWorld scripted-expert demonstrations as a LeRobotDataset.

Episodes are rolled out through LeRobot's own MetaWorld env wrapper (``lerobot.envs.metaworld.MetaworldEnv``,
built with the same keyword arguments that ``lerobot-eval --env.type=metaworld`` uses), so every recorded
frame has exactly the format a policy sees at evaluation:

- ``observation.image``: the wrapper's ``pixels`` (480x480x3 uint8, ``corner2`` camera, already flipped
  upright by the wrapper); ``preprocess_observation`` maps ``pixels`` to this key at eval.
- ``observation.state``: the wrapper's 4-dim ``agent_pos`` (hand xyz + gripper opening) as float32.
- ``action``: the executed 4-dim action (expert action, plus optional Gaussian noise, clipped to [-1, 1]).
- ``task``: the wrapper's ``task_description``, the string ``lerobot-eval`` passes via
  ``env.call("task_description")``.

With ``obs_type="environment_state_agent_pos"`` (``envs.STATE_OBS``, ``--obs-type`` on the CLI) nothing is
rendered: ``observation.image`` is replaced by ``observation.environment_state``, MetaWorld's full 39-dim
observation, exactly what ``--env.type=metaworld_fast --env.obs_type=environment_state_agent_pos`` returns.

The scripted experts (``metaworld.policies``, exposed as ``env.expert_policy``) need the raw 39-dim MetaWorld
observation, which the wrapper does not return. It is captured from the inner env's own ``reset``/``step``
output; calling ``_get_obs()`` again would overwrite MetaWorld's stored previous observation and corrupt the
next one.

Rendering needs an OpenGL backend chosen before ``mujoco`` is imported: set ``MUJOCO_GL=egl`` for headless
machines (the CLI does this by default).

Example::

    python -m lerobot_policy_cfvla.data.metaworld_demos --tasks button-press-topdown-v3,drawer-open-v3 \
        --episodes-per-task 50 --root /tmp/mw_demos
"""

import argparse
import logging
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from ..envs import (
    ENV_STATE_DIM,
    FAST_RENDER,
    PIXELS_OBS,
    STATE_OBS,
    STOCK_RENDER,
    RenderSettings,
    configured_env_class,
)
from ..images import resize_uint8_hwc

logger = logging.getLogger(__name__)

OBS_IMAGE_KEY = "observation.image"
OBS_STATE_KEY = "observation.state"
OBS_ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"
ROBOT_TYPE = "sawyer"
TASK_PREFIX = "metaworld-"
# A task whose expert fails this many attempts in a row before its first success is reported as broken.
MAX_ATTEMPTS_WITHOUT_SUCCESS = 20
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_distance"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "gripper_effort"]
_POSE = ["x", "y", "z", "qw", "qx", "qy", "qz"]
_FRAME = [*STATE_NAMES, *(f"obj1_{n}" for n in _POSE), *(f"obj2_{n}" for n in _POSE)]
ENV_STATE_NAMES = [*_FRAME, *(f"prev_{n}" for n in _FRAME), "goal_x", "goal_y", "goal_z"]
assert len(ENV_STATE_NAMES) == ENV_STATE_DIM


@dataclass
class TaskSummary:
    """Outcome of recording one task."""

    task: str
    task_description: str
    episodes: int = 0
    frames: int = 0
    attempts: int = 0
    successes: int = 0
    failures: int = 0
    seconds: float = 0.0

    @property
    def seconds_per_attempt(self) -> float:
        """Mean wall time of one rolled-out episode (recorded or discarded)."""
        return self.seconds / max(self.attempts, 1)


@dataclass
class RecordingSummary:
    """Outcome of a whole recording run, one entry per task."""

    root: Path
    repo_id: str
    tasks: list[TaskSummary] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        """Number of episodes written to the dataset."""
        return sum(t.episodes for t in self.tasks)

    @property
    def frames(self) -> int:
        """Number of frames written to the dataset."""
        return sum(t.frames for t in self.tasks)

    def format(self) -> str:
        """Return a human-readable table of the run."""
        lines = [
            f"MetaWorld demos in {self.root} (repo_id={self.repo_id}): "
            f"{self.episodes} episodes, {self.frames} frames",
            f"{'task':<32} {'episodes':>8} {'frames':>7} {'success':>11} {'s/episode':>10}  task string",
        ]
        for t in self.tasks:
            success = f"{t.successes}/{t.attempts}"
            lines.append(
                f"{t.task:<32} {t.episodes:>8} {t.frames:>7} {success:>11} {t.seconds_per_attempt:>10.2f}  "
                f"{t.task_description!r}"
            )
        return "\n".join(lines)


def _metaworld_module() -> Any:
    """Import LeRobot's MetaWorld wrapper module (imports metaworld and mujoco) with a clear error."""
    try:
        import lerobot.envs.metaworld as lerobot_metaworld
    except ImportError as err:
        raise ImportError(
            "Recording MetaWorld demos needs the MetaWorld extra: pip install 'lerobot[metaworld]'"
        ) from err
    return lerobot_metaworld


@cache
def _recording_env_class() -> type:
    """LeRobot's MetaworldEnv with ``RenderSettings`` that also keeps the raw 39-dim observation for the expert."""
    _metaworld_module()  # clear ImportError without the MetaWorld extra
    base = configured_env_class()

    class RawObsMetaworldEnv(base):
        """LeRobot's MetaworldEnv, unchanged, plus ``last_raw_obs`` (the inner env's last observation)."""

        last_raw_obs: np.ndarray | None = None

        def _format_raw_obs(self, raw_obs: np.ndarray) -> dict[str, Any]:
            # Every inner reset/step output passes through here exactly once: keep a copy, never re-query.
            self.last_raw_obs = np.array(raw_obs, dtype=np.float64, copy=True)
            return super()._format_raw_obs(raw_obs)

    return RawObsMetaworldEnv


def available_tasks() -> list[str]:
    """Return the MetaWorld task names LeRobot's wrapper knows (e.g. ``button-press-topdown-v3``)."""
    return sorted(_metaworld_module().TASK_DESCRIPTIONS)


def resolve_tasks(tasks: Sequence[str]) -> list[str]:
    """Validate task names as ``--env.task`` of ``lerobot-eval`` accepts them and return canonical names.

    Accepts plain names (``button-press-topdown-v3``), the ``metaworld-`` prefixed form, and LeRobot's
    difficulty groups (``easy``, ``medium``, ``hard``, ``very_hard``), which expand to their tasks. Duplicates
    are dropped, order is kept.
    """
    module = _metaworld_module()
    known: dict[str, str] = module.TASK_DESCRIPTIONS
    groups: dict[str, list[str]] = module.DIFFICULTY_TO_TASKS
    if isinstance(tasks, str):
        tasks = [tasks]
    resolved: list[str] = []
    unknown: list[str] = []
    for raw in tasks:
        name = raw.strip()
        if not name:
            continue
        expanded = groups.get(name, [name.removeprefix(TASK_PREFIX)])
        for task in expanded:
            if task not in known:
                unknown.append(raw)
            elif task not in resolved:
                resolved.append(task)
    if unknown:
        raise ValueError(
            f"Unknown MetaWorld task name(s): {', '.join(repr(u) for u in unknown)}. "
            f"Valid task names: {', '.join(sorted(known))}. Valid groups: {', '.join(groups)}."
        )
    if not resolved:
        raise ValueError("No MetaWorld task given: pass at least one task name.")
    return resolved


def dataset_features(
    use_videos: bool = False, image_size: int | None = None, obs_type: str = PIXELS_OBS
) -> dict[str, dict[str, Any]]:
    """Return the LeRobotDataset feature dict, derived from LeRobot's ``MetaworldEnv`` env config.

    Shapes come from ``lerobot.envs.configs.MetaworldEnv().features`` (image HxWxC, 4-dim state and action),
    keys from its ``features_map`` (the names a policy sees at eval). ``next.*`` mirror lerobot-eval's own
    recordings; policies ignore them. ``obs_type=STATE_OBS`` has ``observation.environment_state`` (39)
    instead of the image.
    """
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

    cfg = MetaworldEnvConfig()
    env_features = cfg.features
    expected_map = {"pixels/top": OBS_IMAGE_KEY, "agent_pos": OBS_STATE_KEY, "action": ACTION_KEY}
    if any(cfg.features_map.get(k) != v for k, v in expected_map.items()):
        raise RuntimeError(
            f"LeRobot's MetaworldEnv features_map {cfg.features_map} no longer maps {expected_map}: "
            "update this recorder to the installed LeRobot version."
        )
    _check_obs_type(obs_type)
    if obs_type == STATE_OBS:
        observation = {
            OBS_ENV_STATE_KEY: {"dtype": "float32", "shape": (ENV_STATE_DIM,), "names": ENV_STATE_NAMES}
        }
    else:
        pixels = env_features["pixels/top"].shape
        observation = {
            OBS_IMAGE_KEY: {
                "dtype": "video" if use_videos else "image",
                "shape": tuple(pixels) if image_size is None else (image_size, image_size, pixels[-1]),
                "names": ["height", "width", "channels"],
            }
        }
    return {
        **observation,
        OBS_STATE_KEY: {
            "dtype": "float32",
            "shape": tuple(env_features["agent_pos"].shape),
            "names": STATE_NAMES,
        },
        ACTION_KEY: {"dtype": "float32", "shape": tuple(env_features["action"].shape), "names": ACTION_NAMES},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


def _check_obs_type(obs_type: str) -> None:
    if obs_type not in (PIXELS_OBS, STATE_OBS):
        raise ValueError(
            f"obs_type must be {PIXELS_OBS!r} (image + agent_pos) or {STATE_OBS!r} (MetaWorld's full "
            f"observation + agent_pos, no image), got {obs_type!r}"
        )


def make_recording_env(task: str, render: RenderSettings = STOCK_RENDER, obs_type: str = PIXELS_OBS) -> Any:
    """Build LeRobot's MetaWorld env for ``task`` as lerobot-eval does, exposing ``last_raw_obs``.

    ``render`` = ``STOCK_RENDER`` is ``--env.type=metaworld``'s env; other settings are the env that
    ``--env.type=metaworld_fast`` with the same fields (and ``obs_type``) builds.
    """
    _check_obs_type(obs_type)
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

    resolved = resolve_tasks([task])
    if len(resolved) != 1:
        raise ValueError(f"make_recording_env takes one task, {task!r} names {len(resolved)}")
    cfg = MetaworldEnvConfig(task=resolved[0])
    kwargs = cfg.gym_kwargs | {"obs_type": obs_type}
    return _recording_env_class()(task=resolved[0], render_settings=render, **kwargs)


def _reset(env: Any, seed: int) -> dict[str, Any]:
    """Reset ``env`` with ``seed``, turning MetaWorld/MuJoCo version clashes into an actionable error."""
    try:
        obs, _ = env.reset(seed=seed)
    except ValueError as err:
        if "broadcast" not in str(err):
            raise
        import mujoco

        raise RuntimeError(
            f"MetaWorld could not build its env with mujoco {mujoco.__version__}: {err}. MetaWorld 3.0.0 "
            "writes 11-entry weld eq_data, which mujoco >= 3.17 stores with 12 entries: "
            "install 'mujoco<3.17'."
        ) from err
    return obs


def _rollout_into_buffer(
    env: Any,
    dataset: Any,
    seed: int,
    action_noise_std: float,
    max_steps: int,
    image_size: int | None = None,
) -> tuple[bool, int]:
    """Roll out the expert for one episode, adding each frame to ``dataset``'s episode buffer.

    Returns ``(success, num_frames)``. Each frame holds the observation *before* its action, like
    lerobot-eval's recordings; the episode ends at success (the wrapper terminates), MetaWorld's
    500-step truncation, or ``max_steps``.
    """
    rng = np.random.default_rng(seed)
    obs = _reset(env, seed)
    raw_obs = env.last_raw_obs
    task_string = env.task_description
    success = False
    for step in range(max_steps):
        action = np.asarray(env.expert_policy.get_action(raw_obs), dtype=np.float64)
        if action_noise_std > 0:
            action = action + rng.normal(0.0, action_noise_std, size=action.shape)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        success = bool(info.get("is_success", False))
        done = bool(terminated or truncated or step + 1 >= max_steps)
        if "pixels" in obs:
            pixels = obs["pixels"]
            if image_size is not None and pixels.shape[:2] != (image_size, image_size):
                pixels = resize_uint8_hwc(pixels, image_size)
            observation = {OBS_IMAGE_KEY: pixels}
        else:
            observation = {OBS_ENV_STATE_KEY: np.asarray(obs["environment_state"], dtype=np.float32)}
        dataset.add_frame(
            {
                **observation,
                OBS_STATE_KEY: np.asarray(obs["agent_pos"], dtype=np.float32),
                ACTION_KEY: action,
                "next.reward": np.array([reward], dtype=np.float32),
                "next.success": np.array([success], dtype=bool),
                "next.done": np.array([done], dtype=bool),
                "task": task_string,
            }
        )
        if done:
            # On termination the wrapper has already reset itself; last_raw_obs is stale from here on.
            return success, step + 1
        obs, raw_obs = next_obs, env.last_raw_obs
    return success, max_steps


def _validate_args(
    episodes_per_task: int,
    root: Path,
    repo_id: str,
    action_noise_std: float,
    max_steps: int | None,
    image_size: int | None = None,
) -> None:
    """Raise ``ValueError`` on arguments that cannot give a valid dataset."""
    if isinstance(episodes_per_task, bool) or not isinstance(episodes_per_task, int) or episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be an int >= 1, got {episodes_per_task!r}")
    if not repo_id or not isinstance(repo_id, str):
        raise ValueError(f"repo_id must be a non-empty string, got {repo_id!r}")
    if not np.isfinite(action_noise_std) or action_noise_std < 0:
        raise ValueError(f"action_noise_std must be a finite float >= 0, got {action_noise_std!r}")
    if image_size is not None and image_size < 8:
        raise ValueError(f"image_size must be >= 8 pixels or None, got {image_size!r}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps!r}")
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(f"Dataset root {root} already exists and is not an empty directory")


def _record(
    tasks: list[str],
    episodes_per_task: int,
    root: Path,
    repo_id: str,
    seed: int,
    action_noise_std: float,
    max_steps: int | None,
    only_successful: bool,
    use_videos: bool,
    progress: bool,
    image_size: int | None = None,
    render: RenderSettings = STOCK_RENDER,
    obs_type: str = PIXELS_OBS,
) -> RecordingSummary:
    """Record the demos (see ``record_metaworld_demos``) and return what was recorded."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
    from tqdm.auto import tqdm

    root = Path(root).expanduser().resolve()
    _validate_args(episodes_per_task, root, repo_id, action_noise_std, max_steps, image_size)
    _check_obs_type(obs_type)
    task_names = resolve_tasks(tasks)
    if image_size is None:
        image_size = render.image_size
    max_attempts = 10 * episodes_per_task + MAX_ATTEMPTS_WITHOUT_SUCCESS

    if root.exists():  # empty directory: LeRobotDataset.create insists on creating it itself
        root.rmdir()
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=MetaworldEnvConfig().fps,
        features=dataset_features(use_videos, image_size, obs_type),
        root=root,
        robot_type=ROBOT_TYPE,
        use_videos=use_videos and obs_type != STATE_OBS,
        image_writer_threads=0 if use_videos or obs_type == STATE_OBS else 4,
    )
    summary = RecordingSummary(root=root, repo_id=repo_id)
    bar = tqdm(total=len(task_names) * episodes_per_task, unit="ep", disable=not progress, desc="demos")
    try:
        for task in task_names:
            env = make_recording_env(task, render, obs_type)
            stats = TaskSummary(task=task, task_description=env.task_description)
            summary.tasks.append(stats)
            limit = min(max_steps or env._max_episode_steps, env._max_episode_steps)
            try:
                while stats.episodes < episodes_per_task:
                    if stats.attempts >= max_attempts or (
                        stats.successes == 0 and stats.attempts >= MAX_ATTEMPTS_WITHOUT_SUCCESS
                    ):
                        raise RuntimeError(
                            f"The MetaWorld expert succeeded {stats.successes}/{stats.attempts} times on "
                            f"task {task!r} (seeds {seed}..{seed + stats.attempts - 1}, action_noise_std="
                            f"{action_noise_std}, max_steps={limit}); needed {episodes_per_task} successful "
                            "episodes. Lower action_noise_std, raise max_steps, or pass "
                            f"only_successful=False. The partial dataset in {root} must be removed before "
                            "recording again."
                        )
                    episode_seed = seed + stats.attempts
                    start = time.perf_counter()
                    with warnings.catch_warnings():
                        # metaworld.policies warns whenever its P-controller output exceeds [-1, 1].
                        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
                        success, num_frames = _rollout_into_buffer(
                            env, dataset, episode_seed, action_noise_std, limit, image_size
                        )
                    stats.attempts += 1
                    stats.successes += int(success)
                    if success or not only_successful:
                        dataset.save_episode()
                        stats.episodes += 1
                        stats.frames += num_frames
                        bar.update(1)
                    else:
                        dataset.clear_episode_buffer()
                        stats.failures += 1
                        logger.info("Discarded failed expert episode (task=%s, seed=%d)", task, episode_seed)
                    stats.seconds += time.perf_counter() - start
                    bar.set_postfix(task=task, success=f"{stats.successes}/{stats.attempts}")
            finally:
                env.close()
    finally:
        bar.close()
        dataset.finalize()
    for stats in summary.tasks:
        if stats.failures:
            logger.warning(
                "Task %s: skipped %d failed expert episode(s) out of %d",
                stats.task,
                stats.failures,
                stats.attempts,
            )
    return summary


def record_metaworld_demos(
    tasks: list[str],
    episodes_per_task: int,
    root: Path,
    repo_id: str = "local/metaworld_demos",
    seed: int = 0,
    action_noise_std: float = 0.0,
    max_steps: int | None = None,
    only_successful: bool = True,
    use_videos: bool = False,
    progress: bool = True,
    image_size: int | None = None,
    render: RenderSettings = STOCK_RENDER,
    obs_type: str = PIXELS_OBS,
) -> Any:
    """Record scripted-expert MetaWorld demos through LeRobot's MetaWorld env into a new LeRobotDataset.

    Args:
        tasks: LeRobot MetaWorld task names as ``--env.task`` takes them (``button-press-topdown-v3``;
            ``metaworld-`` prefixes and difficulty groups such as ``easy`` are accepted).
        episodes_per_task: Episodes to write per task (>= 1).
        root: New dataset directory; must not exist or be empty.
        repo_id: Dataset repo id stored in the metadata (nothing is pushed).
        seed: Attempt ``k`` of every task resets the env with seed ``seed + k`` (also seeding its action
            noise), so a run is reproducible and a task's episodes do not depend on the other tasks.
            lerobot-eval seeds its episodes from 1000 upwards by default: keep demo seeds below that range.
        action_noise_std: Std of Gaussian noise added to every expert action dim before clipping to [-1, 1];
            the noisy (executed) action is recorded.
        max_steps: Per-episode step cap; ``None`` uses the wrapper's 500-step limit (larger values are
            capped to it).
        only_successful: Discard failed expert episodes (counted and logged). A task whose expert never
            succeeds in its first 20 attempts, or gets too few successes in ``10 * episodes_per_task + 20``
            attempts, raises ``RuntimeError``.
        use_videos: Store images as MP4 video (needs a working video encoder/decoder) instead of PNG frames.
        progress: Show a tqdm progress bar.
        image_size: Store frames resized to image_size x image_size with ``images.resize_square`` (the lite
            backbone's own resize, so full-size eval frames are resized identically). ``None`` keeps the env's
            480x480. LeRobot 0.6.1 decodes every frame of an action chunk's rows when reading image datasets,
            so smaller stored frames make training several times faster. ``None`` with ``render.image_size``
            set stores the rendered size.
        render: How the env renders (``envs.RenderSettings``). ``STOCK_RENDER`` is ``--env.type=metaworld``;
            ``envs.FAST_RENDER`` (or any other settings) is ``--env.type=metaworld_fast`` with the same fields:
            evaluate with exactly those settings so training and evaluation frames match.
        obs_type: ``envs.PIXELS_OBS`` (default, the image) or ``envs.STATE_OBS`` (no image:
            ``observation.environment_state``, MetaWorld's 39-dim observation; evaluate with
            ``--env.type=metaworld_fast --env.obs_type=environment_state_agent_pos``).

    Returns:
        The finalized dataset, reloaded read-only from ``root`` as ``LeRobotDataset(repo_id, root=root)``.

    Raises:
        ValueError: Unknown task name (the message lists valid ones) or invalid arguments.
        FileExistsError: ``root`` exists and is not an empty directory.
        RuntimeError: A task's expert does not reach enough successes, or MuJoCo is incompatible.

    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    summary = _record(
        tasks,
        episodes_per_task,
        Path(root),
        repo_id,
        seed,
        action_noise_std,
        max_steps,
        only_successful,
        use_videos,
        progress,
        image_size,
        render,
        obs_type,
    )
    logger.info("%s", summary.format())
    return LeRobotDataset(repo_id, root=summary.root)


def build_parser() -> argparse.ArgumentParser:
    """Return the CLI argument parser."""
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_policy_cfvla.data.metaworld_demos",
        description=(
            "Record MetaWorld scripted-expert demonstrations through LeRobot's MetaWorld env wrapper (the "
            "env lerobot-eval --env.type=metaworld builds) into a new local LeRobotDataset with features "
            "observation.image, observation.state, action and the eval task string. Sets MUJOCO_GL=egl "
            "unless MUJOCO_GL is already set."
        ),
    )
    parser.add_argument(
        "--tasks",
        required=True,
        help="Comma-separated LeRobot MetaWorld task names as --env.task takes them, e.g. "
        "button-press-topdown-v3,drawer-open-v3 (difficulty groups easy/medium/hard/very_hard expand).",
    )
    parser.add_argument(
        "--episodes-per-task", type=int, required=True, help="Episodes to write per task (>= 1)."
    )
    parser.add_argument(
        "--root", type=Path, required=True, help="New dataset directory (must not exist or be empty)."
    )
    parser.add_argument(
        "--repo-id",
        default="local/metaworld_demos",
        help="Dataset repo id stored in the metadata (default: %(default)s).",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="Base seed (default: %(default)s): attempt k of each task resets the env with seed SEED+k; "
        "lerobot-eval seeds its episodes from 1000 upwards by default.",
    )
    parser.add_argument(
        "--action-noise-std",
        type=float,
        default=0.0,
        help="Std of Gaussian noise added to each expert action dim (then clipped to [-1, 1]; the executed "
        "action is recorded; default: %(default)s).",
    )
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="Per-episode step cap (default: the wrapper's 500-step limit).",
    )
    parser.add_argument(
        "--keep-failed",
        action="store_true",
        help="Also write episodes where the expert failed (by default they are discarded and counted).",
    )
    parser.add_argument(
        "--use-videos",
        action="store_true",
        help="Store images as MP4 videos instead of PNG frames (needs a working video encoder and decoder).",
    )
    parser.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="Store frames resized to SIZE x SIZE with the lite backbone's resize (default: the env's 480x480). "
        "Use the policy's --policy.lite_image_size for the fastest training.",
    )
    parser.add_argument(
        "--fast-render",
        action="store_true",
        help="Render like --env.type=metaworld_fast with its defaults: at --image-size (default 96) directly, "
        "without shadows, multisampling or reflections (~10x faster on a CPU). Evaluate with "
        "lerobot-eval --env.type=metaworld_fast --env.image_size=<same size> so frames match.",
    )
    parser.add_argument(
        "--obs-type",
        choices=[PIXELS_OBS, STATE_OBS],
        default=PIXELS_OBS,
        help=f"{PIXELS_OBS} (default): the image + 4-dim state; {STATE_OBS}: no image, MetaWorld's full "
        "39-dim observation as observation.environment_state (nothing rendered; evaluate with "
        f"lerobot-eval --env.type=metaworld_fast --env.obs_type={STATE_OBS}).",
    )
    parser.add_argument("--no-progress", action="store_true", help="Disable the tqdm progress bar.")
    return parser


def main(argv: Sequence[str] | None = None) -> RecordingSummary:
    """CLI entry point: record demos and print a summary (episodes, frames, successes per task)."""
    args = build_parser().parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    summary = _record(
        tasks=[t for t in args.tasks.split(",") if t.strip()],
        episodes_per_task=args.episodes_per_task,
        root=args.root,
        repo_id=args.repo_id,
        seed=args.seed,
        action_noise_std=args.action_noise_std,
        max_steps=args.max_steps,
        only_successful=not args.keep_failed,
        use_videos=args.use_videos,
        progress=not args.no_progress,
        image_size=args.image_size,
        render=replace(FAST_RENDER, image_size=args.image_size or FAST_RENDER.image_size)
        if args.fast_render
        else STOCK_RENDER,
        obs_type=args.obs_type,
    )
    print(summary.format())
    return summary


if __name__ == "__main__":
    main()
