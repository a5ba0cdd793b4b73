"""The backbone contract: encode an observation once, then predict at (context, x, t[, d]) as often as asked.

A backbone knows nothing about CF, flow matching, MIP or shortcut models: it builds the outputs and inputs an
``ExpertSpec`` asks for (a log-variance head, a step-size input), and methods know nothing about backbones.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from torch import Tensor, nn

from ..methods.base import ExpertSpec, Prediction


class Backbone(nn.Module, ABC):
    """An observation encoder plus an action expert over chunks of shape (B, H, action_dim)."""

    action_dim: int
    spec: ExpertSpec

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
    def predict(self, context: Any, x: Tensor, t: Tensor, d: Tensor | None = None) -> Prediction:
        """Velocity (and log-variance if the spec asked for it) at ``x`` (B, H, A), time ``t`` (B,), step ``d`` (B,).

        ``d`` is only accepted by a backbone built with ``spec.step_size_input``.
        """

    @abstractmethod
    def select(self, context: Any, index: Tensor) -> Any:
        """Return the context of the rows ``index`` (1-d long tensor) of its batch, without re-encoding them."""

    def spec_parameters(self) -> dict[str, str]:
        """Names (in this module's state dict) of the parameters built for the spec, and how they start."""
        return {}

    @classmethod
    def method_specific_prefixes(cls) -> tuple[str, ...]:
        """State-dict prefixes of every parameter that some spec adds (what may differ between two methods)."""
        return ()

    def expert(self, context: Any) -> BoundExpert:
        """Return the action expert bound to ``context`` (what methods call)."""
        return BoundExpert(self, context)

    def _check_step_input(self, d: Tensor | None) -> None:
        if d is not None and not self.spec.step_size_input:
            raise ValueError("A step size d was given to an expert built without a step-size input.")


class BoundExpert:
    """``expert(x, t, d=None)`` on a fixed context; ``rows(index)`` restricts it to some of the batch's rows."""

    def __init__(self, backbone: Backbone, context: Any) -> None:
        self.backbone = backbone
        self.context = context

    def __call__(self, x: Tensor, t: Tensor, d: Tensor | None = None) -> Prediction:
        if d is None:
            return self.backbone.predict(self.context, x, t)
        return self.backbone.predict(self.context, x, t, d)

    def rows(self, index: Tensor) -> BoundExpert:
        return BoundExpert(self.backbone, self.backbone.select(self.context, index))
