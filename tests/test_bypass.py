"""The bypass task: the expert succeeds on both routes, the average of the routes fails, LeRobot can run it."""

import numpy as np
import pytest
import torch

from benchmarks.common.route_demos import closed_loop, demo_chunks, neighbour_policies
from lerobot_policy_cfvla.bypass import BYPASS, TASK, BypassEnv, BypassEnvConfig, expert_action


def expert_episode(seed, side):
    env = BypassEnv()
    observation, _ = env.reset(seed=seed)
    for _ in range(env.max_episode_steps):
        observation, reward, terminated, truncated, info = env.step(
            expert_action(observation["agent_pos"], side)
        )
        if terminated or truncated:
            return info, reward
    raise AssertionError("the episode did not end")


@pytest.mark.parametrize("side", [-1, 1])
def test_expert_succeeds_on_its_route(side):
    for seed in range(10):
        info, reward = expert_episode(seed, side)
        assert info["is_success"] and not info["collided"] and reward == 1.0
        assert info["route"] == side


def _expert_chunk(env_seed, side, horizon):
    env = BypassEnv()
    observation, _ = env.reset(seed=env_seed)
    chunk = []
    for _ in range(horizon):
        action = expert_action(observation["agent_pos"], side)
        chunk.append(action)
        observation, *_ = env.step(action)
    return np.stack(chunk)


def test_the_average_of_two_expert_chunks_from_one_observation_fails():
    for seed in range(5):
        left, right = _expert_chunk(seed, -1, 10), _expert_chunk(seed, 1, 10)
        assert np.abs(left - right).max() > 0.5  # two distinct routes from the same observation
        env = BypassEnv()
        observation, _ = env.reset(seed=seed)
        info = {}
        for _ in range(env.max_episode_steps):  # execute the averaged chunk, then keep averaging closed loop
            position = observation["agent_pos"]
            action = (expert_action(position, -1) + expert_action(position, 1)) / 2
            observation, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert info["collided"] and not info["is_success"]


def test_observation_rendering_and_episode_limits():
    env = BypassEnv(image_size=24, max_episode_steps=5)
    observation, info = env.reset(seed=0)
    assert observation["pixels"].shape == (24, 24, 3) and observation["pixels"].dtype == np.uint8
    assert observation["agent_pos"].shape == (2,) and info == {
        "is_success": False,
        "collided": False,
        "route": 0,
    }
    first = observation["pixels"].copy()
    for _ in range(5):
        observation, _, terminated, truncated, _ = env.step(np.array([1.0, 0.0]))
    assert truncated and not terminated
    assert not np.array_equal(first, observation["pixels"])  # the agent moved in the image
    with pytest.raises(ValueError, match="image_size"):
        BypassEnv(image_size=4)


def test_registered_as_a_lerobot_env_type_and_runs_in_lerobots_vector_envs():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import close_envs, preprocess_observation

    assert EnvConfig.get_choice_class(BYPASS) is BypassEnvConfig
    config = BypassEnvConfig(image_size=16)
    assert config.features["pixels"].shape == (16, 16, 3)
    envs = make_env(config, n_envs=2)
    try:
        vec = envs["bypass"][0]
        observation, _ = vec.reset(seed=[0, 1])
        batch = preprocess_observation(observation)
        assert batch["observation.image"].shape == (2, 3, 16, 16)
        assert (
            batch["observation.state"].shape == (2, 2) and batch["observation.state"].dtype == torch.float32
        )
        assert list(vec.call("task_description")) == [TASK, TASK]
        assert vec.call("_max_episode_steps")[0] == 60
    finally:
        close_envs(envs)


def test_a_mean_of_the_demos_policy_collides_in_closed_loop_while_one_that_keeps_a_route_succeeds():
    """The task punishes averaging where a learnt policy would average: a nearest-neighbour regression.

    The conditional mean (the average chunk of the 100 nearest demo states) goes straight into the obstacle at
    the branch line; picking one of those neighbours' chunks (a sampler that keeps the modes) succeeds.
    """
    states, chunks = demo_chunks(BypassEnv, 100)

    policies = neighbour_policies(states, chunks, 100)
    mean = closed_loop(BypassEnv, policies["mean"])
    one = closed_loop(BypassEnv, policies["one"])
    assert mean.count("success") <= 0.25 * len(mean) and mean.count("collision") >= 0.75 * len(mean)
    assert one.count("success") >= 0.85 * len(one)
