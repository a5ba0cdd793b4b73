"""pi05 sampling shortcuts: the read-only prefix cache and the reused AdaRMS projections give LeRobot's numbers."""

from __future__ import annotations

import pytest
import torch
from helpers import CHUNK, pi05_batch, save_tiny_lerobot_pi05, tiny_pi05_config

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.backbones.pi05_fast_paths import (
    MAX_REMEMBERED,
    ConditioningLinear,
    ReadOnlyPrefixCache,
    drop_padding_columns,
)


@pytest.fixture(scope="module")
def pi05_dir(tmp_path_factory):
    return save_tiny_lerobot_pi05(tmp_path_factory.mktemp("pi05") / "checkpoint")


def policy_with_live_conditioning(pi05_dir, **overrides) -> CFVLAPolicy:
    """A tiny pi05 policy (cf: posterior mean, no extra noise) whose AdaRMS projections and step embedding are
    random (pi0.5 initialises them at 0)."""
    torch.manual_seed(0)
    policy = CFVLAPolicy(
        tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2, coarse_inference="mean", **overrides)
    ).eval()
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, parameter in policy.model.backbone.named_parameters():
            if ".dense." in name or "step_mlp_out" in name:
                parameter.copy_(0.05 * torch.randn(parameter.shape, generator=generator))
    return policy


def conditioning_linears(policy: CFVLAPolicy) -> list[ConditioningLinear]:
    return [linear for _, linear in policy.model.backbone._conditioning_linears]


def kept(policy: CFVLAPolicy) -> list[int]:
    return [len(linear.__dict__.get("_memo", {})) for linear in conditioning_linears(policy)]


def set_shortcuts(policy: CFVLAPolicy, on: bool) -> None:
    policy.model.backbone.read_only_prefix_cache = on
    policy.model.backbone.reuse_time_conditioning = on


def count_projections(monkeypatch) -> dict[str, int]:
    """Count the AdaRMS projections actually computed (the memo returns without calling nn.Linear.forward)."""
    counter = {"computed": 0}
    original = torch.nn.Linear.forward

    def counting(self, x):
        if isinstance(self, ConditioningLinear):
            counter["computed"] += 1
        return original(self, x)

    monkeypatch.setattr(torch.nn.Linear, "forward", counting)
    return counter


@pytest.mark.parametrize(("method", "nfe"), [("cf", 2), ("flow", 10), ("shortcut", 2)])
def test_shortcuts_give_the_reference_actions_exactly(pi05_dir, monkeypatch, method, nfe):
    policy = policy_with_live_conditioning(pi05_dir, method=method, num_inference_steps=nfe)
    linears = conditioning_linears(policy)
    assert len(linears) == 2 * 2 + 1  # two norms per expert layer (tiny: 2 layers) and the final norm
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    set_shortcuts(policy, False)
    reference = policy.predict_action_chunk(batch, noise=noise)
    set_shortcuts(policy, True)
    counter = count_projections(monkeypatch)
    first = policy.predict_action_chunk(batch, noise=noise)
    assert counter["computed"] == nfe * len(linears)  # first chunk: each (t, d) of the grid computed once
    second = policy.predict_action_chunk(batch, noise=noise)
    assert counter["computed"] == nfe * len(linears)  # second chunk: every projection reused
    assert all(len(linear._memo) == nfe for linear in linears)
    torch.testing.assert_close(first, reference, rtol=0, atol=0)
    torch.testing.assert_close(second, reference, rtol=0, atol=0)


def test_changed_weights_are_never_served_from_the_memo(pi05_dir):
    policy = policy_with_live_conditioning(pi05_dir)
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    before = policy.predict_action_chunk(batch, noise=noise)
    changed = {
        name: value + 0.05
        for name, value in policy.state_dict().items()
        if "input_layernorm.dense.weight" in name
    }
    policy.load_state_dict(changed, strict=False)  # copies in place: the same storage, a new version
    after = policy.predict_action_chunk(batch, noise=noise)
    set_shortcuts(policy, False)
    reference = policy.predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(after, reference, rtol=0, atol=0)
    assert not torch.allclose(after, before)


def test_training_passes_compute_every_projection(pi05_dir, monkeypatch):
    policy = policy_with_live_conditioning(pi05_dir).train()
    counter = count_projections(monkeypatch)
    policy.forward(pi05_batch())  # cf phase 2: a coarse and a fine expert pass with gradients
    assert counter["computed"] == 2 * len(conditioning_linears(policy))
    assert all(not linear.__dict__.get("_memo") for linear in conditioning_linears(policy))


