"""The simulator tier end to end at toy size: real recording, lerobot-train, LeRobot's eval loop, latency, report.

Also checks that a rerun is served from the cache, that changing an evaluation setting re-evaluates without
retraining, and that the ``lerobot-eval`` command the report quotes gives the same episodes in a subprocess.
"""

import json
import os
import shlex
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from benchmarks.common.results import ResultCache, run_metadata
from benchmarks.sim.evaluate import eval_command, evaluate
from benchmarks.sim.latency import measure_latency
from benchmarks.sim.rows import SIM_ROWS_BY_ID
from benchmarks.sim.runner import latency_checkpoints
from benchmarks.sim.train import checkpoint_dir, run_training

pytest.importorskip("metaworld")
pytest.importorskip("diffusers")

from sim_helpers import PROFILE, ROWS, TASK, counted_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    cache = ResultCache(root / "out" / "runs")
    outcome, trainings, evaluations = counted_run(PROFILE, ROWS, cache, root)
    return root, cache, outcome, trainings, evaluations


def test_rows_sharing_a_checkpoint_train_once(run):
    _, _, outcome, trainings, evaluations = run
    assert trainings == 2 and evaluations == 3
    assert outcome["dataset"]["episodes"] == 1
    by_row = {e["row"]: e for e in outcome["evaluations"]}
    assert list(by_row) == ["cf", "cf_nfe1", "diffusion"]
    assert by_row["cf"]["result"]["checkpoint"] == by_row["cf_nfe1"]["result"]["checkpoint"]
    for record in outcome["evaluations"]:
        outcomes = record["result"]["tasks"][TASK]
        assert len(outcomes) == PROFILE.eval_episodes and all(isinstance(o, bool) for o in outcomes)
    for record in outcome["trainings"]:
        assert record["result"]["train_seconds"] > 0
        assert [int(step) for step, _ in record["result"]["logged_losses"]] == [1, 2]


def test_rerun_is_cached_and_eval_settings_do_not_retrain(run):
    root, cache, outcome, _, _ = run
    again, trainings, evaluations = counted_run(PROFILE, ROWS, cache, root)
    assert (trainings, evaluations) == (0, 0)
    assert again["evaluations"] == outcome["evaluations"]
    third, trainings, evaluations = counted_run(replace(PROFILE, eval_episodes=1), ROWS[:1], cache, root)
    assert (trainings, evaluations) == (0, 1)
    partial, trainings, evaluations = counted_run(
        replace(PROFILE, seeds=(0, 1)), ROWS, cache, root, run_missing=False
    )
    assert (trainings, evaluations) == (0, 0)  # a report of what is cached: seed 1 is not run
    assert partial["evaluations"] == outcome["evaluations"]
    assert len(third["evaluations"][0]["result"]["tasks"][TASK]) == 1


def test_latency_and_report(run):
    root, _, outcome, _, _ = run
    latency = measure_latency(latency_checkpoints(outcome["evaluations"], ROWS), PROFILE)
    assert {row: latency[row]["nfe"] for row in latency} == {"cf": 2, "cf_nfe1": 1, "diffusion": 10}
    assert latency["cf"]["sampling_ms"] > 0 and latency["diffusion"]["sampling_ms"] is None
    assert all(latency[row]["chunk_ms"] > 0 for row in latency)

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from sim_tier import write_report

    out = root / "report"
    out.mkdir()
    entries = write_report(out, "toy", PROFILE, ROWS, outcome, latency, run_metadata(), 1.0)
    assert [e["row"] for e in entries] == ["cf", "cf_nfe1", "diffusion"]
    results = json.loads((out / "sim_results.json").read_text())
    assert results["seeds_complete"] == [0]
    assert results["aggregate"][0]["overall"]["episodes"] == PROFILE.eval_episodes
    table = (out / "sim_table.md").read_text()
    assert "LeRobot diffusion" in table and "--env.type=metaworld_fast" in table
    assert (out / "sim_success_vs_latency.png").is_file() and (out / "sim_success_per_task.png").is_file()
    assert "measured side by side in this invocation" in table
    untimed = root / "report_untimed"
    untimed.mkdir()
    write_report(untimed, "toy", PROFILE, ROWS, outcome, {}, run_metadata(), 1.0)  # --no-latency
    assert "Latency: not measured in this invocation" in (untimed / "sim_table.md").read_text()
    assert not (untimed / "sim_success_vs_latency.png").exists()


