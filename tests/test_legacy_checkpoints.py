"""Checkpoints written before the ExpertSpec / shortcut change (commit 3f9ae4c) still load and act the same.

The fixtures and the script that regenerates them are in tests/fixtures/.
"""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_policy_cfvla import CFVLAPolicy

FIXTURES = Path(__file__).parent / "fixtures" / "legacy_checkpoints"


@pytest.mark.parametrize("method", ["cf", "flow", "mip"])
def test_legacy_checkpoint_loads_strictly_and_gives_the_saved_actions(method):
    policy = CFVLAPolicy.from_pretrained(FIXTURES / method)
    expected = load_file(str(FIXTURES / method / "expected.safetensors"))
    noise, actions = expected.pop("noise"), expected.pop("actions")
    assert policy.config.method == method and policy.trained_steps == 3
    assert policy.method.num_evaluations(policy.trained_steps) == (10 if method == "flow" else 2)
    torch.testing.assert_close(policy.predict_action_chunk(expected, noise=noise), actions, rtol=0, atol=1e-6)
