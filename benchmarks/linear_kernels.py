"""Why ``pi05_packed_vision`` exists: pi0.5's float32 vision tower on PyTorch's default CPU matmul vs oneDNN packed.

    python benchmarks/linear_kernels.py --threads 1 --out benchmarks/results/linear_kernels_cpu.json
    python benchmarks/linear_kernels.py --size tiny --repeats 2   # a smoke run (what the tests run)

Times, side by side in one process (the two kernels take turns in every repeat, so background load hits both):

- every distinct linear layer shape of the SigLIP tower and its projector at pi0.5's sizes, for one camera's tokens:
  ``torch.nn.functional.linear`` (MKL's sgemm on an x86 CPU) against ``PackedLinear`` (oneDNN's matmul on a weight
  reordered once into its blocked layout), with GFLOP/s and the largest difference of the outputs;
- the whole SigLIP vision tower (transformers' ``SiglipVisionModel`` at pi0.5's sizes, random weights, eager
  attention) with the packed path off and on.

Both kernels compute in float32; only the order of the sums differs. CPU only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from lerobot_policy_cfvla.backbones.pi05_network import FULL_SIZES, TINY_SIZES, Pi05Sizes
from lerobot_policy_cfvla.backbones.pi05_packed_vision import (
    install_packed_linears,
    packing_available,
    set_packing,
)

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))  # run as a script: the benchmarks package

from benchmarks.latency_pi05 import cpu_model, environment, log, summary  # noqa: E402


def tower_shapes(sizes: Pi05Sizes) -> Counter[tuple[int, int]]:
    """(in, out) features of every linear layer in the tower and projector, with how many layers have each."""
    width, mlp = sizes.vision_width, sizes.vision_mlp_dim
    shapes: Counter[tuple[int, int]] = Counter()
    shapes[(width, width)] += 4 * sizes.vision_depth  # q, k, v, out
    shapes[(width, mlp)] += sizes.vision_depth
    shapes[(mlp, width)] += sizes.vision_depth
    shapes[(width, sizes.vlm_width)] += 1  # the projector: image tokens join the text at the VLM width
    return shapes


def timed_pair(
    calls: dict[str, Callable[[], object]], repeats: int, warmup: int
) -> dict[str, dict[str, float]]:
    """Milliseconds per call of each function (``summary``: median, mean, p90, min), the functions taking turns in
    every repeat (in alternating order, so neither always runs first)."""
    for call in calls.values():
        for _ in range(warmup):
            call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for repeat in range(repeats):
        order = list(calls.items())
        for name, call in order if repeat % 2 == 0 else order[::-1]:
            started = time.perf_counter()
            call()
            times[name].append((time.perf_counter() - started) * 1e3)
    return {name: summary(t) for name, t in times.items()}


@torch.no_grad()
def layer_row(fan_in: int, fan_out: int, tokens: int, args: argparse.Namespace) -> dict:
    """One layer shape on both kernels, for ``tokens`` input rows."""
    torch.manual_seed(0)
    layer = nn.Linear(fan_in, fan_out)
    x = torch.randn(1, tokens, fan_in)
    reference = nn.functional.linear(x, layer.weight, layer.bias)
    install_packed_linears([layer])
    packed = layer(x)
    times = timed_pair(
        {"mkl": lambda: nn.functional.linear(x, layer.weight, layer.bias), "packed": lambda: layer(x)},
        args.repeats,
        args.warmup,
    )
    flop = 2 * tokens * fan_in * fan_out
    return {
        "in_features": fan_in,
        "out_features": fan_out,
        "tokens": tokens,
        "ms": times,
        "gflops": {kernel: flop / (t["median"] * 1e6) for kernel, t in times.items()},
        "packed_over_mkl": times["packed"]["median"] / times["mkl"]["median"],
        "max_abs_diff": float((packed - reference).abs().max()),
        "output_abs_max": float(reference.abs().max()),
    }


def layer_rows(sizes: Pi05Sizes, tokens: int, args: argparse.Namespace) -> list[dict]:
    """Each distinct layer shape of the tower on both kernels, with how many layers have it."""
    rows = []
    for (fan_in, fan_out), count in tower_shapes(sizes).items():
        rows.append({**layer_row(fan_in, fan_out, tokens, args), "layers": count})
        ms = rows[-1]["ms"]
        log(
            f"  {fan_in}->{fan_out} x{count}: MKL {ms['mkl']['median']:.2f} ms, packed {ms['packed']['median']:.2f} "
            f"ms ({rows[-1]['packed_over_mkl']:.2f}x)"
        )
    return rows


def siglip_tower(sizes: Pi05Sizes) -> nn.Module:
    """transformers' SigLIP vision tower at ``sizes``, random weights, float32, eager attention."""
    from transformers import SiglipVisionConfig, SiglipVisionModel

    config = SiglipVisionConfig(
        hidden_size=sizes.vision_width,
        intermediate_size=sizes.vision_mlp_dim,
        num_hidden_layers=sizes.vision_depth,
        num_attention_heads=sizes.vision_heads,
        patch_size=sizes.vision_patch_size,
        image_size=sizes.image_size,
        vision_use_head=False,  # PaliGemma's tower has no pooling head: its tokens go to the projector
    )
    config._attn_implementation = "eager"  # as pi0.5 in LeRobot
    torch.manual_seed(0)
    return SiglipVisionModel(config).eval()


