"""CFVLAPolicy: LeRobot glue around a backbone (networks) and a method (objective + sampler)."""

from __future__ import annotations

import json
import logging
import math
import os
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors.torch import load_model
from torch import Tensor, nn

from .backbones import Backbone, adopt_initialisation_checkpoint, loading_checkpoint, make_backbone
from .backbones.deferred_weights import ShapeMismatchError, assign_weights, meta_tensors, stored_tensors
from .backbones.pi05_checkpoint import checkpoint_config
from .configuration_cfvla import NOISE_SCALED_METHODS, CFVLAConfig
from .ema import WeightAverage
from .methods import ExpertSpec, Method, make_method
from .methods.base import ExpertFactory
from .reload import changed_fields, check_processor_settings, check_structure, describe, trained_for_fields
from .teacher import load_teacher, rows_of, teacher_checkpoint

logger = logging.getLogger(__name__)

# Set while a CF-VLA checkpoint of another method initialises a fresh policy (the method it was trained with).
_ADOPTING_METHOD: ContextVar[str | None] = ContextVar("cfvla_adopting_method", default=None)


@contextmanager
def _adopting(method: str):
    token = _ADOPTING_METHOD.set(method)
    try:
        yield
    finally:
        _ADOPTING_METHOD.reset(token)


def lerobot_train_run(argv: list[str] | None = None) -> dict[str, Any] | None:
    """Return ``{"steps", "resume"}`` of the ``lerobot-train`` run this process is (None when it is not one).

    Read from the command line the way LeRobot reads ``--policy.path`` (``lerobot.configs.parser.parse_arg``);
    ``steps`` defaults to ``TrainPipelineConfig.steps`` as lerobot-train's does.
    """
    import sys

    from lerobot.configs.parser import parse_arg
    from lerobot.configs.train import TrainPipelineConfig

    argv = sys.argv if argv is None else argv
    if not argv or "lerobot_train" not in argv[0].replace("-", "_"):
        return None
    saved: dict[
        str, Any
    ] = {}  # --config_path=<train_config.json>: its values, unless the command line overrides
    config_path = parse_arg("config_path", argv[1:])
    if config_path and Path(config_path).is_file():
        try:
            saved = json.loads(Path(config_path).read_text())
        except (OSError, json.JSONDecodeError):
            saved = {}
    steps = parse_arg("steps", argv[1:]) or saved.get("steps")
    resume = parse_arg("resume", argv[1:]) or saved.get("resume") or False
    resume = resume if isinstance(resume, bool) else str(resume).lower() in ("true", "1", "yes")
    return {"steps": int(steps) if steps else TrainPipelineConfig.steps, "resume": resume}


SIZES_ADVICE = (
    "Was it saved with other backbone sizes? Load it with --policy.path=<checkpoint dir>, which reuses the sizes "
    "saved in its config.json."
)


def load_device(map_location: str | None) -> str:
    """Where checkpoint tensors are read to: this rank's own GPU for a bare ``cuda`` (LeRobot's resolution).

    safetensors maps ``cuda`` to GPU 0; under ``accelerate launch`` every rank would load onto it, so ``cuda``
    becomes ``cuda:<current device>`` (``lerobot.utils.device_utils.resolve_safetensors_device``). ``mps`` and
    unset read to the CPU first.
    """
    from lerobot.utils.device_utils import resolve_safetensors_device

    if map_location in (None, "mps"):
        return "cpu"
    return resolve_safetensors_device(map_location)


AVERAGE_ONLY = (
    "This policy's EMA became its weights when it was put in evaluation mode, where {what} for inference, and the "
    "trained copy was freed: it cannot train or be saved. Reload the checkpoint without that setting to train or "
    "save it."
)


