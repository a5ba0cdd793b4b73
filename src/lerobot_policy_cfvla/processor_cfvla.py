"""Pre/post-processing pipelines for CF-VLA, built from LeRobot's own processor steps.

``lite``: rename -> add batch dim -> byte-level task tokenizer -> device -> normalize; post: unnormalize -> cpu.
``pi05`` (pi0.5's pipeline): rename -> add batch dim -> normalize (quantiles) -> fill empty tasks -> state
discretised into the prompt (LeRobot's pi05 step) -> PaliGemma tokenizer (LeRobot's step, any hub id or local
directory, with its JSON files saved in the checkpoint: ``EmbeddedTokenizerStep``) -> device; post: unnormalize
-> cpu.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    ComplementaryDataProcessorStep,
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
    TransitionKey,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from .configuration_cfvla import CFVLAConfig

logger = logging.getLogger(__name__)

# Statistics each normalisation mode reads (LeRobot's NormalizerProcessorStep silently skips a feature whose
# stats are missing, so they are checked here, before training starts).
REQUIRED_STATS = {
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
    NormalizationMode.IDENTITY: (),
}


def fill_missing_tasks(task: Any, task_when_missing: str | None, task_key: str, step_name: str) -> list[str]:
    """Return the batch's task strings as a list, empty ones replaced by ``task_when_missing`` (else an error)."""
    tasks = [task] if isinstance(task, str) else list(task) if task is not None else [""]
    filled = []
    for t in tasks:
        if not isinstance(t, str):
            raise TypeError(f"The '{task_key}' entry must be a string or a list of strings, got {task!r}.")
        if not t.strip():
            if task_when_missing is None:
                raise ValueError(
                    "The observation has an empty task string, and CF-VLA conditions on language. The env "
                    "gives no task description (PushT does not). Train with "
                    "--policy.task_when_missing='<the instruction of your dataset>' or, for an existing "
                    f"checkpoint, set 'task_when_missing' of the {step_name} step in policy_preprocessor.json."
                )
            t = task_when_missing
        filled.append(t)
    return filled


