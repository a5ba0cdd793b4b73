"""Resident memory (RSS) of the lite policy over many training steps and ``select_action`` calls: is it flat?

    python benchmarks/memory_steadiness.py --out benchmarks/results/memory_steadiness_cpu.json

One process trains ``--train-steps`` optimizer steps (fresh preprocessed batches each step, as a data loader
gives them), then serves ``--actions`` ``select_action`` calls (episodes of ``--episode-length`` steps with a
``reset()`` between them, as ``lerobot-eval`` does). RSS is read from ``/proc/self/statm`` every
``--every`` steps. The verdict compares the RSS after the first tenth of each phase (allocator and caches
warmed up) with the RSS at its end: growth above ``--tolerance-mb`` is reported as a leak.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.lite_speed import build, raw


def rss_mb() -> float:
    """This process's resident set size in MiB."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def growth(samples: list[tuple[int, float]]) -> dict:
    """RSS after the first tenth of a phase, at its end, and the difference (MiB)."""
    total = samples[-1][0]
    warm = next(rss for step, rss in samples if step >= total // 10)
    return {"after_warm_up_mb": warm, "at_end_mb": samples[-1][1], "growth_mb": samples[-1][1] - warm}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--method", default="cf")
    parser.add_argument("--train-steps", type=int, default=1000)
    parser.add_argument("--actions", type=int, default=1000)
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--chunk-size", type=int, default=16)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--every", type=int, default=50)
    parser.add_argument("--tolerance-mb", type=float, default=20.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/memory_steadiness_cpu.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    policy, pre = build({"method": args.method, "phase1_steps": args.train_steps // 2}, args)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    start = time.perf_counter()
    train = [(0, rss_mb())]
    policy.train()
    for step in range(1, args.train_steps + 1):
        loss, _ = policy.forward(pre(raw(args.batch_size, args, True)))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        if step % args.every == 0:
            train.append((step, rss_mb()))
    train_seconds = time.perf_counter() - start

    policy.eval()
    serve = [(0, rss_mb())]
    start = time.perf_counter()
    with torch.no_grad():
        for call in range(1, args.actions + 1):
            if (call - 1) % args.episode_length == 0:
                policy.reset()
            policy.select_action(pre(raw(1, args, False)))
            if call % args.every == 0:
                serve.append((call, rss_mb()))
    serve_seconds = time.perf_counter() - start

    result = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "settings": vars(args) | {"out": str(args.out)},
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "torch": torch.__version__,
        "train": {"rss_mb": train, "seconds": train_seconds, **growth(train)},
        "select_action": {"rss_mb": serve, "seconds": serve_seconds, **growth(serve)},
    }
    result["flat"] = all(result[k]["growth_mb"] <= args.tolerance_mb for k in ("train", "select_action"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    for phase in ("train", "select_action"):
        r = result[phase]
        print(
            f"{phase}: RSS {r['after_warm_up_mb']:.1f} MiB after warm-up -> {r['at_end_mb']:.1f} MiB at the end "
            f"({r['growth_mb']:+.1f} MiB) over {r['rss_mb'][-1][0]} steps, {r['seconds']:.0f} s"
        )
    print(f"flat (growth <= {args.tolerance_mb} MiB in both): {result['flat']}; wrote {args.out}")


if __name__ == "__main__":
    main()
