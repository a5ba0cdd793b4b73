"""The bypass tier: record the expert once, train each row with lerobot-train, evaluate with LeRobot's eval loop.

Training reuses the MetaWorld tier's ``lerobot-train`` runner (``sim.train.run_training``) and row settings
(``sim.rows``) through a ``SimProfile`` with the bypass budget; evaluation is LeRobot's ``eval_policy`` on the
``cfvla_bypass`` env (seeded as ``lerobot-eval`` seeds it), with the episode trajectories returned so that each
episode's outcome can be classified: success, collision with the obstacle, or time-out, and the route it took
(left / right of the obstacle, or neither). Every training and evaluation is cached like the other tiers.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.envs.utils import close_envs
from lerobot.scripts.lerobot_eval import eval_policy
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_policy_cfvla.bypass import BypassEnv, BypassEnvConfig, BypassGeometry
from lerobot_policy_cfvla.data.bypass_demos import record_bypass_demos
from lerobot_policy_cfvla.gates import CLOSURE_FIELDS, GatesEnvConfig, GatesGeometry, layout_of

from ..common.locks import exclusive
from ..common.results import ResultCache, RunSpec, config_key
from ..sim.dataset import REPO_ID
from ..sim.evaluate import prepare_evaluation
from ..sim.profile import SimProfile
from ..sim.rows import FINETUNE, SIM_ROWS_BY_ID, SimRow, finetune_rows, noise_scale_rows, policy_fields
from ..sim.runner import curve_steps as sim_curve_steps
from ..sim.train import (
    checkpoint_dir,
    fine_tuning_base,
    finetune_command,
    finished_training,
    run_training,
    store_training,
)
from .rollouts import split_episodes, write_union

# 3: the expert branches at a line below the obstacle (BypassGeometry.branch_y) from a fixed start, with
# balanced routes and, below the branch line, demo noise along the path only; version 1 branched at the start
# (from a jittered start), where a learnt mean policy (flow NFE 1) succeeded in 68% of episodes.
BENCH_VERSION = 3

# Rows of this tier only: flow NFE 1 returns the conditional mean of the actions (one Euler step from noise to
# E[a | o]), the policy a task that punishes averaging must fail; shortcut NFE 8 runs the shortcut checkpoint at
# its smallest step, the flow it learns by flow matching and distils; shortcut_f25 is the shortcut at
# Frans et al.'s share of flow-map rows (1/4 of each batch, against the plugin's default 1/2).
_SHORTCUT = {"method": "shortcut"}
_SHORTCUT_F25 = {"method": "shortcut", "shortcut_map_fraction": 0.25}
BYPASS_ROWS = {
    "flow1": SimRow(
        "flow1",
        "flow NFE 1 (same ckpt; the conditional mean)",
        {"method": "flow"},
        {"num_inference_steps": 1},
    ),
    "shortcut8": SimRow(
        "shortcut8", "shortcut (distil, own d_min), NFE 8 (its flow)", _SHORTCUT, {"num_inference_steps": 8}
    ),
    "shortcut_f25_2": SimRow(
        "shortcut_f25_2", "shortcut, map share 1/4, NFE 2", _SHORTCUT_F25, {"num_inference_steps": 2}
    ),
    "shortcut_f25_8": SimRow(
        "shortcut_f25_8",
        "shortcut, map share 1/4, NFE 8 (its flow)",
        _SHORTCUT_F25,
        {"num_inference_steps": 8},
    ),
}
# The plugin's flow -> shortcut recipe (sim.rows.finetune_rows) with this tier's budget: FINETUNE_STEPS more steps.
FINETUNE_STEPS = 500
BYPASS_ROWS.update({row.id: row for row in finetune_rows("shortcut_ft", (1, 2, 4), steps=FINETUNE_STEPS)})
# The same recipe three times as long (1500 steps, the flow row's own budget; LeRobot fits lite's schedule to the
# run: a warm-up of 1/60 of the steps, then a cosine decay to 3e-5 at the last step).
LONG_FINETUNE_STEPS = 1500
BYPASS_ROWS.update(
    {row.id: row for row in finetune_rows("shortcut_ftlong", (2, 4), steps=LONG_FINETUNE_STEPS)}
)
# The recipe with its flow-map rows on the NFE-2 steps only (shortcut_map_nfe=2: d = 1/2 at t = 1 and 1/2, the two
# steps NFE 2 takes, instead of a third of the rows on each of d = 1, 1/2, 1/4): half of each batch as before
# (ftnfe), and every row (ftnfeall: no flow-matching rows, the frozen teacher makes every target); ftnfeall1 learns
# the one step of NFE 1 the same way. 2026-12-23.
_NFE2_ONLY = {**FINETUNE, "shortcut_map_nfe": 2}
BYPASS_ROWS.update(
    {
        row.id: row
        for row in (
            *finetune_rows("shortcut_ftnfe", (2,), _NFE2_ONLY, FINETUNE_STEPS, ", NFE-2 steps only"),
            *finetune_rows(
                "shortcut_ftnfeall",
                (2,),
                {**_NFE2_ONLY, "shortcut_map_fraction": 1.0},
                FINETUNE_STEPS,
                ", NFE-2 steps only, every row",
            ),
            # the same for one step: d = 1 from t = 1 (one expert pass per chunk), with 16 teacher steps per target
            # so that the teacher's path from noise to action takes 16 steps, as it does for the two of NFE 2
            *finetune_rows(
                "shortcut_ftnfeall",
                (1,),
                {
                    **FINETUNE,
                    "num_inference_steps": 1,
                    "shortcut_map_nfe": 1,
                    "shortcut_map_fraction": 1.0,
                    "shortcut_teacher_steps": 16,
                },
                FINETUNE_STEPS,
                ", NFE-1 step only, every row, 16 teacher steps",
            ),
        )
    }
)


@dataclass(frozen=True)
class BypassRow(SimRow):
    """A row that may train on the demos plus ``rollout_episodes`` closed-loop episodes of the row ``rollouts_of``
    (same seed, its own checkpoint and sampling settings): on-policy data for a distilled student."""

    rollouts_of: str | None = None
    rollout_episodes: int = 0

    @property
    def train_id(self) -> str:
        data = f"+rollouts={self.rollouts_of}x{self.rollout_episodes}" if self.rollouts_of else ""
        return super().train_id + data


def rollout_source(row: SimRow) -> str | None:
    """The row whose closed-loop episodes ``row`` trains on besides the demos (``None``: the demos only)."""
    return row.rollouts_of if isinstance(row, BypassRow) else None


def on_policy(row: SimRow, row_id: str, source: str, episodes: int) -> BypassRow:
    """``row`` renamed ``row_id``, trained on the demos plus ``episodes`` closed-loop episodes of ``source``."""
    kept = {f.name: getattr(row, f.name) for f in fields(SimRow)}
    if "), NFE" not in row.label:
        raise ValueError(f"cannot name the on-policy data in the label {row.label!r}")
    label = row.label.replace("), NFE", f", demos + {episodes} episodes of {source}), NFE")
    return BypassRow(**(kept | {"id": row_id, "label": label}), rollouts_of=source, rollout_episodes=episodes)


# On-policy distillation (2026-12-23 lead: the distilled maps' error to the teacher grows 1.3-2x on the states
# their own rollouts visit, the teacher's 10 steps' does not): each NFE-only row again from flow10, on the demos
# plus ROLLOUT_EPISODES closed-loop episodes of that row's own checkpoint (env seeds and sampling noise from
# ROLLOUT_START_SEED, apart from the evaluation's), the same 500 steps, teacher and targets.
ROLLOUT_EPISODES = 100
ROLLOUT_START_SEED = 5000
# 2: each episode's final observation (no action taken there) dropped and the actions clipped as the env executes
# them; format 1 (2026-12-23, at cbe03c0) kept both as eval_policy returns them.
ROLLOUT_FORMAT = 2
BYPASS_ROWS.update(
    {
        f"shortcut_ftonpol{k}": on_policy(
            BYPASS_ROWS[f"shortcut_ftnfeall{k}"],
            f"shortcut_ftonpol{k}",
            f"shortcut_ftnfeall{k}",
            ROLLOUT_EPISODES,
        )
        for k in (1, 2)
    }
)

# An EMA of the weights (ema_decay; its warm-up makes the horizon ~150 steps at the end of 1500) on flow and on
# the shortcut from scratch; each checkpoint is also sampled with its trained weights (ema_decay=null at
# evaluation), so the average is compared with the weights it averages on one training.
EMA_DECAY = 0.999


def with_trained_weights(row: SimRow) -> SimRow:
    """``<id>_raw``: an EMA row's checkpoint sampled with its trained weights (``ema_decay=null`` at evaluation)."""
    return replace(
        row,
        id=f"{row.id}_raw",
        label=f"{row.label}, its trained weights",
        infer={**row.infer, "ema_decay": None},
    )


