"""Exact shortcuts for pi0.5's sampling passes: the same numbers as LeRobot's path, less memory traffic.

- ``ReadOnlyPrefixCache``: the prefix KV cache as one expert pass sees it. pi0.5 copies the whole cache before each
  denoise step (``clone_past_key_values``, and the copy into a new ``DynamicCache`` copies again) because the
  attention layers append the suffix keys/values to it. This view returns ``cat(prefix, suffix)`` to each layer
  without storing anything, so the context's cache is never written and never copied.
- ``ConditioningLinear``: the ``dense`` projection of each AdaRMS norm of the action expert (time conditioning ->
  scale, shift, gate). The expert has 37 of them (two per layer and the final norm), kept in float32 even in bf16
  mode: at batch 1 they are more bytes per denoise step than the rest of the expert. Their input depends only on
  (t, d), which a sampler repeats from chunk to chunk (its fixed time grid), so inside ``reuse_conditioning`` each
  one keeps its output per input value and returns it when the same value comes again.

Both are switches (``pi05_read_only_prefix_cache``, ``pi05_reuse_time_conditioning``); the parameter names and
shapes are unchanged, so checkpoints load as before.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator
from contextlib import contextmanager

import torch
from lerobot.policies.pi_gemma import PiGemmaRMSNorm
from torch import Tensor, nn
from transformers.cache_utils import DynamicCache

# Conditioning values kept per projection: a sampler's grid (flow NFE 10 uses 10, cf and shortcut 2) with room.
MAX_REMEMBERED = 16


class ReadOnlyPrefixCache(DynamicCache):
    """A view of a prefix ``DynamicCache`` whose ``update`` returns prefix + new keys/values and stores nothing."""

    def __init__(self, prefix: DynamicCache) -> None:  # shares the prefix's layers, copies nothing
        self.__dict__.update(prefix.__dict__)

    def update(
        self, key_states: Tensor, value_states: Tensor, layer_idx: int, cache_kwargs: dict | None = None
    ) -> tuple[Tensor, Tensor]:
        layer = self.layers[layer_idx]
        return torch.cat([layer.keys, key_states], dim=-2), torch.cat([layer.values, value_states], dim=-2)


class ConditioningLinear(nn.Linear):
    """``nn.Linear`` that, while ``key`` is set and no gradient is recorded, reuses its output per input value.

    The kept outputs are dropped when the weights change (an optimizer step or ``load_state_dict`` bumps their
    version counters), so a stale output is never returned.
    """

    key: Hashable | None = None

    def forward(self, cond: Tensor) -> Tensor:
        if self.key is None or torch.is_grad_enabled():
            return super().forward(cond)
        weights = tuple((p.data_ptr(), p._version) for p in (self.weight, self.bias) if p is not None)
        memo = self.__dict__.setdefault("_memo", {})
        if self.__dict__.get("_memo_weights") != weights:
            memo.clear()
            self._memo_weights = weights
        out = memo.get(self.key)
        if out is None:
            if len(memo) >= MAX_REMEMBERED:
                memo.pop(next(iter(memo)))
            out = memo[self.key] = super().forward(cond)
        return out

    def forget(self) -> None:
        """Drop the kept outputs (for example before freeing memory)."""
        self.__dict__.pop("_memo", None)


def install_conditioning_linears(model: nn.Module) -> list[ConditioningLinear]:
    """Turn the ``dense`` of every AdaRMS norm under ``model`` into a ``ConditioningLinear`` (same parameters)."""
    installed = []
    for norm in model.modules():
        if isinstance(norm, PiGemmaRMSNorm) and isinstance(norm.dense, nn.Linear):
            if not isinstance(norm.dense, ConditioningLinear):
                norm.dense.__class__ = ConditioningLinear
            installed.append(norm.dense)
    return installed


def conditioning_key(cond: Tensor) -> Hashable:
    """Return the exact value of a conditioning tensor as a dict key (dtype, shape, device and bytes)."""
    raw = cond.detach().contiguous().view(torch.uint8).cpu().numpy().tobytes()
    return (str(cond.dtype), tuple(cond.shape), str(cond.device), raw)


@contextmanager
def reuse_conditioning(linears: list[ConditioningLinear], cond: Tensor) -> Iterator[None]:
    """Within the block, ``linears`` reuse their outputs for ``cond`` (computed on first use)."""
    key = conditioning_key(cond)
    for linear in linears:
        linear.key = key
    try:
        yield
    finally:
        for linear in linears:
            linear.key = None
