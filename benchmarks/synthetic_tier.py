"""Synthetic tier of the CF-VLA benchmark: what each sampler does to a multimodal action distribution.

    python benchmarks/synthetic_tier.py --profile quick --out benchmarks/results/synthetic/

Trains every row (cf, flow, mip and the cf ablations, all on the same data and lite backbone) for several
seeds on a state-conditioned task with K known modes (and the unimodal control K=1), then reports per row:
mode coverage, valid-mode share, energy distance to ground-truth draws, nearest-mode error and the measured
NFE, as mean and 95% t-interval over seeds. Finished (task, row, seed) runs are cached under ``<out>/runs``
(keyed by a hash of their settings), so an interrupted run resumes where it stopped and a rerun only
rewrites the report. Writes ``synthetic_results.json``, ``synthetic_table.md`` and ``synthetic_samples.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common.results import ResultCache, aggregate, markdown_table, run_metadata  # noqa: E402
from benchmarks.common.rows import ROWS, ROWS_BY_ID, SHORTCUT_ROWS, SHORTCUT_VARIANT_ROWS  # noqa: E402
from benchmarks.synthetic.runner import METRICS, Settings, run_benchmark  # noqa: E402
from benchmarks.synthetic.task import SyntheticTask  # noqa: E402

CORE_ROWS = ("cf", "cf_nfe1", "flow10", "flow2", "mip", *(row.id for row in SHORTCUT_ROWS))
TIER_ROWS = (*ROWS, *SHORTCUT_VARIANT_ROWS)  # every row of the other tiers plus the other shortcut targets


@dataclass(frozen=True)
class Profile:
    """Which tasks, rows and seeds to run, and the training/evaluation settings."""

    modes: tuple[int, ...]  # K per task; 1 = the unimodal control
    seeds: tuple[int, ...]
    settings: Settings
    unimodal_rows: tuple[str, ...]  # rows run on K = 1 (the multimodal tasks run every selected row)
    rows: tuple[str, ...] | None = None  # the rows run when --rows is not given (None: every row)


PROFILES = {
    # A smoke run: one seed of the main rows (cf, flow, mip, the shortcut; 8 trainings of 600 steps, ~15-30 s each
    # on 2 cores; every row is 14 trainings, 5.3 min measured), evaluation is cheap.
    "quick": Profile(
        modes=(1, 3),
        seeds=(0,),
        settings=Settings(steps=600, batch_size=64, optimizer_lr=1e-3),
        unimodal_rows=CORE_ROWS,
        rows=CORE_ROWS,
    ),
    # Every row on K=3 and the main rows on K=1, 3 seeds (42 trainings) of 1500 steps, evaluated on more observations
    # and samples (15 min measured before the 12 shortcut trainings, 19.4 min more for them).
    "full": Profile(
        modes=(1, 3),
        seeds=(0, 1, 2),
        settings=Settings(
            steps=1500,
            batch_size=64,
            optimizer_lr=1e-3,
            eval_observations=32,
            samples_per_observation=96,
            reference_per_observation=192,
            plot_observations=(0, 16),
        ),
        unimodal_rows=CORE_ROWS,
    ),
}

COLUMNS = [
    ("nfe", "NFE", 0),
    ("coverage", "mode coverage", 2),
    ("valid_share", "valid-mode share", 2),
    ("energy_distance", "energy distance", 3),
    ("nearest_mode_error", "nearest-mode error", 3),
    ("mean_distance", "distance to E[a|o]", 3),
    ("train_seconds", "train s", 1),
]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/synthetic"))
    parser.add_argument("--seeds", type=str, default=None, help="comma-separated training seeds (overrides)")
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps per training (overrides)")
    parser.add_argument("--modes", type=str, default=None, help="comma-separated K per task (overrides)")
    parser.add_argument(
        "--rows",
        type=str,
        default=None,
        help="comma-separated row ids (default: the profile's; quick: the main rows, full: every row)",
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1: these tiny nets get slower with more)"
    )
    return parser.parse_args(argv)


def describe_rows() -> dict[str, dict]:
    return {row.id: {"label": row.label, "train": row.train, "infer": row.infer} for row in TIER_ROWS}


def write_report(
    out: Path, profile_name: str, profile: Profile, records: list[dict], meta: dict, seconds: float
) -> None:
    """Aggregate the per-seed records into synthetic_results.json, synthetic_table.md and the PNG."""
    entries = aggregate(records, METRICS)
    labels = {row.id: row.label for row in TIER_ROWS}
    settings = profile.settings.as_dict()
    runs = [
        {k: v for k, v in r.items() if k != "result"} | {"result": _without_plot(r["result"])}
        for r in records
    ]
    results = {
        "tier": "synthetic",
        "profile": profile_name,
        "meta": meta,
        "wall_seconds": seconds,
        "seeds": list(profile.seeds),
        "tasks": [SyntheticTask(num_modes=k).as_dict() for k in profile.modes],
        "settings": settings,
        "rows": describe_rows(),
        "interval": "mean over training seeds and two-sided 95% Student-t interval (n - 1 dof)",
        "aggregate": entries,
        "runs": runs,
    }
    (out / "synthetic_results.json").write_text(json.dumps(results, indent=1))

    trainings = {(r["group"], ROWS_BY_ID[r["row"]].train_id, r["seed"]): r for r in records}
    train_minutes = sum(r["result"]["train_seconds"] for r in trainings.values()) / 60
    cell = "the mean over seeds and the 95% t-interval." if len(profile.seeds) > 1 else "that seed's value."
    lines = [
        f"# Synthetic tier ({profile_name} profile)",
        "",
        f"Commit `{meta['git_commit'][:12]}`{' (with local changes)' if meta['git_dirty'] else ''}, "
        f"{meta['machine']['processor']}, {meta['machine']['torch_threads']} torch threads, torch "
        f"{meta['torch']}, lerobot {meta['lerobot']}. This invocation took {seconds / 60:.1f} min; the "
        f"{len(trainings)} trainings behind these {len(records)} runs took {train_minutes:.1f} min in all "
        "(cached runs are not retrained).",
        f"Command: `{meta['command']}`",
        f"Runs computed at commits: {_commits(records)}.",
        "",
        f"Seeds {list(profile.seeds)}; each cell is {cell} "
        f"{settings['steps']} steps, batch {settings['batch_size']}, lite dim {settings['lite_dim']}, "
        f"{settings['lite_encoder_layers']}+{settings['lite_expert_layers']} layers, lr {settings['optimizer_lr']}; "
        f"{settings['eval_observations']} evaluation observations x {settings['samples_per_observation']} samples; "
        f"valid = normalised RMS distance to a mode <= {settings['valid_threshold']}.",
        "",
    ]
    for k in profile.modes:
        task = SyntheticTask(num_modes=k)
        rows = [e for e in entries if e["group"] == task.name]
        kind = "unimodal control" if k == 1 else f"{k} modes per observation"
        lines += [f"## {task.name}: {kind}", "", markdown_table(rows, COLUMNS, labels, group_column=False)]
    lines += [
        "Metrics (normalised action space, per observation then averaged): mode coverage = share of the K modes "
        "hit by at least one sample; valid-mode share = share of samples within the threshold of some mode; "
        "energy distance between samples and fresh ground-truth draws (U-statistics, ~0 for a perfect sampler); "
        "nearest-mode error = mean RMS distance to the nearest mode (a perfect sampler scores about the data's "
        "noise level, a sampler that drops the noise less); distance to E[a|o] = mean RMS distance to the "
        "conditional mean, the average of the modes (~0 for a sampler that averages the modes); NFE = measured "
        "expert evaluations per chunk. A cell without an interval had the same value for every seed.",
        "",
        "Rows (policy fields at training; fields overridden at evaluation on that checkpoint):",
        "",
        *[
            f"- {row.label}: `{_fields(row.train)}`"
            + (f", evaluated with `{_fields(row.infer)}`" if row.infer else "")
            for row in TIER_ROWS
        ],
        "",
        f"Samples: `synthetic_samples.png` (one observation per task, seed {profile.seeds[0]}).",
        "",
    ]
    (out / "synthetic_table.md").write_text("\n".join(lines))
    try:
        from benchmarks.synthetic.plots import plot_samples
    except ImportError:
        print("matplotlib is not installed: no PNG (pip install matplotlib)")
        return
    for observation in sorted({o for r in records for o in r["result"].get("plot", {})}, key=int):
        name = "synthetic_samples.png" if observation == "0" else f"synthetic_samples_obs{observation}.png"
        plot_samples(records, out / name, labels, profile.seeds[0], observation)


def _commits(records: list[dict]) -> str:
    found = {(r.get("git_commit", "unknown")[:12], bool(r.get("git_dirty"))) for r in records}
    return ", ".join(sorted(f"`{c}`{' (with local changes)' if dirty else ''}" for c, dirty in found))


def _fields(fields: dict) -> str:
    return " ".join(f"--policy.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in fields.items())


def _without_plot(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "plot"}


def select_rows(profile: Profile, rows: str | None) -> list[str]:
    """The ``--rows`` ids (comma-separated), or the profile's rows when none are given."""
    default = profile.rows or [row.id for row in TIER_ROWS]
    selected = list(default) if not rows else [r.strip() for r in rows.split(",")]
    unknown = [r for r in selected if r not in ROWS_BY_ID]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {list(ROWS_BY_ID)}")
    return selected


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    profile = PROFILES[args.profile]
    if args.seeds:
        profile = replace(profile, seeds=tuple(int(s) for s in args.seeds.split(",")))
    if args.modes:
        profile = replace(profile, modes=tuple(int(k) for k in args.modes.split(",")))
    if args.steps:
        profile = replace(profile, settings=replace(profile.settings, steps=args.steps))
    selected = select_rows(profile, args.rows)
    tasks = [SyntheticTask(num_modes=k) for k in profile.modes]
    rows_per_task = {
        task.name: [ROWS_BY_ID[r] for r in selected if task.num_modes > 1 or r in profile.unimodal_rows]
        for task in tasks
    }
    args.out.mkdir(parents=True, exist_ok=True)
    meta = run_metadata()
    print(
        f"synthetic tier, profile {args.profile}: tasks {[t.name for t in tasks]}, seeds {list(profile.seeds)}"
    )
    start = time.perf_counter()
    provenance = {"git_commit": meta["git_commit"], "git_dirty": meta["git_dirty"]}
    records = run_benchmark(
        tasks,
        rows_per_task,
        profile.seeds,
        profile.settings,
        ResultCache(args.out / "runs"),
        provenance=provenance,
    )
    seconds = time.perf_counter() - start
    write_report(args.out, args.profile, profile, records, meta, seconds)
    print((args.out / "synthetic_table.md").read_text())
    print(f"wrote {args.out}/synthetic_results.json, synthetic_table.md, synthetic_samples*.png")


if __name__ == "__main__":
    main()
