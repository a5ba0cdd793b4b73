"""Which pairs of a tier's main rows its data separates: the plain statement each tier's README gives.

Two rows are *separated* when they ran on the same training seeds, each one's success rate lies outside the
other's Wilson 95% interval (the criterion the benchmark issue sizes the tiers by: a 15-point difference must
clear both intervals), **and** a two-proportion z-test gives a two-sided p < 0.05. Anything else is "cannot say",
never "equal": overlapping intervals do not show that two methods are the same.

The z-test pools each row's episodes over its training seeds, but episodes of one seed share one checkpoint, so
they are not independent. Each row's binomial variance is therefore scaled by its between-seed overdispersion
``phi = max(1, X^2 / (S - 1))``, with ``X^2`` Pearson's chi-square of its S per-seed counts against its pooled
rate (a quasi-binomial model; ``phi = 1`` with one seed, which then cannot show seed spread at all):
``z = (p_a - p_b) / sqrt(p (1 - p) (phi_a / n_a + phi_b / n_b))``, ``p`` the rate of both rows together. The
interval criterion alone would be more liberal than the test: 80 of 100 against 71 of 100 clears both intervals
at p = 0.14.

Two rows that ran different training seeds are compared on the seeds both ran (their rates, intervals and test
then come from those seeds' episodes only, and the table says so); with no seed in common, "cannot say".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from statistics import NormalDist
from typing import Any

from benchmarks.common.stats import success_cell

# (a, b): cf against the baselines, and each NFE-2 shortcut against those and against cf (the fine-tuning with one
# teacher step per target is the state tier's best shortcut so far).
_SHORTCUTS = ("shortcut2", "shortcut_ft2", "shortcut_ftcoarse2")
PEERS = ("flow10", "flow2", "mip", "act", "diffusion")  # the baselines cf and each shortcut are compared with
MAIN_PAIRS: tuple[tuple[str, str], ...] = (
    *(("cf", peer) for peer in PEERS),
    *((shortcut, peer) for shortcut in _SHORTCUTS for peer in ("cf", *PEERS)),
    # the EMA of the weights (bypass tier): against the same checkpoint's trained weights, and against flow
    ("flow10_ema", "flow10_ema_raw"),
    ("shortcut2_ema", "shortcut2_ema_raw"),
    ("shortcut2_ema", "flow10_ema"),
    ("shortcut2_ema", "flow10"),
    ("shortcut_ftlong2", "shortcut_ft2"),
    ("shortcut_ftlong2", "flow10"),
    # the fine-tuning with its flow-map rows on the NFE-2 steps only: against the recipe and the flow it distils
    *(
        (row, peer)
        for row in ("shortcut_ftnfe2", "shortcut_ftnfeall2", "shortcut_ftnfeall1")
        for peer in ("shortcut_ft2", "flow10", "flow2", "cf")
    ),
    ("shortcut_ftnfeall1", "flow1"),
    ("shortcut_ftnfeall1", "shortcut_ft1"),  # NFE 1 of the recipe's checkpoint
    ("shortcut_ftnfeall1", "shortcut_ftnfeall2"),
    # on-policy distillation: against the same fine-tuning on the demos only, the flow it distils, and cf
    *((f"shortcut_ftonpol{k}", peer) for k in (1, 2) for peer in (f"shortcut_ftnfeall{k}", "flow10", "cf")),
    ("shortcut_ftonpol1", "flow1"),
    ("shortcut_ftonpol2", "flow2"),
    ("shortcut_emat2_ema", "shortcut2_ema"),
    ("shortcut_emat2_ema_raw", "shortcut2_ema_raw"),  # what the EMA targets did to the trained weights
    ("shortcut_emat2_ema", "flow10_ema"),
    ("shortcut_ft_ema2", "shortcut_ft_ema2_raw"),
    ("shortcut_ft_ema2", "flow10_ema"),
    # more steps from the fine-tuned shortcut, and the CF ablations
    ("shortcut_ft4", "flow10"),
    ("shortcut_ft4", "cf"),
    ("cf_release", "cf"),
    ("cf_no_phase1", "cf"),
    # MIP (one network, two passes, no noise) against flow matching on the same network
    ("mip", "flow10"),
    ("mip", "flow2"),
)


ALPHA = 0.05
RULE = (  # the rule above in one line, for reports
    "separated (above / below): each row's rate outside the other's Wilson 95% interval and the seed-adjusted "
    "two-proportion z-test p < 0.05 (benchmarks/common/pairs.py); else cannot say"
)


def overdispersion(per_seed: Sequence[Sequence[int]]) -> float:
    """``max(1, X^2 / (S - 1))`` of per-seed ``(successes, episodes)`` counts (module docstring); 1 for one seed."""
    k, n = sum(c[0] for c in per_seed), sum(c[1] for c in per_seed)
    if len(per_seed) < 2 or k in (0, n):
        return 1.0
    rate = k / n
    chi2 = sum((ki - ni * rate) ** 2 / (ni * rate * (1 - rate)) for ki, ni in per_seed)
    return max(1.0, chi2 / (len(per_seed) - 1))


def two_proportion_p(k_a: int, n_a: int, k_b: int, n_b: int, phi_a: float = 1.0, phi_b: float = 1.0) -> float:
    """Two-sided p of the z-test for ``k_a / n_a`` against ``k_b / n_b``, variances scaled by ``phi`` (1.0 when
    undefined: no variance at all)."""
    pooled = (k_a + k_b) / (n_a + n_b)
    se = math.sqrt(pooled * (1 - pooled) * (phi_a / n_a + phi_b / n_b))
    if se == 0:
        return 1.0
    return 2 * (1 - NormalDist().cdf(abs(k_a / n_a - k_b / n_b) / se))


def cell_p(a: Mapping[str, Any], b: Mapping[str, Any]) -> float:
    """The test of two success cells (``successes``, ``episodes`` and, when known, ``per_seed`` counts)."""
    phi_a, phi_b = (overdispersion(c.get("per_seed") or [[c["successes"], c["episodes"]]]) for c in (a, b))
    return two_proportion_p(a["successes"], a["episodes"], b["successes"], b["episodes"], phi_a, phi_b)


def separated(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    """``"above"`` / ``"below"`` (``a`` against ``b``) when the data separates them (module docstring), else
    ``"cannot say"``. ``a`` and ``b`` hold ``successes``, ``episodes``, ``rate``, ``low``, ``high`` and
    optionally ``per_seed``."""
    if cell_p(a, b) >= ALPHA:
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
    for row in {r for pair in pairs for r in pair if r in by_row}:
        seeds = by_row[row]["seeds"]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"row {row!r} lists a training seed twice ({seeds}): one result per seed")
    verdicts = []
    for a, b in pairs:
        if a in by_row and b in by_row:
            seeds_a, seeds_b = by_row[a]["seeds"], by_row[b]["seeds"]
            cell_a, cell_b = by_row[a][key], by_row[b][key]
            shared = sorted(set(seeds_a) & set(seeds_b))
            compared = sorted(seeds_a) == sorted(seeds_b)
            if not compared and shared and _has_per_seed(cell_a, seeds_a) and _has_per_seed(cell_b, seeds_b):
                # A row that has run more seeds than its partner is compared on the seeds both ran.
                cell_a, cell_b = _on_seeds(cell_a, seeds_a, shared), _on_seeds(cell_b, seeds_b, shared)
                compared = True
            verdicts.append(
                {
                    "a": a,
                    "b": b,
                    "a_label": by_row[a]["label"],
                    "b_label": by_row[b]["label"],
                    "a_rate": cell_a["rate"],
                    "b_rate": cell_b["rate"],
                    "seeds": [seeds_a, seeds_b],
                    "compared_seeds": shared if compared else [],
                    "verdict": separated(cell_a, cell_b) if compared else "different seeds",
                    "p_value": cell_p(cell_a, cell_b) if compared else None,
                }
            )
    return verdicts


def _has_per_seed(cell: Mapping[str, Any], seeds: Sequence[int]) -> bool:
    return len(cell.get("per_seed") or []) == len(seeds)


def _on_seeds(cell: Mapping[str, Any], seeds: Sequence[int], keep: Sequence[int]) -> dict[str, Any]:
    """``cell`` restricted to the training seeds ``keep`` (its ``per_seed`` counts are in ``seeds`` order)."""
    per_seed = [counts for seed, counts in zip(seeds, cell["per_seed"], strict=True) if seed in keep]
    return success_cell(sum(c[0] for c in per_seed), sum(c[1] for c in per_seed)) | {"per_seed": per_seed}


def format_p(p: float) -> str:
    """Three significant figures, and ``<0.001`` below that (a p of 0.0496 must not print as 0.050)."""
    return "<0.001" if p < 0.001 else f"{p:.3g}"


def pairs_table(verdicts: Sequence[dict[str, Any]]) -> str:
    """A markdown table: the two rows, their success %, and whether the data separates them."""
    lines = [
        "| row A | row B | A % | B % | the data says | z-test p (seed-adjusted) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    words = {
        "above": "separated: A above B",
        "below": "separated: A below B",
        "cannot say": "cannot say",
        "different seeds": "cannot say (not the same training seeds)",
    }
    for v in verdicts:
        says = words[v["verdict"]]
        if v["verdict"] != "different seeds" and set(v["seeds"][0]) != set(v["seeds"][1]):
            shared = v["compared_seeds"]
            seeds = ("seed " if len(shared) == 1 else "seeds ") + ", ".join(str(s) for s in shared)
            says += f" ({seeds} only, the ones both rows ran; the rates are theirs)"
        lines.append(
            f"| {v['a_label']} | {v['b_label']} | {100 * v['a_rate']:.0f} | {100 * v['b_rate']:.0f} | "
            f"{says} | {'-' if v['p_value'] is None else format_p(v['p_value'])} |"
        )
    return "\n".join(lines) + "\n"
