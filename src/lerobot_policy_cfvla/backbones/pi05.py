"""``pi05``: CF-VLA on LeRobot's pi0.5 (PaliGemma prefix + Gemma action expert with AdaRMS time conditioning).

encode(batch): images (SigLIP) + prompt tokens (state already written into the prompt by the processor) ->
    one prefix pass of the VLM -> its KV cache and pad mask (the context).
predict(context, x, t[, d]): one action-expert pass on a copy of that cache (as pi0.5's ``denoise_step``),
    then pi0.5's ``action_out_proj`` (velocity) and, when the method's ``ExpertSpec`` asks for them, a
    ``log_var_head`` on the same hidden states and a step-size embedding of d added to pi0.5's AdaRMS time
    conditioning (zero-initialised, so a pi0.5 checkpoint's expert is unchanged at any d until it is trained).

Chunks live in ``max_action_dim`` (32) dims as in pi0.5 (``chunk_dim``): the policy draws noise in all of them,
pads targets with zeros and keeps the padded dims out of the losses, so ``method=flow`` is pi0.5's training
and sampling exactly. ``predict`` also accepts narrower ``x`` (zero-padded, outputs cut back to its width).

Training shares the context as well: the cache is built with gradients, so the coarse and the fine (or proxy)
expert passes both backpropagate through the cached keys/values into the VLM. With gradient checkpointing on,
LeRobot's Gemma drops the cache in training, so the context then holds the prefix embeddings (images embedded
once) and each ``predict`` runs pi0.5's joint prefix+suffix pass under checkpointing: one extra VLM pass per
expert call, traded for checkpointed activation memory. Both give the same loss (tested).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import torch
from lerobot.policies.common.vla_utils import (
    clone_past_key_values,
    create_sinusoidal_pos_embedding,
    make_att_2d_masks,
    pad_vector,
    prepare_attention_masks_4d,
    resize_with_pad_torch,
)
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn
from transformers.cache_utils import DynamicCache

from ..configuration_cfvla import EMPTY_CAMERA_TAG, FLOW, CFVLAConfig
from ..methods.base import ExpertSpec, Prediction
from .base import Backbone, camera_images
from .deferred_weights import parameters_on_meta
from .pi05_checkpoint import load_pi05_weights
from .pi05_fast_paths import (
    ReadOnlyPrefixCache,
    drop_padding_columns,
    forget_conditioning,
    install_conditioning_linears,
    reuse_conditioning,
)
from .pi05_int8 import INFERENCE_ONLY, ON_CPU_ONLY, Int8Linear, quantize_linears
from .pi05_network import Pi05Sizes, SizedPI05
from .pi05_packed_vision import install_packed_linears, set_packing

logger = logging.getLogger(__name__)


@dataclass
class Pi05Context:
    """The observation encoding shared by every expert pass of a chunk (or of a training batch)."""

    prefix_pad_masks: Tensor  # (B, L) True for real prefix tokens
    past_key_values: Any = None  # DynamicCache of the prefix pass (cached mode)
    prefix_embs: Tensor | None = None  # (B, L, D) prefix embeddings (joint mode: gradient checkpointing)
    prefix_att_masks: Tensor | None = None  # (B, L) pi0.5's autoregressive mask of the prefix (joint mode)


def pi05_sizes(config: CFVLAConfig) -> Pi05Sizes:
    """Read the network sizes from the ``pi05_*`` fields."""
    return Pi05Sizes(
        vlm_width=config.pi05_vlm_width,
        vlm_depth=config.pi05_vlm_depth,
        vlm_mlp_dim=config.pi05_vlm_mlp_dim,
        expert_width=config.pi05_expert_width,
        expert_mlp_dim=config.pi05_expert_mlp_dim,
        head_dim=config.pi05_head_dim,
        vision_width=config.pi05_vision_width,
        vision_depth=config.pi05_vision_depth,
        vision_heads=config.pi05_vision_heads,
        vision_mlp_dim=config.pi05_vision_mlp_dim,
        vision_patch_size=config.pi05_vision_patch_size,
        vocab_size=config.pi05_vocab_size,
        image_size=config.pi05_image_size,
    )


def pi05_config(config: CFVLAConfig) -> PI05Config:
    """LeRobot's ``PI05Config`` for the pi0.5 modules, built from the cfvla fields it reads."""
    return PI05Config(
        device=config.device,
        chunk_size=config.chunk_size,
        n_action_steps=config.n_action_steps,
        max_action_dim=config.max_action_dim,
        max_state_dim=config.pi05_max_state_dim,
        num_inference_steps=config.inference_steps or FLOW.num_inference_steps,
        time_sampling_beta_alpha=config.flow_time_beta_alpha,
        time_sampling_beta_beta=config.flow_time_beta_beta,
        min_period=config.pi05_min_period,
        max_period=config.pi05_max_period,
        image_resolution=(config.pi05_image_size, config.pi05_image_size),
        empty_cameras=config.pi05_empty_cameras,
        tokenizer_max_length=config.pi05_tokenizer_max_length,
        dtype=config.pi05_dtype,
        gradient_checkpointing=config.pi05_gradient_checkpointing,
        freeze_vision_encoder=config.pi05_freeze_vision_encoder,
        train_expert_only=config.pi05_train_expert_only,
        input_features=dict(config.input_features or {}),
        output_features=dict(config.output_features or {}),
    )


