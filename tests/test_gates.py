"""The gates task: the expert succeeds through every gate, averaging routes fails, LeRobot can run it."""

import json
from collections import Counter
from functools import partial

import numpy as np
import pytest

from benchmarks.common.route_demos import closed_loop, demo_chunks, neighbour_policies
from lerobot_policy_cfvla.gates import (
    CLOSED_PAIRS,
    GATES,
    GATES_TASK,
    LAYOUTS,
    GatesEnv,
    GatesEnvConfig,
    GatesGeometry,
    gates_expert_action,
    layout_of,
)


def run(env, policy, seed=0):
    """One episode of ``policy(position)``; its last ``info``."""
    observation, _ = env.reset(seed=seed)
    for _ in range(env.max_episode_steps):
        observation, _, terminated, truncated, info = env.step(policy(observation["agent_pos"]))
        if terminated or truncated:
            return info
    raise AssertionError("the episode did not end")


def test_gate_centres_and_the_route_of_a_crossing():
    g = GatesGeometry()
    assert [g.gate_x(r) for r in (-2, -1, 1, 2)] == [-0.75, -0.25, 0.25, 0.75]
    with pytest.raises(ValueError, match="route"):
        g.gate_x(0)
    with pytest.raises(ValueError, match="route"):
        g.gate_x(3)
    env = GatesEnv()
    assert [env.route_at(x) for x in (-0.9, -0.3, 0.1, 0.6)] == [-2, -1, 1, 2]
    assert env.collides(np.array([0.5, 0.1])) and not env.collides(np.array([0.25, 0.0]))


@pytest.mark.parametrize("route", [-2, -1, 1, 2])
def test_expert_succeeds_through_its_gate_with_and_without_noise(route):
    from lerobot_policy_cfvla.data.bypass_demos import rollout

    env = GatesEnv()
    info = run(env, lambda p: gates_expert_action(p, route))
    assert info["is_success"] and not info["collided"] and info["route"] == route
    rng = np.random.default_rng(0)
    for seed in range(10):
        frames, success = rollout(env, seed, route, 0.1, rng)  # the recorder's noisy expert
        assert success and env.route == route and len(frames) < env.max_episode_steps


@pytest.mark.parametrize("routes", [(-2, -1), (-1, 1), (1, 2), (-2, -1, 1, 2)])
def test_the_average_of_neighbouring_expert_routes_from_one_observation_fails(routes):
    env = GatesEnv()
    observation, _ = env.reset(seed=0)
    while (
        observation["agent_pos"][1] < env.geometry.branch_y - 1e-6
    ):  # up to the branch line: the routes part
        observation, *_ = env.step(gates_expert_action(observation["agent_pos"], 1))
    position = observation["agent_pos"]
    actions = [gates_expert_action(position, r) for r in routes]
    assert max(np.abs(a - b).max() for a in actions for b in actions) > 0.3  # distinct routes from one state
    info = run(env, lambda p: np.mean([gates_expert_action(p, r) for r in routes], axis=0))
    assert info["collided"] and not info["is_success"] and info["route"] == 0


def test_a_mean_policy_collides_and_one_neighbours_chunk_passes():
    """Nearest-neighbour regressions on the demos: the conditional mean (the average chunk of the 100 nearest
    demo states) hits a post; one of those neighbours' chunks (a sampler that keeps the modes) passes.

    A partial blend of two neighbours' chunks is not compared with the bypass task here: a 3:1 blend collided in
    10 against 5 of 40 episodes when this test was first written, but over 200 episodes it collided in 33 here and
    29 there (benchmarks/blend_probe.py, results/blend_probe.json): no difference."""
    states, chunks = demo_chunks(GatesEnv, 200)

    policies = neighbour_policies(states, chunks, 100)
    mean = closed_loop(GatesEnv, policies["mean"])
    one = closed_loop(GatesEnv, policies["one"])
    assert mean.count("collision") >= 0.75 * len(mean)
    assert one.count("success") >= 0.9 * len(one)