class CFVLAModel(nn.Module):
    """Everything saved in ``model.safetensors``: the backbone, the optimizer-step counter and the weights' EMA.

    With an EMA, the saved and loaded state always holds the trained weights as the backbone's weights and the
    average as ``ema.*``, whichever of the two the backbone holds at the time (also when a parent module saves or
    loads it).
    """

    def __init__(self, config: CFVLAConfig, action_dim: int, spec: ExpertSpec) -> None:
        super().__init__()
        self.backbone: Backbone = make_backbone(config, action_dim, spec)
        self.register_buffer("trained_steps", torch.zeros((), dtype=torch.int64))
        self.ema = None if config.ema_decay is None else WeightAverage(self.backbone, config.ema_decay)
        if self.ema is not None:
            self.register_load_state_dict_pre_hook(_hold_trained_weights_for_loading)
            self.register_load_state_dict_post_hook(_restore_weights_after_loading)

    @contextmanager
    def trained_weights(self) -> Iterator[None]:
        """Hold the trained weights (not the EMA) in the backbone for the block; a no-op without an EMA."""
        if self.ema is None:
            yield
            return
        with self.ema.trained_weights(self.backbone):
            yield

    def state_dict(self, *args: Any, **kwargs: Any) -> Any:
        """Return the state with the trained weights as the weights and the EMA as its own entries, in any mode."""
        with self.trained_weights():
            return super().state_dict(*args, **kwargs)

    def restart_average(self) -> None:
        """Put the trained weights back and restart the EMA from the next training step (a new run's weights)."""
        if self.ema is not None:
            self.ema.use_average(self.backbone, False)
            self.ema.updates.zero_()

    def keep_only_average(self) -> None:
        """Sample with the average for good and free the trained copy (a frozen teacher, an int8 prefix)."""
        if self.ema is not None:
            self.ema.use_average(self.backbone, True)
            self.ema = None


def _hold_trained_weights_for_loading(model: CFVLAModel, *_: Any) -> None:
    if model.ema is not None:  # None once keep_only_average() has made the average the weights
        model.__dict__["_average_was_in"] = model.ema.swapped
        model.ema.use_average(model.backbone, False)