def ema_rows() -> dict[str, SimRow]:
    """``<prefix><k>_ema`` (sampled with the average) and ``<prefix><k>_ema_raw`` (its trained weights)."""
    rows = {}
    ema = {"ema_decay": EMA_DECAY}
    for prefix, label, train, nfes in (
        ("flow", "flow", {"method": "flow", **ema}, (10, 2)),
        ("shortcut", "shortcut (distil, own d_min)", {"method": "shortcut", **ema}, (2, 4)),
        # Frans et al.'s reference code computes the network's own targets with its EMA too
        (
            "shortcut_emat",
            "shortcut (distil, own d_min, targets from the EMA)",
            {"method": "shortcut", **ema, "shortcut_ema_targets": True},
            (2, 4),
        ),
    ):
        for k in nfes:
            name = f"{prefix}{k}_ema"
            rows[name] = SimRow(
                name, f"{label} + EMA {EMA_DECAY}, NFE {k}", train, {"num_inference_steps": k}
            )
            rows[f"{name}_raw"] = with_trained_weights(rows[name])
    return rows


EMA_ROWS = ema_rows()
# The flow -> shortcut recipe with the EMA throughout: flow10_ema's checkpoint fine-tuned (from its trained weights,
# its average as the teacher) with an EMA of its own; _raw samples the student's trained weights.
_FT_EMA_ROWS = finetune_rows(
    "shortcut_ft_ema",
    (2, 4),
    {**FINETUNE, "ema_decay": EMA_DECAY},
    FINETUNE_STEPS,
    ", EMA",
    base="flow10_ema",
)
for _row in _FT_EMA_ROWS:
    EMA_ROWS[_row.id], EMA_ROWS[f"{_row.id}_raw"] = _row, with_trained_weights(_row)
