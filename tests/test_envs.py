"""``--env.type=metaworld_fast``: LeRobot's MetaWorld wrapper with the render settings applied before rendering."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

from lerobot_policy_cfvla.envs import MetaworldFastEnv, RenderSettings

pytest.importorskip("metaworld")

TASK = "drawer-open-v3"


def test_registered_as_env_type():
    assert EnvConfig.get_choice_class("metaworld_fast") is MetaworldFastEnv
    cfg = MetaworldFastEnv(task=TASK, image_size=64)
    assert tuple(cfg.features["pixels/top"].shape) == (64, 64, 3)
    assert cfg.features_map == MetaworldEnvConfig().features_map


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"image_size": 4}, "image_size"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"max_episode_steps": 501}, "500"),
    ],
)
def test_invalid_settings_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RenderSettings(**kwargs)
    with pytest.raises(ValueError, match=message):
        MetaworldFastEnv(task=TASK, **kwargs)


def test_missing_task_is_an_error():
    with pytest.raises(ValueError, match=r"--env\.task"):
        MetaworldFastEnv(task="").create_envs(n_envs=1)


def test_fast_env_renders_small_without_shadows_and_caps_episodes():
    cfg = MetaworldFastEnv(task=TASK, image_size=64, max_episode_steps=7)
    envs = cfg.create_envs(n_envs=2)
    assert list(envs) == [TASK] and list(envs[TASK]) == [0]
    vec = envs[TASK][0]
    try:
        obs, _ = vec.reset(seed=[1000, 1001])
        assert obs["pixels"].shape == (2, 64, 64, 3) and obs["pixels"].dtype == np.uint8
        assert obs["pixels"].std() > 5  # a rendered scene, not a blank frame
        assert not np.array_equal(obs["pixels"][0], obs["pixels"][1])  # seeds place objects differently
        assert list(vec.call("_max_episode_steps")) == [7, 7]
        inner = vec.envs[0]._env
        assert inner.model.vis.quality.shadowsize == 0
        assert inner.model.vis.quality.offsamples == 0
        assert np.all(inner.model.mat_reflectance == 0)
        assert list(vec.call("task_description")) == [vec.envs[0].task_description] * 2
    finally:
        vec.close()


def test_stock_settings_leave_the_scene_as_lerobot_renders_it():
    fast = MetaworldFastEnv(task=TASK, image_size=96, shadows=True, multisampling=True, reflections=True)
    env = fast.make_single_env(TASK)
    try:
        obs, _ = env.reset(seed=1000)
        inner = env._env
        assert obs["pixels"].shape == (96, 96, 3)
        assert inner.model.vis.quality.shadowsize > 0 and inner.model.vis.quality.offsamples > 0
        assert env._max_episode_steps == 500
    finally:
        env.close()


def test_state_mode_returns_the_full_observation_and_renders_nothing():
    from lerobot.envs.utils import preprocess_observation

    from lerobot_policy_cfvla.envs import ENV_STATE_DIM, STATE_OBS

    cfg = MetaworldFastEnv(task=TASK, obs_type=STATE_OBS, max_episode_steps=5)
    assert set(cfg.features) == {"action", "agent_pos", "environment_state"}
    assert tuple(cfg.features["environment_state"].shape) == (ENV_STATE_DIM,)
    assert cfg.features_map["environment_state"] == "observation.environment_state"
    assert cfg.features_map["agent_pos"] == "observation.state"
    vec = cfg.create_envs(n_envs=2)[TASK][0]
    try:
        obs, _ = vec.reset(seed=[1000, 1001])
        assert set(obs) == {"agent_pos", "environment_state"}
        state = obs["environment_state"]
        assert state.shape == (2, ENV_STATE_DIM)
        np.testing.assert_array_equal(obs["agent_pos"], state[:, :4])
        assert not np.allclose(state[0, 4:7], state[1, 4:7])  # the seeds place the object differently
        assert np.abs(state[:, -3:]).sum() > 0  # the goal is observed, not zeroed
        assert not vec.envs[0]._env.mujoco_renderer._viewers  # no frame was rendered
        obs, *_ = vec.step(np.zeros((2, 4), dtype=np.float32))
        policy_obs = preprocess_observation(obs)
        assert set(policy_obs) == {"observation.state", "observation.environment_state"}
        assert policy_obs["observation.environment_state"].shape == (2, ENV_STATE_DIM)
    finally:
        vec.close()


def test_unknown_obs_type_is_rejected_with_the_choices():
    with pytest.raises(ValueError, match="environment_state_agent_pos"):
        MetaworldFastEnv(task=TASK, obs_type="state")