def test_switches_off_are_lerobots_path(pi05_dir, monkeypatch):
    policy = policy_with_live_conditioning(
        pi05_dir, pi05_read_only_prefix_cache=False, pi05_reuse_time_conditioning=False
    )
    clones = {"n": 0}
    import lerobot_policy_cfvla.backbones.pi05 as pi05_module

    original = pi05_module.clone_past_key_values

    def counting_clone(cache):
        clones["n"] += 1
        return original(cache)

    monkeypatch.setattr(pi05_module, "clone_past_key_values", counting_clone)
    counter = count_projections(monkeypatch)
    for _ in range(2):
        policy.predict_action_chunk(pi05_batch(with_actions=False))
    assert clones["n"] == 4  # one copy of the cache per expert pass, as LeRobot's denoise_step
    assert counter["computed"] == 4 * len(conditioning_linears(policy))


def test_data_writes_are_forgotten_at_reset_and_moves_forget_and_mode_flips_keep(pi05_dir):
    policy = policy_with_live_conditioning(pi05_dir)
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    policy.predict_action_chunk(batch, noise=noise)
    assert set(kept(policy)) == {2}
    with torch.no_grad():  # a write through .data does not bump the version counter
        for linear in conditioning_linears(policy):
            linear.weight.data += 0.05
    policy.reset()  # every episode start
    assert set(kept(policy)) == {0}
    after = policy.predict_action_chunk(batch, noise=noise)
    set_shortcuts(policy, False)
    torch.testing.assert_close(after, policy.predict_action_chunk(batch, noise=noise), rtol=0, atol=0)
    set_shortcuts(policy, True)
    policy.predict_action_chunk(batch, noise=noise)
    policy.to("cpu")
    assert set(kept(policy)) == {0}
    policy.predict_action_chunk(batch, noise=noise)
    policy.train().eval()  # changes no weight (LeRobot's predict_action_chunk calls eval() on every chunk)
    assert set(kept(policy)) == {2}


def test_rows_at_different_times_keep_nothing_and_the_memo_is_bounded(pi05_dir, monkeypatch):
    policy = policy_with_live_conditioning(pi05_dir, method="flow")
    backbone = policy.model.backbone
    counter = count_projections(monkeypatch)
    x = torch.randn(3, CHUNK, 32)
    with torch.no_grad():
        context = backbone.encode(pi05_batch(with_actions=False))
        t = torch.tensor([1.0, 0.5, 0.2])
        mixed = backbone.predict(context, x, t).velocity
        assert set(kept(policy)) == {0}  # a teacher's random per-row times: nothing to reuse
        backbone.predict(context, x, t)
        assert counter["computed"] == 2 * len(conditioning_linears(policy))
        backbone.reuse_time_conditioning = False
        torch.testing.assert_close(mixed, backbone.predict(context, x, t).velocity, rtol=0, atol=0)
        backbone.reuse_time_conditioning = True
        for value in torch.linspace(0.05, 1.0, MAX_REMEMBERED + 4):
            backbone.predict(context, x, torch.full((3,), float(value)))
    assert set(kept(policy)) == {MAX_REMEMBERED}


def test_a_wrapped_projection_keeps_nothing(pi05_dir):
    """PEFT replaces a targeted module by a wrapper that calls it (and merges through ``.data``)."""

    class Wrapper(torch.nn.Module):
        def __init__(self, base):
            super().__init__()
            self.base = base

        def forward(self, x):
            return self.base(x) + 0.0

    policy = policy_with_live_conditioning(pi05_dir)
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    policy.predict_action_chunk(batch, noise=noise)
    norms = [norm for norm, _ in policy.model.backbone._conditioning_linears]
    for norm in norms:
        norm.dense = Wrapper(norm.dense)
    policy.predict_action_chunk(batch, noise=noise)
    assert set(kept(policy)) == {0}
    with torch.no_grad():
        for linear in conditioning_linears(policy):
            linear.weight.data += 0.05  # a merge
    for norm in norms:
        norm.dense = norm.dense.base  # unloaded
    after = policy.predict_action_chunk(batch, noise=noise)
    set_shortcuts(policy, False)
    torch.testing.assert_close(after, policy.predict_action_chunk(batch, noise=noise), rtol=0, atol=0)


def test_training_through_the_read_only_cache_gives_the_copys_gradients(pi05_dir):
    grads = []
    for on in (True, False):
        policy = policy_with_live_conditioning(pi05_dir).train()
        set_shortcuts(policy, on)
        torch.manual_seed(3)
        loss, _ = policy.forward(pi05_batch())
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and any("vision_tower" in n for n in grads[0])
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=0, atol=0, msg=name)