def test_registered_as_a_lerobot_env_type_and_runs_in_lerobots_vector_envs():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import close_envs, preprocess_observation

    assert EnvConfig.get_choice_class(GATES) is GatesEnvConfig
    config = GatesEnvConfig(image_size=16)
    assert config.type == GATES and config.max_episode_steps == 80
    envs = make_env(config, n_envs=2)
    try:
        vec = envs["gates"][0]
        observation, _ = vec.reset(seed=[0, 1])
        assert preprocess_observation(observation)["observation.image"].shape == (2, 3, 16, 16)
        assert list(vec.call("task_description")) == [GATES_TASK, GATES_TASK]
        assert isinstance(vec.envs[0], GatesEnv)
    finally:
        close_envs(envs)


def test_the_wall_is_drawn_and_posts_block_the_whole_width():
    env = GatesEnv(image_size=32)
    observation, _ = env.reset(seed=0)
    row = observation["pixels"][15]  # the pixel row just above y = 0
    grey = np.all(row == (120, 120, 120), axis=-1).astype(int)
    starts = np.flatnonzero(np.diff(np.concatenate([[0], grey])) == 1)
    assert len(starts) == 5 and grey[0] == grey[-1] == 1  # five posts, the outer two at the edges: four gaps
    # no way around the wall: the posts at x = +-1 reach the box's edges
    assert env.collides(np.array([-0.99, 0.0])) and env.collides(np.array([0.99, 0.0]))