BYPASS_ROWS.update(EMA_ROWS)
# A sweep of the sampling temperature (sampling_noise_scale) on the flow and shortcut checkpoints above: smaller
# starting noise samples nearer each route's centre; 0 would run the sampler from the noise mean.
NOISE_SCALES = (0.25, 0.5, 0.75)
_NOISE_BASES = tuple(
    BYPASS_ROWS.get(i) or SIM_ROWS_BY_ID[i] for i in ("flow10", "flow2", "shortcut2", "shortcut_ft2")
)
_NOISE_SCALE_ROWS = noise_scale_rows(_NOISE_BASES, NOISE_SCALES)
NOISE_SCALE_ROW_IDS = tuple(row.id for row in _NOISE_SCALE_ROWS)
BYPASS_ROWS.update({row.id: row for row in _NOISE_SCALE_ROWS})
ROW_IDS = (
    "cf",
    "flow10",
    "flow2",
    "flow1",
    "mip",
    "shortcut1",
    "shortcut2",
    "shortcut4",
    "shortcut8",
    "shortcut_f25_2",
    "shortcut_f25_8",
    "shortcut_ft1",
    "shortcut_ft2",
    "shortcut_ft4",
    "shortcut_ftlong2",
    "shortcut_ftlong4",
    "shortcut_ftnfe2",
    "shortcut_ftnfeall2",
    "shortcut_ftnfeall1",
    "shortcut_ftonpol1",
    "shortcut_ftonpol2",
    "act",
    "diffusion",
    *NOISE_SCALE_ROW_IDS,
    *EMA_ROWS,
)

# The rows a profile runs when --rows is not given: the quick profile is a smoke run of the main rows' training
# paths (flow, cf, mip, the shortcut; 4 trainings), every other profile runs every row.
PROFILE_ROWS = {"quick": ("cf", "flow10", "flow2", "flow1", "mip", "shortcut2")}
# The gates task's rows (the task's own question: which samplers keep four close modes apart): the main
# rows, with the shortcut as the plugin's flow -> shortcut recipe (NFE 1 / 2 / 4) and its NFE-2 / NFE-1 maps.
GATES_ROW_IDS = (
    "cf",
    "flow10",
    "flow2",
    "flow1",
    "mip",
    "shortcut_ft1",
    "shortcut_ft2",
    "shortcut_ft4",
    "shortcut_ftnfeall2",
    "shortcut_ftnfeall1",
    "act",
    "diffusion",
)


CLOSURE_PROB = 2 / 3  # gates_closed: a third of the episodes each all open, inner pair shut, outer pair shut
# the tasks with closed gates (GatesEnv's closure settings): shown closures, either pair (a third of the
# episodes each all open, inner pair shut, outer pair shut); hidden closures of the inner pair in half the
# episodes, and its mirror, the outer pair (see gates.py)
CLOSED_TASKS: dict[str, dict[str, Any]] = {
    "gates_closed": {"closure_prob": CLOSURE_PROB, "closed_pair": "either", "closure_hidden": False},
    "gates_hidden_inner": {"closure_prob": 0.5, "closed_pair": "inner", "closure_hidden": True},
    "gates_hidden_outer": {"closure_prob": 0.5, "closed_pair": "outer", "closure_hidden": True},
}
TASK_NAMES = ("bypass", "gates", *CLOSED_TASKS)
# The hidden-closure tasks' rows: the issue's closed-loop rows (cf, flow NFE 10 and 2, mip, the shortcut at NFE 2,
# ACT, diffusion), flow NFE 1 (the conditional mean), and the shortcut both as the flow -> shortcut recipe and as
# its NFE-2 map; in the order of the committed tables (the samplers of one flow training first).
HIDDEN_ROW_IDS = (
    "flow10",
    "flow2",
    "flow1",
    "shortcut_ft2",
    "shortcut_ftnfeall2",
    "cf",
    "mip",
    "act",
    "diffusion",
)


def task_row_ids(task: str) -> tuple[str, ...]:
    """The rows a full-profile run of ``task`` runs when ``--rows`` is not given."""
    if CLOSED_TASKS.get(task, {}).get("closure_hidden"):
        return HIDDEN_ROW_IDS
    return GATES_ROW_IDS if task.startswith("gates") else ROW_IDS


