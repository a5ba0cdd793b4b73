import math

import pytest
import torch
from helpers import CHUNK, raw_batch, tiny_config, tiny_stats
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import make_cfvla_pre_post_processors
from lerobot_policy_cfvla.backbones import make_backbone
from lerobot_policy_cfvla.backbones.lite import LiteBackbone, time_embedding


def _encoded(config, batch_size=2):
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec)
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    return backbone, backbone.encode(pre(raw_batch(batch_size, with_actions=False)))


def test_context_and_prediction_shapes_and_variance_init():
    config = tiny_config()
    backbone, context = _encoded(config)
    assert isinstance(backbone, LiteBackbone)
    # 4 image patches (32 / 16)^2 + 1 state token + 16 task tokens
    assert context.tokens.shape == (2, 4 + 1 + 16, 32) and context.padding.shape == (2, 21)
    x = torch.randn(2, CHUNK, 2)
    out = backbone.predict(context, x, torch.ones(2))
    assert out.velocity.shape == (2, CHUNK, 2) and out.log_var.shape == (2, CHUNK, 2)
    torch.testing.assert_close(out.log_var, torch.full_like(out.log_var, math.log(1 / 81)))


def test_prediction_depends_on_time_and_input():
    backbone, context = _encoded(tiny_config())
    x = torch.randn(2, CHUNK, 2)
    v1 = backbone.predict(context, x, torch.ones(2)).velocity
    assert not torch.allclose(v1, backbone.predict(context, x, torch.full((2,), 0.1)).velocity)
    assert not torch.allclose(v1, backbone.predict(context, x + 1, torch.ones(2)).velocity)


def test_task_padding_does_not_leak_into_context():
    config = tiny_config()
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec).eval()
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    batch = pre(raw_batch(1, with_actions=False))
    ctx_a = backbone.encode(batch)
    batch["observation.language.tokens"] = batch["observation.language.tokens"].clone()
    pad = ~batch["observation.language.attention_mask"]
    batch["observation.language.tokens"][pad] = 7  # garbage under the padding mask
    ctx_b = backbone.encode(batch)
    x = torch.randn(1, CHUNK, 2)
    torch.testing.assert_close(
        backbone.predict(ctx_a, x, torch.ones(1)).velocity, backbone.predict(ctx_b, x, torch.ones(1)).velocity
    )


def test_padding_past_the_longest_task_is_dropped_and_changes_no_prediction(monkeypatch):
    """The tokenizer pads to lite_max_task_tokens; the encoder runs only up to the batch's longest task."""
    from lerobot_policy_cfvla.backbones import lite

    config = tiny_config(lite_max_task_tokens=128)
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec).eval()
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    raw = raw_batch(2, with_actions=False)
    raw["task"] = ["press", "open the top drawer"]  # 5 and 19 bytes
    batch = pre(raw)
    assert batch["observation.language.tokens"].shape[1] == 128
    trimmed = backbone.encode(batch)
    assert trimmed.tokens.shape[1] == 4 + 1 + 19
    monkeypatch.setattr(lite, "trim_trailing_padding", lambda ids, mask: (ids, mask))
    full = backbone.encode(batch)
    assert full.tokens.shape[1] == 4 + 1 + 128
    x = torch.randn(2, CHUNK, 2)
    t = torch.full((2,), 0.4)
    torch.testing.assert_close(
        backbone.predict(trimmed, x, t).velocity, backbone.predict(full, x, t).velocity, atol=1e-5, rtol=1e-5
    )


def test_resnet_encoder_builds_offline_and_resizes_non_square_images():
    inputs = {
        "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 48, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    }
    config = tiny_config(input_features=inputs, lite_vision_encoder="resnet18", lite_image_size=64)
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec)
    batch = {
        "observation.images.top": torch.rand(2, 3, 48, 64),
        "observation.images.wrist": torch.rand(2, 3, 48, 64),
        "observation.state": torch.randn(2, 2),
        "observation.language.tokens": torch.ones(2, 5, dtype=torch.long),
        "observation.language.attention_mask": torch.ones(2, 5, dtype=torch.bool),
    }
    context = backbone.encode(batch)
    assert context.tokens.shape == (2, 2 * 4 + 1 + 5, 32)  # two cameras x (64/32)^2 patches


def test_time_embedding_distinguishes_times():
    emb = time_embedding(torch.tensor([0.0, 0.1, 1.0]), 32)
    assert emb.shape == (3, 32)
    assert torch.cdist(emb, emb)[0, 1] > 0.5 and torch.cdist(emb, emb)[1, 2] > 0.5


def test_unknown_backbone_rejected():
    with pytest.raises(ValueError, match="Unknown backbone"):
        tiny_config(backbone="gpt")


def test_step_size_input_only_when_the_spec_asks_and_a_no_op_at_initialisation():
    assert make_backbone(tiny_config(), 2, tiny_config().expert_spec).step_mlp is None
    config = tiny_config(method="shortcut")
    backbone, context = _encoded(config)
    assert backbone.step_mlp is not None and backbone.log_var_head is None
    x, t = torch.randn(2, CHUNK, 2), torch.full((2,), 0.5)
    no_step = backbone.predict(context, x, t).velocity
    for d in (1 / 128, 0.5, 1.0):
        torch.testing.assert_close(backbone.predict(context, x, t, torch.full((2,), d)).velocity, no_step)
    with pytest.raises(ValueError, match="step size"):
        plain, ctx = _encoded(tiny_config(method="flow"))
        plain.predict(ctx, x, t, torch.full((2,), 0.5))


