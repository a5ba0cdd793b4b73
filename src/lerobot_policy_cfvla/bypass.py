"""``--env.type=cfvla_bypass``: a closed-loop task with two routes whose average fails.

A point agent starts below a round obstacle and must reach the goal above it, passing the obstacle on the left
or on the right. The scripted expert picks a side per episode (at random), flies straight up to a branch line
below the obstacle, then toward a waypoint beside the obstacle until it is level with it sideways (clear of
the obstacle), then to the goal. Up to the branch line the two routes are the same path, so the position does
not tell which route an episode will take; there the routes' actions point up-left and up-right and their
average points straight up, into the obstacle: a policy that returns the mean of the modes collides, in
closed loop too. (An earlier version branched at the start, from a jittered start position, and a learnt mean
policy escaped: flow NFE 1 succeeded in 68% of episodes, because a network can learn which route each demo
took from where it started. The start is now fixed and the demos' noise before the branch line is along the
path only, so both routes share the same positions up to it.) Once the agent is off the centre line, its
position tells which route it took, so the task is multimodal only where it matters: at the branch line.

Pure numpy (no simulator): positions in [-1, 1]^2, an action is a velocity command in [-1, 1]^2 that moves the
agent by ``action * max_speed`` (clipped to the box). An episode ends with success when the agent is within
``goal_radius`` of the goal, with failure when it touches the obstacle, or after ``max_episode_steps``.
Observations: ``agent_pos`` (2) and ``pixels``, a small top-down rendering (obstacle grey, goal green, agent
blue) of ``image_size`` x ``image_size`` pixels; LeRobot maps them to ``observation.state`` and
``observation.image``. ``info`` reports ``is_success``, ``collided`` and ``route`` (-1 left, +1 right, 0 not yet
past the obstacle).

Importing the plugin registers the type: ``lerobot-eval --env.type=cfvla_bypass --policy.path=...``. Record
demonstrations with ``python -m lerobot_policy_cfvla.data.bypass_demos``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

logger = logging.getLogger(__name__)

BYPASS = "cfvla_bypass"
TASK = "Reach the green goal, passing the grey obstacle on either side."
START = np.array([0.0, -0.8])
GOAL = np.array([0.0, 0.8])
OBSTACLE = np.array([0.0, 0.0])


@dataclass(frozen=True)
class BypassGeometry:
    """Sizes of the task (positions in [-1, 1]^2)."""

    obstacle_radius: float = 0.3
    goal_radius: float = 0.1
    max_speed: float = 0.06  # displacement per step at |action| = 1 per axis
    start_jitter: float = 0.0  # the start is uniform in a square of this half-width around START
    waypoint_x: float = 0.55  # the expert's waypoints beside the obstacle: (+-waypoint_x, 0)
    branch_y: float = -0.5  # the expert flies straight up (either route) until y reaches this line


class BypassEnv(gym.Env):
    """The bypass task as a gymnasium env (see the module docstring)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self, image_size: int = 32, max_episode_steps: int = 60, geometry: BypassGeometry | None = None
    ) -> None:
        if not 8 <= image_size <= 256:
            raise ValueError(f"image_size must be between 8 and 256 pixels, got {image_size}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.image_size = image_size
        self.max_episode_steps = max_episode_steps
        self._max_episode_steps = max_episode_steps  # what LeRobot's rollout reads
        self.geometry = geometry or BypassGeometry()
        self.render_mode = "rgb_array"
        self.task_description = self.task = TASK
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8),
                "agent_pos": gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._background = self._draw_background()
        self.pos = START.copy()
        self.steps = 0
        self.route = 0

    # --- geometry (what a task with other obstacles and routes overrides) ----------------------------
    routes: ClassVar[tuple[int, ...]] = (-1, 1)  # the expert's routes: left, right of the obstacle
    crossing_y: ClassVar[float] = float(OBSTACLE[1])  # the line where an episode's route is read

    def obstacles(self) -> list[tuple[np.ndarray, float]]:
        """Return the round obstacles: ``[(centre, radius), ...]``."""
        return [(OBSTACLE, self.geometry.obstacle_radius)]

    def drawn_obstacles(self) -> list[tuple[np.ndarray, float]]:
        """Return the obstacles the image shows (every one here; a task with unseen obstacles overrides it)."""
        return self.obstacles()

    def route_at(self, x: float) -> int:
        """Return the route of an agent crossing ``crossing_y`` at ``x``: -1 left of the obstacle, +1 right."""
        return -1 if x < OBSTACLE[0] else 1

    def expert_action(self, pos: np.ndarray, route: int) -> np.ndarray:
        """Return the scripted expert's action at ``pos`` on ``route`` (one of ``routes``)."""
        return expert_action(pos, route, self.geometry)

    @property
    def open_routes(self) -> tuple[int, ...]:
        """The routes the expert may take this episode (every route; a task that closes some overrides it)."""
        return self.routes

    def start_episode(self) -> None:
        """Draw what a new episode varies (nothing here), right after ``reset`` seeds ``np_random``."""

    def collides(self, pos: np.ndarray) -> bool:
        """Whether an agent at ``pos`` touches an obstacle."""
        return any(np.hypot(*(pos - centre)) < radius for centre, radius in self.obstacles())

    def _pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        centres = (np.arange(self.image_size) + 0.5) / self.image_size * 2.0 - 1.0
        x, y = np.meshgrid(centres, centres[::-1])  # row 0 is the top (y = +1)
        return x, y

    def _draw_background(self) -> np.ndarray:
        x, y = self._pixel_grid()
        image = np.full((self.image_size, self.image_size, 3), 255, dtype=np.uint8)
        for centre, radius in self.drawn_obstacles():
            image[np.hypot(x - centre[0], y - centre[1]) <= radius] = (120, 120, 120)
        image[np.hypot(x - GOAL[0], y - GOAL[1]) <= self.geometry.goal_radius] = (40, 180, 40)
        return image

    def render(self) -> np.ndarray:
        """Top-down view: white floor, grey obstacle, green goal, blue agent (``image_size`` square, uint8)."""
        x, y = self._pixel_grid()
        image = self._background.copy()
        radius = max(0.06, 1.5 / self.image_size)
        image[np.hypot(x - self.pos[0], y - self.pos[1]) <= radius] = (30, 60, 220)
        return image

    def _observation(self) -> dict[str, np.ndarray]:
        return {"pixels": self.render(), "agent_pos": self.pos.astype(np.float32)}

    def collided(self) -> bool:
        """Whether the agent touches an obstacle."""
        return self.collides(self.pos)

    def succeeded(self) -> bool:
        """Whether the agent is at the goal."""
        return bool(np.hypot(*(self.pos - GOAL)) <= self.geometry.goal_radius)

    # --- gym API ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.start_episode()
        jitter = self.geometry.start_jitter
        self.pos = START + self.np_random.uniform(-jitter, jitter, size=2)
        self.steps = 0
        self.route = 0
        return self._observation(), {"is_success": False, "collided": False, "route": 0}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        before = self.pos.copy()
        self.pos = np.clip(self.pos + action * self.geometry.max_speed, -1.0, 1.0)
        self.steps += 1
        if self.route == 0 and before[1] < self.crossing_y <= self.pos[1]:
            self.route = self.route_at(self.pos[0])
        collided, success = self.collided(), self.succeeded()
        terminated = collided or success
        truncated = not terminated and self.steps >= self.max_episode_steps
        info = {"is_success": success, "collided": collided, "route": self.route}
        return self._observation(), float(success), terminated, truncated, info

    def close(self) -> None:
        pass