def preprocess_images(
    batch: dict[str, Tensor], image_keys: list[str], size: int
) -> tuple[list[Tensor], list[Tensor]]:
    """pi0.5's image inputs: (B, 3, S, S) in [-1, 1] per camera and a (B,) mask (False for padding cameras).

    Images in [0, 1] are resized with padding to ``size`` (LeRobot's ``resize_with_pad_torch``, aspect kept).
    The padding cameras of ``pi05_empty_cameras`` become all -1 images with a False mask; a real camera missing
    from the batch is an error (``camera_images``), never a shift of the others into its slot.
    """
    optional = tuple(key for key in image_keys if EMPTY_CAMERA_TAG in key)
    given = camera_images(batch, image_keys, optional)
    images, masks, reference = [], [], next(iter(given.values()))
    for key in image_keys:
        if key not in given:
            images.append(torch.full((reference.shape[0], 3, size, size), -1.0, device=reference.device))
            masks.append(torch.zeros(reference.shape[0], dtype=torch.bool, device=reference.device))
            continue
        image = given[key].to(torch.float32)  # (B, 3, H, W) in [0, 1]
        if image.shape[-2:] != (size, size):
            image = resize_with_pad_torch(image, size, size)
        images.append(image * 2.0 - 1.0)
        masks.append(torch.ones(image.shape[0], dtype=torch.bool, device=image.device))
    return images, masks


