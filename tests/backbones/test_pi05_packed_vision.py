"""pi05_packed_vision: the vision tower's float32 linear layers on oneDNN's packed path give nn.Linear's numbers."""

from __future__ import annotations

import pytest
import torch
from helpers import CHUNK, pi05_batch, save_tiny_lerobot_pi05, tiny_pi05_config
from torch import nn

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.backbones.pi05_fast_paths import ConditioningLinear, forget_conditioning
from lerobot_policy_cfvla.backbones.pi05_packed_vision import (
    PackedLinear,
    forget_packed,
    install_packed_linears,
    packing_available,
)

pytestmark = pytest.mark.skipif(not packing_available(), reason="this PyTorch has no oneDNN packed linear")


@pytest.fixture(scope="module")
def pi05_dir(tmp_path_factory):
    return save_tiny_lerobot_pi05(tmp_path_factory.mktemp("pi05") / "checkpoint")


def packed_pair(bias: bool = True, sizes: tuple[int, int] = (24, 40)) -> tuple[nn.Linear, PackedLinear]:
    torch.manual_seed(0)
    reference = nn.Linear(*sizes, bias=bias)
    packed = nn.Linear(*sizes, bias=bias)
    packed.load_state_dict(reference.state_dict())
    install_packed_linears([packed])
    assert type(packed) is PackedLinear
    return reference, packed


def holds_copy(layer: PackedLinear) -> bool:
    return "_packed" in layer.__dict__


def assert_same_up_to_rounding(actual: torch.Tensor, expected: torch.Tensor) -> None:
    """Equal but for float32 summation order, the packed path's only difference from nn.Linear."""
    torch.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("shape", [(5, 24), (2, 7, 24), (3, 2, 4, 24)])
def test_the_packed_path_gives_nn_linear_numbers(bias, shape):
    reference, packed = packed_pair(bias)
    x = torch.randn(*shape)
    with torch.no_grad():
        out = packed(x)
        assert holds_copy(packed)
        assert_same_up_to_rounding(out, reference(x))
        strided = torch.randn(*shape[:-1], 48)[..., ::2]  # not contiguous
        assert_same_up_to_rounding(packed(strided), reference(strided))


def test_a_layer_that_needs_autograd_is_nn_linear_and_trains_the_same():
    reference, packed = packed_pair()
    x = torch.randn(4, 24)
    reference(x).square().sum().backward()
    packed(x).square().sum().backward()
    assert not holds_copy(packed)
    torch.testing.assert_close(packed.weight.grad, reference.weight.grad, rtol=0, atol=0)
    frozen_input = torch.randn(4, 24, requires_grad=True)
    packed.requires_grad_(False)
    packed(frozen_input).sum().backward()  # the input needs a gradient: nn.Linear's path
    assert not holds_copy(packed)
    torch.testing.assert_close(frozen_input.grad, reference.weight.sum(0).expand(4, -1), rtol=1e-5, atol=1e-6)
    packed(x)  # frozen layer, input without gradient: nothing to record, so the packed path
    assert holds_copy(packed)


def test_changed_weights_are_packed_again():
    reference, packed = packed_pair()
    x = torch.randn(3, 24)
    with torch.no_grad():
        packed(x)
    optimizer = torch.optim.SGD(packed.parameters(), lr=0.5)
    packed(x).sum().backward()
    optimizer.step()  # in place: a new version of the same storage
    reference.load_state_dict(packed.state_dict())
    with torch.no_grad():
        assert_same_up_to_rounding(packed(x), reference(x))
        packed.load_state_dict({"weight": packed.weight + 1.0, "bias": packed.bias})
        reference.load_state_dict(packed.state_dict())
        assert_same_up_to_rounding(packed(x), reference(x))
        packed.weight.data = packed.weight.data * 2  # new storage
        reference.weight.data = reference.weight.data * 2
        assert_same_up_to_rounding(packed(x), reference(x))


def test_data_writes_are_seen_moves_and_loads_forget_and_mode_flips_keep():
    reference, packed = packed_pair()
    x = torch.randn(3, 24)
    with torch.no_grad():
        packed(x)
        packed.weight.data += (
            1.0  # bypasses the version counter (as PEFT's merge does): the probe entries see it
        )
        reference.weight.data += 1.0
        assert_same_up_to_rounding(packed(x), reference(x))
        forget_packed(packed)
        assert not holds_copy(packed)
        assert_same_up_to_rounding(packed(x), reference(x))
    for change in (lambda: packed.to("cpu"), lambda: packed.load_state_dict(reference.state_dict())):
        with torch.no_grad():
            packed(x)
        change()
        assert not holds_copy(packed)
    with torch.no_grad():
        packed(x)
    packed.train().eval()  # a mode flip changes no weight (LeRobot's predict_action_chunk calls eval() every chunk)
    assert holds_copy(packed)


def test_other_dtypes_autocast_and_inference_tensors_take_nn_linear():
    reference, packed = packed_pair()
    x = torch.randn(3, 24)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        torch.testing.assert_close(packed(x), reference(x), rtol=0, atol=0)
    assert not holds_copy(packed)
    with torch.no_grad():
        packed(x)
        packed.to(torch.bfloat16)
        reference.to(torch.bfloat16)
        torch.testing.assert_close(packed(x.bfloat16()), reference(x.bfloat16()), rtol=0, atol=0)
    assert not holds_copy(packed)
    with torch.inference_mode():  # no version counter: a change could not be seen, so nothing is kept
        made = nn.Linear(24, 40)
        install_packed_linears([made])
        made(x)
    assert not holds_copy(made)


