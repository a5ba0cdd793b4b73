"""pi05_int8_prefix: int8 prefix layers close to float, the expert untouched, and inference only by construction."""

from __future__ import annotations

import pytest
import torch
from helpers import CHUNK, pi05_batch, same_noise_chunks, save_tiny_lerobot_pi05, tiny_pi05_config
from torch import nn

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.backbones.pi05_int8 import Int8Linear, quantize_linears
from lerobot_policy_cfvla.backbones.pi05_packed_vision import PackedLinear


@pytest.fixture(scope="module")
def pi05_dir(tmp_path_factory):
    return save_tiny_lerobot_pi05(tmp_path_factory.mktemp("pi05_int8") / "checkpoint")


def tiny_policy(pi05_dir, **overrides) -> CFVLAPolicy:
    torch.manual_seed(0)
    return CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2, **overrides)).eval()


def prefix_parts(policy: CFVLAPolicy) -> list[nn.Module]:
    paligemma = policy.model.backbone.pi05.paligemma_with_expert.paligemma.model
    return [paligemma.vision_tower, paligemma.multi_modal_projector, paligemma.language_model]


def count(modules: list[nn.Module], kind: type) -> int:
    """Modules of exactly ``kind``; ``nn.Linear`` counts the vision tower's ``PackedLinear`` too."""
    kinds = (nn.Linear, PackedLinear) if kind is nn.Linear else (kind,)
    return sum(type(m) in kinds for part in modules for m in part.modules())


def test_int8_linear_is_close_to_the_float_layer_and_keeps_the_callers_dtype():
    torch.manual_seed(0)
    linear = nn.Linear(96, 80)
    x = torch.randn(2, 7, 96)
    expected = linear(x)
    quantized = Int8Linear(linear)
    out = quantized(x)
    error = (out - expected).norm() / expected.norm()
    assert 0 < error < 0.03  # int8 rounding: not exact, but within a few percent
    assert out.shape == expected.shape and out.dtype == torch.float32
    assert quantized(x.bfloat16()).dtype == torch.bfloat16
    assert quantized.weight.shape == (80, 96) and quantized.weight.device.type == "meta"
    assert list(quantized.parameters()) == []


def test_the_prefix_computes_in_int8_the_expert_in_float_and_actions_stay_close(pi05_dir):
    reference, policy = tiny_policy(pi05_dir), tiny_policy(pi05_dir, pi05_int8_prefix=True)
    linears = count(prefix_parts(reference), nn.Linear)
    expert = policy.model.backbone.pi05.paligemma_with_expert.gemma_expert
    expert_params = {name: p.clone() for name, p in expert.named_parameters()}
    batch = pi05_batch(with_actions=False)
    actions = same_noise_chunks((reference, policy), batch)
    assert policy.model.backbone.prefix_is_int8 and not reference.model.backbone.prefix_is_int8
    assert linears > 0 and count(prefix_parts(policy), Int8Linear) == linears
    assert count(prefix_parts(policy), nn.Linear) == 0
    assert count([expert], Int8Linear) == 0
    assert all(torch.equal(p, expert_params[name]) for name, p in expert.named_parameters())
    difference = (actions[0] - actions[1]).norm() / actions[0].norm()
    assert 0 < difference < 0.02
    assert torch.equal(
        same_noise_chunks((policy,), batch)[0], actions[1]
    )  # a second chunk reuses the converted layers


def test_a_training_pass_with_the_switch_on_is_refused_before_converting(pi05_dir):
    torch.manual_seed(0)
    policy = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), pi05_int8_prefix=True))  # training mode
    with pytest.raises(RuntimeError, match="pi05_int8_prefix=false to train"):
        policy.forward(pi05_batch())
    with pytest.raises(RuntimeError, match=r"Call policy\.eval\(\) before inference"):
        policy.predict_action_chunk(pi05_batch(with_actions=False))
    assert not policy.model.backbone.prefix_is_int8
    assert count(prefix_parts(policy), Int8Linear) == 0


def test_eval_converts_once_and_a_converted_prefix_refuses_training_saving_and_moves(pi05_dir, tmp_path):
    policy = tiny_policy(pi05_dir, pi05_int8_prefix=True)
    assert policy.model.backbone.prefix_is_int8  # at eval(), before any chunk
    batch = pi05_batch(with_actions=False)
    torch.manual_seed(1)
    before = policy.predict_action_chunk(batch)
    with pytest.raises(RuntimeError, match="cannot train or be saved"):
        policy.train()
    assert not policy.training  # refused before anything switched mode
    with pytest.raises(RuntimeError, match="cannot train or be saved"):
        policy.save_pretrained(tmp_path / "saved")
    assert not any((tmp_path / "saved").glob("*"))  # refused before anything was written
    with pytest.raises(RuntimeError, match="CPU only"):
        policy.to("meta")
    policy.to("cpu").eval()  # a move that stays on the CPU changes nothing
    torch.manual_seed(1)
    assert torch.equal(policy.predict_action_chunk(batch), before)


