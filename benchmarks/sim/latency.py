"""Latency per row, measured side by side in one process on one real MetaWorld observation (batch 1).

- ``chunk_ms``: ``policy.reset()`` then ``policy.select_action`` on the preprocessed observation: the call that
  computes a whole action chunk (observation encoding plus sampling), for every policy type alike.
- ``sampling_ms`` (cfvla rows): the method's sampler alone (``method.sample`` on the cached context), the
  quantity of the paper's action-sampling latency; ``None`` for ACT and diffusion.

- ``nfe``: network evaluations per chunk: the method's count for cfvla rows, the DDIM steps for diffusion,
  1 for ACT.

Rows are interleaved over repeats so that machine noise hits them alike; the median is reported.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import close_envs, preprocess_observation

from lerobot_policy_cfvla import CFVLAPolicy

from .evaluate import env_config, load_policy
from .profile import SimProfile


def observation_batch(profile: SimProfile) -> dict[str, Any]:
    """The first observation of the first task's first eval episode, as the rollout builds it (unprocessed)."""
    env_cfg = env_config(profile, tasks=profile.tasks[:1])
    envs = make_env(env_cfg, n_envs=1)
    try:
        vec = next(iter(next(iter(envs.values())).values()))
        observation, _ = vec.reset(seed=[profile.eval_start_seed])
        batch = preprocess_observation(observation)
        batch["task"] = list(vec.call("task_description"))
    finally:
        close_envs(envs)
    return batch


@torch.no_grad()
def _chunk_seconds(policy: Any, batch: dict[str, Any]) -> float:
    policy.reset()
    start = time.perf_counter()
    policy.select_action(batch)
    return time.perf_counter() - start


@torch.no_grad()
def _sampling_seconds(policy: Any, batch: dict[str, Any]) -> float:
    backbone = policy.model.backbone
    context = backbone.encode(batch)
    noise = torch.randn(1, policy.config.chunk_size, policy.action_dim)
    start = time.perf_counter()
    policy.method.sample(backbone.expert(context), noise, policy.trained_steps)
    return time.perf_counter() - start


def measure_latency(
    checkpoints: dict[str, tuple[str, dict[str, Any]]], profile: SimProfile, repeats: int | None = None
) -> dict[str, dict[str, float | None]]:
    """``{row: {"chunk_ms", "sampling_ms"}}`` for ``{row: (checkpoint, overrides)}``."""
    repeats = repeats or profile.latency_repeats
    raw = observation_batch(profile)
    env_cfg = env_config(profile)
    loaded = {}
    for row, (checkpoint, overrides) in checkpoints.items():
        policy, pre, _ = load_policy(checkpoint, overrides, env_cfg)
        env_pre, _ = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
        batch = pre(env_pre(dict(raw)))
        loaded[row] = (policy, batch, isinstance(policy, CFVLAPolicy))
    chunk = {row: [] for row in loaded}
    sampling = {row: [] for row in loaded}
    for repeat in range(repeats + 1):  # the first pass warms up
        for row, (policy, batch, is_cfvla) in loaded.items():
            seconds = _chunk_seconds(policy, batch)
            if repeat:
                chunk[row].append(seconds)
            if is_cfvla:
                seconds = _sampling_seconds(policy, batch)
                if repeat:
                    sampling[row].append(seconds)
    return {
        row: {
            "nfe": network_evaluations(policy),
            "chunk_ms": 1e3 * statistics.median(chunk[row]),
            "sampling_ms": 1e3 * statistics.median(sampling[row]) if sampling[row] else None,
        }
        for row, (policy, _, _) in loaded.items()
    }


def network_evaluations(policy: Any) -> int:
    """Network evaluations per action chunk (see the module docstring)."""
    if isinstance(policy, CFVLAPolicy):
        return int(policy.method.num_evaluations(policy.trained_steps))
    steps = getattr(policy.config, "num_inference_steps", None)
    if steps is not None:
        return int(steps)
    return 1
