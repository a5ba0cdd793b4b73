"""``--env.type=cfvla_gates``: a closed-loop task with four close routes, where averaging routes fails.

The bypass task (``bypass.py``) punishes the mean of two routes: a policy that returns E[a | o] collides. A
few-step sampler that blurs the modes without averaging them fully (flow matching at NFE 2, whose last step
returns the mean of the actions near its half-way point) still passes there, since the obstacle leaves a wide
margin on either side. This task narrows the margin and packs the modes closer: a wall of five round posts
across the whole width at y = 0 leaves four narrow gates (at x = -0.75, -0.25, 0.25, 0.75). The agent starts
below the wall and must reach the goal above it. The scripted expert picks a gate per episode (at random,
balanced), flies straight up to a branch line below the wall, then to a point below its gate, up through the
gate, and to the goal. The average of two neighbouring routes heads for the post between their gates, and the
average of all four (or of the two inner routes) for the middle post; the average of two routes further apart
stalls below the wall (their sideways actions cancel). A sampler must commit to one gate, within the first chunk
after the branch line, to pass.

Everything else is the bypass task's: the point agent, its actions, observations (``agent_pos``, ``pixels``) and
``info`` (``is_success``, ``collided``, ``route``: -2, -1, 1, 2 for the gates from left to right, 0 before the
wall). Importing the plugin registers the type: ``lerobot-eval --env.type=cfvla_gates --policy.path=...``.
Record demonstrations with ``python -m lerobot_policy_cfvla.data.bypass_demos --task gates``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from lerobot.envs.configs import EnvConfig

from .bypass import GOAL, BypassEnv, BypassEnvConfig, climb

GATES = "cfvla_gates"
GATES_TASK = "Reach the green goal through one of the gates in the grey wall."


@dataclass(frozen=True)
class GatesGeometry:
    """Sizes of the gates task (positions in [-1, 1]^2; the wall's posts sit on y = 0)."""

    post_x: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    post_radius: float = 0.15  # gates of width 0.2 between neighbouring posts
    goal_radius: float = 0.1
    max_speed: float = 0.06  # displacement per step at |action| = 1 per axis
    start_jitter: float = 0.0
    branch_y: float = -0.35  # the expert flies straight up (every route) until y reaches this line
    approach_y: float = 0.15  # the expert passes its gate from (x_gate, -approach_y) to (x_gate, approach_y)

    def gate_x(self, route: int) -> float:
        """Return the centre of route ``route``'s gate (routes -2, -1, 1, 2 from left to right)."""
        gates = [(a + b) / 2 for a, b in zip(self.post_x[:-1], self.post_x[1:], strict=True)]
        half = len(gates) // 2
        if route == 0 or abs(route) > half:
            raise ValueError(f"route must be one of +-1..+-{half}, got {route}")
        return gates[half + route - 1 if route > 0 else half + route]


def gates_expert_action(pos: np.ndarray, route: int, geometry: GatesGeometry | None = None) -> np.ndarray:
    """Return the scripted expert's action at ``pos`` toward gate ``route`` (a function of the position only).

    Full speed straight up below ``branch_y`` (the same on every route); then toward ``(x_gate, -approach_y)``
    while below it, toward ``(x_gate, approach_y)`` (up through the gate) while below that, and then toward the
    goal; straight at each target, at most full speed, without overshooting it.
    """
    g = geometry or GatesGeometry()
    if (up := climb(pos, g.branch_y, g.max_speed)) is not None:
        return up
    x_gate = g.gate_x(route)
    if pos[1] < -g.approach_y - 1e-6:
        target = np.array([x_gate, -g.approach_y])
    elif pos[1] < g.approach_y - 1e-6:
        target = np.array([x_gate, g.approach_y])
    else:
        target = GOAL
    step = (target - pos) / g.max_speed  # straight at the target (the bypass expert clips each axis first)
    norm = np.linalg.norm(step)
    if norm > 1.0:
        step = step / norm
    return step.astype(np.float32)


class GatesEnv(BypassEnv):
    """The gates task as a gymnasium env (see the module docstring)."""

    routes: ClassVar[tuple[int, ...]] = (-2, -1, 1, 2)
    crossing_y: ClassVar[float] = 0.0

    def __init__(
        self, image_size: int = 32, max_episode_steps: int = 80, geometry: GatesGeometry | None = None
    ) -> None:
        super().__init__(image_size, max_episode_steps, geometry or GatesGeometry())
        self.task_description = self.task = GATES_TASK

    def obstacles(self) -> list[tuple[np.ndarray, float]]:
        return [(np.array([x, 0.0]), self.geometry.post_radius) for x in self.geometry.post_x]

    def route_at(self, x: float) -> int:
        """Return the gate nearest ``x`` (-2, -1, 1, 2 from left to right)."""
        return min(self.routes, key=lambda r: abs(self.geometry.gate_x(r) - x))

    def expert_action(self, pos: np.ndarray, route: int) -> np.ndarray:
        return gates_expert_action(pos, route, self.geometry)


@EnvConfig.register_subclass(GATES)
@dataclass
class GatesEnvConfig(BypassEnvConfig):
    """LeRobot env config of the gates task (``--env.type=cfvla_gates``)."""

    env_class: ClassVar[type[BypassEnv]] = GatesEnv
    task: str | None = "gates"
    max_episode_steps: int = 80
