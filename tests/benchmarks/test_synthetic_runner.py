import json
from pathlib import Path

import pytest

from benchmarks.common.results import ResultCache
from benchmarks.common.rows import ROWS, ROWS_BY_ID, SHORTCUT_VARIANT_ROWS
from benchmarks.synthetic.runner import Settings, run_benchmark, train_policy
from benchmarks.synthetic.task import SyntheticTask

TINY = Settings(
    steps=3,
    batch_size=8,
    dataset_size=64,
    lite_dim=16,
    lite_heads=2,
    eval_observations=2,
    samples_per_observation=4,
    reference_per_observation=6,
)


def _counting_train():
    calls = []

    def train(config, dataset, settings, seed):
        calls.append((config.method, seed))
        return train_policy(config, dataset, settings, seed)

    return train, calls


def test_rows_cover_the_issue():
    assert [r.id for r in ROWS] == [
        "cf",
        "flow10",
        "flow2",
        "mip",
        "cf_no_phase1",
        "cf_no_phase2",
        "cf_no_variance",
        "cf_nfe1",
        "cf_release",
        "shortcut1",
        "shortcut2",
        "shortcut4",
    ]
    # Inference-only variants share their training row's checkpoint.
    assert ROWS_BY_ID["flow2"].train_id == ROWS_BY_ID["flow10"].train_id
    assert ROWS_BY_ID["cf_nfe1"].train_id == ROWS_BY_ID["cf"].train_id
    assert ROWS_BY_ID["shortcut1"].train_id == ROWS_BY_ID["shortcut4"].train_id
    assert len({r.train_id for r in ROWS}) == 8
    assert {r.infer["num_inference_steps"] for r in SHORTCUT_VARIANT_ROWS} == {1, 2, 4}
    assert len({r.train_id for r in SHORTCUT_VARIANT_ROWS}) == 2


def test_flow_teacher_rows_distil_from_the_flow_checkpoint_trained_once(tmp_path):
    task = SyntheticTask(num_modes=2, horizon=4)
    rows = {task.name: [ROWS_BY_ID["shortcut_teacher2"], ROWS_BY_ID["shortcut_teacher1"]]}
    configs = []

    def train(config, dataset, settings, seed):
        configs.append((config.method, config.shortcut_teacher_path))
        return train_policy(config, dataset, settings, seed)

    teachers = tmp_path / "teachers"
    run = dict(train_fn=train, log=lambda _: None, teacher_dir=teachers)
    records = run_benchmark([task], rows, [0], TINY, ResultCache(tmp_path / "runs"), **run)
    assert [c[0] for c in configs] == ["flow", "shortcut"]
    teacher = configs[1][1]
    assert teacher.startswith(str(teachers)) and (Path(teacher) / "model.safetensors").is_file()
    assert {r["row"]: r["result"]["nfe"] for r in records} == {"shortcut_teacher2": 2, "shortcut_teacher1": 1}
    configs.clear()  # a new seed reuses nothing; the kept teacher is reused for a retraining of seed 0
    run_benchmark([task], rows, [0], TINY, ResultCache(tmp_path / "other"), **run)
    assert [c[0] for c in configs] == ["shortcut"]


def test_second_run_is_served_from_the_cache(tmp_path):
    task = SyntheticTask(num_modes=2, horizon=4)
    rows = {task.name: [ROWS_BY_ID[i] for i in ("cf", "cf_nfe1", "flow10", "flow2", "mip")]}
    cache = ResultCache(tmp_path)
    train, calls = _counting_train()
    first = run_benchmark([task], rows, [0], TINY, cache, train_fn=train, log=lambda _: None)
    assert sorted(calls) == [("cf", 0), ("flow", 0), ("mip", 0)]  # one training per checkpoint group
    nfe = {r["row"]: r["result"]["nfe"] for r in first}
    assert nfe == {"cf": 2, "cf_nfe1": 1, "flow10": 10, "flow2": 2, "mip": 2}
    for record in first:
        result = record["result"]
        assert 0 <= result["coverage"] <= 1 and 0 <= result["valid_share"] <= 1
        assert len(result["plot"]["0"]["samples"]) == TINY.samples_per_observation
    assert len(list(tmp_path.rglob("*.json"))) == 5

    calls.clear()
    second = run_benchmark([task], rows, [0], TINY, cache, train_fn=train, log=lambda _: None)
    assert calls == [] and second == first

    # A lost result retrains only its own checkpoint group; another seed trains everything again.
    cache.path(_spec(task, "flow2")).unlink()
    run_benchmark([task], rows, [0, 1], TINY, cache, train_fn=train, log=lambda _: None)
    assert sorted(calls) == [("cf", 1), ("flow", 0), ("flow", 1), ("mip", 1)]


def _spec(task, row_id):
    from benchmarks.synthetic.runner import run_spec

    return run_spec(task, ROWS_BY_ID[row_id], 0, TINY)


def test_cache_key_changes_with_settings(tmp_path):
    from benchmarks.synthetic.runner import run_spec

    task = SyntheticTask(num_modes=2)
    a = run_spec(task, ROWS_BY_ID["cf"], 0, TINY)
    b = run_spec(task, ROWS_BY_ID["cf"], 0, Settings(**{**TINY.as_dict(), "steps": 4}))
    c = run_spec(SyntheticTask(num_modes=3), ROWS_BY_ID["cf"], 0, TINY)
    assert len({a.key, b.key, c.key}) == 3
    json.dumps(a.config)  # serialisable as it is stored


def test_report_writes_json_table_and_png(tmp_path):
    pytest.importorskip("matplotlib")
    from benchmarks import synthetic_tier as tier
    from benchmarks.common.results import run_metadata

    task = SyntheticTask(num_modes=2, horizon=4)
    rows = {task.name: [ROWS_BY_ID["cf"], ROWS_BY_ID["mip"]]}
    records = run_benchmark(
        [task],
        rows,
        [0, 1],
        TINY,
        ResultCache(tmp_path / "runs"),
        log=lambda _: None,
        provenance={"git_commit": "0123456789abcdef", "git_dirty": False},
    )
    assert all(r["git_commit"] == "0123456789abcdef" for r in records)
    profile = tier.Profile(modes=(2,), seeds=(0, 1), settings=TINY, unimodal_rows=())
    tier.write_report(tmp_path, "test", profile, records, run_metadata(["cmd"]), 1.0)

    results = json.loads((tmp_path / "synthetic_results.json").read_text())
    assert results["seeds"] == [0, 1] and results["meta"]["command"] == "cmd"
    assert [(e["group"], e["row"], e["seeds"]) for e in results["aggregate"]] == [
        ("K2", "cf", [0, 1]),
        ("K2", "mip", [0, 1]),
    ]
    assert "plot" not in results["runs"][0]["result"]  # the samples stay in the per-run files
    table = (tmp_path / "synthetic_table.md").read_text()
    assert "Runs computed at commits: `0123456789ab`." in table
    assert "| cf (full, NFE 2) | 2 |" in table and "| mip (NFE 2) | 2 |" in table
    assert "cf w/o Phase II: `--policy.method=cf --policy.force_phase=1`" in table
    assert (tmp_path / "synthetic_samples.png").stat().st_size > 1000
