"""LoRA fine-tuning of cfvla (backbone=pi05, tiny sizes) from a pi0.5 checkpoint with LeRobot's --peft.* options.

lerobot-train wraps the policy with LeRobot's PEFT path, checkpoints the adapter, resumes it; LeRobot's factory and
lerobot-eval load it back on the pi0.5 checkpoint it names. Everything is written here, offline.
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from helpers import (
    eval_pusht_episode,
    resume_training,
    save_tiny_lerobot_pi05,
    tiny_pi05_config,
    train_from_tiny_pi05,
)
from safetensors.torch import load_file

from lerobot_policy_cfvla.modeling_cfvla import CFVLAPolicy

HEAD = "model.backbone.log_var_head"


@pytest.fixture(scope="module")
def lora_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("lora_pi05")
    first, out_dir, pi05 = train_from_tiny_pi05(
        work,
        "--policy.optimizer_lr=0.01",  # so that 4 steps move the trained weights measurably
        "--peft.method_type=lora",
        "--peft.r=4",
    )
    resumed = resume_training(out_dir, from_step=2, steps=4, cwd=work)  # across CF's phase switch (step 3)
    return work, out_dir, first, resumed, pi05


@pytest.mark.slow
def test_lora_from_pi05_trains_the_adapter_and_the_cf_head_in_full_and_resumes_its_counter(lora_run):
    _, out_dir, first, resumed, pi05 = lora_run
    assert "Using PEFT! Wrapping model." in first
    for step, counter in (("000002", 2), ("000004", 4)):
        pretrained = out_dir / "checkpoints" / step / "pretrained_model"
        assert not (pretrained / "model.safetensors").exists()  # an adapter, not a full checkpoint
        adapter_config = json.loads((pretrained / "adapter_config.json").read_text())
        assert adapter_config["base_model_name_or_path"] == str(pi05)
        assert HEAD in adapter_config["modules_to_save"]
        config = json.loads((pretrained / "config.json").read_text())
        assert (config["use_peft"], config["trained_steps"], config["pi05_weights"]) == (
            True,
            counter,
            str(pi05),
        )
    adapter = load_file(
        str(out_dir / "checkpoints" / "000004" / "pretrained_model" / "adapter_model.safetensors")
    )
    lora = [k for k in adapter if "lora_" in k]
    assert any("gemma_expert" in k and "q_proj" in k for k in lora) and any(
        "action_out_proj" in k for k in lora
    )
    assert not any("paligemma.model.language_model" in k for k in adapter)  # the frozen prefix stays in pi0.5
    head = [k for k in adapter if HEAD in k and k.endswith("weight")]
    assert head and adapter[head[0]].abs().max() > 0  # zero-initialised, trained in full
    # the resumed run continued the adapter's counter (2 -> 4), so CF's Phase II started at step 3
    assert "Phase I warm-up done after 3 steps" in resumed and "loss_fine" in resumed


@pytest.mark.slow
def test_a_lora_checkpoint_loads_through_lerobots_factory_and_runs_in_lerobot_eval(lora_run):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from peft import PeftModel

    work, out_dir, *_ = lora_run
    pretrained = out_dir / "checkpoints" / "000004" / "pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.pretrained_path = pretrained
    meta = LeRobotDatasetMetadata("local/cfvla_tiny", root=work / "dataset")
    policy = make_policy(cfg, ds_meta=meta)
    assert isinstance(policy, PeftModel)
    base = policy.get_base_model()
    assert (base.trained_steps, base.trained_phase) == (4, 2)
    saved = load_file(str(pretrained / "adapter_model.safetensors"))
    key = next(k for k in saved if HEAD in k and k.endswith("weight"))
    params = dict(policy.named_parameters())
    trained_head = [n for n in params if HEAD in n and "modules_to_save" in n and n.endswith("weight")]
    torch.testing.assert_close(params[trained_head[0]], saved[key])
    lora_b = [n for n in params if "action_out_proj.lora_B" in n]
    assert lora_b and params[lora_b[0]].abs().max() > 0  # the trained adapter, not PEFT's zero init
    assert base._untrained_refusal is None  # the CF head came with the adapter, so sampling is allowed
    eval_pusht_episode(pretrained, work / "eval", work, episode_length=40)


def test_default_peft_targets_train_the_methods_own_modules_in_full(tmp_path):
    pi05 = save_tiny_lerobot_pi05(tmp_path / "pi05")
    shortcut = CFVLAPolicy.from_pretrained(pi05, config=tiny_pi05_config(method="shortcut"))
    targets = shortcut._get_default_peft_targets()
    assert targets["modules_to_save"] == ["model.backbone.step_mlp_in", "model.backbone.step_mlp_out"]
    wrapped = shortcut.wrap_with_peft(peft_cli_overrides={"method_type": "lora", "r": 4})
    trainable = [n for n, p in wrapped.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n or "step_mlp" in n for n in trainable)
    assert any("step_mlp_out.modules_to_save" in n for n in trainable)
    assert wrapped.peft_config["default"].base_model_name_or_path == str(pi05)  # the pi0.5 source, reloadable

    cf = CFVLAPolicy.from_pretrained(pi05, config=tiny_pi05_config(method="cf"))
    with pytest.raises(ValueError, match=r"leaves out \['model.backbone.log_var_head'\]"):
        cf.wrap_with_peft(
            peft_cli_overrides={"method_type": "lora", "r": 4, "full_training_modules": ["lm_head"]}
        )
    with pytest.raises(ValueError, match="starts from random weights"):
        CFVLAPolicy(tiny_pi05_config(pi05_from_scratch=True)).wrap_with_peft(peft_cli_overrides={"r": 4})


@pytest.mark.slow
def test_an_adapter_without_the_methods_new_modules_is_refused_when_loaded(lora_run, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    work, out_dir, *_ = lora_run
    pretrained = tmp_path / "adapter"
    shutil.copytree(out_dir / "checkpoints" / "000004" / "pretrained_model", pretrained)
    adapter_config = json.loads((pretrained / "adapter_config.json").read_text())
    adapter_config["modules_to_save"] = None
    (pretrained / "adapter_config.json").write_text(json.dumps(adapter_config))
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.pretrained_path = pretrained
    with pytest.raises(ValueError, match="does not hold"):
        make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/cfvla_tiny", root=work / "dataset"))


def test_loading_an_adapter_folder_as_a_full_checkpoint_says_how_to_load_it(tmp_path):
    from helpers import tiny_config

    tiny_config().save_pretrained(tmp_path)
    (tmp_path / "adapter_config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="is a LoRA/PEFT adapter"):
        CFVLAPolicy.from_pretrained(tmp_path)


def test_the_adapters_recorded_base_is_absolute_for_a_local_checkpoint(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from lerobot_policy_cfvla.peft_adapters import adapted_checkpoint

    (tmp_path / "outputs" / "flow").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    local = SimpleNamespace(config=SimpleNamespace(pretrained_path="outputs/flow", backbone="lite"))
    assert adapted_checkpoint(local) == str(tmp_path / "outputs" / "flow")  # loads from any directory later
    hub = SimpleNamespace(
        config=SimpleNamespace(pretrained_path=None, backbone="pi05", pi05_weights="lerobot/pi05_base")
    )
    assert adapted_checkpoint(hub) == "lerobot/pi05_base"  # a hub id stays as given


def test_a_lora_run_on_a_relative_checkpoint_path_records_it_absolute(tmp_path, monkeypatch):
    from pathlib import Path

    from helpers import tiny_config

    monkeypatch.chdir(tmp_path)
    CFVLAPolicy(tiny_config(method="flow")).save_pretrained(tmp_path / "outputs" / "flow")
    config = tiny_config(method="flow")
    config.pretrained_path = Path("outputs/flow")  # as lerobot-train sets --policy.path
    policy = CFVLAPolicy.from_pretrained("outputs/flow", config=config)
    wrapped = policy.wrap_with_peft(peft_cli_overrides={"method_type": "lora", "r": 4})
    wrapped.save_pretrained(tmp_path / "adapter")
    saved = json.loads((tmp_path / "adapter" / "adapter_config.json").read_text())
    assert saved["base_model_name_or_path"] == str(tmp_path / "outputs" / "flow")


def test_lite_adapter_targets_that_would_never_run_are_refused_and_the_others_adapt(tmp_path):
    """The expert reads cross_attn's in_proj itself and MultiheadAttention reads out_proj's weight: refused."""
    from helpers import raw_batch, tiny_config, tiny_stats

    from lerobot_policy_cfvla import make_cfvla_pre_post_processors

    CFVLAPolicy(tiny_config()).save_pretrained(tmp_path)

    def lite(targets):
        policy = CFVLAPolicy.from_pretrained(tmp_path)
        policy.config.pretrained_path = tmp_path  # as LeRobot's make_policy sets it for --policy.path
        overrides = {"method_type": "lora", "r": 4} | ({"target_modules": targets} if targets else {})
        return policy.wrap_with_peft(peft_cli_overrides=overrides)

    with pytest.raises(ValueError, match=r"model\.backbone\.blocks\.0\.cross_attn'.*in_proj weight itself"):
        lite(["cross_attn"])
    with pytest.raises(
        ValueError, match=r"blocks\.0\.self_attn\.out_proj.*encoder\.layers\.0\.self_attn\.out_proj"
    ):
        lite(["out_proj"])
    with pytest.raises(ValueError, match="reads its out_proj weight directly"):
        lite(r".*self_attn\.out_proj")
    assert any("lora_" in n for n, _ in lite(None).named_parameters())  # the defaults pass

    # the cross-attention's out_proj is called as a module: an adapter on it changes the actions
    config = tiny_config()
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    batch = pre(raw_batch(2, with_actions=False))
    wrapped = lite(["cross_attn.out_proj"]).eval()
    noise = torch.randn(2, config.chunk_size, 2)
    before = wrapped.predict_action_chunk(batch, noise=noise)
    for name, param in wrapped.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(param, std=0.5)
    assert not torch.allclose(before, wrapped.predict_action_chunk(batch, noise=noise))
