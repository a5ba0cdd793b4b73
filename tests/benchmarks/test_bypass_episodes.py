import numpy as np

from benchmarks.bypass.runner import classify
from benchmarks.bypass_episodes import describe


def test_a_time_out_that_flew_past_the_goal_is_told_from_a_collision():
    # up the left route, past the goal 0.15 to its side, then pinned at the top wall
    past = np.array([[0.0, -0.8], [-0.5, -0.1], [-0.5, 0.1], [-0.15, 0.8], [-0.15, 1.0], [-0.15, 1.0]])
    row = describe(past, classify(past, success=False))
    assert row["outcome"] == "timeout" and row["route"] == -1
    assert row["passed_goal_height"] and row["closest_to_goal"] == 0.15
    assert row["end"] == [-0.15, 1.0] and row["steps"] == 6
    crash = np.array([[0.0, -0.8], [0.0, -0.5], [0.05, -0.2]])
    row = describe(crash, classify(crash, success=False))
    assert row["outcome"] == "collision" and row["route"] == 0 and not row["passed_goal_height"]
    assert row["hit_x"] == 0.0  # the bypass task's one obstacle


def test_a_gates_collision_names_the_post_it_hit():
    from lerobot_policy_cfvla.gates import GatesEnv

    env = GatesEnv()
    between = np.array([[0.0, -0.8], [0.0, -0.35], [0.42, -0.1]])  # into the post between gates 1 and 2
    row = describe(between, classify(between, False, env), env)
    assert row["outcome"] == "collision" and row["hit_x"] == 0.5
    through = np.array([[0.0, -0.8], [0.25, -0.15], [0.25, 0.2], [0.0, 0.8]])
    assert "hit_x" not in describe(through, classify(through, True, env), env)


def test_a_collision_with_a_closed_gates_plug_names_the_plug():
    from lerobot_policy_cfvla.gates import GatesEnv

    env = GatesEnv(closure_prob=1.0)
    into_the_plug = np.array([[0.0, -0.8], [0.25, -0.3], [0.25, -0.12]])  # inner gate at x = 0.25
    env.use_layout("inner_closed")
    episode = classify(into_the_plug, False, env) | {"layout": "inner_closed"}
    env.use_layout("open")  # describe reads the layout from the record, whatever the env showed last
    row = describe(into_the_plug, episode, env)
    assert row["outcome"] == "collision" and row["hit_x"] == 0.25
