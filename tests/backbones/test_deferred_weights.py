"""Deferred weights: parameters built without storage, then made the checkpoint's tensors (pi05 loading paths)."""

from __future__ import annotations

import threading
from types import SimpleNamespace
from unittest import mock

import pytest
import torch
from helpers import pi05_batch, same_noise_chunks, save_tiny_lerobot_pi05, tiny_pi05_config
from safetensors.torch import load_file, save_file
from torch import nn

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.backbones import loading_checkpoint
from lerobot_policy_cfvla.backbones.deferred_weights import (
    StoredTensor,
    assign_weights,
    meta_tensors,
    parameters_on_meta,
    stored_tensors,
)


def eager_pi05_state(pi05_dir, pi05: nn.Module) -> dict[str, torch.Tensor]:
    """The checkpoint the way LeRobot's PI05Policy.from_pretrained reads it: every tensor, then its key fixes."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    state = load_file(pi05_dir / "model.safetensors")
    state = PI05Policy._fix_pytorch_state_dict_keys(SimpleNamespace(model=pi05), state, None)
    return {key.removeprefix("model."): value for key, value in state.items()}


class Tied(nn.Module):
    """An embedding tied to an output projection, a frozen bf16 layer and a buffer computed at construction."""

    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(11, 6)
        self.out = nn.Linear(6, 11, bias=False)
        self.out.weight = self.embed.weight
        self.frozen = nn.Linear(6, 6).to(torch.bfloat16).requires_grad_(False)
        self.register_buffer("freq", torch.arange(3.0) + 0.5, persistent=False)


def test_parameters_on_meta_skips_parameters_only():
    with parameters_on_meta():
        model = Tied()
    assert meta_tensors(model) == ["embed.weight", "out.weight", "frozen.weight", "frozen.bias"]
    assert torch.equal(model.freq, torch.arange(3.0) + 0.5)  # buffers no checkpoint holds keep their values
    assert model.frozen.weight.dtype == torch.bfloat16 and not model.frozen.weight.requires_grad
    assert not meta_tensors(nn.Linear(2, 2))  # the patch ends with the block


def test_parameters_on_meta_is_per_thread_and_nests():
    built = {}
    with parameters_on_meta():
        other = threading.Thread(target=lambda: built.setdefault("linear", nn.Linear(2, 2)))
        other.start()
        other.join()
        with parameters_on_meta():
            inner = nn.Linear(2, 2)
        after_inner = nn.Linear(2, 2)
    assert not meta_tensors(built["linear"])  # another thread's module is built as usual
    assert meta_tensors(inner) and meta_tensors(after_inner)
    assert not meta_tensors(nn.Linear(2, 2))


def test_shapes_are_checked_before_reading_and_weights_can_train(tmp_path):
    path = tmp_path / "weights.safetensors"
    save_file({"weight": torch.ones(3, 3)}, path)
    with parameters_on_meta():
        model = nn.Linear(3, 2, bias=False)
    never_read = mock.patch.object(StoredTensor, "__call__", side_effect=AssertionError("read"))
    with never_read, pytest.raises(RuntimeError, match=r"weight: checkpoint \(3, 3\) vs model \(2, 3\)"):
        assign_weights(model, stored_tensors(str(path)))
    save_file({"weight": torch.ones(2, 3)}, path)
    with (
        torch.inference_mode()
    ):  # built outside it: load_state_dict's copy would stay trainable, so does this
        assign_weights(model, stored_tensors(str(path)))
    assert not model.weight.is_inference() and model.weight.requires_grad
    model(torch.ones(1, 3)).sum().backward()
    assert torch.equal(model.weight.grad, torch.ones(2, 3))
    with torch.inference_mode(), parameters_on_meta():  # built inside it: inference tensors, as before
        model = nn.Linear(3, 2, bias=False)
        assign_weights(model, stored_tensors(str(path)))
    assert model.weight.is_inference()


def test_assign_weights_equals_load_state_dict():
    torch.manual_seed(0)
    reference = Tied()
    saved = {
        k: v.float() for k, v in reference.state_dict().items() if k != "out.weight"
    }  # as save_model dedups
    with parameters_on_meta():
        model = Tied()
    state = dict(saved)
    missing, unexpected = assign_weights(model, state)
    assert (missing, unexpected, state) == ([], [], {})  # consumed: the checkpoint's copy is the weights now
    assert not meta_tensors(model)
    for key, tensor in reference.state_dict().items():
        loaded = model.state_dict()[key]
        assert loaded.dtype == tensor.dtype and torch.equal(loaded, tensor), key
    assert model.out.weight is model.embed.weight  # still tied
    assert model.embed.weight.requires_grad and not model.frozen.weight.requires_grad


def test_assign_weights_reports_keys_and_copies_into_built_tensors():
    with parameters_on_meta():
        model = Tied()
    model.extra = nn.Linear(2, 2)  # built with storage: copied into, like load_state_dict
    extra = model.extra.weight
    state = {
        "embed.weight": torch.ones(11, 6),
        "extra.weight": torch.full((2, 2), 3.0),
        "stray": torch.zeros(1),
    }
    missing, unexpected = assign_weights(model, state)
    assert sorted(missing) == ["extra.bias", "frozen.bias", "frozen.weight"] and unexpected == ["stray"]
    assert model.extra.weight is extra and torch.equal(extra, torch.full((2, 2), 3.0))
    assert meta_tensors(model) == ["frozen.weight", "frozen.bias"]  # what the caller must refuse


def test_stored_tensors_are_read_into_memory_of_their_own(tmp_path):
    """safetensors maps the file: a loaded weight must not be the file's pages (a later write would change it)."""
    path = tmp_path / "weights.safetensors"
    save_file({"w": torch.arange(6.0).reshape(2, 3)}, path)
    stored = stored_tensors(str(path))
    assert stored["w"].shape == (2, 3)
    with parameters_on_meta():
        model = nn.Linear(3, 2, bias=False)
    assign_weights(model, {"weight": stored["w"]})
    with open(path, "r+b") as file:  # zero the stored values in place
        file.seek(-6 * 4, 2)
        file.write(bytes(6 * 4))
    assert torch.equal(model.weight, torch.arange(6.0).reshape(2, 3))


