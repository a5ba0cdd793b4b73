"""pi0.5-style flow matching: Beta time sampling for training, Euler integration from t=1 to 0 for sampling."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.policies.common.flow_matching import euler_integrate, sample_time_beta
from torch import Tensor

from .base import Expert, ExpertSpec, LossOutput, TeacherFactory, masked_mean


@dataclass
class RealTimeChunking:
    """LeRobot's RTC guidance inputs for one chunk (``processor`` None: plain Euler)."""

    processor: Any = None  # lerobot.policies.rtc.modeling_rtc.RTCProcessor
    enabled: bool = True  # False: the processor only tracks (debug), as LeRobot's pi05 with rtc enabled=false
    inference_delay: int | None = None
    prev_chunk_left_over: Tensor | None = None
    execution_horizon: int | None = None


@dataclass
class FlowSettings:
    """Flow-matching switches (pi0.5 defaults)."""

    num_inference_steps: int | None = None  # N Euler steps; None: 10 (pi0.5's)
    flow_time_beta_alpha: float = 1.5
    flow_time_beta_beta: float = 1.0

    def __post_init__(self) -> None:
        if self.num_inference_steps is None:
            self.num_inference_steps = 10


def flow_matching_loss(predict: Expert, actions: Tensor, noise: Tensor, time: Tensor) -> Tensor:
    """``|pi_u(o, x_t, t) - (eps - a)|^2`` with ``x_t = t eps + (1 - t) a`` (elementwise, (B, H, A))."""
    t = time[:, None, None]
    x_t = t * noise + (1.0 - t) * actions
    return (predict(x_t, time).velocity - (noise - actions)).pow(2)


class FlowMethod:
    """Flow matching with ``t = Beta(1.5, 1) * 0.999 + 0.001`` and N Euler steps (the pi0.5 baseline)."""

    spec = ExpertSpec()
    needs_teacher = False
    needs_average = False

    def __init__(self, settings: FlowSettings) -> None:
        self.s = settings

    def sample_time(self, batch_size: int, device: torch.device) -> Tensor:
        """pi0.5 training time: ``Beta(alpha, beta) * 0.999 + 0.001``, shape (B,)."""
        return sample_time_beta(
            batch_size,
            device,
            alpha=self.s.flow_time_beta_alpha,
            beta=self.s.flow_time_beta_beta,
            scale=0.999,
            offset=0.001,
        )

    def loss(
        self,
        predict: Expert,
        actions: Tensor,
        noise: Tensor,
        mask: Tensor,
        step: int = 0,
        teacher: TeacherFactory | None = None,
    ) -> LossOutput:
        time = self.sample_time(actions.shape[0], actions.device)
        loss = masked_mean(flow_matching_loss(predict, actions, noise, time), mask)
        return LossOutput(per_sample=loss, logs={"loss_flow": loss.mean().item()})

    @torch.no_grad()
    def sample(
        self, predict: Expert, noise: Tensor, step: int = 0, guidance: RealTimeChunking | None = None
    ) -> Tensor:
        """Euler: ``x <- x - (1/N) pi_u(o, x, t)`` for t = 1, 1 - 1/N, ..., 1/N.

        With ``guidance``, each velocity goes through LeRobot's RTC processor, which pulls the first
        ``inference_delay`` actions towards the previous chunk's unexecuted ones (Black et al., real-time chunking).
        """
        rtc = guidance or RealTimeChunking()
        return euler_integrate(
            lambda x, t: predict(x, t).velocity,
            noise,
            self.s.num_inference_steps,
            rtc_processor=rtc.processor,
            rtc_enabled=rtc.processor is not None and rtc.enabled,
            inference_delay=rtc.inference_delay,
            prev_chunk_left_over=rtc.prev_chunk_left_over,
            execution_horizon=rtc.execution_horizon,
        )

    def num_evaluations(self, step: int = 0) -> int:
        return self.s.num_inference_steps

    def stage(self, step: int) -> str | None:
        return None
