import json
import math

import pytest

from benchmarks.common.results import (
    ResultCache,
    RunSpec,
    aggregate,
    config_key,
    format_interval,
    markdown_table,
    run_metadata,
)


def test_config_key_ignores_key_order_and_sees_values():
    assert config_key({"a": 1, "b": {"c": 2}}) == config_key({"b": {"c": 2}, "a": 1})
    assert config_key({"a": 1}) != config_key({"a": 2})
    spec = RunSpec("K3", "cf", 0, {"steps": 10})
    assert spec.key != RunSpec("K3", "cf", 1, {"steps": 10}).key
    assert spec.key != RunSpec("K3", "flow10", 0, {"steps": 10}).key


def test_cache_round_trip_and_get_or_compute_runs_once(tmp_path):
    cache = ResultCache(tmp_path)
    spec = RunSpec("K3", "cf", 0, {"steps": 10})
    assert cache.get(spec) is None
    calls = []

    def compute():
        calls.append(1)
        return {"coverage": 0.5}

    first = cache.get_or_compute(spec, compute)
    second = cache.get_or_compute(spec, compute)
    assert len(calls) == 1 and first == second and second["result"] == {"coverage": 0.5}
    path = cache.path(spec)
    assert path.is_file() and path.parent.name == "cf" and path.name.startswith("seed0-")
    assert json.loads(path.read_text())["config"] == {"steps": 10}
    # Another config is another run.
    assert cache.get(RunSpec("K3", "cf", 0, {"steps": 11})) is None


def _record(group, row, seed, **result):
    return {"group": group, "row": row, "seed": seed, "result": result}


def test_aggregate_means_and_intervals_over_seeds():
    records = [
        _record("K3", "cf", 0, coverage=1.0, nfe=2),
        _record("K3", "cf", 1, coverage=2.0, nfe=2),
        _record("K3", "cf", 2, coverage=3.0, nfe=2),
        _record("K3", "flow10", 0, coverage=0.5, nfe=10),
    ]
    entries = aggregate(records, ["coverage", "nfe", "absent"])
    assert [(e["group"], e["row"], e["seeds"]) for e in entries] == [
        ("K3", "cf", [0, 1, 2]),
        ("K3", "flow10", [0]),
    ]
    cf = entries[0]
    assert cf["coverage"]["mean"] == pytest.approx(2.0)
    assert cf["coverage"]["high"] - cf["coverage"]["mean"] == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert cf["nfe"] == {"mean": 2.0, "low": 2.0, "high": 2.0, "n": 3}
    assert "absent" not in cf
    assert math.isnan(entries[1]["coverage"]["low"])


def test_markdown_table_rows_and_formatting():
    entries = aggregate(
        [_record("K3", "cf", s, coverage=v) for s, v in enumerate([0.2, 0.4, 0.6])]
        + [_record("K3", "mip", 0, coverage=0.0)],
        ["coverage"],
    )
    table = markdown_table(
        entries, [("coverage", "mode coverage", 2), ("nfe", "NFE", 0)], {"cf": "cf (full)"}
    )
    lines = table.strip().splitlines()
    assert lines[0] == "| group | row | seeds | mode coverage | NFE |"
    assert lines[1] == "| --- | --- | --- | --- | --- |"
    assert lines[2] == "| K3 | cf (full) | 3 | 0.40 [-0.10, 0.90] | - |"
    assert lines[3] == "| K3 | mip | 1 | 0.00 | - |"
    assert format_interval({"mean": 1.0, "low": 1.0, "high": 1.0, "n": 3}, 1) == "1.0"  # all seeds equal
    assert format_interval({"mean": 1.0, "low": 0.5, "high": 1.5, "n": 3}, 1) == "1.0 [0.5, 1.5]"
    assert format_interval(None) == "-"
    no_group = markdown_table(entries, [("coverage", "c", 1)], group_column=False).splitlines()
    assert no_group[0] == "| row | seeds | c |" and no_group[2] == "| cf | 3 | 0.4 [-0.1, 0.9] |"


def test_run_metadata_has_what_the_report_needs():
    meta = run_metadata(["python", "x.py", "--profile", "quick"])
    assert meta["command"] == "python x.py --profile quick"
    assert {"git_commit", "git_dirty", "machine", "torch", "python", "lerobot"} <= set(meta)
    assert meta["machine"]["cpu_count"] >= 1
