"""pi05 backbone: parity with LeRobot's PI05Policy, the shared prefix cache, gradients, flags and loading."""

from __future__ import annotations

import logging
import shutil
from unittest import mock

import pytest
import torch
from helpers import (
    ACTION_DIM,
    CHUNK,
    lerobot_pi05_at_tiny_sizes,
    pi05_batch,
    same_noise_chunks,
    save_tiny_lerobot_pi05,
    tiny_pi05_config,
)
from lerobot.configs.policies import PreTrainedConfig
from safetensors.torch import load_file, save_file

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.backbones.pi05 import Pi05Backbone, Pi05Context
from lerobot_policy_cfvla.backbones.pi05_network import FULL_SIZES, TINY_SIZES, SizedPI05

# Float32 on CPU: the cached and joint passes sum attention in different orders, so equal up to rounding.
PARITY_ATOL = 1e-5


@pytest.fixture(scope="module")
def pi05_dir(tmp_path_factory):
    """A pi0.5 checkpoint written by LeRobot's own PI05Policy (tiny sizes)."""
    return save_tiny_lerobot_pi05(tmp_path_factory.mktemp("pi05") / "checkpoint")


@pytest.fixture(scope="module")
def lerobot_pi05(pi05_dir):
    """The same checkpoint loaded by LeRobot's PI05Policy.from_pretrained (the reference)."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    with lerobot_pi05_at_tiny_sizes():
        return PI05Policy.from_pretrained(pi05_dir).eval()


def cfvla_from(pi05_dir, **overrides) -> CFVLAPolicy:
    torch.manual_seed(0)
    return CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), **overrides))


def reference_inputs(reference, batch):
    images, image_masks = reference._preprocess_images(batch)
    return (
        images,
        image_masks,
        batch["observation.language.tokens"],
        batch["observation.language.attention_mask"],
    )


def reference_prefix_cache(model, images, image_masks, tokens, masks):
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    embs, pad, att = model.embed_prefix(images, image_masks, tokens, masks)
    _, cache = model.paligemma_with_expert.forward(
        attention_mask=prepare_attention_masks_4d(make_att_2d_masks(pad, att)),
        position_ids=torch.cumsum(pad, dim=1) - 1,
        past_key_values=None,
        inputs_embeds=[embs, None],
        use_cache=True,
    )
    return pad, cache


def set_joint_passes(monkeypatch):
    """Make every predict run its own full prefix+suffix pass (the reference for the shared cache)."""
    monkeypatch.setattr(Pi05Backbone, "joint_passes", property(lambda self: True))


# --- the network ------------------------------------------------------------------------------------------


def test_full_size_network_is_lerobots_pi05_key_for_key():
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    config = PI05Config(device="cpu")
    with torch.device("meta"):
        theirs, ours = PI05Pytorch(config), SizedPI05(config, FULL_SIZES)
    shapes = {k: (tuple(v.shape), v.dtype) for k, v in theirs.state_dict().items()}
    assert {k: (tuple(v.shape), v.dtype) for k, v in ours.state_dict().items()} == shapes
    for name in ("paligemma", "gemma_expert"):
        a = getattr(theirs.paligemma_with_expert, name).config.to_dict()
        b = getattr(ours.paligemma_with_expert, name).config.to_dict()
        assert a == b, name
    built = sum(p.numel() for p in ours.parameters())
    assert (
        abs(FULL_SIZES.parameter_estimate() / built - 1) < 0.01
    )  # the estimate the random-weights guard reads


def test_the_parameter_estimate_is_near_the_tiny_networks_count():
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    config = PI05Config(device="cpu", image_resolution=(TINY_SIZES.image_size,) * 2)
    built = sum(p.numel() for p in SizedPI05(config, TINY_SIZES).parameters())
    assert abs(TINY_SIZES.parameter_estimate() / built - 1) < 0.06


# --- parity with LeRobot's pi0.5 ---------------------------------------------------------------------------


def test_expert_output_equals_pi05_denoise_step(pi05_dir, lerobot_pi05):
    from lerobot.policies.common.vla_utils import pad_vector

    policy = cfvla_from(pi05_dir, method="flow").eval()
    batch = pi05_batch()
    x, t = torch.randn(3, CHUNK, 32), torch.tensor([1.0, 0.55, 0.1])
    with torch.no_grad():
        ours = policy.model.backbone.predict(policy.model.backbone.encode(batch), x, t).velocity
        pad, cache = reference_prefix_cache(lerobot_pi05.model, *reference_inputs(lerobot_pi05, batch))
        theirs = lerobot_pi05.model.denoise_step(pad, cache, x, t)
        # narrower x is zero-padded and the output cut back to its width
        narrow = policy.model.backbone.predict(policy.model.backbone.encode(batch), x[..., :ACTION_DIM], t)
        pad, cache = reference_prefix_cache(lerobot_pi05.model, *reference_inputs(lerobot_pi05, batch))
        theirs_narrow = lerobot_pi05.model.denoise_step(pad, cache, pad_vector(x[..., :ACTION_DIM], 32), t)
    assert ours.shape == (3, CHUNK, 32)
    torch.testing.assert_close(ours, theirs, rtol=0, atol=PARITY_ATOL)
    torch.testing.assert_close(narrow.velocity, theirs_narrow[..., :ACTION_DIM], rtol=0, atol=PARITY_ATOL)


@pytest.mark.parametrize("steps", [10, 2])
def test_flow_sampler_reproduces_pi05_sample_actions(pi05_dir, lerobot_pi05, steps):
    policy = cfvla_from(pi05_dir, method="flow", num_inference_steps=steps).eval()
    batch = pi05_batch(seed=1)
    noise = torch.randn(3, CHUNK, 32, generator=torch.Generator().manual_seed(5))
    ours = policy.predict_action_chunk(batch, noise=noise)
    with torch.no_grad():
        theirs = lerobot_pi05.model.sample_actions(
            *reference_inputs(lerobot_pi05, batch), noise=noise, num_steps=steps
        )
    assert ours.shape == (3, CHUNK, ACTION_DIM)
    torch.testing.assert_close(ours, theirs[..., :ACTION_DIM], rtol=0, atol=PARITY_ATOL)


def test_flow_training_loss_is_pi05s(pi05_dir, lerobot_pi05):
    """Same noise and Beta times from the same seed: the flow loss equals PI05Policy.forward's."""
    policy = cfvla_from(pi05_dir, method="flow").train()
    lerobot_pi05.train()
    batch = pi05_batch(seed=2)
    torch.manual_seed(11)
    ours, _ = policy.forward(batch)
    torch.manual_seed(11)
    theirs, _ = lerobot_pi05.forward(batch)
    lerobot_pi05.eval()
    torch.testing.assert_close(ours, theirs, rtol=0, atol=PARITY_ATOL)


