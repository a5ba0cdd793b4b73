"""Aggregate simulator-tier evaluations into success rates with 95% intervals, a markdown table and plots.

Per row and task, episodes are pooled over training seeds: ``k / n`` with a Wilson 95% interval. The overall
rate pools every task's episodes the same way. The Wilson interval treats episodes as independent, so it
does not include the variation between training seeds; that is reported separately as the mean of the
per-seed overall rates with a Student-t 95% interval (``seed_mean``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..common.results import markdown_grid
from ..common.stats import mean_interval, success_cell
from .rows import REFERENCE_ROW, SimRow


def success_interval(outcomes: Sequence[bool]) -> dict[str, float | int]:
    """``{"successes", "episodes", "rate", "low", "high"}`` with the Wilson 95% interval."""
    outcomes = [bool(o) for o in outcomes]
    return success_cell(sum(outcomes), len(outcomes))


def aggregate_sim(
    evaluations: Sequence[dict],
    rows: Sequence[SimRow],
    tasks: Sequence[str],
    latency: dict[str, dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """One entry per row that has evaluations, in ``rows`` order (see the module docstring for the maths)."""
    latency = latency or {}
    reference = latency.get(REFERENCE_ROW, {})
    entries = []
    for row in rows:
        records = sorted((r for r in evaluations if r["row"] == row.id), key=lambda r: r["seed"])
        if not records:
            continue
        per_task = {t: [o for r in records for o in r["result"]["tasks"][t]] for t in tasks}
        per_seed = [[o for t in tasks for o in r["result"]["tasks"][t]] for r in records]
        entry: dict[str, Any] = {
            "row": row.id,
            "label": row.label,
            "policy_type": row.policy_type,
            "seeds": [r["seed"] for r in records],
            "tasks": {t: success_interval(outcomes) for t, outcomes in per_task.items()},
            "overall": success_interval([o for outcomes in per_seed for o in outcomes])
            | {"per_seed": [[sum(s), len(s)] for s in per_seed]},
            "seed_mean": mean_interval([sum(s) / len(s) for s in per_seed]).as_dict(),
            "eval_seconds": sum(r["result"]["eval_seconds"] for r in records),
        }
        timing = latency.get(row.id)
        if timing:
            entry.update(timing)
            for key in ("sampling_ms", "chunk_ms"):
                value, ref = timing.get(key), reference.get(key)
                entry[f"{key}_ratio"] = value / ref if value is not None and ref else None
        entries.append(entry)
    return entries


def _pct(cell: dict[str, float | int]) -> str:
    return f"{100 * cell['rate']:.0f} [{100 * cell['low']:.0f}, {100 * cell['high']:.0f}]"


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _seed_spread(entry: dict[str, Any]) -> str:
    mean = entry["seed_mean"]
    if entry["seed_mean"]["n"] < 2:
        return f"{100 * mean['mean']:.0f}"
    return f"{100 * mean['mean']:.0f} [{100 * max(mean['low'], 0):.0f}, {100 * min(mean['high'], 1):.0f}]"


def markdown_table(entries: Sequence[dict[str, Any]], tasks: Sequence[str]) -> str:
    """Success % per task and overall (Wilson 95%), seed spread, NFE and latencies with ratios to flow NFE 10."""
    header = [
        "row",
        "seeds",
        "NFE",
        *[f"{t} %" for t in tasks],
        "all tasks %",
        "per-seed mean % [t 95%]",
        "action sampling ms",
        "ratio",
        "whole chunk ms",
        "ratio",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for e in entries:
        cells = [
            e["label"],
            str(len(e["seeds"])),
            _num(e.get("nfe"), 0),
            *[_pct(e["tasks"][t]) for t in tasks],
            _pct(e["overall"]),
            _seed_spread(e),
            _num(e.get("sampling_ms"), 1),
            _num(e.get("sampling_ms_ratio"), 2),
            _num(e.get("chunk_ms"), 1),
            _num(e.get("chunk_ms_ratio"), 2),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_success_vs_latency(entries: Sequence[dict[str, Any]], path: str | Path) -> Path | None:
    """Success (Wilson 95%) against action-sampling ms (cfvla rows) and whole-chunk ms (every row)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    timed = [e for e in entries if e.get("chunk_ms") is not None]
    if not timed:
        return None
    from matplotlib.ticker import ScalarFormatter

    fig, axes = plt.subplots(1, 2, figsize=(13, 5), sharey=True)
    colors = plt.get_cmap("tab20")(range(len(timed)))
    for ax, key, title in (
        (axes[0], "sampling_ms", "action sampling (cfvla rows)"),
        (axes[1], "chunk_ms", "whole action chunk (every row)"),
    ):
        for color, e in zip(colors, timed, strict=True):
            if e.get(key) is None:
                continue
            o = e["overall"]
            rate = 100 * o["rate"]
            err = [[rate - 100 * o["low"]], [100 * o["high"] - rate]]
            marker = "s" if e["policy_type"] != "cfvla" else "o"
            label = e["label"] if ax is axes[1] else None
            ax.errorbar(e[key], rate, yerr=err, fmt=marker, capsize=3, color=color, label=label, alpha=0.85)
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(ScalarFormatter())
        ax.tick_params(axis="x", which="minor", labelsize=7)
        ax.set_xlabel(f"{title}, ms (batch 1, CPU)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    axes[0].set_ylabel("success %, all tasks (Wilson 95%)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_success_per_task(entries: Sequence[dict[str, Any]], tasks: Sequence[str], path: str | Path) -> Path:
    """Grouped bars: success % per task and row with Wilson 95% error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(max(8, 1.1 * len(entries) * len(tasks) / 2), 4.8))
    width = 0.8 / max(len(entries), 1)
    x = np.arange(len(tasks))
    for i, e in enumerate(entries):
        rates = np.array([100 * e["tasks"][t]["rate"] for t in tasks])
        low = rates - np.array([100 * e["tasks"][t]["low"] for t in tasks])
        high = np.array([100 * e["tasks"][t]["high"] for t in tasks]) - rates
        ax.bar(
            x + (i - (len(entries) - 1) / 2) * width,
            rates,
            width,
            yerr=[low, high],
            capsize=2,
            label=e["label"],
        )
    ax.set_xticks(x, tasks)
    ax.set_ylabel("success % (Wilson 95%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def learning_curves(
    evaluations: Sequence[dict],
    curve: Sequence[dict],
    rows: Sequence[SimRow],
    tasks: Sequence[str],
    final_step: int | dict[str, int],
) -> dict[str, list[dict[str, Any]]]:
    """``{row: [{"step", "seeds", "tasks", "overall"}, ...]}``: success per saved checkpoint, pooled over seeds.

    The intermediate points come from the learning-curve evaluations (``curve_step`` in their config), the
    last from the final evaluations at ``final_step`` (or ``final_step[row]``: a fine-tuning ends later); each
    pools its tasks' episodes over the seeds present. Rows without a curve of their own (``SimRow.curve`` off:
    evaluation-only variants) are left out; a fine-tuning keeps its final point, where its base's curve continues.
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        if not row.curve and not row.init_from:
            continue
        by_step: dict[int, list[dict]] = {}
        for record in curve:
            if record["row"] == row.id:
                by_step.setdefault(int(record["config"]["curve_step"]), []).append(record)
        finals = [r for r in evaluations if r["row"] == row.id]
        if finals:
            by_step[final_step if isinstance(final_step, int) else final_step[row.id]] = finals
        points = []
        for step in sorted(by_step):
            records = sorted(by_step[step], key=lambda r: r["seed"])
            outcomes = {t: [o for r in records for o in r["result"]["tasks"][t]] for t in tasks}
            points.append(
                {
                    "step": step,
                    "seeds": [r["seed"] for r in records],
                    "tasks": {t: success_interval(o) for t, o in outcomes.items()},
                    "overall": success_interval([o for t in tasks for o in outcomes[t]]),
                }
            )
        if points:
            out[row.id] = points
    return out