def test_the_read_only_view_only_takes_plain_dynamic_caches(pi05_dir):
    from transformers.cache_utils import DynamicCache, DynamicSlidingWindowLayer

    policy = policy_with_live_conditioning(pi05_dir)
    with torch.no_grad():
        cache = policy.model.backbone.encode(pi05_batch(with_actions=False)).past_key_values
    assert ReadOnlyPrefixCache.supports(cache)
    sliding = DynamicCache()
    sliding.layers = [DynamicSlidingWindowLayer(sliding_window=4)]
    assert not ReadOnlyPrefixCache.supports(sliding) and not ReadOnlyPrefixCache.supports(object())


def test_weights_without_a_version_counter_are_never_reused(pi05_dir, monkeypatch):
    with torch.inference_mode():  # parameters made here are inference tensors: no version counter
        policy = policy_with_live_conditioning(pi05_dir)
    counter = count_projections(monkeypatch)
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    with torch.inference_mode():
        first = policy.predict_action_chunk(batch, noise=noise)
        second = policy.predict_action_chunk(batch, noise=noise)
    assert counter["computed"] == 4 * len(conditioning_linears(policy)) and set(kept(policy)) == {0}
    torch.testing.assert_close(first, second, rtol=0, atol=0)


def padded_in_every_row(batch_size: int = 2) -> dict:
    """pi05_batch's rows 1.. (8 and 4 real prompt tokens of 12): prompt columns 8-11 are padding in every row."""
    return {key: value[1 : 1 + batch_size] for key, value in pi05_batch(batch_size=batch_size + 1).items()}


def test_drop_padding_columns_keeps_every_column_a_row_or_the_block_structure_needs():
    pad = torch.tensor([[True, False, False, True, False], [True, True, False, False, False]])
    att = torch.tensor([[0, 0, 0, 0, 1], [0, 0, 0, 0, 1]], dtype=torch.bool)  # column 4 opens a block
    embs = torch.arange(10.0).reshape(2, 5, 1)
    kept_embs, kept_pad, kept_att = drop_padding_columns(embs, pad, att)
    assert kept_embs[..., 0].tolist() == [[0, 1, 3, 4], [5, 6, 8, 9]]  # column 2 is padding in both rows
    assert torch.equal(kept_pad, pad[:, [0, 1, 3, 4]]) and torch.equal(kept_att, att[:, [0, 1, 3, 4]])
    real = torch.ones(2, 3, dtype=torch.bool)
    assert drop_padding_columns(embs[:, :3], real, ~real)[1] is real  # nothing to drop: the inputs come back
    _, _, kept_att = drop_padding_columns(embs, torch.zeros_like(pad), att)
    assert kept_att.shape == (2, 1)  # a padded column that opens a block stays


@pytest.mark.parametrize("empty_cameras", [0, 1])
def test_dropping_prefix_padding_keeps_the_actions(pi05_dir, empty_cameras):
    policy = policy_with_live_conditioning(pi05_dir, pi05_empty_cameras=empty_cameras)
    backbone = policy.model.backbone
    assert backbone.drop_prefix_padding  # the default
    batch, noise = padded_in_every_row(), torch.randn(2, CHUNK, 32)
    with torch.no_grad():
        dropped = backbone.encode(batch)
        backbone.drop_prefix_padding = False
        full = backbone.encode(batch)
    real_anywhere = full.prefix_pad_masks.any(dim=0)
    image_tokens = (full.prefix_pad_masks.shape[1] - 12) // (1 + empty_cameras)
    assert (
        full.prefix_pad_masks.shape[1] - dropped.prefix_pad_masks.shape[1] == 4 + empty_cameras * image_tokens
    )
    assert torch.equal(dropped.prefix_pad_masks, full.prefix_pad_masks[:, real_anywhere])
    real = dropped.prefix_pad_masks  # (B, L'): a padded position of a row keeps whatever it computed
    for (k_dropped, v_dropped, _), (k_full, v_full, _) in zip(
        dropped.past_key_values, full.past_key_values, strict=True
    ):  # the real tokens' keys and values (B, heads, L, head_dim) are the full prefix's
        for ours, theirs in ((k_dropped, k_full), (v_dropped, v_full)):
            theirs = theirs[:, :, real_anywhere]
            torch.testing.assert_close(
                ours.transpose(1, 2)[real], theirs.transpose(1, 2)[real], rtol=0, atol=1e-5
            )
    reference = policy.predict_action_chunk(batch, noise=noise)
    backbone.drop_prefix_padding = True
    torch.testing.assert_close(policy.predict_action_chunk(batch, noise=noise), reference, rtol=0, atol=1e-5)


