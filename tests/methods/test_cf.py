import math

import pytest
import torch
from helpers import OracleExpert

from lerobot_policy_cfvla.methods import CFMethod, CFSettings, Prediction

PHASE_II = CFSettings().phase1_steps  # the first optimizer step of Phase II at the default warm-up


def _target(seed=0):
    return torch.randn(3, 8, 2, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("coarse_input", ["gaussian", "zeros"])
@pytest.mark.parametrize("coarse_inference", ["sample", "mean"])
@pytest.mark.parametrize("fine_step", [1.0, 0.1, 0.5])
def test_cf_sampler_with_oracle_returns_target_exactly(coarse_input, coarse_inference, fine_step):
    a = _target()
    s = CFSettings(
        fine_time=0.1, fine_step_size=fine_step, coarse_input=coarse_input, coarse_inference=coarse_inference
    )
    oracle = OracleExpert(a, log_var=-2.0, fine_time=0.1, fine_step=fine_step)
    out = CFMethod(s).sample(oracle, torch.randn_like(a), step=PHASE_II)
    torch.testing.assert_close(out, a, rtol=0, atol=1e-5)
    assert oracle.calls == [1.0, 0.1]


def test_cf_coarse_sample_is_stochastic_and_mean_is_not():
    a = _target()
    noise = torch.randn_like(a)
    s = CFSettings(refinement=False)
    oracle = OracleExpert(a, log_var=math.log(0.04))
    torch.manual_seed(1)
    first = CFMethod(s).sample(oracle, noise, step=PHASE_II)
    second = CFMethod(s).sample(oracle, noise, step=PHASE_II)
    assert not torch.allclose(first, second)
    # eps_tilde = a - std * z with std = 0.2: a noisy guess of the action
    assert abs((first - a).std().item() - 0.2) < 0.05
    s_mean = CFSettings(refinement=False, coarse_inference="mean")
    torch.testing.assert_close(CFMethod(s_mean).sample(oracle, noise, step=PHASE_II), a, rtol=0, atol=1e-6)


@pytest.mark.parametrize("coarse_input", ["gaussian", "zeros"])
def test_phase1_sampler_with_flow_oracle_returns_target(coarse_input):
    """A Phase-I-only model's fine branch is a flow expert at t_f: x = t_f eps1 + (1-t_f) eps_tilde."""
    a = _target()
    s = CFSettings(fine_time=0.2, coarse_input=coarse_input, coarse_inference="mean")
    oracle = OracleExpert(a)  # velocity (x - a) / t everywhere: flow matching on a straight path
    out = CFMethod(s).sample(oracle, torch.randn_like(a), step=0)
    torch.testing.assert_close(out, a, rtol=0, atol=1e-5)
    assert oracle.calls == [1.0, 0.2]


def test_no_refinement_uses_one_evaluation():
    a = _target()
    oracle = OracleExpert(a)
    method = CFMethod(CFSettings(refinement=False, coarse_inference="mean"))
    torch.testing.assert_close(
        method.sample(oracle, torch.randn_like(a), step=PHASE_II), a, rtol=0, atol=1e-6
    )
    assert oracle.calls == [1.0]
    assert method.num_evaluations(2) == 1 and CFMethod(CFSettings()).num_evaluations(2) == 2


def test_phase2_loss_vanishes_at_oracle_and_phase1_loss_too():
    a = _target()
    mask = torch.ones_like(a)
    s2 = 1.0 / 81.0
    oracle = OracleExpert(a, log_var=math.log(s2), fine_time=0.1, fine_step=1.0)
    method = CFMethod(CFSettings(noise_variance=s2))
    out2 = method.loss(oracle, a, torch.randn_like(a), mask, step=PHASE_II)
    torch.testing.assert_close(out2.per_sample, torch.zeros(3), rtol=0, atol=1e-5)
    assert set(out2.logs) >= {"loss_fine", "loss_kl", "phase"} and out2.logs["phase"] == 2.0
    # Phase I's proxy target is the flow velocity eps1 - a at x_tf, i.e. the straight-path oracle
    out1 = method.loss(OracleExpert(a, log_var=math.log(s2)), a, torch.randn_like(a), mask, step=0)
    torch.testing.assert_close(out1.per_sample, torch.zeros(3), rtol=0, atol=1e-5)
    assert set(out1.logs) >= {"loss_endpoint", "loss_proxy"} and out1.logs["phase"] == 1.0


def test_phase2_loss_matches_equations_for_a_fixed_expert():
    """L = |v_f - (eps_tilde - a)|^2 + lambda KL(N(mu, var) || N(eps1 - a, s2)) for a hand-computed expert."""
    torch.manual_seed(0)
    a, noise = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    mu, log_var, v_fine = torch.randn(2, 4, 3), torch.randn(2, 4, 3).clamp(-1, 1), torch.randn(2, 4, 3)

    def expert(x, t):
        return Prediction(velocity=mu if float(t[0]) == 1.0 else v_fine, log_var=log_var)

    s = CFSettings(kl_weight=0.3, noise_variance=0.02, coarse_inference="mean")
    torch.manual_seed(5)
    out = CFMethod(s).loss(expert, a, noise, torch.ones_like(a), step=PHASE_II)
    torch.manual_seed(5)
    z = torch.randn_like(mu)
    eps_tilde = noise - (mu + torch.exp(0.5 * log_var) * z)
    fine = (v_fine - (eps_tilde - a)).pow(2).flatten(1).mean(1)
    var, s2 = log_var.exp(), 0.02
    kl = 0.5 * ((mu - (noise - a)) ** 2 / s2 + var / s2 - 1 - log_var + math.log(s2)).flatten(1).mean(1)
    torch.testing.assert_close(out.per_sample, fine + 0.3 * kl, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("detach", [False, True])
def test_fine_loss_gradient_reaches_coarse_head_unless_detached(detach):
    a = _target()
    mu = torch.zeros_like(a, requires_grad=True)
    log_var = torch.full_like(a, -1.0, requires_grad=True)

    def expert(x, t):
        if float(t[0]) == 1.0:
            return Prediction(velocity=mu, log_var=log_var)
        return Prediction(velocity=0.5 * x, log_var=None)

    method = CFMethod(CFSettings(kl_weight=0.0, detach_coarse_sample=detach))
    method.loss(expert, a, torch.randn_like(a), torch.ones_like(a), step=PHASE_II).per_sample.sum().backward()
    reached = mu.grad is not None and mu.grad.abs().sum() > 0
    assert reached != detach


def test_mask_excludes_padded_steps():
    a = _target()
    noise = torch.randn_like(a)
    mask = torch.ones_like(a)
    mask[:, 4:] = 0
    expert_good = OracleExpert(a, log_var=math.log(1 / 81), fine_time=0.1)
    corrupted = a.clone()
    corrupted[:, 4:] += 10.0  # only padded steps differ
    expert_bad = OracleExpert(corrupted, log_var=math.log(1 / 81), fine_time=0.1)
    method = CFMethod(CFSettings(coarse_inference="mean"))
    torch.manual_seed(0)
    good = method.loss(expert_good, a, noise, mask, step=0).per_sample
    torch.manual_seed(0)
    bad = method.loss(expert_bad, a, noise, mask, step=0).per_sample
    torch.testing.assert_close(good, bad)
