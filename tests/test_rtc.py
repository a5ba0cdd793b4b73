"""Real-time chunking for the flow baseline: LeRobot's RTC guidance of the Euler sampler, refused for CF and MIP."""

import pytest
import torch
from helpers import CHUNK, raw_batch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference

from lerobot_policy_cfvla import CFVLAPolicy


def _ready(make_policy, **overrides):
    policy, pre, _ = make_policy(**overrides)
    policy.update()
    return policy.eval(), pre(raw_batch(1, with_actions=False))


def test_lerobot_sees_rtc_support_for_flow_only(make_policy):
    flow, _ = _ready(make_policy, method="flow")
    cf, _ = _ready(make_policy, method="cf")
    assert supports_rtc_inference(flow) and not supports_rtc_inference(cf)


def test_guidance_pulls_the_delayed_prefix_towards_the_previous_chunk(make_policy):
    policy, batch = _ready(make_policy, method="flow", num_inference_steps=5)
    noise = torch.randn(1, CHUNK, 2, generator=torch.Generator().manual_seed(1))
    plain = policy.predict_action_chunk(batch, noise=noise)
    previous = plain + 3.0  # a previous chunk far from what the policy would sample now
    policy.config.rtc_config = RTCConfig(execution_horizon=CHUNK, max_guidance_weight=10.0)
    policy.init_rtc_processor()  # what lerobot-rollout's RTC inference does
    guided = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=3, prev_chunk_left_over=previous[0]
    )
    first = policy.predict_action_chunk(batch, noise=noise, inference_delay=3, prev_chunk_left_over=None)
    torch.testing.assert_close(first, plain)  # the first chunk of a rollout has nothing to follow
    delayed = slice(0, 3)
    assert (guided[:, delayed] - previous[:, delayed]).abs().mean() < 0.5 * (
        plain[:, delayed] - previous[:, delayed]
    ).abs().mean()
    assert not torch.allclose(guided, plain)


def test_rtc_is_refused_for_cf_and_rtc_inputs_without_rtc_are_an_error(make_policy):
    with pytest.raises(ValueError, match="method=flow only"):
        make_policy(method="cf", rtc_config=RTCConfig())
    cf, batch = _ready(make_policy, method="cf")
    cf.config.rtc_config = RTCConfig()  # set behind the config's back, as lerobot-rollout sets it
    with pytest.raises(ValueError, match="needs method=flow"):
        cf.init_rtc_processor()
    flow, batch = _ready(make_policy, method="flow")
    with pytest.raises(ValueError, match="real-time chunking is off"):
        flow.predict_action_chunk(batch, prev_chunk_left_over=torch.zeros(CHUNK, 2), inference_delay=2)


def test_a_flow_checkpoint_saved_with_rtc_settings_reloads_them(make_policy, tmp_path):
    policy, _ = _ready(make_policy, method="flow", rtc_config=RTCConfig(execution_horizon=4))
    assert policy.rtc_processor is not None
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = CFVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.rtc_config.execution_horizon == 4 and loaded.rtc_processor is not None


def test_rtc_disabled_samples_as_without_rtc_and_takes_the_rollouts_inputs(make_policy):
    """``--inference.rtc.enabled=false`` (the A/B baseline): LeRobot's RTC engine still passes the previous chunk."""
    policy, batch = _ready(make_policy, method="flow", num_inference_steps=4)
    noise = torch.randn(1, CHUNK, 2, generator=torch.Generator().manual_seed(2))
    plain = policy.predict_action_chunk(batch, noise=noise)
    policy.config.rtc_config = RTCConfig(enabled=False)
    policy.init_rtc_processor()
    out = policy.predict_action_chunk(
        batch, noise=noise, inference_delay=2, prev_chunk_left_over=plain[0] + 3
    )
    torch.testing.assert_close(out, plain)
