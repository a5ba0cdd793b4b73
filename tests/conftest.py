"""Shared fixtures (helpers live in helpers.py, importable because pytest puts tests/ on the path).

The repository root goes on the path too (pyproject's ``pythonpath``), for the ``benchmarks`` package (not part of
the installed plugin), which helpers.py, the benchmark tests and the route tasks' tests import.
"""

import pytest
import torch
from helpers import tiny_config, tiny_stats

from lerobot_policy_cfvla import CFVLAPolicy, make_cfvla_pre_post_processors


@pytest.fixture
def make_policy():
    """Build (policy, preprocessor, postprocessor) for a tiny config with overrides."""

    def _make(**overrides):
        torch.manual_seed(0)
        config = tiny_config(**overrides)
        policy = CFVLAPolicy(config)
        pre, post = make_cfvla_pre_post_processors(config, tiny_stats())
        return policy, pre, post

    return _make
