"""Simulator-tier rows and the lerobot-train command lines built from them."""

from pathlib import Path

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig

import lerobot_policy_cfvla  # noqa: F401 (registers --policy.type=cfvla)
from benchmarks.common.rows import ROWS
from benchmarks.sim.profile import PROFILES, SimProfile
from benchmarks.sim.rows import SIM_ROWS, SIM_ROWS_BY_ID, cli_fields, cli_value, policy_fields
from benchmarks.sim.train import train_command

PROFILE = PROFILES["full"]


def test_every_paper_row_and_both_peers_are_present():
    ids = [row.id for row in SIM_ROWS]
    assert ids[: len(ROWS)] == [row.id for row in ROWS]
    assert {"act", "diffusion"} <= set(ids)
    assert len(set(ids)) == len(ids)


def test_inference_only_rows_share_their_training_and_nothing_else_does():
    by_training = {}
    for row in SIM_ROWS:
        by_training.setdefault(row.train_id, set()).add(row.id)
    shared = sorted(sorted(ids) for ids in by_training.values() if len(ids) > 1)
    assert shared == [
        ["cf", "cf_nfe1"],
        ["flow10", "flow10_noise050", "flow2", "flow2_noise050"],
        ["shortcut1", "shortcut2", "shortcut2_noise050", "shortcut4"],
        ["shortcut_ft1", "shortcut_ft2", "shortcut_ft2_noise050", "shortcut_ft4", "shortcut_ft8"],
        ["shortcut_ftlow2", "shortcut_ftlow8"],
    ]
    noise = SIM_ROWS_BY_ID["shortcut_ft2_noise050"]
    assert noise.infer == {"num_inference_steps": 2, "sampling_noise_scale": 0.5} and not noise.curve
    assert noise.init_from == "flow10" and SIM_ROWS_BY_ID["shortcut2"].curve
    assert not SIM_ROWS_BY_ID["shortcut1"].curve  # one curve per shortcut training: its NFE 2 row's


def test_cli_values_are_what_draccus_parses():
    assert cli_value(None) == "null"
    assert cli_value(False) == "false"
    assert cli_value([64, 128]) == "[64,128]"
    assert cli_fields({"a": 1, "b": True}) == ["--policy.a=1", "--policy.b=true"]


def test_budget_is_shared_and_row_fields_win():
    cf = policy_fields(SIM_ROWS_BY_ID["cf"], PROFILE)
    no_phase1 = policy_fields(SIM_ROWS_BY_ID["cf_no_phase1"], PROFILE)
    assert cf["phase1_steps"] == PROFILE.steps // 3 > 0
    assert no_phase1["phase1_steps"] == 0
    act = policy_fields(SIM_ROWS_BY_ID["act"], PROFILE)
    assert act["chunk_size"] == cf["chunk_size"] and act["n_action_steps"] == cf["n_action_steps"]
    assert act["pretrained_backbone_weights"] is None  # offline: no ImageNet download
    diffusion = policy_fields(SIM_ROWS_BY_ID["diffusion"], PROFILE)
    assert diffusion["pretrained_backbone_weights"] is None
    assert diffusion["horizon"] % 2 ** len(diffusion["down_dims"]) == 0  # the U-Net's downsampling needs it


@pytest.mark.parametrize("row_id", [row.id for row in SIM_ROWS if not row.init_from])
def test_train_command_parses_into_lerobot_train_config(row_id, tmp_path):
    row = SIM_ROWS_BY_ID[row_id]
    command = train_command(row, PROFILE, tmp_path / "data", tmp_path / "out", seed=2)
    assert Path(command[0]).name == "lerobot-train"
    cfg = draccus.parse(TrainPipelineConfig, args=command[1:])
    assert cfg.policy.type == row.policy_type
    assert (cfg.steps, cfg.batch_size, cfg.seed) == (PROFILE.steps, PROFILE.batch_size, 2)
    assert cfg.save_freq == PROFILE.steps and cfg.wandb.enable is False
    for field, value in policy_fields(row, PROFILE).items():
        parsed = getattr(cfg.policy, field)
        assert (list(parsed) if isinstance(parsed, tuple) else parsed) == value, field


def test_profiles_render_demos_and_evaluation_alike():
    for profile in PROFILES.values():
        render = profile.render
        assert render.image_size == profile.image_size
        assert render.max_episode_steps == profile.max_episode_steps
        assert not (render.shadows or render.multisampling or render.reflections)


def test_profile_validation():
    with pytest.raises(ValueError, match="task"):
        SimProfile(tasks=(), seeds=(0,), demos_per_task=1, steps=1, eval_episodes=1)
    with pytest.raises(ValueError, match="steps"):
        SimProfile(tasks=("push-v3",), seeds=(0,), demos_per_task=1, steps=0, eval_episodes=1)
    with pytest.raises(ValueError, match="dataloader_start_method must be one of"):
        SimProfile(
            tasks=("push-v3",),
            seeds=(0,),
            demos_per_task=1,
            steps=1,
            eval_episodes=1,
            dataloader_start_method="thread",
        )


def test_eval_envs_are_clamped_to_the_episodes():
    base = dict(tasks=("push-v3",), seeds=(0,), demos_per_task=1, steps=1, eval_batch_size=10)
    assert SimProfile(**base, eval_episodes=4).eval_n_envs == 4
    assert SimProfile(**base, eval_episodes=25).eval_n_envs == 10


def test_a_fine_tuning_command_parses_with_the_base_checkpoint_as_path_and_teacher(tmp_path):
    from benchmarks.sim.train import finetune_command

    row = SIM_ROWS_BY_ID["shortcut_ft2"]
    base = str(tmp_path / "flow" / "pretrained_model")
    command = finetune_command(row, PROFILE, tmp_path / "data", tmp_path / "out", 1, base)
    assert f"--policy.path={base}" in command and f"--policy.shortcut_teacher_path={base}" in command
    assert f"--steps={row.train_steps(PROFILE.steps)}" in command
    assert not any(a.startswith("--policy.type") or a.startswith("--policy.backbone") for a in command)
