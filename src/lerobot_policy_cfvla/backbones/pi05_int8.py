"""Dynamic int8 for pi0.5's prefix on a CPU (``pi05_int8_prefix``): approximate, and inference only.

At full size on a CPU the prefix (SigLIP, the projector and the Gemma-2B pass over the prompt) is most of a chunk's
time, and nearly all of it is in linear layers (~1.8 TFLOP against ~31 GFLOP of attention at 456 tokens).
``Int8Linear`` runs such a layer with int8 weights (symmetric, one scale per output channel) and activations
quantised on every call (one scale and zero point per tensor, the 7-bit range PyTorch's x86 / fbgemm dynamic
quantisation asks for on CPUs without VNNI), through PyTorch's ``quantized::linear_dynamic`` kernel: int8 products,
int32 sums, float output.

Inference only, by construction: converting a layer drops its float weights (the int8 copy is a quarter of their
size, so memory falls too), so a converted model refuses to train and to be saved; reload the checkpoint for either.
The action expert (every sampler pass) stays in float.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

# PyTorch's default for dynamic quantisation on x86: activations in 7 bits, so int8 x uint8 pair sums cannot
# saturate the 16-bit intermediates of AVX2 kernels.
REDUCE_RANGE = True

INFERENCE_ONLY = (
    "the pi05 prefix was converted to int8 for inference (pi05_int8_prefix=true), which drops its float weights: "
    "it cannot {what}. Reload the checkpoint without --policy.pi05_int8_prefix=true to train or save it."
)


class Int8Linear(nn.Module):
    """An ``nn.Linear`` computed with int8 weights and per-call int8 activations (CPU). Holds no parameters.

    ``weight`` is a meta tensor of the float layer's shape and dtype, so code that reads ``layer.weight.dtype``
    (LeRobot's pi0.5 does, to pick bf16 or fp32) sees what it saw before; any arithmetic on it fails loudly.
    """

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        if linear.weight.device.type != "cpu":
            raise ValueError(
                f"pi05_int8_prefix runs on a CPU only (PyTorch's int8 kernels), but the weights are on "
                f"{linear.weight.device}: pass --policy.device=cpu or leave pi05_int8_prefix off."
            )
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
        return torch.empty(self.out_features, self.in_features, dtype=self.float_dtype, device="meta")

    def forward(self, x: Tensor) -> Tensor:
        out = torch.ops.quantized.linear_dynamic(x.float(), self._packed, REDUCE_RANGE)
        return out.to(x.dtype)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, int8 (dynamic)"

    def _save_to_state_dict(self, destination, prefix, keep_vars) -> None:
        raise RuntimeError(INFERENCE_ONLY.format(what="be saved (state_dict)"))

    def _apply(self, fn, recurse: bool = True):
        probe = fn(torch.zeros(()))  # what .to() / .cuda() / .half() would do to a float CPU tensor
        if probe.device.type != "cpu":
            raise RuntimeError(
                f"an int8 pi05 prefix (pi05_int8_prefix=true) runs on the CPU only; it cannot move to "
                f"{probe.device}. Reload the checkpoint without pi05_int8_prefix to use that device."
            )
        if probe.is_floating_point():
            self.float_dtype = probe.dtype
        return self


def quantize_linears(module: nn.Module) -> int:
    """Replace every ``nn.Linear`` under ``module`` by an ``Int8Linear`` (its float weights are freed); return how many.

    A module wrapped by PEFT (a LoRA adapter on a prefix layer) is refused: its adapter would be quantised apart
    from its base layer, so merge the adapter first (``merge_and_unload``).
    """
    wrapped = [name for name, child in module.named_modules() if hasattr(child, "base_layer")]
    if wrapped:
        raise ValueError(
            f"pi05_int8_prefix cannot convert PEFT-wrapped prefix layers ({wrapped[0]}, ...): merge the adapters "
            "into the weights first, or leave pi05_int8_prefix off."
        )
    targets = [
        (parent, name, child)
        for parent in module.modules()
        for name, child in parent.named_children()
        if type(child) is nn.Linear
    ]
    count = len(targets)
    while targets:  # one layer at a time, so each float weight is freed before the next is converted
        parent, name, child = targets.pop()
        setattr(parent, name, Int8Linear(child))
        del child
    return count
