"""CFVLAPolicy: LeRobot glue around a backbone (networks) and a method (objective + sampler)."""

from __future__ import annotations

import logging
import os
from collections import deque
from functools import partial
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors.torch import load_model
from torch import Tensor, nn

from .backbones import Backbone, adopt_initialisation_checkpoint, loading_checkpoint, make_backbone
from .configuration_cfvla import CFVLAConfig
from .methods import Method, make_method

logger = logging.getLogger(__name__)


class CFVLAModel(nn.Module):
    """Everything saved in ``model.safetensors``: the backbone and the optimizer-step (phase) counter."""

    def __init__(self, config: CFVLAConfig, action_dim: int) -> None:
        super().__init__()
        self.backbone: Backbone = make_backbone(config, action_dim)
        self.register_buffer("trained_steps", torch.zeros((), dtype=torch.int64))


class CFVLAPolicy(PreTrainedPolicy):
    """Coarse-to-fine (NFE 2) VLA policy; ``method=flow`` / ``mip`` give the baselines on the same network."""

    config_class = CFVLAConfig
    name = "cfvla"

    def __init__(
        self, config: CFVLAConfig, dataset_stats: Any = None, dataset_meta: Any = None, **kwargs: Any
    ):
        if not isinstance(config, CFVLAConfig):
            raise TypeError(
                f"CFVLAPolicy needs a CFVLAConfig, got {type(config).__name__}. To start from a pi0.5 checkpoint, "
                "use CFVLAConfig(backbone='pi05', pi05_weights=<its hub id or directory>, ...)."
            )
        super().__init__(config)
        config.validate_features()
        self.config: CFVLAConfig = config
        self.action_dim = config.output_features[ACTION].shape[0]
        self.model = CFVLAModel(config, self.action_dim)
        self.method: Method = make_method(config)
        self._queue: deque[Tensor] = deque(maxlen=config.n_action_steps)

    # --- Phases -----------------------------------------------------------------------------------
    @property
    def trained_steps(self) -> int:
        """Optimizer steps taken so far (advanced by ``update()``, saved in checkpoints)."""
        return int(self.model.trained_steps.item())

    @property
    def phase(self) -> int:
        """1 (warm-up) before ``phase1_steps`` optimizer steps, 2 (joint) after; ``force_phase`` overrides."""
        if self.config.force_phase is not None:
            return self.config.force_phase
        return 1 if self.trained_steps < self.config.phase1_steps else 2

    def update(self) -> None:
        """Advance the phase counter (lerobot-train calls this after every optimizer step)."""
        before = self.phase
        self.model.trained_steps += 1
        if self.config.method == "cf" and self.phase != before:
            logger.info(
                f"CF-VLA: Phase I warm-up done after {self.trained_steps} steps; Phase II (joint) starts."
            )

    # --- Training ---------------------------------------------------------------------------------
    def get_optim_params(self) -> dict:
        return self.parameters()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss on a normalised batch; ``reduction="none"`` gives one loss per sample."""
        actions = batch[ACTION]  # (B, H, A)
        if actions.ndim != 3 or actions.shape[1] != self.config.chunk_size:
            raise ValueError(
                f"Expected actions of shape (B, chunk_size={self.config.chunk_size}, A), got {tuple(actions.shape)}."
            )
        mask = torch.ones_like(actions)
        if "action_is_pad" in batch:
            mask = mask * (~batch["action_is_pad"]).to(actions.dtype)[..., None]  # padding past episode ends
        # A backbone that pads actions (pi05) gets zero targets and zero mask in the extra dims.
        extra = self.model.backbone.chunk_dim - self.action_dim
        actions, mask = F.pad(actions, (0, extra)), F.pad(mask, (0, extra))
        noise = torch.randn_like(actions)
        context = self.model.backbone.encode(batch)
        out = self.method.loss(
            partial(self.model.backbone.predict, context), actions, noise, mask, self.phase
        )
        loss = out.per_sample if reduction == "none" else out.per_sample.mean()
        return loss, out.logs

    # --- Inference --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the action queue (call at every episode start)."""
        self._queue.clear()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Encode the observation once, then run the method's sampler: (B, chunk_size, action_dim)."""
        context = self.model.backbone.encode(batch)
        noise = kwargs.get("noise")  # (B, H, A) or (B, H, chunk_dim); missing dims are zero
        dim = self.model.backbone.chunk_dim
        if noise is None:
            batch_size = next(v for v in batch.values() if isinstance(v, Tensor)).shape[0]
            shape = (batch_size, self.config.chunk_size, dim)
            noise = torch.randn(shape, device=self.model.trained_steps.device, dtype=torch.float32)
        noise = F.pad(noise, (0, dim - noise.shape[-1]))
        chunk = self.method.sample(partial(self.model.backbone.predict, context), noise, self.phase)
        return chunk[..., : self.action_dim]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Serve ``n_action_steps`` actions per predicted chunk from a queue: (B, action_dim)."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch, **kwargs)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()

    # --- Checkpoints ------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | os.PathLike, **kwargs: Any) -> CFVLAPolicy:
        """Load a CF-VLA checkpoint (LeRobot's loader, strict), or start from the checkpoint a backbone builds on.

        A pi0.5 checkpoint given as ``--policy.pretrained_path`` to a ``backbone=pi05`` config initialises a
        fresh policy from it (``pi05_weights``); a CF-VLA checkpoint replaces every weight, so the backbone's own
        initialisation checkpoint is not read then.
        """
        config = kwargs.get("config")
        if config is not None and adopt_initialisation_checkpoint(config, pretrained_name_or_path):
            logger.info(
                f"{pretrained_name_or_path} is a pi0.5 checkpoint: initialising a fresh CF-VLA policy from it."
            )
            kwargs = {k: v for k, v in kwargs.items() if k in ("config", "dataset_stats", "dataset_meta")}
            policy = cls(**kwargs)
            policy.to(config.device)
            return policy.eval()
        with loading_checkpoint():
            return super().from_pretrained(pretrained_name_or_path, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model: CFVLAPolicy, model_file: str, map_location: str, strict: bool):
        """Load weights strictly: a missing file or a missing/unexpected key is an error, never random weights."""
        if not os.path.isfile(model_file):
            raise FileNotFoundError(
                f"No weights file at {model_file}. A CF-VLA checkpoint directory holds config.json and "
                "model.safetensors (as written by lerobot-train under checkpoints/<step>/pretrained_model)."
            )
        device = "cpu" if map_location in (None, "mps") else map_location
        missing, unexpected = load_model(model, model_file, strict=False, device=device)
        if missing or unexpected:
            raise RuntimeError(
                f"{model_file} does not match this CF-VLA config: missing keys {sorted(missing)[:8]}, unexpected "
                f"keys {sorted(unexpected)[:8]}. Was it saved with other backbone sizes or another method?"
            )
        return model
