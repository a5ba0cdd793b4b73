import torch
from helpers import OracleExpert

from lerobot_policy_cfvla.methods import MIPMethod, MIPSettings


def test_mip_sampler_with_oracle_returns_target_in_two_calls():
    a = torch.randn(3, 8, 2)
    oracle = OracleExpert(a)
    out = MIPMethod(MIPSettings(mip_fine_time=0.1)).sample(oracle, torch.randn_like(a), step=0)
    torch.testing.assert_close(out, a, rtol=0, atol=1e-5)
    assert oracle.calls == [1.0, 0.1]


def test_mip_sampler_is_deterministic():
    a = torch.randn(3, 8, 2)
    method = MIPMethod(MIPSettings())
    expert = OracleExpert(a * 0.5)
    torch.testing.assert_close(
        method.sample(expert, torch.randn_like(a), 2), method.sample(expert, torch.randn_like(a), 2)
    )


def test_mip_loss_zero_at_oracle_and_uses_both_times():
    a = torch.randn(64, 8, 2)
    oracle = OracleExpert(a)
    times = []

    def recording(x, t):
        times.extend(t.tolist())
        return oracle(x, t)

    out = MIPMethod(MIPSettings()).loss(recording, a, torch.randn_like(a), torch.ones_like(a), step=0)
    torch.testing.assert_close(out.per_sample, torch.zeros(64), rtol=0, atol=1e-4)
    assert {round(t, 6) for t in times} == {1.0, 0.1}
