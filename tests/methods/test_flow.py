import torch
from helpers import OracleExpert

from lerobot_policy_cfvla.methods import FlowMethod, FlowSettings


def test_euler_with_oracle_follows_the_straight_path_to_the_target():
    a = torch.randn(2, 8, 3)
    noise = torch.randn_like(a)
    visited = []
    oracle = OracleExpert(a)

    def recording(x, t):
        visited.append((float(t[0]), x.clone()))
        return oracle(x, t)

    out = FlowMethod(FlowSettings(num_inference_steps=10)).sample(recording, noise, step=0)
    torch.testing.assert_close(out, a, rtol=0, atol=1e-5)
    assert len(visited) == 10
    for t, x in visited:  # x_t = t eps + (1 - t) a at every step
        torch.testing.assert_close(x, t * noise + (1 - t) * a, rtol=0, atol=1e-5)
    assert [round(t, 6) for t, _ in visited] == [round(1 - i / 10, 6) for i in range(10)]


def test_flow_nfe_follows_num_inference_steps():
    for n in (1, 2, 10):
        oracle = OracleExpert(torch.zeros(1, 4, 2))
        FlowMethod(FlowSettings(num_inference_steps=n)).sample(oracle, torch.randn(1, 4, 2), step=0)
        assert len(oracle.calls) == n


def test_flow_loss_zero_at_oracle_and_times_follow_beta():
    a = torch.randn(4, 8, 2)
    method = FlowMethod(FlowSettings())
    out = method.loss(OracleExpert(a), a, torch.randn_like(a), torch.ones_like(a), step=0)
    torch.testing.assert_close(out.per_sample, torch.zeros(4), rtol=0, atol=1e-4)
    torch.manual_seed(0)
    t = method.sample_time(100_000, torch.device("cpu"))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1) has mean 0.6: t = 0.999 * 0.6 + 0.001
    assert abs(t.mean().item() - (0.999 * 0.6 + 0.001)) < 0.005
