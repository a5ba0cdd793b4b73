"""Aggregation of simulator-tier evaluations: pooled Wilson intervals, per-seed spread, latency ratios, plots."""

import math

import pytest

from benchmarks.common.stats import wilson_interval
from benchmarks.sim.report import (
    aggregate_sim,
    markdown_table,
    plot_success_per_task,
    plot_success_vs_latency,
    success_interval,
)
from benchmarks.sim.rows import SIM_ROWS_BY_ID

TASKS = ("drawer-open-v3", "push-v3")
ROWS = [SIM_ROWS_BY_ID[r] for r in ("cf", "flow10", "act", "mip")]


def record(row: str, seed: int, drawer: list[bool], push: list[bool]) -> dict:
    return {
        "row": row,
        "seed": seed,
        "result": {
            "tasks": {"drawer-open-v3": drawer, "push-v3": push},
            "eval_seconds": 2.0,
            "checkpoint": "x",
        },
    }


EVALUATIONS = [
    record("cf", 0, [True, True, False, True], [False, False, False, True]),
    record("cf", 1, [True, False, False, False], [True, False, False, False]),
    record("flow10", 0, [True] * 4, [True, True, False, False]),
    record("flow10", 1, [True, True, True, False], [False] * 4),
    record("act", 0, [False] * 4, [False] * 4),
]
LATENCY = {
    "cf": {"nfe": 2, "chunk_ms": 12.0, "sampling_ms": 6.0},
    "flow10": {"nfe": 10, "chunk_ms": 36.0, "sampling_ms": 30.0},
    "act": {"nfe": 1, "chunk_ms": 9.0, "sampling_ms": None},
}


def test_success_interval_is_wilson_of_the_counts():
    cell = success_interval([True, False, True, True])
    reference = wilson_interval(3, 4)
    assert (cell["successes"], cell["episodes"]) == (3, 4)
    assert (cell["rate"], cell["low"], cell["high"]) == (reference.mean, reference.low, reference.high)


def test_aggregate_pools_episodes_over_seeds_per_task_and_overall():
    entries = aggregate_sim(EVALUATIONS, ROWS, TASKS, LATENCY)
    assert [e["row"] for e in entries] == ["cf", "flow10", "act"]  # mip has no evaluations: no entry
    cf = entries[0]
    assert cf["seeds"] == [0, 1]
    assert cf["tasks"]["drawer-open-v3"]["successes"] == 4 and cf["tasks"]["drawer-open-v3"]["episodes"] == 8
    assert cf["tasks"]["push-v3"]["successes"] == 2
    assert (cf["overall"]["successes"], cf["overall"]["episodes"]) == (6, 16)
    assert cf["overall"]["low"] == pytest.approx(wilson_interval(6, 16).low)
    # per-seed overall rates 4/8 and 2/8: mean 0.375 with a t interval over the two seeds
    assert cf["seed_mean"]["mean"] == pytest.approx(0.375) and cf["seed_mean"]["n"] == 2
    assert cf["seed_mean"]["low"] < 0.25 and cf["seed_mean"]["high"] > 0.5
    assert cf["eval_seconds"] == 4.0


def test_latency_ratios_are_to_flow_nfe10():
    cf, flow, act = aggregate_sim(EVALUATIONS, ROWS, TASKS, LATENCY)
    assert cf["sampling_ms_ratio"] == pytest.approx(0.2) and cf["chunk_ms_ratio"] == pytest.approx(1 / 3)
    assert flow["sampling_ms_ratio"] == 1.0
    assert act["sampling_ms_ratio"] is None and act["chunk_ms_ratio"] == pytest.approx(0.25)
    no_reference = aggregate_sim(EVALUATIONS, ROWS, TASKS, {"cf": LATENCY["cf"]})[0]
    assert no_reference["chunk_ms_ratio"] is None


def test_single_seed_has_no_between_seed_interval():
    (act,) = [e for e in aggregate_sim(EVALUATIONS, ROWS, TASKS, LATENCY) if e["row"] == "act"]
    assert act["seed_mean"]["n"] == 1 and math.isnan(act["seed_mean"]["low"])
    assert act["overall"]["rate"] == 0.0 and act["overall"]["low"] == 0.0 and act["overall"]["high"] > 0.1


def test_markdown_table_shows_percentages_intervals_and_ratios():
    entries = aggregate_sim(EVALUATIONS, ROWS, TASKS, LATENCY)
    table = markdown_table(entries, TASKS)
    lines = table.strip().splitlines()
    assert len(lines) == 2 + len(entries)
    cf_line = next(line for line in lines if line.startswith("| cf (full"))
    cells = [c.strip() for c in cf_line.strip("|").split("|")]
    low, high = wilson_interval(4, 8).low, wilson_interval(4, 8).high
    assert cells[3] == f"50 [{100 * low:.0f}, {100 * high:.0f}]"
    assert cells[5].startswith("38 [")  # overall 6/16
    assert cells[7] == "6.0" and cells[8] == "0.20"
    act_line = next(line for line in lines if line.startswith("| LeRobot ACT"))
    act_cells = [c.strip() for c in act_line.strip("|").split("|")]
    assert act_cells[6] == "0"  # one seed: the per-seed column has no interval
    assert act_cells[7] == "-" and act_cells[8] == "-"  # ACT has no separate sampler


