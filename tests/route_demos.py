"""Noisy expert demos and a closed-loop runner for the route tasks (bypass, gates), shared by their tests."""

import numpy as np

from lerobot_policy_cfvla.bypass import BypassEnv
from lerobot_policy_cfvla.data.bypass_demos import expert_episodes


def demo_chunks(
    env_class: type[BypassEnv], episodes: int, horizon: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """States and the next ``horizon`` executed actions of noisy expert demos (balanced routes, as recorded)."""
    env, states, chunks, kept = env_class(), [], [], dict.fromkeys(env_class.routes, 0)
    for side, frames, _ in expert_episodes(env, episodes):
        kept[side] += 1
        actions = np.stack([a for _, a in frames] + [frames[-1][1]] * horizon)
        for i, (observation, _) in enumerate(frames):
            states.append(observation["agent_pos"])
            chunks.append(actions[i : i + horizon])
    assert len(set(kept.values())) == 1  # the recorder keeps the routes balanced
    return np.stack(states), np.stack(chunks)


def closed_loop(env_class: type[BypassEnv], policy, episodes: int = 40, n_action_steps: int = 8) -> list[str]:
    """Each episode's outcome (success / collision / timeout) when ``policy(position, rng)`` returns chunks of
    which the first ``n_action_steps`` actions are executed."""
    outcomes = []
    for seed in range(1000, 1000 + episodes):
        env, rng = env_class(), np.random.default_rng(seed)
        observation, _ = env.reset(seed=seed)
        for t in range(env.max_episode_steps):
            if t % n_action_steps == 0:
                chunk = policy(observation["agent_pos"], rng)
            observation, _, terminated, truncated, info = env.step(chunk[t % n_action_steps])
            if terminated or truncated:
                break
        outcomes.append("success" if info["is_success"] else "collision" if info["collided"] else "timeout")
    return outcomes