# --- training: one prefix per batch, gradients through both passes --------------------------------------------


@pytest.mark.parametrize(("method", "phase"), [("cf", 1), ("cf", 2), ("flow", 2), ("mip", 2)])
def test_loss_with_shared_prefix_cache_equals_separate_full_passes(pi05_dir, monkeypatch, method, phase):
    policy = cfvla_from(pi05_dir, method=method, force_phase=phase).train()
    batch = pi05_batch(seed=3)

    def loss_and_grads():
        policy.zero_grad()
        torch.manual_seed(7)
        loss, _ = policy.forward(batch)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
        return loss.detach(), grads

    shared, shared_grads = loss_and_grads()
    with monkeypatch.context() as m:
        set_joint_passes(m)
        separate, separate_grads = loss_and_grads()
    torch.testing.assert_close(shared, separate, rtol=0, atol=PARITY_ATOL)
    assert_same_gradients(shared_grads, separate_grads)


def assert_same_gradients(a: dict, b: dict) -> None:
    """Equal gradients; a parameter without one counts as zero (the joint pass also touches the VLM's unused
    last-layer prefix queries, whose gradient is then an exact zero instead of None)."""
    assert a, "no gradients"
    for name in a.keys() | b.keys():
        ga, gb = a.get(name), b.get(name)
        ga = torch.zeros_like(gb) if ga is None else ga
        gb = torch.zeros_like(ga) if gb is None else gb
        torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-5, msg=name)


def _grad_norm(policy, prefix: str) -> float:
    grads = [p.grad for n, p in policy.model.backbone.named_parameters() if n.startswith(prefix)]
    return float(sum(g.abs().sum() for g in grads if g is not None))


VLM = "pi05.paligemma_with_expert.paligemma.model.language_model.layers.0."
VISION = "pi05.paligemma_with_expert.paligemma.model.vision_tower."
EXPERT = "pi05.paligemma_with_expert.gemma_expert.model.layers."


@pytest.mark.parametrize("phase", [1, 2])
def test_gradients_reach_vision_vlm_expert_and_both_heads(pi05_dir, phase):
    policy = cfvla_from(pi05_dir, force_phase=phase).train()
    with torch.no_grad():  # a fresh AdaRMS ignores the time (zero-initialised modulation): give it some
        for name, param in policy.model.backbone.named_parameters():
            if name.startswith(EXPERT) and "layernorm.dense.weight" in name:
                param.normal_(std=0.02)
        policy.model.backbone.log_var_head.bias.add_(0.3)  # off the target variance, where its loss is flat
    loss, _ = policy.forward(pi05_batch())
    loss.backward()
    for prefix in (VISION, VLM, EXPERT, "pi05.action_in_proj", "pi05.time_mlp_in", "pi05.action_out_proj"):
        assert _grad_norm(policy, prefix) > 0, prefix
    assert _grad_norm(policy, "log_var_head") > 0


def test_gradient_checkpointing_gives_the_cached_loss_and_gradients(pi05_dir):
    cached = cfvla_from(pi05_dir, force_phase=2).train()
    checkpointed = cfvla_from(pi05_dir, force_phase=2, pi05_gradient_checkpointing=True).train()
    checkpointed.load_state_dict(cached.state_dict())
    assert checkpointed.model.backbone.joint_passes and not cached.model.backbone.joint_passes
    batch = pi05_batch(seed=4)
    results = []
    for policy in (cached, checkpointed):
        torch.manual_seed(3)
        loss, _ = policy.forward(batch)
        loss.backward()
        results.append(
            (loss.detach(), {n: p.grad for n, p in policy.named_parameters() if p.grad is not None})
        )
    (loss_a, grads_a), (loss_b, grads_b) = results
    torch.testing.assert_close(loss_a, loss_b, rtol=0, atol=PARITY_ATOL)
    assert_same_gradients(grads_a, grads_b)
    # inference still runs on the cache with checkpointing configured
    checkpointed.eval()
    assert not checkpointed.model.backbone.joint_passes
    assert checkpointed.predict_action_chunk(pi05_batch(with_actions=False)).shape == (3, CHUNK, ACTION_DIM)


