import pytest
from helpers import tiny_config
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import CFVLAConfig


def test_registered_as_cfvla_with_paper_defaults():
    assert PreTrainedConfig.get_choice_class("cfvla") is CFVLAConfig
    config = CFVLAConfig(device="cpu")
    assert config.type == "cfvla"
    assert (config.method, config.num_inference_steps, config.backbone) == ("cf", None, "pi05")
    assert config.inference_steps is None  # cf samples with its own two passes
    assert (config.coarse_input, config.coarse_inference, config.fine_step_size) == (
        "gaussian",
        "sample",
        1.0,
    )
    assert (config.fine_time, config.noise_variance, config.kl_weight, config.proxy_weight) == (
        0.1,
        1 / 81,
        0.1,
        1.0,
    )


def test_release_recipe_sets_the_release_switches_and_explicit_fields_win():
    release = CFVLAConfig(device="cpu", recipe="release")
    assert (release.coarse_input, release.coarse_inference, release.fine_step_size) == ("zeros", "mean", 0.1)
    mixed = CFVLAConfig(device="cpu", recipe="release", coarse_inference="sample", fine_time=0.2)
    assert (mixed.coarse_inference, mixed.fine_step_size) == ("sample", 0.2)
    assert CFVLAConfig(device="cpu", fine_step_size="fine_time", fine_time=0.3).fine_step_size == 0.3


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"backbone": "resnet"}, "Unknown backbone 'resnet'"),
        ({"method": "ddpm"}, "Unknown method 'ddpm'"),
        ({"fine_time": 1.0}, "fine_time"),
        ({"fine_time": 0.0}, "fine_time"),
        ({"noise_variance": 0.0}, "noise_variance"),
        ({"noise_variance": -1.0}, "must be positive"),
        ({"fine_step_size": 1.5}, "fine_step_size"),
        ({"fine_step_size": "half"}, "fine_step_size"),
        ({"coarse_input": "uniform"}, "coarse_input"),
        ({"coarse_inference": "mode"}, "coarse_inference"),
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"phase1_steps": -1}, "phase1_steps"),
        ({"force_phase": 3}, "force_phase"),
        ({"n_action_steps": 20, "chunk_size": 10}, "n_action_steps"),
        ({"kl_weight": -0.1}, "kl_weight"),
        ({"log_var_min": 1.0, "log_var_max": 0.0}, "log_var_min"),
        ({"lite_dim": 40, "lite_heads": 3}, "divisible"),
        ({"lite_heads": 0}, "lite_heads must be >= 1"),
        ({"lite_dropout": 1.5}, r"lite_dropout must lie in \[0, 1\)"),
        (
            {"backbone": "lite", "lite_pretrained_vision_weights": True},
            "--policy.lite_vision_encoder=resnet18",
        ),
        (
            {"backbone": "pi05", "lite_pretrained_vision_weights": True, "lite_vision_encoder": "resnet18"},
            "backbone=pi05 with lite_vision_encoder=resnet18 has none to load",
        ),
        (
            {"backbone": "lite", "pi05_weights": "lerobot/pi05_base"},
            "pi05_weights='lerobot/pi05_base'.*lite would",
        ),
        (
            {"backbone": "lite", "pi05_train_expert_only": True, "pi05_dtype": "bfloat16"},
            "pi05_dtype='bfloat16', pi05_train_expert_only=True: settings of backbone=pi05",
        ),
        ({"lite_dim": 36}, "multiple of 8"),
        ({"task_when_missing": "  "}, "task_when_missing"),
        ({"method": "shortcut", "num_inference_steps": 3}, "power|K = 1, 2, 4"),
        ({"method": "shortcut", "num_inference_steps": 16}, "shortcut_grid=8"),
        ({"shortcut_grid": 12}, "shortcut_grid must be a power of two"),
        ({"shortcut_grid": 1}, "shortcut_grid"),
        (
            {"method": "shortcut", "shortcut_map_fraction": 1.0},
            "shortcut_map_fraction=1 trains no flow-matching",
        ),
        ({"shortcut_map_fraction": 1.5}, r"shortcut_map_fraction must lie in \[0, 1\]"),
        ({"method": "shortcut", "shortcut_map_nfe": 3}, "shortcut_map_nfe must be a power of two"),
        ({"method": "shortcut", "shortcut_map_nfe": 8}, "below shortcut_grid=8"),
        ({"method": "shortcut", "shortcut_map_nfe": 0}, "shortcut_map_nfe must be a power of two below"),
        (
            {"method": "shortcut", "shortcut_targets": "consistency", "shortcut_map_nfe": 2},
            "two steps of 1/4, which shortcut_map_nfe=2 never trains",
        ),
        (
            {
                "method": "shortcut",
                "shortcut_map_fraction": 1.0,
                "shortcut_teacher_path": "t",
                "num_inference_steps": 8,
            },
            "smallest step 1/8, which shortcut_map_fraction=1 never trains",
        ),
        (
            {"method": "shortcut", "shortcut_map_nfe": 2, "num_inference_steps": 4},
            "--policy.num_inference_steps=2 or 8",
        ),
        ({"method": "flow", "shortcut_map_nfe": 2}, "only read by method=shortcut"),
        ({"method": "shortcut", "shortcut_map_nfe": 2, "shortcut_map_fraction": 0.0}, "never be used"),
        ({"shortcut_map_fraction": -0.1}, "shortcut_map_fraction"),
        ({"shortcut_targets": "ema"}, "shortcut_targets"),
        ({"shortcut_teacher_steps": 0}, "shortcut_teacher_steps"),
        ({"method": "shortcut", "shortcut_targets": "consistency", "shortcut_teacher_path": "x"}, "distill"),
        ({"method": "flow", "shortcut_teacher_path": "x"}, "only read by method=shortcut"),
        ({"method": "shortcut", "shortcut_teacher_path": "x", "shortcut_map_fraction": 0.0}, "never be used"),
    ],
)
def test_bad_settings_raise_clear_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        CFVLAConfig(device="cpu", **overrides)


