import json

import pytest

from benchmarks.budget_compare import compare, main
from benchmarks.common.stats import success_cell


def entry(row, per_seed, seeds=None, episodes=100):
    """A sim tier aggregate entry: ``per_seed`` successes of ``episodes`` each, on ``seeds`` (default 0..)."""
    seeds = list(range(len(per_seed))) if seeds is None else seeds
    overall = success_cell(sum(per_seed), episodes * len(per_seed)) | {
        "per_seed": [[k, episodes] for k in per_seed]
    }
    return {"row": row, "label": f"label {row}", "seeds": seeds, "overall": overall}


def write_tier(folder, steps, entries):
    folder.mkdir(parents=True)
    (folder / "sim_results.json").write_text(json.dumps({"settings": {"steps": steps}, "aggregate": entries}))
    return folder


def test_a_clear_gain_is_above_and_a_small_one_cannot_say():
    long = {"aggregate": [entry("flow10", [90, 91, 89]), entry("cf", [72, 75, 71])]}
    short = {"aggregate": [entry("flow10", [60, 62, 58]), entry("cf", [70, 74, 72])]}
    by_row = {r["row"]: r for r in compare(long, short)}
    assert by_row["flow10"]["verdict"] == "above" and by_row["flow10"]["p_value"] < 0.05
    assert by_row["cf"]["verdict"] == "cannot say"
    assert by_row["flow10"]["per_seed_difference_points"] == pytest.approx({0: 30, 1: 29, 2: 31})


def test_only_the_seeds_both_ran_are_compared():
    long = {"aggregate": [entry("flow10", [80, 10], seeds=[0, 1])]}
    short = {"aggregate": [entry("flow10", [80, 80, 80], seeds=[0, 2, 3])]}
    (result,) = compare(long, short)
    assert result["seeds"] == [0]
    assert result["long_rate"] == pytest.approx(0.8) and result["verdict"] == "cannot say"
    assert result["per_seed_difference_points"] == {0: 0}


def test_a_row_missing_from_one_run_is_refused_by_name():
    long = {"aggregate": [entry("flow10", [80])]}
    short = {"aggregate": [entry("flow10", [70]), entry("cf", [70])]}
    with pytest.raises(SystemExit, match="rows \\['cf'\\] are not in both runs"):
        compare(long, short, ["cf"])


def test_main_writes_the_table_and_json(tmp_path, capsys):
    long = write_tier(tmp_path / "long", 12000, [entry("flow10", [90, 91, 89])])
    short = write_tier(tmp_path / "short", 6000, [entry("flow10", [60, 62, 58])])
    main([str(long), str(short), "--out", str(tmp_path / "out")])
    printed = capsys.readouterr().out
    assert "| label flow10 | 0,1,2 | 90.0 | 60.0 | **above**" in printed
    record = json.loads((tmp_path / "out" / "budget_compare.json").read_text())
    assert record["long"] == "12000 steps" and record["short"] == "6000 steps"
    assert record["rows"][0]["verdict"] == "above"


def test_a_folder_without_results_names_the_fix(tmp_path):
    with pytest.raises(SystemExit, match=r"sim_tier\.py --out"):
        main([str(tmp_path), str(tmp_path)])
