"""Pair verdicts: separated only when each row's rate is outside the other's Wilson interval and p < 0.05."""

import pytest

from benchmarks.common.pairs import (
    MAIN_PAIRS,
    format_p,
    overdispersion,
    pair_verdicts,
    pairs_table,
    separated,
    two_proportion_p,
)
from benchmarks.common.stats import wilson_interval


def cell(k: int, n: int, per_seed: list[list[int]] | None = None) -> dict:
    interval = wilson_interval(k, n)
    out = {"successes": k, "episodes": n, "rate": interval.mean, "low": interval.low, "high": interval.high}
    return out | ({"per_seed": per_seed} if per_seed else {})


def test_each_rate_must_lie_outside_the_others_interval():
    assert separated(cell(91, 100), cell(71, 100)) == "above"
    assert separated(cell(71, 100), cell(91, 100)) == "below"
    assert separated(cell(91, 100), cell(80, 100)) == "above"  # 80 < 84 (cf's low) and 91 > 87 (mip's high)
    assert separated(cell(91, 100), cell(86, 100)) == "cannot say"  # 86 lies inside cf's [84, 95]
    assert separated(cell(3, 10), cell(3, 10)) == "cannot say"
    assert separated(cell(60, 100), cell(45, 100)) == "above"  # the 15 points at 100 episodes
    assert separated(cell(6, 10), cell(45, 100)) == "cannot say"  # ... but not at 10 against 100


def test_the_z_test_p_value():
    assert abs(two_proportion_p(91, 100, 80, 100) - 0.0275) < 0.001  # z = 0.11 / 0.0498 = 2.21
    assert two_proportion_p(5, 10, 5, 10) == 1.0
    assert two_proportion_p(0, 10, 0, 10) == 1.0  # no variance at all: nothing to reject


def test_clearing_both_intervals_is_not_enough_without_the_test():
    a, b = cell(80, 100), cell(71, 100)  # the state tier's mip vs flow NFE 10, seed 0
    assert a["rate"] > b["high"] and b["rate"] < a["low"]
    assert two_proportion_p(80, 100, 71, 100) > 0.1
    assert separated(a, b) == "cannot say"


def test_one_sided_overlap_is_not_a_separation():
    # a's rate is outside b's interval but b's rate lies inside a's wide one
    a, b = cell(9, 10), cell(60, 100)
    assert a["rate"] > b["high"] and a["low"] < b["rate"]
    assert separated(a, b) == "cannot say"


def test_verdicts_cover_the_pairs_whose_rows_both_ran_and_the_table_says_them():
    entries = [
        {"row": "cf", "label": "cf (full, NFE 2)", "seeds": [0], "overall": cell(91, 100)},
        {"row": "flow10", "label": "flow NFE 10", "seeds": [0], "overall": cell(71, 100)},
        {"row": "mip", "label": "mip", "seeds": [0], "overall": cell(80, 100)},
        {"row": "act", "label": "LeRobot ACT", "seeds": [0, 1], "overall": cell(20, 200)},
    ]
    verdicts = pair_verdicts(entries, "overall")
    assert [(v["a"], v["b"], v["verdict"]) for v in verdicts] == [
        ("cf", "flow10", "above"),
        ("cf", "mip", "above"),
        ("cf", "act", "different seeds"),
        ("mip", "flow10", "cannot say"),  # clears both intervals, not the test
    ]
    assert ("shortcut2", "cf") in MAIN_PAIRS and ("cf", "act") in MAIN_PAIRS
    assert ("shortcut_ftcoarse2", "flow10") in MAIN_PAIRS and len(set(MAIN_PAIRS)) == len(MAIN_PAIRS)
    table = pairs_table(verdicts)
    assert "| cf (full, NFE 2) | flow NFE 10 | 91 | 71 | separated: A above B | <0.001 |" in table
    assert "| cf (full, NFE 2) | mip | 91 | 80 | separated: A above B | 0.0272 |" in table
    assert (
        "| cf (full, NFE 2) | LeRobot ACT | 91 | 10 | cannot say (not the same training seeds) | - |" in table
    )


