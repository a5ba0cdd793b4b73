r"""Record the scripted expert of the bypass or gates task (``cfvla_bypass`` / ``cfvla_gates``) as a dataset.

Each episode the expert picks a route at random and follows it; the draw keeps the routes' counts equal (one of
the routes with the fewest kept episodes, uniformly), so that the data's mean action at the branch line points
into an obstacle rather than toward the more frequent route. With closed gates (gates task, ``--closure-prob``)
the expert picks among the episode's open gates, balanced within each layout, and the gates' flags are recorded
as ``observation.environment_state`` (unless ``--hide-closures``: then neither image nor data show them). The
executed action (expert action plus optional Gaussian noise, clipped to [-1, 1]; below the branch line the
noise is along the path only) is recorded with the
observation it was taken from, in the format a policy sees at evaluation: ``observation.image`` (the env's
``pixels``), ``observation.state`` (``agent_pos``), ``action`` and the env's task string. Only successful
episodes are kept (noise can make the expert clip an obstacle); the summary counts the routes.

Example::

    python -m lerobot_policy_cfvla.data.bypass_demos --episodes 100 --root /tmp/bypass_demos
    python -m lerobot_policy_cfvla.data.bypass_demos --task gates --episodes 200 --root /tmp/gates_demos
    python -m lerobot_policy_cfvla.data.bypass_demos --task gates --closure-prob 0.67 --episodes 300 \
        --root /tmp/gates_closed_demos
    python -m lerobot_policy_cfvla.data.bypass_demos --task gates --closure-prob 0.5 --closed-pair inner \
        --hide-closures --episodes 600 --root /tmp/gates_hidden_demos
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.utils.constants import OBS_ENV_STATE

from ..bypass import TASK, BypassEnv
from ..gates import CLOSED_PAIRS, GatesEnv, check_closures

logger = logging.getLogger(__name__)

REPO_ID = "local/cfvla_bypass_demos"
ENV_STATE = OBS_ENV_STATE  # the demos' key of the gates' flags (LeRobot's name)
REPO_IDS = {"bypass": REPO_ID, "gates": "local/cfvla_gates_demos"}  # the command line's default per --task
# the tasks this recorder knows (--task) and their envs
ENVS: dict[str, type[BypassEnv]] = {"bypass": BypassEnv, "gates": GatesEnv}


@dataclass
class BypassSummary:
    """What was recorded."""

    episodes: int
    frames: int
    left: int  # episodes on a route left of the middle (route < 0)
    right: int
    attempts: int
    root: str
    routes: dict[int, int] | None = None  # kept episodes per route
    layouts: dict[str, int] | None = None  # kept episodes per layout of open gates (gates with closures only)

    def as_dict(self) -> dict:
        return asdict(self)


def dataset_features(image_size: int, env_state_names: Sequence[str] = ()) -> dict:
    """LeRobotDataset features of the bypass demos (with ``observation.environment_state`` when names are given)."""
    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["vx", "vy"]},
    }
    if env_state_names:
        shape = (len(env_state_names),)
        features[ENV_STATE] = {"dtype": "float32", "shape": shape, "names": list(env_state_names)}
    return features


def env_state_names(env: BypassEnv) -> list[str]:
    """Return the names of ``env``'s ``environment_state`` entries (one open flag per gate; none if it has none)."""
    if "environment_state" not in env.observation_space.spaces:
        return []
    return [f"gate_{route}_open" for route in env.routes]


def create_dataset(root: Path, image_size: int, repo_id: str = REPO_ID, env_state: Sequence[str] = ()) -> Any:
    """Create an image LeRobotDataset at ``root`` in the demos' features and frame rate (the env's)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset.create(
        repo_id=repo_id,
        fps=BypassEnv.metadata["render_fps"],
        root=root,
        features=dataset_features(image_size, env_state),
        use_videos=False,
    )


def frame(pixels: np.ndarray, state: np.ndarray, action: np.ndarray, task: str = TASK) -> dict[str, Any]:
    """One ``add_frame`` entry: the observation (``pixels``, ``agent_pos``) and the action executed from it."""
    return {"observation.image": pixels, "observation.state": state, "action": action, "task": task}


def observation_frame(observation: dict[str, np.ndarray], action: np.ndarray, task: str) -> dict[str, Any]:
    """``frame`` of an env observation, with its ``environment_state`` when it has one."""
    entry = frame(observation["pixels"], observation["agent_pos"], action, task)
    if "environment_state" in observation:
        entry[ENV_STATE] = observation["environment_state"]
    return entry


def pick_side(kept: dict[int, int], rng: np.random.Generator) -> int:
    """Pick the next episode's route: the one with the fewest kept episodes, uniformly among those tied."""
    fewest = [route for route, count in kept.items() if count == min(kept.values())]
    return fewest[0] if len(fewest) == 1 else int(rng.choice(fewest))


def rollout(
    env: BypassEnv, seed: int, side: int, noise_std: float, rng: np.random.Generator
) -> tuple[list, bool]:
    """One expert episode: ``[(observation, executed action), ...]`` and whether it succeeded."""
    observation, _ = env.reset(seed=seed)
    frames = []
    for _ in range(env.max_episode_steps):
        action = env.expert_action(observation["agent_pos"], side)
        if noise_std:
            noise = noise_std * rng.standard_normal(2)
            if observation["agent_pos"][1] < env.geometry.branch_y:
                noise[0] = 0.0  # along the path only: both routes share their positions up to the branch line
            action = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
        frames.append((observation, action))
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return frames, bool(info["is_success"])
    return frames, False


