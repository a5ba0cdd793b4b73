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

- ``drop_padding_columns``: the prefix without the columns that are padding in every row. pi0.5's tokenizer pads
  every prompt to ``tokenizer_max_length`` (200), and LeRobot's prefix pass runs SigLIP's tokens and all 200 prompt
  positions through Gemma-2B whatever the prompt's length; padded positions are masked out of every attention, and
  position ids count real tokens only, so dropping them changes no real token's result (up to float rounding).

All are switches (``pi05_read_only_prefix_cache``, ``pi05_reuse_time_conditioning``, ``pi05_drop_prefix_padding``);
the parameter names and shapes are unchanged, so checkpoints load as before.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch
from lerobot.policies.pi_gemma import PiGemmaRMSNorm
from torch import Tensor, nn
from transformers.cache_utils import DynamicCache, DynamicLayer

# Conditioning values kept per projection: a sampler's grid (flow NFE 10 uses 10, cf and shortcut 2) with room.
MAX_REMEMBERED = 16
# The conditioning value of the expert pass running in this thread / task (None: compute every projection).
_CURRENT_KEY: ContextVar[Hashable | None] = ContextVar("cfvla_conditioning_key", default=None)


def drop_padding_columns(embs: Tensor, pad_masks: Tensor, att_masks: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Drop the prefix columns that are padding in every row: ``embs`` (B, L, D), both masks (B, L).

    Exact: a padded key is masked out of every query's attention (its softmax weight is exactly 0), padded queries
    feed nothing that is kept, and ``position_ids = cumsum(pad_masks) - 1`` is unchanged for the real tokens. Only
    columns whose autoregressive mark is 0 are dropped (a 1 would start a new attention block for what follows).
    The shapes depend on the masks, so this reads them on the host once (one sync on a GPU).
    """
    keep = (pad_masks.any(dim=0) | att_masks.any(dim=0)).nonzero().squeeze(1)
    if keep.numel() == pad_masks.shape[1]:
        return embs, pad_masks, att_masks
    return embs.index_select(1, keep), pad_masks.index_select(1, keep), att_masks.index_select(1, keep)


class ReadOnlyPrefixCache(DynamicCache):
    """A view of a prefix ``DynamicCache`` whose ``update`` returns prefix + new keys/values and stores nothing."""

    def __init__(self, prefix: DynamicCache) -> None:  # shares the prefix's layers, copies nothing
        self.__dict__.update(prefix.__dict__)

    @staticmethod
    def supports(prefix) -> bool:
        """Whether ``prefix`` is a plain ``DynamicCache`` of full-attention layers.

        Sliding-window, offloaded or quantised layers update differently, so they keep LeRobot's copy.
        """
        return (
            type(prefix) is DynamicCache
            and not getattr(prefix, "offloading", False)
            and all(type(layer) is DynamicLayer for layer in prefix.layers)
        )

    def update(
        self, key_states: Tensor, value_states: Tensor, layer_idx: int, cache_kwargs: dict | None = None
    ) -> tuple[Tensor, Tensor]:
        layer = self.layers[layer_idx]
        return torch.cat([layer.keys, key_states], dim=-2), torch.cat([layer.values, value_states], dim=-2)


def weights_key(*tensors: Tensor | None) -> tuple[tuple[int, int, torch.dtype], ...] | None:
    """Return what a result kept from ``tensors`` is checked against before reuse.

    That is each tensor's address, version counter and dtype (``None`` entries skipped), or None for tensors made
    under ``torch.inference_mode()``, which have no version counter: keep nothing computed from them.
    """
    try:
        return tuple((t.data_ptr(), t._version, t.dtype) for t in tensors if t is not None)
    except RuntimeError:
        return None


class ForgetsOnChange(nn.Module):
    """A module that keeps what it computed from its weights, and drops it (``forget``) when they could change.

    That is on any ``_apply`` (device or dtype moves) and ``load_state_dict``. Not on ``train()`` / ``eval()``, which
    change no weight (LeRobot's ``PI05Policy.predict_action_chunk`` calls ``eval()`` on every chunk); a subclass
    checks the weights' storage and version itself before it reuses anything.
    """

    def forget(self) -> None:
        raise NotImplementedError

    def _apply(self, fn, recurse: bool = True):
        self.forget()
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, *args, **kwargs) -> None:
        self.forget()
        super()._load_from_state_dict(*args, **kwargs)


class ConditioningLinear(ForgetsOnChange, nn.Linear):
    """``nn.Linear`` that, inside ``reuse_conditioning`` and with no gradient recorded, reuses its output per input.

    The kept outputs are dropped whenever they could be stale: when the weights' storage or version counter
    changes (an optimizer step, ``load_state_dict``, ``.to()``, an EMA swap) and on any ``_apply`` (device or dtype
    moves); a mode flip keeps them (it changes no weight). Writes through ``.data`` bypass version counters: after
    editing the weights that way, call ``forget_conditioning(model)`` (``CFVLAPolicy.reset()`` does).
    """

    def forward(self, cond: Tensor) -> Tensor:
        if torch.compiler.is_compiling():  # a compiled pass (pi05_compile_sampler) never reuses
            return super().forward(cond)
        key = _CURRENT_KEY.get()
        if key is None or torch.is_grad_enabled() or self.__dict__.get("_wrapped"):
            return super().forward(cond)
        key = (key, torch.is_autocast_enabled(cond.device.type), torch.get_autocast_dtype(cond.device.type))
        weights = weights_key(self.weight, self.bias)
        if weights is None:  # made under torch.inference_mode(): never reuse
            return super().forward(cond)
        memo = self.__dict__.setdefault("_memo", {})
        if self.__dict__.get("_memo_weights") != weights:
            memo.clear()
            self._memo_weights = weights
            # the weights stay referenced while the memo is kept, so their addresses cannot be reused by new ones
            self._memo_source = tuple(p.detach() for p in (self.weight, self.bias) if p is not None)
        out = memo.get(key)
        if out is None:
            if len(memo) >= MAX_REMEMBERED:
                memo.pop(next(iter(memo)))
            out = memo[key] = super().forward(cond)
        return out

    def forget(self) -> None:
        """Drop the kept outputs."""
        for name in ("_memo", "_memo_weights", "_memo_source"):
            self.__dict__.pop(name, None)


def install_conditioning_linears(model: nn.Module) -> list[tuple[PiGemmaRMSNorm, ConditioningLinear]]:
    """Turn the ``dense`` of every AdaRMS norm under ``model`` into a ``ConditioningLinear``; return the pairs.

    The parameters (and so the state-dict keys) stay the same objects.
    """
    installed = []
    for norm in model.modules():
        if isinstance(norm, PiGemmaRMSNorm) and isinstance(norm.dense, nn.Linear):
            if not isinstance(norm.dense, ConditioningLinear):
                norm.dense.__class__ = ConditioningLinear
            installed.append((norm, norm.dense))
    return installed


def forget_conditioning(model: nn.Module) -> None:
    """Drop every kept AdaRMS projection under ``model``."""
    for module in model.modules():
        if isinstance(module, ConditioningLinear):
            module.forget()


def conditioning_key(cond: Tensor) -> Hashable | None:
    """Return the exact value of a conditioning tensor as a dict key, or None when there is nothing to reuse.

    Only a batch whose rows all have the same conditioning (a sampler's shared time grid) gets a key.
    """
    if cond.shape[0] > 1 and not bool((cond == cond[:1]).all()):
        return None  # per-row times (a teacher's targets, RTC-like uses): each value is seen once
    raw = cond.detach().contiguous().view(torch.uint8).cpu().numpy().tobytes()
    return (str(cond.dtype), tuple(cond.shape), str(cond.device), raw)


@contextmanager
def reuse_conditioning(
    installed: list[tuple[PiGemmaRMSNorm, ConditioningLinear]], cond: Tensor
) -> Iterator[None]:
    """Within the block, the installed projections reuse their outputs for ``cond`` (computed on first use).

    A projection that is no longer its norm's ``dense`` (wrapped by PEFT, say) forgets what it kept and keeps
    nothing while wrapped (a merge writes its weights through ``.data``).
    """
    for norm, linear in installed:
        linear._wrapped = norm.dense is not linear
        if linear._wrapped:
            linear.forget()
    token = _CURRENT_KEY.set(conditioning_key(cond))
    try:
        yield
    finally:
        _CURRENT_KEY.reset(token)
