import json

import pytest

from benchmarks.bypass_tier import aggregate
from benchmarks.verdicts import (
    COVERAGE_END,
    COVERAGE_START,
    END,
    README,
    START,
    Tier,
    cell,
    coverage_glance,
    coverage_verdicts,
    glance,
    tier_verdicts,
    with_table,
)


def write_results(path, rows):
    """A tier's results JSON whose aggregate holds ``rows``: {row: [successes per seed of 10 episodes]}."""
    evaluations = [
        {"row": row, "seed": seed, "result": {"successes": [True] * wins + [False] * (10 - wins)}}
        for row, per_seed in rows.items()
        for seed, wins in enumerate(per_seed)
    ]
    entries = [
        {"row": r, "label": r, "seeds": list(range(len(k))), "success": cell_of(k)} for r, k in rows.items()
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"aggregate": entries, "evaluations": evaluations}))


def cell_of(per_seed):
    from benchmarks.common.stats import success_cell

    return success_cell(sum(per_seed), 10 * len(per_seed)) | {"per_seed": [[k, 10] for k in per_seed]}


def test_the_results_verdicts_replace_the_fallbacks_and_the_fallbacks_fill_the_rest(tmp_path):
    write_results(tmp_path / "wide.json", {"cf": [1, 1, 2], "flow10": [9, 8, 9]})
    write_results(tmp_path / "narrow.json", {"cf": [5, 5, 5], "flow10": [5, 5, 6], "mip": [9, 9, 9]})
    tier = Tier("t", "wide.json", "success", fallback="narrow.json")
    verdicts = tier_verdicts(tier, tmp_path)
    assert (
        verdicts[("cf", "flow10")]["verdict"] == "below" and not verdicts[("cf", "flow10")]["from_fallback"]
    )
    assert verdicts[("cf", "mip")]["from_fallback"] and verdicts[("cf", "mip")]["verdict"] == "below"
    assert cell(verdicts[("cf", "mip")]).endswith("; 10 episodes per seed)")
    assert "episodes per seed" not in cell(verdicts[("cf", "flow10")])
    assert ("cf", "act") not in verdicts


def test_cells_name_the_verdict_the_rates_and_the_seeds_compared():
    base = {"a_rate": 0.06, "b_rate": 0.531, "p_value": 0.0004, "seeds": [[0, 1, 2], [0, 1, 2]]}
    assert cell(base | {"verdict": "below", "compared_seeds": [0, 1, 2]}) == "**below** (6 vs 53, p <0.001)"
    one_seed = base | {
        "verdict": "cannot say",
        "p_value": 0.2,
        "seeds": [[0], [0, 1, 2]],
        "compared_seeds": [0],
    }
    assert cell(one_seed) == "cannot say (6 vs 53, p 0.2; seed 0)"
    assert cell(None) == "-"


def test_glance_lists_only_pairs_some_tier_ran(tmp_path):
    write_results(tmp_path / "a.json", {"cf": [1, 2, 1], "flow10": [8, 9, 9], "act": [0, 0, 10]})
    table, data = glance(tmp_path, (Tier("A", "a.json", "success"),))
    assert table.splitlines()[0] == "| A vs B | A |"
    assert [line.split(" | ")[0] for line in table.splitlines()[2:]] == ["| cf vs flow NFE 10", "| cf vs ACT"]
    assert data["pairs"]["cf vs act"]["A"]["verdict"] == "cannot say"  # 0, 0 and all: the seeds disagree


def test_the_readme_tables_are_the_ones_the_committed_results_give():
    readme = README.read_text()
    for (table, _), start, end in ((glance(), START, END), (coverage_glance(), COVERAGE_START, COVERAGE_END)):
        assert start in readme and end in readme, f"README.md lost its {start} marker"
        assert with_table(readme, table, start, end) == readme, (
            "run: python benchmarks/verdicts.py --write-readme"
        )


def test_the_coverage_table_lists_the_reports_own_coverage_pairs_in_their_order(tmp_path):
    def report(name, pairs):
        verdicts = [
            {"a": a, "b": b, "a_rate": 0.2, "b_rate": 0.5, "p_value": 0.01, "verdict": "below"}
            | {"seeds": [[0], [0]], "compared_seeds": [0]}
            for a, b in pairs
        ]
        (tmp_path / name).mkdir()
        (tmp_path / name / "bypass_results.json").write_text(json.dumps({"coverage_pairs": verdicts}))

    report("gates_full", [("flow2", "flow10"), ("shortcut_ft2", "flow2")])
    report("gates_hidden_inner_full", [("flow1", "flow10"), ("flow2", "flow10")])
    assert set(coverage_verdicts(Tier("g", "gates_full/bypass_results.json", "success"), tmp_path)) == {
        ("flow2", "flow10"),
        ("shortcut_ft2", "flow2"),
    }
    table, data = coverage_glance(tmp_path)
    firsts = [line.split(" | ")[0] for line in table.splitlines()[2:]]
    assert firsts == [
        "| flow NFE 2 vs flow NFE 10",
        "| shortcut, flow -> shortcut recipe vs flow NFE 2",
        "| flow NFE 1 vs flow NFE 10",
    ]
    assert (
        "| flow NFE 1 vs flow NFE 10 | - | - | **below** (20 vs 50, p 0.01) | - |" in table
    )  # tiers not run: -
    assert list(data["pairs"]["flow2 vs flow10"]) == ["gates", "hidden inner"]


def test_a_readme_without_markers_is_refused():
    with pytest.raises(ValueError, match="verdicts:start"):
        with_table("# no table here\n", "| a |\n")


def test_the_aggregate_the_tiers_write_is_what_glance_reads(tmp_path):
    # the bypass tier's own aggregate (not a hand-made one) goes through tier_verdicts
    from benchmarks.bypass.runner import tier_row

    evaluations = [
        {"row": row, "seed": seed, "result": {"successes": [wins > i for i in range(10)], "episodes": []}}
        for row, wins_per_seed in {"cf": (0, 1, 0), "flow10": (9, 9, 8)}.items()
        for seed, wins in enumerate(wins_per_seed)
    ]
    for record in evaluations:
        record["result"]["episodes"] = [
            {"outcome": "success" if s else "collision", "route": 1 if s else 0}
            for s in record["result"]["successes"]
        ]
    entries = aggregate(evaluations, [tier_row("cf"), tier_row("flow10")], (-1, 1))
    (tmp_path / "r.json").write_text(json.dumps({"aggregate": entries}))
    verdicts = tier_verdicts(Tier("t", "r.json", "success"), tmp_path)
    assert verdicts[("cf", "flow10")]["verdict"] == "below"
