"""What the simulator tier runs: tasks, data, training budget and evaluation, per profile."""

from __future__ import annotations

import multiprocessing
from dataclasses import asdict, dataclass, replace

from lerobot_policy_cfvla.envs import FAST_RENDER, PIXELS_OBS, STATE_OBS, RenderSettings


@dataclass(frozen=True)
class SimProfile:
    """Every setting (besides the row and the seed) that a simulator-tier result depends on."""

    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    demos_per_task: int
    steps: int
    eval_episodes: int  # per task and training seed
    batch_size: int = 32
    chunk_size: int = 20
    n_action_steps: int = 10
    eval_batch_size: int = 10  # envs stepped together (one batched policy call per step)
    eval_start_seed: int = 1000  # lerobot-eval's default --seed; demos use seeds from demo_seed upwards
    demo_seed: int = 0
    demo_noise_std: float = 0.1  # Gaussian noise on the expert's actions (the executed action is recorded)
    image_size: int = FAST_RENDER.image_size or 96
    max_episode_steps: int = 200  # the longest expert demo of these tasks is ~100 steps
    num_workers: int = 1
    latency_repeats: int = 30
    # PIXELS_OBS: the corner2 image + 4-dim state; STATE_OBS: no image, MetaWorld's full observation as
    # observation.environment_state (nothing rendered: the budget to train to convergence on a CPU).
    obs_type: str = PIXELS_OBS
    # Learning curve: checkpoints saved every steps / curve_points steps, each evaluated with
    # curve_eval_episodes per task and seed (the last one is the final evaluation, with eval_episodes).
    curve_points: int = 1
    curve_eval_episodes: int | None = None
    # The tasks evaluated, when not all of the trained ones (chosen by measurement, e.g. where flow NFE 10 is
    # neither at 0 nor at 100%); None: every task. Training is multi-task on ``tasks`` either way.
    eval_tasks: tuple[str, ...] | None = None
    # How the work runs, not what it gives (so not in the cache keys; tests check both claims):
    # lerobot-train's DataLoader workers are forked instead of LeRobot's default "spawn", which re-imports
    # LeRobot in each worker (~17 s per training here). The dataset holds images, not videos, so no
    # fork-unsafe decoder is involved, and the trained weights are bit-identical.
    dataloader_start_method: str = "fork"
    # The evaluation envs step in worker processes (gymnasium's AsyncVectorEnv, lerobot-eval's default) instead
    # of one after another in this process: the same episodes, ~35% less evaluation time on 2 cores.
    eval_async_envs: bool = True

    def __post_init__(self) -> None:
        """Reject settings that cannot run."""
        if not self.tasks or not self.seeds:
            raise ValueError("a profile needs at least one task and one seed")
        for name in ("demos_per_task", "steps", "eval_episodes", "batch_size", "eval_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        methods = multiprocessing.get_all_start_methods()  # what lerobot-train accepts on this platform
        if self.dataloader_start_method not in methods:
            raise ValueError(
                f"dataloader_start_method must be one of {methods}, got {self.dataloader_start_method!r}"
            )
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps must lie in [1, chunk_size], got {self.n_action_steps}")
        if self.obs_type not in (PIXELS_OBS, STATE_OBS):
            raise ValueError(f"obs_type must be {PIXELS_OBS!r} or {STATE_OBS!r}, got {self.obs_type!r}")
        if not 1 <= self.curve_points <= self.steps or self.steps % self.curve_points:
            raise ValueError(
                f"curve_points must divide steps ({self.steps}) and be >= 1, got {self.curve_points}"
            )
        if self.eval_tasks is not None and (not self.eval_tasks or set(self.eval_tasks) - set(self.tasks)):
            raise ValueError(
                f"eval_tasks must be a non-empty subset of tasks {self.tasks}, got {self.eval_tasks}"
            )
        if self.curve_eval_episodes is not None and self.curve_eval_episodes < 1:
            raise ValueError(f"curve_eval_episodes must be >= 1 or None, got {self.curve_eval_episodes}")

    @property
    def evaluated_tasks(self) -> tuple[str, ...]:
        """The tasks every evaluation runs: ``eval_tasks``, else every trained task."""
        return self.eval_tasks or self.tasks

    @property
    def curve_steps(self) -> tuple[int, ...]:
        """Training steps whose checkpoints are evaluated: every ``steps / curve_points``, ``steps`` last."""
        every = self.steps // self.curve_points
        return tuple(every * k for k in range(1, self.curve_points + 1))

    @property
    def save_freq(self) -> int:
        """``lerobot-train --save_freq``: the learning curve's spacing."""
        return self.steps // self.curve_points

    @property
    def eval_n_envs(self) -> int:
        """Envs per task stepped together: ``eval_batch_size``, at most ``eval_episodes`` (as lerobot-eval clamps)."""
        return min(self.eval_batch_size, self.eval_episodes)

    @property
    def render(self) -> RenderSettings:
        """The rendering used for the demos and for evaluation (identical by construction)."""
        return replace(FAST_RENDER, image_size=self.image_size, max_episode_steps=self.max_episode_steps)

    @property
    def phase1_steps(self) -> int:
        """cf's Phase I warm-up: the first third of the steps (the paper's K relative to its budget)."""
        return self.steps // 3

    def as_dict(self) -> dict:
        """JSON-serialisable settings (the render settings included)."""
        return asdict(self) | {"render": self.render.as_dict()}


# One easy, one medium and one hard MetaWorld task (LeRobot's difficulty groups); the expert solves all three.
TASKS = ("drawer-open-v3", "sweep-into-v3", "push-v3")

# State-mode candidates (MetaWorld's medium, hard and very hard groups) whose noisy expert succeeds (10/10 to
# 10/13 attempts at noise std 0.1, measured): the calibration run picks the converged tier's tasks among them.
STATE_CANDIDATE_TASKS = (
    "push-v3",
    "pick-place-v3",
    "assembly-v3",
    "bin-picking-v3",
    "hammer-v3",
    "basketball-v3",
    "shelf-place-v3",
    "peg-insert-side-v3",
)
# Chosen by the calibration (benchmarks/results/sim_state_calibration, 2026-12-16): the candidates where flow
# NFE 10 after 6000 steps (seed 0, 20 episodes each) lay between 25% and 85% success: push 80%, hammer 50%,
# basketball 30%, shelf-place 45%, peg-insert-side 75%. Dropped near the ceiling: pick-place 90%, bin-picking
# 90%, assembly 95% (flow NFE 2 reached 95-100% on them): no row could be shown above flow there. The policies
# still train on all eight.
STATE_EVAL_TASKS = ("push-v3", "hammer-v3", "basketball-v3", "shelf-place-v3", "peg-insert-side-v3")
_STATE = {
    "obs_type": STATE_OBS,
    "max_episode_steps": 300,  # the longest expert demos of these tasks average ~120 steps
    "num_workers": 0,  # no images to decode: loader workers only compete with the step for the 2 cores
    "eval_async_envs": False,  # nothing is rendered: a worker process per env costs more than the physics
}

PROFILES: dict[str, SimProfile] = {
    # A smoke run of the whole pipeline on the easy task, not a result: PROFILE_ROWS["quick"] (3 trainings, each
    # ~40 s of lerobot-train start-up plus ~0.5-0.8 s per step; 4.6 min measured from scratch); --rows runs others.
    "quick": SimProfile(tasks=TASKS[:1], seeds=(0,), demos_per_task=10, steps=50, eval_episodes=5),
    # About 2.2 hours on 2 CPU cores (measured: ~44 min per training seed, ~1 min of demos): 27 trainings of
    # 300 steps and 33 evaluations of 3 tasks x 10 episodes, i.e. 90 episodes per row (30 per task) over the
    # 3 seeds.
    "full": SimProfile(tasks=TASKS, seeds=(0, 1, 2), demos_per_task=25, steps=300, eval_episodes=10),
    # Which tasks and how many steps the converged state tier needs: flow's learning curve on every candidate
    # (one seed), read for the steps where flow NFE 10 stops improving and the tasks where it lands clearly
    # between 0 and 100%.
    "state_calibration": SimProfile(
        tasks=STATE_CANDIDATE_TASKS,
        seeds=(0,),
        demos_per_task=25,
        steps=6000,
        eval_episodes=20,
        curve_points=6,
        curve_eval_episodes=10,
        **_STATE,
    ),
    # The converged state tier: the calibration's data and budget (so its flow training is this tier's seed 0
    # flow), every row of PROFILE_ROWS["state"], 3 seeds, 20 episodes per task and seed at the end (60 per row
    # and task), 10 at each earlier checkpoint of the learning curve. Evaluated on STATE_EVAL_TASKS, from env seed
    # 2000: not the calibration's seeds (1000-1019), on which the tasks were chosen, so that the seed-0 flow
    # training, which the two share, is not scored on the episodes that selected the tasks.
    "state": SimProfile(
        tasks=STATE_CANDIDATE_TASKS,
        seeds=(0, 1, 2),
        demos_per_task=25,
        steps=6000,
        eval_episodes=20,
        curve_points=6,
        curve_eval_episodes=10,
        eval_tasks=STATE_EVAL_TASKS,
        eval_start_seed=2000,
        **_STATE,
    ),
    # A smoke run of the state pipeline (2 tasks, 100 steps): not a result.
    "state_quick": SimProfile(
        tasks=STATE_CANDIDATE_TASKS[:2],
        seeds=(0,),
        demos_per_task=5,
        steps=100,
        eval_episodes=5,
        curve_points=2,
        **_STATE,
    ),
}
