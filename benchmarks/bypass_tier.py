"""Bypass tier: closed-loop success on a task whose demonstrations take one of two routes (``cfvla_bypass``).

    python benchmarks/bypass_tier.py --profile full
    python benchmarks/bypass_tier.py --task gates --profile full   # four close routes (cfvla_gates)

The expert passes a round obstacle on the left or on the right (chosen per episode); the average of the two
routes collides. Every row (cf, flow NFE 10 / 2, mip, shortcut NFE 1 / 2 / 4, LeRobot's ACT and diffusion)
trains with ``lerobot-train`` on the same recorded demos and is evaluated in closed loop with LeRobot's eval
loop. Reported per row: success % (Wilson 95% over the episodes pooled across training seeds), and the share of
episodes that committed to a route (passed the obstacle on one side), collided, or timed out. Finished
trainings and evaluations are cached under ``<out>/runs``; checkpoints and demos live in ``--work-dir``.

``--task gates`` runs the same rows on the gates task (``cfvla_gates``: a wall of posts with four narrow gates,
one route each), where the average of any two neighbouring routes hits a post: the task that tells a sampler which
keeps close modes apart from one that blurs them (its rows: ``GATES_ROW_IDS``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bypass.runner import (  # noqa: E402
    GATES_ROW_IDS,
    HIDDEN_ROW_IDS,
    PROFILE_ROWS,
    PROFILES,
    ROLLOUT_START_SEED,
    ROW_IDS,
    BypassProfile,
    rollout_source,
    run_bypass_benchmark,
    task_row_ids,
    tier_row,
)
from benchmarks.common.pairs import MAIN_PAIRS, pair_verdicts, pairs_table  # noqa: E402
from benchmarks.common.results import ResultCache, markdown_grid, run_metadata  # noqa: E402
from benchmarks.common.rows import FLOW_TEACHER  # noqa: E402
from benchmarks.common.stats import success_cell  # noqa: E402
from benchmarks.sim.report import curve_table, learning_curves, plot_learning_curves  # noqa: E402
from benchmarks.sim.rows import SimRow, cli_fields, policy_fields  # noqa: E402
from lerobot_policy_cfvla.gates import LAYOUTS  # noqa: E402


def hidden_task(shut: str, passing: str, note: str = "") -> dict:
    """The ``TASKS`` entry of a task whose ``shut`` pair of gates closes, unseen, in half the episodes."""
    return {
        "route_names": "gates from left to right",
        "committed": "the agent passed the wall through a gate",
        "collided": "it hit a post or a closed gate's unseen plug",
        "outer_routes": (-2, 2),
        "layouts": ("open", f"{shut}_closed"),
        "layout_caption": f"half all open, half with the {shut} pair shut, unseen by the policy{note}; with the "
        f"{shut} pair shut only an {passing} gate passes, so a row's success there is the share of its episodes "
        f"that aim at an {passing} gate (the demos: about 3 in 4) times its execution",
    }


# per task, what its table says: the routes' names (their order is the env's ``routes``), what "committed" and
# "collided" mean, and the outer routes whose share measures mode coverage
TASKS = {
    "bypass": {
        "route_names": "left / right",
        "committed": "the agent passed the obstacle on one side",
        "collided": "it hit the obstacle",
    },
    "gates": {
        "route_names": "gates from left to right",
        "committed": "the agent passed the wall through a gate",
        "collided": "it hit a post",
        "outer_routes": (-2, 2),
    },
    "gates_closed": {
        "route_names": "gates from left to right",
        "committed": "the agent passed the wall through a gate",
        "collided": "it hit a post or a closed gate's plug",
        "outer_routes": (-2, 2),
        "layouts": tuple(LAYOUTS),
        "layout_caption": "a third all open, a third with the inner pair shut, a third with the outer pair shut; "
        "with the inner pair shut a sampler that drifted from the outer gates toward the inner ones would collide",
    },
    "gates_hidden_inner": hidden_task("inner", "outer"),
    "gates_hidden_outer": hidden_task("outer", "inner", " (the mirror of gates_hidden_inner)"),
}
LAYOUT_NAMES = {"open": "all open", "inner_closed": "inner pair shut", "outer_closed": "outer pair shut"}
# Mode coverage on the gates task: each pair compares the share of committed episodes through an outer gate (the
# demos: 50%): does a sampler keep the outer modes, or shrink toward the inner ones near the mean?
COVERAGE_PAIRS = (
    ("flow2", "flow10"),
    ("flow1", "flow10"),
    ("shortcut_ft2", "flow2"),
    ("shortcut_ft2", "flow10"),
    ("shortcut_ft1", "flow1"),
    ("shortcut_ft4", "flow10"),
    ("shortcut_ftnfeall2", "flow2"),
    ("shortcut_ftnfeall2", "flow10"),
    ("shortcut_ftnfeall2", "shortcut_ft2"),
    ("shortcut_ftnfeall1", "flow1"),
)

# Success within each layout of open gates (closed gates): the sampler pairs of the coverage, then the main pairs
LAYOUT_PAIRS = tuple(dict.fromkeys((*COVERAGE_PAIRS, *MAIN_PAIRS)))


def aggregate(
    evaluations: list[dict], rows: list, routes: tuple[int, ...] = (-1, 1), outer: tuple[int, ...] = ()
) -> list[dict]:
    """Per row: success with its Wilson interval, and the outcome / route shares over all episodes; with ``outer``
    routes, ``outer``: the share of committed episodes on them (a Wilson cell with per-seed counts)."""
    entries = []
    for row in rows:
        # in seed order: per_seed is read against seeds (pairs.py compares rows on the seeds both ran)
        records = sorted((r for r in evaluations if r["row"] == row.id), key=lambda r: r["seed"])
        if not records:
            continue
        successes = [s for r in records for s in r["result"]["successes"]]
        episodes = [e for r in records for e in r["result"]["episodes"]]
        n = len(episodes)
        entries.append(
            {
                "row": row.id,
                "label": row.label,
                "seeds": [r["seed"] for r in records],
                "episodes": n,
                "success": success_cell(sum(successes), len(successes))
                | {
                    "per_seed": [
                        [sum(r["result"]["successes"]), len(r["result"]["successes"])] for r in records
                    ]
                },
                "committed": sum(e["route"] != 0 for e in episodes) / n,
                "left": sum(e["route"] < 0 for e in episodes) / n,
                "right": sum(e["route"] > 0 for e in episodes) / n,
                "routes": {str(k): sum(e["route"] == k for e in episodes) / n for k in routes},
                "collision": sum(e["outcome"] == "collision" for e in episodes) / n,
                "timeout": sum(e["outcome"] == "timeout" for e in episodes) / n,
            }
        )
        if outer:
            per_seed = [
                [
                    sum(e["route"] in outer for e in r["result"]["episodes"]),
                    sum(e["route"] != 0 for e in r["result"]["episodes"]),
                ]
                for r in records
            ]
            # the share is defined only when every seed committed at least once
            if all(c[1] for c in per_seed):
                cell = success_cell(sum(c[0] for c in per_seed), sum(c[1] for c in per_seed))
                entries[-1]["outer"] = cell | {"per_seed": per_seed}
            # the same passes over every episode: one denominator for every row, but a row that hits more posts
            # passes fewer outer gates too
            all_seeds = [
                [k, len(r["result"]["episodes"])] for (k, _), r in zip(per_seed, records, strict=True)
            ]
            cell = success_cell(sum(c[0] for c in all_seeds), sum(c[1] for c in all_seeds))
            entries[-1]["outer_of_all"] = cell | {"per_seed": all_seeds}
    return entries


def in_layout(evaluations: list[dict], layout: str) -> list[dict]:
    """The evaluation records with only their episodes of ``layout`` (closed gates), successes alike; a record
    without such episodes is left out."""
    restricted = []
    for record in evaluations:
        result = record["result"]
        keep = [i for i, e in enumerate(result["episodes"]) if e.get("layout") == layout]
        if not keep:
            continue
        episodes = [result["episodes"][i] for i in keep]
        successes = [result["successes"][i] for i in keep]
        restricted.append(record | {"result": result | {"episodes": episodes, "successes": successes}})
    return restricted


def layout_cells(evaluations: list[dict], rows: list, layouts: tuple[str, ...]) -> dict[str, dict[str, dict]]:
    """Per layout (closed gates), per row: ``aggregate``'s entry over the episodes of that layout (its ``success``
    cell with per-seed counts and its seeds, what ``pair_verdicts`` reads); a row with a seed that met no episode of
    the layout is left out of that layout (its seeds would not match its cell)."""
    seeds = {row.id: sorted(r["seed"] for r in evaluations if r["row"] == row.id) for row in rows}
    cells: dict[str, dict[str, dict]] = {}
    for layout in layouts:
        entries = aggregate(in_layout(evaluations, layout), rows)
        cells[layout] = {e["row"]: e for e in entries if e["seeds"] == seeds[e["row"]]}
    return cells


def layout_table(cells: dict[str, dict[str, dict]], verdicts: dict[str, list[dict]]) -> str:
    """Markdown: each row's success per layout, then the verdicts within each layout (``LAYOUT_PAIRS``)."""

    def pct(c: dict) -> str:
        return f"{100 * c['rate']:.0f} [{100 * c['low']:.0f}, {100 * c['high']:.0f}] ({c['episodes']})"

    layouts = list(cells)
    row_ids = list(dict.fromkeys(r for layout in layouts for r in cells[layout]))
    lines = [
        "| row | "
        + " | ".join(f"{LAYOUT_NAMES[k]}: success % [Wilson 95%] (episodes)" for k in layouts)
        + " |",
        "| --- |" + " --- |" * len(layouts),
    ]
    for row_id in row_ids:
        label = next(cells[k][row_id]["label"] for k in layouts if row_id in cells[k])
        row_cells = [pct(cells[k][row_id]["success"]) if row_id in cells[k] else "-" for k in layouts]
        lines.append(f"| {label} | " + " | ".join(row_cells) + " |")
    text = "\n".join(lines) + "\n"
    for layout in layouts:
        if verdicts.get(layout):
            text += f"\nWithin the episodes with {LAYOUT_NAMES[layout]}:\n\n" + pairs_table(verdicts[layout])
    return text


