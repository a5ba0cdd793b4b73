"""PNG of sampled trajectories per row for one observation per task (matplotlib, imported lazily)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def plot_samples(
    records: Sequence[dict],
    path: str | Path,
    row_labels: dict[str, str],
    seed: int,
    observation: str = "0",
) -> Path | None:
    """Grid (task x row): the ground-truth modes (black) and each row's sampled chunks for one observation.

    Uses the samples stored in the per-run records of ``seed``; returns ``None`` when there is nothing to plot.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = [r for r in records if r["seed"] == seed and observation in r["result"].get("plot", {})]
    if not chosen:
        return None
    groups = list(dict.fromkeys(r["group"] for r in chosen))
    rows = list(dict.fromkeys(r["row"] for r in chosen))
    fig, axes = plt.subplots(
        len(groups), len(rows), figsize=(2.3 * len(rows), 2.5 * len(groups)), squeeze=False
    )
    by_cell = {(r["group"], r["row"]): r for r in chosen}
    for gi, group in enumerate(groups):
        for ri, row in enumerate(rows):
            ax = axes[gi][ri]
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_aspect("equal")
            ax.set_xlim(-1.3, 1.3)
            ax.set_ylim(-1.3, 1.3)
            record = by_cell.get((group, row))
            if record is None:
                ax.set_axis_off()
                continue
            plot = record["result"]["plot"][observation]
            samples = np.asarray(plot["samples"])  # (N, H, 2)
            for mode in np.asarray(plot["modes"]):
                ax.plot(mode[:, 0], mode[:, 1], color="black", linewidth=1.4, linestyle="--", zorder=2)
            for chunk in samples:
                ax.plot(chunk[:, 0], chunk[:, 1], color="tab:blue", alpha=0.25, linewidth=0.8, zorder=3)
            ax.scatter(samples[:, -1, 0], samples[:, -1, 1], s=5, color="tab:red", alpha=0.6, zorder=4)
            res = record["result"]
            ax.set_title(
                f"{row_labels.get(row, row)}\ncov {res['coverage']:.2f} valid {res['valid_share']:.2f}",
                fontsize=7,
            )
            if ri == 0:
                ax.set_ylabel(f"{group}", fontsize=9)
    fig.suptitle(
        f"{len(samples)} sampled chunks per panel (blue, red dot = last step) vs the ground-truth modes (dashed), "
        f"all starting at the origin; one observation, seed {seed}",
        fontsize=9,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
