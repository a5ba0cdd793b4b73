"""``--env.type=metaworld_fast``: LeRobot's MetaWorld env with cheaper CPU rendering and an episode cap.

LeRobot's MetaWorld wrapper renders every observation at 480x480 with shadows, multisampling and reflections,
~170 ms per step on a CPU without a GPU renderer (llvmpipe), which makes CPU evaluation of many checkpoints
impractical. This env type is the same wrapper (``lerobot.envs.metaworld.MetaworldEnv``, same tasks, seeds,
task strings, observation keys and success signal) with these knobs, applied to each env's MuJoCo model before
its first render:

- ``image_size``: render the ``corner2`` camera directly at ``image_size`` x ``image_size`` (default 96).
- ``shadows`` / ``multisampling`` / ``reflections``: MuJoCo's shadow map, off-screen multisampling and
  material reflectance (default all off: ~15 ms per step at 96x96 instead of ~170 ms; the scene still shows
  every object, only shadows and mirror effects go).
- ``max_episode_steps``: the rollout's step limit (LeRobot's wrapper fixes 500).
- ``obs_type``: LeRobot's ``pixels_agent_pos`` (default), or ``environment_state_agent_pos`` (the name LeRobot's
  PushT env uses for the same idea): no image at all, the 4-dim ``agent_pos`` as ``observation.state`` and
  MetaWorld's full 39-dim observation (hand, gripper, object poses, the previous frame's, goal) as
  ``observation.environment_state``. Nothing is rendered, so a step costs the physics only (~1 ms): the mode
  for training to convergence on a CPU. ``render()`` (lerobot-eval's videos) still draws the scene.

With ``use_async_envs`` (``lerobot-eval``'s default) the envs step in worker processes started by a forkserver
that has imported this module and LeRobot's MetaWorld wrapper, as LeRobot starts its own MetaWorld workers
(``forkserver``). A plain ``fork`` would copy the parent's OpenGL state: once the parent has rendered (say,
recorded demos or evaluated synchronously), Mesa's llvmpipe threads are gone in the child and its first render
hangs. The preload keeps worker start-up to a fork instead of a fresh import of LeRobot per worker.

Importing the plugin registers the type, so ``lerobot-eval --env.type=metaworld_fast --env.task=...`` works
wherever the plugin is installed. Record demonstrations with the same settings
(``python -m lerobot_policy_cfvla.data.metaworld_demos --fast-render``) so training frames and evaluation
frames are rendered identically.
"""

from __future__ import annotations

import multiprocessing
from dataclasses import asdict, dataclass, fields
from functools import cache, partial
from typing import Any

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
from lerobot.utils.constants import OBS_ENV_STATE

METAWORLD_FAST = "metaworld_fast"
MAX_EPISODE_STEPS = 500  # MetaWorld's own max_path_length, which LeRobot's wrapper uses
PIXELS_OBS = "pixels_agent_pos"  # LeRobot's MetaWorld default: the corner2 image + 4-dim agent_pos
STATE_OBS = "environment_state_agent_pos"  # no image: agent_pos + MetaWorld's full observation
OBS_TYPES = ("pixels", PIXELS_OBS, STATE_OBS)
ENV_STATE_DIM = 39  # MetaWorld v3's observation: hand 3, gripper 1, two object poses 14, previous 18, goal 3


@dataclass(frozen=True)
class RenderSettings:
    """How a MetaWorld env renders and how long its episodes may run (see the module docstring)."""

    image_size: int | None = None  # None: the wrapper's 480x480
    shadows: bool = True
    multisampling: bool = True
    reflections: bool = True
    max_episode_steps: int = MAX_EPISODE_STEPS

    def __post_init__(self) -> None:
        """Reject sizes and step limits that cannot work."""
        if self.image_size is not None and not 8 <= self.image_size <= 640:
            raise ValueError(f"image_size must be between 8 and 640 pixels (or None), got {self.image_size}")
        if not 1 <= self.max_episode_steps <= MAX_EPISODE_STEPS:
            raise ValueError(
                f"max_episode_steps must be between 1 and {MAX_EPISODE_STEPS} (MetaWorld's own limit), "
                f"got {self.max_episode_steps}"
            )

    def as_dict(self) -> dict[str, Any]:
        """Return the settings as a JSON-serialisable dict."""
        return asdict(self)


STOCK_RENDER = RenderSettings()
FAST_RENDER = RenderSettings(image_size=96, shadows=False, multisampling=False, reflections=False)

ASYNC_START_METHOD = "forkserver"  # see the module docstring: fork hangs once the parent has rendered
WORKER_MODULES = (__name__, "lerobot.envs.metaworld")


def preload_worker_modules() -> None:
    """Have the forkserver import what an env worker needs, so each worker starts as a fork of it.

    Takes effect only if the forkserver has not started yet in this process (then workers import on their own,
    slower but the same envs). The modules render nothing on import, so the server holds no OpenGL state.
    """
    multiprocessing.set_forkserver_preload(list(WORKER_MODULES))


def apply_render_settings(inner_env: Any, settings: RenderSettings) -> None:
    """Apply ``settings`` to a MetaWorld env (the wrapper's inner ``_env``); call before its first render."""
    model = inner_env.model
    if not settings.shadows:
        model.vis.quality.shadowsize = 0
    if not settings.multisampling:
        model.vis.quality.offsamples = 0
    if not settings.reflections:
        model.mat_reflectance[:] = 0.0
    if settings.image_size is not None:
        renderer = inner_env.mujoco_renderer
        if getattr(renderer, "_viewers", None):
            raise RuntimeError("apply_render_settings must run before the env's first render")
        renderer.width = renderer.height = settings.image_size
        inner_env.width = inner_env.height = settings.image_size


