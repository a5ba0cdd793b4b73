"""What the simulator-tier runner tests share: a toy profile and ``run_sim_benchmark`` with counted real calls."""

from benchmarks.sim.evaluate import evaluate
from benchmarks.sim.profile import SimProfile
from benchmarks.sim.rows import SIM_ROWS_BY_ID
from benchmarks.sim.runner import run_sim_benchmark
from benchmarks.sim.train import run_training

TASK = "drawer-open-v3"
PROFILE = SimProfile(
    tasks=(TASK,),
    seeds=(0,),
    demos_per_task=1,
    steps=2,
    eval_episodes=2,
    batch_size=4,
    eval_batch_size=2,
    max_episode_steps=150,  # the expert needs ~90 steps on drawer-open, and demos obey the cap too
    image_size=48,
    num_workers=1,  # forked DataLoader worker (the profile default); one test trains with "spawn" to compare
    latency_repeats=2,
)
ROWS = [SIM_ROWS_BY_ID[r] for r in ("cf", "cf_nfe1", "diffusion")]


class Counting:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args):
        self.calls += 1
        return self.fn(*args)


def counted_run(profile, rows, cache, root, run_missing=True):
    """``run_sim_benchmark`` with the real training and evaluation, counting their calls."""
    train, evaluation = Counting(run_training), Counting(evaluate)
    outcome = run_sim_benchmark(
        profile,
        rows,
        cache,
        root / "work",
        train_fn=train,
        eval_fn=evaluation,
        log=lambda _: None,
        progress=False,
        run_missing=run_missing,
    )
    return outcome, train.calls, evaluation.calls
