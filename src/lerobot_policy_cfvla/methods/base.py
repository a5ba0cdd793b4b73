"""The contract between a method (objective + sampler) and a backbone.

A method never sees a backbone: it receives ``predict(x, t) -> Prediction``, a closure over the observation
context that the backbone computed once. Shapes: ``x`` (B, H, A), ``t`` (B,), velocity / log_var (B, H, A).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor


@dataclass
class Prediction:
    """Output of one action-expert evaluation at (context, x, t)."""

    velocity: Tensor  # (B, H, A)
    log_var: Tensor | None = None  # (B, H, A), only for experts with a variance head


Predictor = Callable[[Tensor, Tensor], Prediction]


@dataclass
class LossOutput:
    """Per-sample training loss and the scalar terms to log."""

    per_sample: Tensor  # (B,)
    logs: dict[str, float]


class Method(Protocol):
    """A training objective and its sampler over any ``Predictor``."""

    def loss(
        self, predict: Predictor, actions: Tensor, noise: Tensor, mask: Tensor, phase: int
    ) -> LossOutput:
        """Training loss for target ``actions`` (B, H, A), ``noise`` (B, H, A) and a 0/1 ``mask`` (B, H, A)."""
        ...

    def sample(self, predict: Predictor, noise: Tensor, phase: int) -> Tensor:
        """Sample an action chunk (B, H, A) from ``noise`` (B, H, A)."""
        ...

    def num_evaluations(self, phase: int) -> int:
        """Expert evaluations per chunk (NFE)."""
        ...


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` (B, H, A) over the entries where ``mask`` is 1, per sample -> (B,)."""
    mask = mask.to(values.dtype)
    return (values * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1.0)


def full_time(x: Tensor, value: float) -> Tensor:
    """Return a (B,) float32 time tensor filled with ``value`` on x's device."""
    return torch.full((x.shape[0],), value, dtype=torch.float32, device=x.device)
