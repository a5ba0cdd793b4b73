"""Noisy expert demos and a closed-loop runner for the route tasks (bypass, gates): their tests and the blend probe."""

from collections import Counter
from collections.abc import Callable

import numpy as np

from lerobot_policy_cfvla.bypass import BypassEnv
from lerobot_policy_cfvla.data.bypass_demos import expert_episodes


def features(observation: dict[str, np.ndarray]) -> np.ndarray:
    """What a nearest-neighbour policy compares: the position, and the gates' open flags (x10, so that neighbours
    share the layout) when the task closes gates."""
    flags = observation.get("environment_state")
    return (
        observation["agent_pos"] if flags is None else np.concatenate([observation["agent_pos"], 10 * flags])
    )


def demo_chunks(
    make_env: Callable[[], BypassEnv], episodes: int, horizon: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """``features`` and the next ``horizon`` executed actions of noisy expert demos (balanced routes, as
    recorded); ``make_env`` is an env class or any callable that returns an env."""
    env, states, chunks, kept = make_env(), [], [], Counter()
    for side, frames, _ in expert_episodes(env, episodes):
        kept[(tuple(features(frames[0][0])[2:]), side)] += 1
        actions = np.stack([a for _, a in frames] + [frames[-1][1]] * horizon)
        for i, (observation, _) in enumerate(frames):
            states.append(features(observation))
            chunks.append(actions[i : i + horizon])
    layouts = {layout for layout, _ in kept}
    for layout in layouts:  # the recorder keeps the routes balanced in each layout: each open route, taken
        open_routes = [r for r, flag in zip(env.routes, layout or [1] * len(env.routes), strict=True) if flag]
        counts = [kept.get((layout, r), 0) for r in open_routes]
        assert min(counts) > 0 and max(counts) - min(counts) <= (0 if len(layouts) == 1 else 1), kept
    return np.stack(states), np.stack(chunks)


def closed_loop(
    make_env: Callable[[], BypassEnv], policy, episodes: int = 40, n_action_steps: int = 8
) -> list[str]:
    """Each episode's outcome (success / collision / timeout) when ``policy(features, rng)`` returns chunks of
    which the first ``n_action_steps`` actions are executed."""
    outcomes = []
    for seed in range(1000, 1000 + episodes):
        env, rng = make_env(), np.random.default_rng(seed)
        observation, _ = env.reset(seed=seed)
        for t in range(env.max_episode_steps):
            if t % n_action_steps == 0:
                chunk = policy(features(observation), rng)
            observation, _, terminated, truncated, info = env.step(chunk[t % n_action_steps])
            if terminated or truncated:
                break
        outcomes.append("success" if info["is_success"] else "collision" if info["collided"] else "timeout")
    return outcomes


def neighbour_policies(
    states: np.ndarray, chunks: np.ndarray, neighbours: int = 100, blend_weights: tuple[float, ...] = ()
) -> dict[str, Callable]:
    """Nearest-neighbour policies ``policy(features, rng) -> chunk`` on demo ``chunks``, by name: ``mean`` (the
    average of the ``neighbours`` nearest demo states' chunks, what an averaging sampler returns), ``one`` (one of
    them: a sampler that keeps the modes) and ``blend_<w>`` (w x one + (1 - w) x another, drawn anew per chunk)."""

    def nearest(position: np.ndarray) -> np.ndarray:
        return np.argsort(np.linalg.norm(states - position, axis=1))[:neighbours]

    def blend(weight: float) -> Callable:
        def policy(position, rng):
            first, second = rng.choice(nearest(position), size=2, replace=False)
            return weight * chunks[first] + (1 - weight) * chunks[second]

        return policy

    named = {
        "mean": lambda p, rng: chunks[nearest(p)].mean(0),
        "one": lambda p, rng: chunks[rng.choice(nearest(p))],
    }
    return named | {f"blend_{w:g}": blend(w) for w in blend_weights}