def climb(pos: np.ndarray, branch_y: float, max_speed: float) -> np.ndarray | None:
    """Return the expert's action below the branch line, or ``None`` on or above it.

    Straight up at most full speed, landing on the line: the same on every route.
    """
    if pos[1] < branch_y - 1e-6:
        return np.array([0.0, min(1.0, (branch_y - pos[1]) / max_speed)], dtype=np.float32)
    return None


def expert_action(pos: np.ndarray, side: int, geometry: BypassGeometry | None = None) -> np.ndarray:
    """Return the scripted expert's action at ``pos`` on route ``side`` (-1 left, +1 right).

    Full speed straight up (the same on both routes) while the agent is below ``branch_y``; then toward the
    waypoint ``(side * waypoint_x, 0)`` until the agent's x reaches the waypoint's (or it is past the
    obstacle), then toward the goal; the path keeps ~0.06 clear of the obstacle.
    """
    g = geometry or BypassGeometry()
    if (up := climb(pos, g.branch_y, g.max_speed)) is not None:
        return up
    waypoint = np.array([side * g.waypoint_x, OBSTACLE[1]])
    target = waypoint if pos[1] < OBSTACLE[1] - 1e-6 and abs(pos[0] - waypoint[0]) > 1e-3 else GOAL
    delta = target - pos
    step = np.clip(delta / g.max_speed, -1.0, 1.0)  # do not overshoot the target
    norm = np.linalg.norm(step)
    if norm > 1.0:
        step = step / norm  # one speed for every direction
    return step.astype(np.float32)


@EnvConfig.register_subclass(BYPASS)
@dataclass
class BypassEnvConfig(EnvConfig):
    """LeRobot env config of the bypass task (``--env.type=cfvla_bypass``)."""

    env_class: ClassVar[type[BypassEnv]] = BypassEnv
    task: str | None = "bypass"
    fps: int = 10
    image_size: int = 32
    max_episode_steps: int = 60
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE}
    )

    def __post_init__(self) -> None:
        """Declare the features at the configured image size."""
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)),
        }

    @property
    def gym_kwargs(self) -> dict:
        return {"image_size": self.image_size, "max_episode_steps": self.max_episode_steps}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """``{task: {0: vector env of n_envs env_class}}``, always stepped in this process.

        A step is a few microseconds of numpy, while each worker process of an async vector env would import
        torch and LeRobot first (tens of seconds on a small CPU): so ``use_async_envs`` is not used, and said so.
        """
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        if use_async_envs and n_envs > 1:
            logger.info(
                f"{self.type}: stepping the {n_envs} envs in this process (pure numpy); use_async_envs unused."
            )
        kwargs = self.gym_kwargs
        vec = gym.vector.SyncVectorEnv([lambda: self.env_class(**kwargs) for _ in range(n_envs)])
        return {self.task or "bypass": {0: vec}}