def coverage_table(entries: list[dict], verdicts: list[dict], verdicts_of_all: list[dict] = ()) -> str:
    """Markdown: each row's outer-gate passes as a share of its committed episodes (per seed too) and of all its
    episodes, then the coverage pairs' verdicts on each share."""

    def pct(c: dict) -> str:
        return f"{100 * c['rate']:.0f} [{100 * c['low']:.0f}, {100 * c['high']:.0f}]"

    lines = [
        "| row | committed episodes | outer gates, % of committed [Wilson 95%] | per seed | outer gates, % of all "
        "episodes |",
        "| --- | --- | --- | --- | --- |",
    ]
    for e in entries:
        if "outer_of_all" not in e:
            continue
        o = e.get("outer")
        seeds = " / ".join(f"{k}/{n}" for k, n in o["per_seed"]) if o else "-"
        share = pct(o) if o else "- (a seed never passed the wall)"
        committed = o["episodes"] if o else "-"
        lines.append(f"| {e['label']} | {committed} | {share} | {seeds} | {pct(e['outer_of_all'])} |")
    text = "\n".join(lines) + "\n\nOn the share of committed episodes:\n\n" + pairs_table(verdicts)
    if verdicts_of_all:
        text += "\nOn the share of all episodes:\n\n" + pairs_table(verdicts_of_all)
    return text