def test_map_nfe_samples_at_its_own_nfe_and_at_its_flow_step_while_flow_rows_train():
    shortcut = {"method": "shortcut", "shortcut_map_nfe": 2}
    assert CFVLAConfig(device="cpu", **shortcut).inference_steps == 2
    assert CFVLAConfig(device="cpu", num_inference_steps=8, **shortcut).inference_steps == 8
    assert CFVLAConfig(device="cpu", method="shortcut", shortcut_map_nfe=4).inference_steps == 4  # its NFE
    every_row = {**shortcut, "shortcut_map_fraction": 1.0, "shortcut_teacher_path": "teacher"}
    assert CFVLAConfig(device="cpu", **every_row).shortcut_map_fraction == 1.0
    with pytest.raises(ValueError, match="which shortcut_map_fraction=1 never trains"):
        CFVLAConfig(device="cpu", num_inference_steps=8, **every_row)  # no flow-matching rows: 8 never learnt
    with pytest.raises(ValueError, match=r"--policy\.num_inference_steps=2; for every NFE"):
        CFVLAConfig(device="cpu", num_inference_steps=4, **every_row)
    # consistency targets of 1/K come from 1/(2K): allowed where that is the trained smallest step
    assert (
        CFVLAConfig(device="cpu", shortcut_targets="consistency", shortcut_grid=4, **shortcut).shortcut_grid
        == 4
    )


def test_num_inference_steps_default_depends_on_the_method_and_an_explicit_value_wins():
    assert CFVLAConfig(device="cpu", method="flow").inference_steps == 10
    assert CFVLAConfig(device="cpu", method="shortcut").inference_steps == 2
    assert CFVLAConfig(device="cpu", method="shortcut", num_inference_steps=4).inference_steps == 4


def test_method_defaults_are_the_settings_dataclasses():
    from dataclasses import fields

    from lerobot_policy_cfvla.methods import METHODS

    config = CFVLAConfig(device="cpu")
    for name, (_, settings_class) in METHODS.items():
        defaults = settings_class()
        for f in fields(settings_class):
            if f.name in ("num_inference_steps", "fine_step_size", "coarse_input", "coarse_inference"):
                continue  # resolved per method / recipe in the config
            assert getattr(config, f.name) == getattr(defaults, f.name), (name, f.name)


def test_missing_action_feature_is_named():
    config = tiny_config(output_features={})
    with pytest.raises(ValueError, match="needs an 'action' output feature"):
        config.validate_features()


def test_action_dim_above_limit_names_the_fix():
    config = tiny_config(output_features={"action": PolicyFeature(FeatureType.ACTION, (40,))})
    with pytest.raises(ValueError, match="max_action_dim=40"):
        config.validate_features()
    tiny_config(
        output_features={"action": PolicyFeature(FeatureType.ACTION, (40,))}, max_action_dim=40
    ).validate_features()


