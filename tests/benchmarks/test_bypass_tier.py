import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchmarks.bypass.runner import (
    PROFILES,
    BypassProfile,
    classify,
    eval_spec,
    run_bypass_benchmark,
    tier_row,
    train_spec,
)
from benchmarks.bypass_tier import aggregate, table
from benchmarks.common.pairs import pair_verdicts
from benchmarks.common.results import ResultCache
from benchmarks.sim.train import checkpoint_dir


def test_episode_outcomes_and_routes_from_trajectories():
    left = np.array([[0.0, -0.8], [-0.4, -0.3], [-0.5, 0.1], [0.0, 0.8]])
    assert classify(left, success=True) == {"outcome": "success", "route": -1}
    right = np.array([[0.0, -0.8], [0.5, -0.1], [0.5, 0.2]])
    assert classify(right, success=False) == {"outcome": "timeout", "route": 1}
    crash = np.array([[0.0, -0.8], [0.0, -0.5], [0.0, -0.25]])
    assert classify(crash, success=False) == {"outcome": "collision", "route": 0}


def test_gates_outcomes_routes_and_shares():
    from lerobot_policy_cfvla.gates import GatesEnv

    env = GatesEnv()
    through = np.array([[0.0, -0.8], [0.7, -0.15], [0.76, 0.1], [0.3, 0.7]])
    assert classify(through, success=True, env=env) == {"outcome": "success", "route": 2}
    post = np.array([[0.0, -0.8], [0.0, -0.35], [-0.45, -0.05]])
    assert classify(post, success=False, env=env) == {"outcome": "collision", "route": 0}
    evaluations = [
        {
            "row": "cf",
            "seed": 0,
            "result": {"successes": [True, False], "episodes": [classify(through, True, env)] * 2},
        }
    ]
    (entry,) = aggregate(evaluations, [tier_row("cf")], routes=(-2, -1, 1, 2))
    assert entry["routes"] == {"-2": 0.0, "-1": 0.0, "1": 0.0, "2": 1.0} and entry["right"] == 1.0
    assert "| 100 (0 / 0 / 0 / 100) |" in table([entry], "gates from left to right")


def test_the_gates_task_keys_its_own_trainings_and_keeps_the_bypass_keys():
    bypass, gates = PROFILES["full"], PROFILES["full"].for_task("gates")
    assert (gates.task, gates.demos, gates.max_episode_steps, gates.eval_episodes) == ("gates", 200, 80, 100)
    assert gates.env_config().type == "cfvla_gates" and bypass.env_config().type == "cfvla_bypass"
    flow = tier_row("flow10")
    assert train_spec(flow, 0, gates).key != train_spec(flow, 0, bypass).key
    assert train_spec(flow, 0, gates).config["geometry"]["task"] == "gates"
    # the committed bypass results are found under the keys they were stored with (before the gates task)
    runs = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "bypass_full" / "runs"
    for row_id in ("flow10", "cf", "shortcut_ft2"):
        assert ResultCache(runs).get(train_spec(tier_row(row_id), 0, bypass)) is not None, row_id
    with pytest.raises(ValueError, match="unknown task"):
        bypass.for_task("maze")


def test_rows_and_cache_keys():
    assert tier_row("diffusion").train["crop_shape"] is None  # 32-pixel images: no 84-pixel random crop
    assert tier_row("cf").train == {
        "lite_dim": 96,
        "lite_encoder_layers": 1,
        "lite_expert_layers": 1,
        "method": "cf",
    }
    profile = PROFILES["quick"]
    a, b = train_spec(tier_row("shortcut1"), 0, profile), train_spec(tier_row("shortcut4"), 0, profile)
    assert a.key == b.key  # one training for the NFE 1 / 2 / 4 rows
    assert (
        eval_spec(tier_row("shortcut1"), 0, profile).key != eval_spec(tier_row("shortcut4"), 0, profile).key
    )
    # the tier's own rows: the mean policy and the shortcut's smallest step evaluate the flow / shortcut
    # checkpoints; the 1/4 map share trains a checkpoint of its own
    assert train_spec(tier_row("flow1"), 0, profile).key == train_spec(tier_row("flow10"), 0, profile).key
    assert tier_row("flow1").infer == {"num_inference_steps": 1}
    assert train_spec(tier_row("shortcut8"), 0, profile).key == a.key
    f25 = train_spec(tier_row("shortcut_f25_2"), 0, profile)
    assert f25.key != a.key and f25.key == train_spec(tier_row("shortcut_f25_8"), 0, profile).key
    # the noise-scale sweep evaluates the flow, shortcut and fine-tuned checkpoints (the tier's 500-step one)
    for base, scaled in (("flow2", "flow2_noise025"), ("shortcut2", "shortcut2_noise075")):
        assert train_spec(tier_row(scaled), 0, profile).key == train_spec(tier_row(base), 0, profile).key
        assert eval_spec(tier_row(scaled), 0, profile).key != eval_spec(tier_row(base), 0, profile).key
    ft = tier_row("shortcut_ft2_noise050")
    assert (ft.init_steps, ft.infer) == (500, {"num_inference_steps": 2, "sampling_noise_scale": 0.5})


