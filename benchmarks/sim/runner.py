"""Run the simulator tier: record the demos, then per training seed train each checkpoint and evaluate its rows.

Every finished training and evaluation is cached (``common.results.ResultCache``) under ``<out>/runs``, keyed
by everything it depends on; checkpoints live under ``<work>/checkpoints``. An interrupted run resumes at the
first unfinished item; seeds run one after another, so a partial run holds whole seeds.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

from ..common.results import ResultCache, RunSpec
from .dataset import dataset_settings, ensure_dataset
from .evaluate import evaluate
from .profile import SimProfile
from .rows import SIM_ROWS_BY_ID, SimRow, policy_fields
from .train import (
    checkpoint_dir,
    fine_tuning_base,
    finetune_command,
    finished_training,
    run_training,
    store_training,
)

BENCH_VERSION = 1  # bump when a code change changes what a training gives (retrains and re-evaluates all)
EVAL_VERSION = 2  # bump when a code change changes what an evaluation gives (re-evaluates, keeps trainings)
# 2: the policy's sampling noise is seeded as lerobot-eval seeds it (set_seed(--seed) before make_env)

TrainFn = Callable[..., dict]  # (row, profile, dataset_root, out_dir, seed[, command]) -> training record
EvalFn = Callable[[str, dict, SimProfile], dict]


TRAIN_SETTINGS = ("steps", "batch_size", "num_workers")
EVAL_SETTINGS = ("eval_episodes", "eval_batch_size", "eval_start_seed", "max_episode_steps", "image_size")


def train_spec(row: SimRow, seed: int, profile: SimProfile) -> RunSpec:
    """Cache identity of one training (shared by the rows with the same ``train_id``): data and budget."""
    training = {k: getattr(profile, k) for k in TRAIN_SETTINGS}
    if profile.curve_points > 1:  # the same weights at the end, plus the learning curve's checkpoints
        training["save_freq"] = profile.save_freq
    config = {
        "bench_version": BENCH_VERSION,
        "dataset": dataset_settings(profile),
        "training": training,
        "policy_type": row.policy_type,
        "fields": policy_fields(row, profile),
    }
    if row.init_from:  # a fine-tuning: the row's own fields on top of the base row's checkpoint
        base = train_spec(SIM_ROWS_BY_ID[row.init_from], seed, profile)
        config["fields"] = dict(row.train)
        config["init_from"], config["init_steps"] = base.key, row.train_steps(profile.steps)
        config["training"].pop("save_freq", None)  # a fine-tuning saves its last checkpoint only
    return RunSpec(group="train", row=row.train_id, seed=seed, config=config)


def curve_steps(row: SimRow, profile: SimProfile) -> tuple[int, ...]:
    """The learning-curve steps evaluated before the last (none for a fine-tuning, whose base row has them, or a
    row without a curve of its own)."""
    return () if row.init_from or not row.curve else profile.curve_steps[:-1]


def eval_spec(row: SimRow, seed: int, profile: SimProfile) -> RunSpec:
    """Cache identity of one evaluation: its training, the evaluation settings and the overrides."""
    settings = {k: getattr(profile, k) for k in EVAL_SETTINGS} | {"tasks": list(profile.evaluated_tasks)}
    config = train_spec(row, seed, profile).config | {
        "eval_version": EVAL_VERSION,
        "evaluation": settings,
        "infer": row.infer,
    }
    return RunSpec(group="eval", row=row.id, seed=seed, config=config)


def curve_spec(row: SimRow, seed: int, profile: SimProfile, step: int) -> RunSpec:
    """Cache identity of one learning-curve evaluation: the checkpoint saved at ``step`` of the training."""
    config = eval_spec(row, seed, profile).config | {
        "curve_step": step,
        "curve_eval_episodes": curve_profile(profile).eval_episodes,
    }
    return RunSpec(group="curve", row=row.id, seed=seed, config=config)


def curve_profile(profile: SimProfile) -> SimProfile:
    """The profile an intermediate checkpoint is evaluated with (``curve_eval_episodes`` per task)."""
    return replace(profile, eval_episodes=profile.curve_eval_episodes or profile.eval_episodes)


def checkpoint_root(work_dir: Path, spec: RunSpec) -> Path:
    """Where a training's ``lerobot-train`` output goes."""
    return Path(work_dir) / "checkpoints" / f"{spec.key}-seed{spec.seed}"


