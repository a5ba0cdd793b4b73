"""MetaWorld simulator tier of the CF-VLA benchmark: success and latency of every row on LeRobot's MetaWorld.

    python benchmarks/sim_tier.py --profile quick   # ~4 min on 2 CPU cores: a smoke run, not a result
    python benchmarks/sim_tier.py --profile full    # ~2.2 h on 2 CPU cores

Records scripted-expert demos of the profile's tasks (the plugin's recorder, ``--env.type=metaworld_fast``
rendering), trains every row with ``lerobot-train`` (cfvla lite rows of the paper's tables, LeRobot's ACT and
diffusion on the same data and step budget) for each training seed, evaluates each through LeRobot's eval
loop on fixed seeds, then measures every row's latency side by side in this process. Trainings and
evaluations are cached under ``<out>/runs`` (checkpoints under ``--work-dir``): an interrupted run resumes,
and a rerun only re-measures latency and rewrites ``sim_results.json``, ``sim_table.md`` and the PNGs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import torch

if "--no-progress" in sys.argv:  # tqdm reads this when LeRobot's eval module is imported, below
    os.environ["TQDM_DISABLE"] = "1"

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common.pairs import pair_verdicts, pairs_table  # noqa: E402
from benchmarks.common.results import ResultCache, run_metadata  # noqa: E402
from benchmarks.common.rows import FLOW_TEACHER  # noqa: E402
from benchmarks.sim.evaluate import eval_command  # noqa: E402
from benchmarks.sim.latency import measure_latency  # noqa: E402
from benchmarks.sim.profile import PROFILES, SimProfile  # noqa: E402
from benchmarks.sim.report import (  # noqa: E402
    aggregate_sim,
    curve_table,
    learning_curves,
    markdown_table,
    plot_learning_curves,
    plot_success_per_task,
    plot_success_vs_latency,
)
from benchmarks.sim.rows import (  # noqa: E402
    PROFILE_ROWS,
    SIM_ROWS,
    SIM_ROWS_BY_ID,
    SimRow,
    cli_fields,
    policy_fields,
)
from benchmarks.sim.runner import latency_checkpoints, run_sim_benchmark  # noqa: E402
from lerobot_policy_cfvla.envs import STATE_OBS  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument(
        "--out", type=Path, default=None, help="results folder (default benchmarks/results/sim_<profile>)"
    )
    parser.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help="datasets and checkpoints (default ~/.cache/lerobot_policy_cfvla/bench; not committed)",
    )
    parser.add_argument(
        "--rows", type=str, default=None, help=f"comma-separated row ids of {list(SIM_ROWS_BY_ID)}"
    )
    parser.add_argument("--seeds", type=str, default=None, help="comma-separated training seeds (overrides)")
    parser.add_argument("--tasks", type=str, default=None, help="comma-separated MetaWorld tasks (overrides)")
    parser.add_argument("--steps", type=int, default=None, help="training steps (overrides)")
    parser.add_argument(
        "--eval-episodes", type=int, default=None, help="episodes per task and seed (overrides)"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch threads for evaluation and latency")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="train and evaluate nothing: report the cached runs (re-measuring latency)",
    )
    parser.add_argument(
        "--no-latency",
        action="store_true",
        help="measure no latency (its columns stay empty): for a report while other work shares the cores",
    )
    return parser.parse_args(argv)


def select(args: argparse.Namespace) -> tuple[SimProfile, list[SimRow]]:
    """The profile with the command line's overrides, and the selected rows."""
    profile = PROFILES[args.profile]
    overrides = {}
    if args.seeds:
        overrides["seeds"] = tuple(int(s) for s in args.seeds.split(","))
    if args.tasks:
        overrides["tasks"] = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if args.steps:
        overrides["steps"] = args.steps
    if args.eval_episodes:
        overrides["eval_episodes"] = args.eval_episodes
    profile = replace(profile, **overrides)
    # Profiles without a row list run every row but the fine-tunings (which the state tier added later).
    default = PROFILE_ROWS.get(args.profile, [row.id for row in SIM_ROWS if not row.init_from])
    ids = list(default) if not args.rows else [r.strip() for r in args.rows.split(",")]
    unknown = [r for r in ids if r not in SIM_ROWS_BY_ID]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {list(SIM_ROWS_BY_ID)}")
    return profile, [SIM_ROWS_BY_ID[r] for r in ids]


def row_training(row: SimRow, profile: SimProfile) -> str:
    """How ``row`` trains: its ``--policy.*`` fields, or for a fine-tuning the ``--policy.path`` run on its base."""
    if not row.init_from:
        return f"--policy.type={row.policy_type} {' '.join(cli_fields(policy_fields(row, profile)))}"
    base = f"<the {row.init_from} row's checkpoint of the same seed>"
    fields = {k: (base if v == FLOW_TEACHER else v) for k, v in row.train.items()}
    return f"--policy.path={base} {' '.join(cli_fields(fields))} --steps={row.train_steps(profile.steps)}"


