"""An exponential moving average (EMA) of the trained weights, for sampling (``ema_decay``).

After every optimizer step ``n`` (counted from 0) each tracked weight's average moves towards it:
``w_ema <- b_n w_ema + (1 - b_n) w`` with ``b_n = min(ema_decay, n / (n + 10))``, so the first step copies the
weights and the average's horizon grows to ``1 / (1 - ema_decay)`` steps (the warm-up keeps the average from
being dominated by the initialisation). The averages are buffers of the policy, saved in ``model.safetensors``
beside the trained weights, so a resumed run continues them.

Sampling uses the average: the policy swaps it into its weights while in evaluation mode and swaps the trained
weights back for training and saving. The swap exchanges tensor storage (no copy), so it costs nothing per call.
An update counts as a write to each weight it averages (its version counter moves), so what is kept per weight
version is remade at the next swap.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn
from torch.autograd.graph import increment_version
from torch.distributed.tensor import DTensor

WARMUP_STEPS = 10  # b_n = n / (n + WARMUP_STEPS)


def _key(name: str) -> str:
    """Buffer name of a weight's average (buffer names cannot hold dots)."""
    return name.replace(".", "__")


class WeightAverage(nn.Module):
    """EMA shadows of ``module``'s trainable parameters (by name), and whether they are swapped in now."""

    def __init__(self, module: nn.Module, decay: float) -> None:
        super().__init__()
        self.decay = decay
        self.names = [name for name, p in module.named_parameters() if p.requires_grad]
        not_float32 = [name for name in self.names if module.get_parameter(name).dtype != torch.float32]
        if not_float32:
            raise ValueError(
                f"ema_decay needs float32 trained weights, but {len(not_float32)} are not (e.g. {not_float32[0]}: "
                f"{module.get_parameter(not_float32[0]).dtype}); an average kept in low precision rounds its small "
                "updates away and stops moving. Train with float32 weights (for pi05: --policy.pi05_dtype=float32, "
                "which also computes in float32, as lerobot-train takes pi05's mixed precision from pi05_dtype; "
                "lite may add --policy.use_amp=true), or unset ema_decay."
            )
        for name in self.names:
            self.register_buffer(_key(name), module.get_parameter(name).detach().clone())
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        self.swapped = False  # whether the module's parameters hold the averages now

    def _pairs(self, module: nn.Module) -> Iterator[tuple[nn.Parameter, str]]:
        for name in self.names:
            yield module.get_parameter(name), _key(name)

    @property
    def ready(self) -> bool:
        """Whether any update has been averaged (before that, the shadows are only the initial weights)."""
        return bool(self.updates.item())

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        """``w_ema <- b_n w_ema + (1 - b_n) w`` for every tracked weight, ``b_n = min(decay, n / (n + 10))``."""
        if self.swapped:
            raise RuntimeError(
                "The EMA is swapped into the weights: switch the policy to training mode first."
            )
        n = int(self.updates.item())
        keep = min(self.decay, n / (n + WARMUP_STEPS))
        params, shadows = zip(
            *((p.detach(), self._buffers[key]) for p, key in self._pairs(module)), strict=True
        )
        if any(isinstance(p, DTensor) or p.shape != s.shape for p, s in zip(params, shadows, strict=True)):
            raise NotImplementedError(
                "ema_decay does not support sharded (FSDP) training: its averages are whole copies of the weights, "
                "and these weights are sharded. Unset ema_decay for an FSDP run, or train with DDP."
            )
        torch._foreach_lerp_(list(shadows), list(params), 1.0 - keep)
        # The averages changed in place, out of their parameters, and a swap's ``.data =`` keeps each parameter's
        # own version counter: without this the next swap would bring them back at the same address and version,
        # and what is kept per weight version (the pi05 AdaRMS memo) would be reused stale. Bumped here, after the
        # optimizer step, not in ``swap``: a swap inside a forward (shortcut_ema_targets) must leave the versions
        # that backward checks alone.
        increment_version(list(params))
        self.updates += 1

    def swap(self, module: nn.Module) -> None:
        """Exchange the module's weights and their averages (storage only; nothing is copied)."""
        for param, key in self._pairs(module):
            shadow = self._buffers[key]
            self._buffers[key], param.data = param.data, shadow
        self.swapped = not self.swapped
        torch.clear_autocast_cache()  # autocast keeps casts per parameter object: they hold the other weights

    def use_average(self, module: nn.Module, on: bool) -> None:
        """Put the averages (``on``) or the trained weights into ``module``; the averages only once ``ready``."""
        if on != self.swapped and (self.ready or not on):
            self.swap(module)

    @contextlib.contextmanager
    def holding(self, module: nn.Module, average: bool) -> Iterator[None]:
        """Hold the averages (``average``) or the trained weights in ``module`` for the block, then restore."""
        was = self.swapped
        self.use_average(module, average)
        try:
            yield
        finally:
            self.use_average(module, was)

    def trained_weights(self, module: nn.Module) -> contextlib.AbstractContextManager[None]:
        """Hold the trained weights in ``module`` for the block (saving, loading), then restore the state."""
        return self.holding(module, average=False)


__all__ = ["WARMUP_STEPS", "WeightAverage"]