def run_sim_benchmark(
    profile: SimProfile,
    rows: Sequence[SimRow],
    cache: ResultCache,
    work_dir: Path,
    train_fn: TrainFn = run_training,
    eval_fn: EvalFn = evaluate,
    log: Callable[[str], None] = print,
    provenance: dict[str, Any] | None = None,
    progress: bool = True,
    run_missing: bool = True,
) -> dict[str, Any]:
    """Run what is missing; return ``{"dataset", "trainings", "evaluations"}`` (cached records, ordered).

    ``run_missing=False`` only collects what is cached (a report of a partial run; nothing is trained).
    """
    provenance = provenance or {}
    dataset_root, dataset_summary = ensure_dataset(profile, work_dir, progress=progress)
    log(f"dataset {dataset_root}: {dataset_summary['episodes']} episodes, {dataset_summary['frames']} frames")
    groups: dict[str, list[SimRow]] = {}
    for row in rows:
        groups.setdefault(row.train_id, []).append(row)
    jobs = [(seed, group) for seed in profile.seeds for group in groups.values()]

    def missing(seed: int, group: list[SimRow]) -> bool:
        specs = [eval_spec(r, seed, profile) for r in group]
        specs += [curve_spec(r, seed, profile, step) for r in group for step in curve_steps(r, profile)]
        return any(cache.get(spec) is None for spec in specs)

    def evaluate_once(spec: RunSpec, row: SimRow, checkpoint: str, prof: SimProfile, when: str) -> None:
        """Evaluate ``checkpoint`` as ``row`` with ``prof`` and cache it under ``spec``, unless it is cached."""
        if cache.get(spec) is not None:
            return
        result = eval_fn(checkpoint, row.infer, prof)
        result["checkpoint"] = checkpoint
        cache.put(spec, result, **provenance)
        rates = ", ".join(f"{t} {sum(s)}/{len(s)}" for t, s in result["tasks"].items())
        log(f"  {row.id:15s} seed {spec.seed}{when}: {rates} ({result['eval_seconds']:.0f} s)")

    def retrain_lost(row: SimRow, seed: int, record: dict) -> tuple[dict, bool]:
        """Retrain ``row``'s recorded training whose checkpoint is gone or unfinished; return (record, same).

        The cached evaluations were made on the original checkpoint, so the retraining starts from step 0 (a
        resumed run does not reproduce the uninterrupted weights) and must log the record's losses. If it does
        not (``same`` False), the evaluations of every row sharing the checkpoint are deleted and the new training
        replaces the record.
        """
        spec = train_spec(row, seed, profile)
        out_dir = checkpoint_root(work_dir, spec)
        shutil.rmtree(out_dir, ignore_errors=True)
        args = [row, profile, dataset_root, out_dir, seed]
        if row.init_from:
            args.append(finetune_command(*args, base_training(row, seed)["result"]["checkpoint"]))
        log(f"the {row.train_id} checkpoint of seed {seed} is gone or unfinished; retraining it")
        again = train_fn(*args)
        group = [r for r in SIM_ROWS_BY_ID.values() if r.train_id == row.train_id]

        def stale() -> list[Path]:
            specs = [eval_spec(r, seed, profile) for r in group]
            specs += [curve_spec(r, seed, profile, s) for r in group for s in curve_steps(r, profile)]
            return [cache.path(s) for s in specs]

        return store_training(cache, spec, record, again, stale, provenance)

    def base_training(row: SimRow, seed: int) -> dict:
        """The training record of ``row``'s base, retrained into its checkpoint folder if that is gone."""
        base_row = SIM_ROWS_BY_ID[row.init_from]
        base = cache.get(train_spec(base_row, seed, profile))
        evaluated = cache.get(eval_spec(base_row, seed, profile)) is not None
        retrain = partial(retrain_lost, base_row, seed)
        return fine_tuning_base(row, seed, base, evaluated, profile.steps, base_row, retrain, "fine-tunes")

    todo = [(s, g) for s, g in jobs if missing(s, g)]
    log(f"{len(jobs)} trainings, {len(jobs) - len(todo)} with every evaluation cached, {len(todo)} to run")
    if not run_missing:
        todo = []
    start = time.perf_counter()
    for done, (seed, group) in enumerate(todo, start=1):
        tspec = train_spec(group[0], seed, profile)
        trained = cache.get(tspec)
        row = group[0]
        if trained is None:
            args = [row, profile, dataset_root, checkpoint_root(work_dir, tspec), seed]
            if row.init_from:
                base = base_training(row, seed)
                args.append(finetune_command(*args, base["result"]["checkpoint"]))
            log(f"training {row.train_id} seed {seed} ({row.train_steps(profile.steps)} steps)")
            trained = cache.put(tspec, train_fn(*args), **provenance)
        elif not finished_training(
            trained, row, profile.steps
        ):  # evaluations missing, checkpoint lost: the same training again
            trained, _ = retrain_lost(row, seed, trained)
        final = trained["result"]["checkpoint"]
        for row in group:
            evaluate_once(eval_spec(row, seed, profile), row, final, profile, "")
        run_dir = Path(final).parents[2]
        for step in sorted({s for r in group for s in curve_steps(r, profile)}):
            checkpoint = str(checkpoint_dir(run_dir, step, profile.steps))
            for row in (r for r in group if step in curve_steps(r, profile)):
                spec = curve_spec(row, seed, profile, step)
                evaluate_once(spec, row, checkpoint, curve_profile(profile), f" at step {step}")
        elapsed = time.perf_counter() - start
        eta = elapsed / done * (len(todo) - done)
        log(f"[{done}/{len(todo)}] elapsed {elapsed / 60:.1f} min, ETA {eta / 60:.1f} min")
    trainings = [cache.get(train_spec(g[0], s, profile)) for s, g in jobs]
    evaluations = [cache.get(eval_spec(r, s, profile)) for s in profile.seeds for r in rows]
    curve = [
        cache.get(curve_spec(r, s, profile, step))
        for s in profile.seeds
        for r in rows
        for step in curve_steps(r, profile)
    ]
    return {
        "dataset": {"root": str(dataset_root), **dataset_summary},
        "trainings": [t for t in trainings if t is not None],
        "evaluations": [e for e in evaluations if e is not None],
        "curve": [c for c in curve if c is not None],
    }


def latency_checkpoints(evaluations: Sequence[dict], rows: Sequence[SimRow]) -> dict[str, tuple[str, dict]]:
    """``{row: (checkpoint, overrides)}`` from each row's lowest-seed evaluation whose checkpoint still exists."""
    out: dict[str, tuple[str, dict]] = {}
    by_id = {row.id: row for row in rows}
    for record in sorted(evaluations, key=lambda r: r["seed"]):
        checkpoint = record["result"]["checkpoint"]
        if record["row"] not in out and Path(checkpoint, "config.json").is_file():
            out[record["row"]] = (checkpoint, by_id[record["row"]].infer)
    return {row.id: out[row.id] for row in rows if row.id in out}