@dataclass
@ProcessorStepRegistry.register(name="cfvla_byte_task_tokenizer")
class ByteTaskTokenizerStep(ObservationProcessorStep):
    """Tokenize the task string as UTF-8 bytes (ids 1..256, 0 = padding); needs no download.

    Adds ``observation.language.tokens`` (B, max_length) int64 and ``observation.language.attention_mask``
    (B, max_length) bool. An empty task is an error unless ``task_when_missing`` names the instruction to use.
    A task longer than ``max_length`` bytes is cut, with a warning the first time.
    """

    max_length: int = 128
    task_when_missing: str | None = None
    task_key: str = "task"
    _warned_cut: bool = field(default=False, init=False, repr=False)

    def _tasks(self) -> list[str]:
        data = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        return fill_missing_tasks(
            data.get(self.task_key), self.task_when_missing, self.task_key, "cfvla_byte_task_tokenizer"
        )

    def tokenize(self, tasks: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Byte ids (B, max_length) and attention mask (B, max_length); long tasks are truncated."""
        ids = torch.zeros(len(tasks), self.max_length, dtype=torch.long)
        for i, task in enumerate(tasks):
            data = list(task.encode("utf-8"))
            if len(data) > self.max_length and not self._warned_cut:
                logger.warning(
                    f"The task {task!r} is {len(data)} UTF-8 bytes long; the lite tokenizer keeps the first "
                    f"{self.max_length} (--policy.lite_max_task_tokens). Raise it for a new training run to keep "
                    "whole instructions (a trained checkpoint keeps its own)."
                )
                self._warned_cut = True
            data = data[: self.max_length]
            ids[i, : len(data)] = torch.tensor(data, dtype=torch.long) + 1
        return ids, ids != 0

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        ids, mask = self.tokenize(self._tasks())
        observation = dict(observation)
        observation[OBS_LANGUAGE_TOKENS] = ids
        observation[OBS_LANGUAGE_ATTENTION_MASK] = mask
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            "max_length": self.max_length,
            "task_when_missing": self.task_when_missing,
            "task_key": self.task_key,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        for key in (OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
            features[PipelineFeatureType.OBSERVATION][key] = PolicyFeature(
                type=FeatureType.LANGUAGE, shape=(self.max_length,)
            )
        return features


@dataclass
@ProcessorStepRegistry.register(name="cfvla_fill_missing_task")
class FillMissingTaskStep(ComplementaryDataProcessorStep):
    """Replace empty task strings by ``task_when_missing``; with none set, an empty task is an error.

    The ``pi05`` pipeline runs it before pi0.5's prompt step, which would otherwise prompt with an empty task.
    """

    task_when_missing: str | None = None
    task_key: str = "task"

    def complementary_data(self, complementary_data: dict[str, Any]) -> dict[str, Any]:
        task = complementary_data.get(self.task_key)
        filled = fill_missing_tasks(task, self.task_when_missing, self.task_key, "cfvla_fill_missing_task")
        return {**complementary_data, self.task_key: filled}

    def get_config(self) -> dict[str, Any]:
        return {"task_when_missing": self.task_when_missing, "task_key": self.task_key}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def check_dataset_stats(config: CFVLAConfig, dataset_stats: dict[str, dict[str, Any]] | None) -> None:
    """Raise if the stats lack what the configured normalisation of any input/output feature needs."""
    features = {**(config.input_features or {}), **(config.output_features or {})}
    needed = {
        key: REQUIRED_STATS[config.normalization_mapping.get(ft.type.value, NormalizationMode.IDENTITY)]
        for key, ft in features.items()
    }
    needed = {key: stats for key, stats in needed.items() if stats}
    if needed and not dataset_stats:
        raise ValueError(
            f"CF-VLA needs dataset statistics to normalise {sorted(needed)}, but none were given. "
            "lerobot-train passes the dataset's meta/stats.json; when building processors yourself pass "
            "dataset_stats=LeRobotDataset(...).meta.stats."
        )
    for key, stat_names in needed.items():
        missing = [s for s in stat_names if s not in (dataset_stats or {}).get(key, {})]
        if missing:
            mode = config.normalization_mapping[features[key].type.value]
            raise ValueError(
                f"Dataset stats for '{key}' lack {missing}, which {mode.value} normalisation needs. Recompute the "
                "dataset statistics (LeRobotDataset.finalize() writes them) or choose another mode with "
                "--policy.normalization_mapping."
            )


def make_cfvla_pre_post_processors(
    config: CFVLAConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the CF-VLA pipelines; saved pipelines reload with ``make_pre_post_processors(pretrained_path=...)``."""
    check_dataset_stats(config, dataset_stats)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=INPUT_STEPS[config.backbone](config, steps),
        output_steps=[steps.unnormalize, steps.to_cpu],
    )


def pi05_input_steps(config: CFVLAConfig, steps: Any) -> list:
    """Build pi0.5's input pipeline: normalise, then the discretised state and the task go into the prompt."""
    return [
        steps.rename_observations,
        steps.add_batch_dim,
        steps.normalize,  # before the prompt step: it discretises the state normalised to [-1, 1]
        FillMissingTaskStep(task_when_missing=config.task_when_missing),
        Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.pi05_max_state_dim),
        pi05_tokenizer_step(config),
        steps.to_device,
    ]


def lite_input_steps(config: CFVLAConfig, steps: Any) -> list:
    """Build the lite input pipeline: byte-level task tokens, then normalisation on the device."""
    tokenizer = ByteTaskTokenizerStep(
        max_length=config.lite_max_task_tokens, task_when_missing=config.task_when_missing
    )
    return [steps.rename_observations, steps.add_batch_dim, tokenizer, steps.to_device, steps.normalize]