@dataclass(frozen=True)
class BypassProfile:
    """Every setting (besides the row and the seed) that a bypass-tier result depends on."""

    seeds: tuple[int, ...]
    demos: int
    steps: int
    eval_episodes: int  # per training seed
    batch_size: int = 32
    chunk_size: int = 16
    n_action_steps: int = 8
    image_size: int = 32
    max_episode_steps: int = 60
    demo_noise_std: float = 0.1
    demo_seed: int = 0
    eval_start_seed: int = 1000
    eval_batch_size: int = 10
    task: str = "bypass"  # or "gates" (GatesEnv: four gates in a wall), or one of CLOSED_TASKS; see for_task
    # Learning curve: checkpoints saved every steps / curve_points steps, each evaluated on curve_eval_episodes
    # per seed (the profile's eval_episodes when None; the last checkpoint is the final evaluation).
    curve_points: int = 1
    curve_eval_episodes: int | None = None
    # CLOSED_TASKS: the share of episodes with a pair of gates closed, which pair, and whether the closures are
    # hidden (in the cache keys through geometry())
    closure_prob: float = 0.0
    closed_pair: str = "either"
    closure_hidden: bool = False

    def __post_init__(self) -> None:
        # on another task, closed gates would train and evaluate under the open task's cache keys
        shaped = self.closure_prob > 0 or self.closed_pair != "either" or self.closure_hidden
        if (self.task in CLOSED_TASKS) != shaped or (shaped and self.closure_prob == 0):
            raise ValueError(
                f"closures {self.closures()} on task {self.task!r}: closed gates are the tasks "
                f"{sorted(CLOSED_TASKS)} (for_task), and those need closure_prob > 0"
            )
        # a task's name is its kind of closure (gates_closed keys on closure_prob alone: another pair would share
        # its keys); closure_prob may vary (it is in every closed task's keys)
        kind = {k: v for k, v in CLOSED_TASKS.get(self.task, {}).items() if k != "closure_prob"}
        if any(getattr(self, k) != v for k, v in kind.items()):
            raise ValueError(
                f"task {self.task!r} closes gates with {kind}, not {self.closures()}: start from "
                f"for_task({self.task!r}), or pick the task with those closures ({sorted(CLOSED_TASKS)})"
            )

    def closures(self) -> dict[str, Any]:
        """The closure settings (``GatesEnv``'s keyword arguments)."""
        return {k: getattr(self, k) for k in CLOSURE_FIELDS}

    def for_task(self, task: str) -> BypassProfile:
        """This profile on ``task``. The gates task records twice the demos (four routes, so each route has as
        many demos as each of the bypass's two), allows 80 steps an episode (the env's default; its outer routes
        take ~41 steps without noise, up to ~55 with the demos'),
        evaluates 5x the episodes (100 per seed on the full profile: 300 per row, enough to separate 15 points;
        an episode costs milliseconds) and trains twice the steps with a learning curve of 6 checkpoints (2 on a
        smoke profile): at the bypass budget (1500 steps) flow NFE 10 still hit the posts between gates in ~50% of
        episodes, as often as NFE 2 and NFE 1 (2026-12-23, seeds 0-1, 20 episodes each). The tasks with closed
        gates record 3x the gates task's demos; the hidden ones evaluate 3x its episodes too (300 per seed), since
        there a row's gate choice moves its success by a fraction of its execution's."""
        if task == "bypass":
            return replace(self, task=task)
        if task == "gates":
            return replace(
                self,
                task=task,
                demos=2 * self.demos,
                max_episode_steps=GatesEnvConfig.max_episode_steps,
                eval_episodes=5 * self.eval_episodes,
                steps=2 * self.steps,
                curve_points=6 if self.steps >= 600 else 2,
            )
        if task in CLOSED_TASKS:
            # the gates task's budget, with 3x its demos (gates_closed: a third of them all open, about the gates
            # task's 50 per gate on the full profile, a third each with the inner or the outer pair shut)
            gates = self.for_task("gates")
            closures = CLOSED_TASKS[task]
            episodes = 3 * gates.eval_episodes if closures["closure_hidden"] else gates.eval_episodes
            return replace(gates, task=task, demos=3 * gates.demos, eval_episodes=episodes, **closures)
        raise ValueError(f"unknown task {task!r}; choose from {list(TASK_NAMES)}")

    @property
    def env_task(self) -> str:
        """The recorder's task (``bypass_demos --task``): the gates task with or without closed gates."""
        return "gates" if self.task in CLOSED_TASKS else self.task

    def geometry(self) -> dict[str, Any]:
        """The task's geometry as the cache keys hold it (the bypass task's as before the gates task existed)."""
        if self.task == "gates":
            return {"task": "gates", **asdict(GatesGeometry())}
        if self.task == "gates_closed":  # its keys as before hidden closures existed
            return {"task": self.task, **asdict(GatesGeometry()), "closure_prob": self.closure_prob}
        if self.task in CLOSED_TASKS:
            return {"task": self.task, **asdict(GatesGeometry()), **self.closures()}
        return asdict(BypassGeometry())

    def sim_profile(self) -> SimProfile:
        """The same budget as a ``SimProfile`` (what the shared lerobot-train runner and row settings read)."""
        return SimProfile(
            tasks=(self.task,),
            seeds=self.seeds,
            demos_per_task=self.demos,
            steps=self.steps,
            eval_episodes=self.eval_episodes,
            batch_size=self.batch_size,
            chunk_size=self.chunk_size,
            n_action_steps=self.n_action_steps,
            image_size=self.image_size,
            curve_points=self.curve_points,
            curve_eval_episodes=self.curve_eval_episodes,
        )

    def env_config(self) -> BypassEnvConfig:
        sizes = {"image_size": self.image_size, "max_episode_steps": self.max_episode_steps}
        if self.env_task == "gates":
            return GatesEnvConfig(**sizes, **self.closures())
        return BypassEnvConfig(**sizes)

    def key_settings(self) -> dict[str, Any]:
        """The settings a training depends on (the task is in ``geometry()``; evaluation episodes are not; a
        learning curve adds its checkpoints' spacing, ``save_freq``)."""
        skip = ("seeds", "eval_episodes", "task", "curve_points", "curve_eval_episodes", *self.closures())
        settings = {k: v for k, v in self.as_dict().items() if k not in skip}
        if self.curve_points > 1:
            settings["save_freq"] = self.steps // self.curve_points
        return settings

    def as_dict(self) -> dict:
        return asdict(self)


