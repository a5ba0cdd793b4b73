"""LeRobot's pi0.5 network (PaliGemma + Gemma action expert) at configurable sizes.

LeRobot 0.6.1 builds ``PaliGemmaWithExpertModel`` only at the two Gemma variants it knows and with a full-size
SigLIP tower (projection width 2048, MLP 4304 hard-coded). The subclasses here keep every LeRobot module and
method (prefix / suffix embedding, AdaRMS time conditioning, the joint and cached forwards, the action in/out
projections, the bf16 policy, the freeze flags) and only take their sizes from a ``Pi05Sizes``. At the full
sizes the Hugging Face configs, parameter names and shapes equal LeRobot's (tested on the meta device), so
pi0.5 checkpoints load key for key.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import torch
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import GemmaConfig, PaliGemmaWithExpertModel, PI05Pytorch
from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM
from torch import nn
from transformers.models.auto import CONFIG_MAPPING

# LeRobot's joint prefix+suffix layer (``compute_layer_complete``) reshapes attention outputs to 8 heads, and
# the VLM and the expert share one attention, so both use 8 query heads and one key/value head.
NUM_HEADS = 8
NUM_KV_HEADS = 1


@dataclass(frozen=True)
class Pi05Sizes:
    """Widths and depths of the VLM (Gemma), the action expert (Gemma) and the SigLIP vision tower."""

    vlm_width: int = 2048
    vlm_depth: int = 18
    vlm_mlp_dim: int = 16_384
    expert_width: int = 1024
    expert_mlp_dim: int = 4096
    head_dim: int = 256
    vision_width: int = 1152
    vision_depth: int = 27
    vision_heads: int = 16
    vision_mlp_dim: int = 4304
    vision_patch_size: int = 14
    vocab_size: int = 257_152
    image_size: int = 224

    def gemma(self, which: Literal["vlm", "expert"]) -> GemmaConfig:
        """LeRobot's Gemma size record for the VLM or the expert (both have ``vlm_depth`` layers)."""
        width, mlp_dim = (
            (self.vlm_width, self.vlm_mlp_dim) if which == "vlm" else (self.expert_width, self.expert_mlp_dim)
        )
        return GemmaConfig(
            width=width,
            depth=self.vlm_depth,
            mlp_dim=mlp_dim,
            num_heads=NUM_HEADS,
            num_kv_heads=NUM_KV_HEADS,
            head_dim=self.head_dim,
        )

    def parameter_estimate(self) -> int:
        """About how many parameters the network at these sizes holds (its linear layers and embeddings).

        Within a few per cent of the built network's count (tested at the tiny and the full sizes), so a config
        can tell a network that is too big to train from random weights before building it.
        """
        width, vision = self.vlm_width, self.vision_width

        def gemma(width: int, mlp_dim: int, adaptive_norms: bool) -> int:
            attention = width * self.head_dim * 2 * (NUM_HEADS + NUM_KV_HEADS)
            modulation = 2 * width * 3 * width if adaptive_norms else 0  # AdaRMS: width -> 3 width, per norm
            return self.vlm_depth * (attention + 3 * width * mlp_dim + modulation)

        patches = (self.image_size // self.vision_patch_size) ** 2
        siglip = self.vision_depth * (4 * vision**2 + 2 * vision * self.vision_mlp_dim)
        siglip += (3 * self.vision_patch_size**2 + patches + width) * vision  # patches, positions, projection
        expert = gemma(self.expert_width, self.expert_mlp_dim, adaptive_norms=True)
        # the embedding, and the VLM's and the expert's output heads
        vocabulary = self.vocab_size * (2 * width + self.expert_width)
        return gemma(width, self.vlm_mlp_dim, adaptive_norms=False) + vocabulary + expert + siglip


FULL_SIZES = Pi05Sizes()  # pi0.5: PaliGemma 3B (gemma_2b + SigLIP So400m/14) + gemma_300m expert

# A pi0.5 with the same structure that builds and runs on a CPU in well under a second (tests, benchmarks).
TINY_SIZES = Pi05Sizes(
    vlm_width=64,
    vlm_depth=2,
    vlm_mlp_dim=128,
    expert_width=32,
    expert_mlp_dim=64,
    head_dim=8,
    vision_width=32,
    vision_depth=1,
    vision_heads=2,
    vision_mlp_dim=64,
    vision_patch_size=8,
    vocab_size=512,
    image_size=32,
)


def paligemma_hf_config(sizes: Pi05Sizes):
    """Build the Hugging Face PaliGemma config of pi0.5's VLM at ``sizes`` (its text model has no AdaRMS)."""
    config = CONFIG_MAPPING["paligemma"]()
    config._vocab_size = sizes.vocab_size  # PaliGemma's legacy vocab attribute, set as LeRobot sets it
    config.image_token_index = sizes.vocab_size
    config.text_config.update(
        {
            "hidden_size": sizes.vlm_width,
            "intermediate_size": sizes.vlm_mlp_dim,
            "num_attention_heads": NUM_HEADS,
            "head_dim": sizes.head_dim,
            "num_hidden_layers": sizes.vlm_depth,
            "num_key_value_heads": NUM_KV_HEADS,
            "hidden_activation": "gelu_pytorch_tanh",
            "dtype": "float32",
            "vocab_size": sizes.vocab_size,
            "use_adarms": False,
            "adarms_cond_dim": None,
        }
    )
    config.vision_config.update(
        {
            "image_size": sizes.image_size,
            "hidden_size": sizes.vision_width,
            "num_hidden_layers": sizes.vision_depth,
            "num_attention_heads": sizes.vision_heads,
            "intermediate_size": sizes.vision_mlp_dim,
            "patch_size": sizes.vision_patch_size,
            "projection_dim": sizes.vlm_width,  # image tokens join the text tokens at the VLM width
            "projector_hidden_act": "gelu_fast",
            "dtype": "float32",
        }
    )
    return config


def expert_hf_config(sizes: Pi05Sizes):
    """Build the Hugging Face Gemma config of pi0.5's action expert (AdaRMS time conditioning on)."""
    return CONFIG_MAPPING["gemma"](
        head_dim=sizes.head_dim,
        hidden_size=sizes.expert_width,
        intermediate_size=sizes.expert_mlp_dim,
        num_attention_heads=NUM_HEADS,
        num_hidden_layers=sizes.vlm_depth,
        num_key_value_heads=NUM_KV_HEADS,
        vocab_size=sizes.vocab_size,
        hidden_activation="gelu_pytorch_tanh",
        dtype="float32",
        use_adarms=True,
        adarms_cond_dim=sizes.expert_width,
    )


class SizedPaliGemmaWithExpert(PaliGemmaWithExpertModel):
    """LeRobot's ``PaliGemmaWithExpertModel`` built from a ``Pi05Sizes`` (all of its methods are inherited)."""

    def __init__(
        self,
        sizes: Pi05Sizes,
        precision: Literal["bfloat16", "float32"] = "float32",
        freeze_vision_encoder: bool = False,
        train_expert_only: bool = False,
    ) -> None:
        nn.Module.__init__(self)  # the parent's __init__ only knows LeRobot's two Gemma variants
        self.sizes = sizes
        self.freeze_vision_encoder = freeze_vision_encoder
        self.train_expert_only = train_expert_only
        self.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=paligemma_hf_config(sizes))
        self.gemma_expert = PiGemmaForCausalLM(config=expert_hf_config(sizes))
        self.gemma_expert.model.embed_tokens = None  # the expert reads action embeddings, never tokens
        self.to_bfloat16_for_selected_params(precision)
        self._set_requires_grad()

    def vision_parameters(self) -> Iterator[nn.Parameter]:
        """Yield the vision tower (SigLIP) and projector's parameters, norms included: what pi0.5 keeps float32."""
        yield from self.paligemma.model.vision_tower.parameters()
        yield from self.paligemma.model.multi_modal_projector.parameters()

    def vision_to(self, dtype: torch.dtype) -> None:
        """Cast the vision tower and projector's parameters to ``dtype``, in place."""
        for parameter in self.vision_parameters():
            parameter.data = parameter.data.to(dtype)

    @property
    def vision_dtype(self) -> torch.dtype:
        """The vision tower's dtype (read off its patch embedding, a convolution the int8 prefix keeps float)."""
        return self.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight.dtype

    def embed_image(self, image: torch.Tensor) -> torch.Tensor:
        """LeRobot's image embedding, which feeds the tower float32, or in the tower's dtype when it is not."""
        if self.vision_dtype == torch.float32:
            return super().embed_image(image)
        features = self.paligemma.model.get_image_features(image.to(self.vision_dtype)).pooler_output
        return features.to(image.dtype)