def test_bf16_weights_with_an_int8_prefix_stay_close_to_bf16_and_survive_a_cpu_move(pi05_dir):
    reference = tiny_policy(pi05_dir, pi05_dtype="bfloat16")
    policy = tiny_policy(pi05_dir, pi05_dtype="bfloat16", pi05_int8_prefix=True)
    policy.to("cpu")
    assert policy.model.backbone.pi05.uses_bfloat16  # the layers still report pi0.5's bf16 dtype
    actions = [
        chunk.float() for chunk in same_noise_chunks((reference, policy), pi05_batch(with_actions=False))
    ]
    assert (actions[0] - actions[1]).norm() / actions[0].norm() < 0.05


def test_each_batch_row_is_quantised_on_its_own(pi05_dir):
    policy = tiny_policy(pi05_dir, pi05_int8_prefix=True)
    backbone = policy.model.backbone
    batch = pi05_batch(batch_size=3, with_actions=False)
    alone = {key: value[:1] for key, value in batch.items()}
    with torch.no_grad():
        together = backbone.encode(batch).past_key_values
        single = backbone.encode(alone).past_key_values
    for (keys, values, _), (keys_1, values_1, _) in zip(together, single, strict=True):
        torch.testing.assert_close(keys[:1], keys_1, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(values[:1], values_1, rtol=1e-5, atol=1e-6)
    # the other rows are far larger: with one scale for the whole batch, row 0 would be rounded coarsely
    layer = Int8Linear(nn.Linear(32, 16))
    x = torch.randn(3, 5, 32)
    x[1:] *= 50
    torch.testing.assert_close(layer(x)[:1], layer(x[:1]), rtol=0, atol=0)


def test_lora_on_a_prefix_layer_is_refused_before_anything_is_converted(pi05_dir):
    from peft import LoraConfig, inject_adapter_in_model

    torch.manual_seed(0)
    policy = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2, pi05_int8_prefix=True))
    language_model = prefix_parts(policy)[2]
    inject_adapter_in_model(LoraConfig(r=2, target_modules=["q_proj"]), language_model)
    with pytest.raises(ValueError, match=r"language_model\.layers\.0\.self_attn\.q_proj.*merge_and_unload"):
        policy.eval()
    assert not policy.model.backbone.prefix_is_int8
    assert count(prefix_parts(policy), Int8Linear) == 0  # the vision tower was not converted either


def test_peft_wrapped_prefix_layers_are_refused():
    class Wrapped(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.base_layer = nn.Linear(4, 4)

    module = nn.Sequential(nn.Linear(4, 4), Wrapped())
    with pytest.raises(ValueError, match="merge the adapters"):
        quantize_linears({"part": module})
    assert type(module[0]) is nn.Linear  # nothing was converted


def test_config_refuses_the_switch_where_it_cannot_run(monkeypatch):
    # as on a machine with a GPU: LeRobot keeps device=cuda instead of falling back to the CPU
    monkeypatch.setattr("lerobot.configs.policies.is_torch_device_available", lambda device: True)
    with pytest.raises(ValueError, match=r"runs on a CPU only.*--policy\.device=cpu"):
        tiny_pi05_config(pi05_int8_prefix=True, device="cuda")
    with pytest.raises(
        ValueError, match=r"pi05_int8_prefix=True: settings of backbone=pi05, which backbone=lite"
    ):
        tiny_pi05_config(pi05_int8_prefix=True, backbone="lite")
    assert tiny_pi05_config(pi05_int8_prefix=True, device="cpu").pi05_int8_prefix


def test_an_ema_checkpoint_converts_its_average_not_its_trained_weights(pi05_dir, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    trained = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2, ema_decay=0.9))
    trained.update()  # the first update copies the weights into the average
    with torch.no_grad():  # then the trained weights move far from it
        for part in prefix_parts(trained):
            for p in part.parameters():
                p.add_(0.5 * torch.randn_like(p))
    trained.save_pretrained(tmp_path)
    batch = pi05_batch(with_actions=False)
    noise = torch.randn(3, CHUNK, 32, generator=torch.Generator().manual_seed(2))
    actions = {}
    for name, overrides in (
        ("average", []),
        ("int8", ["--pi05_int8_prefix=true"]),
        ("trained", ["--ema_decay=null"]),
    ):
        config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=overrides)
        policy = CFVLAPolicy.from_pretrained(tmp_path, config=config)
        torch.manual_seed(1)
        actions[name] = policy.predict_action_chunk(batch, noise=noise)
        assert (policy.model.ema is None) == (name != "average")  # int8 frees the trained copy

    def relative(a: str, b: str) -> float:
        return float((actions[a] - actions[b]).norm() / actions[a].norm())

    assert relative("average", "int8") < 0.02 < relative("average", "trained")