def test_bfloat16_trains_and_samples(pi05_dir):
    policy = cfvla_from(pi05_dir, pi05_dtype="bfloat16", force_phase=2).train()
    backbone = policy.model.backbone
    pwe = backbone.pi05.paligemma_with_expert
    assert pwe.paligemma.model.language_model.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16
    assert next(pwe.paligemma.model.vision_tower.parameters()).dtype == torch.float32  # as pi0.5
    assert backbone.log_var_head.weight.dtype == torch.float32
    loss, _ = policy.forward(pi05_batch())
    loss.backward()
    assert torch.isfinite(loss) and _grad_norm(policy, "log_var_head") > 0
    chunk = policy.eval().predict_action_chunk(pi05_batch(with_actions=False))
    assert chunk.dtype == torch.float32 and torch.isfinite(chunk).all()


def test_bfloat16_with_gradient_checkpointing_trains(pi05_dir):
    policy = cfvla_from(pi05_dir, pi05_dtype="bfloat16", pi05_gradient_checkpointing=True, force_phase=2)
    loss, _ = policy.train().forward(pi05_batch())
    loss.backward()
    assert torch.isfinite(loss) and _grad_norm(policy, VLM) > 0


@pytest.mark.parametrize(
    ("flag", "frozen", "trained"),
    [
        ("pi05_freeze_vision_encoder", (VISION,), (VLM, EXPERT)),
        ("pi05_train_expert_only", (VISION, VLM), (EXPERT,)),
    ],
)
def test_freeze_flags_freeze_what_they_name(pi05_dir, flag, frozen, trained):
    policy = cfvla_from(pi05_dir, **{flag: True}, force_phase=2).train()
    paligemma = policy.model.backbone.pi05.paligemma_with_expert.paligemma
    assert not paligemma.model.vision_tower.training  # kept in eval mode by pi0.5's train()
    loss, _ = policy.forward(pi05_batch())
    loss.backward()
    named = dict(policy.model.backbone.named_parameters())
    for prefix in frozen:
        params = [p for n, p in named.items() if n.startswith(prefix)]
        assert params and not any(p.requires_grad or p.grad is not None for p in params), prefix
    for prefix in (*trained, "pi05.action_out_proj", "log_var_head"):
        assert _grad_norm(policy, prefix) > 0, prefix


# --- inference: one prefix pass per chunk --------------------------------------------------------------------


def _count_calls(module: torch.nn.Module, counter: dict, name: str) -> None:
    """Count calls of ``module.forward`` (pi0.5 calls the Gemma models' ``forward`` directly, past hooks)."""
    counter[name] = 0
    forward = module.forward

    def counted(*args, **kwargs):
        counter[name] += 1
        return forward(*args, **kwargs)

    module.forward = counted


@pytest.mark.parametrize(("method", "expert_passes"), [("cf", 2), ("flow", 10), ("mip", 2)])
def test_one_prefix_pass_per_chunk_and_nfe_expert_passes(pi05_dir, method, expert_passes):
    policy = cfvla_from(pi05_dir, method=method, force_phase=2).eval()
    pwe = policy.model.backbone.pi05.paligemma_with_expert
    calls: dict[str, int] = {}
    _count_calls(pwe.paligemma.model.vision_tower, calls, "vision")
    _count_calls(pwe.paligemma.model.language_model, calls, "prefix")
    _count_calls(pwe.gemma_expert.model, calls, "expert")
    policy.predict_action_chunk(pi05_batch(with_actions=False))
    assert calls == {"vision": 1, "prefix": 1, "expert": expert_passes}


def test_training_step_runs_one_prefix_pass_shared_by_both_expert_passes(pi05_dir):
    policy = cfvla_from(pi05_dir, force_phase=2).train()
    pwe = policy.model.backbone.pi05.paligemma_with_expert
    calls: dict[str, int] = {}
    _count_calls(pwe.paligemma.model.language_model, calls, "prefix")
    _count_calls(pwe.gemma_expert.model, calls, "expert")
    policy.forward(pi05_batch())
    assert calls == {"prefix": 1, "expert": 2}


def test_gradient_checkpointing_embeds_images_once_and_reruns_the_vlm_per_pass(pi05_dir):
    policy = cfvla_from(pi05_dir, force_phase=2, pi05_gradient_checkpointing=True).train()
    pwe = policy.model.backbone.pi05.paligemma_with_expert
    calls: dict[str, int] = {}
    _count_calls(pwe.paligemma.model.vision_tower, calls, "vision")
    _count_calls(pwe.paligemma.model.language_model.layers[0].mlp, calls, "vlm_layer")
    policy.forward(pi05_batch())
    assert calls == {"vision": 1, "vlm_layer": 2}


