"""The simulator tier's state mode with learning curves, a fine-tuning row's base, and resuming a stopped training.

Real lerobot-train runs at toy size (state observations: nothing rendered), except the fine-tuning test, which
checks the runner's bookkeeping with fake trainings.
"""

import json
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from benchmarks.common.results import ResultCache
from benchmarks.sim.evaluate import eval_command
from benchmarks.sim.rows import SIM_ROWS_BY_ID
from benchmarks.sim.runner import run_sim_benchmark
from benchmarks.sim.train import checkpoint_dir, command_value, run_training

pytestmark = pytest.mark.slow

pytest.importorskip("metaworld")
pytest.importorskip("diffusers")

from sim_helpers import PROFILE, TASK, counted_run  # noqa: E402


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
    # flow10_noise050 samples flow10's checkpoint at half the noise: its final checkpoint only, no curve. It comes
    # first in its training's group, so that flow10's curve must still be evaluated after it.
    rows = [SIM_ROWS_BY_ID[r] for r in ("flow10_noise050", "flow10", "act", "diffusion")]
    cache = ResultCache(tmp_path / "out" / "runs")
    outcome, trainings, evaluations = counted_run(profile, rows, cache, tmp_path)
    assert (trainings, evaluations) == (3, 7)  # 4 final evaluations + one at step 1 per row with a curve
    dataset = outcome["dataset"]["root"]
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/cfvla_bench_metaworld", root=dataset)
    assert "observation.environment_state" in meta.features and not meta.camera_keys
    assert [c["config"]["curve_step"] for c in outcome["curve"]] == [1, 1, 1]
    for record in outcome["curve"]:
        assert "/checkpoints/000001/pretrained_model" in record["result"]["checkpoint"]
        assert len(record["result"]["tasks"][TASK]) == 1  # curve_eval_episodes
    assert cache.get(curve_spec(rows[1], 0, profile, 1)) is not None
    curves = learning_curves(outcome["evaluations"], outcome["curve"], rows, profile.tasks, profile.steps)
    # rows without a curve of their own are left out of the curves
    assert {r: [p["step"] for p in pts] for r, pts in curves.items()} == {r.id: [1, 2] for r in rows[1:]}
    noise_eval = next(e for e in outcome["evaluations"] if e["row"] == "flow10_noise050")
    flow_eval = next(e for e in outcome["evaluations"] if e["row"] == "flow10")
    assert noise_eval["result"]["checkpoint"] == flow_eval["result"]["checkpoint"]
    assert noise_eval["config"]["infer"]["sampling_noise_scale"] == 0.5
    command = eval_command(outcome["evaluations"][0]["result"]["checkpoint"], {}, profile, "<out>")
    assert f"--env.obs_type={STATE_OBS}" in command
    again, trainings, evaluations = counted_run(profile, rows, cache, tmp_path)
    assert (trainings, evaluations) == (0, 0)
    assert again["curve"] == outcome["curve"]
    # a run stopped after its step-1 checkpoint continues from it with lerobot-train --resume=true
    import shutil

    from safetensors.torch import load_file

    from benchmarks.sim.train import saved_step

    flow = next(t for t in outcome["trainings"] if t["row"] == rows[1].train_id)["result"]
    run_dir = Path(flow["checkpoint"]).parents[2]
    step1 = load_file(run_dir / "checkpoints" / "000001" / "pretrained_model" / "model.safetensors")
    shutil.rmtree(run_dir / "checkpoints" / "000002")  # as if stopped after saving step 1
    (run_dir / "checkpoints" / "last").unlink()
    (run_dir / "checkpoints" / "last").symlink_to("000001")
    resumed = run_training(rows[1], profile, Path(dataset), run_dir, 0)
    assert resumed["resumed_from_step"] == 1 and saved_step(checkpoint_dir(run_dir)) == 2
    assert resumed["command"] == flow["command"] and len(resumed["logged_losses"]) == 2
    assert "[sim tier] resuming from step 1" in run_dir.with_name(run_dir.name + ".log").read_text()
    again = load_file(checkpoint_dir(run_dir) / "model.safetensors")
    assert again.keys() == step1.keys() and any(not torch.equal(again[k], step1[k]) for k in step1)
    # Not asserted: equality with the uninterrupted step-2 weights. LeRobot restores the data order exactly, but the
    # resumed weights differ (measured here), which is why a lost base is retrained from step 0, not resumed.