def test_plots_are_written(tmp_path):
    pytest.importorskip("matplotlib")
    entries = aggregate_sim(EVALUATIONS, ROWS, TASKS, LATENCY)
    assert plot_success_vs_latency(entries, tmp_path / "a.png").stat().st_size > 1000
    assert plot_success_per_task(entries, TASKS, tmp_path / "b.png").stat().st_size > 1000
    assert plot_success_vs_latency(aggregate_sim(EVALUATIONS, ROWS, TASKS), tmp_path / "c.png") is None


def test_report_uses_every_finished_run_and_compares_each_pair_on_its_shared_seeds(tmp_path):
    import json
    import sys
    from pathlib import Path

    from benchmarks.common.results import run_metadata
    from benchmarks.sim.profile import SimProfile

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from sim_tier import write_report

    profile = SimProfile(tasks=TASKS, seeds=(0, 1), demos_per_task=1, steps=1, eval_episodes=4)
    outcome = {"dataset": {"episodes": 2, "frames": 9}, "trainings": [], "evaluations": EVALUATIONS}
    rows = [SIM_ROWS_BY_ID[r] for r in ("cf", "flow10", "act")]
    entries = write_report(tmp_path, "toy", profile, rows, outcome, LATENCY, run_metadata(), 1.0)
    # act finished seed 0 only; cf and flow10 keep their seed 1 in the table instead of being cut to seed 0
    assert [e["seeds"] for e in entries] == [[0, 1], [0, 1], [0]]
    assert entries[0]["overall"]["successes"] == 6  # cf seeds 0 and 1: (3 + 1) + (1 + 1)
    results = json.loads((tmp_path / "sim_results.json").read_text())
    assert results["seeds_complete"] == [0] and len(results["evaluations"]) == len(EVALUATIONS)
    pairs = {(v["a"], v["b"]): v for v in results["pairs"]}
    assert list(pairs) == [("cf", "flow10"), ("cf", "act")]
    assert pairs[("cf", "flow10")]["compared_seeds"] == [0, 1]
    assert pairs[("cf", "act")]["compared_seeds"] == [0] and pairs[("cf", "act")]["a_rate"] == 4 / 8
    table = (tmp_path / "sim_table.md").read_text()
    assert "| cf (full, NFE 2) | flow NFE 10 |" in table and "| row A | row B |" in table
    assert "Every row on the same training seeds, [0]" in table  # the second table: seed 0 of every row
    assert (
        "| cf (full, NFE 2) | LeRobot ACT | 50 | 0 |" in table
        and "seed 0 only, the ones both rows ran" in table
    )


def test_learning_curve_pools_seeds_per_checkpoint_and_ends_at_the_final_evaluation(tmp_path):
    from benchmarks.sim.report import curve_table, learning_curves, plot_learning_curves

    def at(step, rec):
        return rec | {"config": {"curve_step": step}}

    curve = [
        at(50, record("cf", 0, [False] * 4, [False] * 4)),
        at(50, record("cf", 1, [True, False, False, False], [False] * 4)),
    ]
    curves = learning_curves(EVALUATIONS, curve, ROWS, TASKS, final_step=100)
    cf = curves["cf"]
    assert [p["step"] for p in cf] == [50, 100] and cf[0]["seeds"] == [0, 1]
    assert (cf[0]["overall"]["successes"], cf[0]["overall"]["episodes"]) == (1, 16)
    assert (cf[1]["overall"]["successes"], cf[1]["overall"]["episodes"]) == (6, 16)
    assert [p["step"] for p in curves["flow10"]] == [100]  # no curve records: the final point only
    table = curve_table(curves, {"cf": "cf (full, NFE 2)"}, (50, 100))
    assert "| cf (full, NFE 2) (seeds 0, 1) | 6 [1, 28] | 38 [18, 61] |" in table
    assert plot_learning_curves(curves, {}, tmp_path / "curve.png").is_file()


def test_a_curve_says_which_seeds_it_pools():
    from benchmarks.sim.report import curve_seeds

    assert curve_seeds([{"seeds": [0]}, {"seeds": [0]}]) == "seed 0"
    assert curve_seeds([{"seeds": [0, 1]}, {"seeds": [1, 0]}]) == "seeds 0, 1"
    assert curve_seeds([{"seeds": [0]}, {"seeds": [0, 1]}]) == "seeds 0, 1, fewer at some steps"


def test_per_seed_counts_follow_the_seeds_whatever_order_the_cache_lists_them():
    from benchmarks.sim.report import aggregate_sim

    (cf,) = [e for e in aggregate_sim(EVALUATIONS[::-1], ROWS, TASKS) if e["row"] == "cf"]
    # seed 0: 3 + 1 of 8, seed 1: 1 + 1 of 8 (pairs.py reads per_seed against seeds)
    assert cf["seeds"] == [0, 1] and cf["overall"]["per_seed"] == [[4, 8], [2, 8]]
