"""Which pairs of a tier's main rows its data separates: the plain statement each tier's README gives.

Two rows are *separated* when each one's success rate lies outside the other's Wilson 95% interval (the
criterion the benchmark issue sizes the tiers by: a 15-point difference must clear both intervals) **and** the
pooled two-proportion z-test on the same episodes gives a two-sided p < 0.05. The interval criterion alone is
more liberal than that test (it needs the gap to exceed 1.96 times the larger standard error, the test 1.96 times
the root of their squares' sum): 80 of 100 against 71 of 100 clears both intervals at p = 0.14. Anything else is
"cannot say", never "equal": overlapping intervals do not show that two methods are the same. Both pool the
episodes over training seeds and so leave out the spread between seeds, which the tiers report on their own.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from statistics import NormalDist
from typing import Any

# (a, b): cf against the baselines, and each NFE-2 shortcut against those and against cf.
_SHORTCUTS = ("shortcut2", "shortcut_ft2")
_PEERS = ("flow10", "flow2", "mip", "act")
MAIN_PAIRS: tuple[tuple[str, str], ...] = (
    *(("cf", peer) for peer in _PEERS),
    *((shortcut, peer) for shortcut in _SHORTCUTS for peer in ("cf", *_PEERS)),
)


ALPHA = 0.05


def two_proportion_p(k_a: int, n_a: int, k_b: int, n_b: int) -> float:
    """Two-sided p-value of the pooled z-test for ``k_a / n_a`` against ``k_b / n_b`` (1.0 when undefined)."""
    pooled = (k_a + k_b) / (n_a + n_b)
    se = math.sqrt(pooled * (1 - pooled) * (1 / n_a + 1 / n_b))
    if se == 0:
        return 1.0
    return 2 * (1 - NormalDist().cdf(abs(k_a / n_a - k_b / n_b) / se))


def separated(a: Mapping[str, float], b: Mapping[str, float]) -> str:
    """``"above"`` / ``"below"`` (``a`` against ``b``) when the data separates them (module docstring), else
    ``"cannot say"``. ``a`` and ``b`` hold ``successes``, ``episodes``, ``rate``, ``low`` and ``high``."""
    if two_proportion_p(a["successes"], a["episodes"], b["successes"], b["episodes"]) >= ALPHA:
        return "cannot say"
    if a["rate"] > b["high"] and b["rate"] < a["low"]:
        return "above"
    if a["rate"] < b["low"] and b["rate"] > a["high"]:
        return "below"
    return "cannot say"


def pair_verdicts(
    entries: Sequence[dict[str, Any]], key: str, pairs: Sequence[tuple[str, str]] = MAIN_PAIRS
) -> list[dict[str, Any]]:
    """One verdict per pair whose two rows both have results.

    ``entries[i][key]`` is a row's success cell: ``successes``, ``episodes``, ``rate``, ``low``, ``high``.
    """
    by_row = {e["row"]: e for e in entries}
    verdicts = []
    for a, b in pairs:
        if a in by_row and b in by_row:
            cell_a, cell_b = by_row[a][key], by_row[b][key]
            verdicts.append(
                {
                    "a": a,
                    "b": b,
                    "a_label": by_row[a]["label"],
                    "b_label": by_row[b]["label"],
                    "a_rate": cell_a["rate"],
                    "b_rate": cell_b["rate"],
                    "verdict": separated(cell_a, cell_b),
                    "p_value": two_proportion_p(
                        cell_a["successes"], cell_a["episodes"], cell_b["successes"], cell_b["episodes"]
                    ),
                }
            )
    return verdicts


def pairs_table(verdicts: Sequence[dict[str, Any]]) -> str:
    """A markdown table: the two rows, their success %, and whether the data separates them."""
    lines = [
        "| row A | row B | A % | B % | the data says | z-test p |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    words = {"above": "separated: A above B", "below": "separated: A below B", "cannot say": "cannot say"}
    for v in verdicts:
        lines.append(
            f"| {v['a_label']} | {v['b_label']} | {100 * v['a_rate']:.0f} | {100 * v['b_rate']:.0f} | "
            f"{words[v['verdict']]} | {v['p_value']:.3f} |"
        )
    return "\n".join(lines) + "\n"
