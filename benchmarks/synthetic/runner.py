"""Train and evaluate every benchmark row on the synthetic task with the plugin's own policy code.

Each training run uses ``CFVLAPolicy`` + ``make_cfvla_pre_post_processors`` in a plain loop (forward, backward,
clip, AdamW step, the config's cosine schedule, ``policy.update()``), as ``examples/python_api.py`` does.
Rows that differ only at inference (flow NFE 2, cf without refinement) are evaluated on the checkpoint of their
training row, reloaded with ``from_pretrained`` and CLI-style overrides, the way ``lerobot-eval`` applies
``--policy.<field>=...``.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature

from lerobot_policy_cfvla import CFVLAConfig, CFVLAPolicy, make_cfvla_pre_post_processors

from ..common.results import ResultCache, RunSpec, config_key
from ..common.rows import FLOW_TEACHER, Row
from .metrics import mean_metrics, observation_metrics
from .task import ACTION_DIM, STATE_DIM, SyntheticDataset, SyntheticTask, make_dataset

BENCH_VERSION = 1  # bump when a change to this tier's code changes results (invalidates the cache)
INSTRUCTION = "reach"  # the lite tokenizer needs a task string: one fixed, short instruction (5 tokens)
METRICS = (
    "coverage",
    "valid_share",
    "energy_distance",
    "nearest_mode_error",
    "mean_distance",
    "nfe",
    "train_seconds",
)


@dataclass(frozen=True)
class Settings:
    """Everything besides the row and the seed that a result depends on."""

    steps: int = 1000
    batch_size: int = 128
    dataset_size: int = 4096
    data_seed: int = 1234
    phase1_fraction: float = 1.0 / 3.0  # cf: Phase I for this share of the steps, then Phase II
    lite_dim: int = 64
    lite_heads: int = 4
    lite_encoder_layers: int = 1
    lite_expert_layers: int = 1
    lite_mlp_ratio: float = 2.0
    optimizer_lr: float = 3e-4
    eval_observations: int = 16
    samples_per_observation: int = 64
    reference_per_observation: int = 128
    eval_seed: int = 4321
    valid_threshold: float = 0.3  # normalised RMS distance to a mode that counts as "on the mode"
    plot_observations: tuple[int, ...] = (0,)  # eval observations whose samples are kept for the plots

    def as_dict(self) -> dict:
        return asdict(self)


def policy_config(task: SyntheticTask, settings: Settings, train: dict[str, Any]) -> CFVLAConfig:
    """CFVLAConfig for a state-only input (no images), chunk = the task's horizon."""
    fields: dict[str, Any] = {
        "device": "cpu",
        "backbone": "lite",
        "normalization_mapping": {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        },
        "input_features": {"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        "chunk_size": task.horizon,
        "n_action_steps": task.horizon,
        "lite_dim": settings.lite_dim,
        "lite_heads": settings.lite_heads,
        "lite_encoder_layers": settings.lite_encoder_layers,
        "lite_expert_layers": settings.lite_expert_layers,
        "lite_mlp_ratio": settings.lite_mlp_ratio,
        "lite_max_task_tokens": len(INSTRUCTION.encode()),
        "optimizer_lr": settings.optimizer_lr,
        "phase1_steps": int(settings.steps * settings.phase1_fraction),
        "push_to_hub": False,
    }
    fields.update(train)
    return CFVLAConfig(**fields)


def torch_stats(dataset: SyntheticDataset) -> dict[str, dict[str, torch.Tensor]]:
    return {k: {s: torch.as_tensor(v) for s, v in d.items()} for k, d in dataset.stats().items()}


@dataclass
class Trained:
    """A trained policy with its processors and training facts."""

    policy: CFVLAPolicy
    pre: Any
    post: Any
    seconds: float
    final_logs: dict[str, float]


def train_policy(config: CFVLAConfig, dataset: SyntheticDataset, settings: Settings, seed: int) -> Trained:
    """Train ``settings.steps`` optimizer steps on batches drawn (with replacement) from ``dataset``."""
    torch.manual_seed(seed)
    policy = CFVLAPolicy(config)
    pre, post = make_cfvla_pre_post_processors(config, torch_stats(dataset))
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, settings.steps)
    generator = torch.Generator().manual_seed(seed)
    states = torch.from_numpy(dataset.state)
    actions = torch.from_numpy(dataset.action)
    policy.train()
    start = time.perf_counter()
    logs: dict[str, float] = {}
    for _ in range(settings.steps):
        idx = torch.randint(len(states), (settings.batch_size,), generator=generator)
        raw = {"observation.state": states[idx], "action": actions[idx], "task": [INSTRUCTION] * len(idx)}
        loss, logs = policy.forward(pre(raw))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        policy.update()
    policy.eval()
    final = {"loss": float(loss.item()), **{k: float(v) for k, v in logs.items()}}
    return Trained(policy, pre, post, time.perf_counter() - start, final)