def cpu_has_bf16_matmul(cpuinfo_path: str = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU has bf16 matrix instructions (AVX512-BF16 or AMX-BF16); None where Linux's cpuinfo is absent."""
    try:
        with open(cpuinfo_path) as cpuinfo:
            flags = next((line for line in cpuinfo if line.startswith("flags")), None)
    except OSError:
        return None
    if flags is None:  # not an x86 cpuinfo (an ARM one lists "Features"): unknown, no warning
        return None
    return not {"avx512_bf16", "amx_bf16"}.isdisjoint(flags.split())


def warn_if_bf16_is_emulated(device: torch.device) -> None:
    """Warn when bf16 weights run on a CPU without bf16 matrix instructions.

    There torch's bf16 matrix products are far slower than float32 ones (benchmarks/results/latency_full_cpu_*:
    4-6x for action sampling at full size on an AVX2 EPYC).
    """
    if device.type == "cpu" and cpu_has_bf16_matmul() is False:
        logger.warning(
            "CF-VLA: pi05_dtype=bfloat16 on a CPU without bf16 matrix instructions (no avx512_bf16 / amx_bf16 in "
            "/proc/cpuinfo): bf16 matrix products are emulated there and run several times slower than float32 "
            "(about 4x measured at full size). For CPU inference set --policy.pi05_dtype=float32 (it needs twice "
            "the memory for the weights)."
        )


class Pi05Backbone(Backbone):
    """LeRobot's pi0.5 network behind the encode / predict seam, plus the CF log-variance head."""

    def __init__(
        self,
        config: CFVLAConfig,
        action_dim: int,
        spec: ExpertSpec,
        load_initial_weights: bool = True,
    ) -> None:
        super().__init__()
        self.spec = spec
        if action_dim > config.max_action_dim:
            raise ValueError(f"action_dim {action_dim} exceeds max_action_dim {config.max_action_dim}.")
        self.action_dim = action_dim
        self.padded_dim = config.max_action_dim
        self.chunk_size = config.chunk_size
        self.image_size = config.pi05_image_size
        self.image_keys = list(config.image_features)  # pi0.5's camera order: the order of input_features
        # Weights a checkpoint replaces are not initialised first (deferred_weights): the pi0.5 checkpoint now,
        # or the CF-VLA checkpoint that from_pretrained loads next (not with an EMA, whose averages are copies of
        # the built weights).
        from_checkpoint = config.pi05_weights if load_initial_weights else config.ema_decay is None
        with parameters_on_meta() if from_checkpoint else nullcontext():
            self.pi05 = SizedPI05(pi05_config(config), pi05_sizes(config))
        if config.pi05_gradient_checkpointing:
            self.pi05.gradient_checkpointing_enable()

        width = config.pi05_expert_width
        self.min_period, self.max_period = config.pi05_min_period, config.pi05_max_period
        self.log_var_head: nn.Linear | None = None
        if spec.log_var_init is not None:
            # Log-variance from the expert's hidden states; starts at the spec's value everywhere.
            self.log_var_head = nn.Linear(width, self.padded_dim)
            nn.init.zeros_(self.log_var_head.weight)
            nn.init.constant_(self.log_var_head.bias, spec.log_var_init)
        self.step_mlp_in: nn.Linear | None = None
        self.step_mlp_out: nn.Linear | None = None
        if spec.step_size_input:
            # Step size d: sinusoidal embedding -> MLP (last layer zero) added to the AdaRMS conditioning.
            self.step_mlp_in = nn.Linear(width, width)
            self.step_mlp_out = nn.Linear(width, width)
            nn.init.zeros_(self.step_mlp_out.weight)
            nn.init.zeros_(self.step_mlp_out.bias)
        if config.pi05_weights and load_initial_weights:
            load_pi05_weights(self.pi05, config.pi05_weights, self.spec_parameters())
        # pi05_vision_dtype=bfloat16 (approximate, inference): the tower is cast as soon as nothing of it trains
        # (now, or at train() once PEFT has frozen it), else at the first eval(), after the policy has put an EMA's
        # average in; until then it stays float32, so that an EMA averages float32 weights.
        self.vision_bf16 = config.pi05_vision_dtype == "bfloat16"
        self.vision_cast_pending = self.vision_bf16
        self.vision_cast_at_eval = False  # whether eval() cast a tower that trains
        self._settle_vision_cast()
        # Exact sampling shortcuts (pi05_fast_paths); plain attributes so a benchmark can time both ways.
        self.read_only_prefix_cache = config.pi05_read_only_prefix_cache
        self.reuse_time_conditioning = config.pi05_reuse_time_conditioning
        self.drop_prefix_padding = config.pi05_drop_prefix_padding
        self.attention = config.pi05_attention
        self._conditioning_linears = install_conditioning_linears(
            self.pi05.paligemma_with_expert.gemma_expert
        )
        # pi05_packed_vision (float32 throughout): the vision tower and projector's float32 linear layers run
        # oneDNN with packed weights on a CPU when nothing needs autograd
        paligemma = self.pi05.paligemma_with_expert.paligemma.model
        self._packed_linears = install_packed_linears(
            [paligemma.vision_tower, paligemma.multi_modal_projector]
        )
        self.packed_vision = config.pi05_packed_vision
        # pi05_int8_prefix (approximate, inference only): the prefix's linear layers become int8 at eval()
        self.int8_prefix = config.pi05_int8_prefix
        self.prefix_is_int8 = False

        self._checked_bf16_device = False  # encode warns once about bf16 on a CPU that emulates it
        self._compiled_expert_pass = None
        if config.pi05_compile_sampler:
            # Sampling only (no-grad): static shapes, one graph per (batch, chunk) shape; "reduce-overhead"
            # replays it as a CUDA graph. Training keeps the eager pass.
            self._compiled_expert_pass = torch.compile(
                self._cached_expert_pass, mode=config.pi05_compile_mode, dynamic=False
            )

    @property
    def attention(self) -> str:
        """The attention kernel of the cached Gemma passes (``pi05_attention``): "eager" (LeRobot's) or "sdpa".

        Those passes (the prefix prefill and each expert pass on its cache) go through transformers' attention
        dispatch; the joint training pass calls LeRobot's eager attention itself, whatever this says.
        """
        return self.pi05.paligemma_with_expert.gemma_expert.model.config._attn_implementation

    @attention.setter
    def attention(self, kernel: str) -> None:
        pwe = self.pi05.paligemma_with_expert
        for model in (pwe.paligemma.model.language_model, pwe.gemma_expert.model):
            model.config._attn_implementation = kernel

    def _cached_pass_mask(self, att_2d: Tensor) -> Tensor:
        """LeRobot's additive 4-d mask for a cached pass; with sdpa in the Gemma layers' dtype.

        Eager adds the float32 mask to its scores as LeRobot does; torch's fused SDPA kernels on a GPU want the mask
        in the query's dtype (bf16 with ``pi05_dtype=bfloat16``), where the openpi constant stays finite.
        """
        bf16 = self.attention == "sdpa" and self.pi05.uses_bfloat16
        return prepare_attention_masks_4d(att_2d, dtype=torch.bfloat16 if bf16 else None)

    @classmethod
    def method_specific_prefixes(cls) -> tuple[str, ...]:
        return ("log_var_head.", "step_mlp_in.", "step_mlp_out.")

    def peft_target_modules(self) -> str | None:
        # LeRobot's pi0.5 default: the action expert's query/value projections and the action/time projections
        expert_attention = r"pi05\.paligemma_with_expert\.gemma_expert\..*\.self_attn\.(q|v)_proj"
        return rf"({expert_attention}|pi05\.(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out))"

    def spec_parameters(self) -> dict[str, str]:
        names: dict[str, str] = {}
        if self.log_var_head is not None:
            names |= {
                "log_var_head.weight": "zeros",
                "log_var_head.bias": f"log-variance {self.spec.log_var_init:.4f}",
            }
        if self.step_mlp_in is not None:
            names |= {
                "step_mlp_in.weight": "default",
                "step_mlp_in.bias": "default",
                "step_mlp_out.weight": "zeros",
                "step_mlp_out.bias": "zeros",
            }
        return names

    def step_conditioning(self, d: Tensor) -> Tensor:
        """Embed step sizes as the term added to pi0.5's AdaRMS conditioning: (B,) -> (B, expert_width)."""
        width = self.step_mlp_in.in_features
        emb = create_sinusoidal_pos_embedding(d, width, self.min_period, self.max_period, device=d.device)
        return self.step_mlp_out(torch.nn.functional.silu(self.step_mlp_in(emb.to(d.dtype))))

    def train(self, mode: bool = True) -> Pi05Backbone:
        """Switch mode; the first switch to evaluation converts what the approximate inference settings ask for.

        ``pi05_int8_prefix`` makes the prefix int8 (which then refuses training and saving);
        ``pi05_vision_dtype=bfloat16`` casts a vision tower that trains (one that does not is cast already).
        ``from_pretrained`` (so ``lerobot-eval``) calls ``eval()`` after loading the weights.
        """
        if mode:
            self._settle_vision_cast()
        if mode and (reason := self.inference_only()):
            raise RuntimeError(reason)
        if mode and self._trains_a_bf16_vision_tower():
            raise RuntimeError(
                "pi05_vision_dtype=bfloat16 is an inference setting: training would update the vision tower and "
                "projector in bf16 (they are cast at eval()), where small updates round away. Set "
                "--policy.pi05_vision_dtype=float32 to train (or freeze them with "
                "--policy.pi05_train_expert_only=true)."
            )
        super().train(mode)
        if not mode and self.int8_prefix and not self.prefix_is_int8:
            self.quantize_prefix()
        if not mode and (self.vision_cast_pending or self.vision_cast_at_eval):
            # again on every switch: an EMA swapped in after an earlier eval() of this module brings float32 back
            self.pi05.paligemma_with_expert.vision_to(torch.bfloat16)
            self.vision_cast_pending, self.vision_cast_at_eval = False, True
        return self

    def _vision_trains(self) -> bool:
        return any(p.requires_grad for p in self.pi05.paligemma_with_expert.vision_parameters())

    def _settle_vision_cast(self) -> None:
        """Cast a pending bf16 vision tower now if nothing of it trains (built frozen, or frozen by PEFT since)."""
        if self.vision_cast_pending and not self._vision_trains():
            self.pi05.paligemma_with_expert.vision_to(torch.bfloat16)
            self.vision_cast_pending = False

    def _trains_a_bf16_vision_tower(self) -> bool:
        bf16 = self.vision_cast_pending or self.pi05.paligemma_with_expert.vision_dtype != torch.float32
        return bf16 and self._vision_trains()

    def inference_only(self) -> str | None:
        return INFERENCE_ONLY.format(what="train or be saved") if self.prefix_is_int8 else None

    def converted_at_eval(self) -> str | None:
        if self.prefix_is_int8:
            return "pi05_int8_prefix=true made the prefix int8"
        if self.vision_cast_at_eval:
            return "pi05_vision_dtype=bfloat16 cast the vision tower to bf16"
        return None

    def check_move(self, fn: Callable[[Tensor], Tensor]) -> None:
        if self.prefix_is_int8:
            Int8Linear.check_move(fn, self.pi05.action_in_proj.weight.dtype)
        if self.vision_bf16 and fn(torch.zeros((), dtype=torch.bfloat16)).dtype != torch.bfloat16:
            raise RuntimeError(
                "This policy keeps its vision tower in bf16 (pi05_vision_dtype=bfloat16), and this move would change "
                "its dtype. Reload the checkpoint with --policy.pi05_vision_dtype=float32 for a float32 tower."
            )

    def quantize_prefix(self) -> int:
        """Convert the prefix's linear layers (SigLIP, projector, Gemma-2B) to int8, in place; return how many."""
        device = self.pi05.action_in_proj.weight.device
        if device.type != "cpu":
            raise ValueError(ON_CPU_ONLY.format(where=f"the policy is on {device}"))
        paligemma = self.pi05.paligemma_with_expert.paligemma.model
        parts = {
            "vision_tower": paligemma.vision_tower,
            "multi_modal_projector": paligemma.multi_modal_projector,
            "language_model": paligemma.language_model,
        }
        started = time.perf_counter()
        count = quantize_linears(parts)
        self.prefix_is_int8 = True
        logger.info(
            "pi05_int8_prefix: %d prefix linear layers now compute in int8 (approximate; converted in %.1f s)",
            count,
            time.perf_counter() - started,
        )
        return count

    def forget_cached(self) -> None:
        """Drop the AdaRMS projections kept between chunks (``pi05_reuse_time_conditioning``).

        The packed vision weights (``pi05_packed_vision``) are kept: they see every change of the weights themselves.
        """
        forget_conditioning(self)

    @property
    def packed_vision(self) -> bool:
        """Whether the vision tower's float32 linear layers take oneDNN's packed path (``pi05_packed_vision``)."""
        return self._packed_vision

    @packed_vision.setter
    def packed_vision(self, on: bool) -> None:  # a plain switch, so a benchmark can time both ways
        self._packed_vision = on
        set_packing(self._packed_linears, on)

    @property
    def _samples_compiled(self) -> bool:
        """Whether the expert passes run compiled now (no-grad evaluation with ``pi05_compile_sampler``).

        A compiled pass keeps static shapes, so the prefix then keeps its padding (one graph, not one per prompt).
        """
        return self._compiled_expert_pass is not None and not torch.is_grad_enabled() and not self.training

    # --- encode -----------------------------------------------------------------------------------
    @property
    def joint_passes(self) -> bool:
        """Whether expert passes re-run the prefix (training with gradient checkpointing) instead of a cache."""
        return self.pi05.gradient_checkpointing_enabled and self.training

    def encode(self, batch: dict[str, Any]) -> Pi05Context:
        """Embed cameras + prompt once; in cached mode also run the VLM prefix pass and keep its KV cache."""
        for key in (OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
            if key not in batch:
                raise KeyError(
                    f"The batch has no '{key}'. Run the policy's preprocessor (make_pre_post_processors) on raw "
                    f"observations before calling the policy; got keys {sorted(batch)}."
                )
        if not self._checked_bf16_device and self.pi05.uses_bfloat16:
            warn_if_bf16_is_emulated(self.pi05.action_in_proj.weight.device)
        self._checked_bf16_device = True
        if self.int8_prefix and not self.prefix_is_int8:  # still in training mode: never put in eval()
            raise RuntimeError(
                "pi05_int8_prefix=true is for inference: the prefix becomes int8 when the policy is put in "
                "evaluation mode (policy.eval(), as from_pretrained and lerobot-eval do), and int8 weights cannot "
                "train. Call policy.eval() before inference, or set --policy.pi05_int8_prefix=false to train."
            )
        self._settle_vision_cast()
        if self.vision_cast_pending:  # never put in eval(), and the tower trains: it is still float32
            raise RuntimeError(
                "pi05_vision_dtype=bfloat16 is for inference: a vision tower that trains is cast to bf16 when the "
                "policy is put in evaluation mode (policy.eval(), as from_pretrained and lerobot-eval do). Call "
                "policy.eval() before inference, or set --policy.pi05_vision_dtype=float32 to train."
            )
        images, image_masks = preprocess_images(batch, self.image_keys, self.image_size)
        tokens, token_masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        embs, pad_masks, att_masks = self.pi05.embed_prefix(images, image_masks, tokens, token_masks)
        if self.drop_prefix_padding and not self._samples_compiled:
            embs, pad_masks, att_masks = drop_padding_columns(embs, pad_masks, att_masks)
        if self.joint_passes:
            if self.pi05.uses_bfloat16:
                embs = embs.to(torch.bfloat16)
            return Pi05Context(prefix_pad_masks=pad_masks, prefix_embs=embs, prefix_att_masks=att_masks)
        return self._prefix_cache(embs, pad_masks, att_masks)

    def _prefix_cache(self, embs: Tensor, pad_masks: Tensor, att_masks: Tensor) -> Pi05Context:
        """One VLM prefix pass over the prefix embeddings; the context keeps its KV cache."""
        att_4d = self._cached_pass_mask(make_att_2d_masks(pad_masks, att_masks))
        # LeRobot's Gemma drops the cache whenever it checkpoints in training; a no-grad pass checkpoints nothing,
        # so it may keep its cache: the language model's own training flag is lowered for that pass only.
        language_model = self.pi05.paligemma_with_expert.paligemma.model.language_model
        was_training = language_model.training
        if not torch.is_grad_enabled():
            language_model.training = False
        try:
            _, past_key_values = self.pi05.paligemma_with_expert.forward(
                attention_mask=att_4d,
                position_ids=torch.cumsum(pad_masks, dim=1) - 1,
                past_key_values=None,
                inputs_embeds=[embs, None],
                use_cache=True,
            )
        finally:
            language_model.training = was_training
        return Pi05Context(prefix_pad_masks=pad_masks, past_key_values=past_key_values)

    # --- predict ----------------------------------------------------------------------------------
    def _suffix(self, x: Tensor, t: Tensor, step_cond: Tensor | None):
        """pi0.5's suffix embedding; the step-size term (if any) is added to its AdaRMS conditioning."""
        suffix_embs, suffix_pad, suffix_att, adarms_cond = self.pi05.embed_suffix(x, t)
        if step_cond is not None:
            adarms_cond = adarms_cond + step_cond.to(adarms_cond.dtype)
        return suffix_embs, suffix_pad, suffix_att, adarms_cond

    def _cached_expert_pass(
        self,
        prefix_pad_masks: Tensor,
        past_key_values: Any,
        x: Tensor,
        t: Tensor,
        step_cond: Tensor | None = None,
    ) -> Tensor:
        """pi0.5's denoise step up to the expert's hidden states: (B, H, expert_width) float32.

        The suffix attends to the prefix through a read-only view of the cache (``pi05_read_only_prefix_cache``)
        or, as in LeRobot, a copy of it; either way the context is never modified. In no-grad evaluation the
        AdaRMS projections reuse their outputs for a repeated (t, d) (``pi05_reuse_time_conditioning``).
        """
        suffix_embs, suffix_pad, suffix_att, adarms_cond = self._suffix(x, t, step_cond)
        batch_size, suffix_len = suffix_pad.shape
        prefix_2d = prefix_pad_masks[:, None, :].expand(batch_size, suffix_len, prefix_pad_masks.shape[1])
        att_2d = torch.cat([prefix_2d, make_att_2d_masks(suffix_pad, suffix_att)], dim=2)
        position_ids = prefix_pad_masks.sum(dim=-1)[:, None] + torch.cumsum(suffix_pad, dim=1) - 1
        # A compiled pass (pi05_compile_sampler) keeps LeRobot's copy: Dynamo captures neither shortcut whole.
        compiling = torch.compiler.is_compiling()
        if self.read_only_prefix_cache and not compiling and ReadOnlyPrefixCache.supports(past_key_values):
            cache = ReadOnlyPrefixCache(past_key_values)
        else:
            cache = clone_past_key_values(past_key_values)
        # CPU only: the key is read on the host, a sync per pass on a GPU (unmeasured there)
        reuse = (
            self.reuse_time_conditioning
            and adarms_cond.device.type == "cpu"
            and not (torch.is_grad_enabled() or self.training or compiling)
        )
        with reuse_conditioning(self._conditioning_linears, adarms_cond) if reuse else nullcontext():
            (_, suffix_out), _ = self.pi05.paligemma_with_expert.forward(
                attention_mask=self._cached_pass_mask(att_2d),
                position_ids=position_ids,
                past_key_values=cache,
                inputs_embeds=[None, suffix_embs],
                use_cache=False,
                adarms_cond=[None, adarms_cond],
            )
        return suffix_out[:, -self.chunk_size :].to(torch.float32)

    def _joint_expert_pass(
        self, context: Pi05Context, x: Tensor, t: Tensor, step_cond: Tensor | None = None
    ) -> Tensor:
        """pi0.5's training forward (prefix + suffix in one checkpointed pass) up to the expert's hidden states."""
        suffix_embs, suffix_pad, suffix_att, adarms_cond = self._suffix(x, t, step_cond)
        if self.pi05.uses_bfloat16:
            suffix_embs = suffix_embs.to(torch.bfloat16)
        pad_masks = torch.cat([context.prefix_pad_masks, suffix_pad], dim=1)
        att_masks = torch.cat([context.prefix_att_masks, suffix_att], dim=1)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        position_ids = torch.cumsum(pad_masks, dim=1) - 1

        def joint(
            prefix_embs: Tensor, suffix_embs: Tensor, att_4d: Tensor, position_ids: Tensor, cond: Tensor
        ):
            (_, suffix_out), _ = self.pi05.paligemma_with_expert.forward(
                attention_mask=att_4d,
                position_ids=position_ids,
                past_key_values=None,
                inputs_embeds=[prefix_embs, suffix_embs],
                use_cache=False,
                adarms_cond=[None, cond],
            )
            return suffix_out

        suffix_out = self.pi05._apply_checkpoint(
            joint, context.prefix_embs, suffix_embs, att_4d, position_ids, adarms_cond
        )
        return suffix_out[:, -self.chunk_size :].to(torch.float32)

    @property
    def chunk_dim(self) -> int:
        """pi0.5 integrates in ``max_action_dim`` dims (noise in the padded ones too)."""
        return self.padded_dim

    def select(self, context: Pi05Context, index: Tensor) -> Pi05Context:
        """Return the rows ``index`` of the context: pad masks and the KV cache's rows (a new cache).

        A joint-mode context (gradient checkpointing, no cache) selected without gradients, as for no-grad target
        passes, gets one prefix pass over its rows, so that the passes on it run on a cache instead of each
        re-running the VLM.
        """
        pad_masks = context.prefix_pad_masks[index]
        if context.past_key_values is not None:
            rows = DynamicCache(
                tuple(
                    (keys[index], values[index], window) for keys, values, window in context.past_key_values
                )
            )
            return Pi05Context(prefix_pad_masks=pad_masks, past_key_values=rows)
        embs, att_masks = context.prefix_embs[index], context.prefix_att_masks[index]
        if not torch.is_grad_enabled():
            return self._prefix_cache(embs, pad_masks, att_masks)
        return Pi05Context(prefix_pad_masks=pad_masks, prefix_embs=embs, prefix_att_masks=att_masks)

    def predict(self, context: Pi05Context, x: Tensor, t: Tensor, d: Tensor | None = None) -> Prediction:
        """Velocity and log-variance at (context, x (B, H, W), t (B,)[, d (B,)]), from one action-expert pass.

        ``x`` narrower than ``max_action_dim`` is zero-padded, and the outputs are cut back to its width W.
        """
        self._check_step_input(d)
        width = x.shape[-1]
        x = pad_vector(x, self.padded_dim)  # (B, H, max_action_dim)
        step_cond = None if d is None else self.step_conditioning(d)
        if context.past_key_values is None:
            hidden = self._joint_expert_pass(context, x, t, step_cond)
        else:
            expert_pass = self._cached_expert_pass
            if self._samples_compiled:
                expert_pass = self._compiled_expert_pass
            hidden = expert_pass(context.prefix_pad_masks, context.past_key_values, x, t, step_cond)
        velocity = self.pi05.action_out_proj(hidden)[..., :width]
        log_var = None
        if self.log_var_head is not None:
            log_var = self.log_var_head(hidden)[..., :width]
        return Prediction(velocity=velocity, log_var=log_var)
