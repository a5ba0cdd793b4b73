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
from benchmarks.sim.profile import SimProfile
from benchmarks.sim.rows import SIM_ROWS_BY_ID
from benchmarks.sim.runner import latency_checkpoints, run_sim_benchmark
from benchmarks.sim.train import checkpoint_dir, run_training

pytest.importorskip("metaworld")
pytest.importorskip("diffusers")

TASK = "drawer-open-v3"
PROFILE = SimProfile(
    tasks=(TASK,),
    seeds=(0,),
    demos_per_task=1,
    steps=2,
    eval_episodes=2,
    batch_size=4,
    eval_batch_size=2,
    max_episode_steps=150,  # the expert needs ~90 steps on drawer-open, and demos obey the cap too
    image_size=48,
    num_workers=1,  # forked DataLoader worker (the profile default); one test trains with "spawn" to compare
    latency_repeats=2,
)
ROWS = [SIM_ROWS_BY_ID[r] for r in ("cf", "cf_nfe1", "diffusion")]


class Counting:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args):
        self.calls += 1
        return self.fn(*args)


def counted_run(profile, rows, cache, root, run_missing=True):
    """``run_sim_benchmark`` with the real training and evaluation, counting their calls."""
    train, evaluation = Counting(run_training), Counting(evaluate)
    outcome = run_sim_benchmark(
        profile,
        rows,
        cache,
        root / "work",
        train_fn=train,
        eval_fn=evaluation,
        log=lambda _: None,
        progress=False,
        run_missing=run_missing,
    )
    return outcome, train.calls, evaluation.calls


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


def test_state_mode_with_a_learning_curve_for_cfvla_act_and_diffusion(tmp_path):
    """State observations (no image) train lite, ACT and diffusion; each saved checkpoint is evaluated once."""
    from benchmarks.sim.report import learning_curves
    from benchmarks.sim.runner import curve_spec
    from lerobot_policy_cfvla.envs import STATE_OBS

    profile = replace(
        PROFILE,
        obs_type=STATE_OBS,
        steps=2,
        curve_points=2,
        curve_eval_episodes=1,
        num_workers=0,
        eval_async_envs=False,
    )
    rows = [SIM_ROWS_BY_ID[r] for r in ("flow10", "act", "diffusion")]
    cache = ResultCache(tmp_path / "out" / "runs")
    outcome, trainings, evaluations = counted_run(profile, rows, cache, tmp_path)
    assert (trainings, evaluations) == (3, 6)  # 3 final evaluations + one at step 1 per row
    dataset = outcome["dataset"]["root"]
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/cfvla_bench_metaworld", root=dataset)
    assert "observation.environment_state" in meta.features and not meta.camera_keys
    assert [c["config"]["curve_step"] for c in outcome["curve"]] == [1, 1, 1]
    for record in outcome["curve"]:
        assert "/checkpoints/000001/pretrained_model" in record["result"]["checkpoint"]
        assert len(record["result"]["tasks"][TASK]) == 1  # curve_eval_episodes
    assert cache.get(curve_spec(rows[0], 0, profile, 1)) is not None
    curves = learning_curves(outcome["evaluations"], outcome["curve"], rows, profile.tasks, profile.steps)
    assert {r: [p["step"] for p in pts] for r, pts in curves.items()} == {r.id: [1, 2] for r in rows}
    command = eval_command(outcome["evaluations"][0]["result"]["checkpoint"], {}, profile, "<out>")
    assert f"--env.obs_type={STATE_OBS}" in command
    again, trainings, evaluations = counted_run(profile, rows, cache, tmp_path)
    assert (trainings, evaluations) == (0, 0)
    assert again["curve"] == outcome["curve"]
    # a run stopped after its step-1 checkpoint continues from it with lerobot-train --resume=true
    import shutil

    from benchmarks.sim.train import saved_step

    flow = next(t for t in outcome["trainings"] if t["row"] == rows[0].train_id)["result"]
    stopped = tmp_path / "stopped"
    shutil.copytree(Path(flow["checkpoint"]).parents[2], stopped, symlinks=True)
    shutil.rmtree(stopped / "checkpoints" / "000002")
    (stopped / "checkpoints" / "last").unlink()
    (stopped / "checkpoints" / "last").symlink_to("000001")
    resumed = run_training(rows[0], profile, Path(dataset), stopped, 0)
    assert resumed["resumed_from_step"] == 1 and saved_step(checkpoint_dir(stopped)) == 2
    assert resumed["command"] == flow["command"]
    from safetensors.torch import load_file

    whole = load_file(Path(flow["checkpoint"], "model.safetensors"))
    again = load_file(checkpoint_dir(stopped) / "model.safetensors")
    assert whole.keys() == again.keys()
    assert all(torch.equal(whole[k], again[k]) for k in whole), [
        k for k in whole if not torch.equal(whole[k], again[k])
    ][:5]