class SizedPI05(PI05Pytorch):
    """LeRobot's ``PI05Pytorch`` (prefix/suffix embedding, projections, denoise step) at ``sizes``.

    Parameter names equal LeRobot's, so ``state_dict()`` keys are a pi0.5 checkpoint's without ``model.``.
    """

    def __init__(self, config: PI05Config, sizes: Pi05Sizes) -> None:
        nn.Module.__init__(self)  # the parent's __init__ only knows LeRobot's two Gemma variants
        self.config = config
        self.rtc_processor = None
        self.paligemma_with_expert = SizedPaliGemmaWithExpert(
            sizes,
            precision=config.dtype,
            freeze_vision_encoder=config.freeze_vision_encoder,
            train_expert_only=config.train_expert_only,
        )
        width = sizes.expert_width
        self.action_in_proj = nn.Linear(config.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(width, width)
        self.time_mlp_out = nn.Linear(width, width)
        self.gradient_checkpointing_enabled = False
        # pi0.5 runs its cached passes with eager attention on the additive 4-d masks it builds; fix it here
        # instead of on the first sample so that training and inference always use the same kernel.
        pwe = self.paligemma_with_expert
        for model in (pwe.paligemma.model.language_model, pwe.gemma_expert.model):
            model.config._attn_implementation = "eager"

    @property
    def uses_bfloat16(self) -> bool:
        """Whether the Gemma layers run in bfloat16 (``dtype=bfloat16``)."""
        layer = self.paligemma_with_expert.paligemma.model.language_model.layers[0]
        return layer.self_attn.q_proj.weight.dtype == torch.bfloat16