def with_overrides(trained: Trained, overrides: dict[str, Any], workdir: str) -> CFVLAPolicy:
    """The trained checkpoint reloaded with inference-time overrides (``--<field>=<value>``), or itself."""
    if not overrides:
        return trained.policy
    trained.policy.save_pretrained(workdir)
    cli = [f"--{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in overrides.items()]
    config = PreTrainedConfig.from_pretrained(workdir, cli_overrides=cli)
    with contextlib.redirect_stdout(io.StringIO()):  # LeRobot prints "Loading weights from local directory"
        policy = CFVLAPolicy.from_pretrained(workdir, config=config)
    policy.eval()
    return policy


@torch.no_grad()
def sample_chunks(
    policy: CFVLAPolicy, pre: Any, post: Any, states: np.ndarray, n: int, seed: int, max_batch: int = 1024
) -> tuple[np.ndarray, float]:
    """``n`` sampled chunks per state, raw action units (S, n, H, d), and the measured NFE per chunk."""
    backbone = policy.model.backbone
    original = backbone.predict
    counter = {"evaluations": 0, "chunks": 0}

    def counting_predict(*args: Any, **kwargs: Any) -> Any:
        counter["evaluations"] += 1
        return original(*args, **kwargs)

    torch.manual_seed(seed)
    repeated = np.repeat(states, n, axis=0)
    out = []
    backbone.predict = counting_predict  # instance attribute shadows the method for this call only
    try:
        for begin in range(0, len(repeated), max_batch):
            part = torch.from_numpy(repeated[begin : begin + max_batch])
            batch = pre({"observation.state": part, "task": [INSTRUCTION] * len(part)})
            out.append(post(policy.predict_action_chunk(batch)).numpy())
            counter["chunks"] += 1
    finally:
        del backbone.predict
    chunks = np.concatenate(out).reshape(len(states), n, *out[0].shape[1:])
    return chunks, counter["evaluations"] / counter["chunks"]


def evaluate(
    policy: CFVLAPolicy,
    trained: Trained,
    task: SyntheticTask,
    dataset: SyntheticDataset,
    settings: Settings,
    seed: int,
) -> dict[str, Any]:
    """Metrics of ``policy`` on fixed evaluation observations (normalised action space)."""
    stats = dataset.stats()["action"]
    mean, std = stats["mean"].astype(np.float64), stats["std"].astype(np.float64)
    theta = task.eval_theta(settings.eval_observations)
    n_obs = len(theta)
    samples, nfe = sample_chunks(
        policy, trained.pre, trained.post, task.states(theta), settings.samples_per_observation, seed + 1
    )
    rng = np.random.default_rng(settings.eval_seed)
    modes = task.modes(theta)
    per_obs = []
    for i in range(n_obs):
        reference = task.draw_many(theta[i], settings.reference_per_observation, rng)
        per_obs.append(
            observation_metrics(
                (samples[i] - mean) / std,
                (modes[i] - mean) / std,
                (reference - mean) / std,
                settings.valid_threshold,
            )
        )
    result: dict[str, Any] = mean_metrics(per_obs)
    result["nfe"] = nfe
    result["train_seconds"] = trained.seconds
    result["final_train_logs"] = trained.final_logs
    result["plot"] = {
        str(i): {
            "theta": float(theta[i]),
            "samples": np.round(samples[i], 3).tolist(),
            "modes": np.round(modes[i], 3).tolist(),
        }
        for i in settings.plot_observations
        if i < n_obs
    }
    return result


def run_spec(task: SyntheticTask, row: Row, seed: int, settings: Settings) -> RunSpec:
    """The cache identity of (task, row, seed): every setting the result depends on."""
    config = {
        "bench_version": BENCH_VERSION,
        "task": task.as_dict(),
        "settings": settings.as_dict(),
        "train": row.train,
        "infer": row.infer,
        "instruction": INSTRUCTION,
    }
    return RunSpec(group=task.name, row=row.id, seed=seed, config=config)


TrainFn = Callable[[CFVLAConfig, SyntheticDataset, Settings, int], Trained]
TEACHER_DIR = Path.home() / ".cache" / "lerobot_policy_cfvla" / "synthetic_teachers"


def with_teacher(
    train: dict[str, Any],
    task: SyntheticTask,
    dataset: SyntheticDataset,
    settings: Settings,
    seed: int,
    train_fn: TrainFn,
    teacher_dir: Path,
) -> dict[str, Any]:
    """Replace ``FLOW_TEACHER`` in a row's training fields by the flow row's checkpoint (trained once, kept)."""
    if FLOW_TEACHER not in train.values():
        return train
    flow = {"method": "flow"}
    key = config_key(
        {"bench": BENCH_VERSION, "task": task.as_dict(), "settings": settings.as_dict(), "seed": seed}
    )
    path = teacher_dir / f"{task.name}-seed{seed}-{key}"
    if not (path / "model.safetensors").is_file():
        train_fn(policy_config(task, settings, flow), dataset, settings, seed).policy.save_pretrained(path)
    return {k: (str(path) if v == FLOW_TEACHER else v) for k, v in train.items()}


def run_benchmark(
    tasks: Sequence[SyntheticTask],
    rows_per_task: dict[str, Sequence[Row]],
    seeds: Sequence[int],
    settings: Settings,
    cache: ResultCache,
    train_fn: TrainFn = train_policy,
    log: Callable[[str], None] = print,
    provenance: dict[str, Any] | None = None,
    teacher_dir: Path = TEACHER_DIR,
) -> list[dict]:
    """Every (task, row, seed) record, computing only the missing ones (one training per checkpoint group).

    ``provenance`` (e.g. git commit) is stored in each new record. It is not part of the cache key: a cached
    result is reused after a code change, so bump ``BENCH_VERSION`` or use a fresh output folder when the
    method or backbone code changes what a run would give.
    """
    jobs = []  # (task, seed, rows sharing one training)
    for task in tasks:
        groups: dict[str, list[Row]] = {}
        for row in rows_per_task[task.name]:
            groups.setdefault(row.train_id, []).append(row)
        for seed in seeds:
            jobs += [(task, seed, group) for group in groups.values()]
    records: dict[str, dict] = {}
    todo = []
    for task, seed, group in jobs:
        missing = []
        for row in group:
            spec = run_spec(task, row, seed, settings)
            cached = cache.get(spec)
            if cached is None:
                missing.append(row)
            else:
                records[spec.key] = cached
        if missing:
            todo.append((task, seed, missing))
    log(f"{len(jobs)} trainings in this benchmark, {len(jobs) - len(todo)} fully cached, {len(todo)} to run")
    datasets = {task.name: make_dataset(task, settings.dataset_size, settings.data_seed) for task in tasks}
    start = time.perf_counter()
    for done, (task, seed, missing) in enumerate(todo, start=1):
        data = datasets[task.name]
        train = with_teacher(missing[0].train, task, data, settings, seed, train_fn, teacher_dir)
        trained = train_fn(policy_config(task, settings, train), data, settings, seed)
        with tempfile.TemporaryDirectory() as workdir:
            for row in missing:
                policy = with_overrides(trained, row.infer, workdir)
                result = evaluate(policy, trained, task, data, settings, seed)
                spec = run_spec(task, row, seed, settings)
                records[spec.key] = cache.put(spec, result, **(provenance or {}))
                log(
                    f"  {task.name} {row.id:15s} seed {seed}: coverage {result['coverage']:.2f} "
                    f"valid {result['valid_share']:.2f} energy {result['energy_distance']:.3f} "
                    f"NFE {result['nfe']:g}"
                )
        elapsed = time.perf_counter() - start
        eta = elapsed / done * (len(todo) - done)
        log(
            f"[{done}/{len(todo)}] {task.name} {missing[0].train_id} seed {seed}: trained in "
            f"{trained.seconds:.1f} s; elapsed {elapsed / 60:.1f} min, ETA {eta / 60:.1f} min"
        )
    ordered = []
    for task in tasks:
        for row in rows_per_task[task.name]:
            for seed in seeds:
                ordered.append(records[run_spec(task, row, seed, settings).key])
    return ordered
