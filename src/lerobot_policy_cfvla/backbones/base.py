"""The backbone contract: encode an observation once, then predict at (context, x, t) as often as asked.

A backbone knows nothing about CF, flow matching or MIP; methods know nothing about backbones.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from torch import Tensor, nn

from ..methods.base import Prediction


class Backbone(nn.Module, ABC):
    """An observation encoder plus an action expert over chunks of shape (B, H, action_dim)."""

    action_dim: int

    @property
    def chunk_dim(self) -> int:
        """Width of the chunks the method works in: ``action_dim``, or wider for a backbone that pads actions.

        pi05 integrates in ``max_action_dim`` dims as pi0.5 does (noise in the padded dims too); the policy pads
        targets with zeros, keeps the padded dims out of every loss, and truncates sampled chunks.
        """
        return self.action_dim

    @abstractmethod
    def encode(self, batch: dict[str, Any]) -> Any:
        """Encode a normalised LeRobot batch into a context reused by every ``predict`` of the chunk."""

    @abstractmethod
    def predict(self, context: Any, x: Tensor, t: Tensor) -> Prediction:
        """Velocity (and log-variance if the expert has that head) at ``x`` (B, H, A) and time ``t`` (B,)."""