def test_a_copy_held_while_the_path_is_not_taken_is_dropped():
    _, packed = packed_pair()
    x = torch.randn(3, 24)
    with torch.no_grad():
        packed(x)
    assert holds_copy(packed)
    packed(x).sum().backward()  # a training pass: the copy would only hold memory
    assert not holds_copy(packed)


def tiny_policy(pi05_dir, **overrides) -> CFVLAPolicy:
    torch.manual_seed(0)
    return CFVLAPolicy(
        tiny_pi05_config(pi05_weights=str(pi05_dir), coarse_inference="mean", **overrides)
    ).eval()


def vision_linears(policy: CFVLAPolicy) -> list[nn.Linear]:
    paligemma = policy.model.backbone.pi05.paligemma_with_expert.paligemma.model
    parts = (paligemma.vision_tower, paligemma.multi_modal_projector)
    return [m for part in parts for m in part.modules() if isinstance(m, nn.Linear)]


@pytest.mark.parametrize(("method", "nfe"), [("cf", 2), ("flow", 10)])
def test_the_policy_actions_match_the_switch_off_up_to_rounding(pi05_dir, method, nfe):
    policy = tiny_policy(pi05_dir, method=method, num_inference_steps=nfe, force_phase=2)
    linears = vision_linears(policy)
    assert linears and all(type(m) is PackedLinear for m in linears)
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    policy.model.backbone.packed_vision = False
    reference = policy.predict_action_chunk(batch, noise=noise)
    assert not any(holds_copy(m) for m in linears)
    policy.model.backbone.packed_vision = True
    packed = policy.predict_action_chunk(batch, noise=noise)
    assert all(holds_copy(m) for m in linears)
    assert_same_up_to_rounding(packed, reference)
    policy.model.backbone.packed_vision = False  # switched off: nn.Linear again, the copies kept for later
    torch.testing.assert_close(policy.predict_action_chunk(batch, noise=noise), reference, rtol=0, atol=0)
    policy.reset()  # every episode start: nothing to redo, the copies see changes of the weights themselves
    assert all(holds_copy(m) for m in linears)


def test_an_ema_swap_remakes_the_packed_copies_and_the_conditioning_memo(pi05_dir):
    policy = tiny_policy(pi05_dir, ema_decay=0.9)  # both kept-per-weight caches on (the defaults)
    ema, backbone = policy.model.ema, policy.model.backbone
    batch, noise = pi05_batch(with_actions=False), torch.randn(3, CHUNK, 32)
    policy.train()
    ema.update(backbone)
    # the tower and the AdaRMS projections leave their averages (a step that trains them), the time embedding does
    # not: the projections then see the same input at the next chunk, and only the swap can tell them to recompute
    conditioning = [m for m in policy.modules() if isinstance(m, ConditioningLinear)]
    moved = [p for m in vision_linears(policy) + conditioning for p in m.parameters()]
    assert conditioning and all(
        name in ema.names for name, p in backbone.named_parameters() if p.requires_grad
    )
    with torch.no_grad():
        for p in moved:
            p.add_(0.05 * torch.randn_like(p))
    policy.eval()
    first = policy.predict_action_chunk(batch, noise=noise)
    policy.train()
    ema.update(backbone)  # only the averages move, in place, so the same storage comes back at the next swap
    policy.eval()
    again = policy.predict_action_chunk(batch, noise=noise)
    assert all(holds_copy(m) for m in vision_linears(policy))
    forget_packed(policy)
    forget_conditioning(policy)
    fresh = policy.predict_action_chunk(batch, noise=noise)
    assert not torch.allclose(again, first)
    torch.testing.assert_close(again, fresh, rtol=0, atol=0)


def test_the_switch_off_keeps_nn_linear_and_the_checkpoint_keys(pi05_dir):
    on, off = tiny_policy(pi05_dir), tiny_policy(pi05_dir, pi05_packed_vision=False)
    assert on.state_dict().keys() == off.state_dict().keys()
    off.predict_action_chunk(pi05_batch(with_actions=False))
    assert not any(holds_copy(m) for m in vision_linears(off))


def test_the_int8_prefix_still_converts_the_vision_tower(pi05_dir):
    policy = tiny_policy(pi05_dir, pi05_int8_prefix=True)
    assert policy.model.backbone.prefix_is_int8
    assert not vision_linears(policy)  # every vision linear became an Int8Linear


def test_a_row_written_through_data_is_seen_on_a_wide_layer():
    reference, packed = packed_pair(sizes=(1152, 600))
    x = torch.randn(2, 1152)
    with torch.no_grad():
        packed(x)
        for layer in (packed, reference):
            layer.weight.data[7] += 1.0  # one output row, far from any strided probe entry
        assert_same_up_to_rounding(packed(x), reference(x))


def test_a_layer_with_a_packed_copy_deep_copies_and_pickles():
    import copy
    import pickle

    reference, packed = packed_pair()
    x = torch.randn(3, 24)
    with torch.no_grad():
        packed(x)
        clone = copy.deepcopy(packed)
        assert holds_copy(packed) and not holds_copy(clone)
        assert_same_up_to_rounding(clone(x), reference(x))
        assert pickle.dumps(packed)  # an MKLDNN tensor in the state would raise here (it has no storage)
        assert holds_copy(packed)