def test_recorded_demos_use_every_gate_in_equal_numbers(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_cfvla.data.bypass_demos import main

    summary = main(["--task", "gates", "--episodes", "8", "--root", str(tmp_path / "demos")])
    assert summary.routes == {-2: 2, -1: 2, 1: 2, 2: 2} and (summary.left, summary.right) == (4, 4)
    dataset = LeRobotDataset("local/cfvla_gates_demos", root=tmp_path / "demos")  # the task's default repo id
    assert dataset.num_episodes == 8 and dataset.num_frames == summary.frames
    assert dataset[0]["task"] == GATES_TASK
    json.dumps(summary.as_dict())  # the runner's marker holds it


# --- closed gates (closure_prob > 0): losing the outer modes costs success ------------------------------------


def closing(closure_prob=2 / 3):
    return partial(GatesEnv, closure_prob=closure_prob)


def test_closure_draws_the_layouts_and_shows_them_in_the_state_and_the_image():
    env = GatesEnv(closure_prob=2 / 3)
    seen = Counter()
    for seed in range(300):
        observation, _ = env.reset(seed=seed)
        seen[env.layout] += 1
        assert layout_of(observation["environment_state"]) == env.layout
        assert env.open_routes == LAYOUTS[env.layout]
        row = observation["pixels"][15]  # the pixel row just above y = 0
        grey = np.all(row == (120, 120, 120), axis=-1).astype(int)
        assert np.count_nonzero(np.diff(grey) == 1) == len(env.open_routes)  # one gap per open gate
    assert set(seen) == set(LAYOUTS) and 70 <= seen["open"] <= 130  # a third open (100 expected)
    assert abs(seen["inner_closed"] - seen["outer_closed"]) <= 40
    # without closures nothing is drawn (the random stream is the task's: the pinned demos test below)
    plain = GatesEnv()
    plain.use_layout("inner_closed")
    observation, _ = plain.reset(seed=0)  # a reset opens every gate again
    assert "environment_state" not in observation and plain.layout == "open" and len(plain.obstacles()) == 5
    with pytest.raises(ValueError, match="closure_prob"):
        GatesEnv(closure_prob=1.5)


@pytest.mark.parametrize("layout", ["inner_closed", "outer_closed"])
def test_a_closed_gate_is_shut_and_the_expert_passes_the_open_ones(layout):
    env, seed = GatesEnv(closure_prob=1.0), 0
    while env.reset(seed=seed) and env.layout != layout:
        seed += 1
    g = env.geometry
    for route in env.routes:
        through_the_gap = [np.array([g.gate_x(route) + dx, 0.0]) for dx in np.linspace(-0.1, 0.1, 9)]
        closed = route not in env.open_routes
        assert all(env.collides(p) for p in through_the_gap) == closed
        if closed:
            with pytest.raises(ValueError, match="closed"):
                env.expert_action(np.array([0.0, -0.3]), route)
            # the unclosed task's expert heads for the shut gate and hits its plug
            info = run(env, lambda p, route=route: gates_expert_action(p, route), seed=seed)
            assert info["collided"] and not info["is_success"]
        else:
            info = run(env, lambda p, route=route: env.expert_action(p, route), seed=seed)
            assert info["is_success"] and info["route"] == route
    open_pair = env.open_routes  # their average hits the middle post (inner pair) or stalls below the wall
    info = run(env, lambda p: np.mean([env.expert_action(p, r) for r in open_pair], axis=0), seed=seed)
    assert not info["is_success"] and info["route"] == 0 and info["collided"] == (layout == "outer_closed")


def test_with_closed_gates_a_mean_policy_collides_and_one_that_keeps_the_modes_succeeds():
    """Nearest-neighbour regressions on demos with closures (neighbours share the layout): the mean of the
    neighbours' chunks collides; one neighbour's chunk passes in every layout, and so the demos tell the layouts
    apart."""
    states, chunks = demo_chunks(closing(), 240)

    policies = neighbour_policies(states, chunks, 60)
    mean = closed_loop(closing(), policies["mean"])
    one = closed_loop(closing(), policies["one"])
    assert mean.count("collision") >= 0.75 * len(mean)
    assert one.count("success") >= 0.9 * len(one)


def test_recorded_demos_with_closures_hold_the_gate_flags_and_balance_routes_per_layout(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_cfvla.data.bypass_demos import main

    argv = ["--task", "gates", "--closure-prob", "0.67", "--episodes", "12", "--root", str(tmp_path / "d")]
    summary = main(argv)
    assert sum(summary.layouts.values()) == 12 and set(summary.layouts) <= set(LAYOUTS)
    env = GatesEnv()
    dataset = LeRobotDataset("local/cfvla_gates_demos", root=tmp_path / "d")
    assert dataset.meta.features["observation.environment_state"]["names"] == [
        "gate_-2_open",
        "gate_-1_open",
        "gate_1_open",
        "gate_2_open",
    ]
    layouts, routes = Counter(), Counter()
    for episode in range(dataset.num_episodes):
        start = int(dataset.meta.episodes["dataset_from_index"][episode])
        end = int(dataset.meta.episodes["dataset_to_index"][episode])
        layout = layout_of(dataset[start]["observation.environment_state"].numpy())
        states = np.stack([dataset[i]["observation.state"].numpy() for i in range(start, end)])
        crossing = np.flatnonzero(states[:, 1] >= 0)[0]
        route = env.route_at(states[crossing, 0])
        assert route in LAYOUTS[layout]  # through an open gate
        layouts[layout] += 1
        routes[(layout, route)] += 1
    assert layouts == Counter(summary.layouts)
    for layout in layouts:  # balanced within each layout: its open gates' counts differ by at most one
        counts = [routes[(layout, r)] for r in LAYOUTS[layout]]
        assert max(counts) - min(counts) <= 1, routes
    with pytest.raises(SystemExit):
        main(["--closure-prob", "0.5", "--episodes", "2", "--root", str(tmp_path / "bypass")])


@pytest.mark.parametrize("pair", ["inner", "outer"])
def test_hidden_closures_are_neither_drawn_nor_flagged_yet_block_their_gates(pair):
    env = GatesEnv(closure_prob=0.5, closed_pair=pair, closure_hidden=True)
    shown = GatesEnv()
    seen = Counter()
    for seed in range(200):
        observation, _ = env.reset(seed=seed)
        seen[env.layout] += 1
        assert (
            "environment_state" not in observation and "environment_state" not in env.observation_space.spaces
        )
        assert np.array_equal(
            observation["pixels"], shown.reset(seed=seed)[0]["pixels"]
        )  # the open wall's image
    assert set(seen) == {"open", CLOSED_PAIRS[pair][0]} and 70 <= seen["open"] <= 130
    env.use_layout(CLOSED_PAIRS[pair][0])
    g = env.geometry
    for route in env.routes:
        closed = route not in env.open_routes
        assert env.collides(np.array([g.gate_x(route), 0.0])) == closed
        assert (abs(route) == 1) == closed if pair == "inner" else (abs(route) == 2) == closed
    with pytest.raises(ValueError, match="closure_prob > 0"):
        GatesEnv(closure_hidden=True)
    with pytest.raises(ValueError, match="closure_prob > 0"):  # a pair to shut, yet no gate ever closes
        GatesEnv(closed_pair=pair)
    with pytest.raises(ValueError, match="closed_pair"):
        GatesEnv(closure_prob=0.5, closed_pair="left")


def test_with_hidden_inner_closures_the_demos_gates_carry_the_experts_knowledge(tmp_path, capsys):
    """Recorded with the inner pair hidden-shut in half the episodes: no flags in the data, about 3 in 4 demos
    through an outer gate; a policy that draws its gate from the demos' gates passes about 7 in 8 episodes (the
    module docstring), one that draws from the inner gates only about 1 in 2."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_cfvla.data.bypass_demos import main

    argv = ["--task", "gates", "--closure-prob", "0.5", "--closed-pair", "inner", "--hide-closures"]
    summary = main([*argv, "--episodes", "40", "--root", str(tmp_path / "d")])
    assert set(summary.layouts) == {"open", "inner_closed"} and sum(summary.layouts.values()) == 40
    dataset = LeRobotDataset("local/cfvla_gates_demos", root=tmp_path / "d")
    assert "observation.environment_state" not in dataset.meta.features
    outer = (summary.routes[-2] + summary.routes[2]) / 40
    expected = (summary.layouts["open"] * 0.5 + summary.layouts["inner_closed"]) / 40
    assert abs(outer - expected) <= 0.05 and outer >= 0.6
    env, rng = GatesEnv(closure_prob=0.5, closed_pair="inner", closure_hidden=True), np.random.default_rng(0)
    demo_gates = [r for r, n in summary.routes.items() for _ in range(n)]

    def success_rate(gates):
        wins = 0
        for seed in range(200):
            route = int(rng.choice(gates))
            wins += run(env, lambda p, route=route: gates_expert_action(p, route), seed=seed)["is_success"]
        return wins / 200

    assert success_rate(demo_gates) >= 0.75 and success_rate([-1, 1]) <= 0.65
    for bad, flag in (
        (["--hide-closures"], "--hide-closures"),
        (["--closure-prob", "1.5"], "--closure-prob"),
    ):
        with pytest.raises(SystemExit):
            main(["--task", "gates", *bad, "--episodes", "2", "--root", str(tmp_path / "x")])
        assert flag in capsys.readouterr().err  # the error spells the flag as the command line does


def test_the_config_declares_the_gate_flags_and_lerobot_maps_them():
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import close_envs, env_to_policy_features, preprocess_observation

    assert "environment_state" not in GatesEnvConfig().features
    config = GatesEnvConfig(image_size=16, closure_prob=0.5)
    assert env_to_policy_features(config)["observation.environment_state"].shape == (4,)
    envs = make_env(config, n_envs=2)
    try:
        observation, _ = envs["gates"][0].reset(seed=[0, 1])
        assert preprocess_observation(observation)["observation.environment_state"].shape == (2, 4)
    finally:
        close_envs(envs)
    with pytest.raises(ValueError, match="closure_prob"):
        GatesEnvConfig(closure_prob=-0.1)
    hidden = GatesEnvConfig(closure_prob=0.5, closed_pair="outer", closure_hidden=True)
    assert "environment_state" not in hidden.features  # hidden closures: nothing for a policy to read
    assert hidden.gym_kwargs["closed_pair"] == "outer" and hidden.gym_kwargs["closure_hidden"] is True
    with pytest.raises(ValueError, match=r"--env\.closure_prob > 0"):
        GatesEnvConfig(closure_hidden=True)
    with pytest.raises(ValueError, match=r"--env\.closed_pair"):
        GatesEnvConfig(closure_prob=0.5, closed_pair="both")


def test_without_closures_the_recorded_episodes_are_the_ones_recorded_before_closures_existed():
    """The demos (and so every cached bypass / gates training) are unchanged by closed gates: a hash of the first
    8 noisy expert episodes of each task, pinned when closures were added (equal to the code before them)."""
    import hashlib

    from lerobot_policy_cfvla.bypass import BypassEnv
    from lerobot_policy_cfvla.data.bypass_demos import expert_episodes

    digests = {}
    for env_class in (BypassEnv, GatesEnv):
        digest = hashlib.sha256()
        for side, frames, _ in expert_episodes(env_class(), 8):
            digest.update(np.int64(side).tobytes())
            for observation, action in frames:
                digest.update(observation["pixels"].tobytes())
                digest.update(observation["agent_pos"].tobytes())
                digest.update(action.tobytes())
        digests[env_class.__name__] = digest.hexdigest()[:16]
    assert digests == {"BypassEnv": "a6c96924fee78ec8", "GatesEnv": "3854fdcdf8bda72f"}
