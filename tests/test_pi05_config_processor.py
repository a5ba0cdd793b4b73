"""backbone=pi05: its config fields, feature checks, and pi0.5's processor pipeline (offline tokenizer)."""

from __future__ import annotations

import json

import draccus
import pytest
import torch
from helpers import (
    CHUNK,
    STATE_DIM,
    TASK,
    pi05_batch,
    raw_batch,
    tiny_features,
    tiny_pi05_config,
    tiny_pi05_stats,
    tiny_stats,
    write_tiny_paligemma_tokenizer,
)
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import TokenizerProcessorStep

from lerobot_policy_cfvla import CFVLAConfig, CFVLAPolicy, make_cfvla_pre_post_processors
from lerobot_policy_cfvla.backbones.pi05 import pi05_sizes
from lerobot_policy_cfvla.backbones.pi05_network import FULL_SIZES


@pytest.fixture(scope="module")
def tokenizer_dir(tmp_path_factory):
    return write_tiny_paligemma_tokenizer(tmp_path_factory.mktemp("tokenizer"))


# --- config ----------------------------------------------------------------------------------------------


def test_pi05_defaults_to_pi05_quantile_normalisation_and_an_explicit_mapping_wins():
    assert (
        CFVLAConfig(device="cpu", backbone="lite").normalization_mapping["STATE"]
        is NormalizationMode.MEAN_STD
    )
    pi05 = CFVLAConfig(device="cpu", backbone="pi05")
    assert pi05.normalization_mapping == {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.QUANTILES,
        "ENV": NormalizationMode.IDENTITY,
        "ACTION": NormalizationMode.QUANTILES,
    }
    assert pi05_sizes(pi05) == FULL_SIZES  # the defaults are pi0.5's sizes
    mapping = '{"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MIN_MAX"}'
    parsed = draccus.parse(
        CFVLAConfig, args=["--backbone=pi05", "--device=cpu", f"--normalization_mapping={mapping}"]
    )
    assert parsed.normalization_mapping["ACTION"] is NormalizationMode.MIN_MAX
    explicit = CFVLAConfig(
        device="cpu", backbone="pi05", normalization_mapping={"ACTION": NormalizationMode.MEAN_STD}
    )
    assert explicit.normalization_mapping == {"ACTION": NormalizationMode.MEAN_STD}


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"pi05_dtype": "float16"}, "Unknown pi05_dtype"),
        ({"pi05_compile_mode": "fast"}, "Unknown pi05_compile_mode"),
        ({"pi05_image_size": 30, "pi05_vision_patch_size": 8}, "multiple of pi05_vision_patch_size"),
        ({"pi05_vision_width": 30, "pi05_vision_heads": 4}, "divisible by pi05_vision_heads"),
        ({"pi05_expert_width": 33}, "pi05_expert_width must be even"),
        ({"pi05_vlm_depth": 0}, "pi05_vlm_depth must be >= 1"),
        ({"pi05_empty_cameras": -1}, "pi05_empty_cameras"),
        ({"pi05_min_period": 5.0}, "pi05_min_period"),
        ({"pi05_weights": " "}, "pi05_weights"),
    ],
)
def test_bad_pi05_settings_raise_clear_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        CFVLAConfig(device="cpu", backbone="pi05", **overrides)