def test_needs_an_observation_input():
    config = tiny_config(input_features={})
    with pytest.raises(ValueError, match="at least one image"):
        config.validate_features()


def test_presets_and_delta_indices():
    config = tiny_config(chunk_size=6, n_action_steps=3, optimizer_lr=1e-3)
    assert config.action_delta_indices == list(range(6))
    assert config.observation_delta_indices is None and config.reward_delta_indices is None
    assert config.get_optimizer_preset().lr == 1e-3
    assert config.get_scheduler_preset().peak_lr == 1e-3


def test_optimizer_defaults_follow_the_backbone_and_explicit_values_win():
    lite = CFVLAConfig(device="cpu", backbone="lite")
    pi05 = CFVLAConfig(device="cpu", backbone="pi05")
    assert (lite.optimizer_lr, pi05.optimizer_lr) == (3e-4, 5e-5)
    assert pi05.get_scheduler_preset().num_decay_steps == 60_000
    assert CFVLAConfig(device="cpu", backbone="pi05", optimizer_lr=1e-5).optimizer_lr == 1e-5
    with pytest.raises(ValueError, match="optimizer_lr"):
        CFVLAConfig(device="cpu", backbone="lite", optimizer_lr=0.0)


@pytest.mark.parametrize("scale", [-0.5, float("nan"), float("inf")])
def test_sampling_noise_scale_must_be_finite_and_non_negative(scale):
    with pytest.raises(ValueError, match="sampling_noise_scale must be a finite number >= 0"):
        tiny_config(method="flow", sampling_noise_scale=scale)


@pytest.mark.parametrize("method", ["cf", "mip"])
def test_sampling_noise_scale_is_refused_where_it_means_nothing(method):
    with pytest.raises(ValueError, match=f"sampling_noise_scale=0.5 has no meaning for method={method}"):
        tiny_config(method=method, sampling_noise_scale=0.5)
    assert tiny_config(method=method).sampling_noise_scale == 1.0  # the default is accepted everywhere


@pytest.mark.parametrize("method", ["flow", "shortcut"])
def test_sampling_noise_scale_is_accepted_for_the_samplers_that_start_from_noise(method):
    assert tiny_config(method=method, sampling_noise_scale=0.0).sampling_noise_scale == 0.0


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.5, 1.5])
def test_ema_decay_must_lie_strictly_between_zero_and_one(decay):
    with pytest.raises(ValueError, match="ema_decay must lie in \\(0, 1\\)"):
        tiny_config(ema_decay=decay)
    assert tiny_config(ema_decay=0.99).ema_decay == 0.99 and tiny_config().ema_decay is None


def test_ema_decay_is_refused_for_a_peft_adapter():
    with pytest.raises(ValueError, match=r"ema_decay=0\.99 with a PEFT adapter"):
        tiny_config(ema_decay=0.99, use_peft=True)


def test_shortcut_ema_targets_are_refused_with_a_teacher_checkpoint():
    with pytest.raises(ValueError, match=r"shortcut_ema_targets .* unset one"):
        tiny_config(
            method="shortcut", num_inference_steps=2, shortcut_teacher_path="t", shortcut_ema_targets=True
        )


def test_shortcut_ema_targets_are_refused_where_nothing_reads_them():
    with pytest.raises(ValueError, match="shortcut_ema_targets is only read by method=shortcut"):
        tiny_config(method="flow", shortcut_ema_targets=True)
    with pytest.raises(
        ValueError, match="shortcut_map_fraction=0 trains no flow-map rows, so shortcut_ema_targets"
    ):
        tiny_config(
            method="shortcut", num_inference_steps=2, shortcut_map_fraction=0.0, shortcut_ema_targets=True
        )


def test_every_config_field_of_the_plugin_is_documented_in_the_readme():
    import dataclasses
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## Every config field") : readme.index("### Reloading a checkpoint")]
    documented = set(re.findall(r"`([a-z0-9_]+)`", section))
    inherited = {field.name for field in dataclasses.fields(PreTrainedConfig)}
    own = [field.name for field in dataclasses.fields(CFVLAConfig) if field.name not in inherited]
    assert len(own) > 50
    assert [name for name in own if name not in documented] == []