def expert_episodes(
    env: BypassEnv, episodes: int, seed: int = 0, noise_std: float = 0.1
) -> Iterator[tuple[int, list, int]]:
    """Yield ``episodes`` successful noisy expert episodes with balanced routes (``pick_side``).

    Each is ``(route, [(observation, executed action), ...], attempts so far)``; attempt k uses env seed
    ``seed + k``. The route is one of the episode's open routes (``env.open_routes`` after the reset), balanced
    among the episodes with the same open routes.
    """
    rng = np.random.default_rng(seed)
    kept: dict[tuple[int, ...], dict[int, int]] = {}  # open routes -> kept episodes per route
    attempt, total = 0, 0
    while total < episodes:
        if attempt >= 10 * episodes:
            raise RuntimeError(
                f"the expert succeeded only {total} of {attempt} times; lower --action-noise-std"
            )
        env.reset(seed=seed + attempt)  # the episode's layout (the rollout's reset draws the same)
        counts = kept.setdefault(env.open_routes, dict.fromkeys(env.open_routes, 0))
        side = pick_side(counts, rng)
        steps, success = rollout(env, seed + attempt, side, noise_std, rng)
        attempt += 1
        if success:
            counts[side] += 1
            total += 1
            yield side, steps, attempt


def record_bypass_demos(
    root: Path,
    episodes: int,
    seed: int = 0,
    noise_std: float = 0.1,
    image_size: int = 32,
    max_episode_steps: int | None = None,
    repo_id: str = REPO_ID,
    task: str = "bypass",
    closure_prob: float = 0.0,
    closed_pair: str = "either",
    closure_hidden: bool = False,
) -> BypassSummary:
    """Record ``episodes`` successful expert episodes (env seeds from ``seed``) into a new dataset at ``root``.

    ``task`` is a key of ``ENVS``; ``max_episode_steps`` defaults to the env's; ``closure_prob`` (gates only) is
    the share of episodes with a pair of gates closed, ``closed_pair`` which pair, and ``closure_hidden`` whether
    the closures go unseen (not drawn, no ``observation.environment_state``; see ``GatesEnv``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if task not in ENVS:
        raise ValueError(f"unknown task {task!r}; choose from {sorted(ENVS)}")
    if closure_prob and task != "gates":
        raise ValueError(
            f"closed gates (closure_prob={closure_prob}) exist on the gates task only (--task gates)"
        )
    check_closures(closure_prob, closed_pair, closure_hidden)
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} is not empty: record into a new folder (--root).")
    if root.exists():
        root.rmdir()  # LeRobotDataset.create insists on creating the folder itself
    kwargs: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    if closure_prob:
        kwargs |= {"closure_prob": closure_prob, "closed_pair": closed_pair, "closure_hidden": closure_hidden}
    env = ENVS[task](image_size=image_size, **kwargs)
    dataset = create_dataset(root, image_size, repo_id, env_state_names(env))
    kept, frames, sides, attempt, layouts = 0, 0, dict.fromkeys(env.routes, 0), 0, {}
    for side, steps, tried in expert_episodes(env, episodes, seed, noise_std):
        attempt = tried
        for observation, action in steps:
            dataset.add_frame(observation_frame(observation, action, env.task))
        dataset.save_episode()
        kept, frames, sides[side] = kept + 1, frames + len(steps), sides[side] + 1
        if closure_prob:  # the episode's layout (shown or hidden), as the rollout's reset drew it
            layouts[env.layout] = layouts.get(env.layout, 0) + 1
    dataset.finalize()
    left = sum(n for route, n in sides.items() if route < 0)
    return BypassSummary(kept, frames, left, kept - left, attempt, str(root), sides, layouts or None)


def main(argv: Sequence[str] | None = None) -> BypassSummary:
    """Command line: record the demos and print the summary as JSON."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, required=True, help="new folder for the dataset")
    parser.add_argument("--episodes", type=int, default=100, help="successful episodes to keep")
    parser.add_argument("--seed", type=int, default=0, help="attempt k uses env seed SEED+k")
    parser.add_argument("--action-noise-std", type=float, default=0.1)
    parser.add_argument("--image-size", type=int, default=32)
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the env's)")
    parser.add_argument(
        "--repo-id", default=None, help=f"the dataset's repo id (default per task: {REPO_IDS})"
    )
    parser.add_argument("--task", choices=sorted(ENVS), default="bypass")
    parser.add_argument(
        "--closure-prob",
        type=float,
        default=0.0,
        help="gates task: the share of episodes with a pair of gates closed",
    )
    parser.add_argument(
        "--closed-pair",
        choices=sorted(CLOSED_PAIRS),
        default="either",
        help="which pair a closure shuts (either: the inner or the outer, evenly)",
    )
    parser.add_argument(
        "--hide-closures",
        action="store_true",
        help="closed gates are neither drawn nor recorded (the expert still avoids them)",
    )
    args = parser.parse_args(argv)
    if args.closure_prob and args.task != "gates":
        parser.error("--closure-prob needs --task gates (only the gates task has gates to close)")
    flags = {
        "closure_prob": "--closure-prob",
        "closed_pair": "--closed-pair",
        "closure_hidden": "--hide-closures",
    }
    try:
        check_closures(args.closure_prob, args.closed_pair, args.hide_closures, flags)
    except ValueError as error:
        parser.error(str(error))
    summary = record_bypass_demos(
        args.root,
        args.episodes,
        args.seed,
        args.action_noise_std,
        args.image_size,
        args.max_steps,
        args.repo_id or REPO_IDS[args.task],
        args.task,
        args.closure_prob,
        args.closed_pair,
        args.hide_closures,
    )
    print(json.dumps(summary.as_dict()))
    return summary


if __name__ == "__main__":
    main()