PROFILES = {
    "quick": BypassProfile(seeds=(0,), demos=40, steps=100, eval_episodes=10),
    "full": BypassProfile(seeds=(0, 1, 2), demos=100, steps=1500, eval_episodes=20),
}


# A smaller lite network than the MetaWorld tier's (the observation is a 2-d position and a 32-pixel image), so
# that every row can train long enough on 2 CPU cores: at the default sizes and 400 steps no row had learnt the
# task yet (flow NFE 10: 0 of 20, its loss still falling).
LITE_FIELDS = {"lite_dim": 96, "lite_encoder_layers": 1, "lite_expert_layers": 1}


def tier_row(row_id: str) -> SimRow:
    """A row of the tier: the MetaWorld tier's row with the tier's lite sizes; diffusion without its 84-pixel crop.

    Raises KeyError naming the row and the known ones when it is neither a bypass row nor a MetaWorld-tier row.
    """
    row = BYPASS_ROWS.get(row_id) or SIM_ROWS_BY_ID.get(row_id)
    if row is None:
        raise KeyError(
            f"unknown row {row_id!r}; choose from {list(ROW_IDS)} (or another MetaWorld-tier row id)"
        )
    if row.policy_type == "diffusion":
        return replace(row, train={**row.train, "crop_shape": None})
    if row.policy_type == "cfvla" and not row.init_from:  # a fine-tuning keeps its base checkpoint's sizes
        return replace(row, train={**LITE_FIELDS, **row.train})
    return row


def ensure_dataset(
    profile: BypassProfile, work_dir: Path, log: Callable[[str], None] = print
) -> tuple[Path, dict]:
    """Record the demos under ``work_dir`` unless a finished recording with these settings is there (under a file
    lock: a run started beside another on the same cache waits for its recording instead of deleting it)."""
    settings = {k: getattr(profile, k) for k in ("demos", "demo_seed", "demo_noise_std", "image_size")}
    settings["max_episode_steps"] = profile.max_episode_steps
    settings["geometry"] = profile.geometry()  # the expert's routes (branch line, waypoints) are in the key
    root = Path(work_dir) / "datasets" / f"{profile.task}-{config_key(settings)}"
    with exclusive(root, on_wait=log):
        return record_once(profile, root, settings)


def record_once(profile: BypassProfile, root: Path, settings: dict) -> tuple[Path, dict]:
    """``ensure_dataset``'s work, with its lock held: the finished recording at ``root``, or a new one."""
    marker = root / "cfvla_bench_dataset.json"
    if marker.is_file():
        return root, json.loads(marker.read_text())["summary"]
    if root.exists():
        shutil.rmtree(root)
    summary = record_bypass_demos(
        root,
        profile.demos,
        seed=profile.demo_seed,
        noise_std=profile.demo_noise_std,
        image_size=profile.image_size,
        max_episode_steps=profile.max_episode_steps,
        repo_id=REPO_ID,
        task=profile.env_task,
        **profile.closures(),
    ).as_dict()
    marker.write_text(json.dumps({"settings": settings, "summary": summary}, indent=1))
    return root, json.loads(json.dumps(summary))  # as a later run reads it from the marker (str route keys)


def classify(states: np.ndarray, success: bool, env: BypassEnv | None = None) -> dict[str, Any]:
    """An episode's outcome from its agent positions (T, 2): success / collision / time-out, and its route
    (``env.route_at`` where it first crossed ``env.crossing_y``, 0 if it never did; ``env`` defaults to the bypass
    task's)."""
    env = env or BypassEnv()
    line = env.crossing_y
    crossed = np.nonzero((states[:-1, 1] < line) & (states[1:, 1] >= line))[0]
    route = 0 if len(crossed) == 0 else env.route_at(states[crossed[0] + 1, 0])
    outcome = "success" if success else ("collision" if env.collides(states[-1]) else "timeout")
    return {"outcome": outcome, "route": route}


