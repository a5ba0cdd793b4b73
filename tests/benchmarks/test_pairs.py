"""Pair verdicts: separated only when each row's rate is outside the other's Wilson interval and p < 0.05."""

from benchmarks.common.pairs import MAIN_PAIRS, pair_verdicts, pairs_table, separated, two_proportion_p
from benchmarks.common.stats import wilson_interval


def cell(k: int, n: int) -> dict[str, float]:
    interval = wilson_interval(k, n)
    return {"successes": k, "episodes": n, "rate": interval.mean, "low": interval.low, "high": interval.high}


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
        {"row": "cf", "label": "cf (full, NFE 2)", "overall": cell(91, 100)},
        {"row": "flow10", "label": "flow NFE 10", "overall": cell(71, 100)},
        {"row": "mip", "label": "mip", "overall": cell(80, 100)},
    ]
    verdicts = pair_verdicts(entries, "overall")
    assert [(v["a"], v["b"], v["verdict"]) for v in verdicts] == [
        ("cf", "flow10", "above"),
        ("cf", "mip", "above"),
    ]
    assert ("shortcut2", "cf") in MAIN_PAIRS and ("cf", "act") in MAIN_PAIRS
    table = pairs_table(verdicts)
    assert "| cf (full, NFE 2) | flow NFE 10 | 91 | 71 | separated: A above B | 0.000 |" in table
    assert "| cf (full, NFE 2) | mip | 91 | 80 | separated: A above B | 0.027 |" in table