def test_a_fine_tuning_row_starts_from_its_base_rows_checkpoint_of_the_same_seed(tmp_path):
    """``init_from`` rows train with ``--policy.path=<base checkpoint>`` and have no learning curve of their own."""
    from benchmarks.sim.runner import eval_spec, train_spec
    from lerobot_policy_cfvla.envs import STATE_OBS

    # fake trainings: a profile longer than the fine-tuning's 1000 steps costs nothing
    profile = replace(PROFILE, obs_type=STATE_OBS, steps=2000, curve_points=2, seeds=(0, 1))
    finetune = SIM_ROWS_BY_ID["shortcut_ft2"]
    assert finetune.init_from == "flow10"
    commands, evaluated = [], []

    def fake_train(row, prof, dataset_root, out_dir, seed, command=None):
        commands.append((row.id, seed, command))
        ckpt = checkpoint_dir(out_dir)
        ckpt.mkdir(parents=True, exist_ok=True)  # run_training replaces an unfinished output folder
        (ckpt / "config.json").write_text("{}")  # what the fine-tuning's base must have on disk
        (ckpt.parent / "training_state").mkdir(exist_ok=True)  # ... saved at the base's last step
        step = int(command_value(command, "steps")) if command else prof.steps
        (ckpt.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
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
        provenance={"git_commit": "original"},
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
        assert "--steps=1000" in command and "--save_freq=1000" in command  # its init_steps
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
            provenance={"git_commit": "retraining"},
        )

    original = cache.get(flow_spec) | {"finished_at": "2026-01-01T00:00:00+0000"}  # not this second's
    cache.path(flow_spec).write_text(json.dumps(original))
    forget_seed1()
    rerun(fake_train)
    assert [(r, s) for r, s, _ in commands] == [("flow10", 1), ("shortcut_ft2", 1)]
    assert len(evaluated) == 1  # the fine-tuning only; flow's evaluations are kept
    retrained = cache.get(flow_spec)
    assert Path(retrained["result"]["checkpoint"], "config.json").is_file()
    assert "retrain_seconds" in retrained["result"]
    # the evaluations describe the original training, so its provenance stays; the retraining's is beside it
    assert (retrained["git_commit"], retrained["finished_at"]) == ("original", "2026-01-01T00:00:00+0000")
    assert [(r["git_commit"], r["train_seconds"]) for r in retrained["retrainings"]] == [("retraining", 1.0)]
    # the fine-tuning is a new training, with this run's provenance
    assert cache.get(train_spec(finetune, 1, profile))["git_commit"] == "retraining"

    # a retraining killed after an earlier checkpoint leaves "last" there: that is not the base either
    flow_dir = Path(cache.get(flow_spec)["result"]["checkpoint"]).parents[1]
    early = flow_dir / "001000" / "pretrained_model"
    early.mkdir(parents=True)
    (early / "config.json").write_text("{}")
    (early.parent / "training_state").mkdir()
    (early.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": 1000}))
    shutil.rmtree(flow_dir / "last")
    (flow_dir / "last").symlink_to("001000")
    cache.path(train_spec(finetune, 1, profile)).unlink()
    cache.path(eval_spec(finetune, 1, profile)).unlink()
    rerun(fake_train)
    assert [(r, s) for r, s, _ in commands] == [("flow10", 1), ("shortcut_ft2", 1)]
    assert not (flow_dir / "001000").exists()  # retrained from step 0 in a clean folder
    assert len(cache.get(flow_spec)["retrainings"]) == 2  # a second retraining is added, the first kept

    # a retraining that logs other losses is another checkpoint: flow's evaluations go and nothing is fine-tuned
    def other_losses(row, prof, dataset_root, out_dir, seed, command=None):
        return {**fake_train(row, prof, dataset_root, out_dir, seed, command), "logged_losses": [["1", 0.5]]}

    forget_seed1()
    with pytest.raises(RuntimeError, match="gave other losses"):
        rerun(other_losses)
    assert [(r, s) for r, s, _ in commands] == [("flow10", 1)]
    assert cache.get(eval_spec(SIM_ROWS_BY_ID["flow10"], 1, profile)) is None
    assert cache.get(eval_spec(SIM_ROWS_BY_ID["flow10"], 0, profile)) is not None
    replaced = cache.get(flow_spec)  # another training: the record is the new one's, provenance and all
    assert replaced["git_commit"] == "retraining" and "retrainings" not in replaced
    rerun(fake_train)  # the next run re-evaluates flow from its new checkpoint, then fine-tunes it
    assert [(r, s) for r, s, _ in commands] == [("shortcut_ft2", 1)]
    assert cache.get(eval_spec(SIM_ROWS_BY_ID["flow10"], 1, profile)) is not None
