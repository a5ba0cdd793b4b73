"""The same rows under two training budgets: does the longer one separate from the shorter, row by row?

    python benchmarks/budget_compare.py benchmarks/results/sim_state_budget12000 benchmarks/results/sim_state
    python benchmarks/budget_compare.py LONG SHORT --rows flow10,flow2 --out benchmarks/results/budget_compare

Reads the committed ``sim_results.json`` of two MetaWorld tier runs (``sim_tier.py --out``), takes every row both
hold (or ``--rows``), and compares each row's overall success in LONG with its success in SHORT on the training
seeds both ran, by the tiers' own rule (``benchmarks/common/pairs.py``: each rate outside the other's Wilson 95%
interval and the seed-adjusted z-test p < 0.05; else "cannot say"). It also gives each seed's difference, which a
pooled test hides. Prints a markdown table; ``--out DIR`` also writes ``budget_compare.{md,json}``. Nothing is
trained or evaluated.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common.pairs import RULE, format_p, pair_verdicts  # noqa: E402
from benchmarks.common.results import markdown_grid  # noqa: E402


def load_tier(folder: Path) -> dict[str, Any]:
    """The ``sim_results.json`` of a tier run's results folder, with a clear error when it is not one."""
    path = folder / "sim_results.json"
    if not path.is_file():
        raise SystemExit(f"{path} not found: pass a results folder written by benchmarks/sim_tier.py --out")
    return json.loads(path.read_text())


def budget_label(tier: dict[str, Any], folder: Path) -> str:
    """``"12000 steps"`` from the run's settings (the folder name when they lack it)."""
    steps = tier.get("settings", {}).get("steps")
    return f"{steps} steps" if steps else folder.name


def compare(
    long: dict[str, Any], short: dict[str, Any], rows: list[str] | None = None
) -> list[dict[str, Any]]:
    """One verdict per row held by both runs (``rows`` narrows and orders them): LONG's row against SHORT's."""
    long_rows = {e["row"]: e for e in long["aggregate"]}
    short_rows = {e["row"]: e for e in short["aggregate"]}
    wanted = rows if rows is not None else [r for r in long_rows if r in short_rows]
    absent = [r for r in wanted if r not in long_rows or r not in short_rows]
    if absent:
        raise SystemExit(
            f"rows {absent} are not in both runs; both hold {sorted(set(long_rows) & set(short_rows))}"
        )
    out = []
    for row in wanted:
        a, b = long_rows[row], short_rows[row]
        entries = [a | {"row": "long"}, b | {"row": "short"}]
        verdict = pair_verdicts(entries, "overall", [("long", "short")])[0]
        seeds = verdict["compared_seeds"]
        per_seed_a = dict(zip(a["seeds"], a["overall"].get("per_seed") or [], strict=False))
        per_seed_b = dict(zip(b["seeds"], b["overall"].get("per_seed") or [], strict=False))
        differences = {
            seed: 100
            * (per_seed_a[seed][0] / per_seed_a[seed][1] - per_seed_b[seed][0] / per_seed_b[seed][1])
            for seed in seeds
            if seed in per_seed_a and seed in per_seed_b
        }
        out.append(
            {
                "row": row,
                "label": a["label"],
                "seeds": seeds,
                "long_rate": verdict["a_rate"],
                "short_rate": verdict["b_rate"],
                "verdict": verdict["verdict"],
                "p_value": verdict["p_value"],
                "per_seed_difference_points": differences,
            }
        )
    return out


def table(results: list[dict[str, Any]], long_label: str, short_label: str) -> str:
    """Markdown: each row's rates under both budgets, the verdict and the per-seed differences."""
    header = ["row", "seeds", long_label, short_label, "long vs short", "per-seed difference (points)"]
    lines = []
    for r in results:
        if r["p_value"] is None:
            word = "cannot say (no training seed in common)"
        else:
            word = r["verdict"] if r["verdict"] == "cannot say" else f"**{r['verdict']}**"
            word += f" (p {format_p(r['p_value'])})"
        diffs = ", ".join(f"{d:+.0f}" for d in r["per_seed_difference_points"].values()) or "-"
        seeds = ",".join(map(str, r["seeds"])) or "-"
        lines.append(
            [r["label"], seeds, f"{100 * r['long_rate']:.1f}", f"{100 * r['short_rate']:.1f}", word, diffs]
        )
    return markdown_grid(header, lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("long", type=Path, help="results folder of the longer budget")
    parser.add_argument("short", type=Path, help="results folder of the shorter budget")
    parser.add_argument("--rows", help="comma-separated row ids (default: every row both runs hold)")
    parser.add_argument("--out", type=Path, help="also write budget_compare.{md,json} here")
    args = parser.parse_args(argv)
    long, short = load_tier(args.long), load_tier(args.short)
    rows = [r for r in args.rows.split(",") if r] if args.rows else None
    results = compare(long, short, rows)
    long_label, short_label = budget_label(long, args.long), budget_label(short, args.short)
    text = table(results, long_label, short_label) + f"\n\nRule: {RULE}.\n"
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "budget_compare.md").write_text(text)
        sources = {"long": str(args.long / "sim_results.json"), "short": str(args.short / "sim_results.json")}
        record = {"long": long_label, "short": short_label, "sources": sources, "rule": RULE, "rows": results}
        (args.out / "budget_compare.json").write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