def curve_seeds(points: Sequence[dict[str, Any]]) -> str:
    """Which training seeds a curve pools: ``"seed 0"``, ``"seeds 0, 1"``, or with ``"fewer at some steps"``."""
    seeds = sorted({s for p in points for s in p["seeds"]})
    text = ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(str(s) for s in seeds)
    return text + (", fewer at some steps" if any(set(p["seeds"]) != set(seeds) for p in points) else "")


def plot_learning_curves(
    curves: dict[str, list[dict[str, Any]]], labels: dict[str, str], path: str | Path
) -> Path | None:
    """Success % (all tasks, Wilson 95% band) against training steps, one line per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        return None
    fig, ax = plt.subplots(figsize=(9, 5))
    colors = plt.get_cmap("tab20")(range(len(curves)))
    for color, (row, points) in zip(colors, curves.items(), strict=True):
        steps = [p["step"] for p in points]
        rate = [100 * p["overall"]["rate"] for p in points]
        ax.plot(steps, rate, "o-", color=color, label=f"{labels.get(row, row)} ({curve_seeds(points)})")
        ax.fill_between(
            steps,
            [100 * p["overall"]["low"] for p in points],
            [100 * p["overall"]["high"] for p in points],
            color=color,
            alpha=0.12,
        )
    ax.set_xlabel("training steps")
    ax.set_ylabel("success %, all tasks (Wilson 95%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    # below the axes, so that long row labels do not squeeze the plot into a corner
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def curve_table(curves: dict[str, list[dict[str, Any]]], labels: dict[str, str], steps: Sequence[int]) -> str:
    """Markdown: one row per policy row, one column per checkpoint step (success % [Wilson 95%])."""
    rows = []
    for row, points in curves.items():
        at = {p["step"]: p for p in points}
        cells = [_pct(at[s]["overall"]) if s in at else "-" for s in steps]
        rows.append([f"{labels.get(row, row)} ({curve_seeds(points)})", *cells])
    return markdown_grid(["row", *[f"step {s}" for s in steps]], rows)
