"""Dynamic int8 for pi0.5's prefix on a CPU (``pi05_int8_prefix``): approximate, and inference only.

At full size on a CPU the prefix (SigLIP, the projector and the Gemma-2B pass over the prompt) is most of a chunk's
time, and nearly all of it is in linear layers (~1.8 TFLOP against ~31 GFLOP of attention at 456 tokens).
``Int8Linear`` runs such a layer with int8 weights (symmetric, one scale per output channel) and activations
quantised on every call (one scale and zero point per batch row, so a row's result does not depend on the other
rows; the 7-bit range PyTorch's x86 / fbgemm dynamic quantisation asks for on CPUs without VNNI), through PyTorch's
``quantized::linear_dynamic`` kernel: int8 products, int32 sums, float output. A row's scale covers all of its
tokens, its padding included, so the prompt's padding length can move the real tokens' rounding; with
``pi05_drop_prefix_padding`` a row keeps the padding up to the batch's longest prompt, so in a batch of unequal
prompts a row's rounding can depend on the other rows' prompt lengths (never on their values).

Inference only, by construction: converting a layer drops its float weights (the int8 copy is a quarter of their
size, so memory falls too), so a converted model refuses to train and to be saved; reload the checkpoint for either.
The action expert (every sampler pass) stays in float.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from .pi05_packed_vision import PackedLinear

# PyTorch's default for dynamic quantisation on x86: activations in 7 bits, so int8 x uint8 pair sums cannot
# saturate the 16-bit intermediates of AVX2 kernels.
REDUCE_RANGE = True

INFERENCE_ONLY = (
    "the pi05 prefix was converted to int8 for inference (pi05_int8_prefix=true), which drops its float weights: "
    "it cannot {what}. Reload the checkpoint without --policy.pi05_int8_prefix=true to train or save it."
)
ON_CPU_ONLY = (
    "pi05_int8_prefix=true runs on a CPU only (PyTorch's int8 kernels), but {where}: run the policy on the CPU "
    "(lerobot-eval --policy.device=cpu; lerobot-rollout --device=cpu; robot client --policy_device=cpu) or leave "
    "pi05_int8_prefix off (on a GPU, pi05_dtype=bfloat16 is the fast setting)."
)


class Int8Linear(nn.Module):
    """An ``nn.Linear`` computed with int8 weights and per-call int8 activations (CPU). Holds no parameters.

    ``weight`` is a meta tensor of the float layer's shape and dtype, so code that reads ``layer.weight.dtype``
    (LeRobot's pi0.5 does, to pick bf16 or fp32) sees what it saw before; any arithmetic on it fails loudly.
    """

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        if linear.weight.device.type != "cpu":
            raise ValueError(ON_CPU_ONLY.format(where=f"the weights are on {linear.weight.device}"))
        weight = linear.weight.detach().float()
        scale = (weight.abs().amax(dim=1) / 127.0).clamp_min(1e-12).double()
        quantized = torch.quantize_per_channel(
            weight, scale, torch.zeros(weight.shape[0], dtype=torch.long), 0, torch.qint8
        )
        bias = None if linear.bias is None else linear.bias.detach().float()
        self._packed = torch.ops.quantized.linear_prepack(quantized, bias)
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.float_dtype = linear.weight.dtype

    @property
    def weight(self) -> Tensor:
        """A meta tensor with the float layer's shape and dtype (no values)."""
        return torch.empty(self.out_features, self.in_features, dtype=self.float_dtype, device="meta")

    def forward(self, x: Tensor) -> Tensor:
        """(..., in_features) -> (..., out_features) in ``x``'s dtype.

        Each index of a 3-D (or more) input's first dim, a batch row, is quantised on its own.
        """
        x32 = x.float()
        if x32.dim() > 2 and x32.shape[0] > 1:
            out = torch.stack(
                [torch.ops.quantized.linear_dynamic(row, self._packed, REDUCE_RANGE) for row in x32.unbind(0)]
            )
        else:
            out = torch.ops.quantized.linear_dynamic(x32, self._packed, REDUCE_RANGE)
        return out.to(x.dtype)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, int8 (dynamic)"

    def _save_to_state_dict(self, destination: dict, prefix: str, keep_vars: bool) -> None:
        raise RuntimeError(INFERENCE_ONLY.format(what="be saved (state_dict)"))

    @staticmethod
    def check_move(fn: Callable[[Tensor], Tensor], dtype: torch.dtype) -> torch.dtype:
        """Raise if ``fn`` (what ``.to()`` / ``.cuda()`` apply) leaves the CPU; return the dtype it gives ``dtype``."""
        probe = fn(torch.zeros((), dtype=dtype))
        if probe.device.type != "cpu":
            raise RuntimeError(ON_CPU_ONLY.format(where=f"the policy was moved to {probe.device}"))
        return probe.dtype

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> Int8Linear:
        self.float_dtype = self.check_move(fn, self.float_dtype)
        return self


def quantize_linears(parts: dict[str, nn.Module]) -> int:
    """Replace every ``nn.Linear`` under the named ``parts`` by an ``Int8Linear`` (freeing its float weights).

    Returns how many were converted. A layer wrapped by PEFT (a LoRA adapter on a prefix layer) is refused before
    anything is converted: its adapter would be quantised apart from its base layer.
    """
    for part_name, part in parts.items():
        wrapped = [name for name, child in part.named_modules() if hasattr(child, "base_layer")]
        if wrapped:
            raise ValueError(
                f"pi05_int8_prefix cannot convert PEFT-wrapped prefix layers ({part_name}.{wrapped[0]}, ...): merge "
                "the adapters into the weights first (peft's merge_and_unload(), then save and reload), or leave "
                "pi05_int8_prefix off."
            )
    targets = [
        (parent, name, child)
        for part in parts.values()
        for parent in part.modules()
        for name, child in parent.named_children()
        if type(child) in (nn.Linear, PackedLinear)
    ]
    count = len(targets)
    while targets:  # one layer at a time, so each float weight is freed before the next is converted
        parent, name, child = targets.pop()
        setattr(parent, name, Int8Linear(child))
        del child
    return count