@cache
def configured_env_class() -> type:
    """Subclass of LeRobot's ``MetaworldEnv`` that applies ``RenderSettings`` before the first render."""
    from lerobot.envs.metaworld import MetaworldEnv

    class ConfiguredMetaworldEnv(MetaworldEnv):
        """LeRobot's MetaWorld wrapper whose inner env gets ``render_settings`` before its first render."""

        def __init__(self, *args: Any, render_settings: RenderSettings = STOCK_RENDER, **kwargs: Any):
            size = render_settings.image_size
            if size is not None:
                kwargs.setdefault("observation_width", size)
                kwargs.setdefault("observation_height", size)
            obs_type = kwargs.get("obs_type", PIXELS_OBS)
            if obs_type == STATE_OBS:
                kwargs["obs_type"] = PIXELS_OBS  # LeRobot's wrapper knows no state mode; set it after
            super().__init__(*args, **kwargs)
            self.render_settings = render_settings
            self._max_episode_steps = render_settings.max_episode_steps
            if obs_type == STATE_OBS:
                import numpy as np
                from gymnasium import spaces

                self.obs_type = STATE_OBS
                self.observation_space = spaces.Dict(
                    {
                        "agent_pos": spaces.Box(-1000.0, 1000.0, shape=(4,), dtype=np.float64),
                        "environment_state": spaces.Box(
                            -1000.0, 1000.0, shape=(ENV_STATE_DIM,), dtype=np.float64
                        ),
                    }
                )

        def _format_raw_obs(self, raw_obs: Any) -> dict[str, Any]:
            if self.obs_type != STATE_OBS:
                return super()._format_raw_obs(raw_obs)
            import numpy as np

            raw = np.asarray(raw_obs, dtype=np.float64)
            if raw.shape != (ENV_STATE_DIM,):
                raise RuntimeError(
                    f"MetaWorld returned a {raw.shape} observation, the state mode expects ({ENV_STATE_DIM},): "
                    "this MetaWorld version is not the one the plugin was built for (metaworld 3.0.0)."
                )
            return {"agent_pos": raw[:4].copy(), "environment_state": raw.copy()}

        def _ensure_env(self) -> None:
            fresh = self._env is None
            super()._ensure_env()
            if fresh:
                apply_render_settings(self._env, self.render_settings)

    return ConfiguredMetaworldEnv


@EnvConfig.register_subclass(METAWORLD_FAST)
@dataclass
class MetaworldFastEnv(MetaworldEnvConfig):
    """LeRobot's ``metaworld`` env config plus the rendering and episode-length knobs of ``RenderSettings``."""

    image_size: int = 96
    shadows: bool = False
    multisampling: bool = False
    reflections: bool = False
    max_episode_steps: int = MAX_EPISODE_STEPS

    def __post_init__(self) -> None:
        """Validate the knobs and declare the observation features (the rendered size, or the state mode's)."""
        if self.obs_type not in OBS_TYPES:
            raise ValueError(
                f"metaworld_fast obs_type must be one of {list(OBS_TYPES)}, got {self.obs_type!r}: "
                f"{PIXELS_OBS} is LeRobot's image + agent_pos, {STATE_OBS} the image-free state mode."
            )
        settings = self.render_settings  # validates
        if self.obs_type == STATE_OBS:
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(4,))
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,))
            self.features_map["environment_state"] = OBS_ENV_STATE
            return
        super().__post_init__()
        shape = (settings.image_size, settings.image_size, 3)
        for key in ("top", "pixels/top"):
            if key in self.features:
                self.features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)

    @classmethod
    def from_render_settings(
        cls, task: str, settings: RenderSettings, obs_type: str = PIXELS_OBS
    ) -> MetaworldFastEnv:
        """Build the env config for ``task`` (as ``--env.task`` takes it) that renders with ``settings``."""
        if settings.image_size is None:
            raise ValueError("metaworld_fast needs an image_size; STOCK_RENDER is --env.type=metaworld")
        return cls(task=task, obs_type=obs_type, **settings.as_dict())

    @property
    def render_settings(self) -> RenderSettings:
        """The knobs as ``RenderSettings``."""
        return RenderSettings(**{f.name: getattr(self, f.name) for f in fields(RenderSettings)})

    def make_single_env(self, task: str) -> Any:
        """One configured wrapper env for ``task``."""
        return configured_env_class()(task=task, render_settings=self.render_settings, **self.gym_kwargs)

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """``{task: {0: vector env of n_envs configured envs}}`` for each task in ``task`` (comma-separated)."""
        import gymnasium as gym
        from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

        if not self.task:
            raise ValueError(
                "metaworld_fast needs --env.task (a task name, a comma-separated list or a group)"
            )
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        vec_cls: Any = gym.vector.SyncVectorEnv
        if use_async_envs and n_envs > 1:
            vec_cls = partial(gym.vector.AsyncVectorEnv, context=ASYNC_START_METHOD)
            preload_worker_modules()
        out: dict[str, dict[int, Any]] = {}
        for group in (t.strip() for t in self.task.split(",") if t.strip()):
            tasks = DIFFICULTY_TO_TASKS.get(group, [group])
            out[group] = {
                tid: vec_cls([lambda name=name: self.make_single_env(name) for _ in range(n_envs)])
                for tid, name in enumerate(tasks)
            }
        return out
