"""MIP two-step baseline (release-style VLA variant): deterministic, MSE only, NFE 2.

Training: each sample is supervised either at t=1 on x=0 (target -a) or at t=t_m on
``x = t_m eps + (1 - t_m) a`` (target eps - a), with probability 1/2 each.
Sampling: ``x = 0 -> x - (1 - t_m) pi_u(o, x, 1) -> x - t_m pi_u(o, x, t_m)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .base import Expert, ExpertSpec, LossOutput, TeacherFactory, full_time, masked_mean


@dataclass
class MIPSettings:
    """MIP switches."""

    mip_fine_time: float = 0.1  # t_m


class MIPMethod:
    """MIP: one regression step from zeros at t=1, one flow step at t_m."""

    spec = ExpertSpec()
    needs_teacher = False
    needs_average = False

    def __init__(self, settings: MIPSettings) -> None:
        self.s = settings

    def loss(
        self,
        predict: Expert,
        actions: Tensor,
        noise: Tensor,
        mask: Tensor,
        step: int = 0,
        teacher: TeacherFactory | None = None,
    ) -> LossOutput:
        """``|pi_u(o, x, t) - (eps' - a)|^2`` with (x, t, eps') = (0, 1, 0) or (t_m eps + (1-t_m) a, t_m, eps)."""
        t_m = self.s.mip_fine_time
        coarse = torch.rand(actions.shape[0], device=actions.device) < 0.5  # (B,)
        time = torch.where(coarse, 1.0, t_m).to(torch.float32)
        eps = torch.where(coarse[:, None, None], torch.zeros_like(noise), noise)
        t = time[:, None, None]
        x = torch.where(coarse[:, None, None], torch.zeros_like(noise), t * eps + (1.0 - t) * actions)
        loss = masked_mean((predict(x, time).velocity - (eps - actions)).pow(2), mask)
        return LossOutput(per_sample=loss, logs={"loss_mip": loss.mean().item()})

    @torch.no_grad()
    def sample(self, predict: Expert, noise: Tensor, step: int = 0) -> Tensor:
        t_m = self.s.mip_fine_time
        x = torch.zeros_like(noise)
        x = x - (1.0 - t_m) * predict(x, full_time(x, 1.0)).velocity
        return x - t_m * predict(x, full_time(x, t_m)).velocity

    def num_evaluations(self, step: int = 0) -> int:
        return 2

    def stage(self, step: int) -> str | None:
        return None
