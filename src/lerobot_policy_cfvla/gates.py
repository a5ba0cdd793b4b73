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

Closed gates (``closure_prob`` > 0, ``--env.closure_prob``): here flow NFE 2 passed the outer gates less often
than the demos (it shrinks toward the inner ones, nearer the mean), yet lost no success, since every gate is as
passable. With probability ``closure_prob`` an episode closes a pair of gates instead, the inner pair or the outer
pair (evenly; a closed gate is plugged by a post at its centre), and the expert picks one of the two open gates.
A sampler that drifts from the outer gates toward the inner ones was meant to collide whenever the inner pair
is shut, so that losing modes would cost success; the first probe (README, Benchmarks) found that flow NFE 2
drifts only toward the observation's own open gates, and did not. Which gates are open is in the image and in
``environment_state`` (one flag per gate, 1 open, from left to right; LeRobot maps it to
``observation.environment_state``), so a policy can know it.

Hidden closures (``closure_hidden``, ``--env.closure_hidden=true``; meant with ``closed_pair`` ``inner`` or
``outer``): the plugs are neither drawn nor flagged, so no policy can see them, while the expert (who knows the
layout) still goes through an open gate. Which gate the demos take then carries what the expert knew: with the
inner pair shut in half the episodes, the demos pass an outer gate 3 times in 4 in expectation, and a policy that
samples the demos' gates picks an open one 7 times in 8 (one that takes the inner gates only, 1 in 2). Here a
sampler's mode weights are its success: one that loses the outer modes collides more with the inner pair
hidden-shut, and less with the outer pair hidden-shut (``closed_pair="outer"``, the mirror task, to tell the
effect from a choice that favours a row). With ``closed_pair`` ``either`` both pairs shut as often, so every gate
is as risky and the weights no longer matter.