# backbone name -> the input steps it needs (a new backbone adds one line here)
INPUT_STEPS = {"lite": lite_input_steps, "pi05": pi05_input_steps}


TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json")


@ProcessorStepRegistry.register(name="cfvla_pi05_tokenizer")
@dataclass
class EmbeddedTokenizerStep(TokenizerProcessorStep):
    """LeRobot's tokenizer step that carries its tokenizer in the checkpoint, so loading needs no path or hub.

    The tokenizer's JSON files (``tokenizer.json``, ``tokenizer_config.json``, ``special_tokens_map.json``) are
    the step's state: saved as uint8 tensors in the step's safetensors file next to ``policy_preprocessor.json``.
    Loading a checkpoint tokenizes with that saved copy, whether or not ``tokenizer_name`` (a directory of the
    training machine, or a gated hub id) exists where it is loaded. Tokenization is the same as LeRobot's step
    (the saved copy is the same fast tokenizer, reloaded with ``AutoTokenizer`` from JSON files only).
    """

    def __post_init__(self) -> None:
        self._missing: Exception | None = None
        try:
            super().__post_init__()
        except (OSError, ValueError) as err:  # no such path or hub id here: a checkpoint brings its copy
            self._missing = err
            self.input_tokenizer = None

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Return the tokenizer's JSON files as uint8 tensors (empty before a tokenizer is loaded)."""
        if self.input_tokenizer is None:
            return {}
        with tempfile.TemporaryDirectory() as tmp:
            self.input_tokenizer.save_pretrained(tmp)
            return {
                name: torch.frombuffer(bytearray(Path(tmp, name).read_bytes()), dtype=torch.uint8).clone()
                for name in TOKENIZER_FILES
                if Path(tmp, name).is_file()
            }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Tokenize with the checkpoint's copy of the tokenizer."""
        from transformers import AutoTokenizer

        if "tokenizer.json" not in state:
            raise ValueError(f"The saved tokenizer state has no tokenizer.json (files: {sorted(state)}).")
        with tempfile.TemporaryDirectory() as tmp:
            for name, data in state.items():
                Path(tmp, name).write_bytes(data.numpy().tobytes())
            self.input_tokenizer = AutoTokenizer.from_pretrained(tmp)
        self._missing = None

    def __call__(self, transition: Any) -> Any:
        if self.input_tokenizer is None:
            raise OSError(
                f"Could not load the PaliGemma tokenizer {self.tokenizer_name!r} ({self._missing}), and this "
                "processor carries no saved copy. Point --policy.pi05_tokenizer_name_or_path at a local tokenizer "
                "directory (google/paligemma-3b-pt-224 is gated: accept its licence and log in first)."
            )
        return super().__call__(transition)


def pi05_tokenizer_step(config: CFVLAConfig) -> TokenizerProcessorStep:
    """LeRobot's tokenizer step with pi0.5's settings and ``pi05_tokenizer_name_or_path`` (hub id or directory)."""
    try:
        step = EmbeddedTokenizerStep(
            tokenizer_name=config.pi05_tokenizer_name_or_path,
            max_length=config.pi05_tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        )
        if step.input_tokenizer is None:
            raise step._missing
    except (OSError, ValueError) as e:
        raise OSError(
            f"Could not load the PaliGemma tokenizer {config.pi05_tokenizer_name_or_path!r} ({e}). Point "
            "--policy.pi05_tokenizer_name_or_path at a local tokenizer directory when the hub is unreachable "
            "(google/paligemma-3b-pt-224 is gated: accept its licence and log in first)."
        ) from e
    vocab = len(step.input_tokenizer)
    if vocab > config.pi05_vocab_size:
        raise ValueError(
            f"The tokenizer {config.pi05_tokenizer_name_or_path!r} has {vocab} tokens but the pi05 VLM embeds only "
            f"pi05_vocab_size={config.pi05_vocab_size}: raise pi05_vocab_size or use pi0.5's PaliGemma tokenizer."
        )
    return step
