"""``lite``: a compact VLA-shaped backbone that trains from scratch on a CPU.

Observation encoder (run once per chunk): per-camera CNN (or torchvision ResNet-18) patch tokens, one robot
state token, byte-level task tokens, mixed by a transformer encoder -> context tokens (B, N, D).
Action expert (run once per NFE): a transformer over the H action tokens, time-conditioned by adaptive
layer norm, cross-attending to the cached context; a velocity head, plus what the method's ``ExpertSpec``
asks for: a log-variance head, and a step-size input (d embedded like t, through a zero-initialised MLP, and
added to the adaptive-layer-norm conditioning, so that it changes nothing until it is trained).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from lerobot.utils.constants import OBS_ENV_STATE, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn

from ..configuration_cfvla import CFVLAConfig
from ..images import resize_square
from ..methods.base import ExpertSpec, Prediction
from .base import Backbone, camera_images

BYTE_VOCAB_SIZE = 257  # 0 = padding, 1..256 = UTF-8 bytes + 1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class LiteContext:
    """Cached observation encoding, with each expert block's cross-attention keys and values of it."""

    tokens: Tensor  # (B, N, D)
    padding: Tensor  # (B, N) True where a token is padding
    cross_kv: tuple[tuple[Tensor, Tensor], ...]  # per expert block: keys, values (B, heads, N, D / heads)


def _require(batch: dict, key: str) -> Tensor:
    if key in batch:
        return batch[key]
    if OBS_LANGUAGE_TOKENS not in batch:  # the preprocessor writes the task tokens: it did not run
        raise KeyError(
            f"The batch has no '{key}'. Run the policy's preprocessor (make_pre_post_processors) on raw "
            f"observations before calling the policy; got keys {sorted(batch)}."
        )
    raise KeyError(
        f"The batch has no '{key}', one of the policy's input features (config.input_features): the env or dataset "
        f"does not provide it (got {sorted(batch)}). Evaluate on one that does: for a checkpoint trained on "
        "MetaWorld's state, --env.type=metaworld_fast --env.obs_type=environment_state_agent_pos; for cfvla_gates "
        "trained with closed gates, --env.closure_prob, and not --env.closure_hidden; or rename a key with "
        '--rename_map=\'{"<your key>": "<trained key>"}\'.'
    )


class ConvEncoder(nn.Module):
    """Four stride-2 conv blocks: (B, C, S, S) -> (B, D, S/16, S/16)."""

    def __init__(self, in_channels: int, dim: int) -> None:
        super().__init__()
        widths = [32, 64, 128, dim]
        layers: list[nn.Module] = []
        prev = in_channels
        for i, width in enumerate(widths):
            layers += [
                nn.Conv2d(prev, width, kernel_size=5 if i == 0 else 3, stride=2, padding=2 if i == 0 else 1),
                nn.GroupNorm(8, width),
                nn.SiLU(),
            ]
            prev = width
        self.net = nn.Sequential(*layers)
        self.downsample = 16

    def forward(self, images: Tensor) -> Tensor:
        return self.net((images - 0.5) / 0.5)


