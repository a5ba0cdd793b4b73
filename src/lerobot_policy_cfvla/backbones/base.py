"""The backbone contract: encode an observation once, then predict at (context, x, t[, d]) as often as asked.

A backbone knows nothing about CF, flow matching, MIP or shortcut models: it builds the outputs and inputs an
``ExpertSpec`` asks for (a log-variance head, a step-size input), and methods know nothing about backbones.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

from torch import Tensor, nn

from ..methods.base import ExpertSpec, Prediction


def camera_images(
    batch: dict[str, Any], expected: list[str], optional: tuple[str, ...] = ()
) -> dict[str, Tensor]:
    """Return the batch's (B, C, H, W) float images of the ``expected`` cameras (``optional`` ones may be absent).

    A camera missing from the batch is an error naming it and the cameras the policy was trained with (a
    checkpoint's cameras are matched by name, never by position); so is a uint8 or channels-last image, which
    LeRobot's own pipeline (``preprocess_observation``, datasets) never gives: float in [0, 1], channels first.
    """
    missing = [key for key in expected if key not in batch and key not in optional]
    if missing:
        given = sorted(key for key in batch if key.startswith("observation.image"))
        raise ValueError(
            f"The batch lacks the camera(s) {missing}. This policy was trained with the cameras {expected} and "
            f"got {given}. Give every camera under its trained name (lerobot-eval / lerobot-train "
            '--rename_map=\'{"<your key>": "<trained key>"}\'); if the batch is a raw observation, run the '
            "policy's preprocessor (make_pre_post_processors) first."
        )
    images = {}
    for key in expected:
        if key not in batch:
            continue
        image = batch[key]
        if not isinstance(image, Tensor) or image.ndim != 4:
            raise ValueError(
                f"Camera '{key}' must be a (B, C, H, W) tensor, got "
                f"{tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__}."
            )
        if not image.is_floating_point():
            raise TypeError(
                f"Camera '{key}' is {image.dtype} (0-255 pixels?); the policy reads float images in [0, 1], as "
                "LeRobot's pipeline gives them: convert with image.float() / 255."
            )
        if image.shape[1] not in (1, 3) and image.shape[-1] in (1, 3):
            raise ValueError(
                f"Camera '{key}' has shape {tuple(image.shape)}, channels last; the policy reads (B, C, H, W): "
                "convert with image.permute(0, 3, 1, 2)."
            )
        images[key] = image
    return images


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

    def method_specific_modules(self) -> list[str]:
        """Names (in this module) of the submodules built for the spec, e.g. CF's log-variance head."""
        return sorted({name.rsplit(".", 1)[0] for name in self.spec_parameters()})

    def peft_target_modules(self) -> str | None:
        """Regex over this module's submodule names of the layers LoRA adapts by default (None: no default)."""
        return None

    def peft_ineffective_targets(self) -> dict[str, str]:
        """Submodules a PEFT adapter would wrap to no effect, because their weights are read without calling them.

        Maps each name (in this module) to the reason. Here: every ``nn.MultiheadAttention``'s ``out_proj``, whose
        weight the attention's forward reads directly, so a LoRA wrapper on it never runs.
        """
        return {
            f"{name}.out_proj": "nn.MultiheadAttention reads its out_proj weight directly instead of calling it"
            for name, module in self.named_modules()
            if isinstance(module, nn.MultiheadAttention)
        }

    def inference_only(self) -> str | None:
        """Why this backbone can no longer train or be saved (None: it can); the policy checks it before either."""
        return None

    def converted_at_eval(self) -> str | None:
        """Say what ``eval()`` converted in place, naming its setting (None: nothing); an EMA swap would undo it."""
        return None

    def check_move(self, fn: Callable[[Tensor], Tensor]) -> None:
        """Raise if the backbone cannot take the move ``fn`` (``.to()``, ``.cuda()``); checked before anything moves."""

    def forget_cached(self) -> None:
        """Drop whatever the backbone keeps from one chunk to the next (nothing by default).

        The policy's ``reset()`` calls it at every episode start.
        """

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