def evaluate(
    checkpoint: str | Path,
    overrides: dict[str, Any],
    profile: BypassProfile,
    keep_states: bool = False,
    keep_episode_data: bool = False,
) -> dict[str, Any]:
    """``eval_policy`` on the bypass env: successes and each episode's outcome and route, with closed gates its
    ``layout`` (drawn again by a reset with the episode's seed; and with
    ``keep_states`` its agent positions, ``states``: one (T, 2) array per episode; with ``keep_episode_data``
    eval_policy's episode data, ``episode_data``: {key: (N, ...) tensor}, every frame's observation as the policy's
    preprocessor takes it and the policy's actions)."""
    n_envs = min(profile.eval_batch_size, profile.eval_episodes)
    env_config = profile.env_config()
    envs, policy, pre, post, env_pre, env_post = prepare_evaluation(
        checkpoint, overrides, env_config, profile.eval_start_seed, n_envs, use_async=False
    )
    start = time.perf_counter()
    try:
        with torch.no_grad(), contextlib.redirect_stderr(io.StringIO()):
            info = eval_policy(
                env=envs[env_config.task][0],
                policy=policy,
                env_preprocessor=env_pre,
                env_postprocessor=env_post,
                preprocessor=pre,
                postprocessor=post,
                n_episodes=profile.eval_episodes,
                return_episode_data=True,
                start_seed=profile.eval_start_seed,
            )
    finally:
        close_envs(envs)
    episodes = info["episodes"]
    index = episodes["episode_index"].numpy()
    states = episodes["observation.state"].numpy()
    successes = [bool(e["success"]) for e in info["per_episode"]]
    per_episode = [states[index == i] for i in range(len(successes))]
    env = env_config.env_class(**env_config.gym_kwargs)
    # closed gates: each episode's layout, drawn again by a reset with its seed (its plugs are obstacles too),
    # and checked against its first frame's gate flags where the policy saw them
    flags = episodes[OBS_ENV_STATE].numpy() if OBS_ENV_STATE in episodes else None
    outcomes = []
    for i, (s, success) in enumerate(zip(per_episode, successes, strict=True)):
        layout = None
        if profile.closure_prob:
            seed = info["per_episode"][i]["seed"]
            if seed is None:
                raise RuntimeError(f"episode {i} has no env seed, so its layout of closed gates is unknown")
            env.reset(seed=seed)
            layout = env.layout
            flagged = None if flags is None else layout_of(flags[index == i][0])
            if flagged not in (None, layout):
                raise RuntimeError(
                    f"episode {i}: its seed draws the layout {layout!r} but its frames flag {flagged!r}; "
                    "eval_policy's seeds no longer match its episodes"
                )
        outcome = classify(s, success, env)
        # LeRobot keeps an episode's observations and its last one: an episode ends early only on success or
        # a collision, so an early "time-out" means the layout drawn again is not the one it met
        if outcome["outcome"] == "timeout" and len(s) <= profile.max_episode_steps:
            raise RuntimeError(
                f"episode {i} ended after {len(s) - 1} of {profile.max_episode_steps} steps without success, yet "
                f"collides with nothing in the layout {layout!r} its seed draws: its layout is not that one"
            )
        outcomes.append(outcome | ({} if layout is None else {"layout": layout}))
    result = {"successes": successes, "episodes": outcomes, "eval_seconds": time.perf_counter() - start}
    if keep_episode_data:
        result["episode_data"] = episodes
    return result | ({"states": per_episode} if keep_states else {})


def closed_loop_episodes(
    checkpoint: str | Path, overrides: dict[str, Any], profile: BypassProfile
) -> tuple[list[dict[str, np.ndarray]], dict[str, int]]:
    """``profile.eval_episodes`` closed-loop episodes of ``checkpoint`` (as ``split_episodes`` gives them) and
    their outcomes' counts."""
    result = evaluate(checkpoint, overrides, profile, keep_episode_data=True)
    outcomes = [e["outcome"] for e in result["episodes"]]
    counts = {f"rollout_{k}": outcomes.count(k) for k in ("success", "collision", "timeout")}
    return split_episodes(result["episode_data"], profile.eval_episodes), counts


def train_spec(row: SimRow, seed: int, profile: BypassProfile) -> RunSpec:
    config = {
        "bench_version": BENCH_VERSION,
        "profile": profile.key_settings(),
        "policy_type": row.policy_type,
        "fields": policy_fields(row, profile.sim_profile()),
        "geometry": profile.geometry(),
    }
    if row.init_from:  # a fine-tuning: the row's own fields on top of the base row's checkpoint
        base = train_spec(tier_row(row.init_from), seed, profile)
        config["fields"] = dict(row.train)
        config["init_from"], config["init_steps"] = base.key, row.train_steps(profile.steps)
        config["profile"].pop("save_freq", None)  # a fine-tuning saves its last checkpoint only
    if rollout_source(row):  # the demos plus closed-loop episodes of that row's evaluated checkpoint
        config["rollouts"] = rollout_settings(row, seed, profile)
    return RunSpec(group="train", row=row.train_id, seed=seed, config=config)


def rollout_settings(row: SimRow, seed: int, profile: BypassProfile) -> dict[str, Any]:
    """What a row's on-policy data depends on: the source row's training and sampling settings and the episodes
    recorded with it (not the profile's evaluation episodes: a wider evaluation reuses the training)."""
    source = tier_row(rollout_source(row))
    return {
        "of": train_spec(source, seed, profile).key,
        "infer": source.infer,
        "episodes": row.rollout_episodes,
        "start_seed": ROLLOUT_START_SEED,
        "format": ROLLOUT_FORMAT,
    }


