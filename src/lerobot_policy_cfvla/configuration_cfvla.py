"""Configuration of the CF-VLA policy: every part of the method and every ablation is a field here.

Time convention (shared with pi0 / pi0.5): ``x_t = t * noise + (1 - t) * action``; t=1 is noise, t=0 is data.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.optim.optimizers import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from .methods import METHODS as METHOD_REGISTRY
from .methods import CFSettings, FlowSettings, MIPSettings, ShortcutSettings, settings_from
from .methods.shortcut import SHORTCUT_TARGETS

logger = logging.getLogger(__name__)

METHODS = tuple(METHOD_REGISTRY)
# The method defaults are written once, in each method's settings dataclass; the config fields take them.
CF, FLOW, MIP, SHORTCUT = CFSettings(), FlowSettings(), MIPSettings(), ShortcutSettings()
BACKBONES = ("lite", "pi05")
COARSE_INPUTS = ("gaussian", "zeros")
COARSE_INFERENCE = ("sample", "mean")
RECIPES = ("paper", "release")
# the methods whose sampler starts from the drawn noise, so that sampling_noise_scale means something
NOISE_SCALED_METHODS = ("flow", "shortcut")


def _method_fields() -> tuple[dict[str, tuple[str, ...]], dict[str, object]]:
    """``({field: the methods that read it}, {field: its default})`` from the methods' settings dataclasses.

    ``recipe`` counts as a CF field: it fills CF's coarse and fine settings.
    """
    readers: dict[str, tuple[str, ...]] = {"recipe": ("cf",)}
    defaults: dict[str, object] = {"recipe": "paper"}
    for method, (_, settings_class) in METHOD_REGISTRY.items():
        settings = settings_class()
        for f in fields(settings_class):
            readers[f.name] = (*readers.get(f.name, ()), method)
            defaults.setdefault(f.name, getattr(settings, f.name))
    return readers, defaults


METHOD_FIELD_READERS, METHOD_FIELD_DEFAULTS = _method_fields()


def backbone_of(name: str) -> str | None:
    """Return the backbone whose setting the config field ``name`` is (``<backbone>_*``), or None if shared."""
    owner = name.split("_", 1)[0]
    return owner if owner in BACKBONES else None


EMPTY_CAMERA_TAG = (
    "empty_camera"  # pi05_empty_cameras adds observation.images.empty_camera_<i> (always padding)
)
LITE_VISION_ENCODERS = ("cnn", "resnet18")
PI05_DTYPES = ("float32", "bfloat16")
# The fields that size the pi05 network (each >= 1; a checkpoint's weights fit only its saved values).
PI05_SIZE_FIELDS = (
    "pi05_vlm_width",
    "pi05_vlm_depth",
    "pi05_vlm_mlp_dim",
    "pi05_expert_width",
    "pi05_expert_mlp_dim",
    "pi05_head_dim",
    "pi05_vision_width",
    "pi05_vision_depth",
    "pi05_vision_heads",
    "pi05_vision_mlp_dim",
    "pi05_vision_patch_size",
    "pi05_vocab_size",
    "pi05_image_size",
    "pi05_max_state_dim",
)
PI05_COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
# Attention kernels of the Gemma passes that read or build a KV cache (transformers' names)
PI05_ATTENTION_KERNELS = ("eager", "sdpa")

# Values the paper's public release uses where the paper leaves a choice open (see README, "Paper vs release").
RELEASE_RECIPE = {"coarse_input": "zeros", "coarse_inference": "mean", "fine_step_size": "fine_time"}
PAPER_RECIPE = {"coarse_input": "gaussian", "coarse_inference": "sample", "fine_step_size": 1.0}


class DefaultNormalization(dict):
    """The ``normalization_mapping`` default: a backbone may replace it with its own (pi05: quantiles).

    A mapping given on the command line or read from a saved config is a plain dict and is kept as it is.
    """


def _default_normalization() -> DefaultNormalization:
    return DefaultNormalization(
        {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,  # observation.environment_state, normalised like the state
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )


# pi0.5 normalises state and action by their 1% / 99% quantiles (to [-1, 1], which its state prompt assumes).
PI05_NORMALIZATION = {
    "VISUAL": NormalizationMode.IDENTITY,
    "STATE": NormalizationMode.QUANTILES,
    "ENV": NormalizationMode.IDENTITY,  # pi0.5 does not read observation.environment_state
    "ACTION": NormalizationMode.QUANTILES,
}


# Backbones whose default normalisation is not MEAN_STD (a mapping set explicitly always wins).
NORMALIZATION_DEFAULTS = {"pi05": PI05_NORMALIZATION}


# Per-backbone optimiser defaults. lite trains from scratch; pi05 fine-tunes pi0.5 with the paper's lr 5e-5
# (60k steps; LeRobot shortens the schedule when --steps is smaller) and pi0.5's weight decay and warm-up.
OPTIMIZER_DEFAULTS = {
    "lite": {
        "optimizer_lr": 3e-4,
        "optimizer_weight_decay": 1e-4,
        "scheduler_warmup_steps": 500,
        "scheduler_decay_steps": 30_000,
        "scheduler_decay_lr": 3e-5,
    },
    "pi05": {
        "optimizer_lr": 5e-5,
        "optimizer_weight_decay": 1e-2,
        "scheduler_warmup_steps": 1_000,
        "scheduler_decay_steps": 60_000,
        "scheduler_decay_lr": 5e-6,
    },
}


def _flag(value: object) -> str:
    """``value`` as a draccus command-line value (null, true/false, the number or string)."""
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def _choice(name: str, value: object, choices: tuple) -> None:
    if value not in choices:
        raise ValueError(f"Unknown {name} {value!r}. Choose one of {list(choices)}: --policy.{name}=<value>.")


@PreTrainedConfig.register_subclass("cfvla")
@dataclass
class CFVLAConfig(PreTrainedConfig):
    """CF-VLA: coarse-to-fine two-step action generation (see README for each field)."""

    # --- Inputs / outputs -------------------------------------------------------------------------
    n_obs_steps: int = 1
    chunk_size: int = 50
    n_action_steps: int = 50
    max_action_dim: int = 32
    # lite: MEAN_STD for state/action; pi05: QUANTILES (pi0.5's). A mapping set explicitly always wins.
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=_default_normalization)
    task_when_missing: str | None = None

    # --- Network ----------------------------------------------------------------------------------
    backbone: str = "pi05"  # the paper's setup; "lite" for CPU-scale training from scratch

    # --- Method -----------------------------------------------------------------------------------
    method: str = "cf"
    # flow / shortcut steps; null: the method's default (flow 10, shortcut shortcut_map_nfe or 2), chosen anew when
    # a checkpoint is loaded with another method (`inference_steps` is the value used)
    num_inference_steps: int | None = None
    # flow / shortcut: the sampler starts from N(0, sampling_noise_scale^2) noise; 1 is the trained distribution,
    # below 1 a temperature that samples nearer the centre of each mode (README, Every config field)
    sampling_noise_scale: float = 1.0
    recipe: str = "paper"
    # Real-time chunking (LeRobot's RTC guidance of the Euler sampler), method=flow only; set by lerobot-rollout's
    # RTC inference (policy.config.rtc_config = ...; policy.init_rtc_processor()) or by hand. None: off.
    rtc_config: RTCConfig | None = None

    # CF coarse stage (t = 1)
    coarse_input: str | None = None
    coarse_inference: str | None = None
    noise_variance: float = CF.noise_variance
    kl_weight: float = CF.kl_weight
    variance_modeling: bool = CF.variance_modeling
    detach_coarse_sample: bool = CF.detach_coarse_sample
    log_var_min: float = CF.log_var_min
    log_var_max: float = CF.log_var_max

    # CF fine stage (t = t_f)
    fine_time: float = CF.fine_time
    fine_step_size: float | str | None = None
    refinement: bool = CF.refinement

    # CF stepwise training
    phase1_steps: int = CF.phase1_steps
    force_phase: int | None = CF.force_phase
    proxy_weight: float = CF.proxy_weight
    phase1_log_var_weight: float = CF.phase1_log_var_weight
    trained_phase: int | None = (
        None  # written when a checkpoint is saved: the CF phase it reached (read-only)
    )
    # written when a checkpoint is saved: the optimizer steps taken; read only to restore the step counter of a
    # LoRA/PEFT adapter, whose files hold none (a full checkpoint's counter is in model.safetensors)
    trained_steps: int | None = None

    # flow baseline (the time sampling is also shortcut's flow-matching part)
    flow_time_beta_alpha: float = FLOW.flow_time_beta_alpha
    flow_time_beta_beta: float = FLOW.flow_time_beta_beta

    # MIP baseline
    mip_fine_time: float = MIP.mip_fine_time

    # shortcut (flow map, NFE = num_inference_steps)
    shortcut_targets: str = SHORTCUT.shortcut_targets
    shortcut_map_fraction: float = SHORTCUT.shortcut_map_fraction
    shortcut_grid: int = SHORTCUT.shortcut_grid
    # K: learn only the flow-map step 1/K that K-step sampling takes; null: every step 1, 1/2, ..., 2/grid
    shortcut_map_nfe: int | None = SHORTCUT.shortcut_map_nfe
    shortcut_teacher_path: str | None = SHORTCUT.shortcut_teacher_path
    shortcut_teacher_steps: int = SHORTCUT.shortcut_teacher_steps
    # the network's own flow-map targets computed with the EMA of its weights (needs ema_decay; Frans et al.)
    shortcut_ema_targets: bool = SHORTCUT.shortcut_ema_targets

    # --- lite backbone ----------------------------------------------------------------------------
    lite_dim: int = 192
    lite_heads: int = 4
    lite_encoder_layers: int = 2
    lite_expert_layers: int = 2
    lite_mlp_ratio: float = 4.0
    lite_dropout: float = 0.0
    lite_image_size: int = 96
    lite_vision_encoder: str = "cnn"
    lite_pretrained_vision_weights: bool = False
    lite_max_task_tokens: int = 128  # UTF-8 bytes of the task kept (LIBERO's longest is ~86)

    # --- pi05 backbone ----------------------------------------------------------------------------
    # LeRobot's pi0.5 (PaliGemma + Gemma action expert with AdaRMS). Sizes default to pi0.5's; smaller ones build
    # a structurally identical network (tests, CPU). The VLM and the expert have 8 query heads, 1 KV head.
    pi05_weights: str | None = None  # pi0.5 checkpoint (hub id or local dir) to initialise a fresh model from
    # allow a pi05 network of over 1B parameters from random weights (no pi05_weights)
    pi05_from_scratch: bool = False
    pi05_vlm_width: int = 2048
    pi05_vlm_depth: int = 18  # also the expert's depth (the two share every attention layer)
    pi05_vlm_mlp_dim: int = 16_384
    pi05_expert_width: int = 1024
    pi05_expert_mlp_dim: int = 4096
    pi05_head_dim: int = 256
    pi05_vision_width: int = 1152
    pi05_vision_depth: int = 27
    pi05_vision_heads: int = 16
    pi05_vision_mlp_dim: int = 4304
    pi05_vision_patch_size: int = 14
    pi05_vocab_size: int = 257_152
    pi05_image_size: int = 224  # square; images are resized with padding (aspect kept), as pi0.5 does
    pi05_empty_cameras: int = 0  # extra all-padding camera slots (pi0.5's empty_cameras)
    pi05_tokenizer_name_or_path: str = "google/paligemma-3b-pt-224"  # hub id or local directory
    pi05_tokenizer_max_length: int = 200
    pi05_max_state_dim: int = 32
    pi05_dtype: str = "float32"  # or "bfloat16" (vision tower and norms stay float32, as in pi0.5)
    # "bfloat16": the vision tower and projector too (approximate, for inference; pi0.5 keeps them float32)
    pi05_vision_dtype: str = "float32"
    pi05_gradient_checkpointing: bool = False
    pi05_freeze_vision_encoder: bool = False
    pi05_train_expert_only: bool = False
    pi05_min_period: float = 4e-3  # sinusoidal time embedding periods
    pi05_max_period: float = 4.0
    pi05_compile_sampler: bool = False  # torch.compile the expert pass (static shapes)
    pi05_compile_mode: str = "reduce-overhead"  # CUDA graphs on CUDA
    # Exact sampling shortcuts (same actions as LeRobot's path; README, Every config field):
    pi05_read_only_prefix_cache: bool = True  # expert passes read the prefix KV cache instead of copying it
    pi05_reuse_time_conditioning: bool = (
        True  # AdaRMS projections of a repeated (t, d) computed once (no-grad)
    )
    # the prefix pass skips prompt positions (and padding cameras) that are padding in every row of the batch
    pi05_drop_prefix_padding: bool = True
    # the float32 vision tower and projector's linear layers run oneDNN with packed weights on a CPU when nothing
    # needs autograd (exact up to float32 rounding; a packed copy of their weights, ~1.7 GB at full size)
    pi05_packed_vision: bool = True
    # the attention kernel of the cached Gemma passes (prefix, expert sampling): LeRobot's "eager" or "sdpa"
    pi05_attention: str = "eager"
    # Approximate, CPU inference only (README, Every config field): prefix linear layers in dynamic int8
    pi05_int8_prefix: bool = False
    # --- end pi05 backbone ------------------------------------------------------------------------

    # --- Optimisation -----------------------------------------------------------------------------
    # Fields left at null take the backbone's default (OPTIMIZER_DEFAULTS); values set explicitly win.
    optimizer_lr: float | None = None
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float | None = None
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int | None = None
    scheduler_decay_steps: int | None = None
    scheduler_decay_lr: float | None = None
    # EMA of the trained weights, used for sampling (null: none). b_n = min(ema_decay, n / (n + 10)) at step n;
    # it keeps a second copy of the trained weights in memory and in model.safetensors (README, Every config field)
    ema_decay: float | None = None

    def __post_init__(self) -> None:
        try:
            self._resolve_and_validate()
        except ValueError as e:
            # lerobot-train / lerobot-eval parse the config with draccus, which replaces this message with
            # "Couldn't instantiate class CFVLAConfig using the given arguments": log it so that the user sees it.
            logger.error(f"Invalid --policy settings: {e}")
            raise

    def _resolve_and_validate(self) -> None:
        super().__post_init__()
        _choice("backbone", self.backbone, BACKBONES)
        if self.backbone in NORMALIZATION_DEFAULTS and isinstance(
            self.normalization_mapping, DefaultNormalization
        ):
            self.normalization_mapping = dict(NORMALIZATION_DEFAULTS[self.backbone])
        for name, value in OPTIMIZER_DEFAULTS[self.backbone].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        _choice("method", self.method, METHODS)
        _choice("recipe", self.recipe, RECIPES)
        recipe = RELEASE_RECIPE if self.recipe == "release" else PAPER_RECIPE
        # Fields left unset take the recipe's value; fields set explicitly win over the recipe.
        if self.coarse_input is None:
            self.coarse_input = recipe["coarse_input"]
        if self.coarse_inference is None:
            self.coarse_inference = recipe["coarse_inference"]
        if self.fine_step_size is None:
            self.fine_step_size = recipe["fine_step_size"]
        if self.fine_step_size == "fine_time":
            self.fine_step_size = self.fine_time
        self._validate()

    def _validate(self) -> None:
        if self.rtc_config is not None and self.rtc_config.enabled and self.method != "flow":
            raise ValueError(
                f"rtc_config (real-time chunking) works with method=flow only, got method={self.method!r}: RTC "
                "guides the steps of an Euler sampler; CF and MIP take two fixed passes and the shortcut's "
                "flow-map steps are not what RTC's guidance assumes. Set rtc_config=null, or use a flow checkpoint."
            )
        _choice("coarse_input", self.coarse_input, COARSE_INPUTS)
        _choice("coarse_inference", self.coarse_inference, COARSE_INFERENCE)
        _choice("lite_vision_encoder", self.lite_vision_encoder, LITE_VISION_ENCODERS)
        if not 0.0 < self.fine_time < 1.0:
            raise ValueError(
                f"fine_time (t_f) must lie in (0, 1), got {self.fine_time}. The release uses 0.1."
            )
        if not 0.0 < self.mip_fine_time < 1.0:
            raise ValueError(f"mip_fine_time must lie in (0, 1), got {self.mip_fine_time}.")
        try:
            self.fine_step_size = float(self.fine_step_size)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"fine_step_size must be a number in (0, 1] or 'fine_time', got {self.fine_step_size!r}."
            ) from e
        if not 0.0 < self.fine_step_size <= 1.0:
            raise ValueError(
                f"fine_step_size must lie in (0, 1], got {self.fine_step_size}. 1.0 removes the whole predicted "
                "residual (consistent with the fine loss); 'fine_time' reproduces the release."
            )
        if not self.noise_variance > 0.0:
            raise ValueError(
                f"noise_variance (sigma_noise^2) must be positive, got {self.noise_variance}. "
                "The release uses 1/81 = 0.0123."
            )
        for name in ("kl_weight", "proxy_weight", "phase1_log_var_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.log_var_min >= self.log_var_max:
            raise ValueError(
                f"log_var_min ({self.log_var_min}) must be below log_var_max ({self.log_var_max})."
            )
        if self.num_inference_steps is not None and self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1 (or null), got {self.num_inference_steps}.")
        self._validate_noise_scale()
        self._validate_shortcut()
        self._warn_other_method_settings()
        if self.phase1_steps < 0:
            raise ValueError(f"phase1_steps must be >= 0 (0 skips the warm-up), got {self.phase1_steps}.")
        if self.force_phase not in (None, 1, 2):
            raise ValueError(f"force_phase must be 1, 2 or null, got {self.force_phase}.")
        if self.method in ("cf", "mip") and self.num_inference_steps not in (None, FLOW.num_inference_steps):
            logger.warning(
                f"num_inference_steps={self.num_inference_steps} has no effect with method={self.method}, which "
                "samples with its own fixed passes; it sets the step count of method=flow and method=shortcut."
            )
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}.")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must lie in [1, chunk_size={self.chunk_size}]: "
                "a chunk cannot serve more actions than it predicts."
            )
        if self.n_obs_steps != 1:
            raise ValueError(
                f"CF-VLA conditions on the current observation only: n_obs_steps must be 1, got {self.n_obs_steps}."
            )
        if self.lite_dim % 8 != 0:
            raise ValueError(
                f"lite_dim must be a multiple of 8 (GroupNorm groups of the CNN), got {self.lite_dim}."
            )
        if self.lite_heads < 1:
            raise ValueError(f"lite_heads must be >= 1, got {self.lite_heads}.")
        if self.lite_dim % self.lite_heads != 0:
            raise ValueError(
                f"lite_dim ({self.lite_dim}) must be divisible by lite_heads ({self.lite_heads})."
            )
        for name in ("lite_encoder_layers", "lite_expert_layers", "lite_image_size", "lite_max_task_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        if not 0.0 <= self.lite_dropout < 1.0:
            raise ValueError(f"lite_dropout must lie in [0, 1) (a probability), got {self.lite_dropout}.")
        if self.lite_pretrained_vision_weights and (self.backbone, self.lite_vision_encoder) != (
            "lite",
            "resnet18",
        ):
            missing = " ".join(
                f"--policy.{name}={want}"
                for name, want in (("backbone", "lite"), ("lite_vision_encoder", "resnet18"))
                if getattr(self, name) != want
            )
            raise ValueError(
                "lite_pretrained_vision_weights loads ImageNet weights into the lite backbone's resnet18 encoder, "
                f"but backbone={self.backbone} with lite_vision_encoder={self.lite_vision_encoder} has none to "
                f"load: add {missing}, or unset it."
            )
        if not self.optimizer_lr > 0 or not self.scheduler_decay_lr >= 0:
            raise ValueError(
                f"optimizer_lr must be > 0 and scheduler_decay_lr >= 0, got {self.optimizer_lr}, "
                f"{self.scheduler_decay_lr}."
            )
        if self.task_when_missing is not None and not self.task_when_missing.strip():
            raise ValueError("task_when_missing must be a non-empty instruction or null.")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(
                f"ema_decay must lie in (0, 1) (the average's horizon is 1 / (1 - ema_decay) steps, e.g. 0.99 for "
                f"100) or be null for no EMA, got {self.ema_decay}."
            )
        if self.ema_decay is not None and self.use_peft:
            raise ValueError(
                f"ema_decay={self.ema_decay} with a PEFT adapter: the adapter holds no EMA of the weights, and an "
                "average of the frozen base would change nothing. Unset ema_decay (--policy.ema_decay=null)."
            )
        self._validate_pi05()

    @property
    def inference_steps(self) -> int | None:
        """The steps the sampler takes: ``num_inference_steps``, or the method's default; None for cf and mip."""
        settings = settings_from(METHOD_REGISTRY[self.method][1], self)
        return getattr(settings, "num_inference_steps", None)

    def _warn_other_method_settings(self) -> None:
        """Log the settings only other methods read that are set away from their defaults: they have no effect.

        A warning, not an error: a checkpoint loaded with another method (``--policy.method=...``) keeps its old
        method's values in its config.json. ``num_inference_steps`` is warned about on its own, and the shortcut
        teacher, EMA-target and map-NFE fields are refused in ``_validate_shortcut``.
        """
        unread = {
            name: ", ".join(methods)
            for name, methods in METHOD_FIELD_READERS.items()
            if self.method not in methods
            and name != "num_inference_steps"
            and getattr(self, name) != METHOD_FIELD_DEFAULTS[name]
        }
        if unread:
            listed = "; ".join(
                ", ".join(f"{name}={getattr(self, name)!r}" for name, m in unread.items() if m == methods)
                + f" (read by method={methods})"
                for methods in dict.fromkeys(unread.values())
            )
            logger.warning(
                f"{listed}: settings of other methods, which have no effect with method={self.method} (a "
                "checkpoint loaded with another method keeps its old one's values, unused). Unset them, or pass "
                "the method that reads them if they were meant for this run."
            )

    def _refuse_other_backbone_settings(self) -> None:
        """Refuse a ``<backbone>_*`` field of another backbone set away from its default: it would be ignored."""
        changed: dict[str, list] = {}
        for f in fields(self):
            owner = backbone_of(f.name)
            if owner not in (None, self.backbone) and getattr(self, f.name) != f.default:
                changed.setdefault(owner, []).append(f)
        for owner, unused in changed.items():
            resets = " ".join(f"--policy.{f.name}={_flag(f.default)}" for f in unused)
            raise ValueError(
                f"{', '.join(f'{f.name}={getattr(self, f.name)!r}' for f in unused)}: settings of backbone={owner}, "
                f"which backbone={self.backbone} would ignore (it would train and run without them). Pass "
                f"--policy.backbone={owner} to use them, or unset them (for a checkpoint whose config.json holds "
                f"them: {resets}; a checkpoint's own backbone cannot change)."
            )

    def _validate_noise_scale(self) -> None:
        scale = self.sampling_noise_scale
        if not (math.isfinite(scale) and scale >= 0.0):
            raise ValueError(
                f"sampling_noise_scale must be a finite number >= 0 (1 samples as trained), got {scale}."
            )
        if scale != 1.0 and self.method not in NOISE_SCALED_METHODS:
            raise ValueError(
                f"sampling_noise_scale={scale} has no meaning for method={self.method}: it scales the starting "
                "noise of the flow and shortcut samplers; cf's coarse pass reads the noise as an input of the "
                "distribution it was trained on and draws its start from its posterior, and mip starts from "
                "zeros. Leave it at 1 (a value saved in a checkpoint's config.json is reset with "
                "--policy.sampling_noise_scale=1)."
            )

    def _validate_shortcut(self) -> None:
        _choice("shortcut_targets", self.shortcut_targets, SHORTCUT_TARGETS)
        grid = self.shortcut_grid
        if grid < 2 or grid & (grid - 1):
            raise ValueError(
                f"shortcut_grid must be a power of two >= 2 (the smallest step is 1/shortcut_grid), got {grid}."
            )
        fraction = self.shortcut_map_fraction
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(
                f"shortcut_map_fraction must lie in [0, 1] (the rest of each batch trains flow matching), got "
                f"{fraction}."
            )
        nfe = self.shortcut_map_nfe
        if nfe is not None and (nfe < 1 or nfe & (nfe - 1) or nfe >= grid):
            raise ValueError(
                f"shortcut_map_nfe must be a power of two below shortcut_grid={grid} (its step 1/K is a flow-map "
                f"step, larger than the smallest step 1/{grid}), or null for every step; got {nfe}."
            )
        if self.shortcut_teacher_steps < 1:
            raise ValueError(f"shortcut_teacher_steps must be >= 1, got {self.shortcut_teacher_steps}.")
        if self.shortcut_teacher_path is not None and not str(self.shortcut_teacher_path).strip():
            raise ValueError("shortcut_teacher_path must be a checkpoint (directory or hub id) or null.")
        if self.method != "shortcut":
            for name in ("shortcut_teacher_path", "shortcut_ema_targets", "shortcut_map_nfe"):
                if getattr(self, name) not in (None, False):
                    raise ValueError(
                        f"{name} is only read by method=shortcut (method={self.method}): unset it."
                    )
            return
        for name in ("shortcut_teacher_path", "shortcut_ema_targets", "shortcut_map_nfe"):
            if getattr(self, name) not in (None, False) and self.shortcut_map_fraction == 0:
                raise ValueError(
                    f"shortcut_map_fraction=0 trains no flow-map rows, so {name} would never be used: raise "
                    f"shortcut_map_fraction or unset {name}."
                )
        if fraction == 1.0 and not (self.shortcut_targets == "distill" and self.shortcut_teacher_path):
            raise ValueError(
                "shortcut_map_fraction=1 trains no flow-matching rows, so the network's own smallest step, which "
                "makes the flow-map targets unless a frozen teacher does, would never learn: keep it below 1, or "
                "distil from a frozen flow checkpoint (--policy.shortcut_targets=distill "
                "--policy.shortcut_teacher_path=<checkpoint>)."
            )
        if nfe is not None and self.shortcut_targets == "consistency" and 2 * nfe != grid:
            raise ValueError(
                f"shortcut_targets=consistency builds the target of the step 1/{nfe} from two steps of 1/{2 * nfe}, "
                f"which shortcut_map_nfe={nfe} never trains (it trains 1/{nfe} and the smallest step 1/{grid}): "
                f"use --policy.shortcut_targets=distill, or shortcut_grid={2 * nfe}."
            )
        k = self.inference_steps
        if k & (k - 1) or k > grid:
            raise ValueError(
                f"method=shortcut samples with K = 1, 2, 4, ... Euler steps of size 1/K up to shortcut_grid={grid}, "
                f"got num_inference_steps={k}: pass --policy.num_inference_steps=2 (or 1, 4, ...)."
            )
        if fraction == 1.0 and k == grid:
            raise ValueError(
                f"num_inference_steps={k} samples with the smallest step 1/{grid}, which shortcut_map_fraction=1 "
                "never trains (no flow-matching rows): sample with a flow-map step, e.g. "
                f"--policy.num_inference_steps={nfe or grid // 2}."
            )
        if nfe is not None and k != nfe and k != grid:
            learnt = f"{nfe}" + (f" or {grid} (its flow-matching step)" if fraction < 1.0 else "")
            raise ValueError(
                f"this shortcut policy learns flow-map steps for NFE {nfe} only (shortcut_map_nfe={nfe}), so "
                f"num_inference_steps={k} would take steps it never learnt: sample with "
                f"--policy.num_inference_steps={learnt}; for every NFE, train with shortcut_map_nfe=null "
                "(lerobot-train --policy.shortcut_map_nfe=null)."
            )
        if self.shortcut_teacher_path is not None and self.shortcut_targets != "distill":
            raise ValueError(
                "shortcut_teacher_path is only read with shortcut_targets=distill; set one or unset the other."
            )
        if self.shortcut_teacher_path is not None and self.shortcut_ema_targets:
            raise ValueError(
                "shortcut_ema_targets computes the network's own targets with its EMA, but shortcut_teacher_path "
                "makes the frozen teacher compute them: unset one."
            )

    def _validate_pi05(self) -> None:
        _choice("pi05_dtype", self.pi05_dtype, PI05_DTYPES)
        if self.use_amp and self.backbone == "pi05":
            logger.warning(
                "use_amp=true with backbone=pi05: lerobot-train ignores use_amp for a policy with a precision "
                "setting (as for LeRobot's pi05) and autocasts from pi05_dtype instead; lerobot-eval does honour "
                "use_amp. For bf16 set --policy.pi05_dtype=bfloat16."
            )
        _choice("pi05_compile_mode", self.pi05_compile_mode, PI05_COMPILE_MODES)
        _choice("pi05_attention", self.pi05_attention, PI05_ATTENTION_KERNELS)
        for name in (*PI05_SIZE_FIELDS, "pi05_tokenizer_max_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        if self.pi05_empty_cameras < 0:
            raise ValueError(f"pi05_empty_cameras must be >= 0, got {self.pi05_empty_cameras}.")
        if self.pi05_expert_width % 2:
            raise ValueError(
                f"pi05_expert_width must be even (sine/cosine time embedding), got {self.pi05_expert_width}."
            )
        if self.pi05_vision_width % self.pi05_vision_heads:
            raise ValueError(
                f"pi05_vision_width ({self.pi05_vision_width}) must be divisible by pi05_vision_heads "
                f"({self.pi05_vision_heads})."
            )
        if self.pi05_image_size % self.pi05_vision_patch_size:
            raise ValueError(
                f"pi05_image_size ({self.pi05_image_size}) must be a multiple of pi05_vision_patch_size "
                f"({self.pi05_vision_patch_size})."
            )
        if not 0.0 < self.pi05_min_period < self.pi05_max_period:
            raise ValueError(
                f"Need 0 < pi05_min_period < pi05_max_period, got {self.pi05_min_period}, {self.pi05_max_period}."
            )
        _choice("pi05_vision_dtype", self.pi05_vision_dtype, PI05_DTYPES)
        self._refuse_other_backbone_settings()
        if self.pi05_vision_dtype != "float32" and self.pi05_int8_prefix:
            raise ValueError(
                "pi05_vision_dtype=bfloat16 and pi05_int8_prefix=true both replace the vision tower's float32 "
                "products (int8 covers it already): set one of them."
            )
        if self.pi05_int8_prefix and self.device is not None and not str(self.device).startswith("cpu"):
            from .backbones.pi05_int8 import ON_CPU_ONLY

            raise ValueError(ON_CPU_ONLY.format(where=f"device={self.device}"))
        if self.pi05_weights is not None and not str(self.pi05_weights).strip():
            raise ValueError("pi05_weights must be a hub id or a directory of a pi0.5 checkpoint, or null.")

    @property
    def pi05_full_size(self) -> bool:
        """Whether the pi05 network has pi0.5's VLM and expert sizes (billions of parameters)."""
        return all(
            getattr(self, name) == getattr(type(self), name)
            for name in ("pi05_vlm_width", "pi05_vlm_depth", "pi05_vlm_mlp_dim", "pi05_expert_width")
        )

    # --- Derived ----------------------------------------------------------------------------------
    @property
    def dtype(self) -> str:
        """pi05's precision under the name LeRobot's pi05 uses: ``lerobot-train`` drives autocast from it.

        ``lerobot-train`` reads a policy's ``dtype`` (bfloat16 -> Accelerate's bf16 autocast, float32 -> none)
        and falls back to ``use_amp`` only for policies without one. For ``backbone=pi05`` this is
        ``pi05_dtype``, so ``--policy.pi05_dtype=bfloat16`` trains as LeRobot's ``--policy.dtype=bfloat16`` does
        (bf16 weights, fp32 vision tower and norms, bf16 autocast). The lite backbone has none (AttributeError),
        so there ``--policy.use_amp=true`` keeps its meaning.
        """
        if self.backbone != "pi05":
            raise AttributeError(
                "dtype: only backbone=pi05 has a precision setting (pi05_dtype); lite uses use_amp"
            )
        return self.pi05_dtype

    @property
    def expert_spec(self):
        """What the configured method needs from the action expert (``methods.ExpertSpec``)."""
        from .methods import make_method

        return make_method(self).spec

    def validate_features(self) -> None:
        """Check the dataset/env features against what the policy supports; called by the policy."""
        if not self.output_features or ACTION not in self.output_features:
            raise ValueError(
                f"CF-VLA needs an '{ACTION}' output feature, got {list(self.output_features or {})}. "
                "Train on a dataset with an 'action' column (or rename yours with --rename_map)."
            )
        action_shape = self.output_features[ACTION].shape
        if len(action_shape) != 1:
            raise ValueError(f"'{ACTION}' must be a flat vector, got shape {tuple(action_shape)}.")
        if action_shape[0] > self.max_action_dim:
            raise ValueError(
                f"Action dimension {action_shape[0]} is larger than max_action_dim={self.max_action_dim}. "
                f"Raise it with --policy.max_action_dim={action_shape[0]}."
            )
        inputs = self.input_features or {}
        if not any(
            ft.type in (FeatureType.VISUAL, FeatureType.STATE, FeatureType.ENV) for ft in inputs.values()
        ):
            raise ValueError(
                "CF-VLA needs at least one image, 'observation.state' or 'observation.environment_state' input, "
                f"got {list(inputs)}."
            )
        for key, ft in self.image_features.items():
            if len(ft.shape) != 3:
                raise ValueError(f"Image feature '{key}' must have shape (C, H, W), got {tuple(ft.shape)}.")
        if self.backbone == "pi05":
            self._validate_pi05_features()

    def _validate_pi05_features(self) -> None:
        """pi0.5 needs RGB cameras and the robot state (it is written into the prompt); adds empty cameras."""
        if OBS_STATE not in self.input_features:
            raise ValueError(
                f"backbone=pi05 needs '{OBS_STATE}': pi0.5 writes the discretised state into the prompt. "
                f"Got inputs {list(self.input_features)}."
            )
        if OBS_ENV_STATE in self.input_features:
            logger.warning(
                f"backbone=pi05 does not read '{OBS_ENV_STATE}' (pi0.5 sees the cameras, the state and the task); "
                "it is ignored. backbone=lite reads it."
            )
        real = [key for key in self.image_features if EMPTY_CAMERA_TAG not in key]
        if not real:
            raise ValueError("backbone=pi05 needs at least one camera (an image input feature).")
        for key in real:
            if self.image_features[key].shape[0] != 3:
                raise ValueError(
                    f"backbone=pi05 needs RGB images; '{key}' has shape {self.image_features[key].shape}."
                )
        for i in range(self.pi05_empty_cameras):
            key = f"{OBS_IMAGES}.{EMPTY_CAMERA_TAG}_{i}"
            self.input_features[key] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(3, self.pi05_image_size, self.pi05_image_size)
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
