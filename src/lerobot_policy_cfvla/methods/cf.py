"""CF-VLA: coarse endpoint posterior at t=1, then one refinement at fixed t_f (NFE 2).

Notation (paper): a = target action chunk, eps1 = coarse input, u1 = eps1 - a (endpoint velocity),
q = N(mu, var) the coarse posterior, eps_tilde = eps1 - u_hat with u_hat ~ q (AP-guided initialisation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .base import Expert, ExpertSpec, LossOutput, Prediction, TeacherFactory, full_time, masked_mean
from .gaussian import gaussian_kl, reparameterized_sample


@dataclass
class CFSettings:
    """Every CF switch; see the README for what each one means and the paper/release values."""

    fine_time: float = 0.1  # t_f
    fine_step_size: float = 1.0  # a_hat = eps_tilde - step * v; 1 is loss-consistent, the release uses t_f
    noise_variance: float = 1.0 / 81.0  # sigma_noise^2
    kl_weight: float = 0.1  # lambda
    proxy_weight: float = 1.0  # alpha
    phase1_log_var_weight: float = 0.01
    coarse_input: str = "gaussian"  # "gaussian" (paper) or "zeros" (release)
    coarse_inference: str = "sample"  # "sample" (paper) or "mean" (release)
    variance_modeling: bool = True
    detach_coarse_sample: bool = False
    refinement: bool = True
    log_var_min: float = -5.0
    log_var_max: float = 20.0
    phase1_steps: int = 5000  # optimizer steps of Phase I (warm-up) before Phase II (joint)
    force_phase: int | None = None  # 1 or 2: that phase whatever the step ("w/o Phase II" = 1)


def endpoint_loss(coarse: Prediction, u1: Tensor, log_var: Tensor, s: CFSettings) -> Tensor:
    """Phase I endpoint term: ``|mu - u1|^2 + w * |log var - log sigma_noise^2|^2`` (release, elementwise)."""
    loss = (coarse.velocity - u1).pow(2)
    if s.variance_modeling:
        loss = loss + s.phase1_log_var_weight * (log_var - math.log(s.noise_variance)).pow(2)
    return loss


def proxy_loss(predict: Expert, actions: Tensor, eps1: Tensor, s: CFSettings) -> Tensor:
    """Phase I proxy term: ``|pi_u(o, x_tf, t_f) - (eps1 - a)|^2`` with ``x_tf = t_f eps1 + (1 - t_f) a``."""
    x_tf = s.fine_time * eps1 + (1.0 - s.fine_time) * actions
    return (predict(x_tf, full_time(x_tf, s.fine_time)).velocity - (eps1 - actions)).pow(2)


def coarse_kl_loss(coarse: Prediction, u1: Tensor, log_var: Tensor, s: CFSettings) -> Tensor:
    """Coarse term: ``KL( N(mu, var) || N(u1, sigma_noise^2) )`` elementwise.

    Without variance modelling var is fixed to sigma_noise^2, which leaves ``0.5 |mu - u1|^2 / sigma_noise^2``.
    """
    return gaussian_kl(coarse.velocity, log_var, u1, s.noise_variance)


def fine_loss(fine: Prediction, eps_tilde: Tensor, actions: Tensor) -> Tensor:
    """Fine term: ``|pi_u(o, eps_tilde, t_f) - (eps_tilde - a)|^2`` (the expert predicts the residual)."""
    return (fine.velocity - (eps_tilde - actions)).pow(2)


class CFMethod:
    """Coarse-to-fine objective (Phase I warm-up, Phase II joint) and its two-step sampler."""

    needs_teacher = False
    needs_average = False

    def __init__(self, settings: CFSettings) -> None:
        self.s = settings

    @property
    def spec(self) -> ExpertSpec:
        """A log-variance head starting at log sigma_noise^2 (with variance modelling)."""
        return ExpertSpec(log_var_init=math.log(self.s.noise_variance) if self.s.variance_modeling else None)

    def phase(self, step: int) -> int:
        """1 (warm-up) before ``phase1_steps`` optimizer steps, 2 (joint) after; ``force_phase`` overrides."""
        if self.s.force_phase is not None:
            return self.s.force_phase
        return 1 if step < self.s.phase1_steps else 2

    def stage(self, step: int) -> str | None:
        return "Phase I warm-up" if self.phase(step) == 1 else "Phase II (joint)"

    def coarse_input(self, noise: Tensor) -> Tensor:
        """eps1: the Gaussian noise (paper) or zeros (release, so that u1 = -a)."""
        return torch.zeros_like(noise) if self.s.coarse_input == "zeros" else noise

    def _coarse(self, predict: Expert, eps1: Tensor) -> tuple[Prediction, Tensor]:
        """Coarse pass at t=1; returns the prediction and its (clamped or fixed) log-variance."""
        coarse = predict(eps1, full_time(eps1, 1.0))
        if self.s.variance_modeling:
            if coarse.log_var is None:
                raise RuntimeError("variance_modeling=True needs an expert with a log-variance head.")
            log_var = coarse.log_var.clamp(self.s.log_var_min, self.s.log_var_max)
        else:
            log_var = torch.full_like(coarse.velocity, math.log(self.s.noise_variance))
        return coarse, log_var

    def _initialisation(self, coarse: Prediction, log_var: Tensor, eps1: Tensor, stochastic: bool) -> Tensor:
        """AP-guided initialisation ``eps_tilde = eps1 - u_hat`` with ``u_hat = mu + std z`` or ``mu``."""
        if stochastic and self.s.variance_modeling:
            u_hat = reparameterized_sample(coarse.velocity, log_var)
        else:
            u_hat = coarse.velocity
        if self.s.detach_coarse_sample:
            u_hat = u_hat.detach()
        return eps1 - u_hat

    def loss(
        self,
        predict: Expert,
        actions: Tensor,
        noise: Tensor,
        mask: Tensor,
        step: int,
        teacher: TeacherFactory | None = None,
    ) -> LossOutput:
        """Phase I: ``L_endpoint + alpha L_proxy``; Phase II: ``L_fine + lambda KL``."""
        phase = self.phase(step)
        eps1 = self.coarse_input(noise)
        u1 = eps1 - actions
        coarse, log_var = self._coarse(predict, eps1)
        if phase == 1:
            endpoint = masked_mean(endpoint_loss(coarse, u1, log_var, self.s), mask)
            proxy = masked_mean(proxy_loss(predict, actions, eps1, self.s), mask)
            total = endpoint + self.s.proxy_weight * proxy
            logs = {"loss_endpoint": endpoint.mean().item(), "loss_proxy": proxy.mean().item()}
        else:
            kl = masked_mean(coarse_kl_loss(coarse, u1, log_var, self.s), mask)
            eps_tilde = self._initialisation(coarse, log_var, eps1, stochastic=True)
            fine = predict(eps_tilde, full_time(eps_tilde, self.s.fine_time))
            fine_term = masked_mean(fine_loss(fine, eps_tilde, actions), mask)
            total = fine_term + self.s.kl_weight * kl
            logs = {"loss_fine": fine_term.mean().item(), "loss_kl": kl.mean().item()}
        logs["phase"] = float(phase)
        logs["coarse_std"] = masked_mean(torch.exp(0.5 * log_var.detach()), mask).mean().item()
        return LossOutput(per_sample=total, logs=logs)

    @torch.no_grad()
    def sample(self, predict: Expert, noise: Tensor, step: int) -> Tensor:
        """Coarse pass at t=1, then (with refinement) one fine pass at t_f.

        Phase II model: ``a_hat = eps_tilde - step * pi_u(o, eps_tilde, t_f)``.
        Phase-I-only model ("w/o Phase II"): its fine branch learnt flow velocities on
        ``x_tf = t_f eps1 + (1 - t_f) a``, so the consistent input is ``x = t_f eps1 + (1 - t_f) eps_tilde``
        (equal to the release's ``(1 - t_f) eps_tilde`` when eps1 = 0) and ``a_hat = x - t_f pi_u(o, x, t_f)``.
        """
        phase = self.phase(step)
        eps1 = self.coarse_input(noise)
        coarse, log_var = self._coarse(predict, eps1)
        eps_tilde = self._initialisation(
            coarse, log_var, eps1, stochastic=self.s.coarse_inference == "sample"
        )
        if not self.s.refinement:
            return eps_tilde
        t_f = self.s.fine_time
        if phase == 1:
            x = t_f * eps1 + (1.0 - t_f) * eps_tilde
            return x - t_f * predict(x, full_time(x, t_f)).velocity
        return eps_tilde - self.s.fine_step_size * predict(eps_tilde, full_time(eps_tilde, t_f)).velocity

    def num_evaluations(self, step: int = 0) -> int:
        return 2 if self.s.refinement else 1
