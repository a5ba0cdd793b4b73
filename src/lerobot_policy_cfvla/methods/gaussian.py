"""Diagonal-Gaussian helpers for the CF coarse posterior."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def gaussian_kl(mean: Tensor, log_var: Tensor, target_mean: Tensor, target_var: float) -> Tensor:
    """Elementwise KL( N(mean, exp(log_var)) || N(target_mean, target_var) ).

    ``0.5 * [ (mean - target_mean)^2 / s2 + var / s2 - 1 - log_var + log s2 ]`` with ``s2 = target_var``.
    """
    return 0.5 * (
        (mean - target_mean).pow(2) / target_var
        + log_var.exp() / target_var
        - 1.0
        - log_var
        + math.log(target_var)
    )


def reparameterized_sample(mean: Tensor, log_var: Tensor, z: Tensor | None = None) -> Tensor:
    """``mean + exp(0.5 * log_var) * z`` with ``z ~ N(0, I)`` (drawn here if not given)."""
    if z is None:
        z = torch.randn_like(mean)
    return mean + torch.exp(0.5 * log_var) * z
