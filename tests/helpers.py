"""Test helpers: tiny configs, oracle experts, and real LeRobotDatasets written locally."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors.torch import load_file

from benchmarks.common.tiny_pi05 import lerobot_pi05_at_tiny_sizes
from lerobot_policy_cfvla import CFVLAConfig
from lerobot_policy_cfvla.methods import Prediction

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(2)

STATE_DIM = 2
ACTION_DIM = 2
CHUNK = 8
TASK = "Push the T-shaped block onto the T-shaped target."


def tiny_features(image_size: int = 32) -> tuple[dict, dict]:
    inputs = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return inputs, outputs


def tiny_config(**overrides) -> CFVLAConfig:
    inputs, outputs = tiny_features()
    fields = {
        "input_features": inputs,
        "output_features": outputs,
        "device": "cpu",
        "backbone": "lite",
        "chunk_size": CHUNK,
        "n_action_steps": CHUNK,
        "lite_dim": 32,
        "lite_heads": 2,
        "lite_encoder_layers": 1,
        "lite_expert_layers": 1,
        "lite_image_size": 32,
        "lite_max_task_tokens": 16,
        "phase1_steps": 2,
        "push_to_hub": False,
    }
    fields.update(overrides)
    if fields["backbone"] != "lite":  # the lite sizes above are refused with another backbone
        fields = {k: v for k, v in fields.items() if not k.startswith("lite_") or k in overrides}
    return CFVLAConfig(**fields)


def tiny_stats() -> dict:
    ones = np.ones(STATE_DIM, dtype=np.float32)
    return {
        "observation.state": {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones},
        "action": {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones},
    }


def raw_batch(batch_size: int = 4, with_actions: bool = True, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    batch = {
        "observation.image": torch.rand(batch_size, 3, 32, 32, generator=g),
        "observation.state": torch.randn(batch_size, STATE_DIM, generator=g),
        "task": [TASK] * batch_size,
    }
    if with_actions:
        batch["action"] = torch.randn(batch_size, CHUNK, ACTION_DIM, generator=g)
        batch["action_is_pad"] = torch.zeros(batch_size, CHUNK, dtype=torch.bool)
    return batch


class OracleExpert:
    """A perfect expert for a known target ``a``: velocity ``(x - a) / step(t)``, fixed log-variance.

    ``(x - a) / t`` is the flow-matching velocity of the straight path that ends at ``a``; CF's fine pass
    predicts the residual ``x - a`` scaled by the inverse of its update step.
    """

    def __init__(
        self,
        target: torch.Tensor,
        log_var: float = -4.0,
        fine_time: float | None = None,
        fine_step: float = 1.0,
    ):
        self.target = target
        self.log_var = log_var
        self.fine_time = fine_time
        self.fine_step = fine_step
        self.calls: list[float] = []

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> Prediction:
        time = float(t[0])
        self.calls.append(round(time, 6))
        scale = t.to(x.dtype)[:, None, None]
        if self.fine_time is not None:
            is_fine = (scale - self.fine_time).abs() < 1e-6
            scale = torch.where(is_fine, torch.full_like(scale, self.fine_step), scale)
        return Prediction(velocity=(x - self.target) / scale, log_var=torch.full_like(x, self.log_var))


def write_tiny_dataset(root: Path, episodes: int = 3, frames: int = 24, image_size: int = 384, seed: int = 0):
    """A PushT-shaped LeRobotDataset (image HxW = PushT env's, 2-d state and action) written with LeRobot's API."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.image": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["x", "y"]},
    }
    dataset = LeRobotDataset.create(
        repo_id="local/cfvla_tiny", fps=10, root=root, features=features, use_videos=False
    )
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        start = rng.uniform(100, 400, size=2)
        goal = rng.uniform(100, 400, size=2)
        for i in range(frames):
            pos = start + (goal - start) * i / frames
            image = np.full((image_size, image_size, 3), 255, dtype=np.uint8)
            px = (pos / 512 * image_size).astype(int).clip(0, image_size - 8)
            image[px[1] : px[1] + 8, px[0] : px[0] + 8] = (0, 0, 255)
            dataset.add_frame(
                {
                    "observation.image": image,
                    "observation.state": pos.astype(np.float32),
                    "action": (start + (goal - start) * (i + 1) / frames).astype(np.float32),
                    "task": TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return dataset


# --- pi05 backbone ------------------------------------------------------------------------------------------


def tiny_pi05_fields() -> dict:
    """The ``pi05_*`` size fields of the tiny pi0.5 (``TINY_SIZES``) used by the pi05 tests."""
    from lerobot_policy_cfvla.backbones.pi05_network import TINY_SIZES

    return {f"pi05_{name}": value for name, value in vars(TINY_SIZES).items()}


def tiny_pi05_config(**overrides) -> CFVLAConfig:
    """A CF-VLA config on a tiny pi05 backbone (real-dim actions padded to 32, as pi0.5)."""
    fields = {"backbone": "pi05", **tiny_pi05_fields(), "pi05_tokenizer_max_length": 48}
    fields.update(overrides)
    return tiny_config(**fields)


def tiny_pi05_stats() -> dict:
    """Stats with everything both normalisations read (pi05 uses QUANTILES: q01 / q99)."""
    stats = tiny_stats()
    for entry in stats.values():
        entry["q01"], entry["q99"] = entry["min"], entry["max"]
    return stats


def pi05_batch(batch_size: int = 3, seed: int = 0, with_actions: bool = True) -> dict:
    """A preprocessed batch for the tiny pi05: images in [0, 1], prompt tokens with right padding."""
    g = torch.Generator().manual_seed(seed)
    length = 12
    mask = torch.zeros(batch_size, length, dtype=torch.bool)
    for i in range(batch_size):
        mask[i, : length - 4 * (i % 3)] = True
    batch = {
        "observation.image": torch.rand(batch_size, 3, 40, 48, generator=g),
        "observation.state": torch.randn(batch_size, STATE_DIM, generator=g),
        "observation.language.tokens": torch.randint(0, 500, (batch_size, length), generator=g) * mask,
        "observation.language.attention_mask": mask,
    }
    if with_actions:
        batch["action"] = torch.randn(batch_size, CHUNK, ACTION_DIM, generator=g)
        batch["action_is_pad"] = torch.zeros(batch_size, CHUNK, dtype=torch.bool)
    return batch


def same_noise_chunks(policies, batch: dict, seed: int = 1) -> list[torch.Tensor]:
    """Each policy's action chunk for ``batch`` from one noise draw and torch seed (cf's posterior sample)."""
    noise = torch.randn(
        len(next(iter(batch.values()))), CHUNK, 32, generator=torch.Generator().manual_seed(2)
    )
    chunks = []
    for policy in policies:
        torch.manual_seed(seed)
        chunks.append(policy.predict_action_chunk(batch, noise=noise))
    return chunks


def save_tiny_lerobot_pi05(path: Path, seed: int = 0, **config_overrides) -> Path:
    """Build LeRobot's own ``PI05Policy`` at tiny sizes and save it as a pi0.5 checkpoint in ``path``."""
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_policy_cfvla.backbones.pi05_network import TINY_SIZES

    inputs, outputs = tiny_features()
    torch.manual_seed(seed)
    with lerobot_pi05_at_tiny_sizes():
        config = PI05Config(
            device="cpu",
            chunk_size=CHUNK,
            n_action_steps=CHUNK,
            image_resolution=(TINY_SIZES.image_size, TINY_SIZES.image_size),
            input_features=dict(inputs),
            output_features=dict(outputs),
            push_to_hub=False,
            **config_overrides,
        )
        PI05Policy(config).save_pretrained(path)
    return path


def write_tiny_paligemma_tokenizer(path: Path, texts: list[str] | None = None, vocab_size: int = 400) -> Path:
    """Train a byte-level BPE tokenizer with PaliGemma's special tokens and save it for AutoTokenizer.

    Like PaliGemma's: <pad>=0, <eos>=1, <bos>=2, <unk>=3, a BOS before every prompt; byte-level, so any prompt
    (task text and pi0.5's discretised state digits) tokenizes. Stays below the tiny VLM's 512-token vocab.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    tokenizer = Tokenizer(models.BPE(unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    corpus = texts or [f"Task: {TASK.lower()}, State: {i} {255 - i};\nAction: " for i in range(0, 256, 5)]
    tokenizer.train_from_iterator(corpus, trainer=trainer)
    tokenizer.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>"
    )
    fast.save_pretrained(path)
    return path


# lerobot-train flags of a tiny lite cfvla policy on the tiny PushT-like dataset (write_tiny_dataset)
TINY_LITE_ARGS = [
    "--policy.type=cfvla",
    "--policy.backbone=lite",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.chunk_size=8",
    "--policy.n_action_steps=8",
    "--policy.lite_dim=32",
    "--policy.lite_heads=2",
    "--policy.lite_encoder_layers=1",
    "--policy.lite_expert_layers=1",
    "--policy.lite_image_size=32",
    "--policy.phase1_steps=3",
    f"--policy.task_when_missing={TASK}",
]


BIN = Path(sys.executable).parent  # lerobot-train, lerobot-eval, accelerate of this environment


def run_cli(args: list[str], cwd: Path) -> str:
    """Run a CLI offline (no hub, no wandb, headless MuJoCo); assert it succeeds; return stdout + stderr."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{args[0]} failed:\n{output[-6000:]}"
    return output


def train_args(
    dataset_root: Path, out_dir: Path, steps: int, save_freq: int, batch_size: int, seed: int | None = 0
) -> list[str]:
    """lerobot-train's dataset, output and loop arguments for a tiny local dataset (after the policy's)."""
    args = [
        "--dataset.repo_id=local/cfvla_tiny",
        f"--dataset.root={dataset_root}",
        f"--output_dir={out_dir}",
        f"--steps={steps}",
        f"--save_freq={save_freq}",
        "--log_freq=1",
        f"--batch_size={batch_size}",
        "--num_workers=0",
    ]
    return args if seed is None else [*args, f"--seed={seed}"]


def resume_training(out_dir: Path, from_step: int, steps: int, cwd: Path) -> str:
    """``lerobot-train --resume=true`` from the checkpoint of ``from_step`` up to ``steps``; returns the log."""
    config_path = out_dir / "checkpoints" / f"{from_step:06d}" / "pretrained_model" / "train_config.json"
    return run_cli(
        [
            str(BIN / "lerobot-train"),
            "--resume=true",
            f"--config_path={config_path}",
            f"--steps={steps}",
            f"--save_freq={from_step}",
            "--log_freq=1",
        ],
        cwd,
    )


def trained_steps(pretrained_dir: Path) -> int:
    """The phase counter stored in a checkpoint's model.safetensors."""
    return int(load_file(str(pretrained_dir / "model.safetensors"))["model.trained_steps"])


def eval_pusht_episode(
    pretrained_dir: Path, eval_dir: Path, cwd: Path, episode_length: int = 300, extra: tuple[str, ...] = ()
) -> dict:
    """``lerobot-eval --policy.path=...`` (plus ``extra`` arguments) for one PushT episode.

    Returns eval_info.json's ``overall``, with the command's output under ``"log"``.
    """
    output = run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={pretrained_dir}",
            "--policy.device=cpu",
            "--env.type=pusht",
            f"--env.episode_length={episode_length}",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={eval_dir}",
            "--seed=0",
            *extra,
        ],
        cwd,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert [task["task_group"] for task in info["per_task"]] == ["pusht"]
    overall = info["overall"]
    assert overall["n_episodes"] == 1 and overall["pc_success"] in (0.0, 100.0)
    assert all(Path(p).is_file() and Path(p).stat().st_size > 0 for p in overall["video_paths"])
    return {**overall, "log": output}


def tiny_pi05_args(tokenizer_dir: Path) -> list[str]:
    """lerobot-train's --policy.* arguments of a tiny cfvla pi05 policy with the tokenizer at ``tokenizer_dir``."""
    sizes = [f"--policy.{name}={value}" for name, value in tiny_pi05_fields().items()]
    return [
        "--policy.type=cfvla",
        "--policy.backbone=pi05",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.chunk_size=8",
        "--policy.n_action_steps=8",
        *sizes,
        f"--policy.pi05_tokenizer_name_or_path={tokenizer_dir}",
        "--policy.pi05_tokenizer_max_length=48",
        "--policy.phase1_steps=3",
        f"--policy.task_when_missing={TASK}",
    ]


def train_from_tiny_pi05(work: Path, *extra: str) -> tuple[str, Path, Path]:
    """Write a tiny dataset, tokenizer and LeRobot pi0.5 checkpoint in ``work``; train cfvla from it for 2 steps.

    Returns the log, the output dir and the pi0.5 checkpoint; ``extra`` are more lerobot-train arguments.
    """
    write_tiny_dataset(work / "dataset", episodes=3, frames=24)
    tokenizer = write_tiny_paligemma_tokenizer(work / "tokenizer")
    pi05 = save_tiny_lerobot_pi05(work / "pi05_checkpoint")
    out_dir = work / "train"
    first = run_cli(
        [
            str(BIN / "lerobot-train"),
            *tiny_pi05_args(tokenizer),
            f"--policy.pretrained_path={pi05}",
            *extra,
            *train_args(work / "dataset", out_dir, 2, 2, batch_size=2),
        ],
        work,
    )
    return first, out_dir, pi05
