"""The contract between a method (objective + sampler) and a backbone.

A method never sees a backbone: it receives an ``Expert``, a callable ``expert(x, t, d=None) -> Prediction``
bound to the observation context that the backbone computed once. Shapes: ``x`` (B, H, A), ``t`` (B,),
``d`` (B,) step sizes or None, velocity / log_var (B, H, A). A method states what it needs from the expert
beyond the velocity in an ``ExpertSpec`` (a log-variance head, a step-size input); a backbone builds what the
spec asks for and nothing else, without knowing which method asked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor


@dataclass
class Prediction:
    """Output of one action-expert evaluation at (context, x, t[, d])."""

    velocity: Tensor  # (B, H, A)
    log_var: Tensor | None = None  # (B, H, A), only for experts with a variance head


@dataclass(frozen=True)
class ExpertSpec:
    """What a method needs from the action expert besides the velocity output."""

    log_var_init: float | None = None  # a log-variance head whose output starts at this value (None: no head)
    step_size_input: bool = False  # the expert is conditioned on a step size d (zero-initialised embedding)


class Expert(Protocol):
    """An action expert bound to one batch of observation contexts."""

    def __call__(self, x: Tensor, t: Tensor, d: Tensor | None = None) -> Prediction: ...


class SubsetExpert(Expert, Protocol):
    """An expert that can be restricted to some rows of its batch (their contexts are sliced, not re-encoded)."""

    def rows(self, index: Tensor) -> SubsetExpert: ...


# Kept for readers of older code: a predictor is an expert.
Predictor = Expert

# A function that returns an expert on the given rows (1-d index) of the training batch: a frozen teacher, or the
# network itself with the EMA of its weights.
ExpertFactory = Callable[[Tensor], Expert]
TeacherFactory = ExpertFactory


@dataclass
class LossOutput:
    """Per-sample training loss and the scalar terms to log."""

    per_sample: Tensor  # (B,)
    logs: dict[str, float]


class Method(Protocol):
    """A training objective and its sampler over any ``Expert``.

    ``step`` is the number of optimizer steps taken so far (a method with stages, such as CF's Phase I / II,
    reads its stage from it; the others ignore it). ``teacher`` is a frozen expert on the same observations,
    given to methods whose ``needs_teacher`` is true. A method whose ``needs_average`` is true also takes
    ``average=`` (once the EMA has averaged a step): rows -> the same network with the EMA of its weights on them.
    """

    spec: ExpertSpec
    needs_teacher: bool
    needs_average: bool

    def loss(
        self,
        expert: Expert,
        actions: Tensor,
        noise: Tensor,
        mask: Tensor,
        step: int,
        teacher: TeacherFactory | None = None,
    ) -> LossOutput:
        """Training loss for target ``actions`` (B, H, A), ``noise`` (B, H, A) and a 0/1 ``mask`` (B, H, A)."""
        ...

    def sample(self, expert: Expert, noise: Tensor, step: int) -> Tensor:
        """Sample an action chunk (B, H, A) from ``noise`` (B, H, A)."""
        ...

    def num_evaluations(self, step: int) -> int:
        """Expert evaluations per chunk (NFE)."""
        ...

    def stage(self, step: int) -> str | None:
        """Name the training stage at ``step`` (logged when it changes); None for single-stage methods."""
        ...


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` (B, H, A) over the entries where ``mask`` is 1, per sample -> (B,)."""
    mask = mask.to(values.dtype)
    return (values * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1.0)


def full_time(x: Tensor, value: float) -> Tensor:
    """Return a (B,) float32 time tensor filled with ``value`` on x's device."""
    return torch.full((x.shape[0],), value, dtype=torch.float32, device=x.device)