def eval_spec(row: SimRow, seed: int, profile: BypassProfile) -> RunSpec:
    config = train_spec(row, seed, profile).config | {
        "eval_episodes": profile.eval_episodes,
        "infer": row.infer,
    }
    return RunSpec(group="eval", row=row.id, seed=seed, config=config)


def curve_spec(row: SimRow, seed: int, profile: BypassProfile, step: int) -> RunSpec:
    """Cache identity of one learning-curve evaluation: the checkpoint saved at ``step`` of the training."""
    config = eval_spec(row, seed, curve_profile(profile)).config | {"curve_step": step}
    return RunSpec(group="curve", row=row.id, seed=seed, config=config)


def curve_profile(profile: BypassProfile) -> BypassProfile:
    """The profile an intermediate checkpoint is evaluated with (``curve_eval_episodes`` per seed)."""
    return replace(profile, eval_episodes=profile.curve_eval_episodes or profile.eval_episodes)


def curve_steps(row: SimRow, profile: BypassProfile) -> tuple[int, ...]:
    """The learning-curve steps ``row`` is evaluated at before the last (the MetaWorld tier's rule, on this budget)."""
    return sim_curve_steps(row, profile.sim_profile())


def evaluations_of(cache: ResultCache, tspec: RunSpec, row_ids: list[str]) -> list[Path]:
    """The cached evaluations of the training ``tspec`` by the rows ``row_ids`` (final and learning-curve ones),
    at any number of episodes."""
    found, expected = [], json.loads(json.dumps(tspec.config, default=str))  # as the cache stores it
    for group, row_id in ((g, r) for g in ("eval", "curve") for r in row_ids):
        folder = cache.path(RunSpec(group=group, row=row_id, seed=tspec.seed, config={})).parent
        for path in sorted(folder.glob(f"seed{tspec.seed}-*.json")):
            config = json.loads(path.read_text()).get("config", {})
            if {
                k: v for k, v in config.items() if k not in ("eval_episodes", "infer", "curve_step")
            } == expected:
                found.append(path)
    return found