def _restore_weights_after_loading(model: CFVLAModel, _incompatible: Any) -> None:
    if model.ema is not None:
        model.ema.use_average(model.backbone, model.__dict__.pop("_average_was_in", False))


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
        self.method: Method = make_method(config)
        if self.method.needs_teacher and lerobot_train_run() is not None:
            # a wrong teacher is named before the weights load, not at the first step
            teacher_checkpoint(config)
        self.model = CFVLAModel(config, self.action_dim, self.method.spec)
        # The EMA is identical on every process (updated from the synced weights): DDP need not send it.
        if self.model.ema is not None:
            nn.parallel.DistributedDataParallel._set_params_and_buffers_to_ignore_for_model(
                self, [f"model.ema.{name}" for name, _ in self.model.ema.named_buffers()]
            )
        self._queue: deque[Tensor] = deque(maxlen=config.n_action_steps)
        # Not submodules: the teacher is never saved with the policy, and is read only when training starts.
        self.__dict__["_teacher"] = None
        self.__dict__["_dataset_stats"] = dataset_stats  # compared with a distillation teacher's
        # Why sampling is refused until the first update() (an untrained adoption, changed settings), or None.
        self.__dict__["_untrained_refusal"] = None
        # Whether the method's own modules started fresh (not in the checkpoint the weights came from).
        self.__dict__["_fresh_modules"] = False
        self.__dict__["_loaded_from"] = None  # the checkpoint this policy was loaded from, if any
        self.__dict__["_run_settled"] = False  # the first switch to training mode has read the run
        self.__dict__["rtc_processor"] = None
        self.init_rtc_processor()

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: Any = None,
        dataset_meta: Any = None,
    ) -> Any:
        """Build the hub card ``push_model_to_hub`` writes: method, NFE, base checkpoint, the plugin to install."""
        from .hub_card import make_model_card

        return make_model_card(self, dataset_repo_id, license, tags, cfg=cfg, dataset_meta=dataset_meta)

    # --- Training progress ------------------------------------------------------------------------
    @property
    def trained_steps(self) -> int:
        """Optimizer steps taken so far (advanced by ``update()``, saved in checkpoints)."""
        return int(self.model.trained_steps.item())

    @property
    def trained_phase(self) -> int | None:
        """CF's phase of the last optimizer step taken (what the weights were trained in); None before any step."""
        phase = getattr(self.method, "phase", None)
        return None if phase is None or not self.trained_steps else phase(self.trained_steps - 1)

    @property
    def phase(self) -> int | None:
        """CF's phase at the current step (1 warm-up, 2 joint; ``force_phase`` overrides); None for other methods."""
        phase = getattr(self.method, "phase", None)
        return None if phase is None else phase(self.trained_steps)

    def train(self, mode: bool = True) -> CFVLAPolicy:
        """Switch to training mode; the first switch of a ``lerobot-train`` run settles the step counter.

        Fine-tuning a CF-VLA checkpoint (``lerobot-train --policy.path=<checkpoint>``) restarts the counter at 0,
        so the run's own schedule (CF's Phase I over ``phase1_steps``) starts from its first step; resuming
        (``--resume=true``) keeps it. A run too short to reach CF's Phase II is warned about here.
        """
        if mode and (reason := self.model.backbone.inference_only() or self.__dict__.get("_average_only")):
            raise RuntimeError(reason)
        ema = self.model.ema if "model" in self._modules else None
        if ema is not None:
            ema.use_average(
                self.model.backbone, not mode
            )  # before the backbone's own switch (int8, bf16 tower)
        super().train(mode)
        if ema is not None and (
            what := self.model.backbone.converted_at_eval()
        ):  # from the average: for good
            self.model.keep_only_average()
            self.__dict__["_average_only"] = AVERAGE_ONLY.format(what=what)
        if not mode or self.__dict__.get("_run_settled", True):
            return self
        self.__dict__["_run_settled"] = True
        run = lerobot_train_run()
        if run is None:
            return self
        if self._loaded_from is not None and not run["resume"] and self.trained_steps:
            logger.info(
                f"CF-VLA: fine-tuning {self._loaded_from} (trained {self.trained_steps} steps); this run's "
                "step counter starts at 0 (--resume=true continues a run instead)."
            )
            self.model.trained_steps.zero_()
            self.model.restart_average()  # from the weights this run starts from
        phase1 = self.config.phase1_steps
        cf_schedule = self.config.method == "cf" and self.config.force_phase is None
        if cf_schedule and run["steps"] <= phase1:  # --steps: the step the run ends at
            logger.warning(
                f"CF-VLA: this run ends at step {run['steps']}, within CF's Phase I warm-up "
                f"(phase1_steps={phase1}), so it never trains Phase II and yields the 'w/o Phase II' model. "
                "Raise --steps or lower --policy.phase1_steps (0 skips the warm-up)."
            )
        return self

    def _refuse_sampling_untrained_adoption(self, source: str) -> None:
        """Refuse sampling until trained: the weights come from ``source``, with fresh method parameters."""
        method = self.config.method
        self.__dict__["_fresh_modules"] = bool(self.model.backbone.spec_parameters())
        self.__dict__["_untrained_refusal"] = (
            f"This method={method} policy was initialised from the {source} and has not been trained yet, so it "
            f"would sample with the other method's weights and freshly initialised {method} parameters. Train "
            f"it first (lerobot-train --policy.path=... --policy.method={method}), or evaluate the checkpoint "
            "with the method it was trained with (leave --policy.method unset)."
        )

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True) -> CFVLAPolicy:
        """``.to()`` / ``.cuda()`` as nn.Module does, once the backbone has accepted the move (nothing moves else)."""
        if "model" in self._modules:
            self.model.backbone.check_move(fn)
        return super()._apply(fn, recurse)

    def _save_pretrained(self, save_directory: Any, state_dict: Any = None) -> None:
        """Save as LeRobot does, with the steps and phase reached written into the config and the phase logged."""
        if reason := self.model.backbone.inference_only() or self.__dict__.get("_average_only"):
            raise RuntimeError(reason)  # before anything is written
        self._mirror_progress_in_config()
        if self.trained_phase is not None:
            logger.info(
                f"CF-VLA: saving a checkpoint at step {self.trained_steps}, trained in CF phase {self.trained_phase}."
            )
        super()._save_pretrained(save_directory, state_dict=state_dict)

    def update(self) -> None:
        """Advance the step counter and the weights' EMA (lerobot-train calls this after every optimizer step).

        The config mirrors it (``trained_steps``, ``trained_phase``), as a PEFT checkpoint saves only the config
        and the adapter.
        """
        before = self.method.stage(self.trained_steps)
        self.model.trained_steps += 1
        if self.model.ema is not None:
            self.model.ema.update(self.model.backbone)
        self._mirror_progress_in_config()
        self.__dict__["_untrained_refusal"] = None
        after = self.method.stage(self.trained_steps)
        if after != before:
            logger.info(f"CF-VLA: {before} done after {self.trained_steps} steps; {after} starts.")

    def _mirror_progress_in_config(self) -> None:
        """Write the steps taken and the phase reached into the config (what config.json records)."""
        self.config.trained_steps, self.config.trained_phase = self.trained_steps, self.trained_phase

    # --- LoRA / PEFT (lerobot-train --peft.*) ------------------------------------------------------
    def wrap_with_peft(self, peft_config: Any = None, peft_cli_overrides: dict | None = None) -> Any:
        """LeRobot's PEFT wrapping, with the adapter's base named even for a run started from pi0.5."""
        from .peft_adapters import adapted_checkpoint

        if self.config.ema_decay is not None:
            raise ValueError(
                f"ema_decay={self.config.ema_decay} cannot train with --peft: an adapter checkpoint holds no EMA "
                "of the weights. Unset ema_decay (--policy.ema_decay=null) for a LoRA run."
            )
        base = adapted_checkpoint(self)
        self.name_or_path = base  # PEFT's base_model_name_or_path (LeRobot's wrapping may reset it)
        wrapped = super().wrap_with_peft(peft_config=peft_config, peft_cli_overrides=peft_cli_overrides)
        for adapter_config in wrapped.peft_config.values():  # LeRobot records pretrained_path as given
            adapter_config.base_model_name_or_path = base
        return wrapped

    def _get_default_peft_targets(self) -> dict[str, Any] | None:
        from .peft_adapters import default_peft_targets

        return default_peft_targets(self)

    def _validate_peft_config(self, peft_config: Any) -> None:
        from .peft_adapters import validate_peft_config

        validate_peft_config(self, peft_config)

    def _become_adapter_base(self, adapter: str, revision: str | None) -> None:
        """Prepare this freshly loaded base for LeRobot to load the PEFT ``adapter`` on it.

        The modules the method adds to the base must be in the adapter (else they would sample freshly
        initialised); the step counter comes from the adapter's config, as its files hold none.
        """
        from .peft_adapters import check_adapter_covers_new_modules

        if self.__dict__.get("_fresh_modules"):
            check_adapter_covers_new_modules(self, adapter, revision)
        steps = self.config.trained_steps or 0
        self.model.trained_steps.fill_(steps)
        self.__dict__["_loaded_from"] = adapter
        self.__dict__["_untrained_refusal"] = (
            None
            if steps
            else f"The PEFT adapter {adapter} records no training step (trained_steps in its config.json), so its "
            "weights are untrained: train it first (lerobot-train ... --peft.method_type=lora)."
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
        backbone = self.model.backbone
        expert = backbone.expert(backbone.encode(batch))
        teacher = self._teacher_factory(batch, actions.shape[0]) if self.method.needs_teacher else None
        average = {}
        if self.method.needs_average:
            if self.model.ema is None:
                raise ValueError(
                    "shortcut_ema_targets=true computes the flow-map targets with the EMA of the weights, but "
                    "ema_decay is unset: set --policy.ema_decay (e.g. 0.999) or --policy.shortcut_ema_targets=false."
                )
            if self.model.ema.ready:  # before the first averaged step, the trained weights make the targets
                average["average"] = self._average_factory(batch, actions.shape[0])
        out = self.method.loss(expert, actions, noise, mask, self.trained_steps, teacher, **average)
        if not torch.isfinite(out.per_sample).all():
            self._raise_not_finite(batch, out.logs)
        loss = out.per_sample if reduction == "none" else out.per_sample.mean()
        return loss, out.logs

    def _raise_not_finite(self, batch: dict[str, Tensor], logs: dict[str, float]) -> None:
        """Stop training on a NaN / inf loss, naming the step, the loss terms and the batch entries at fault."""
        inputs = [
            key
            for key, value in batch.items()
            if isinstance(value, Tensor) and value.is_floating_point() and not torch.isfinite(value).all()
        ]
        terms = [name for name, value in logs.items() if not math.isfinite(value)]
        weights = [name for name, p in self.named_parameters() if not torch.isfinite(p).all()]
        raise FloatingPointError(
            f"CF-VLA step {self.trained_steps}: the loss is NaN or inf (stopped before this step's update and "
            f"checkpoint). Loss terms not finite: {terms or 'none logged'}; batch entries with NaN/inf: "
            f"{inputs or 'none'}; parameters with NaN/inf: {weights[:5] or 'none'}. Clean the dataset entries "
            "named, or lower --policy.optimizer_lr if the parameters diverged."
        )

    def _average_factory(self, batch: dict[str, Tensor], size: int) -> ExpertFactory:
        """Return a function of batch rows -> the network with its EMA weights on them (no grad).

        Normalisation statistics (BatchNorm) are left as the gradient pass set them.
        """
        ema, backbone = self.model.ema, self.model.backbone

        @contextmanager
        def averaged_network() -> Iterator[None]:
            norms = [
                m for m in backbone.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training
            ]
            for norm in norms:
                norm.eval()
            try:
                with torch.no_grad(), ema.holding(backbone, average=True):
                    yield
            finally:
                for norm in norms:
                    norm.train()

        def on_rows(index: Tensor):
            with averaged_network():
                # select() gives a joint-mode context (pi05 gradient checkpointing) a no-grad prefix cache
                context = backbone.select(
                    backbone.encode(rows_of(batch, index, size)),
                    torch.arange(len(index), device=index.device),
                )
            inner = backbone.expert(context)

            def averaged(*args: Any) -> Any:
                with averaged_network():
                    return inner(*args)

            return averaged

        return on_rows

    def _teacher_factory(self, batch: dict[str, Tensor], size: int):
        """Return a function of batch rows -> the frozen teacher's expert on them (the teacher is read once)."""
        if self._teacher is None:
            device = self.model.trained_steps.device
            self.__dict__["_teacher"] = load_teacher(self.config, device, self._dataset_stats)
        teacher = self._teacher.model.backbone
        if teacher.chunk_dim != self.model.backbone.chunk_dim:
            raise ValueError(
                f"The teacher's chunks are {teacher.chunk_dim}-dimensional, the policy's "
                f"{self.model.backbone.chunk_dim}: train the teacher on the same dataset."
            )

        def on_rows(index: Tensor):
            with torch.no_grad():
                return teacher.expert(teacher.encode(rows_of(batch, index, size)))

        return on_rows

    # --- Inference --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the action queue and what the backbone keeps between chunks (call at every episode start)."""
        self._queue.clear()
        self.model.backbone.forget_cached()

    def supports_rtc(self) -> bool:
        """Real-time chunking (LeRobot's RTC guidance of Euler sampling): the flow baseline only."""
        return self.config.method == "flow"

    def init_rtc_processor(self) -> None:
        """Build LeRobot's ``RTCProcessor`` from ``config.rtc_config`` (as LeRobot's rollout does after setting it)."""
        rtc = self.config.rtc_config
        if rtc is None or (not rtc.enabled and not self.supports_rtc()):
            self.__dict__["rtc_processor"] = None
            return
        if not self.supports_rtc():
            raise ValueError(
                f"Real-time chunking needs method=flow; this checkpoint samples with method={self.config.method!r} "
                "(CF and MIP take two fixed passes, the shortcut takes flow-map steps). Run it without RTC "
                "(lerobot-rollout --inference.type=sync), or use a method=flow checkpoint."
            )
        from lerobot.policies.rtc.modeling_rtc import RTCProcessor

        self.__dict__["rtc_processor"] = RTCProcessor(rtc)

    def _rtc_guidance(self, kwargs: dict[str, Any]) -> Any:
        """Collect the RTC inputs of a ``predict_action_chunk`` call (None without RTC; RTC inputs then error)."""
        from .methods.flow import RealTimeChunking

        given = {k: kwargs.get(k) for k in ("inference_delay", "prev_chunk_left_over", "execution_horizon")}
        if self.rtc_processor is None:
            # rtc_config given with enabled=false (lerobot-rollout's RTC engine as an A/B baseline, as for pi0.5):
            # its inputs are not used, as LeRobot's pi05 does not use them then.
            if given["prev_chunk_left_over"] is not None and self.config.rtc_config is None:
                raise ValueError(
                    "predict_action_chunk got prev_chunk_left_over, but real-time chunking is off: set "
                    "policy.config.rtc_config = RTCConfig(...) and call policy.init_rtc_processor() (method=flow "
                    "only), or drop the argument."
                )
            return None
        return RealTimeChunking(processor=self.rtc_processor, enabled=self.config.rtc_config.enabled, **given)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Encode the observation once, then run the method's sampler: (B, chunk_size, action_dim).

        ``noise`` (B, H, A) replaces the sampled starting noise (used as given: ``sampling_noise_scale`` scales
        only the noise drawn here). With real-time chunking on (method=flow,
        ``init_rtc_processor``), ``inference_delay``, ``prev_chunk_left_over`` and ``execution_horizon`` guide the
        sampler as LeRobot's RTC does for pi0.5.
        """
        if self._untrained_refusal is not None:
            raise RuntimeError(self._untrained_refusal)
        if not self.__dict__.get("_image_sizes_checked"):
            self._warn_on_other_image_sizes(batch)
        guidance = self._rtc_guidance(kwargs)
        # sampled as trained: with the phase of the last step taken (a run of exactly phase1_steps is Phase I);
        # read before the prefix pass, so that on a GPU this host read waits for nothing queued
        step = max(self.trained_steps - 1, 0)
        context = self.model.backbone.encode(batch)
        noise = kwargs.get("noise")  # (B, H, A) or (B, H, chunk_dim); missing dims are zero
        dim = self.model.backbone.chunk_dim
        if noise is None:
            batch_size = next(v for v in batch.values() if isinstance(v, Tensor)).shape[0]
            shape = (batch_size, self.config.chunk_size, dim)
            noise = torch.randn(shape, device=self.model.trained_steps.device, dtype=torch.float32)
            scale = self.config.sampling_noise_scale
            if scale != 1.0:
                if self.config.method not in NOISE_SCALED_METHODS:  # set on the config after it was validated
                    raise ValueError(
                        f"sampling_noise_scale={scale} applies to method=flow and shortcut only, not "
                        f"{self.config.method}: set policy.config.sampling_noise_scale = 1.0."
                    )
                noise = noise * scale
        noise = F.pad(noise, (0, dim - noise.shape[-1]))
        expert = self.model.backbone.expert(context)
        if guidance is None:
            chunk = self.method.sample(expert, noise, step)
        else:
            chunk = self.method.sample(expert, noise, step, guidance=guidance)
        return chunk[..., : self.action_dim]

    def _warn_on_other_image_sizes(self, batch: dict[str, Tensor]) -> None:
        """Warn (once) when a camera's frames differ in size from those the checkpoint was trained on."""
        self.__dict__["_image_sizes_checked"] = True
        for key, feature in self.config.image_features.items():
            image = batch.get(key)
            if (
                not isinstance(image, Tensor)
                or image.ndim < 3
                or tuple(image.shape[-2:]) == feature.shape[-2:]
            ):
                continue
            (h, w), (th, tw) = tuple(image.shape[-2:]), tuple(feature.shape[-2:])
            logger.warning(
                f"CF-VLA: {key} frames are {h}x{w}, but this checkpoint was trained on {th}x{tw} frames. Both are "
                "resized to the network's input; unless the training frames were themselves resized from this size "
                "(e.g. metaworld_demos --image-size), the images differ from training in scale and sharpness, "
                "which can lower success. Render at the training size then (lerobot-eval: "
                f"--env.observation_height={th} --env.observation_width={tw} for LIBERO, --env.image_size={th} for "
                "metaworld_fast, cfvla_bypass and cfvla_gates)."
            )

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
        # LeRobot loads a PEFT adapter's base with the adapter's config (pretrained_path = the adapter)
        adapter = str(config.pretrained_path) if config is not None and config.use_peft else None
        if config is not None and adopt_initialisation_checkpoint(
            config, pretrained_name_or_path, kwargs.get("revision")
        ):
            logger.info(
                f"{pretrained_name_or_path} is a pi0.5 checkpoint: initialising a fresh CF-VLA policy from it."
            )
            fresh_kwargs = {
                k: v for k, v in kwargs.items() if k in ("config", "dataset_stats", "dataset_meta")
            }
            policy = cls(**fresh_kwargs)
            policy.to(config.device)
            if policy.model.backbone.spec_parameters():
                policy._refuse_sampling_untrained_adoption(f"pi0.5 checkpoint {pretrained_name_or_path}")
            if adapter is not None:
                config.pretrained_path = adapter  # LeRobot's meaning for a PEFT checkpoint
                policy._become_adapter_base(adapter, config.pretrained_revision)
            return policy.eval()
        revision = kwargs.get("revision")
        saved = checkpoint_config(pretrained_name_or_path, revision) if config is not None else None
        if saved is not None and saved.get("type") not in (None, cls.name):
            raise ValueError(
                f"{pretrained_name_or_path} is a checkpoint of LeRobot policy type {saved.get('type')!r}, not a "
                f"CF-VLA (cfvla) checkpoint. Evaluate it with its own type (--policy.path=... alone), or start a "
                "CF-VLA run from pi0.5 with --policy.backbone=pi05 --policy.pi05_weights=<pi0.5 checkpoint>."
            )
        if saved is not None:
            check_structure(saved, config, str(pretrained_name_or_path))
            # an adapter's own run may have changed these on purpose: its config is the truth
            if adapter is None:
                check_processor_settings(
                    saved, config, str(pretrained_name_or_path), lerobot_train_run() is not None
                )
        saved_method = (saved or {}).get("method")
        if saved and saved_method and saved_method != config.method:
            policy = cls._adopt(pretrained_name_or_path, saved_method, **kwargs)
            if adapter is not None:
                policy._become_adapter_base(adapter, config.pretrained_revision)
            return policy
        with loading_checkpoint():
            policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        policy.__dict__["_loaded_from"] = str(pretrained_name_or_path)
        if adapter is not None:
            policy._become_adapter_base(adapter, config.pretrained_revision)
        trained_for = trained_for_fields(policy.config)
        changes = changed_fields(saved or {}, policy.config, trained_for) if adapter is None else {}
        if changes:
            logger.warning(
                f"{pretrained_name_or_path}: loaded with changed training settings {describe(changes)}."
            )
            policy.__dict__["_untrained_refusal"] = (
                f"The checkpoint {pretrained_name_or_path} was trained with other values of settings its "
                f"network's outputs depend on: {describe(changes)}. Sampling it with the new values would give "
                "wrong actions. Drop these --policy.<field> overrides to evaluate it (inference settings such as "
                "num_inference_steps, coarse_inference, fine_step_size and refinement may change), or train it "
                "with the new values first (lerobot-train --policy.path=...)."
            )
        return policy

    @classmethod
    def _adopt(cls, path: str | os.PathLike, saved_method: str, **kwargs: Any) -> CFVLAPolicy:
        """Build a fresh ``config.method`` policy whose weights come from a checkpoint of another method.

        Every weight the two share is loaded; the parameters only the new method's expert has (e.g. the step-size
        embedding of ``method=shortcut``, zero-initialised) start fresh and are logged, those only the old one
        had (e.g. CF's log-variance head) are dropped and logged; the step counter restarts at 0. This is how a
        ``method=flow`` checkpoint is fine-tuned into a shortcut policy.
        """
        with loading_checkpoint(), _adopting(saved_method):
            policy = super().from_pretrained(path, **kwargs)
        policy.model.trained_steps.zero_()
        policy.model.restart_average()  # an average of the other method's training is not this policy's
        policy._refuse_sampling_untrained_adoption(f"method={saved_method} checkpoint {path}")
        return policy

    @classmethod
    def _load_as_safetensor(cls, model: CFVLAPolicy, model_file: str, map_location: str, strict: bool):
        """Load weights strictly: a missing file or a missing/unexpected key is an error, never random weights."""
        if not os.path.isfile(model_file):
            if os.path.isfile(os.path.join(os.path.dirname(model_file), "adapter_config.json")):
                raise FileNotFoundError(
                    f"{os.path.dirname(model_file)} is a LoRA/PEFT adapter, not a full CF-VLA checkpoint. Load it the "
                    "way LeRobot loads adapters: lerobot-eval / lerobot-rollout --policy.path=<it>, or "
                    "lerobot.policies.factory.make_policy with its config (the base it names, then the adapter)."
                )
            raise FileNotFoundError(
                f"No weights file at {model_file}. A CF-VLA checkpoint directory holds config.json and "
                "model.safetensors (as written by lerobot-train under checkpoints/<step>/pretrained_model)."
            )
        if meta_tensors(model):  # a pi05 network built without initialising what this file replaces
            try:
                missing, unexpected = assign_weights(
                    model, stored_tensors(model_file, load_device(map_location))
                )
            except ShapeMismatchError as e:
                raise RuntimeError(
                    f"{model_file} does not match this CF-VLA config: {e}. {SIZES_ADVICE}"
                ) from e
        else:
            missing, unexpected = load_model(
                model, model_file, strict=False, device=load_device(map_location)
            )
        missing, unexpected = model._check_average(missing, unexpected, model_file)
        saved_method = _ADOPTING_METHOD.get()
        if saved_method is not None:
            missing, unexpected = model._check_adoption(missing, unexpected, saved_method, model_file)
        if missing or unexpected:
            raise RuntimeError(
                f"{model_file} does not match this CF-VLA config: missing keys {sorted(missing)[:8]}, unexpected "
                f"keys {sorted(unexpected)[:8]}. {SIZES_ADVICE}"
            )
        if unloaded := meta_tensors(model):
            raise RuntimeError(
                f"{model_file} left {len(unloaded)} weights without values, e.g. {unloaded[:3]}."
            )
        return model

    def _check_average(
        self, missing: list[str], unexpected: list[str], model_file: str
    ) -> tuple[list[str], list[str]]:
        """Allow a checkpoint's EMA (``model.ema.*``) to be absent or unused; log which. Returns the other keys."""
        prefix = "model.ema."
        absent = [key for key in missing if key.startswith(prefix)]
        unused = [key for key in unexpected if key.startswith(prefix)]
        others = [k for k in missing if k not in absent], [k for k in unexpected if k not in unused]
        if not absent and not unused:
            return others
        if self.model.ema is None:
            logger.info(
                f"{model_file} holds an EMA of its weights; ema_decay is unset, so this policy samples with the "
                "trained weights (the EMA is not loaded)."
            )
            return others
        # The saved average does not cover exactly the weights this policy trains (none saved, another method's
        # parameters, other frozen parts): a part-average would mix two models, so it restarts.
        self.model.ema.updates.zero_()
        saved = (
            "holds no EMA of its weights"
            if f"{prefix}updates" in absent
            else f"holds an EMA of other weights than this policy trains ({len(absent)} missing, {len(unused)} "
            "not trained here)"
        )
        log = logger.info if _ADOPTING_METHOD.get() is not None else logger.warning
        log(
            f"ema_decay={self.config.ema_decay}: {model_file} {saved}, so the average restarts at the next "
            "training step; until then this policy samples with the trained weights."
        )
        return others

    def _check_adoption(
        self, missing: list[str], unexpected: list[str], saved_method: str, model_file: str
    ) -> tuple[list[str], list[str]]:
        """Allow exactly the method-specific parameters to differ; log them. Returns the keys left unexplained."""
        prefix = "model.backbone."
        fresh = {prefix + name: how for name, how in self.model.backbone.spec_parameters().items()}
        method_specific = self.model.backbone.method_specific_prefixes()
        new = [key for key in missing if key in fresh]
        dropped = [key for key in unexpected if key.removeprefix(prefix).startswith(method_specific)]
        logger.info(
            f"method={self.config.method} policy initialised from the method={saved_method} checkpoint {model_file}: "
            f"new parameters {', '.join(f'{k} ({fresh[k]})' for k in new) or 'none'}; dropped "
            f"{', '.join(dropped) or 'none'}; step counter reset to 0."
        )
        return [k for k in missing if k not in new], [k for k in unexpected if k not in dropped]