def test_aggregate_shares_and_table():
    rows = [tier_row("cf"), tier_row("shortcut2")]
    episodes = [{"outcome": "collision", "route": 0}] * 3 + [{"outcome": "success", "route": -1}]
    evaluations = [
        {"row": "cf", "seed": 0, "result": {"successes": [False, False, False, True], "episodes": episodes}},
        {
            "row": "cf",
            "seed": 1,
            "result": {"successes": [False] * 4, "episodes": [*episodes[:3], episodes[0]]},
        },
    ]
    (entry,) = aggregate(evaluations, rows)
    assert entry["episodes"] == 8 and entry["seeds"] == [0, 1]
    assert entry["collision"] == 7 / 8 and entry["committed"] == entry["left"] == 1 / 8
    assert (
        abs(entry["success"]["rate"] - 1 / 8) < 1e-9
        and entry["success"]["low"] < 1 / 8 < entry["success"]["high"]
    )
    assert "| cf (full, NFE 2) | 2 | 8 | 12 [" in table([entry])
    assert (
        entry["success"]["successes"] == 1 and entry["success"]["episodes"] == 8
    )  # what the pair test reads
    # records out of seed order (the cache's listing order): per_seed still follows seeds
    (reordered,) = aggregate(evaluations[::-1], rows)
    assert reordered["seeds"] == [0, 1] and reordered["success"]["per_seed"] == [[1, 4], [0, 4]]


def test_report_only_collects_the_cache_and_runs_nothing(tmp_path):
    profile = BypassProfile(seeds=(0,), demos=2, steps=1, eval_episodes=1, image_size=16)
    rows = [tier_row("cf"), tier_row("shortcut2")]
    cache = ResultCache(tmp_path / "runs")
    spec = eval_spec(rows[0], 0, profile)
    cache.put(
        spec, {"successes": [True], "episodes": [{"outcome": "success", "route": 1}], "eval_seconds": 1.0}
    )

    def never(*args, **kwargs):
        raise AssertionError("report-only must not train or evaluate")

    out = run_bypass_benchmark(
        profile,
        rows,
        cache,
        tmp_path / "work",
        train_fn=never,
        eval_fn=never,
        log=lambda _: None,
        run_missing=False,
    )
    assert [e["row"] for e in out["evaluations"]] == ["cf"] and out["trainings"] == []
    assert out["dataset"]["episodes"] == 2 and out["dataset"]["left"] + out["dataset"]["right"] == 2


def test_the_flow_to_shortcut_fine_tuning_rows_start_from_the_flow_checkpoint(tmp_path):
    from benchmarks.bypass.runner import FINETUNE_STEPS
    from benchmarks.sim.train import finetune_command

    profile = PROFILES["quick"]
    ft = tier_row("shortcut_ft2")
    assert ft.init_from == "flow10" and ft.init_steps == FINETUNE_STEPS
    flow = train_spec(tier_row("flow10"), 0, profile)
    spec = train_spec(ft, 0, profile)
    assert spec.config["init_from"] == flow.key and spec.key != flow.key
    assert spec.key == train_spec(tier_row("shortcut_ft4"), 0, profile).key  # one fine-tuning, NFE 1/2/4
    assert train_spec(ft, 1, profile).config["init_from"] == train_spec(tier_row("flow10"), 1, profile).key
    command = finetune_command(ft, PROFILES["full"].sim_profile(), tmp_path, tmp_path / "o", 0, "/ck")
    assert command[1] == "--policy.path=/ck" and "--policy.shortcut_teacher_path=/ck" in command
    assert "--policy.method=shortcut" in command and f"--steps={FINETUNE_STEPS}" in command
    assert not any(a.startswith("--policy.type") or a.startswith("--policy.lite_dim") for a in command)
    quick = finetune_command(ft, profile.sim_profile(), tmp_path, tmp_path / "o", 0, "/ck")
    assert (
        f"--steps={profile.steps}" in quick
    )  # a smoke profile shorter than the fine-tuning runs its own steps


def test_the_ema_rows_pair_each_average_with_its_own_trained_weights():
    profile = PROFILES["quick"]
    for row_id in ("flow10_ema", "shortcut2_ema", "shortcut_ft_ema2"):
        row, raw = tier_row(row_id), tier_row(f"{row_id}_raw")
        assert row.train["ema_decay"] == raw.train["ema_decay"] == 0.999
        assert train_spec(row, 0, profile).key == train_spec(raw, 0, profile).key  # one training
        assert raw.infer == {**row.infer, "ema_decay": None} and "ema_decay" not in row.infer
    # the EMA trains a checkpoint of its own; the fine-tuning starts from it
    assert (
        train_spec(tier_row("flow10_ema"), 0, profile).key != train_spec(tier_row("flow10"), 0, profile).key
    )
    ft = train_spec(tier_row("shortcut_ft_ema2"), 0, profile)
    assert ft.config["init_from"] == train_spec(tier_row("flow10_ema"), 0, profile).key