@pytest.mark.parametrize("checkpointing", [False, True])
@pytest.mark.parametrize("method", ["cf", "shortcut"])  # shortcut: its map rows select rows of the context
def test_dropping_prefix_padding_keeps_the_loss_and_gradients(pi05_dir, checkpointing, method):
    results = []
    for on in (True, False):
        policy = policy_with_live_conditioning(
            pi05_dir, method=method, pi05_gradient_checkpointing=checkpointing
        ).train()
        policy.model.backbone.drop_prefix_padding = on
        torch.manual_seed(3)
        loss, _ = policy.forward(padded_in_every_row())
        loss.backward()
        results.append(
            (loss.detach(), {n: p.grad for n, p in policy.named_parameters() if p.grad is not None})
        )
    (loss_on, grads_on), (loss_off, grads_off) = results
    torch.testing.assert_close(loss_on, loss_off, rtol=0, atol=1e-5)
    assert grads_on.keys() == grads_off.keys() and any("vision_tower" in n for n in grads_on)
    for name in grads_on:
        torch.testing.assert_close(grads_on[name], grads_off[name], rtol=1e-4, atol=1e-5, msg=name)


def prefix_length(policy: CFVLAPolicy, batch: dict) -> int:
    return policy.model.backbone.encode(batch).prefix_pad_masks.shape[1]


def test_a_compiled_sampler_keeps_the_prompt_padded_and_the_switch_turns_it_off(pi05_dir):
    batch = padded_in_every_row()
    compiled = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), pi05_compile_sampler=True))
    trained = prefix_length(compiled.train(), batch)  # training runs eager: the padding is dropped
    with torch.no_grad():  # compiled sampling: static shapes, one graph rather than one per prompt length
        assert prefix_length(compiled.eval(), batch) == trained + 4
    off = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), pi05_drop_prefix_padding=False)).eval()
    with torch.no_grad():
        assert prefix_length(off, batch) == trained + 4


def spy_on_sdpa(monkeypatch) -> list[tuple[torch.dtype, torch.dtype | None]]:
    """Record (query dtype, mask dtype) of the torch SDPA calls with a mask: the Gemma passes (SigLIP's attention,
    sdpa in transformers' default, has none); transformers' sdpa path calls the function by name."""
    calls, original = [], torch.nn.functional.scaled_dot_product_attention

    def spy(query, key, value, attn_mask=None, *args, **kwargs):
        if attn_mask is not None:
            calls.append((query.dtype, attn_mask.dtype))
        return original(query, key, value, attn_mask, *args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    return calls


@pytest.mark.parametrize(("method", "nfe"), [("cf", 2), ("flow", 10)])
def test_the_sdpa_kernel_gives_the_eager_actions_up_to_rounding(pi05_dir, monkeypatch, method, nfe):
    """pi05_attention=sdpa: the cached Gemma passes (prefix and expert) run torch's SDPA on the same masks."""
    eager = policy_with_live_conditioning(pi05_dir, method=method, num_inference_steps=nfe)
    sdpa = policy_with_live_conditioning(
        pi05_dir, method=method, num_inference_steps=nfe, pi05_attention="sdpa"
    )
    assert eager.model.backbone.attention == "eager" and sdpa.model.backbone.attention == "sdpa"
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)  # padded prompts: masks matter
    calls = spy_on_sdpa(monkeypatch)
    reference = eager.predict_action_chunk(batch, noise=noise)
    assert not calls  # eager Gemma passes never reach torch's kernel
    actions = sdpa.predict_action_chunk(batch, noise=noise)
    layers = 2  # tiny Gemma and expert: 2 layers each
    assert len(calls) == layers * (1 + nfe) and all(mask == torch.float32 for _, mask in calls)
    torch.testing.assert_close(actions, reference, rtol=0, atol=1e-5)
    # the switch is a plain attribute: flipping it back gives eager's kernel again
    calls.clear()
    sdpa.model.backbone.attention = "eager"
    torch.testing.assert_close(sdpa.predict_action_chunk(batch, noise=noise), reference, rtol=0, atol=1e-5)
    assert not calls


def test_the_sdpa_mask_takes_the_bf16_query_dtype(pi05_dir, monkeypatch):
    """Torch's fused GPU kernels refuse a float32 mask on bf16 queries: in bf16 the mask is bf16 too."""
    policy = policy_with_live_conditioning(pi05_dir, pi05_attention="sdpa", pi05_dtype="bfloat16")
    calls = spy_on_sdpa(monkeypatch)
    actions = policy.predict_action_chunk(pi05_batch(with_actions=False), noise=torch.randn(3, CHUNK, 32))
    assert calls and all(query == mask == torch.bfloat16 for query, mask in calls)
    assert torch.isfinite(actions).all()


def test_an_unknown_attention_kernel_and_the_lite_backbone_are_refused():
    with pytest.raises(ValueError, match=r"Unknown pi05_attention 'flash'.*--policy.pi05_attention="):
        tiny_pi05_config(pi05_attention="flash")
    from helpers import tiny_config

    with pytest.raises(ValueError, match=r"pi05_attention='sdpa': settings of backbone=pi05"):
        tiny_config(pi05_attention="sdpa")