def run_bypass_benchmark(
    profile: BypassProfile,
    rows: list[SimRow],
    cache: ResultCache,
    work_dir: Path,
    train_fn=run_training,
    eval_fn=evaluate,
    log=print,
    provenance: dict[str, Any] | None = None,
    run_missing: bool = True,
    rollout_fn: Callable[..., tuple[list[dict[str, np.ndarray]], dict[str, int]]] | None = None,
) -> dict[str, Any]:
    """Train and evaluate what is missing; return the dataset summary, trainings and evaluations.

    ``run_missing=False`` only collects what is cached (a report of a partial run; nothing is trained).
    ``rollout_fn(checkpoint, overrides, profile)`` returns the closed-loop episodes an on-policy row trains on
    (``closed_loop_episodes`` unless given).
    """
    rollout_fn = rollout_fn or closed_loop_episodes
    provenance = provenance or {}
    dataset_root, summary = ensure_dataset(profile, work_dir, log)
    log(
        f"dataset {dataset_root}: {summary['episodes']} episodes ({summary['left']} left, {summary['right']} right; "
        f"per route {summary.get('routes')})"
    )
    groups: dict[str, list[SimRow]] = {}
    for row in rows:
        groups.setdefault(row.train_id, []).append(row)
    trainings, evaluations, curve = [], [], []

    def train(row: SimRow, seed: int, trained: dict | None) -> tuple[dict, bool]:
        """Train ``row`` from step 0 into its checkpoint folder; return (record, same as ``trained``).

        A retraining of a recorded training (its checkpoint gone or unfinished) that logs the record's losses on
        the same data is the same training: its evaluations stand, and so do its commit, time and training time.
        One that does not is another checkpoint: no cached evaluation of this training describes it (selected row
        or not), so they are deleted and the new training replaces the record.
        """
        tspec = train_spec(row, seed, profile)
        out_dir = Path(work_dir) / "checkpoints" / f"{profile.task}-{tspec.key}-seed{seed}"
        if trained is not None:
            shutil.rmtree(out_dir, ignore_errors=True)
        extra = {}
        data_root, data = training_data(row, seed)
        if row.init_from:
            base = base_training(row, seed, row.init_from, "fine-tunes")
            extra["command"] = finetune_command(
                row, profile.sim_profile(), data_root, out_dir, seed, base["result"]["checkpoint"]
            )
        again = "again " if trained is not None else ""
        log(f"training {row.train_id} seed {seed} {again}({row.train_steps(profile.steps)} steps)")
        result = train_fn(row, profile.sim_profile(), data_root, out_dir, seed, **extra)
        if data is not None:
            result["training_data"] = data
        same_data = trained is not None and trained["result"].get("training_data") == json.loads(
            json.dumps(data)
        )
        sharing = [r for r in ROW_IDS if tier_row(r).train_id == row.train_id]
        stale = partial(evaluations_of, cache, tspec, sharing)
        return store_training(cache, tspec, trained, result, stale, provenance, same_data)

    def base_training(row: SimRow, seed: int, base_id: str, role: str) -> dict:
        """The training record of the row ``row`` builds on, retrained from step 0 if its checkpoint is gone."""
        base_row = tier_row(base_id)
        base = cache.get(train_spec(base_row, seed, profile))
        evaluated = cache.get(eval_spec(base_row, seed, profile)) is not None
        retrain = partial(train, base_row, seed)
        return fine_tuning_base(row, seed, base, evaluated, profile.steps, base_row, retrain, role)

    def training_data(row: SimRow, seed: int) -> tuple[Path, dict | None]:
        """The dataset ``row`` trains on and what it holds: the demos (``None``), or for an on-policy row the
        demos plus its source's closed-loop episodes, recorded once (cached on disk with a marker naming the
        source training's losses: a source retrained with other losses records its episodes again)."""
        source_id = rollout_source(row)
        if not source_id:
            return dataset_root, None
        settings = rollout_settings(row, seed, profile)
        root = Path(work_dir) / "datasets" / f"{dataset_root.name}+rollouts-{config_key(settings)}-seed{seed}"
        with exclusive(root, on_wait=log):
            return rollout_data(row, seed, source_id, root, settings)

    def rollout_data(row: SimRow, seed: int, source_id: str, root: Path, settings: dict) -> tuple[Path, dict]:
        """``training_data``'s on-policy case, with its lock held."""
        marker = root / "cfvla_bench_dataset.json"
        saved = json.loads(marker.read_text()) if marker.is_file() else None
        if saved is not None and saved["summary"]["source_losses"] == source_losses(row, seed):
            return root, saved["summary"]
        record = base_training(row, seed, source_id, "trains on closed-loop episodes of")
        shutil.rmtree(root, ignore_errors=True)
        rollout_profile = replace(
            profile, eval_start_seed=ROLLOUT_START_SEED, eval_episodes=row.rollout_episodes
        )
        episodes, outcomes = rollout_fn(
            record["result"]["checkpoint"], tier_row(source_id).infer, rollout_profile
        )
        summary = write_union(dataset_root, episodes, root, profile.image_size) | outcomes
        summary["source_losses"] = record["result"]["logged_losses"]
        marker.write_text(json.dumps({"settings": settings, "summary": summary}))
        log(f"on-policy data for {row.id} seed {seed}: {summary}")
        return root, summary

    def source_losses(row: SimRow, seed: int) -> list | None:
        """The logged losses of the cached training whose episodes the on-policy ``row`` trains on."""
        record = cache.get(train_spec(tier_row(rollout_source(row)), seed, profile))
        return record and record["result"]["logged_losses"]

    def stale(row: SimRow, seed: int, trained: dict | None) -> bool:
        """An on-policy training made from episodes of a source training that has since been replaced."""
        if trained is None or not rollout_source(row):
            return False
        return trained["result"]["training_data"]["source_losses"] != source_losses(row, seed)

    def evaluate_curve_point(row: SimRow, seed: int, step: int, trained: dict) -> dict | None:
        """Evaluate the checkpoint ``trained`` saved at ``step`` and cache it; ``None`` (logged) when that checkpoint
        is not on disk while the final one is (a copy of the final checkpoint only)."""
        checkpoint = checkpoint_dir(Path(trained["result"]["checkpoint"]).parents[2], step, profile.steps)
        if not (checkpoint / "config.json").is_file():
            log(f"  {row.id:12s} seed {seed} at step {step}: no checkpoint at {checkpoint}; not evaluated")
            return None
        result = eval_fn(str(checkpoint), row.infer, curve_profile(profile))
        result["checkpoint"] = str(checkpoint)
        log(
            f"  {row.id:12s} seed {seed} at step {step}: {sum(result['successes'])}/{len(result['successes'])}"
        )
        return cache.put(curve_spec(row, seed, profile, step), result, **provenance)

    for seed in profile.seeds:
        for group in groups.values():
            tspec = train_spec(group[0], seed, profile)
            trained = cache.get(tspec)
            specs = [eval_spec(r, seed, profile) for r in group]
            specs += [curve_spec(r, seed, profile, step) for r in group for step in curve_steps(r, profile)]
            needed = run_missing and any(cache.get(spec) is None for spec in specs)
            redo = run_missing and stale(group[0], seed, trained)
            if redo or (needed and not finished_training(trained, group[0], profile.steps)):
                trained, _ = train(group[0], seed, trained)
            if trained is not None:
                trainings.append(trained)
            for row in group:
                espec = eval_spec(row, seed, profile)
                record = cache.get(espec)
                if record is None and not run_missing:
                    continue
                if record is None:
                    result = eval_fn(trained["result"]["checkpoint"], row.infer, profile)
                    result["checkpoint"] = trained["result"]["checkpoint"]
                    record = cache.put(espec, result, **provenance)
                    log(f"  {row.id:12s} seed {seed}: {sum(result['successes'])}/{len(result['successes'])}")
                evaluations.append(record)
            for row in group:  # the learning curve: the training's earlier checkpoints
                for step in curve_steps(row, profile):
                    record = cache.get(curve_spec(row, seed, profile, step))
                    if record is None and run_missing and trained is not None:
                        record = evaluate_curve_point(row, seed, step, trained)
                    if record is not None:
                        curve.append(record)
    return {"dataset": summary, "trainings": trainings, "evaluations": evaluations, "curve": curve}