def test_seeds_that_disagree_widen_the_test():
    assert overdispersion([[10, 20]]) == 1.0  # one seed: no spread to see
    assert overdispersion([[5, 20], [6, 20]]) == 1.0  # less spread than binomial: never narrower
    assert overdispersion([[0, 20], [0, 20]]) == 1.0
    phi = overdispersion([[1, 20], [10, 20]])  # the bypass tier's cf seeds
    assert 9 < phi < 11
    # cf 11/40 (seeds 1 and 10 of 20) against 23/40 (seeds 11 and 12): pooled, p ~ 0.007; with cf's spread ~ 0.2
    cf, other = cell(11, 40, [[1, 20], [10, 20]]), cell(23, 40, [[11, 20], [12, 20]])
    assert two_proportion_p(23, 40, 11, 40) < 0.01
    assert separated(other, cf) == "cannot say"
    steady = cell(11, 40, [[5, 20], [6, 20]])
    assert separated(other, steady) == "above"


def test_p_values_print_without_rounding_across_the_threshold():
    assert format_p(0.0496) == "0.0496" and format_p(0.0004) == "<0.001" and format_p(0.14) == "0.14"


def test_rows_with_more_seeds_are_compared_on_the_seeds_both_ran():
    entries = [
        # seed 0: 91/100 against 71/100 (separated); seed 1 of cf alone is 20/100 and must not count
        {"row": "cf", "label": "cf", "seeds": [0, 1], "overall": cell(111, 200, [[91, 100], [20, 100]])},
        {"row": "flow10", "label": "flow NFE 10", "seeds": [0], "overall": cell(71, 100, [[71, 100]])},
        {"row": "mip", "label": "mip", "seeds": [2], "overall": cell(80, 100, [[80, 100]])},
    ]
    verdicts = {(v["a"], v["b"]): v for v in pair_verdicts(entries, "overall")}
    on_seed_0 = verdicts[("cf", "flow10")]
    assert on_seed_0["verdict"] == "above" and on_seed_0["compared_seeds"] == [0]
    assert on_seed_0["a_rate"] == 0.91  # the shared seed's rate, not the pooled 0.555
    assert verdicts[("cf", "mip")]["verdict"] == "different seeds"  # no seed in common
    assert verdicts[("cf", "mip")]["p_value"] is None  # no test of different seeds' episodes
    table = pairs_table(list(verdicts.values()))
    assert "| cf | flow NFE 10 | 91 | 71 | separated: A above B (seed 0 only, the ones both rows ran" in table
    assert "| cf | mip | 56 | 80 | cannot say (not the same training seeds) | - |" in table


def test_the_shared_seeds_are_matched_by_seed_not_by_position():
    cf = {"row": "cf", "label": "cf", "seeds": [0, 1], "overall": cell(111, 200, [[91, 100], [20, 100]])}
    entries = [
        cf,
        # seed 1 only: cf's second entry (20/100) is the one to compare
        {"row": "flow2", "label": "flow NFE 2", "seeds": [1], "overall": cell(74, 100, [[74, 100]])},
        # the same seeds listed in another order: compared as they are, no note
        {"row": "act", "label": "ACT", "seeds": [1, 0], "overall": cell(20, 200, [[5, 100], [15, 100]])},
        # one more seed than cf: compared on seeds 0 and 1
        {
            "row": "diffusion",
            "label": "diffusion",
            "seeds": [0, 1, 2],
            "overall": cell(30, 300, [[10, 100], [10, 100], [10, 100]]),
        },
    ]
    verdicts = {(v["a"], v["b"]): v for v in pair_verdicts(entries, "overall")}
    on_seed_1 = verdicts[("cf", "flow2")]
    assert on_seed_1["compared_seeds"] == [1] and on_seed_1["a_rate"] == 0.20
    assert on_seed_1["verdict"] == "below"
    assert abs(on_seed_1["p_value"] - two_proportion_p(20, 100, 74, 100)) < 1e-12
    assert verdicts[("cf", "act")]["compared_seeds"] == [0, 1] and verdicts[("cf", "act")]["b_rate"] == 0.10
    diffusion = verdicts[("cf", "diffusion")]
    assert diffusion["compared_seeds"] == [0, 1] and diffusion["b_rate"] == 0.10
    table = pairs_table(list(verdicts.values()))
    assert (
        "| cf | ACT | 56 | 10 | cannot say |" in table
    )  # no seed note: the same seeds (cf's spread: no test)
    assert "(seeds 0, 1 only, the ones both rows ran; the rates are theirs)" in table


def test_a_seed_listed_twice_is_refused():
    entries = [
        {"row": "cf", "label": "cf", "seeds": [0, 0], "overall": cell(182, 200, [[91, 100], [91, 100]])},
        {"row": "flow10", "label": "flow NFE 10", "seeds": [0], "overall": cell(71, 100, [[71, 100]])},
    ]
    with pytest.raises(ValueError, match="lists a training seed twice"):
        pair_verdicts(entries, "overall")
