"""The main pairs on every closed-loop tier at a glance: which pairs each tier's committed results separate.

    python benchmarks/verdicts.py                 # print the table, write results/verdicts.{md,json}
    python benchmarks/verdicts.py --write-readme  # also put the table into README.md between its markers
    python benchmarks/verdicts.py --results-root DIR  # the tiers of a run_benchmark.py --out-root DIR

Reads only the committed results JSON of each tier (``TIERS``) and applies the tiers' own rule
(``benchmarks/common/pairs.py``: each rate outside the other's Wilson 95% interval and the seed-adjusted z-test
p < 0.05) to one list of pairs (``GLANCE_PAIRS``), so that every column asks the same questions. A cell is ``-``
where a tier did not run both rows (or did not run: a results file that is not there is skipped). Nothing is
trained or evaluated.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common.pairs import PEERS, RULE, format_p, pair_verdicts  # noqa: E402
from benchmarks.common.results import markdown_grid  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
START, END = "<!-- verdicts:start -->", "<!-- verdicts:end -->"
COVERAGE_START, COVERAGE_END = "<!-- coverage:start -->", "<!-- coverage:end -->"


@dataclass(frozen=True)
class Tier:
    """One column: a results JSON (relative to ``benchmarks/results``) and the aggregate cell its rows compare."""

    name: str
    results: str
    key: str
    fallback: str | None = None  # where the results lack a pair's rows, the pair is read from this JSON


TIERS = (
    Tier("MetaWorld state", "sim_state/sim_results.json", "overall"),
    Tier(
        "bypass",
        "bypass_full_episodes100/bypass_results.json",
        "success",
        fallback="bypass_full/bypass_results.json",
    ),
    Tier("gates", "gates_full/bypass_results.json", "success"),
    Tier("closed gates (probe)", "gates_closed_probe/bypass_results.json", "success"),
    Tier("hidden inner", "gates_hidden_inner_full/bypass_results.json", "success"),
    Tier("hidden outer (mirror)", "gates_hidden_outer_full/bypass_results.json", "success"),
)
# The gates tasks' mode coverage: outer-gate passes as a share of each row's committed episodes (with closing
# gates, of the all-open episodes only), as each report compares it (its ``coverage_pairs``).
COVERAGE_TIERS = tuple(t for t in TIERS if t.results.startswith("gates"))

# The benchmark issue's main pairs (cf against flow NFE 10 / NFE 2, mip, ACT; the shortcut against each), with
# LeRobot's diffusion beside ACT, for the four NFE-2 shortcuts the tiers run.
SHORTCUTS = {
    "shortcut_ft2": "shortcut, flow -> shortcut recipe",
    "shortcut_ftnfeall2": "shortcut, NFE-2 map (`shortcut_map_nfe=2`)",
    "shortcut_ftcoarse2": "shortcut, recipe with one teacher step per target",
    "shortcut2": "shortcut, from scratch",
}
GLANCE_PAIRS = (
    *(("cf", peer) for peer in PEERS),
    *((s, peer) for s in SHORTCUTS for peer in ("cf", *PEERS)),
)
NAMES = {
    "cf": "cf",
    "flow10": "flow NFE 10",
    "flow2": "flow NFE 2",
    "mip": "mip",
    "act": "ACT",
    "diffusion": "diffusion",
    **SHORTCUTS,
    "flow1": "flow NFE 1",
    "shortcut_ft1": "shortcut recipe, NFE 1",
    "shortcut_ft4": "shortcut recipe, NFE 4",
    "shortcut_ftnfeall1": "shortcut, NFE-1 map",
}


def tier_verdicts(tier: Tier, root: Path = RESULTS) -> dict[tuple[str, str], dict]:
    """``{(a, b): verdict}`` for the ``GLANCE_PAIRS`` whose rows the tier's results hold (``pair_verdicts``), each
    with its ``source`` file, ``from_fallback`` and ``episodes_per_seed`` (of row a, over the seeds compared)."""
    out: dict[tuple[str, str], dict] = {}
    sources = [tier.results] if tier.fallback is None else [tier.fallback, tier.results]
    for source in sources:  # the results' verdicts replace the fallback's; a tier not run has no file
        if not (root / source).is_file():
            continue
        entries = json.loads((root / source).read_text())["aggregate"]
        by_row = {e["row"]: e for e in entries}
        for verdict in pair_verdicts(entries, tier.key, GLANCE_PAIRS):
            row = by_row[verdict["a"]]
            extra = {
                "source": source,
                "from_fallback": source == tier.fallback,
                "episodes_per_seed": row[tier.key]["episodes"] // max(1, len(row["seeds"])),
            }
            out[(verdict["a"], verdict["b"])] = verdict | extra
    return out


def cell(verdict: dict | None) -> str:
    """``**below** (6 vs 53, p <0.001)``, ``cannot say (...)``, or ``-`` when the tier lacks a row; the seeds
    compared when the rows ran different ones, and the episodes per seed when read from the tier's fallback."""
    if verdict is None:
        return "-"
    notes = [f"{verdict['episodes_per_seed']} episodes per seed"] if verdict.get("from_fallback") else []
    if verdict["verdict"] == "different seeds":
        return f"cannot say (not the same training seeds{''.join('; ' + n for n in notes)})"
    seeds = verdict["compared_seeds"]
    if set(verdict["seeds"][0]) != set(verdict["seeds"][1]):
        notes.insert(0, ("seed " if len(seeds) == 1 else "seeds ") + ",".join(map(str, seeds)))
    word = f"**{verdict['verdict']}**" if verdict["verdict"] in ("above", "below") else verdict["verdict"]
    rates = f"{100 * verdict['a_rate']:.0f} vs {100 * verdict['b_rate']:.0f}"
    return f"{word} ({rates}, p {format_p(verdict['p_value'])}{''.join('; ' + n for n in notes)})"