@torch.no_grad()
def tower_row(sizes: Pi05Sizes, args: argparse.Namespace) -> dict:
    """The whole tower on one camera image, packed path off against on."""
    tower = siglip_tower(sizes)
    layers = install_packed_linears([tower])
    image = torch.rand(1, 3, sizes.image_size, sizes.image_size)
    outputs = {}

    def run(on: bool):
        set_packing(layers, on)
        outputs[on] = tower(pixel_values=image).last_hidden_state

    times = timed_pair({"mkl": lambda: run(False), "packed": lambda: run(True)}, args.repeats, args.warmup)
    log(
        f"  SigLIP tower ({len(layers)} linear layers): MKL {times['mkl']['median']:.0f} ms, packed "
        f"{times['packed']['median']:.0f} ms"
    )
    return {
        "linear_layers": len(layers),
        "parameters": sum(p.numel() for p in tower.parameters()),
        "ms": times,
        "packed_over_mkl": times["packed"]["median"] / times["mkl"]["median"],
        "max_abs_diff": float((outputs[True] - outputs[False]).abs().max()),
        "output_abs_max": float(outputs[False].abs().max()),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", choices=("tiny", "full"), default="full")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: PyTorch's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--no-tower", action="store_true", help="time the layer shapes only")
    parser.add_argument(
        "--out", default=None, help="JSON path (default results/linear_kernels_<size>_cpu.json)"
    )
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0:
        parser.error("--repeats must be at least 1 and --warmup at least 0")
    args.device = "cpu"  # for environment(): both kernels are CPU kernels
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if not packing_available():
        raise SystemExit(
            "this PyTorch build has no oneDNN packed float32 linear on this CPU, so there is nothing to compare "
            "(pi05_packed_vision falls back to nn.Linear here)"
        )
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes = TINY_SIZES if args.size == "tiny" else FULL_SIZES
    tokens = (sizes.image_size // sizes.vision_patch_size) ** 2
    log(f"{args.size} sizes, {tokens} tokens per camera, {torch.get_num_threads()} threads, {cpu_model()}")
    layers = layer_rows(sizes, tokens, args)
    report = {
        "settings": {k: v for k, v in vars(args).items() if k != "device"},
        "environment": environment(args),
        "layers": layers,
        # the tower's linear time per camera from the layer timings (attention, norms and the patch conv excluded)
        "linear_ms_per_camera": {
            kernel: sum(row["layers"] * row["ms"][kernel]["median"] for row in layers)
            for kernel in ("mkl", "packed")
        },
    }
    if not args.no_tower:
        report["tower"] = tower_row(sizes, args)
    out = Path(args.out or ROOT / "results" / f"linear_kernels_{args.size}_cpu.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    estimate = report["linear_ms_per_camera"]
    print(
        f"linear layers per camera: MKL {estimate['mkl']:.0f} ms, packed {estimate['packed']:.0f} ms "
        f"({estimate['packed'] / estimate['mkl']:.2f}x)"
    )
    if "tower" in report:
        print(f"whole tower: {report['tower']['packed_over_mkl']:.2f}x")
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