def write_report(
    out: Path,
    name: str,
    profile: SimProfile,
    rows: list[SimRow],
    outcome: dict,
    latency: dict,
    meta: dict,
    seconds: float,
) -> list[dict]:
    """Write sim_results.json, sim_table.md and the PNGs; return the aggregated entries."""
    complete = [
        s
        for s in profile.seeds
        if all(any(e["row"] == r.id and e["seed"] == s for e in outcome["evaluations"]) for r in rows)
    ]
    # The table, curves and pairs use every finished run: each row names its seeds, and each pair is compared on
    # the seeds both of its rows ran (pairs.py). A second table puts every row on the seeds all rows finished.
    entries = aggregate_sim(outcome["evaluations"], rows, profile.evaluated_tasks, latency)
    same_seeds = [e for e in outcome["evaluations"] if e["seed"] in complete]
    final_steps = {r.id: profile.steps + (r.train_steps(profile.steps) if r.init_from else 0) for r in rows}
    curves = learning_curves(
        outcome["evaluations"], outcome.get("curve", []), rows, profile.evaluated_tasks, final_steps
    )
    example = outcome["evaluations"][0]["result"]["checkpoint"] if outcome["evaluations"] else "<checkpoint>"
    results = {
        "tier": "metaworld",
        "profile": name,
        "settings": profile.as_dict(),
        "meta": meta,
        "wall_seconds": seconds,
        "seeds_complete": complete,
        "aggregate_over": "all finished runs",
        "dataset": outcome["dataset"],
        "rows": {
            r.id: {
                "label": r.label,
                "policy_type": r.policy_type,
                "train": policy_fields(r, profile),
                "infer": r.infer,
            }
            for r in rows
        },
        "interval": "Wilson 95% over the episodes pooled across training seeds; seed_mean: mean of per-seed "
        "overall rates with a Student-t 95% interval",
        "latency": latency,
        "aggregate": entries,
        "trainings": outcome["trainings"],
        "evaluations": outcome["evaluations"],
        "learning_curves": curves,
        "curve_evaluations": outcome.get("curve", []),
        "pairs": pair_verdicts(entries, "overall"),
        "pairs_rule": "separated: each row's overall success outside the other's Wilson 95% interval and the "
        "two-proportion z-test p < 0.05 with each row's variance scaled by its between-seed overdispersion",
    }
    (out / "sim_results.json").write_text(json.dumps(results, indent=1))
    train_minutes = sum(t["result"]["train_seconds"] for t in outcome["trainings"]) / 60
    resumed = sum(t["result"].get("resumed_from_step") is not None for t in outcome["trainings"])
    eval_minutes = sum(e["result"]["eval_seconds"] for e in outcome["evaluations"]) / 60
    eval_minutes += sum(c["result"]["eval_seconds"] for c in outcome.get("curve", [])) / 60
    curve_lines = []
    if profile.curve_points > 1:
        curve_lines = [
            f"Learning curve (success %, all tasks, Wilson 95%; checkpoints every {profile.save_freq} steps of "
            f"the same runs, {profile.curve_eval_episodes or profile.eval_episodes} episodes per task and seed "
            f"before the last, {profile.eval_episodes} at the last):",
            "",
            curve_table(
                curves, {r.id: r.label for r in rows}, sorted({p["step"] for c in curves.values() for p in c})
            ),
        ]
    observations = (
        f"Rendering, identical for demos and evaluation: `--env.type=metaworld_fast` at "
        f"{profile.image_size}x{profile.image_size}, no shadows, multisampling or reflections."
        if profile.obs_type != STATE_OBS
        else "Observations, identical for demos and evaluation: `--env.type=metaworld_fast "
        f"--env.obs_type={STATE_OBS}` (no image; MetaWorld's 39-dim observation as "
        "observation.environment_state and the 4-dim observation.state)."
    )
    same_seeds_table = []
    if complete and len(same_seeds) < len(outcome["evaluations"]):
        same_seeds_table = [
            f"Every row on the same training seeds, {complete} (the seeds every row has finished):",
            "",
            markdown_table(
                aggregate_sim(same_seeds, rows, profile.evaluated_tasks, latency), profile.evaluated_tasks
            ),
        ]
    lines = [
        f"# MetaWorld tier ({name} profile)",
        "",
        f"Commit `{meta['git_commit'][:12]}`{' (with local changes)' if meta['git_dirty'] else ''}, "
        f"{meta['machine']['processor']}, {meta['machine']['cpu_count']} CPUs, torch {meta['torch']}, lerobot "
        f"{meta['lerobot']}. This invocation took {seconds / 60:.1f} min; the {len(outcome['trainings'])} "
        f"trainings behind these results took {train_minutes:.1f} min and the {len(outcome['evaluations'])} "
        f"evaluations {eval_minutes:.1f} min (cached runs are not redone"
        + (f"; {resumed} resumed trainings count their last invocation only" if resumed else "")
        + ").",
        f"Command: `{meta['command']}`",
        f"Training seeds with every row finished: {complete} of {list(profile.seeds)}. The table, pairs and "
        "curves use every finished run: the seeds column says how many each row has, and each pair is compared "
        "on the seeds both of its rows ran.",
        "",
        f"Tasks {list(profile.tasks)} (evaluated: {list(profile.evaluated_tasks)}); "
        f"{outcome['dataset']['episodes']} expert demos "
        f"({profile.demos_per_task} per task, action noise std {profile.demo_noise_std}, "
        f"{outcome['dataset']['frames']} frames); every row trains {profile.steps} steps (a fine-tuning row: "
        "that many more from its base row's checkpoint) at batch "
        f"{profile.batch_size} and is evaluated on {profile.eval_episodes} episodes per task and seed (env "
        f"seeds from {profile.eval_start_seed}, at most {profile.max_episode_steps} steps). {observations}",
        "",
        "Cells: success % over the episodes pooled across seeds, with the Wilson 95% interval; the per-seed "
        "column is the mean of the seeds' overall rates with a t 95% interval (between-seed spread). "
        + (
            "Latency: batch 1 on one real observation, medians, measured side by side in this invocation on the "
            "lowest-seed checkpoint; action sampling = the cfvla sampler alone; whole chunk = `select_action` "
            "after `reset` (encoding plus sampling) for every policy; ratios to flow NFE 10."
            if latency
            else "Latency: not measured in this invocation (`--no-latency`)."
        ),
        "",
        markdown_table(entries, profile.evaluated_tasks),
        "Main pairs (all tasks; separated when each row's success lies outside the other's Wilson 95% "
        "interval and a z-test, each row's variance widened by its between-seed spread, gives p < 0.05, else the data "
        "cannot say; benchmarks/common/pairs.py):",
        "",
        pairs_table(results["pairs"]),
        *same_seeds_table,
        *curve_lines,
        "Rows (`--policy.*` at training; evaluation-time overrides):",
        "",
        *[
            f"- {r.label}: `{row_training(r, profile)}`"
            + (f"; evaluated with `{' '.join(cli_fields(r.infer))}`" if r.infer else "")
            for r in rows
        ],
        "",
        "Each evaluation is what this `lerobot-eval` command runs (plus videos): "
        f"`{eval_command(example, {}, profile, '<out>')}`",
        "",
    ]
    (out / "sim_table.md").write_text("\n".join(lines))
    try:
        plot_success_vs_latency(entries, out / "sim_success_vs_latency.png")
        plot_success_per_task(entries, profile.evaluated_tasks, out / "sim_success_per_task.png")
        if profile.curve_points > 1:
            plot_learning_curves(curves, {r.id: r.label for r in rows}, out / "sim_learning_curves.png")
    except ImportError:
        print("matplotlib is not installed: no PNG (pip install matplotlib)")
    return entries


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(args.threads)
    profile, rows = select(args)
    out = args.out or Path(f"benchmarks/results/sim_{args.profile}")
    work = args.work_dir or Path.home() / ".cache" / "lerobot_policy_cfvla" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    meta = run_metadata()
    print(f"MetaWorld tier, profile {args.profile}: tasks {list(profile.tasks)}, seeds {list(profile.seeds)}")
    start = time.perf_counter()
    outcome = run_sim_benchmark(
        profile,
        rows,
        ResultCache(out / "runs"),
        work,
        provenance={"git_commit": meta["git_commit"], "git_dirty": meta["git_dirty"]},
        progress=not args.no_progress,
        log=partial(print, flush=True),
        run_missing=not args.report_only,
    )
    latency = {}
    if not args.no_latency:
        print("measuring latency side by side")
        latency = measure_latency(latency_checkpoints(outcome["evaluations"], rows), profile)
    write_report(out, args.profile, profile, rows, outcome, latency, meta, time.perf_counter() - start)
    print((out / "sim_table.md").read_text())
    written = ["sim_results.json", "sim_table.md", *sorted(p.name for p in out.glob("sim_*.png"))]
    print(f"wrote {out}/: {', '.join(written)}")


if __name__ == "__main__":
    main()