def coverage_verdicts(tier: Tier, root: Path = RESULTS) -> dict[tuple[str, str], dict]:
    """``{(a, b): verdict}``: the mode-coverage pairs the tier's report compared (``coverage_pairs``)."""
    path = root / tier.results
    if not path.is_file():
        return {}
    return {(v["a"], v["b"]): v for v in json.loads(path.read_text()).get("coverage_pairs", [])}


def glance(
    root: Path = RESULTS,
    tiers: tuple[Tier, ...] = TIERS,
    read: Callable[[Tier, Path], dict[tuple[str, str], dict]] = tier_verdicts,
    order: tuple[tuple[str, str], ...] | None = GLANCE_PAIRS,
) -> tuple[str, dict]:
    """The markdown table (one line per pair some tier has, one column per tier) and its JSON form: ``read``
    gives each tier's verdicts; the pairs come in ``order`` (``None``: as the tiers list them)."""
    verdicts = {t.name: read(t, root) for t in tiers}
    listed = list(dict.fromkeys(p for v in verdicts.values() for p in v)) if order is None else order
    pairs = [p for p in listed if any(p in v for v in verdicts.values())]
    table = markdown_grid(
        ["A vs B", *[t.name for t in tiers]],
        (
            [f"{NAMES.get(a, a)} vs {NAMES.get(b, b)}", *(cell(verdicts[t.name].get((a, b))) for t in tiers)]
            for a, b in pairs
        ),
    )
    data = {
        "rule": RULE,
        "tiers": {t.name: {"results": t.results, "fallback": t.fallback} for t in tiers},
        "pairs": {
            f"{a} vs {b}": {name: v.get((a, b)) for name, v in verdicts.items() if (a, b) in v}
            for a, b in pairs
        },
    }
    return table, data


def coverage_glance(root: Path = RESULTS) -> tuple[str, dict]:
    """``glance`` of the gates tasks' mode-coverage pairs."""
    return glance(root, COVERAGE_TIERS, coverage_verdicts, order=None)


def with_table(readme: str, table: str, start: str = START, end: str = END) -> str:
    """``readme`` with the text between its ``start`` and ``end`` markers replaced by ``table``."""
    pattern = re.compile(re.escape(start) + r"\n.*?" + re.escape(end), re.S)
    if not pattern.search(readme):
        raise ValueError(f"README.md has no {start} ... {end} block to write the table into")
    return pattern.sub(lambda _: f"{start}\n{table}{end}", readme, count=1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--write-readme", action="store_true", help="put the table into README.md too")
    parser.add_argument(
        "--results-root",
        type=Path,
        default=RESULTS,
        help="the folder holding the tiers' results folders (default benchmarks/results, the committed results)",
    )
    args = parser.parse_args(argv)
    table, data = glance(args.results_root)
    coverage, coverage_data = coverage_glance(args.results_root)
    text = f"## Success\n\n{table}\n## Mode coverage (gates tasks: outer-gate share of passes)\n\n{coverage}"
    (args.results_root / "verdicts.md").write_text(text)
    both = {"success": data, "mode_coverage": coverage_data}
    (args.results_root / "verdicts.json").write_text(json.dumps(both, indent=1))
    if args.write_readme:
        readme = with_table(README.read_text(), table)
        README.write_text(with_table(readme, coverage, COVERAGE_START, COVERAGE_END))
    print(text)


if __name__ == "__main__":
    main()
