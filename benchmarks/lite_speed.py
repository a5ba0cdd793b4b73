"""Training-step and sampling speed of the lite backbone per method, measured side by side in one process.

    python benchmarks/lite_speed.py --out benchmarks/results/lite_speed_cpu.json

Reports seconds per optimizer step (batch 32 by default) and milliseconds per predict_action_chunk (batch 1),
plus the expert-only sampling time (after the observation encoding), and ratios to flow NFE 10. Methods are
interleaved over repeats so that machine noise hits all of them alike.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import CFVLAConfig, CFVLAPolicy, make_cfvla_pre_post_processors

ROWS = {
    "cf (NFE 2)": {"method": "cf", "phase1_steps": 0},
    "cf w/o refinement (NFE 1)": {"method": "cf", "phase1_steps": 0, "refinement": False},
    "flow NFE 10": {"method": "flow", "num_inference_steps": 10},
    "flow NFE 2": {"method": "flow", "num_inference_steps": 2},
    "mip (NFE 2)": {"method": "mip"},
    "shortcut NFE 2 (distil, own d_min)": {"method": "shortcut"},
    "shortcut NFE 2 (self-consistency)": {"method": "shortcut", "shortcut_targets": "consistency"},
    "shortcut NFE 2 (distil, flow teacher)": {"method": "shortcut", "shortcut_teacher_path": "@flow"},
}
TEACHER = "@flow"  # replaced by a saved method=flow policy of the same sizes


def build(row: dict, args: argparse.Namespace):
    features_in = {
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, args.image_size, args.image_size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
    }
    config = CFVLAConfig(
        backbone="lite",
        device="cpu",
        input_features=features_in,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
        chunk_size=args.chunk_size,
        n_action_steps=args.chunk_size,
        push_to_hub=False,
        **row,
    )
    torch.manual_seed(0)
    policy = CFVLAPolicy(config)
    stats = {k: {"mean": torch.zeros(4), "std": torch.ones(4)} for k in ("observation.state", "action")}
    pre, _ = make_cfvla_pre_post_processors(config, stats)
    return policy, pre


def raw(batch_size: int, args: argparse.Namespace, with_actions: bool) -> dict:
    batch = {
        "observation.image": torch.rand(batch_size, 3, args.image_size, args.image_size),
        "observation.state": torch.randn(batch_size, 4),
        "task": ["Press a button from the top"] * batch_size,
    }
    if with_actions:
        batch["action"] = torch.randn(batch_size, args.chunk_size, 4)
    return batch


def time_train_step(policy, optimizer, batch) -> float:
    start = time.perf_counter()
    loss, _ = policy.forward(batch)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad()
    return time.perf_counter() - start


@torch.no_grad()
def time_sampling(policy, batch) -> tuple[float, float]:
    start = time.perf_counter()
    context = policy.model.backbone.encode(batch)
    encoded = time.perf_counter()
    noise = torch.randn(1, policy.config.chunk_size, policy.action_dim)
    policy.method.sample(policy.model.backbone.expert(context), noise, policy.trained_steps)
    end = time.perf_counter()
    return end - start, end - encoded


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--chunk-size", type=int, default=50)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--train-repeats", type=int, default=10)
    parser.add_argument("--sample-repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/lite_speed_cpu.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    teacher_dir = tempfile.mkdtemp(prefix="lite_speed_teacher_")
    build({"method": "flow"}, args)[0].save_pretrained(teacher_dir)
    rows = {
        name: {k: teacher_dir if v == TEACHER else v for k, v in row.items()} for name, row in ROWS.items()
    }
    built = {name: build(row, args) for name, row in rows.items()}
    train_batch = {name: pre(raw(args.batch_size, args, True)) for name, (_, pre) in built.items()}
    sample_batch = {name: pre(raw(1, args, False)) for name, (_, pre) in built.items()}
    optimizers = {name: torch.optim.AdamW(p.parameters(), lr=1e-4) for name, (p, _) in built.items()}
    train_s = {name: [] for name in ROWS}
    chunk_s = {name: [] for name in ROWS}
    expert_s = {name: [] for name in ROWS}
    for name, (policy, _) in built.items():  # warm-up
        policy.train()
        time_train_step(policy, optimizers[name], train_batch[name])
    for _ in range(args.train_repeats):
        for name, (policy, _) in built.items():
            train_s[name].append(time_train_step(policy, optimizers[name], train_batch[name]))
    for policy, _ in built.values():
        policy.eval()
    for _ in range(args.sample_repeats):
        for name, (policy, _) in built.items():
            total, expert = time_sampling(policy, sample_batch[name])
            chunk_s[name].append(total)
            expert_s[name].append(expert)

    ref = "flow NFE 10"
    results = []
    for name, (policy, _) in built.items():
        row = {
            "row": name,
            "nfe": policy.method.num_evaluations(policy.trained_steps),
            "train_step_s": statistics.median(train_s[name]),
            "predict_chunk_ms": 1e3 * statistics.median(chunk_s[name]),
            "action_sampling_ms": 1e3 * statistics.median(expert_s[name]),
        }
        results.append(row)
    by_name = {r["row"]: r for r in results}
    for r in results:
        r["train_step_ratio_to_flow"] = r["train_step_s"] / by_name[ref]["train_step_s"]
        r["predict_chunk_ratio_to_flow10"] = r["predict_chunk_ms"] / by_name[ref]["predict_chunk_ms"]
        r["action_sampling_ratio_to_flow10"] = r["action_sampling_ms"] / by_name[ref]["action_sampling_ms"]

    params = sum(p.numel() for p in built["cf (NFE 2)"][0].parameters())
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    meta = {
        "command": "python benchmarks/lite_speed.py "
        + " ".join(f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items()),
        "git_commit": commit,
        "torch": torch.__version__,
        "machine": f"{platform.processor() or platform.machine()}, {args.threads} threads",
        "lite_params": params,
        "settings": {k: str(v) for k, v in vars(args).items()},
    }
    lines = [
        f"lite backbone, {params / 1e6:.2f}M params, batch {args.batch_size} train / batch 1 sampling, CPU "
        f"({meta['machine']}), commit {commit[:9]}",
        f"Command: `{meta['command']}`",
        "",
        "| row | NFE | train step (s) | steps/s | train step ratio to flow | predict_action_chunk (ms) | ratio "
        "| action sampling (ms) | ratio |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        lines.append(
            f"| {r['row']} | {r['nfe']} | {r['train_step_s']:.3f} | {1 / r['train_step_s']:.2f} | "
            f"{r['train_step_ratio_to_flow']:.2f} | "
            f"{r['predict_chunk_ms']:.1f} | {r['predict_chunk_ratio_to_flow10']:.2f} | "
            f"{r['action_sampling_ms']:.1f} | {r['action_sampling_ratio_to_flow10']:.2f} |"
        )
    print("\n".join(lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
