"""A simulated robot for LeRobot's robot tools (``--robot.type=cfvla_bypass_robot``): try a rollout without hardware.

The bypass task (``bypass.py``) behind LeRobot's ``Robot`` interface: a point agent with joint-like state
``x.pos`` / ``y.pos``, a top-down camera ``top`` and velocity commands ``x.vel`` / ``y.vel`` (the units of the
bypass env's actions). ``lerobot-rollout --robot.type=cfvla_bypass_robot --policy.path=<checkpoint>`` then runs a
policy trained on data recorded from this robot exactly as it would run on a real arm. Position commands
(``x.pos`` / ``y.pos``, what ``lerobot-rollout`` sends to return to the start pose) move the point towards them at
the task's top speed. ``log_path`` appends one JSON line per command received, for checking what was sent.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.config import RobotConfig
from lerobot.robots.robot import Robot

from .bypass import BypassEnv

ROBOT_TYPE = "cfvla_bypass_robot"
CAMERA = "top"
JOINTS = ("x", "y")


@RobotConfig.register_subclass(ROBOT_TYPE)
@dataclass
class CFVLABypassRobotConfig(RobotConfig):
    """``--robot.type=cfvla_bypass_robot`` options."""

    image_size: int = 32  # the camera's square frame, in pixels
    seed: int = 0  # seeds the env's reset (the bypass task's start has no jitter by default)
    log_path: str | None = None  # append every command received (JSON lines)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 8 <= self.image_size <= 256:
            raise ValueError(f"--robot.image_size must be between 8 and 256 pixels, got {self.image_size}")


class CFVLABypassRobot(Robot):
    """The bypass task's point agent as a LeRobot ``Robot`` (see the module docstring)."""

    config_class = CFVLABypassRobotConfig
    name = ROBOT_TYPE

    def __init__(self, config: CFVLABypassRobotConfig) -> None:
        super().__init__(config)
        self.config = config
        self._env = BypassEnv(image_size=config.image_size)
        self._connected = False

    @property
    def observation_features(self) -> dict[str, Any]:
        size = self.config.image_size
        return {f"{j}.pos": float for j in JOINTS} | {CAMERA: (size, size, 3)}

    @property
    def action_features(self) -> dict[str, Any]:
        return {f"{j}.vel": float for j in JOINTS}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        self._env.reset(seed=self.config.seed)
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate in simulation."""

    def configure(self) -> None:
        """Nothing to configure in simulation."""

    def get_observation(self) -> dict[str, Any]:
        self._require_connected()
        pos = self._env.pos
        return {"x.pos": float(pos[0]), "y.pos": float(pos[1]), CAMERA: self._env.render()}

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        """Step by a velocity command (``x.vel``, ``y.vel``), or towards a position (``x.pos``, ``y.pos``)."""
        self._require_connected()
        before = self._env.pos.copy()
        if all(f"{j}.vel" in action for j in JOINTS):
            velocity = np.array([float(action[f"{j}.vel"]) for j in JOINTS])
        elif all(f"{j}.pos" in action for j in JOINTS):
            target = np.array([float(action[f"{j}.pos"]) for j in JOINTS])
            velocity = np.clip((target - before) / self._env.geometry.max_speed, -1.0, 1.0)
        else:
            raise ValueError(
                f"{ROBOT_TYPE} takes x.vel and y.vel (or x.pos and y.pos) commands, got keys {sorted(action)}."
            )
        velocity = np.clip(velocity, -1.0, 1.0)  # what the env executes
        self._env.step(velocity)
        if self.config.log_path:
            line = {"position": before.tolist(), "command": {k: float(v) for k, v in action.items()}}
            with Path(self.config.log_path).open("a") as log:
                log.write(json.dumps(line) + "\n")
        return {f"{j}.vel": float(v) for j, v in zip(JOINTS, velocity, strict=True)}

    def disconnect(self) -> None:
        self._connected = False

    def _require_connected(self) -> None:
        if not self._connected:
            raise ConnectionError(f"{ROBOT_TYPE} is not connected: call connect() first.")