class FakeRuns:
    """A training that writes a finished checkpoint and logs ``losses``, and an evaluation that succeeds."""

    def __init__(self):
        self.trained, self.evaluated, self.commands, self.losses = [], [], [], [["1", 0.5]]
        self.data_roots, self.rollouts = [], []

    def train(self, row, prof, dataset_root, out_dir, seed, command=None):
        self.data_roots.append(Path(dataset_root))
        ckpt = checkpoint_dir(out_dir)
        (ckpt.parent / "training_state").mkdir(parents=True)  # a retraining starts in an emptied folder
        ckpt.mkdir()
        (ckpt / "config.json").write_text("{}")
        for step in prof.curve_steps[:-1] if command is None else ():  # the learning curve's checkpoints
            saved = checkpoint_dir(out_dir, step, prof.steps)
            saved.mkdir(parents=True)
            (saved / "config.json").write_text("{}")
        (ckpt.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": prof.steps}))
        self.trained.append(row.id)
        self.commands.append(command)
        return {
            "checkpoint": str(ckpt),
            "train_seconds": float(len(self.trained)),
            "logged_losses": list(self.losses),
        }

    def eval(self, checkpoint, infer, prof):
        self.evaluated.append(infer)
        return {"successes": [True], "episodes": [{"outcome": "success", "route": 1}], "eval_seconds": 0.1}

    def rollout(self, checkpoint, infer, prof):
        """Two closed-loop episodes of 3 and 4 frames (an on-policy row's data)."""
        self.rollouts.append((checkpoint, infer, prof.eval_start_seed, prof.eval_episodes))
        size = prof.image_size
        episodes = [
            {
                "pixels": np.full((n, size, size, 3), 7, np.uint8),
                "state": np.full((n, 2), 0.5, np.float32),
                "action": np.zeros((n, 2), np.float32),
            }
            for n in (3, 4)
        ]
        return episodes, {"rollout_success": 1, "rollout_collision": 1, "rollout_timeout": 0}

    def run(self, profile, rows, cache, work_dir, commit):
        run_bypass_benchmark(
            profile,
            rows,
            cache,
            work_dir,
            train_fn=self.train,
            eval_fn=self.eval,
            log=lambda _: None,
            provenance={"git_commit": commit},
            rollout_fn=self.rollout,
        )


TINY = BypassProfile(seeds=(0,), demos=2, steps=1, eval_episodes=1, image_size=16)


def test_a_lost_checkpoint_retrained_with_the_same_losses_keeps_its_record(tmp_path):
    profile = TINY
    flow10, flow2 = tier_row("flow10"), tier_row("flow2")
    cache = ResultCache(tmp_path / "runs")
    spec = train_spec(flow10, 0, profile)
    fake = FakeRuns()
    trained, evaluated, losses = fake.trained, fake.evaluated, fake.losses

    def run(commit):
        fake.run(profile, [flow10, flow2], cache, tmp_path / "work", commit)

    def lose_the_checkpoint_and_flow2():
        shutil.rmtree(Path(cache.get(spec)["result"]["checkpoint"]).parents[2])
        cache.path(eval_spec(flow2, 0, profile)).unlink()

    run("original")
    original = cache.get(spec) | {"finished_at": "2026-01-01T00:00:00+0000"}  # not this second's
    cache.path(spec).write_text(json.dumps(original))
    lose_the_checkpoint_and_flow2()
    run("retraining")
    assert trained == ["flow10", "flow10"] and evaluated == [flow10.infer, flow2.infer, flow2.infer]
    record = cache.get(spec)  # flow10's evaluation describes the original: its commit, time and cost stay
    assert (record["git_commit"], record["finished_at"]) == ("original", "2026-01-01T00:00:00+0000")
    assert (record["result"]["train_seconds"], record["result"]["retrain_seconds"]) == (1.0, 2.0)
    assert [(r["git_commit"], r["train_seconds"]) for r in record["retrainings"]] == [("retraining", 2.0)]
    assert Path(record["result"]["checkpoint"], "config.json").is_file()

    # a wider evaluation of the same training (more episodes) shares its record
    wide = replace(profile, eval_episodes=3)
    fake.run(wide, [flow10], cache, tmp_path / "work", "wide")
    assert trained == ["flow10", "flow10"] and cache.get(eval_spec(flow10, 0, wide)) is not None

    # other losses: another checkpoint, so the record is replaced and every evaluation of it is redone, the
    # wider one's too
    losses[0] = ["1", 0.4]
    lose_the_checkpoint_and_flow2()
    run("other")
    replaced = cache.get(spec)
    assert replaced["git_commit"] == "other" and "retrainings" not in replaced
    assert evaluated[4:] == [flow10.infer, flow2.infer]
    assert cache.get(eval_spec(flow10, 0, wide)) is None


def test_a_fine_tuning_whose_base_checkpoint_is_lost_retrains_the_base_first(tmp_path):
    profile, fake, cache = TINY, FakeRuns(), ResultCache(tmp_path / "runs")
    flow10, ft = tier_row("flow10"), tier_row("shortcut_ftnfe2")
    base_spec = train_spec(flow10, 0, profile)
    fake.run(profile, [flow10], cache, tmp_path / "work", "original")
    shutil.rmtree(Path(cache.get(base_spec)["result"]["checkpoint"]).parents[2])  # a fresh machine

    fake.run(profile, [flow10, ft], cache, tmp_path / "work", "later")
    assert fake.trained == ["flow10", "flow10", "shortcut_ftnfe2"] and len(fake.evaluated) == 2
    base = cache.get(base_spec)  # the same losses: the base's record and its evaluation stand
    assert base["git_commit"] == "original" and [r["git_commit"] for r in base["retrainings"]] == ["later"]
    assert fake.commands[-1][1] == f"--policy.path={base['result']['checkpoint']}"
    assert Path(base["result"]["checkpoint"], "config.json").is_file()

    # the base retrained with other losses is another checkpoint: its evaluation goes, nothing is fine-tuned
    shutil.rmtree(Path(base["result"]["checkpoint"]).parents[2])
    cache.path(train_spec(ft, 0, profile)).unlink()
    cache.path(eval_spec(ft, 0, profile)).unlink()
    fake.losses[0] = ["1", 0.4]
    with pytest.raises(RuntimeError, match="gave other losses than the recorded training"):
        fake.run(profile, [flow10, ft], cache, tmp_path / "work", "other")
    assert cache.get(eval_spec(flow10, 0, profile)) is None and fake.trained[-1] == "flow10"


def test_an_on_policy_row_trains_on_the_demos_plus_its_source_rows_closed_loop_episodes(tmp_path):
    from benchmarks.bypass.rollouts import read_stats
    from benchmarks.bypass.runner import ROLLOUT_START_SEED

    profile, fake, cache = TINY, FakeRuns(), ResultCache(tmp_path / "runs")
    flow10, source, row = tier_row("flow10"), tier_row("shortcut_ftnfeall1"), tier_row("shortcut_ftonpol1")
    assert (row.rollouts_of, row.init_from, row.train, row.infer) == (
        "shortcut_ftnfeall1",
        "flow10",
        source.train,
        source.infer,
    )
    from benchmarks.bypass_tier import training_summary

    summary = training_summary(row, profile.sim_profile())
    assert f"demos plus {row.rollout_episodes} closed-loop episodes of shortcut_ftnfeall1" in summary
    assert "closed-loop" not in training_summary(source, profile.sim_profile())
    spec = train_spec(row, 0, profile)
    assert spec.key != train_spec(source, 0, profile).key and row.train_id != source.train_id
    assert spec.config["rollouts"]["of"] == train_spec(source, 0, profile).key
    assert train_spec(row, 0, replace(profile, eval_episodes=5)).key == spec.key  # a wider evaluation: same
    with pytest.raises(
        RuntimeError, match="trains on closed-loop episodes of the shortcut_ftnfeall1 checkpoint"
    ):
        fake.run(profile, [flow10, row], cache, tmp_path / "work", "a")  # its source is not trained yet

    fake.run(profile, [flow10, source, row], cache, tmp_path / "work", "a")
    assert fake.trained == ["flow10", "shortcut_ftnfeall1", "shortcut_ftonpol1"]
    source_ckpt = cache.get(train_spec(source, 0, profile))["result"]["checkpoint"]
    assert fake.rollouts == [(source_ckpt, source.infer, ROLLOUT_START_SEED, row.rollout_episodes)]
    demos, union = fake.data_roots[0], fake.data_roots[-1]
    assert fake.data_roots[1] == demos and union != demos  # only the on-policy row trains on the union
    assert f"--dataset.root={union}" in fake.commands[-1]  # its fine-tuning command reads it too
    assert read_stats(union) == read_stats(demos)
    data = cache.get(spec)["result"]["training_data"]
    assert data["episodes"] == data["demo_episodes"] + 2 and data["frames"] == data["demo_frames"] + 7

    # its checkpoint lost: retrained on the same recorded episodes (not recorded again)
    shutil.rmtree(Path(cache.get(spec)["result"]["checkpoint"]).parents[2])
    cache.path(eval_spec(row, 0, profile)).unlink()
    fake.run(profile, [flow10, source, row], cache, tmp_path / "work", "b")
    assert len(fake.rollouts) == 1 and fake.trained[-1] == "shortcut_ftonpol1"

    # its source replaced by a training with other losses (and re-evaluated): the episodes are recorded again from
    # the new checkpoint and the on-policy row, whose checkpoint is still there, is trained again on them
    source_spec = train_spec(source, 0, profile)
    record = cache.get(source_spec)
    record["result"]["logged_losses"] = [["1", 0.9]]
    cache.path(source_spec).write_text(json.dumps(record))
    fake.run(profile, [flow10, source, row], cache, tmp_path / "work", "c")
    assert len(fake.rollouts) == 2 and fake.trained[-1] == "shortcut_ftonpol1"
    again = cache.get(spec)["result"]["training_data"]["source_losses"]
    assert again == [["1", 0.9]]
    trained = len(fake.trained)
    fake.run(profile, [flow10, source, row], cache, tmp_path / "work", "d")  # now up to date: nothing runs
    assert len(fake.trained) == trained and len(fake.rollouts) == 2


def test_a_learning_curve_evaluates_each_saved_checkpoint_once_and_a_fine_tuning_has_none(tmp_path):
    from benchmarks.bypass.runner import curve_spec

    profile = replace(TINY, steps=4, curve_points=2, curve_eval_episodes=3)
    flow10, flow2, ft = tier_row("flow10"), tier_row("flow2"), tier_row("shortcut_ft2")
    # the curve's spacing is in the flow training's key, not in the fine-tuning's (it saves its last checkpoint)
    plain = replace(profile, curve_points=1)
    assert train_spec(flow10, 0, profile).config["profile"]["save_freq"] == 2
    assert "save_freq" not in train_spec(flow10, 0, plain).config["profile"]
    assert "save_freq" not in train_spec(ft, 0, profile).config["profile"]
    cache, fake, evaluated = ResultCache(tmp_path / "runs"), FakeRuns(), []

    def evaluate(checkpoint, infer, prof):
        evaluated.append((Path(checkpoint).parent.name, infer, prof.eval_episodes))
        return fake.eval(checkpoint, infer, prof)

    def run():
        return run_bypass_benchmark(
            profile,
            [flow10, flow2, ft],
            cache,
            tmp_path / "work",
            train_fn=fake.train,
            eval_fn=evaluate,
            log=lambda _: None,
        )

    out = run()
    at_step_2 = [e for e in evaluated if e[0] == "000002"]
    assert at_step_2 == [("000002", flow10.infer, 3), ("000002", flow2.infer, 3)]  # curve_eval_episodes each
    assert len(evaluated) == 5  # + the three final evaluations (flow10, flow2, the fine-tuning)
    assert sorted(r["row"] for r in out["curve"]) == ["flow10", "flow2"]
    assert cache.get(curve_spec(flow2, 0, profile, 2))["config"]["curve_step"] == 2
    assert len(run()["curve"]) == 2 and len(evaluated) == 5  # cached: nothing is evaluated again

    # a copy of the final checkpoint only (the curve's checkpoints gone, their evaluations not cached): the final
    # evaluations stand, the curve's points are not evaluated on a missing folder, and the log says so
    cache.path(curve_spec(flow2, 0, profile, 2)).unlink()
    shutil.rmtree(
        Path(cache.get(train_spec(flow10, 0, profile))["result"]["checkpoint"]).parents[1] / "000002"
    )
    logged = []
    out = run_bypass_benchmark(
        profile, [flow10, flow2], cache, tmp_path / "work", fake.train, evaluate, log=logged.append
    )
    assert len(evaluated) == 5 and [r["row"] for r in out["curve"]] == ["flow10"]
    assert any("flow2" in m and "at step 2: no checkpoint" in m for m in logged)


def test_the_report_turns_curve_and_final_evaluations_into_learning_curves():
    from benchmarks.bypass_tier import tier_curves

    profile = replace(PROFILES["full"].for_task("gates"), seeds=(0, 1))
    flow10, ft = tier_row("flow10"), tier_row("shortcut_ft2")

    def record(row, seed, wins, step=None):
        config = {} if step is None else {"curve_step": step}
        return {"row": row, "seed": seed, "config": config, "result": {"successes": [True] * wins + [False]}}

    outcome = {
        "evaluations": [record("flow10", 0, 3), record("flow10", 1, 1), record("shortcut_ft2", 0, 2)],
        "curve": [record("flow10", 0, 0, step=500), record("flow10", 1, 1, step=500)],
    }
    curves = tier_curves(outcome, [flow10, ft], profile)
    assert [(p["step"], p["seeds"], p["overall"]["successes"]) for p in curves["flow10"]] == [
        (500, [0, 1], 1),
        (3000, [0, 1], 4),
    ]
    assert [p["step"] for p in curves["shortcut_ft2"]] == [3500]  # its base's steps plus its own
    assert tier_curves({"evaluations": outcome["evaluations"], "curve": []}, [flow10], profile) == {}


def test_mode_coverage_counts_outer_gates_among_committed_episodes_and_compares_rows():
    from benchmarks.bypass_tier import COVERAGE_PAIRS, coverage_table
    from benchmarks.common.pairs import pair_verdicts

    def evaluation(row, seed, routes):
        episodes = [{"outcome": "success" if r else "collision", "route": r} for r in routes]
        return {
            "row": row,
            "seed": seed,
            "result": {"successes": [bool(r) for r in routes], "episodes": episodes},
        }

    wide, narrow = [2, -2, 1, -1, 0], [1, -1, 1, -1, 2, 0]
    evaluations = [evaluation("flow10", s, wide * 20) for s in (0, 1)]
    evaluations += [evaluation("flow2", s, narrow * 20) for s in (0, 1)]
    evaluations += [evaluation("cf", s, [0] * 10) for s in (0, 1)]  # never committed: no share
    rows = [tier_row(r) for r in ("flow10", "flow2", "cf")]
    entries = aggregate(evaluations, rows, routes=(-2, -1, 1, 2), outer=(-2, 2))
    by_row = {e["row"]: e for e in entries}
    assert by_row["flow10"]["outer"]["successes"] == 80 and by_row["flow10"]["outer"]["episodes"] == 160
    assert by_row["flow2"]["outer"]["per_seed"] == [[20, 100], [20, 100]]
    assert "outer" not in by_row["cf"] and by_row["cf"]["outer_of_all"]["rate"] == 0
    assert by_row["flow2"]["outer_of_all"]["per_seed"] == [[20, 120], [20, 120]]
    (verdict,) = pair_verdicts([by_row["flow10"], by_row["flow2"]], "outer", COVERAGE_PAIRS)
    assert (verdict["a"], verdict["b"], verdict["verdict"]) == ("flow2", "flow10", "below")
    text = coverage_table(entries, [verdict])
    assert "| 160 | 50 [" in text and "| 200 | 20 [" in text and "| 20/100 / 20/100 |" in text
    assert "- (a seed never passed the wall)" in text  # cf: listed, with no share of committed episodes


def test_the_closed_gates_task_keys_its_own_trainings_and_keeps_the_gates_keys():
    gates, closed = PROFILES["full"].for_task("gates"), PROFILES["full"].for_task("gates_closed")
    assert (closed.env_task, closed.demos, closed.steps, closed.eval_episodes) == ("gates", 600, 3000, 100)
    assert 0 < closed.closure_prob < 1 and gates.closure_prob == 0
    assert closed.env_config().closure_prob == closed.closure_prob and gates.env_config().closure_prob == 0
    assert "observation.environment_state" in closed.env_config().features_map.values()
    flow = tier_row("flow10")
    assert train_spec(flow, 0, closed).key != train_spec(flow, 0, gates).key
    assert train_spec(flow, 0, closed).config["geometry"]["closure_prob"] == closed.closure_prob
    assert "closure_prob" not in train_spec(flow, 0, closed).config["profile"]  # in the geometry only
    # the committed gates results are found under the keys they were stored with (before closed gates)
    runs = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "gates_full" / "runs"
    for row_id in ("flow10", "cf", "shortcut_ft2"):
        assert ResultCache(runs).get(train_spec(tier_row(row_id), 0, gates)) is not None, row_id


def test_success_per_layout_and_a_plug_collision_told_from_a_time_out():
    from benchmarks.bypass_tier import LAYOUT_PAIRS, in_layout, layout_cells, layout_table
    from lerobot_policy_cfvla.gates import GatesEnv

    env = GatesEnv(closure_prob=1.0)
    into_the_plug = np.array([[0.0, -0.8], [0.25, -0.3], [0.25, -0.12]])  # the inner gate at x = 0.25, shut
    assert (
        classify(into_the_plug, False, env=env)["outcome"] == "timeout"
    )  # all open: it has not hit anything
    env.use_layout("inner_closed")
    assert classify(into_the_plug, False, env=env)["outcome"] == "collision"

    def evaluation(row, seed, layouts_and_successes):
        episodes = [
            {"outcome": "success" if ok else "collision", "route": 0, "layout": k}
            for k, ok in layouts_and_successes
        ]
        return {
            "row": row,
            "seed": seed,
            "result": {"successes": [ok for _, ok in layouts_and_successes], "episodes": episodes},
        }

    good = [("open", True), ("inner_closed", True), ("outer_closed", True)] * 30
    drifting = [("open", True), ("inner_closed", False), ("outer_closed", True)] * 30
    evaluations = [evaluation("flow10", s, good) for s in (0, 1)] + [
        evaluation("flow2", s, drifting) for s in (0, 1)
    ]
    rows = [tier_row("flow10"), tier_row("flow2"), tier_row("cf")]
    cells = layout_cells(evaluations, rows, ("open", "inner_closed", "outer_closed"))
    assert set(cells["inner_closed"]) == {"flow10", "flow2"}  # cf has no episodes: left out
    assert cells["inner_closed"]["flow2"]["success"]["per_seed"] == [[0, 30], [0, 30]]
    assert cells["open"]["flow2"]["success"]["rate"] == 1.0
    restricted = in_layout(evaluations, "inner_closed")
    assert [len(r["result"]["episodes"]) for r in restricted] == [30] * 4
    assert not any(restricted[2]["result"]["successes"])
    assert in_layout([evaluation("cf", 0, [("open", True)])], "inner_closed") == []  # none of that layout
    verdicts = {k: pair_verdicts(list(c.values()), "success", LAYOUT_PAIRS) for k, c in cells.items()}
    (inner,) = verdicts["inner_closed"]
    assert (inner["a"], inner["b"], inner["verdict"]) == ("flow2", "flow10", "below")
    text = layout_table(cells, verdicts)
    assert "| flow NFE 2 (same ckpt) | 100 [" in text and "| 0 [0, 6] (60) |" in text
    assert "Within the episodes with inner pair shut:" in text


def test_a_profile_with_closed_gates_on_another_task_is_refused():
    with pytest.raises(ValueError, match="gates_closed"):
        replace(PROFILES["full"].for_task("gates"), closure_prob=0.5)
    with pytest.raises(ValueError, match="closure_prob > 0"):
        replace(PROFILES["full"].for_task("gates_closed"), closure_prob=0.0)
    with pytest.raises(ValueError, match="gates_hidden_inner"):  # hidden closures on the open task's keys
        replace(PROFILES["full"].for_task("gates"), closure_hidden=True)
    with pytest.raises(ValueError, match="closure_prob > 0"):
        replace(PROFILES["full"].for_task("gates_hidden_inner"), closure_prob=0.0)
    # another kind of closure under a task's name (gates_closed would share the shown closures' keys)
    for task, change in (
        ("gates_closed", {"closure_hidden": True}),
        ("gates_closed", {"closed_pair": "inner"}),
    ):
        with pytest.raises(ValueError, match="for_task"):
            replace(PROFILES["full"].for_task(task), **change)
    with pytest.raises(ValueError, match="closes gates with"):
        replace(PROFILES["full"].for_task("gates_hidden_inner"), closure_hidden=False)
    assert replace(PROFILES["full"].for_task("gates_hidden_inner"), closure_prob=0.3).closure_prob == 0.3


def test_the_hidden_closure_tasks_key_their_own_trainings_and_keep_the_closed_gates_keys():
    closed = PROFILES["full"].for_task("gates_closed")
    inner, outer = (
        PROFILES["full"].for_task("gates_hidden_inner"),
        PROFILES["full"].for_task("gates_hidden_outer"),
    )
    assert (inner.env_task, inner.demos, inner.steps, inner.eval_episodes) == ("gates", 600, 3000, 300)
    assert inner.closures() == {"closure_prob": 0.5, "closed_pair": "inner", "closure_hidden": True}
    assert outer.closures() == {"closure_prob": 0.5, "closed_pair": "outer", "closure_hidden": True}
    config = inner.env_config()
    assert (config.closed_pair, config.closure_hidden) == ("inner", True)
    assert "observation.environment_state" not in config.features_map.values()  # the policy cannot see it
    flow = tier_row("flow10")
    keys = {train_spec(flow, 0, p).key for p in (closed, inner, outer)}
    assert len(keys) == 3
    assert train_spec(flow, 0, inner).config["geometry"]["closed_pair"] == "inner"
    # the committed closed-gates results are found under the keys they were stored with (before hidden closures)
    runs = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "gates_closed_probe" / "runs"
    assert closed.eval_episodes == 100
    for row_id in ("flow10", "shortcut_ft2"):
        assert ResultCache(runs).get(train_spec(tier_row(row_id), 0, closed)) is not None, row_id
        assert ResultCache(runs).get(eval_spec(tier_row(row_id), 0, closed)) is not None, row_id


def test_the_lerobot_eval_line_names_the_closure_flags():
    from benchmarks.bypass_tier import closure_flags, outer_share

    assert closure_flags(PROFILES["full"].for_task("gates")) == ""
    assert (
        closure_flags(PROFILES["full"].for_task("gates_closed")).strip()
        == "--env.closure_prob=0.6666666666666666"
    )
    flags = closure_flags(PROFILES["full"].for_task("gates_hidden_outer")).split()
    assert flags == ["--env.closure_prob=0.5", "--env.closed_pair=outer", "--env.closure_hidden=true"]
    assert outer_share({"routes": {"-2": 30, "-1": 10, "1": 10, "2": 30}}, (-2, 2)) == 0.75


def seed_of(profile, layout: str) -> int:
    """The first env seed from 1000 whose reset draws ``layout`` on ``profile``'s env."""
    env = profile.env_config().env_class(**profile.env_config().gym_kwargs)
    return next(s for s in range(1000, 1100) if env.reset(seed=s) and env.layout == layout)


INTO_THE_GATE = [[0.0, -0.8], [0.25, -0.3], [0.25, -0.12]]  # toward the inner gate at x = 0.25


def evaluate_paths(
    monkeypatch, task: str, seeds: list, flags: list | None, paths: list | None = None
) -> dict:
    """``evaluate`` on recorded failed episodes of ``seeds`` (default: into the gate at x = 0.25 and stopping there,
    the first ending at once, as on a collision, the second at the step limit, as on a time-out)."""
    import torch

    import benchmarks.bypass.runner as runner

    profile = replace(PROFILES["quick"].for_task(task), eval_episodes=len(seeds))
    stall = INTO_THE_GATE + [INTO_THE_GATE[-1]] * (profile.max_episode_steps + 1 - len(INTO_THE_GATE))
    paths = paths or [INTO_THE_GATE, stall]
    index = [i for i, p in enumerate(paths) for _ in p]
    episodes = {
        "episode_index": torch.tensor(index),
        "observation.state": torch.tensor([p for path in paths for p in path]),
    }
    if flags is not None:
        episodes["observation.environment_state"] = torch.tensor([flags[i] for i in index])
    info = {"episodes": episodes, "per_episode": [{"success": False, "seed": s} for s in seeds]}
    monkeypatch.setattr(runner, "prepare_evaluation", lambda *a, **k: ({"gates": {0: None}}, *[None] * 5))
    monkeypatch.setattr(runner, "eval_policy", lambda **kwargs: info)
    monkeypatch.setattr(runner, "close_envs", lambda envs: None)
    return runner.evaluate("unused", {}, profile)


def test_evaluate_draws_each_episodes_layout_from_its_seed_and_classifies_with_its_plugs(monkeypatch):
    profile = PROFILES["quick"].for_task("gates_closed")
    seeds = [seed_of(profile, "inner_closed"), seed_of(profile, "open")]
    inner_shut, all_open = [1.0, 0.0, 0.0, 1.0], [1.0] * 4
    result = evaluate_paths(monkeypatch, "gates_closed", seeds, [inner_shut, all_open])
    assert result["episodes"] == [
        {"outcome": "collision", "route": 0, "layout": "inner_closed"},  # its plug
        {"outcome": "timeout", "route": 0, "layout": "open"},  # the same path with every gate open
    ]


def test_evaluate_refuses_layouts_the_episodes_contradict(monkeypatch):
    profile = PROFILES["quick"].for_task("gates_closed")
    seeds = [seed_of(profile, "inner_closed"), seed_of(profile, "open")]
    with pytest.raises(RuntimeError, match="seeds no longer match"):  # the frames flag another layout
        evaluate_paths(monkeypatch, "gates_closed", seeds, [[1.0] * 4, [1.0] * 4])
    hidden = PROFILES["quick"].for_task("gates_hidden_inner")
    wrong = [seed_of(hidden, "open"), seed_of(hidden, "open")]  # the first ended at the (shut) inner gate
    with pytest.raises(RuntimeError, match="its layout is not that one"):
        evaluate_paths(monkeypatch, "gates_hidden_inner", wrong, None)
    with pytest.raises(RuntimeError, match="no env seed"):
        evaluate_paths(monkeypatch, "gates_hidden_inner", [None, None], None)


def test_the_committed_closed_gates_episodes_meet_the_layouts_their_seeds_draw():
    """The probe's episodes (real eval_policy runs; their layouts read from the frames' flags when evaluated) are the
    layouts a reset with LeRobot's per-episode seeds draws today: the env's random stream and LeRobot's seed
    bookkeeping, which ``evaluate`` relies on for hidden closures, are unchanged."""
    profile = PROFILES["full"].for_task("gates_closed")
    env = profile.env_config().env_class(**profile.env_config().gym_kwargs)
    runs = (
        Path(__file__).resolve().parents[2]
        / "benchmarks"
        / "results"
        / "gates_closed_probe"
        / "runs"
        / "eval"
    )
    records = [json.loads(p.read_text()) for p in sorted(runs.glob("*/*.json"))]
    assert len(records) >= 10 and {r["seed"] for r in records} == {0, 1, 2}
    for record in records:
        layouts = [e["layout"] for e in record["result"]["episodes"]]
        assert layouts == [(env.reset(seed=1000 + i), env.layout)[1] for i in range(len(layouts))]


def test_evaluate_finds_hidden_layouts_the_frames_do_not_show(monkeypatch):
    profile = PROFILES["quick"].for_task("gates_hidden_inner")
    seeds = [seed_of(profile, "inner_closed"), seed_of(profile, "open")]
    result = evaluate_paths(monkeypatch, "gates_hidden_inner", seeds, None)
    assert [(e["outcome"], e["layout"]) for e in result["episodes"]] == [
        ("collision", "inner_closed"),  # the unseen plug
        ("timeout", "open"),
    ]


def test_the_per_seed_curves_keep_each_seeds_checkpoints_apart():
    from benchmarks.bypass_tier import final_steps, seed_curve_table, seed_curves, tier_curves

    profile = replace(PROFILES["full"].for_task("gates"), seeds=(0, 1))
    flow10, mip = tier_row("flow10"), tier_row("mip")

    def record(row, seed, wins, step=None):
        config = {} if step is None else {"curve_step": step}
        return {
            "row": row,
            "seed": seed,
            "config": config,
            "result": {"successes": [True] * wins + [False] * (4 - wins)},
        }

    outcome = {
        "evaluations": [record("mip", 0, 4), record("mip", 1, 0), record("flow10", 0, 2)],
        "curve": [
            record("mip", 1, 4, step=500),
            record("mip", 0, 0, step=500),
            record("flow10", 0, 1, step=500),
        ],
    }

    def per_seed(outcome):
        return seed_curves(
            outcome, tier_curves(outcome, [flow10, mip], profile), final_steps([flow10, mip], profile)
        )

    curves = per_seed(outcome)
    assert list(curves) == ["flow10", "mip"] and list(curves["mip"]) == ["0", "1"]
    assert curves["mip"]["0"] == [
        {"step": 500, "successes": 0, "episodes": 4},
        {"step": 3000, "successes": 4, "episodes": 4},
    ]
    assert [p["successes"] for p in curves["mip"]["1"]] == [4, 0]  # pooled, both steps would read 50%
    table = seed_curve_table(curves, {"mip": "mip (NFE 2)"})
    assert "| mip (NFE 2) | 0 | 0/4 | 4/4 | 0-100 |" in table
    assert "| flow10 | 0 | 1/4 | 2/4 | 25-50 |" in table
    one_point = {"ft": {"0": [{"step": 3500, "successes": 1, "episodes": 4}]}}
    assert "| ft | 0 | 1/4 | - |" in seed_curve_table(one_point, {})
    assert per_seed({"evaluations": outcome["evaluations"], "curve": []}) == {}
    at_final = outcome | {"curve": [*outcome["curve"], record("mip", 0, 1, step=3000)]}
    assert per_seed(at_final)["mip"]["0"][-1] == {
        "step": 3000,
        "successes": 4,
        "episodes": 4,
    }  # a curve point at the final step gives way to the final evaluation, once
    assert len(per_seed(at_final)["mip"]["0"]) == 2