def test_predict_leaves_the_cached_context_untouched(pi05_dir):
    policy = cfvla_from(pi05_dir).eval()
    backbone = policy.model.backbone
    with torch.no_grad():
        context: Pi05Context = backbone.encode(pi05_batch(with_actions=False))
        before = [(k.clone(), v.clone()) for k, v, _ in context.past_key_values]
        length = context.past_key_values.get_seq_length()
        x, t = torch.randn(3, CHUNK, 32), torch.ones(3)
        first = backbone.predict(context, x, t)
        second = backbone.predict(context, x, t)
    assert context.past_key_values.get_seq_length() == length
    for (k0, v0), (k1, v1, _) in zip(before, context.past_key_values, strict=True):
        assert torch.equal(k0, k1) and torch.equal(v0, v1)
    assert torch.equal(first.velocity, second.velocity) and torch.equal(first.log_var, second.log_var)


def test_compiled_sampler_matches_eager_in_one_graph(pi05_dir, monkeypatch):
    """``pi05_compile_sampler`` compiles the expert pass with static shapes. Dynamo must capture it whole
    (``fullgraph``: no graph break, as CUDA graphs need); the eager backend keeps the test fast (inductor
    takes over a minute on this CPU), the benchmark compiles for real."""
    original = torch.compile
    calls = []

    def capture(fn, mode=None, dynamic=None):
        calls.append((mode, dynamic))
        return original(fn, backend="eager", dynamic=dynamic, fullgraph=True)

    eager = cfvla_from(pi05_dir, force_phase=2, coarse_inference="mean").eval()
    monkeypatch.setattr(torch, "compile", capture)
    compiled = cfvla_from(pi05_dir, force_phase=2, coarse_inference="mean", pi05_compile_sampler=True).eval()
    assert calls == [("reduce-overhead", False)]
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    expected = eager.predict_action_chunk(batch, noise=noise)
    for _ in range(2):  # the second call reuses the captured graph
        torch.testing.assert_close(
            compiled.predict_action_chunk(batch, noise=noise), expected, rtol=0, atol=1e-6
        )


# --- loading ---------------------------------------------------------------------------------------------------


def test_every_pi05_weight_is_loaded_and_cf_only_parameters_are_logged(pi05_dir, lerobot_pi05, caplog):
    with caplog.at_level(logging.INFO, logger="lerobot_policy_cfvla"):
        policy = cfvla_from(pi05_dir)
    ours = policy.model.backbone.pi05.state_dict()
    theirs = {k.removeprefix("model."): v for k, v in lerobot_pi05.state_dict().items()}
    assert ours.keys() == theirs.keys()
    for key, value in theirs.items():
        assert torch.equal(ours[key], value), key
    head = policy.model.backbone.log_var_head
    assert torch.equal(head.weight, torch.zeros_like(head.weight))
    torch.testing.assert_close(head.bias.exp(), torch.full_like(head.bias, 1 / 81))  # starts at sigma_noise^2
    assert "log_var_head.weight (zeros)" in caplog.text and "log_var_head.bias" in caplog.text
    assert f"all {len(theirs)} tensors loaded" in caplog.text


def test_missing_weights_are_an_error_never_a_random_init(tmp_path, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)  # no network in tests
    (tmp_path / "config.json").write_text('{"type": "pi05"}')
    with pytest.raises(FileNotFoundError, match=r"No model\.safetensors"):
        cfvla_from(tmp_path)
    with pytest.raises(FileNotFoundError, match="not a local directory"):
        cfvla_from("nobody/no-such-pi05-checkpoint")


def test_a_config_that_is_absent_unreadable_or_unreachable_is_told_apart(tmp_path, monkeypatch):
    import huggingface_hub.constants

    from lerobot_policy_cfvla.backbones.pi05_checkpoint import CheckpointUnreachableError, checkpoint_config

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)  # no network in tests
    assert checkpoint_config(tmp_path) is None  # a directory without one: the only "no config"
    (tmp_path / "config.json").write_text('{"type": "pi05",')
    with pytest.raises(ValueError, match=r"config\.json of the checkpoint .* is unreadable"):
        checkpoint_config(tmp_path)
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a JSON object"):
        checkpoint_config(tmp_path)
    with pytest.raises(
        CheckpointUnreachableError, match="hub download failed"
    ):  # offline: not "has no config"
        checkpoint_config("nobody/no-such-checkpoint")


def test_the_pi05_adoption_check_reads_the_revision_asked_for(monkeypatch):
    import huggingface_hub

    from lerobot_policy_cfvla.backbones import adopt_initialisation_checkpoint

    asked = []

    def download(repo_id, filename, revision=None, **_):
        asked.append(revision)
        raise huggingface_hub.errors.LocalEntryNotFoundError("offline")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", download)
    with pytest.raises(FileNotFoundError):
        adopt_initialisation_checkpoint(tiny_pi05_config(), "someone/cfvla-run", "0123abc")
    assert asked == ["0123abc"]  # a pinned checkpoint is looked up at its revision, not at main


