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

A checkpoint without ``@NFE`` samples at its saved ``num_inference_steps``. Prints a table and writes ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from torch.utils.data import default_collate

from benchmarks.sim.dataset import REPO_ID
from benchmarks.sim.evaluate import load_policy

TEACHER_NFES = (1, 2, 10)


def observation_batch(dataset: LeRobotDataset, frames: int, pre: Any) -> dict[str, Any]:
    """``frames`` evenly spaced frames of ``dataset``, collated and preprocessed, actions dropped."""
    if frames > len(dataset):
        raise SystemExit(f"--frames {frames} exceeds the dataset's {len(dataset)} frames")
    step = len(dataset) / frames
    items = [dataset[int(i * step)] for i in range(frames)]
    keep = [k for k in items[0] if k.startswith("observation.") or k == "task"]
    return pre(default_collate([{k: item[k] for k in keep} for item in items]))


def endpoints(policy: Any, batch: dict[str, Any], noise: torch.Tensor) -> torch.Tensor:
    """The policy's action chunks from each of ``noise``'s (N, B, H, A) starting noises: (N, B, H, A)."""
    with torch.no_grad():
        chunks = [policy.predict_action_chunk(batch, noise=n) for n in noise]
    return torch.stack(chunks)[..., : noise.shape[-1]]


def scores(chunks: torch.Tensor, reference: torch.Tensor) -> dict[str, float]:
    """``mse`` of (N, B, H, A) chunks to the reference endpoints (module docstring)."""
    return {"mse": float((chunks - reference).pow(2).mean())}


def parse_target(text: str) -> tuple[str, dict[str, Any]]:
    """``<checkpoint>[@NFE]`` -> (checkpoint, evaluation overrides)."""
    path, _, nfe = text.rpartition("@") if "@" in text else (text, "", "")
    return path, ({"num_inference_steps": int(nfe)} if nfe else {})


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("teacher", help="a method=flow checkpoint: its many-step ODE is the reference")
    parser.add_argument("checkpoints", nargs="*", help="<checkpoint>[@NFE] to score against it")
    parser.add_argument("--dataset-root", required=True, help="the LeRobotDataset the checkpoints trained on")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--noises", type=int, default=4, help="starting noises per frame")
    parser.add_argument("--reference-steps", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default: print only)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()

    method = json.loads(Path(args.teacher, "config.json").read_text()).get("method")
    if method != "flow":
        raise SystemExit(f"{args.teacher} is a method={method} checkpoint; the reference is a flow's ODE")
    dataset = LeRobotDataset(REPO_ID, root=args.dataset_root)
    reference_steps = {"num_inference_steps": args.reference_steps}
    teacher, pre, _ = load_policy(args.teacher, reference_steps, None, dataset.meta)
    batch = observation_batch(dataset, args.frames, pre)
    action_dim = teacher.config.output_features["action"].shape[0]
    generator = torch.Generator().manual_seed(args.seed)
    shape = (args.noises, args.frames, teacher.config.chunk_size, action_dim)
    noise = torch.randn(shape, generator=generator)
    reference = endpoints(teacher, batch, noise)
    mean_policy = reference.mean(0, keepdim=True).expand_as(reference)
    result: dict[str, Any] = {
        "teacher": str(args.teacher),
        "reference_steps": args.reference_steps,
        "frames": args.frames,
        "noises": args.noises,
        "seed": args.seed,
        "mean_policy_mse": float((mean_policy - reference).pow(2).mean()),
        "samplers": [],
    }
    targets = [(str(args.teacher), {"num_inference_steps": nfe}) for nfe in TEACHER_NFES]
    for path, overrides in targets + [parse_target(t) for t in args.checkpoints]:
        policy, _, _ = load_policy(path, overrides, None, dataset.meta)  # the method is built at load
        nfe = policy.config.num_inference_steps
        entry = {"checkpoint": path, "label": f"{policy.config.method} NFE {nfe}", "nfe": nfe}
        result["samplers"].append(entry | scores(endpoints(policy, batch, noise), reference))
    result["seconds"] = round(time.perf_counter() - start, 1)

    print(
        f"reference: {args.teacher} at {args.reference_steps} Euler steps; {args.frames} frames x {args.noises} noises"
    )
    print(f"{result['mean_policy_mse']:.4f}  the mean of the reference endpoints (the mean of the modes)")
    for entry in result["samplers"]:
        print(f"{entry['mse']:.4f}  {entry['label']:22s} {entry['checkpoint']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