def table(entries: list[dict], route_names: str = "left / right") -> str:
    lines = [
        f"| row | seeds | episodes | success % [Wilson 95%] | committed to a route % ({route_names}) | collided % "
        "| timed out % |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for e in entries:
        s = e["success"]
        lines.append(
            f"| {e['label']} | {len(e['seeds'])} | {e['episodes']} | {100 * s['rate']:.0f} "
            f"[{100 * s['low']:.0f}, {100 * s['high']:.0f}] | {100 * e['committed']:.0f} "
            f"({' / '.join(f'{100 * share:.0f}' for share in e['routes'].values())}) | {100 * e['collision']:.0f} | "
            f"{100 * e['timeout']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def tier_curves(outcome: dict, rows: list, profile: BypassProfile) -> dict[str, list[dict]]:
    """Success per saved checkpoint for each row (``sim.report.learning_curves`` on this tier's records): the
    curve's evaluations, then the final one (a fine-tuning's at its base's steps plus its own)."""

    def as_task(record: dict) -> dict:
        return record | {"result": {"tasks": {profile.task: record["result"]["successes"]}}}

    final = final_steps(rows, profile)
    evaluations = [as_task(r) for r in outcome["evaluations"]]
    curve = [as_task(r) for r in outcome.get("curve", [])]
    return learning_curves(evaluations, curve, rows, (profile.task,), final) if curve else {}


def final_steps(rows: list, profile: BypassProfile) -> dict[str, int]:
    """Each row's final step: the profile's steps, or for a fine-tuning its base's steps plus its own."""
    return {r.id: profile.steps + (r.train_steps(profile.steps) if r.init_from else 0) for r in rows}


def seed_curves(
    outcome: dict, curves: dict[str, list[dict]], final: dict[str, int]
) -> dict[str, dict[str, list[dict]]]:
    """``{row: {seed: [{"step", "successes", "episodes"}, ...]}}``: each training seed's own learning curve (its
    checkpoints' successes, then its final evaluation at ``final[row]``), for the rows of the pooled ``curves``
    (``tier_curves``). Pooled over seeds, a row that sends every episode of a checkpoint down one route (a
    deterministic sampler) averages a few all-or-nothing draws; per seed, the draws show."""
    out: dict[str, dict[str, list[dict]]] = {}
    for record in [*outcome.get("curve", []), *outcome["evaluations"]]:
        if record["row"] not in curves:
            continue
        step = int(record["config"].get("curve_step", final[record["row"]]))
        if "curve_step" in record["config"] and step == final[record["row"]]:
            continue  # the final evaluation stands for its step (as in tier_curves)
        wins = record["result"]["successes"]
        point = {"step": step, "successes": int(sum(wins)), "episodes": len(wins)}
        out.setdefault(record["row"], {}).setdefault(str(record["seed"]), []).append(point)
    return {
        row: {
            seed: sorted(points, key=lambda p: p["step"])
            for seed, points in sorted(out[row].items(), key=lambda item: int(item[0]))
        }
        for row in curves
        if row in out
    }


def seed_curve_table(curves: dict[str, dict[str, list[dict]]], labels: dict[str, str]) -> str:
    """Markdown: one line per (row, seed), successes/episodes per checkpoint step, and the range of its success %
    over those checkpoints."""
    steps = sorted({p["step"] for by_seed in curves.values() for pts in by_seed.values() for p in pts})
    rows = []
    for row, by_seed in curves.items():
        for seed, points in by_seed.items():
            at = {p["step"]: p for p in points}
            cells = [f"{at[s]['successes']}/{at[s]['episodes']}" if s in at else "-" for s in steps]
            shares = [100 * p["successes"] / p["episodes"] for p in points if p["episodes"]]
            spread = f"{min(shares):.0f}-{max(shares):.0f}" if len(shares) > 1 else "-"  # one point: no range
            rows.append([labels.get(row, row), seed, *cells, spread])
    return markdown_grid(["row", "seed", *[f"step {s}" for s in steps], "range %"], rows)


def route_counts(summary: dict, routes: tuple[int, ...]) -> str:
    """The demos' episodes per route: "50 left, 50 right" (bypass, or a summary recorded before it counted each
    route), "per gate 50 / 50 / 50 / 50" (gates)."""
    if "routes" not in summary or len(routes) == 2:
        return f"{summary['left']} left, {summary['right']} right"
    return "per gate " + " / ".join(str(summary["routes"][str(k)]) for k in routes)


def outer_share(summary: dict, outer: tuple[int, ...]) -> float:
    """The share of the demos' episodes through an ``outer`` gate (``summary['routes']``: episodes per route)."""
    routes = {int(k): n for k, n in (summary.get("routes") or {}).items()}
    return sum(routes.get(r, 0) for r in outer) / max(1, sum(routes.values()))


def closure_flags(profile: BypassProfile) -> str:
    """The ``--env.*`` flags of the profile's closed gates for ``lerobot-eval`` ("" on a task without)."""
    if not profile.closure_prob:
        return ""
    flags = f"--env.closure_prob={profile.closure_prob!r} "
    if profile.closed_pair != "either":
        flags += f"--env.closed_pair={profile.closed_pair} "
    return flags + ("--env.closure_hidden=true " if profile.closure_hidden else "")


def layout_counts(summary: dict) -> str:
    """The demos' episodes per layout of open gates (closed gates; else nothing): "; layouts: all open 98, ..."."""
    if not summary.get("layouts"):
        return ""
    return "; layouts: " + ", ".join(f"{LAYOUT_NAMES[k]} {n}" for k, n in summary["layouts"].items())


def training_summary(row, sim) -> str:
    """How ``row`` is trained, as ``--policy.*`` arguments (a fine-tuning names its base row and steps)."""
    if row.init_from:
        fields = " ".join(
            cli_fields(
                {k: f"<{row.init_from} checkpoint>" if v == FLOW_TEACHER else v for k, v in row.train.items()}
            )
        )
        data = (
            f", on the demos plus {row.rollout_episodes} closed-loop episodes of {row.rollouts_of} (env seeds from "
            f"{ROLLOUT_START_SEED}; the demos' normalisation statistics)"
            if rollout_source(row)
            else ""
        )
        return (
            f"`--policy.path=<{row.init_from} checkpoint> {fields}`, {row.train_steps(sim.steps)} more steps"
            + data
        )
    return f"`--policy.type={row.policy_type} {' '.join(cli_fields(policy_fields(row, sim)))}`"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument("--task", choices=sorted(TASKS), default="bypass", help="the env the tier runs on")
    parser.add_argument(
        "--rows",
        default=None,
        help=f"comma-separated row ids of {list(ROW_IDS)} (default: the quick profile {PROFILE_ROWS['quick']}; "
        f"every row otherwise; on --task gates and gates_closed {list(GATES_ROW_IDS)}; on the hidden-closure "
        f"tasks {list(HIDDEN_ROW_IDS)})",
    )
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--runs",
        type=Path,
        default=None,
        help="the cache of trainings and evaluations (default: <out>/runs); a wider evaluation (--eval-episodes) "
        "of the full profile's trainings passes --runs benchmarks/results/bypass_full/runs",
    )
    parser.add_argument(
        "--work-dir", type=Path, default=Path.home() / ".cache" / "lerobot_policy_cfvla" / "bench"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--report-only", action="store_true", help="report the cached runs; train nothing")
    parser.add_argument(
        "--seeds", default=None, help="comma-separated training seeds (default: the profile's)"
    )
    parser.add_argument("--steps", type=int, default=None, help="training steps (overrides the profile's)")
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=None,
        help="evaluation episodes per seed (overrides the profile's)",
    )
    parser.add_argument(
        "--curve-points",
        type=int,
        default=None,
        help="learning-curve checkpoints, the last included (overrides the profile's; 1: none; must divide the steps)",
    )
    return parser.parse_args(argv)


def select(args: argparse.Namespace) -> tuple[BypassProfile, list[SimRow]]:
    """The profile with the command line's overrides, and the selected rows (the profile's when none are given)."""
    overrides = {"seeds": tuple(int(x) for x in args.seeds.split(",")) if args.seeds else None}
    overrides |= {"steps": args.steps, "eval_episodes": args.eval_episodes, "curve_points": args.curve_points}
    profile = replace(PROFILES[args.profile].for_task(args.task), **{k: v for k, v in overrides.items() if v})
    if profile.steps % profile.curve_points:
        raise SystemExit(
            f"the learning curve's {profile.curve_points} checkpoints do not divide {profile.steps} steps: "
            "pass --curve-points with a divisor of --steps (1 for no curve)"
        )
    default = task_row_ids(args.task)
    ids = [r.strip() for r in args.rows.split(",")] if args.rows else PROFILE_ROWS.get(args.profile, default)
    try:
        return profile, [tier_row(r) for r in ids]
    except KeyError as unknown:  # the command line's mistake: its message, not a traceback
        raise SystemExit(unknown.args[0]) from None


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    profile, rows = select(args)
    # a run with the profile's budget overridden reports into a folder of its own, not over the profile's table
    suffix = (f"_steps{args.steps}" if args.steps else "") + (
        f"_episodes{args.eval_episodes}" if args.eval_episodes else ""
    )
    suffix += f"_curve{args.curve_points}" if args.curve_points else ""
    out = args.out or Path(f"benchmarks/results/{args.task}_{args.profile}{suffix}")
    task = TASKS[args.task]
    env_config = profile.env_config()  # the env type and its routes
    out.mkdir(parents=True, exist_ok=True)
    meta = run_metadata()
    start = time.perf_counter()
    outcome = run_bypass_benchmark(
        profile,
        rows,
        ResultCache(args.runs or out / "runs"),
        args.work_dir,
        log=lambda m: print(m, flush=True),
        provenance={"git_commit": meta["git_commit"], "git_dirty": meta["git_dirty"]},
        run_missing=not args.report_only,
    )
    seconds = time.perf_counter() - start
    routes = env_config.env_class.routes
    entries = aggregate(outcome["evaluations"], rows, routes, task.get("outer_routes", ()))
    layouts = task.get("layouts", ())
    # with closed gates, coverage is read where every gate is open (a shut pair leaves no choice)
    open_only = in_layout(outcome["evaluations"], "open") if layouts else None
    covered = aggregate(open_only, rows, routes, task["outer_routes"]) if layouts else entries
    with_outer = [e for e in covered if "outer" in e]
    coverage = pair_verdicts(with_outer, "outer", COVERAGE_PAIRS) if task.get("outer_routes") else []
    coverage_of_all = (
        pair_verdicts(covered, "outer_of_all", COVERAGE_PAIRS) if task.get("outer_routes") else []
    )
    by_layout = layout_cells(outcome["evaluations"], rows, layouts)
    layout_pairs = {k: pair_verdicts(list(c.values()), "success", LAYOUT_PAIRS) for k, c in by_layout.items()}
    curves = tier_curves(outcome, rows, profile)
    per_seed = seed_curves(outcome, curves, final_steps(rows, profile))
    sim = profile.sim_profile()
    results = {
        "tier": args.task,
        "profile": args.profile,
        "settings": profile.as_dict(),
        "meta": meta,
        "wall_seconds": seconds,
        "dataset": outcome["dataset"],
        "rows": {
            r.id: {
                "label": r.label,
                "policy_type": r.policy_type,
                "train": dict(r.train) if r.init_from else policy_fields(r, sim),
                "init_from": r.init_from,
                "init_steps": r.init_steps,
                "infer": r.infer,
            }
            for r in rows
        },
        "aggregate": entries,
        "pairs": pair_verdicts(entries, "success"),
        "coverage_pairs": coverage,
        "coverage_pairs_of_all_episodes": coverage_of_all,
        "success_by_layout": by_layout,
        "pairs_by_layout": layout_pairs,
        "pairs_rule": "separated: each row's success outside the other's Wilson 95% interval and the pooled "
        "two-proportion z-test p < 0.05 with each row's variance scaled by its between-seed overdispersion",
        "trainings": outcome["trainings"],
        "evaluations": outcome["evaluations"],
        "learning_curves": curves,
        "learning_curves_per_seed": per_seed,
        "curve_evaluations": outcome.get("curve", []),
    }
    (out / "bypass_results.json").write_text(json.dumps(results, indent=1))
    train_min = sum(t["result"]["train_seconds"] for t in outcome["trainings"]) / 60
    eval_min = sum(e["result"]["eval_seconds"] for e in outcome["evaluations"]) / 60
    d = outcome["dataset"]
    n_envs = min(profile.eval_batch_size, profile.eval_episodes)
    lines = [
        f"# {args.task.replace('_', ' ').capitalize()} tier ({args.profile} profile)",
        "",
        f"Commit `{meta['git_commit'][:12]}`{' (with local changes)' if meta['git_dirty'] else ''}, "
        f"{meta['machine']['processor']}, {meta['machine']['cpu_count']} CPUs, torch {meta['torch']}, lerobot "
        f"{meta['lerobot']}. This invocation took {seconds / 60:.1f} min; the trainings behind these results took "
        f"{train_min:.1f} min and the evaluations {eval_min:.1f} min (cached runs are not redone).",
        f"Command: `{meta['command']}`",
        "",
        f"{d['episodes']} expert demos ({route_counts(d, routes)}{layout_counts(d)}, {d['frames']} frames, action "
        f"noise std {profile.demo_noise_std}); every row trains {profile.steps} steps at batch {profile.batch_size}, "
        f"seeds {list(profile.seeds)}, and is evaluated on {profile.eval_episodes} episodes per seed (env seeds from "
        f"{profile.eval_start_seed}, at most {profile.max_episode_steps} steps). Success % pools the episodes of "
        f"all seeds (Wilson 95%); committed = {task['committed']}; collided = {task['collided']}; timed out = "
        "neither success nor collision within the step limit.",
        "",
        table(entries, task["route_names"]),
        *(
            [
                "Learning curves (success % [Wilson 95%] of the checkpoints saved every "
                f"{profile.steps // profile.curve_points} steps, "
                f"{profile.curve_eval_episodes or profile.eval_episodes} episodes per seed each; each row's last "
                f"point is its final evaluation, at step {profile.steps} or, for a fine-tuning, its base's steps "
                "plus its own; "
                f"`{args.task}_learning_curves.png`):",
                "",
                curve_table(
                    curves,
                    {r.id: r.label for r in rows},
                    sorted({p["step"] for c in curves.values() for p in c}),
                ),
                "The same checkpoints seed by seed (successes / episodes; range = lowest to highest success % "
                "over one seed's checkpoints). A row whose checkpoints jump between 0 and all episodes sends "
                "every episode down one route: its pooled score is a sum of a few all-or-nothing draws, not a "
                "rate:",
                "",
                seed_curve_table(per_seed, {r.id: r.label for r in rows}),
            ]
            if curves
            else []
        ),
        *(
            [
                f"Success per layout of open gates (each episode's layout is drawn at reset: "
                f"{task.get('layout_caption')}). Pairs by the rule given with the main pairs below:",
                "",
                layout_table(by_layout, layout_pairs),
            ]
            if layouts
            else []
        ),
        *(
            [
                "Mode coverage: the passes through an outer gate, as a share of each row's committed episodes "
                f"(the demos, over all their episodes: {outer_share(d, task.get('outer_routes', ())):.0%}) and of "
                "all its episodes. A sampler that shrinks toward the mean of the routes "
                "favours the inner gates. The share shows which gates a row gets through, not which it aims at: "
                "an episode that hits a post has no gate, and if outer gates were harder to pass, a less precise "
                "row would show a lower share without shrinking (the share of all episodes has one denominator "
                "for every row but falls with success too). The per-gate split is in the table above. Pairs are "
                "compared by the rule given with the main pairs below"
                + (" (only the episodes with every gate open count here):" if layouts else ":"),
                "",
                coverage_table(covered, coverage, coverage_of_all),
            ]
            if task.get("outer_routes")
            else []
        ),
        "Main pairs (separated when each row's success lies outside the other's Wilson 95% interval and a "
        "z-test, each row's variance widened by its between-seed spread, gives p < 0.05, else the data cannot "
        "say; benchmarks/common/pairs.py. Deterministic rows repeat one trajectory per seed, so their intervals "
        "and p overstate the evidence):",
        "",
        pairs_table(results["pairs"]),
        "Rows (`--policy.*` at training; evaluation-time overrides):",
        "",
        *[
            f"- {r.label}: {training_summary(r, sim)}"
            + (f"; evaluated with `{' '.join(cli_fields(r.infer))}`" if r.infer else "")
            for r in rows
        ],
        "",
        "The same evaluation from the command line: `lerobot-eval --policy.path=<checkpoint> "
        f"--env.type={env_config.type} "
        + closure_flags(profile)
        + f"--env.image_size={profile.image_size} --env.max_episode_steps={profile.max_episode_steps} "
        f"--eval.n_episodes={profile.eval_episodes} --eval.batch_size={n_envs} "
        f"--eval.use_async_envs=false --seed={profile.eval_start_seed}`",
        "",
    ]
    (out / "bypass_table.md").write_text("\n".join(lines))
    if curves:
        try:
            plot_learning_curves(
                curves, {r.id: r.label for r in rows}, out / f"{args.task}_learning_curves.png"
            )
        except ImportError:
            print("matplotlib is not installed: no PNG (pip install matplotlib)")
    print((out / "bypass_table.md").read_text())


if __name__ == "__main__":
    main()