def test_settings_a_method_never_reads_are_warned_about(caplog):
    with caplog.at_level("WARNING"):
        CFVLAConfig(device="cpu", method="cf")
        CFVLAConfig(device="cpu", method="flow", num_inference_steps=4)
    assert "has no effect" not in caplog.text  # the defaults, and a setting the method reads
    with caplog.at_level("WARNING"):
        CFVLAConfig(device="cpu", method="mip", num_inference_steps=4)
        CFVLAConfig(device="cpu", method="flow", force_phase=1)
    assert "num_inference_steps=4 has no effect with method=mip" in caplog.text
    assert (
        "force_phase=1 (read by method=cf): settings of other methods, which have no effect with method=flow"
        in (caplog.text)
    )


@pytest.mark.parametrize(
    "overrides, listed",
    [
        (
            {"method": "flow", "refinement": False, "kl_weight": 9.0},
            "kl_weight=9.0, refinement=False (read by method=cf)",
        ),
        (
            {"method": "flow", "recipe": "release"},
            "recipe='release', fine_step_size=0.1, coarse_input='zeros', coarse_inference='mean' (read by method=cf)",
        ),
        ({"method": "mip", "coarse_inference": "mean"}, "coarse_inference='mean' (read by method=cf)"),
        ({"method": "cf", "mip_fine_time": 0.5}, "mip_fine_time=0.5 (read by method=mip)"),
        ({"method": "cf", "shortcut_grid": 4}, "shortcut_grid=4 (read by method=shortcut)"),
        (
            {"method": "mip", "flow_time_beta_alpha": 2.0},
            "flow_time_beta_alpha=2.0 (read by method=flow, shortcut)",
        ),
    ],
)
def test_every_setting_only_other_methods_read_is_named_when_set(caplog, overrides, listed):
    with caplog.at_level("WARNING"):
        CFVLAConfig(device="cpu", **overrides)
    assert listed in caplog.text
    assert f"have no effect with method={overrides['method']}" in caplog.text


def test_a_setting_the_method_reads_or_a_default_is_not_warned_about(caplog):
    with caplog.at_level("WARNING"):
        CFVLAConfig(device="cpu", method="cf", refinement=False, recipe="release", phase1_steps=10)
        CFVLAConfig(device="cpu", method="shortcut", flow_time_beta_alpha=2.0, shortcut_grid=4)
        CFVLAConfig(device="cpu", method="mip", mip_fine_time=0.3)
        CFVLAConfig(device="cpu", method="flow")
    assert "settings of other methods" not in caplog.text


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            {"backbone": "pi05", "lite_dim": 64},
            r"lite_dim=64: settings of backbone=lite, which backbone=pi05 would",
        ),
        ({"backbone": "pi05", "lite_image_size": 32}, r"--policy\.backbone=lite to use them"),
        ({"backbone": "pi05", "lite_vision_encoder": "resnet18"}, "lite_vision_encoder='resnet18'"),
        ({"backbone": "lite", "pi05_min_period": 1e-3}, "pi05_min_period=0.001: settings of backbone=pi05"),
    ],
)
def test_settings_of_the_other_backbone_are_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        CFVLAConfig(device="cpu", **overrides)


def test_a_default_step_count_is_saved_unset_so_another_method_takes_its_own(tmp_path):
    import json

    from lerobot.configs.policies import PreTrainedConfig

    CFVLAConfig(device="cpu", backbone="lite", method="shortcut")._save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["num_inference_steps"] is None
    as_flow = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--method=flow"])
    assert (as_flow.method, as_flow.inference_steps) == ("flow", 10)
    assert PreTrainedConfig.from_pretrained(tmp_path).inference_steps == 2
    CFVLAConfig(device="cpu", backbone="lite", method="shortcut", num_inference_steps=4)._save_pretrained(
        tmp_path
    )
    chosen = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--method=flow"])
    assert chosen.inference_steps == 4  # a value the user chose is kept


def test_lerobot_train_shows_the_configs_own_message_not_only_draccus_generic_one(tmp_path):
    import os
    import subprocess

    from helpers import BIN

    args = [
        str(BIN / "lerobot-train"),
        "--policy.type=cfvla",
        "--policy.backbone=lite",
        "--policy.lite_heads=0",
    ]
    args += ["--policy.push_to_hub=false", "--dataset.repo_id=local/none", f"--output_dir={tmp_path / 'out'}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "Couldn't instantiate class CFVLAConfig" in proc.stderr  # what draccus alone would show
    assert "Invalid --policy settings: lite_heads must be >= 1, got 0." in proc.stderr