def test_quoted_lerobot_eval_command_gives_the_same_episodes(run, tmp_path):
    """The command the report quotes reproduces the in-process evaluation episode for episode (seeded noise)."""
    _, _, outcome, _, _ = run
    record = outcome["evaluations"][0]
    checkpoint = record["result"]["checkpoint"]
    command = eval_command(checkpoint, SIM_ROWS_BY_ID[record["row"]].infer, PROFILE, str(tmp_path / "eval"))
    args = shlex.split(command)
    args[0] = str(Path(sys.executable).with_name("lerobot-eval"))
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == PROFILE.eval_episodes
    (task,) = info["per_task"]
    assert task["task_group"] == TASK
    assert task["metrics"]["successes"] == record["result"]["tasks"][TASK]
    assert task["metrics"]["sum_rewards"] == pytest.approx(record["result"]["sum_rewards"][TASK], rel=1e-4)


def test_eval_version_reevaluates_without_retraining(monkeypatch):
    import benchmarks.sim.runner as runner

    row = SIM_ROWS_BY_ID["cf"]
    train_key, eval_key = runner.train_spec(row, 0, PROFILE).key, runner.eval_spec(row, 0, PROFILE).key
    monkeypatch.setattr(runner, "EVAL_VERSION", runner.EVAL_VERSION + 1)
    assert runner.train_spec(row, 0, PROFILE).key == train_key
    assert runner.eval_spec(row, 0, PROFILE).key != eval_key
    monkeypatch.setattr(runner, "BENCH_VERSION", runner.BENCH_VERSION + 1)
    assert runner.train_spec(row, 0, PROFILE).key != train_key


def test_async_envs_give_the_same_episodes_as_sync(run):
    """Stepping the eval envs in worker processes (the profile default) changes the time, not the episodes.

    The fixture's evaluations ran async after this process had rendered (it recorded the demos), the case in
    which forked env workers hang; they start from a forkserver instead (``lerobot_policy_cfvla.envs``).
    """
    _, _, outcome, _, _ = run
    record = outcome["evaluations"][0]
    assert PROFILE.eval_async_envs
    sync = evaluate(
        record["result"]["checkpoint"],
        SIM_ROWS_BY_ID[record["row"]].infer,
        replace(PROFILE, eval_async_envs=False),
    )
    assert sync["tasks"] == record["result"]["tasks"]
    for task, rewards in record["result"]["sum_rewards"].items():
        assert sync["sum_rewards"][task] == pytest.approx(rewards, rel=1e-6)


def test_forked_dataloader_workers_train_the_same_weights_as_spawned(run, tmp_path):
    """The DataLoader start method (fork in the profile, LeRobot's default spawn) leaves the weights bit-identical."""
    from safetensors.torch import load_file

    _, _, outcome, _, _ = run
    forked = next(t for t in outcome["trainings"] if t["row"] == SIM_ROWS_BY_ID["cf"].train_id)
    assert "--dataloader_multiprocessing_context=fork" in forked["result"]["command"]
    spawned = run_training(
        SIM_ROWS_BY_ID["cf"],
        replace(PROFILE, dataloader_start_method="spawn"),
        Path(outcome["dataset"]["root"]),
        tmp_path / "spawn",
        0,
    )
    a = load_file(Path(forked["result"]["checkpoint"], "model.safetensors"))
    b = load_file(checkpoint_dir(tmp_path / "spawn") / "model.safetensors")
    assert a.keys() == b.keys() and len(a) > 0
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])][:5]
    assert [list(x) for x in spawned["logged_losses"]] == forked["result"]["logged_losses"]
