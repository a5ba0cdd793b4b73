import math

import torch
from torch.distributions import Normal, kl_divergence

from lerobot_policy_cfvla.methods.gaussian import gaussian_kl, reparameterized_sample


def test_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, log_var, target = (torch.randn(3, 5, 4, generator=g) for _ in range(3))
    s2 = 1.0 / 81.0
    expected = kl_divergence(Normal(mean, torch.exp(0.5 * log_var)), Normal(target, math.sqrt(s2)))
    torch.testing.assert_close(gaussian_kl(mean, log_var, target, s2), expected, rtol=1e-5, atol=1e-5)


def test_kl_is_zero_only_at_the_target():
    target = torch.randn(2, 3)
    s2 = 0.05
    at_target = gaussian_kl(target.clone(), torch.full_like(target, math.log(s2)), target, s2)
    torch.testing.assert_close(at_target, torch.zeros_like(target), rtol=0, atol=1e-6)
    off = gaussian_kl(target + 0.1, torch.full_like(target, math.log(s2)), target, s2)
    assert (off > 0).all()


def test_reparameterized_sample_statistics_and_gradients():
    torch.manual_seed(0)
    mean = torch.full((200_000,), 2.0, requires_grad=True)
    log_var = torch.full((200_000,), math.log(0.25), requires_grad=True)
    x = reparameterized_sample(mean, log_var)
    assert abs(x.mean().item() - 2.0) < 0.01
    assert abs(x.std().item() - 0.5) < 0.01
    x.sum().backward()
    assert mean.grad is not None and log_var.grad is not None and log_var.grad.abs().sum() > 0