class ResNetEncoder(nn.Module):
    """torchvision ResNet-18 trunk (no download unless ``pretrained``): (B, 3, S, S) -> (B, D, S/32, S/32)."""

    def __init__(self, in_channels: int, dim: int, pretrained: bool) -> None:
        super().__init__()
        import torchvision

        if in_channels != 3:
            raise ValueError(f"lite_vision_encoder=resnet18 needs RGB images, got {in_channels} channels.")
        weights = torchvision.models.ResNet18_Weights.DEFAULT if pretrained else None
        resnet = torchvision.models.resnet18(weights=weights)
        self.trunk = nn.Sequential(*list(resnet.children())[:-2])
        self.proj = nn.Conv2d(512, dim, kernel_size=1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.downsample = 32

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(self.trunk((images - self.mean) / self.std))


def trim_trailing_padding(token_ids: Tensor, token_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Drop the token columns that are padding in every row of the batch, past the last real token.

    The tokenizer pads every task to ``lite_max_task_tokens`` (128) bytes; a 27-byte task would otherwise
    run the encoder over 101 padded positions. Padded positions are masked as attention keys and never
    read, so the real tokens' encodings are unchanged (up to float rounding).
    """
    used = token_mask.any(dim=0)  # (L,)
    if bool(used.all()):
        return token_ids, token_mask
    length = int(used.nonzero().max()) + 1 if bool(used.any()) else 1
    return token_ids[:, :length], token_mask[:, :length]


def time_embedding(t: Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> Tensor:
    """Sinusoidal embedding of t in [0, 1]: (B,) -> (B, dim), periods spaced geometrically."""
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = 2 * math.pi * t.float()[:, None] / period[None, :]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


class ExpertBlock(nn.Module):
    """Self-attention over action tokens, cross-attention to the context, MLP; adaLN time modulation."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim)
        )
        self.modulation = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def _heads(self, x: Tensor) -> Tensor:
        """(B, L, D) -> (B, heads, L, D / heads)."""
        return x.unflatten(-1, (self.cross_attn.num_heads, -1)).transpose(1, 2)

    def context_kv(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """Project the context to the cross-attention's keys and values, once per observation encoding.

        They are ``cross_attn``'s own key/value projections (its ``in_proj`` rows D:2D and 2D:3D), so the
        weights and checkpoints are those of ``nn.MultiheadAttention``; every NFE (and, in training, every
        pass of the method's loss) reuses them instead of projecting the context again.
        """
        dim = tokens.shape[-1]
        weight, bias = self.cross_attn.in_proj_weight, self.cross_attn.in_proj_bias
        keys = nn.functional.linear(tokens, weight[dim : 2 * dim], bias[dim : 2 * dim])
        values = nn.functional.linear(tokens, weight[2 * dim :], bias[2 * dim :])
        return self._heads(keys), self._heads(values)

    def _cross_attention(self, h: Tensor, kv: tuple[Tensor, Tensor], padding: Tensor) -> Tensor:
        """``cross_attn(h, context, context, key_padding_mask=padding)`` on the cached keys and values."""
        dim = h.shape[-1]
        attn = self.cross_attn
        query = self._heads(nn.functional.linear(h, attn.in_proj_weight[:dim], attn.in_proj_bias[:dim]))
        out = nn.functional.scaled_dot_product_attention(
            query,
            *kv,
            attn_mask=~padding[:, None, None, :],  # True = attend
            dropout_p=attn.dropout if self.training else 0.0,
        )
        return attn.out_proj(out.transpose(1, 2).flatten(2))

    def forward(self, x: Tensor, cond: Tensor, kv: tuple[Tensor, Tensor], padding: Tensor) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond)[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + (1 + gate1) * self.self_attn(h, h, h, need_weights=False)[0]
        x = x + self._cross_attention(self.norm2(x), kv, padding)
        h = self.norm3(x) * (1 + scale2) + shift2
        return x + (1 + gate2) * self.mlp(h)


class LiteBackbone(Backbone):
    """Compact vision-language-state encoder + time-conditioned action-expert transformer."""

    def __init__(
        self, config: CFVLAConfig, action_dim: int, spec: ExpertSpec, load_initial_weights: bool = True
    ) -> None:
        super().__init__()
        dim = config.lite_dim
        self.spec = spec
        self.action_dim = action_dim
        self.chunk_size = config.chunk_size
        self.image_size = config.lite_image_size
        self.image_keys = sorted(config.image_features)
        self.state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in (config.input_features or {})]

        self.vision = nn.ModuleDict()
        for i, key in enumerate(self.image_keys):
            channels = config.image_features[key].shape[0]
            if config.lite_vision_encoder == "resnet18":
                pretrained = config.lite_pretrained_vision_weights and load_initial_weights
                encoder = ResNetEncoder(channels, dim, pretrained)
            else:
                encoder = ConvEncoder(channels, dim)
            self.vision[str(i)] = encoder
        num_patches = self._num_patches()
        self.image_pos = nn.Parameter(torch.randn(max(1, len(self.image_keys)), num_patches, dim) * 0.02)
        self.state_proj = nn.ModuleDict(
            {str(i): nn.Linear(config.input_features[k].shape[0], dim) for i, k in enumerate(self.state_keys)}
        )
        self.state_type = nn.Parameter(torch.randn(max(1, len(self.state_keys)), dim) * 0.02)
        self.token_embed = nn.Embedding(BYTE_VOCAB_SIZE, dim, padding_idx=0)
        self.token_pos = nn.Parameter(torch.randn(config.lite_max_task_tokens, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(
            dim,
            config.lite_heads,
            int(dim * config.lite_mlp_ratio),
            config.lite_dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, config.lite_encoder_layers, enable_nested_tensor=False)
        self.encoder_norm = nn.LayerNorm(dim)

        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.randn(config.chunk_size, dim) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(
            ExpertBlock(dim, config.lite_heads, config.lite_mlp_ratio, config.lite_dropout)
            for _ in range(config.lite_expert_layers)
        )
        self.out_norm = nn.LayerNorm(dim)
        self.velocity_head = nn.Linear(dim, action_dim)
        self.log_var_head: nn.Linear | None = None
        if spec.log_var_init is not None:
            # Start the predicted log-variance at the spec's value everywhere.
            self.log_var_head = nn.Linear(dim, action_dim)
            nn.init.zeros_(self.log_var_head.weight)
            nn.init.constant_(self.log_var_head.bias, spec.log_var_init)
        self.step_mlp: nn.Sequential | None = None
        if spec.step_size_input:
            self.step_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
            nn.init.zeros_(self.step_mlp[2].weight)
            nn.init.zeros_(self.step_mlp[2].bias)

    @classmethod
    def method_specific_prefixes(cls) -> tuple[str, ...]:
        return ("log_var_head.", "step_mlp.")

    def peft_target_modules(self) -> str | None:
        # the action expert's Linear layers: its blocks' MLPs and modulations, the action/time projections
        return r"(blocks\.\d+\.(mlp\.(0|3)|modulation)|action_in|time_mlp\.(0|2)|velocity_head)"

    def peft_ineffective_targets(self) -> dict[str, str]:
        names = super().peft_ineffective_targets()
        for i in range(len(self.blocks)):
            names.pop(f"blocks.{i}.cross_attn.out_proj")  # ExpertBlock._cross_attention calls it as a module
            names[f"blocks.{i}.cross_attn"] = (
                "the expert reads this attention's in_proj weight itself (its keys and values are computed once per "
                "observation encoding, LiteContext.cross_kv), so an adapter wrapping the attention module never runs"
            )
        return names

    def spec_parameters(self) -> dict[str, str]:
        names: dict[str, str] = {}
        if self.log_var_head is not None:
            names |= {"log_var_head.weight": "zeros", "log_var_head.bias": f"{self.spec.log_var_init:.4f}"}
        if self.step_mlp is not None:
            names |= {
                f"step_mlp.{k}": "zeros" if k.startswith("2.") else "default"
                for k in self.step_mlp.state_dict()
            }
        return names

    @torch.no_grad()
    def _num_patches(self) -> int:
        """Tokens per camera, measured with one tiny dry run of the (first) image encoder."""
        if not self.image_keys:
            return 1
        encoder = self.vision["0"]
        channels = next(m for m in encoder.modules() if isinstance(m, nn.Conv2d)).in_channels
        probe = torch.zeros(1, channels, self.image_size, self.image_size)
        was_training = encoder.training
        encoder.eval()  # keep BatchNorm running statistics untouched by the probe
        patches = int(encoder(probe).shape[-2:].numel())
        encoder.train(was_training)
        return patches

    def _image_tokens(self, batch: dict) -> list[Tensor]:
        tokens = []
        given = camera_images(batch, self.image_keys)
        for i, key in enumerate(self.image_keys):
            images = resize_square(given[key], self.image_size)  # (B, C, H, W) in [0, 1]
            features = self.vision[str(i)](images)  # (B, D, g, g)
            tokens.append(features.flatten(2).transpose(1, 2) + self.image_pos[i])
        return tokens

    def encode(self, batch: dict) -> LiteContext:
        """Images + state + task tokens -> (B, N, D) context and its padding mask."""
        token_ids = _require(batch, OBS_LANGUAGE_TOKENS)  # (B, L)
        token_mask = _require(batch, OBS_LANGUAGE_ATTENTION_MASK).bool()  # (B, L)
        token_ids, token_mask = trim_trailing_padding(token_ids, token_mask)
        parts = self._image_tokens(batch)
        for i, key in enumerate(self.state_keys):
            state = _require(batch, key)  # (B, S)
            parts.append((self.state_proj[str(i)](state) + self.state_type[i])[:, None])
        length = token_ids.shape[1]
        parts.append(self.token_embed(token_ids) + self.token_pos[:length])
        tokens = torch.cat(parts, dim=1)
        batch_size, num_obs = tokens.shape[0], tokens.shape[1] - length
        obs_pad = torch.zeros(batch_size, num_obs, dtype=torch.bool, device=tokens.device)
        padding = torch.cat([obs_pad, ~token_mask], dim=1)
        tokens = self.encoder_norm(self.encoder(tokens, src_key_padding_mask=padding))
        cross_kv = tuple(block.context_kv(tokens) for block in self.blocks)
        return LiteContext(tokens=tokens, padding=padding, cross_kv=cross_kv)

    def select(self, context: LiteContext, index: Tensor) -> LiteContext:
        return LiteContext(
            tokens=context.tokens[index],
            padding=context.padding[index],
            cross_kv=tuple((keys[index], values[index]) for keys, values in context.cross_kv),
        )

    def predict(self, context: LiteContext, x: Tensor, t: Tensor, d: Tensor | None = None) -> Prediction:
        """Run the action expert at (context, x (B, H, A), t (B,)[, step size d (B,)])."""
        self._check_step_input(d)
        dim = self.action_pos.shape[-1]
        cond = self.time_mlp(time_embedding(t, dim).to(x.dtype))  # (B, D)
        if d is not None:
            cond = cond + self.step_mlp(time_embedding(d, dim).to(x.dtype))
        h = self.action_in(x) + self.action_pos[: x.shape[1]] + cond[:, None]
        for block, kv in zip(self.blocks, context.cross_kv, strict=True):
            h = block(h, cond, kv, context.padding)
        h = self.out_norm(h)
        log_var = self.log_var_head(h) if self.log_var_head is not None else None
        return Prediction(velocity=self.velocity_head(h), log_var=log_var)
