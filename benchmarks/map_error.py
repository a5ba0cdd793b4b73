"""How closely few-step samplers reproduce a flow checkpoint's flow map, open loop, on recorded observations.

A shortcut policy distilled from a flow teacher should, from the same starting noise, land where the teacher's
ODE lands. This measures that directly, with no closed-loop noise: for ``--frames`` observations of a recorded
dataset and ``--noises`` starting noises each, the teacher's ``--reference-steps``-step Euler solution is the
reference endpoint, and every sampler listed (the teacher itself at few steps, and each checkpoint at its NFE) is
scored by its mean squared error to it, in the policy's normalised action space:

* ``mse``: mean over frames, noises, chunk steps and action dimensions of ``(a - a_ref)^2``;
* ``mean_policy_mse``: the same for the per-observation mean of the reference endpoints (a sampler that returns
  the mean of the modes; it is also the reference's variance across noises): a sampler at or above it keeps no
  more of the noise-to-action map than averaging does.

    python benchmarks/map_error.py <flow checkpoint> <checkpoint>[@NFE] ... --dataset-root <LeRobotDataset root>
    python benchmarks/map_error.py --bypass-seed 0 --rows shortcut_ft2,shortcut_ftnfeall2   # the bypass tier's
    python benchmarks/map_error.py --task gates --bypass-seed 0 --rows shortcut_ft2          # the gates tier's

A checkpoint without ``@NFE`` samples at its saved step count (``num_inference_steps``, or its method's default).
With ``--bypass-seed`` the teacher is
the bypass tier's ``flow10`` checkpoint of that training seed, each row its cached checkpoint of that seed sampled
as the row samples, and the data the tier's demos (every checkpoint must be on disk: the tier retrains lost ones);
``--task gates`` reads the same tier on the gates task (``benchmarks/results/gates_full``); ``--task gates_closed``
and the hidden-closure tasks likewise (the closed-gates probe: ``--results benchmarks/results/gates_closed_probe``).
Prints a table and writes ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from torch.utils.data import default_collate

from benchmarks.bypass.runner import TASK_NAMES
from benchmarks.common.results import run_metadata
from benchmarks.sim.dataset import REPO_ID
from benchmarks.sim.evaluate import load_policy

TEACHER_NFES = (1, 2, 10)


def frame_indices(total: int, frames: int) -> list[int]:
    """``frames`` evenly spaced indices of ``total`` frames."""
    return [int(i * total / frames) for i in range(frames)]


def raw_states(states: Any) -> list[list[float]]:
    """Rounded raw ``observation.state`` rows of the scored frames (for reading where the error lies)."""
    return [[round(float(x), 4) for x in state] for state in states]


def check_frames(frames: int, available: int, source: str) -> None:
    """Refuse more frames than ``source`` has (evenly spaced indices would repeat frames)."""
    if frames > available:
        raise SystemExit(f"--frames {frames} exceeds the {available} frames of {source}: lower --frames")


def observation_batch(
    dataset: LeRobotDataset, frames: int, pre: Any
) -> tuple[dict[str, Any], list[list[float]] | None]:
    """``frames`` evenly spaced frames of ``dataset``, collated and preprocessed, actions dropped, and their raw
    states (None when the data has no ``observation.state``)."""
    check_frames(frames, len(dataset), "the dataset")
    items = [dataset[i] for i in frame_indices(len(dataset), frames)]
    keep = [k for k in items[0] if k.startswith("observation.") or k == "task"]
    batch = default_collate([{k: item[k] for k in keep} for item in items])
    states = raw_states(batch["observation.state"]) if "observation.state" in batch else None
    return pre(batch), states


def endpoints(policy: Any, batch: dict[str, Any], noise: torch.Tensor) -> torch.Tensor:
    """The policy's action chunks from each of ``noise``'s (N, B, H, A) starting noises: (N, B, H, A)."""
    with torch.no_grad():
        chunks = [policy.predict_action_chunk(batch, noise=n) for n in noise]
    return torch.stack(chunks)[..., : noise.shape[-1]]


def scores(chunks: torch.Tensor, reference: torch.Tensor) -> dict[str, Any]:
    """``mse`` of (N, B, H, A) chunks to the reference endpoints (module docstring), and per frame (``per_frame``)."""
    error = (chunks - reference).pow(2)
    per_frame = error.mean(dim=(0, 2, 3))
    return {"mse": float(error.mean()), "per_frame": [round(float(e), 6) for e in per_frame]}


def parse_target(text: str) -> tuple[str, dict[str, Any]]:
    """``<checkpoint>[@NFE]`` -> (checkpoint, evaluation overrides)."""
    path, _, nfe = text.rpartition("@") if "@" in text else (text, "", "")
    return path, ({"num_inference_steps": int(nfe)} if nfe else {})


def rollout_batch(
    checkpoint: str,
    overrides: dict[str, Any],
    episodes: int,
    frames: int,
    task: str,
    pre: Any,
    env: str = "bypass",
) -> tuple[dict[str, Any], list[list[float]]]:
    """``frames`` evenly spaced observations of ``episodes`` closed-loop bypass episodes of ``checkpoint`` (the
    states a policy visits, not the demos'), preprocessed, and their raw states."""
    from dataclasses import replace

    from benchmarks.bypass.runner import PROFILES, evaluate

    profile = replace(PROFILES["full"].for_task(env), eval_episodes=episodes)
    data = evaluate(checkpoint, overrides, profile, keep_episode_data=True)["episode_data"]
    observations = {k: v for k, v in data.items() if k.startswith("observation.")}
    available = len(observations["observation.state"])
    check_frames(frames, available, f"{episodes} closed-loop episodes")
    batch = {k: v[frame_indices(available, frames)] for k, v in observations.items()}
    return pre({**batch, "task": [task] * frames}), raw_states(batch["observation.state"])


def bypass_targets(
    seed: int, rows: list[str], results: Path, work_dir: Path, env: str = "bypass"
) -> tuple[str, list, Path]:
    """The bypass tier's flow10 checkpoint of ``seed``, ``rows``' checkpoints with their sampling settings, and the
    demos' root, from the tier's cache under ``results``."""
    from benchmarks.bypass.runner import PROFILES, ensure_dataset, tier_row, train_spec
    from benchmarks.common.results import ResultCache

    profile, cache = PROFILES["full"].for_task(env), ResultCache(results / "runs")

    def checkpoint(row_id: str) -> str:
        record = cache.get(train_spec(tier_row(row_id), seed, profile))
        path = record and record["result"]["checkpoint"]
        if not path or not Path(path, "config.json").is_file():
            raise SystemExit(
                f"the bypass tier's {row_id} checkpoint of seed {seed} is not on disk ({path}): "
                f"run benchmarks/bypass_tier.py --task {env} --seeds {seed} --rows {row_id} first"
            )
        return path

    targets = [(r, checkpoint(r), dict(tier_row(r).infer)) for r in rows]
    return checkpoint("flow10"), targets, ensure_dataset(profile, work_dir)[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "teacher", nargs="?", help="a method=flow checkpoint: its many-step ODE is the reference"
    )
    parser.add_argument("checkpoints", nargs="*", help="<checkpoint>[@NFE] to score against it")
    parser.add_argument("--dataset-root", help="the LeRobotDataset the checkpoints trained on")
    parser.add_argument(
        "--bypass-seed", type=int, default=None, help="score the bypass tier's rows of this seed"
    )
    parser.add_argument("--rows", default="", help="with --bypass-seed: comma-separated bypass tier rows")
    parser.add_argument("--task", choices=TASK_NAMES, default="bypass", help="with --bypass-seed")
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help="the tier's results (default: benchmarks/results/<task>_full)",
    )
    parser.add_argument(
        "--work-dir", type=Path, default=Path.home() / ".cache" / "lerobot_policy_cfvla" / "bench"
    )
    parser.add_argument(
        "--rollouts",
        type=int,
        default=0,
        help="with --bypass-seed: score on the observations of this many closed-loop episodes of the first row "
        "(the states it visits) instead of the demos'",
    )
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--noises", type=int, default=4, help="starting noises per frame")
    parser.add_argument("--reference-steps", type=int, default=64)
    parser.add_argument("--noise-seed", type=int, default=0, help="seed of the starting noises")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default: print only)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()

    targets = [(None, *parse_target(t)) for t in args.checkpoints]
    if args.bypass_seed is not None:
        rows = [r.strip() for r in args.rows.split(",") if r.strip()]
        args.teacher, tier_targets, args.dataset_root = bypass_targets(
            args.bypass_seed,
            rows,
            args.results or Path(f"benchmarks/results/{args.task}_full"),
            args.work_dir,
            args.task,
        )
        targets += tier_targets
    if args.task != "bypass" and args.bypass_seed is None:
        parser.error("--task names the tier whose rows --bypass-seed scores: give --bypass-seed too")
    if args.teacher is None or args.dataset_root is None:
        parser.error("give a teacher checkpoint and --dataset-root, or --bypass-seed")
    method = json.loads(Path(args.teacher, "config.json").read_text()).get("method")
    if method != "flow":
        raise SystemExit(f"{args.teacher} is a method={method} checkpoint; the reference is a flow's ODE")
    dataset = LeRobotDataset(REPO_ID, root=args.dataset_root)
    reference_steps = {"num_inference_steps": args.reference_steps}
    teacher, pre, _ = load_policy(args.teacher, reference_steps, None, dataset.meta)
    if args.rollouts:
        if args.bypass_seed is None or not targets:
            parser.error("--rollouts needs --bypass-seed and a row whose episodes to score on")
        task = str(dataset.meta.tasks.index[0])
        batch, frame_state = rollout_batch(
            targets[0][1], targets[0][2], args.rollouts, args.frames, task, pre, args.task
        )
        frame_index = None
    else:
        batch, frame_state = observation_batch(dataset, args.frames, pre)
        frame_index = frame_indices(len(dataset), args.frames)
    action_dim = teacher.config.output_features["action"].shape[0]
    generator = torch.Generator().manual_seed(args.noise_seed)
    shape = (args.noises, args.frames, teacher.config.chunk_size, action_dim)
    noise = torch.randn(shape, generator=generator)
    reference = endpoints(teacher, batch, noise)
    mean_policy = reference.mean(0, keepdim=True).expand_as(reference)
    result: dict[str, Any] = {
        "meta": run_metadata(
            ["python", "-m", "benchmarks.map_error", *(argv if argv is not None else sys.argv[1:])]
        ),
        "teacher": str(args.teacher),
        "reference_steps": args.reference_steps,
        "frames": args.frames,
        "noises": args.noises,
        "noise_seed": args.noise_seed,
        "bypass_seed": args.bypass_seed,
        "mean_policy_mse": float((mean_policy - reference).pow(2).mean()),
        "frames_from": f"{args.rollouts} closed-loop episodes of {targets[0][0]}"
        if args.rollouts
        else "the demos",
        "frame_index": frame_index,
        "frame_state": frame_state,
        "samplers": [],
    }
    teacher_targets = [(None, str(args.teacher), {"num_inference_steps": n}) for n in TEACHER_NFES]
    for row, path, overrides in teacher_targets + targets:
        policy, _, _ = load_policy(path, overrides, None, dataset.meta)  # the method is built at load
        nfe = int(policy.method.num_evaluations(policy.trained_steps))
        entry = {"checkpoint": path, "label": f"{policy.config.method} NFE {nfe}", "nfe": nfe, "row": row}
        result["samplers"].append(entry | scores(endpoints(policy, batch, noise), reference))
    result["seconds"] = round(time.perf_counter() - start, 1)

    print(
        f"reference: {args.teacher} at {args.reference_steps} Euler steps; {args.frames} frames x {args.noises} noises"
    )
    print(f"{result['mean_policy_mse']:.4f}  the mean of the reference endpoints (the mean of the modes)")
    for entry in result["samplers"]:
        print(f"{entry['mse']:.4f}  {entry['label']:18s} {entry['row'] or entry['checkpoint']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
