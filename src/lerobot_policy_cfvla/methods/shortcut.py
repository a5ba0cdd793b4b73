"""Shortcut model (Frans et al. 2024, arXiv 2410.12557): a flow map learnt on the same expert, NFE K = 1, 2, 4, ...

The expert is conditioned on a step size d as well as the time t: ``s(x_t, t, d)`` is the velocity to use for
one Euler step of size d, ``x_{t-d} = x_t - d s``. At the smallest step ``d_min = 1 / grid`` it is trained by
flow matching (pi0.5's Beta time sampling), so it is a flow model there; on a share of each batch it is
trained to take larger steps whose endpoints follow the flow's ODE, so that a few steps land on the data
distribution's modes instead of averaging them. Two sources for the flow-map target of a step d at
``(x_t, t)`` with ``x_t = t eps + (1 - t) a`` and t on the grid of multiples of d:

* ``consistency`` (self-consistency, Frans et al.): two no-grad steps of d/2,
  ``s_tgt = (s(x_t, t, d/2) + s(x', t - d/2, d/2)) / 2`` with ``x' = x_t - (d/2) s(x_t, t, d/2)``;
* ``distill``: the teacher's ODE integrated over [t - d, t] by N no-grad Euler steps of d/N,
  ``s_tgt = (x_t - Phi(x_t, t -> t - d)) / d``; the teacher is a frozen flow model (a ``method=flow`` or pi0.5
  checkpoint) or the network's own smallest-step prediction ``s(., ., d_min)``.

Sampling with K steps: d = 1/K, ``x <- x - d s(x, t, d)`` for t = 1, 1 - d, ..., d. NFE = K.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from lerobot.policies.common.flow_matching import euler_integrate, sample_time_beta
from torch import Tensor

from .base import Expert, ExpertFactory, ExpertSpec, LossOutput, TeacherFactory, masked_mean

SHORTCUT_TARGETS = ("distill", "consistency")


@dataclass
class ShortcutSettings:
    """Every shortcut switch (the config fields of the same names; see the README)."""

    # K: Euler steps of size 1/K at sampling (a power of two <= shortcut_grid); None: shortcut_map_nfe, else 2
    num_inference_steps: int | None = None
    shortcut_targets: str = "distill"  # "distill" (teacher ODE) or "consistency" (two half steps)
    shortcut_map_fraction: float = 0.5  # share of each batch trained on flow-map targets (the rest: flow)
    shortcut_grid: int = 8  # d_min = 1 / grid; flow-map steps d = 2/grid, 4/grid, ..., 1 (powers of two)
    shortcut_map_nfe: int | None = (
        None  # K: flow-map rows only at d = 1/K (the steps NFE K takes); None: every d
    )
    shortcut_teacher_path: str | None = None  # distill: frozen flow checkpoint; None = own d_min prediction
    shortcut_teacher_steps: int = 8  # distill: Euler steps of the teacher per flow-map target
    shortcut_ema_targets: bool = False  # own targets (consistency, distill, no teacher) from the EMA
    flow_time_beta_alpha: float = 1.5  # flow-matching part: t = Beta(alpha, beta) * 0.999 + 0.001 (pi0.5)
    flow_time_beta_beta: float = 1.0

    def __post_init__(self) -> None:
        if self.num_inference_steps is None:
            self.num_inference_steps = self.shortcut_map_nfe or 2


def step_sizes(settings: ShortcutSettings) -> list[float]:
    """List the flow-map step sizes trained: 1, 1/2, ..., 2/grid (powers of two); only 1/K with map_nfe K."""
    if settings.shortcut_map_nfe is not None:
        return [1.0 / settings.shortcut_map_nfe]
    levels = round(math.log2(settings.shortcut_grid))
    return [2.0**-k for k in range(levels)]


def sample_map_steps(n: int, settings: ShortcutSettings, device: torch.device) -> tuple[Tensor, Tensor]:
    """Step sizes d (equal share per level) and times t uniform on the grid {d, 2d, ..., 1}: both (n,)."""
    levels = torch.tensor(step_sizes(settings), device=device)
    d = levels[torch.randint(len(levels), (n,), device=device)]
    multiples = torch.floor(torch.rand(n, device=device) / d).clamp_max(1.0 / d - 1.0) + 1.0  # 1 .. 1/d
    return d, multiples * d


def map_rows_count(batch: int, fraction: float, device: torch.device) -> int:
    """Rows of a batch on flow-map targets: ``floor(batch * fraction)`` plus one with the remainder's probability.

    So the expected share is exactly ``fraction`` at any batch size (batch 1 at 0.5: every other step on average).
    """
    whole = int(batch * fraction)
    extra = bool(torch.rand((), device=device) < batch * fraction - whole)
    return min(batch, whole + int(extra))


def consistency_target(expert: Expert, x_t: Tensor, t: Tensor, d: Tensor) -> Tensor:
    """``(s(x_t, t, d/2) + s(x', t - d/2, d/2)) / 2`` with ``x' = x_t - (d/2) s(x_t, t, d/2)`` (no grad)."""
    with torch.no_grad():
        half = d / 2
        first = expert(x_t, t, half).velocity
        x_mid = x_t - half[:, None, None] * first
        second = expert(x_mid, t - half, half).velocity
        return (first + second) / 2


def distillation_target(
    velocity: Callable[[Tensor, Tensor], Tensor], x_t: Tensor, t: Tensor, d: Tensor, steps: int
) -> Tensor:
    """``(x_t - Phi(x_t, t -> t - d)) / d`` with Phi = ``steps`` Euler steps of the teacher velocity (no grad)."""
    with torch.no_grad():
        h = d / steps
        x = x_t
        for i in range(steps):
            x = x - h[:, None, None] * velocity(x, t - i * h)
        return (x_t - x) / d[:, None, None]


def flow_map_loss(prediction: Tensor, target: Tensor) -> Tensor:
    """Flow-map term ``|s(x_t, t, d) - sg(s_tgt)|^2`` (elementwise, (B, H, A))."""
    return (prediction - target.detach()).pow(2)


class ShortcutMethod:
    """Flow matching at d_min plus flow-map targets for larger steps; K-step Euler sampling with d = 1/K."""

    spec = ExpertSpec(step_size_input=True)

    def __init__(self, settings: ShortcutSettings) -> None:
        self.s = settings
        self.needs_teacher = (
            settings.shortcut_targets == "distill" and settings.shortcut_teacher_path is not None
        )
        # the targets come from the network itself, through the given average of its weights (Frans et al.)
        self.needs_average = settings.shortcut_ema_targets and not self.needs_teacher

    @property
    def min_step(self) -> float:
        return 1.0 / self.s.shortcut_grid

    def _flow_time(self, n: int, device: torch.device) -> Tensor:
        alpha, beta = self.s.flow_time_beta_alpha, self.s.flow_time_beta_beta
        return sample_time_beta(n, device, alpha=alpha, beta=beta, scale=0.999, offset=0.001)

    def _targets(
        self,
        expert: Expert,
        x_t: Tensor,
        t: Tensor,
        d: Tensor,
        rows: Tensor,
        teacher: TeacherFactory | None,
        average: ExpertFactory | None,
    ) -> Tensor:
        """Flow-map targets for the rows ``rows`` of the batch (their contexts only)."""
        own = _rows(expert, rows) if average is None else average(rows)
        if self.s.shortcut_targets == "consistency":
            return consistency_target(own, x_t, t, d)
        if self.needs_teacher:
            if teacher is None:
                raise RuntimeError(
                    "shortcut_targets=distill with a teacher checkpoint needs a teacher expert."
                )
            frozen = teacher(rows)

            def velocity(x: Tensor, time: Tensor) -> Tensor:
                return frozen(x, time).velocity
        else:
            d_min = torch.full_like(t, self.min_step)

            def velocity(x: Tensor, time: Tensor) -> Tensor:
                return own(x, time, d_min).velocity

        return distillation_target(velocity, x_t, t, d, self.s.shortcut_teacher_steps)

    def loss(
        self,
        expert: Expert,
        actions: Tensor,
        noise: Tensor,
        mask: Tensor,
        step: int = 0,
        teacher: TeacherFactory | None = None,
        average: ExpertFactory | None = None,
    ) -> LossOutput:
        """``|s(x_t, t, d_min) - (eps - a)|^2`` on the flow rows, ``|s(x_t, t, d) - sg(s_tgt)|^2`` on the map rows.

        One gradient pass of the expert over the whole batch (each row at its own t and d); the flow-map
        targets cost 2 (consistency) or N (distill) no-grad passes over the map rows only. ``average`` (rows ->
        the network with its EMA weights on them) computes the targets the network makes itself, when given.
        """
        batch, device = actions.shape[0], actions.device
        num_map = map_rows_count(batch, self.s.shortcut_map_fraction, device)
        time = self._flow_time(batch, device)
        d = torch.full_like(time, self.min_step)
        target = noise - actions  # flow-matching target
        map_rows = torch.randperm(batch, device=device)[:num_map]
        if num_map:
            map_d, map_t = sample_map_steps(num_map, self.s, device)
            time, d = time.index_copy(0, map_rows, map_t), d.index_copy(0, map_rows, map_d)
        x_t = time[:, None, None] * noise + (1.0 - time[:, None, None]) * actions
        if num_map:
            with torch.no_grad():  # the targets, and the context rows they are computed on, carry no gradient
                map_target = self._targets(expert, x_t[map_rows], map_t, map_d, map_rows, teacher, average)
            target = target.index_copy(0, map_rows, map_target)
        per_element = flow_map_loss(expert(x_t, time, d).velocity, target)
        per_sample = masked_mean(per_element, mask)
        is_map = torch.zeros(batch, dtype=torch.bool, device=device)
        is_map[map_rows] = True
        logs = {"map_rows": float(num_map)}
        if num_map < batch:
            logs["loss_flow"] = per_sample[~is_map].mean().item()
        if num_map:  # logged only when the batch had flow-map rows (never a 0 that looks like a perfect loss)
            logs["loss_map"] = per_sample[is_map].mean().item()
        return LossOutput(per_sample=per_sample, logs=logs)

    @torch.no_grad()
    def sample(self, expert: Expert, noise: Tensor, step: int = 0) -> Tensor:
        """K Euler steps of size d = 1/K: ``x <- x - d s(x, t, d)`` for t = 1, 1 - d, ..., d."""
        k = self.s.num_inference_steps
        d = torch.full((noise.shape[0],), 1.0 / k, dtype=torch.float32, device=noise.device)
        return euler_integrate(lambda x, t: expert(x, t, d).velocity, noise, k)

    def num_evaluations(self, step: int = 0) -> int:
        return self.s.num_inference_steps

    def stage(self, step: int) -> str | None:
        return None


def _rows(expert: Expert, rows: Tensor) -> Expert:
    """Restrict the expert to ``rows`` of its batch."""
    if not hasattr(expert, "rows"):
        raise TypeError(
            "method=shortcut needs an expert that can select rows of its batch (expert.rows(index))."
        )
    return expert.rows(rows)  # type: ignore[union-attr]


__all__ = ["SHORTCUT_TARGETS", "ShortcutMethod", "ShortcutSettings"]
