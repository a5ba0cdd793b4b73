"""Evaluation through LeRobot's own eval loop (``lerobot_eval.eval_policy_all``), as ``lerobot-eval`` runs it.

The steps are ``lerobot-eval``'s (``eval_main``): ``set_seed(--seed)``, ``make_env``, ``make_policy`` from the
checkpoint with ``--policy.<field>`` overrides, the saved processors with the device override, the env's
processors, then ``eval_policy_all`` with fixed env seeds under ``torch.no_grad``. The policy's sampling noise
is seeded too, so the quoted command gives the same episodes. It runs in this process rather than as a
subprocess so that no videos are rendered (``lerobot-eval`` always renders up to 10) and no interpreter start
is paid per evaluation; the env is ``--env.type=metaworld_fast`` with the profile's render settings, the same
ones the demos were recorded with. The equivalent command is returned alongside for reference.
"""

from __future__ import annotations

import contextlib
import io
import time
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.envs.utils import close_envs
from lerobot.policies import make_policy, make_pre_post_processors
from lerobot.scripts.lerobot_eval import eval_policy_all
from lerobot.utils.random_utils import set_seed

from lerobot_policy_cfvla.envs import MetaworldFastEnv

from .profile import SimProfile
from .rows import cli_fields


def env_config(profile: SimProfile, tasks: tuple[str, ...] | None = None) -> MetaworldFastEnv:
    """The eval env: LeRobot's MetaWorld with the profile's render settings and episode cap."""
    return MetaworldFastEnv.from_render_settings(
        ",".join(tasks or profile.evaluated_tasks), profile.render, profile.obs_type
    )


def load_policy(
    checkpoint: str | Path, overrides: dict[str, Any], env_cfg: Any, ds_meta: Any = None
) -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)`` from a checkpoint with ``--policy.<field>`` overrides on CPU.

    Its features come from ``env_cfg`` or, for use on recorded data, from a dataset's ``ds_meta`` (one of them).
    """
    cli = [*cli_fields(overrides, prefix="--"), "--device=cpu"]
    policy_cfg = PreTrainedConfig.from_pretrained(str(checkpoint), cli_overrides=cli)
    policy_cfg.pretrained_path = Path(checkpoint)
    with contextlib.redirect_stdout(io.StringIO()):  # "Loading weights from local directory"
        policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg, ds_meta=ds_meta)
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=policy_cfg,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    return policy, pre, post


def eval_command(checkpoint: str | Path, overrides: dict[str, Any], profile: SimProfile, out_dir: str) -> str:
    """The ``lerobot-eval`` command that runs the same evaluation (and also writes videos)."""
    env = env_config(profile)
    parts = [
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        *cli_fields(overrides),
        "--policy.device=cpu",
        "--env.type=metaworld_fast",
        f"--env.task={env.task}",
        f"--env.image_size={env.image_size}",
        f"--env.max_episode_steps={env.max_episode_steps}",
        f"--env.obs_type={env.obs_type}",
        f"--eval.n_episodes={profile.eval_episodes}",
        f"--eval.batch_size={profile.eval_n_envs}",
        f"--eval.use_async_envs={str(profile.eval_async_envs).lower()}",
        f"--seed={profile.eval_start_seed}",
        f"--output_dir={out_dir}",
    ]
    return " ".join(parts)


def prepare_evaluation(
    checkpoint: str | Path, overrides: dict[str, Any], env_cfg: Any, seed: int, n_envs: int, use_async: bool
) -> tuple:
    """``lerobot-eval``'s set-up in its order: seed, envs, policy and processors, env processors."""
    set_seed(seed)
    envs = make_env(env_cfg, n_envs=n_envs, use_async_envs=use_async)
    policy, pre, post = load_policy(checkpoint, overrides, env_cfg)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    return envs, policy, pre, post, env_pre, env_post


def evaluate(checkpoint: str | Path, overrides: dict[str, Any], profile: SimProfile) -> dict[str, Any]:
    """Every task's episodes: ``{"tasks": {task: [success, ...]}, "sum_rewards": {task: [...]}, "eval_seconds"}``.

    Seeded, envs made, then the policy, in ``eval_main``'s order, so the random state each sees is the same.
    """
    env_cfg = env_config(profile)
    envs, policy, pre, post, env_pre, env_post = prepare_evaluation(
        checkpoint, overrides, env_cfg, profile.eval_start_seed, profile.eval_n_envs, profile.eval_async_envs
    )
    start = time.perf_counter()
    try:
        with torch.no_grad():
            info = eval_policy_all(
                envs=envs,
                policy=policy,
                env_preprocessor=env_pre,
                env_postprocessor=env_post,
                preprocessor=pre,
                postprocessor=post,
                n_episodes=profile.eval_episodes,
                max_episodes_rendered=0,
                videos_dir=None,
                return_episode_data=False,
                start_seed=profile.eval_start_seed,
                max_parallel_tasks=1,
            )
    finally:
        close_envs(envs)
    metrics = {entry["task_group"]: entry["metrics"] for entry in info["per_task"]}
    missing = [t for t in profile.evaluated_tasks if t not in metrics]
    if missing:
        raise RuntimeError(f"eval_policy_all returned no episodes for tasks {missing}")
    return {
        "tasks": {t: [bool(s) for s in metrics[t]["successes"]] for t in profile.evaluated_tasks},
        "sum_rewards": {t: [float(r) for r in metrics[t]["sum_rewards"]] for t in profile.evaluated_tasks},
        "eval_seconds": time.perf_counter() - start,
    }