def test_pi05_needs_state_and_a_camera_and_adds_empty_cameras():
    inputs, _ = tiny_features()
    no_state = {k: v for k, v in inputs.items() if k != "observation.state"}
    with pytest.raises(ValueError, match="writes the discretised state into the prompt"):
        tiny_pi05_config(input_features=no_state).validate_features()
    no_camera = {"observation.state": inputs["observation.state"]}
    with pytest.raises(ValueError, match="at least one camera"):
        tiny_pi05_config(input_features=no_camera).validate_features()
    gray = {**inputs, "observation.image": PolicyFeature(FeatureType.VISUAL, (1, 32, 32))}
    with pytest.raises(ValueError, match="RGB"):
        tiny_pi05_config(input_features=gray).validate_features()

    torch.manual_seed(0)
    policy = CFVLAPolicy(tiny_pi05_config(pi05_empty_cameras=1)).eval()
    assert "observation.images.empty_camera_0" in policy.config.image_features
    backbone, tokens_per_camera = policy.model.backbone, (32 // 8) ** 2
    backbone.drop_prefix_padding = False  # the empty slot's image tokens are padding in the prefix ...
    mask = backbone.encode(pi05_batch(with_actions=False)).prefix_pad_masks
    assert mask[:, :tokens_per_camera].all() and not mask[:, tokens_per_camera : 2 * tokens_per_camera].any()
    backbone.drop_prefix_padding = True  # ... which the prefix pass drops by default
    dropped = backbone.encode(pi05_batch(with_actions=False)).prefix_pad_masks
    assert dropped.shape[1] == mask.shape[1] - tokens_per_camera and dropped[:, :tokens_per_camera].all()
    assert policy.predict_action_chunk(pi05_batch(with_actions=False)).shape == (3, CHUNK, 2)


# --- processor -------------------------------------------------------------------------------------------


def pi05_processors(tokenizer_dir, **overrides):
    config = tiny_pi05_config(pi05_tokenizer_name_or_path=str(tokenizer_dir), **overrides)
    return config, *make_cfvla_pre_post_processors(config, tiny_pi05_stats())


def test_pi05_pipeline_is_pi05s(tokenizer_dir):
    _, pre, post = pi05_processors(tokenizer_dir)
    assert [type(step).__name__ for step in pre.steps] == [
        "RenameObservationsProcessorStep",
        "AddBatchDimensionProcessorStep",
        "NormalizerProcessorStep",
        "FillMissingTaskStep",
        "Pi05PrepareStateTokenizerProcessorStep",
        "EmbeddedTokenizerStep",  # LeRobot's TokenizerProcessorStep, saving its tokenizer in the checkpoint
        "DeviceProcessorStep",
    ]
    assert isinstance(pre.steps[5], TokenizerProcessorStep)
    assert [type(step).__name__ for step in post.steps] == [
        "UnnormalizerProcessorStep",
        "DeviceProcessorStep",
    ]


def test_pi05_preprocessing_writes_the_state_into_the_tokenized_prompt(tokenizer_dir):
    from transformers import AutoTokenizer

    config, pre, _ = pi05_processors(tokenizer_dir)
    batch = raw_batch(batch_size=2)
    batch["observation.state"] = torch.tensor([[-1.0, 0.0], [0.5, 1.0]])  # stats: q01 = -1, q99 = 1
    out = pre(batch)
    tokens, mask = out["observation.language.tokens"], out["observation.language.attention_mask"]
    assert tokens.shape == (2, config.pi05_tokenizer_max_length) and mask.dtype == torch.bool
    assert mask[:, 0].all() and not mask[:, -1].any()  # right padding
    text = AutoTokenizer.from_pretrained(tokenizer_dir).decode(tokens[0][mask[0]], skip_special_tokens=True)
    assert text.startswith("Task: Push the T-shaped block")
    torch.testing.assert_close(out["observation.state"], batch["observation.state"])  # [-1, 1] already
    policy = CFVLAPolicy(config).eval()
    assert policy.predict_action_chunk(out).shape == (2, CHUNK, 2)


def test_pi05_prompt_discretises_the_normalised_state(tokenizer_dir):
    _, pre, _ = pi05_processors(tokenizer_dir)
    step = pre.steps[4]
    batch = raw_batch(batch_size=1)
    batch["observation.state"] = torch.tensor([[-1.0, 1.0]])
    transition = pre.to_transition(batch)
    for earlier in pre.steps[:4]:
        transition = earlier(transition)
    prompt = step(transition)["complementary_data"]["task"][0]
    assert prompt == f"Task: {TASK}, State: 0 255;\nAction: "


def test_empty_tasks_are_filled_or_rejected(tokenizer_dir):
    _, pre, _ = pi05_processors(tokenizer_dir, task_when_missing=TASK)
    batch = raw_batch(batch_size=1)
    batch["task"] = [""]
    assert pre(batch)["observation.language.attention_mask"].sum() > 5
    _, strict, _ = pi05_processors(tokenizer_dir)
    with pytest.raises(ValueError, match="empty task string"):
        strict(batch)


def test_missing_quantile_stats_are_a_clear_error(tokenizer_dir):
    config = tiny_pi05_config(pi05_tokenizer_name_or_path=str(tokenizer_dir))
    with pytest.raises(ValueError, match=r"lack \['q01', 'q99'\], which QUANTILES normalisation needs"):
        make_cfvla_pre_post_processors(config, tiny_stats())


def test_tokenizer_problems_are_clear_errors(tokenizer_dir, tmp_path):
    with pytest.raises(OSError, match="pi05_tokenizer_name_or_path"):
        pi05_processors(tmp_path / "no-tokenizer")
    with pytest.raises(ValueError, match="raise pi05_vocab_size"):
        pi05_processors(tokenizer_dir, pi05_vocab_size=100)


def test_saved_pi05_pipeline_reloads(tokenizer_dir, tmp_path):
    config, pre, post = pi05_processors(tokenizer_dir, task_when_missing=TASK)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, _ = make_pre_post_processors(config, pretrained_path=str(tmp_path))
    batch = raw_batch(batch_size=2)
    batch["task"] = ["", TASK]
    a, b = pre(batch), pre2(batch)
    assert torch.equal(a["observation.language.tokens"], b["observation.language.tokens"])
    assert a["observation.state"].shape == (2, STATE_DIM)


def test_a_checkpoint_loads_its_tokenizer_where_the_training_path_does_not_exist(tmp_path):
    """The tokenizer travels in the checkpoint: a saved local path missing on another machine does not matter."""
    import shutil

    from helpers import write_tiny_paligemma_tokenizer

    moved = write_tiny_paligemma_tokenizer(tmp_path / "only_on_the_training_machine")
    config, pre, post = pi05_processors(moved, task_when_missing=TASK)
    ckpt = tmp_path / "ckpt"
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    batch = raw_batch(batch_size=2)
    expected = pre(batch)["observation.language.tokens"]
    shutil.rmtree(moved)
    saved = json.loads((ckpt / "policy_preprocessor.json").read_text())
    assert any(step["config"].get("tokenizer_name") == str(moved) for step in saved["steps"])
    assert all(f.suffix in (".json", ".safetensors") for f in ckpt.iterdir())  # nothing to unpickle
    loaded, _ = make_pre_post_processors(config, pretrained_path=str(ckpt))
    assert torch.equal(loaded(batch)["observation.language.tokens"], expected)
    with pytest.raises(OSError, match="pi05_tokenizer_name_or_path"):  # a fresh pipeline still needs the path
        pi05_processors(moved)


def test_full_size_pi05_without_weights_is_refused_unless_from_scratch_is_asked_for():
    inputs, outputs = tiny_features()
    config = CFVLAConfig(device="cpu", backbone="pi05", input_features=inputs, output_features=outputs)
    assert config.pi05_full_size and not CFVLAConfig(device="cpu", pi05_vlm_depth=2).pi05_full_size
    with pytest.raises(
        ValueError, match=r"--policy\.pi05_weights=.*--policy\.backbone=lite.*pi05_from_scratch"
    ):
        CFVLAPolicy(config)
    config.pi05_from_scratch = True
    with torch.device("meta"):  # the ~4.1B network is built (on the meta device: no memory)
        policy = CFVLAPolicy(config)
    assert sum(p.numel() for p in policy.parameters()) > 3e9


def test_a_big_pi05_with_one_size_reduced_is_still_refused_from_random_weights():
    inputs, outputs = tiny_features()
    config = CFVLAConfig(
        device="cpu", backbone="pi05", input_features=inputs, output_features=outputs, pi05_vlm_depth=6
    )
    assert not config.pi05_full_size  # the old guard, full size only, let this ~2.5B network through
    # on the meta device, so that a guard that lets it through fails here instead of allocating 10 GB
    with (
        torch.device("meta"),
        pytest.raises(ValueError, match=r"~2\.5B parameters.*pi05_weights=.*from_scratch"),
    ):
        CFVLAPolicy(config)


class _AcceleratorMadeError(Exception):
    pass


def _lerobot_train_mixed_precision(monkeypatch, policy_config) -> str | None:
    """The ``mixed_precision`` lerobot-train gives Accelerate for this policy config (the run stops there)."""
    import accelerate
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.scripts import lerobot_train

    def stop(**kwargs):
        raise _AcceleratorMadeError(kwargs.get("mixed_precision"))

    monkeypatch.setattr(accelerate, "Accelerator", stop)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/none"), policy=policy_config)
    with pytest.raises(_AcceleratorMadeError) as made:
        lerobot_train.train(cfg)
    return made.value.args[0]


def test_lerobot_train_autocasts_from_pi05_dtype_as_for_lerobots_pi05(monkeypatch):
    from helpers import tiny_config, tiny_pi05_config

    bf16 = tiny_pi05_config(pi05_dtype="bfloat16", pi05_from_scratch=True)
    assert bf16.dtype == "bfloat16"
    assert _lerobot_train_mixed_precision(monkeypatch, bf16) == "bf16"
    fp32 = tiny_pi05_config(pi05_from_scratch=True)
    assert _lerobot_train_mixed_precision(monkeypatch, fp32) == "no"
    lite = tiny_config(use_amp=True)
    assert not hasattr(lite, "dtype")  # lite keeps LeRobot's use_amp meaning
    assert _lerobot_train_mixed_precision(monkeypatch, lite) == "bf16"
    assert _lerobot_train_mixed_precision(monkeypatch, tiny_config()) is None


def test_use_amp_with_pi05_warns_that_lerobot_train_uses_pi05_dtype(caplog):
    from helpers import tiny_config, tiny_pi05_config

    with caplog.at_level("WARNING"):
        tiny_pi05_config(use_amp=True, pi05_from_scratch=True)
    assert "autocasts from pi05_dtype" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        tiny_config(use_amp=True)  # lite: lerobot-train honours use_amp, so nothing to warn about
    assert "use_amp" not in caplog.text


def test_a_bf16_pi05_trains_under_lerobot_trains_bf16_autocast():
    from helpers import pi05_batch, tiny_pi05_config

    from lerobot_policy_cfvla import CFVLAPolicy

    policy = CFVLAPolicy(tiny_pi05_config(pi05_dtype="bfloat16", pi05_from_scratch=True))
    with torch.autocast(
        "cpu", dtype=torch.bfloat16
    ):  # what Accelerate's mixed_precision="bf16" wraps forward in
        loss, _ = policy.forward(pi05_batch(2))
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in policy.parameters() if p.requires_grad]
    assert any(g is not None for g in grads) and all(g is None or torch.isfinite(g).all() for g in grads)