def test_a_fine_tuning_row_starts_from_its_base_rows_checkpoint_of_the_same_seed(tmp_path):
    """``init_from`` rows train with ``--policy.path=<base checkpoint>`` and have no learning curve of their own."""
    from benchmarks.sim.runner import eval_spec, train_spec
    from lerobot_policy_cfvla.envs import STATE_OBS

    profile = replace(PROFILE, obs_type=STATE_OBS, steps=4, curve_points=2, seeds=(0, 1))
    finetune = SIM_ROWS_BY_ID["shortcut_ft2"]
    assert finetune.init_from == "flow10"
    commands, evaluated = [], []

    def fake_train(row, prof, dataset_root, out_dir, seed, command=None):
        commands.append((row.id, seed, command))
        ckpt = checkpoint_dir(out_dir)
        ckpt.mkdir(parents=True, exist_ok=True)  # run_training replaces an unfinished output folder
        (ckpt / "config.json").write_text("{}")  # what the fine-tuning's base must have on disk
        (ckpt.parent / "training_state").mkdir(exist_ok=True)  # ... saved at the base's last step
        step = command[command.index("--steps=4")][8:] if command else str(prof.steps)
        (ckpt.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": int(step)}))
        return {"checkpoint": str(ckpt), "train_seconds": 1.0, "logged_losses": [], "command": command}

    def fake_eval(checkpoint, infer, prof):
        evaluated.append((checkpoint, prof.eval_episodes))
        return {"tasks": {TASK: [True]}, "sum_rewards": {TASK: [1.0]}, "eval_seconds": 0.1}

    outcome = run_sim_benchmark(
        profile,
        [SIM_ROWS_BY_ID["flow10"], finetune],
        ResultCache(tmp_path / "runs"),
        tmp_path / "work",
        train_fn=fake_train,
        eval_fn=fake_eval,
        log=lambda _: None,
        progress=False,
    )
    base_key = train_spec(SIM_ROWS_BY_ID["flow10"], 1, profile).key
    assert train_spec(finetune, 1, profile).config["init_from"] == base_key
    assert [(r, s) for r, s, _ in commands] == [
        ("flow10", 0),
        ("shortcut_ft2", 0),
        ("flow10", 1),
        ("shortcut_ft2", 1),
    ]
    for _, seed, command in commands[1::2]:
        base_ckpt = next(
            t
            for t in outcome["trainings"]
            if t["row"] == SIM_ROWS_BY_ID["flow10"].train_id and t["seed"] == seed
        )
        assert f"--policy.path={base_ckpt['result']['checkpoint']}" in command
        assert f"--policy.shortcut_teacher_path={base_ckpt['result']['checkpoint']}" in command
        assert "--steps=4" in command and "--save_freq=4" in command  # init_steps, at most the profile's
    assert [c["row"] for c in outcome["curve"]] == ["flow10", "flow10"]  # one curve point per seed, flow only
    # seed 1's flow checkpoint is gone and its fine-tuning is not cached: flow is retrained for it, and as the
    # retraining logs the same losses, flow's evaluations stay and the fine-tuning starts from the new checkpoint
    import shutil

    cache = ResultCache(tmp_path / "runs")
    flow_spec = train_spec(SIM_ROWS_BY_ID["flow10"], 1, profile)

    def forget_seed1():
        shutil.rmtree(Path(cache.get(flow_spec)["result"]["checkpoint"]).parents[2])
        cache.path(train_spec(finetune, 1, profile)).unlink()
        cache.path(eval_spec(finetune, 1, profile)).unlink()

    def rerun(train):
        commands.clear(), evaluated.clear()
        return run_sim_benchmark(
            profile,
            [SIM_ROWS_BY_ID["flow10"], finetune],
            cache,
            tmp_path / "work",
            train_fn=train,
            eval_fn=fake_eval,
            log=lambda _: None,
            progress=False,
        )

    forget_seed1()
    rerun(fake_train)
    assert [(r, s) for r, s, _ in commands] == [("flow10", 1), ("shortcut_ft2", 1)]
    assert len(evaluated) == 1  # the fine-tuning only; flow's evaluations are kept
    assert Path(cache.get(flow_spec)["result"]["checkpoint"], "config.json").is_file()
    assert "retrain_seconds" in cache.get(flow_spec)["result"]

    # a retraining that logs other losses is another checkpoint: flow's evaluations go and nothing is fine-tuned
    def other_losses(row, prof, dataset_root, out_dir, seed, command=None):
        return {**fake_train(row, prof, dataset_root, out_dir, seed, command), "logged_losses": [["1", 0.5]]}

    forget_seed1()
    with pytest.raises(RuntimeError, match="gave other losses"):
        rerun(other_losses)
    assert [(r, s) for r, s, _ in commands] == [("flow10", 1)]
    assert cache.get(eval_spec(SIM_ROWS_BY_ID["flow10"], 1, profile)) is None
    assert cache.get(eval_spec(SIM_ROWS_BY_ID["flow10"], 0, profile)) is not None
    rerun(fake_train)  # the next run re-evaluates flow from its new checkpoint, then fine-tunes it
    assert [(r, s) for r, s, _ in commands] == [("shortcut_ft2", 1)]
    assert cache.get(eval_spec(SIM_ROWS_BY_ID["flow10"], 1, profile)) is not None