def test_unreadable_weights_are_an_error(tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(RuntimeError, match=r"Could not read the pi0\.5 weights"):
        cfvla_from(tmp_path)


def test_a_checkpoint_of_other_sizes_or_keys_is_an_error(pi05_dir, tmp_path):
    with pytest.raises(RuntimeError, match="does not fit this pi05 backbone"):
        cfvla_from(pi05_dir, pi05_expert_mlp_dim=128)
    state = load_file(str(pi05_dir / "model.safetensors"))
    state["model.extra.weight"] = torch.zeros(2)
    save_file(state, str(tmp_path / "model.safetensors"))
    with pytest.raises(RuntimeError, match="1 unexpected keys"):
        cfvla_from(tmp_path)


def test_pretrained_path_to_a_pi05_checkpoint_starts_a_fresh_run_from_it(pi05_dir):
    config = tiny_pi05_config(pretrained_path=pi05_dir)
    policy = CFVLAPolicy.from_pretrained(pi05_dir, config=config)
    assert config.pretrained_path is None and config.pi05_weights == str(pi05_dir)
    assert policy.trained_steps == 0 and not policy.training
    reference = cfvla_from(pi05_dir)
    for key, value in reference.model.backbone.pi05.state_dict().items():
        assert torch.equal(policy.model.backbone.pi05.state_dict()[key], value), key
    with pytest.raises(TypeError, match="needs a CFVLAConfig"):
        CFVLAPolicy.from_pretrained(pi05_dir)  # its config.json is a pi05 config


def test_cfvla_checkpoint_reloads_without_its_pi05_source(pi05_dir, tmp_path):
    source = shutil.copytree(pi05_dir, tmp_path / "source")
    policy = cfvla_from(source).eval()
    with torch.no_grad():
        policy.model.backbone.log_var_head.bias.add_(0.5)  # something pi0.5 cannot provide
    policy.save_pretrained(tmp_path / "cfvla")
    shutil.rmtree(source)  # the saved config still names it in pi05_weights
    reloaded = CFVLAPolicy.from_pretrained(tmp_path / "cfvla")
    assert reloaded.config.pi05_weights == str(source)
    for key, value in policy.state_dict().items():
        assert torch.equal(reloaded.state_dict()[key], value), key
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    torch.manual_seed(0)
    a = policy.predict_action_chunk(batch, noise=noise)
    torch.manual_seed(0)
    assert torch.equal(reloaded.predict_action_chunk(batch, noise=noise), a)


def test_the_backbone_is_not_built_twice_when_loading(pi05_dir, tmp_path):
    cfvla_from(pi05_dir).save_pretrained(tmp_path)
    with mock.patch("lerobot_policy_cfvla.backbones.pi05.load_pi05_weights") as loader:
        CFVLAPolicy.from_pretrained(tmp_path)
    loader.assert_not_called()


# --- method=shortcut on pi05 -------------------------------------------------------------------------------


def test_shortcut_from_pi05_is_pi05_at_any_step_size_and_logs_its_new_parameters(
    pi05_dir, lerobot_pi05, caplog
):
    with caplog.at_level(logging.INFO, logger="lerobot_policy_cfvla"):
        policy = cfvla_from(pi05_dir, method="shortcut").eval()
    assert "step_mlp_out.weight (zeros)" in caplog.text and "step_mlp_in.weight (default)" in caplog.text
    assert policy.model.backbone.log_var_head is None
    batch = pi05_batch()
    x, t = torch.randn(3, CHUNK, 32), torch.tensor([1.0, 0.55, 0.1])
    with torch.no_grad():
        context = policy.model.backbone.encode(batch)
        pad, cache = reference_prefix_cache(lerobot_pi05.model, *reference_inputs(lerobot_pi05, batch))
        theirs = lerobot_pi05.model.denoise_step(pad, cache, x, t)
        for d in (0.0, 1 / 128, 0.5, 1.0):
            ours = policy.model.backbone.predict(context, x, t, torch.full((3,), d)).velocity
            torch.testing.assert_close(ours, theirs, rtol=0, atol=PARITY_ATOL)
    # K = 2 shortcut sampling is then pi0.5's own 2-step Euler sampler
    noise = torch.randn(3, CHUNK, 32, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        reference = lerobot_pi05.model.sample_actions(
            *reference_inputs(lerobot_pi05, batch), noise=noise, num_steps=2
        )
    torch.testing.assert_close(
        policy.predict_action_chunk(batch, noise=noise), reference[..., :ACTION_DIM], rtol=0, atol=PARITY_ATOL
    )


def test_pi05_context_rows_equal_encoding_them_alone(pi05_dir):
    policy = cfvla_from(pi05_dir, method="shortcut").eval()
    backbone = policy.model.backbone
    batch = pi05_batch()
    index = torch.tensor([2, 0])
    alone = {k: v[index] for k, v in batch.items()}
    x, t, d = torch.randn(2, CHUNK, 32), torch.tensor([0.5, 1.0]), torch.tensor([0.5, 1.0])
    with torch.no_grad():
        context = backbone.encode(batch)
        rows = backbone.expert(context).rows(index)(x, t, d).velocity
        expected = backbone.expert(backbone.encode(alone))(x, t, d).velocity
        # the full context is untouched by the selection
        again = backbone.expert(context)(torch.randn(3, CHUNK, 32), torch.ones(3), torch.ones(3)).velocity
    torch.testing.assert_close(rows, expected, rtol=0, atol=PARITY_ATOL)
    assert again.shape == (3, CHUNK, 32)


@pytest.mark.parametrize("checkpointing", [False, True])
def test_shortcut_trains_on_pi05_and_the_step_embedding_gets_gradients(pi05_dir, checkpointing):
    policy = cfvla_from(
        pi05_dir, method="shortcut", shortcut_map_fraction=0.5, pi05_gradient_checkpointing=checkpointing
    ).train()
    with (
        torch.no_grad()
    ):  # a fresh AdaRMS ignores its conditioning (zero-initialised modulation): give it some
        for name, param in policy.model.backbone.named_parameters():
            if name.startswith(EXPERT) and "layernorm.dense.weight" in name:
                param.normal_(std=0.02)
    loss, logs = policy.forward(pi05_batch(batch_size=4))
    loss.backward()
    assert torch.isfinite(loss) and {"loss_flow", "loss_map"} <= set(logs)
    assert policy.model.backbone.step_mlp_out.weight.grad.abs().sum() > 0


def test_an_untrained_cf_policy_from_pi05_refuses_to_sample_and_a_flow_one_does_not(pi05_dir):
    batch = pi05_batch()
    cf = CFVLAPolicy.from_pretrained(pi05_dir, config=tiny_pi05_config(pretrained_path=pi05_dir))
    with pytest.raises(RuntimeError, match=r"pi0\.5 checkpoint"):
        cf.predict_action_chunk(batch)
    flow = CFVLAPolicy.from_pretrained(
        pi05_dir, config=tiny_pi05_config(pretrained_path=pi05_dir, method="flow")
    )
    assert flow.predict_action_chunk(batch).shape == (3, CHUNK, ACTION_DIM)  # exactly pi0.5


def test_no_grad_rows_of_a_checkpointing_context_get_a_cache_of_their_own(pi05_dir):
    policy = cfvla_from(pi05_dir, method="shortcut", pi05_gradient_checkpointing=True).train()
    backbone = policy.model.backbone
    context = backbone.encode(pi05_batch())
    assert context.past_key_values is None  # joint mode: each gradient pass re-runs the prefix
    index = torch.tensor([1, 2])
    with torch.no_grad():
        rows = backbone.select(context, index)
        x, t, d = torch.randn(2, CHUNK, 32), torch.tensor([0.5, 1.0]), torch.tensor([0.5, 1.0])
        cached = backbone.predict(rows, x, t, d).velocity
        joint = backbone.predict(_joint_rows(context, index), x, t, d)
    assert rows.past_key_values is not None
    torch.testing.assert_close(cached, joint.velocity, rtol=0, atol=PARITY_ATOL)


def _joint_rows(context, index):
    return Pi05Context(
        prefix_pad_masks=context.prefix_pad_masks[index],
        prefix_embs=context.prefix_embs[index],
        prefix_att_masks=context.prefix_att_masks[index],
    )


@pytest.mark.parametrize(
    ("dtype", "has_bf16", "warns"),
    [("bfloat16", False, True), ("bfloat16", True, False), ("float32", False, False)],
)
def test_bf16_on_a_cpu_without_bf16_instructions_is_warned_about_once(
    pi05_dir, monkeypatch, caplog, dtype, has_bf16, warns
):
    import lerobot_policy_cfvla.backbones.pi05 as pi05_module

    monkeypatch.setattr(pi05_module, "cpu_has_bf16_matmul", lambda: has_bf16)
    policy = cfvla_from(pi05_dir, method="flow", pi05_dtype=dtype).eval()
    with caplog.at_level(logging.WARNING, logger="lerobot_policy_cfvla"):
        for _ in range(2):
            policy.predict_action_chunk(pi05_batch(with_actions=False))
    assert caplog.text.count("pi05_dtype=bfloat16 on a CPU without bf16") == (1 if warns else 0)
    if warns:
        assert "--policy.pi05_dtype=float32" in caplog.text


def test_cpu_bf16_detection_reads_the_cpu_flags(tmp_path):
    from lerobot_policy_cfvla.backbones.pi05 import cpu_has_bf16_matmul

    def cpuinfo(flags: str) -> str:
        path = tmp_path / "cpuinfo"
        path.write_text(f"processor\t: 0\nmodel name\t: test\nflags\t\t: {flags}\n\n")
        return str(path)

    assert cpu_has_bf16_matmul(cpuinfo("fpu sse2 avx2 fma")) is False
    assert cpu_has_bf16_matmul(cpuinfo("fpu avx2 avx512f avx512_bf16")) is True
    assert cpu_has_bf16_matmul(cpuinfo("fpu avx2 amx_tile amx_bf16")) is True
    assert cpu_has_bf16_matmul(str(tmp_path / "absent")) is None


def test_ema_needs_float32_weights(pi05_dir):
    with pytest.raises(ValueError, match=r"ema_decay needs float32 trained weights.*pi05_dtype=float32"):
        cfvla_from(pi05_dir, pi05_dtype="bfloat16", ema_decay=0.999)
    assert cfvla_from(pi05_dir, ema_decay=0.999).model.ema is not None


def test_shortcut_ema_targets_with_gradient_checkpointing_give_the_cached_loss_and_gradients(pi05_dir):
    fields = {"method": "shortcut", "num_inference_steps": 2, "ema_decay": 0.5, "shortcut_ema_targets": True}
    cached = cfvla_from(pi05_dir, **fields).train()
    cached.update()  # the average copies the weights; then the weights move away from it
    with torch.no_grad():
        for p in cached.model.backbone.parameters():
            p.add_(0.01 * torch.randn_like(p))
    checkpointed = cfvla_from(pi05_dir, pi05_gradient_checkpointing=True, **fields).train()
    checkpointed.load_state_dict(cached.state_dict())
    assert checkpointed.model.ema.ready and checkpointed.model.backbone.joint_passes
    results = []
    for policy in (cached, checkpointed):
        torch.manual_seed(3)
        loss, logs = policy.forward(pi05_batch(seed=4))
        loss.backward()
        assert logs["map_rows"] > 0 and not policy.model.ema.swapped
        results.append(
            (loss.detach(), {n: p.grad for n, p in policy.named_parameters() if p.grad is not None})
        )
    (loss_a, grads_a), (loss_b, grads_b) = results
    torch.testing.assert_close(loss_a, loss_b, rtol=0, atol=PARITY_ATOL)
    assert_same_gradients(grads_a, grads_b)


# --- pi05_vision_dtype ----------------------------------------------------------------------------------------


def vision_and_rest(policy: CFVLAPolicy) -> tuple[set[torch.dtype], set[torch.dtype]]:
    """The dtypes of the vision tower + projector's parameters, and of the VLM language model's."""
    pwe = policy.model.backbone.pi05.paligemma_with_expert
    vision = {p.dtype for p in pwe.vision_parameters()}
    return vision, {p.dtype for p in pwe.paligemma.model.language_model.parameters()}


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_vision_in_bf16_casts_only_the_vision_tower_and_keeps_actions_close(pi05_dir, dtype):
    reference = cfvla_from(pi05_dir, pi05_dtype=dtype, force_phase=2).eval()
    policy = cfvla_from(pi05_dir, pi05_dtype=dtype, pi05_vision_dtype="bfloat16", force_phase=2).eval()
    assert vision_and_rest(reference)[0] == {torch.float32}  # pi0.5's convention, in either dtype
    assert vision_and_rest(policy) == ({torch.bfloat16}, vision_and_rest(reference)[1])
    expert = policy.model.backbone.pi05.paligemma_with_expert.gemma_expert
    assert {p.dtype for p in expert.parameters()} == {
        p.dtype for p in reference.model.backbone.pi05.paligemma_with_expert.gemma_expert.parameters()
    }
    chunks = same_noise_chunks((reference, policy), pi05_batch(with_actions=False))
    assert chunks[1].dtype == torch.float32 and torch.isfinite(chunks[1]).all()
    difference = (chunks[0] - chunks[1]).norm() / chunks[0].norm()
    assert 0 < difference < 0.05  # the images' features were rounded to bf16: close, not equal


def test_vision_dtype_may_change_when_reloading_a_checkpoint(pi05_dir, tmp_path):
    policy = cfvla_from(pi05_dir, force_phase=2).eval()
    policy.save_pretrained(tmp_path / "cfvla")
    config = tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2, pi05_vision_dtype="bfloat16")
    reloaded = CFVLAPolicy.from_pretrained(tmp_path / "cfvla", config=config)
    assert vision_and_rest(reloaded) == ({torch.bfloat16}, {torch.float32})
    vision = tuple(
        f"model.backbone.pi05.paligemma_with_expert.paligemma.model.{part}."
        for part in ("vision_tower", "multi_modal_projector")
    )
    for key, value in policy.state_dict().items():  # the saved float32 weights, rounded to bf16 in the tower
        expected = value.to(torch.bfloat16) if key.startswith(vision) and value.is_floating_point() else value
        assert torch.equal(reloaded.state_dict()[key], expected), key


def test_vision_dtype_is_validated_with_what_it_cannot_combine_with():
    with pytest.raises(ValueError, match="Unknown pi05_vision_dtype"):
        tiny_pi05_config(pi05_vision_dtype="float16")
    with pytest.raises(
        ValueError, match=r"pi05_vision_dtype='bfloat16': settings of backbone=pi05, which backbone=lite"
    ):
        tiny_pi05_config(backbone="lite", pi05_vision_dtype="bfloat16")
    with pytest.raises(ValueError, match="both replace the vision tower's float32"):
        tiny_pi05_config(pi05_vision_dtype="bfloat16", pi05_int8_prefix=True, device="cpu")


def test_training_a_bf16_vision_tower_is_refused_and_a_frozen_one_trains(pi05_dir):
    policy = cfvla_from(pi05_dir, pi05_vision_dtype="bfloat16", force_phase=2)
    with pytest.raises(RuntimeError, match="pi05_vision_dtype=float32 to train"):
        policy.train()
    frozen = cfvla_from(pi05_dir, pi05_vision_dtype="bfloat16", pi05_train_expert_only=True, force_phase=2)
    frozen.train()  # nothing of the tower trains, so nothing is rounded away
    loss, _ = frozen.forward(pi05_batch())
    assert torch.isfinite(loss)
    averaged = (
        CFVLAPolicy(  # an EMA of the trained (float32) weights: the frozen bf16 tower is not among them
            tiny_pi05_config(
                pi05_weights=str(pi05_dir),
                pi05_vision_dtype="bfloat16",
                pi05_train_expert_only=True,
                ema_decay=0.99,
            )
        )
    )
    assert vision_and_rest(averaged)[0] == {torch.bfloat16}


def test_a_training_vision_tower_is_cast_at_eval_and_refuses_sampling_before(pi05_dir):
    policy = cfvla_from(pi05_dir, pi05_vision_dtype="bfloat16", force_phase=2)
    assert vision_and_rest(policy)[0] == {torch.float32}  # not cast yet: the tower would train
    with pytest.raises(RuntimeError, match=r"Call policy.eval\(\) before inference"):
        policy.predict_action_chunk(pi05_batch(with_actions=False))
    policy.eval()
    assert vision_and_rest(policy)[0] == {torch.bfloat16}
    assert torch.isfinite(policy.predict_action_chunk(pi05_batch(with_actions=False))).all()


def ema_checkpoint(pi05_dir, directory):
    """Save a tiny pi05 policy whose EMA differs from its trained weights (the vision tower's included)."""
    policy = cfvla_from(pi05_dir, ema_decay=0.5, force_phase=2).train()
    policy.update()  # the average copies the weights; then the weights move away from it
    with torch.no_grad():
        for p in policy.model.backbone.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.save_pretrained(directory)
    return directory


def test_an_ema_checkpoint_samples_its_average_with_a_bf16_vision_tower(pi05_dir, tmp_path):
    checkpoint = ema_checkpoint(pi05_dir, tmp_path / "ema")
    averaged = CFVLAPolicy.from_pretrained(checkpoint)  # float32, sampling with the average (eval())
    config = PreTrainedConfig.from_pretrained(str(checkpoint), cli_overrides=["--pi05_vision_dtype=bfloat16"])
    cast = CFVLAPolicy.from_pretrained(checkpoint, config=config)
    assert cast.model.ema is None  # the average became the weights; the trained copy was freed
    assert vision_and_rest(cast) == ({torch.bfloat16}, {torch.float32})
    weights, reference = dict(cast.named_parameters()), dict(averaged.named_parameters())
    for name, value in reference.items():  # the average, rounded to bf16 in the vision tower only
        expected = value.to(weights[name].dtype)
        assert torch.equal(weights[name], expected), name
    trained = CFVLAPolicy.from_pretrained(checkpoint)
    trained.model.ema.use_average(trained.model.backbone, False)
    chunks = same_noise_chunks((averaged, cast, trained), pi05_batch(with_actions=False))
    cast_error = (chunks[1] - chunks[0]).norm() / chunks[0].norm()
    average_gap = (chunks[2] - chunks[0]).norm() / chunks[0].norm()
    assert 0 < cast_error < 0.05 and cast_error < average_gap  # nearer the average than the trained weights
    refusal = (
        r"EMA became its weights.*pi05_vision_dtype=bfloat16 cast the vision tower.*cannot train or be saved"
    )
    with pytest.raises(RuntimeError, match=refusal):
        cast.train()
    with pytest.raises(RuntimeError, match=refusal):
        cast.save_pretrained(tmp_path / "again")
    assert not (tmp_path / "again" / "model.safetensors").exists()


def test_the_average_stays_cast_when_a_submodule_was_put_in_eval_first(pi05_dir, tmp_path):
    checkpoint = ema_checkpoint(pi05_dir, tmp_path / "ema")
    config = PreTrainedConfig.from_pretrained(str(checkpoint), cli_overrides=["--pi05_vision_dtype=bfloat16"])
    policy = CFVLAPolicy(config)
    policy.load_state_dict(CFVLAPolicy.from_pretrained(checkpoint).state_dict())
    policy.model.eval()  # casts the trained weights; the policy's eval() then swaps the float32 average in
    policy.eval()
    assert vision_and_rest(policy) == ({torch.bfloat16}, {torch.float32}) and policy.model.ema is None
    with pytest.raises(RuntimeError, match="would change its dtype"):
        policy.float()


def test_a_vision_tower_frozen_after_building_is_cast_and_trains(pi05_dir, tmp_path):
    """PEFT freezes the base weights after the policy is built (or loaded, and so put in eval())."""
    built = cfvla_from(pi05_dir, pi05_vision_dtype="bfloat16", force_phase=2)
    built.model.backbone.pi05.paligemma_with_expert.requires_grad_(False)
    built.train()  # nothing of the tower trains now: it is cast, and the rest trains
    assert vision_and_rest(built)[0] == {torch.bfloat16}
    assert torch.isfinite(built.forward(pi05_batch())[0])
    cfvla_from(pi05_dir, force_phase=2).save_pretrained(tmp_path / "cfvla")
    config = tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2, pi05_vision_dtype="bfloat16")
    loaded = CFVLAPolicy.from_pretrained(tmp_path / "cfvla", config=config)  # eval() cast the tower
    with pytest.raises(RuntimeError, match="pi05_train_expert_only=true"):
        loaded.train()  # the tower would train in bf16
    loaded.model.backbone.pi05.paligemma_with_expert.requires_grad_(False)
    loaded.train()
    assert torch.isfinite(loaded.forward(pi05_batch())[0])
    loaded.save_pretrained(
        tmp_path / "again"
    )  # without an EMA nothing was freed: it saves (the tower in bf16)
    assert (tmp_path / "again" / "model.safetensors").exists()