Everything else is the bypass task's: the point agent, its actions, observations (``agent_pos``, ``pixels``) and
``info`` (``is_success``, ``collided``, ``route``: -2, -1, 1, 2 for the gates from left to right, 0 before the
wall). Importing the plugin registers the type: ``lerobot-eval --env.type=cfvla_gates --policy.path=...``.
Record demonstrations with ``python -m lerobot_policy_cfvla.data.bypass_demos --task gates`` (closed gates:
``--closure-prob``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import OBS_ENV_STATE

from .bypass import GOAL, BypassEnv, BypassEnvConfig, climb

GATES = "cfvla_gates"
GATES_TASK = "Reach the green goal through one of the gates in the grey wall."
# which gates an episode leaves open: every one, or (with closure_prob) the outer pair or the inner pair
LAYOUTS: dict[str, tuple[int, ...]] = {
    "open": (-2, -1, 1, 2),
    "inner_closed": (-2, 2),
    "outer_closed": (-1, 1),
}
# the closure settings, named alike in GatesEnv, GatesEnvConfig (--env.*) and the benchmark profiles
CLOSURE_FIELDS = ("closure_prob", "closed_pair", "closure_hidden")
# closed_pair: which layouts a closure draws (evenly)
CLOSED_PAIRS: dict[str, tuple[str, ...]] = {
    "either": ("inner_closed", "outer_closed"),
    "inner": ("inner_closed",),
    "outer": ("outer_closed",),
}


def check_closures(
    closure_prob: float, closed_pair: str, closure_hidden: bool, names: dict[str, str] | None = None
) -> None:
    """Raise ValueError naming the bad closure setting.

    ``names`` spells the settings as the user gives them (e.g. ``{"closure_prob": "--env.closure_prob", ...}``;
    the argument names by default).
    """
    name = {k: k for k in CLOSURE_FIELDS} | (names or {})
    if not 0.0 <= closure_prob <= 1.0:
        raise ValueError(
            f"{name['closure_prob']} is the share of episodes with closed gates, in [0, 1]; got {closure_prob}"
        )
    if closed_pair not in CLOSED_PAIRS:
        raise ValueError(f"{name['closed_pair']} must be one of {sorted(CLOSED_PAIRS)}; got {closed_pair!r}")
    for shaping, given in (("closed_pair", closed_pair != "either"), ("closure_hidden", closure_hidden)):
        if given and closure_prob == 0:
            raise ValueError(
                f"{name[shaping]} shapes closed gates, but {name['closure_prob']} is 0 (no gate closes): "
                f"set {name['closure_prob']} > 0 too"
            )


def layout_of(open_flags: np.ndarray) -> str:
    """Return the layout whose open gates ``open_flags`` (``environment_state``, left to right) flag with 1."""
    open_routes = tuple(r for r, flag in zip(LAYOUTS["open"], open_flags, strict=True) if flag > 0.5)
    for name, routes in LAYOUTS.items():
        if routes == open_routes:
            return name
    raise ValueError(f"no layout leaves the gates {open_routes} open (flags {list(open_flags)})")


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
        self,
        image_size: int = 32,
        max_episode_steps: int = 80,
        geometry: GatesGeometry | None = None,
        closure_prob: float = 0.0,
        closed_pair: str = "either",
        closure_hidden: bool = False,
    ) -> None:
        check_closures(closure_prob, closed_pair, closure_hidden)
        self.closure_prob = closure_prob
        self.closed_pair = closed_pair
        self.closure_hidden = closure_hidden
        self.layout = "open"
        super().__init__(image_size, max_episode_steps, geometry or GatesGeometry())
        self.task_description = self.task = GATES_TASK
        if self.shows_layout:
            self.observation_space["environment_state"] = gym.spaces.Box(0.0, 1.0, (len(self.routes),))

    @property
    def shows_layout(self) -> bool:
        """Whether the observation flags the open gates (``environment_state``): gates can close, not hidden."""
        return self.closure_prob > 0 and not self.closure_hidden

    @property
    def open_routes(self) -> tuple[int, ...]:
        return LAYOUTS[self.layout]

    def start_episode(self) -> None:
        """Draw the episode's layout: with ``closure_prob`` a pair closed (``closed_pair``: either, evenly).

        Nothing is drawn at ``closure_prob`` 0 (every gate opens again), so the random stream, and every episode,
        is the unclosed task's; a single closable pair draws no pair.
        """
        if self.closure_prob == 0:
            self.use_layout("open")
            return
        layout, choices = "open", CLOSED_PAIRS[self.closed_pair]
        if self.np_random.random() < self.closure_prob:
            layout = choices[int(self.np_random.integers(len(choices)))] if len(choices) > 1 else choices[0]
        self.use_layout(layout)

    def use_layout(self, layout: str) -> None:
        """Open the gates of ``layout`` (a key of ``LAYOUTS``) and close the others, until the next reset."""
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; choose from {sorted(LAYOUTS)}")
        if layout != self.layout:
            self.layout = layout
            self._background = self._draw_background()

    def obstacles(self) -> list[tuple[np.ndarray, float]]:
        """Return the posts, and a plug (a post at the gate's centre, overlapping both neighbours) per closed gate."""
        g = self.geometry
        closed = [g.gate_x(r) for r in self.routes if r not in self.open_routes]
        return [(np.array([x, 0.0]), g.post_radius) for x in (*g.post_x, *closed)]

    def drawn_obstacles(self) -> list[tuple[np.ndarray, float]]:
        """Return the obstacles the image shows: every one, or the wall's posts only when closures are hidden."""
        if self.closure_hidden:
            return [(np.array([x, 0.0]), self.geometry.post_radius) for x in self.geometry.post_x]
        return self.obstacles()

    def _observation(self) -> dict[str, np.ndarray]:
        observation = super()._observation()
        if self.shows_layout:
            flags = [float(r in self.open_routes) for r in self.routes]
            observation["environment_state"] = np.array(flags, dtype=np.float32)
        return observation

    def route_at(self, x: float) -> int:
        """Return the gate nearest ``x`` (-2, -1, 1, 2 from left to right)."""
        return min(self.routes, key=lambda r: abs(self.geometry.gate_x(r) - x))

    def expert_action(self, pos: np.ndarray, route: int) -> np.ndarray:
        if route not in self.open_routes:
            raise ValueError(f"gate {route} is closed this episode ({self.layout}); open: {self.open_routes}")
        return gates_expert_action(pos, route, self.geometry)


@EnvConfig.register_subclass(GATES)
@dataclass
class GatesEnvConfig(BypassEnvConfig):
    """LeRobot env config of the gates task (``--env.type=cfvla_gates``)."""

    env_class: ClassVar[type[BypassEnv]] = GatesEnv
    task: str | None = "gates"
    max_episode_steps: int = 80
    closure_prob: float = 0.0  # the share of episodes with a pair of gates closed
    # which pair a closure shuts: "either" (inner or outer, evenly), "inner", "outer"
    closed_pair: str = "either"
    closure_hidden: bool = False  # closed gates neither drawn nor flagged (the expert still avoids them)

    def __post_init__(self) -> None:
        """Validate the closures; declare the gates' flags (``environment_state``) when the layout is shown."""
        names = {k: f"--env.{k}" for k in CLOSURE_FIELDS}
        check_closures(self.closure_prob, self.closed_pair, self.closure_hidden, names)
        super().__post_init__()
        if self.closure_prob > 0 and not self.closure_hidden:
            n_gates = len(self.env_class.routes)
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(n_gates,))
            self.features_map["environment_state"] = OBS_ENV_STATE

    @property
    def gym_kwargs(self) -> dict:
        return super().gym_kwargs | {name: getattr(self, name) for name in CLOSURE_FIELDS}