@pytest.fixture(scope="module")
def pi05_dir(tmp_path_factory):
    return save_tiny_lerobot_pi05(tmp_path_factory.mktemp("pi05") / "checkpoint")


def test_pi05_from_pi05_weights_equals_initialise_then_load(pi05_dir):
    """The deferred build equals the eager one: random init, then ``load_state_dict`` of the pi0.5 checkpoint."""
    with parameters_on_meta():  # what the backbone does for pi05_weights
        probe = CFVLAPolicy(tiny_pi05_config(pi05_from_scratch=True)).model.backbone.pi05
    assert meta_tensors(probe)
    deferred = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), force_phase=2))
    eager = CFVLAPolicy(tiny_pi05_config(force_phase=2))
    eager.model.backbone.pi05.load_state_dict(eager_pi05_state(pi05_dir, eager.model.backbone.pi05))
    assert not meta_tensors(deferred)
    ours, theirs = deferred.state_dict(), eager.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        assert ours[key].dtype == theirs[key].dtype and torch.equal(ours[key], theirs[key]), key
    for (name, ours_b), (_, theirs_b) in zip(deferred.named_buffers(), eager.named_buffers(), strict=True):
        assert torch.equal(ours_b, theirs_b), name  # rotary frequencies, position ids
    a, b = same_noise_chunks([deferred.eval(), eager.eval()], pi05_batch(with_actions=False))
    assert torch.equal(a, b)


def test_pi05_bfloat16_weights_keep_pi05_dtypes(pi05_dir):
    """A float32 checkpoint into ``pi05_dtype=bfloat16``: every tensor ends in the dtype the built network chose."""
    deferred = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir), pi05_dtype="bfloat16"))
    eager = CFVLAPolicy(tiny_pi05_config(pi05_dtype="bfloat16"))
    eager.model.backbone.pi05.load_state_dict(eager_pi05_state(pi05_dir, eager.model.backbone.pi05))
    dtypes = {k: v.dtype for k, v in eager.state_dict().items()}
    assert {k: v.dtype for k, v in deferred.state_dict().items()} == dtypes
    assert {torch.bfloat16, torch.float32} <= set(
        dtypes.values()
    )  # pi0.5's mix: the norms and tower stay float32


def test_pi05_checkpoint_reload_builds_no_weights(tmp_path, pi05_dir):
    """``from_pretrained``'s network has no storage before the CF-VLA checkpoint fills it (not with an EMA)."""
    config = tiny_pi05_config(pi05_weights=str(pi05_dir))
    with loading_checkpoint():
        assert meta_tensors(CFVLAPolicy(config))
        assert not meta_tensors(CFVLAPolicy(tiny_pi05_config(ema_decay=0.99)))
    saved = CFVLAPolicy(config)
    saved.save_pretrained(tmp_path)
    loaded = CFVLAPolicy.from_pretrained(tmp_path)
    assert not meta_tensors(loaded)
    for key, tensor in saved.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], tensor), key


def test_pi05_checkpoint_missing_a_weight_is_an_error(tmp_path, pi05_dir):
    CFVLAPolicy(tiny_pi05_config(pi05_weights=str(pi05_dir))).save_pretrained(tmp_path)
    state = load_file(tmp_path / "model.safetensors")
    key = "model.backbone.pi05.action_out_proj.weight"
    del state[key]
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(RuntimeError, match=f"missing keys.*{key}"):
        CFVLAPolicy.from_pretrained(tmp_path)
    state[key] = torch.zeros(3, 3)  # another size: refused with the size advice, before any weight is read
    save_file(state, tmp_path / "model.safetensors")
    with pytest.raises(RuntimeError, match=f"{key}: checkpoint \\(3, 3\\).*other backbone sizes"):
        CFVLAPolicy.from_pretrained(tmp_path)


def test_a_lerobot_key_fix_that_changes_values_is_refused(pi05_dir):
    """The key fixes run on index tensors; a fix that edits a value (not only its key) would be lost, so it stops."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_policy_cfvla.backbones.pi05_checkpoint import read_pi05_state_dict

    def scales(self, state, config):
        return {key: value * 1.0 for key, value in state.items()}

    pi05 = CFVLAPolicy(tiny_pi05_config()).model.backbone.pi05
    assert read_pi05_state_dict(pi05_dir, pi05)  # the real fixes pass
    fixes = mock.patch.object(PI05Policy, "_fix_pytorch_state_dict_keys", scales)
    with fixes, pytest.raises(RuntimeError, match="changed the values"):
        read_pi05_state_dict(pi05_dir, pi05)