def test_step_size_reaches_the_output_once_trained():
    config = tiny_config(method="shortcut")
    with torch.no_grad():
        backbone, context = _encoded(config)
    optimizer = torch.optim.SGD(backbone.step_mlp.parameters(), lr=0.1)
    x, t = torch.randn(2, CHUNK, 2), torch.full((2,), 0.5)
    for _ in range(3):  # push the d = 1 output away from zero; only the step MLP is trained
        out = backbone.predict(context, x, t, torch.ones(2)).velocity
        (out - 1.0).pow(2).mean().backward()
        optimizer.step()
        optimizer.zero_grad()
    with torch.no_grad():
        big = backbone.predict(context, x, t, torch.ones(2)).velocity
        small = backbone.predict(context, x, t, torch.full((2,), 1 / 128)).velocity
    assert (big - small).abs().max() > 1e-3


def test_selecting_rows_of_the_context_equals_encoding_them_alone():
    config = tiny_config(method="shortcut")
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec).eval()
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    raw = raw_batch(3, with_actions=False)
    context = backbone.encode(pre(dict(raw)))
    index = torch.tensor([2, 0])
    alone = backbone.encode(
        pre({k: (v[index] if torch.is_tensor(v) else [v[i] for i in index]) for k, v in raw.items()})
    )
    x, t = torch.randn(2, CHUNK, 2), torch.full((2,), 0.3)
    torch.testing.assert_close(
        backbone.expert(context).rows(index)(x, t).velocity, backbone.expert(alone)(x, t).velocity
    )


def test_imagenet_weights_are_fetched_for_a_fresh_model_only_not_when_a_checkpoint_loads(
    tmp_path, monkeypatch
):
    import torchvision

    from lerobot_policy_cfvla import CFVLAPolicy

    asked = []
    build = torchvision.models.resnet18

    def recording_resnet18(weights=None):
        asked.append(weights)
        return build(weights=None)  # offline stand-in for the download

    monkeypatch.setattr(torchvision.models, "resnet18", recording_resnet18)
    config = tiny_config(lite_vision_encoder="resnet18", lite_pretrained_vision_weights=True)
    CFVLAPolicy(config).save_pretrained(tmp_path)
    assert asked == [torchvision.models.ResNet18_Weights.DEFAULT]  # a fresh run starts from ImageNet
    CFVLAPolicy.from_pretrained(tmp_path)
    assert asked[1:] == [None]  # reloading the checkpoint downloads nothing (offline evaluation works)


def test_an_input_feature_the_env_lacks_is_told_apart_from_an_unprocessed_batch():
    config = tiny_config()
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec)
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    batch = pre(raw_batch(2, with_actions=False))
    batch.pop("observation.state")  # preprocessed, but the source never gave the state
    with pytest.raises(KeyError, match=r"the env or dataset does not provide it.*--env\.obs_type="):
        backbone.encode(batch)
    with pytest.raises(KeyError, match=r"Run the policy's preprocessor"):
        backbone.encode(raw_batch(2, with_actions=False))


def test_cached_cross_attention_equals_multihead_attention_in_values_and_gradients():
    """The cached keys/values reproduce ``cross_attn(h, context, context, key_padding_mask)`` exactly."""
    config = tiny_config()
    backbone = make_backbone(config, action_dim=2, spec=config.expert_spec)
    block = backbone.blocks[0]
    for p in block.parameters():  # the modulation starts at zero; make every weight matter
        torch.nn.init.normal_(p, std=0.2)
    tokens = torch.randn(3, 7, 32, requires_grad=True)
    padding = torch.zeros(3, 7, dtype=torch.bool)
    padding[0, 4:] = True
    padding[2, 1:3] = True
    h = torch.randn(3, 5, 32)

    ours = block._cross_attention(h, block.context_kv(tokens), padding)
    reference = block.cross_attn(h, tokens, tokens, key_padding_mask=padding, need_weights=False)[0]
    torch.testing.assert_close(ours, reference, atol=1e-5, rtol=1e-5)

    weights = [block.cross_attn.in_proj_weight, block.cross_attn.out_proj.weight, tokens]
    grads_ours = torch.autograd.grad(ours.square().sum(), weights)
    grads_ref = torch.autograd.grad(reference.square().sum(), weights)
    for a, b in zip(grads_ours, grads_ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    # a padded key changes nothing: garbage under the mask leaves row 0's output as it was
    garbage = tokens.detach().clone()
    garbage[0, 4:] = 1e3
    torch.testing.assert_close(
        block._cross_attention(h, block.context_kv(garbage), padding)[0], ours[0].detach()
    )


def test_the_context_is_projected_once_per_encoding_not_once_per_expert_pass(monkeypatch):
    """A training step of cf runs two expert passes and a flow NFE 10 chunk ten; each block projects once."""
    from lerobot_policy_cfvla import CFVLAPolicy
    from lerobot_policy_cfvla.backbones.lite import ExpertBlock

    calls = []
    original = ExpertBlock.context_kv
    monkeypatch.setattr(
        ExpertBlock, "context_kv", lambda self, tokens: calls.append(1) or original(self, tokens)
    )
    for method, run in (("cf", "train"), ("flow", "sample")):
        config = tiny_config(method=method, num_inference_steps=10)
        policy = CFVLAPolicy(config)
        pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
        calls.clear()
        if run == "train":
            policy.train()
            policy.forward(pre(raw_batch(2)))
        else:
            policy.eval()
            policy.predict_action_chunk(pre(raw_batch(2, with_actions=False)))
        assert len(calls) == config.lite_expert_layers, (method, len(calls))
