"""Latency of CF-VLA (NFE 2) vs pi0.5 flow matching (NFE 10 and 2) on the same pi05 weights.

Reports, per method, the action-sampling time (the expert passes after the prefix KV cache is built: what the
paper calls "action sampling latency") and the whole ``predict_action_chunk`` time (prefix + sampling), as a
markdown table and a JSON file with the settings, git commit, torch version and device.

    python benchmarks/latency_pi05.py --size tiny --device cpu            # what CI-size machines can run
    python benchmarks/latency_pi05.py --size full --device cuda --dtype bfloat16 [--weights lerobot/pi05_base]

Random weights unless ``--weights`` names a pi0.5 checkpoint: latency does not depend on the values.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import CFVLAConfig, CFVLAPolicy
from lerobot_policy_cfvla.backbones.pi05_network import FULL_SIZES, TINY_SIZES
from lerobot_policy_cfvla.methods import make_method

ROOT = Path(__file__).resolve().parent
PAPER = {"cf_sampling_ms": 7.81, "flow10_sampling_ms": 29.17, "cf_chunk_ms": 49.55, "flow10_chunk_ms": 70.91}
VARIANTS = (("cf", "cf", 2), ("flow", "flow", 10), ("flow", "flow", 2))
LEROBOT = (
    "lerobot PI05Policy",
    10,
)  # LeRobot's own pi0.5 sampling, the reference the targets are stated against


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--cameras", type=int, default=1)
    parser.add_argument("--chunk-size", type=int, default=50)
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument("--prompt-tokens", type=int, default=None, help="real (unpadded) prompt tokens")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument(
        "--flush-denormal",
        action="store_true",
        help="flush denormal floats to zero (CPU; slow paths otherwise)",
    )
    parser.add_argument("--compile", action="store_true", help="pi05_compile_sampler=True")
    parser.add_argument("--weights", default=None, help="pi0.5 checkpoint (hub id or dir) to load")
    parser.add_argument(
        "--out", default=None, help="JSON path (default results/latency_<size>_<device>.json)"
    )
    return parser.parse_args()


def build_config(args: argparse.Namespace) -> CFVLAConfig:
    sizes = TINY_SIZES if args.size == "tiny" else FULL_SIZES
    inputs = {
        f"observation.images.cam{i}": PolicyFeature(
            FeatureType.VISUAL, (3, sizes.image_size, sizes.image_size)
        )
        for i in range(args.cameras)
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (args.action_dim,))
    return CFVLAConfig(
        backbone="pi05",
        method="cf",
        device=args.device,
        chunk_size=args.chunk_size,
        n_action_steps=args.chunk_size,
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (args.action_dim,))},
        pi05_dtype=args.dtype,
        pi05_compile_sampler=args.compile,
        pi05_weights=args.weights,
        pi05_from_scratch=args.weights is None,  # random weights time the same as trained ones
        force_phase=2,
        push_to_hub=False,
        **{f"pi05_{name}": value for name, value in vars(sizes).items()},
        pi05_tokenizer_max_length=48 if args.size == "tiny" else 200,
    )


def synthetic_batch(config: CFVLAConfig, args: argparse.Namespace) -> dict[str, torch.Tensor]:
    """A preprocessed batch: images in [0, 1], a right-padded prompt of ``prompt_tokens`` real tokens."""
    g = torch.Generator().manual_seed(0)
    b, length = args.batch_size, config.pi05_tokenizer_max_length
    real = args.prompt_tokens or length // 2
    batch = {
        key: torch.rand(b, *ft.shape, generator=g)
        for key, ft in config.input_features.items()
        if "images" in key
    }
    batch["observation.state"] = torch.rand(b, args.action_dim, generator=g) * 2 - 1
    batch["observation.language.tokens"] = torch.randint(4, config.pi05_vocab_size, (b, length), generator=g)
    mask = torch.zeros(b, length, dtype=torch.bool)
    mask[:, :real] = True
    batch["observation.language.attention_mask"] = mask
    return {k: v.to(args.device) for k, v in batch.items()}


def timed(fns: dict[tuple, object], args: argparse.Namespace) -> dict[tuple, list[float]]:
    """Milliseconds per call of each function, after ``warmup`` calls; CUDA synchronised.

    The functions take turns in every repeat, so background load on a shared machine hits them alike.
    """
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    for fn in fns.values():
        for _ in range(args.warmup):
            fn()
    sync()
    times: dict[tuple, list[float]] = {name: [] for name in fns}
    for _ in range(args.repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            sync()
            times[name].append((time.perf_counter() - start) * 1e3)
    return times


def summary(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    return {
        "median": statistics.median(ordered),
        "mean": statistics.fmean(ordered),
        "p90": ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))],
        "min": ordered[0],
    }


def environment(args: argparse.Namespace) -> dict[str, str | int]:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", False
    if args.device.startswith("cuda"):
        device_name = torch.cuda.get_device_name(torch.device(args.device))
    else:
        device_name = platform.processor() or platform.machine()
    import lerobot

    return {
        "command": " ".join(["python", *sys.argv]),
        "git_commit": commit + ("+dirty" if dirty else ""),
        "torch": torch.__version__,
        "lerobot": lerobot.__version__,
        "python": platform.python_version(),
        "device_name": device_name,
        "torch_threads": torch.get_num_threads(),
    }


def lerobot_pi05_policy(policy: CFVLAPolicy):
    """LeRobot's own ``PI05Policy`` around the very ``PI05Pytorch`` (subclass) module the cfvla rows use.

    Built on the meta device and given the cfvla backbone's module, so no second copy of the weights exists (at full
    size one copy is ~19 GB of RSS in bf16 on a CPU).
    """
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_policy_cfvla.backbones.pi05 import pi05_config

    config = pi05_config(policy.config)
    config.device = "meta"
    with torch.device("meta"):
        wrapper = PI05Policy(config)
    wrapper.model = policy.model.backbone.pi05
    wrapper.config.device = policy.config.device
    return wrapper.eval()


def lerobot_sampling(pi05, context, noise: torch.Tensor, steps: int) -> torch.Tensor:
    """LeRobot's own action sampling: its ``euler_integrate`` over its ``denoise_step`` on the prefix KV cache."""
    from lerobot.policies.common.flow_matching import euler_integrate

    return euler_integrate(
        lambda x, t: pi05.denoise_step(context.prefix_pad_masks, context.past_key_values, x, t), noise, steps
    )


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux: ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@torch.no_grad()
def run(args: argparse.Namespace) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.flush_denormal:
        torch.set_flush_denormal(True)
    config = build_config(args)
    torch.manual_seed(0)
    with torch.device(args.device):  # build in place: the full size is 4B parameters
        policy = CFVLAPolicy(config)
    policy = policy.to(args.device).eval()
    backbone = policy.model.backbone
    batch = synthetic_batch(config, args)
    noise = torch.randn(args.batch_size, args.chunk_size, backbone.chunk_dim, device=args.device)
    context = backbone.encode(batch)
    log_var_head = backbone.log_var_head
    methods = {
        (label, nfe): make_method(replace(config, method=name, num_inference_steps=nfe))
        for label, name, nfe in VARIANTS
    }

    def use(key: tuple[str, int]) -> None:
        policy.method = methods[key]
        backbone.log_var_head = log_var_head if key[0] == "cf" else None  # flow has no variance head

    def sampling(key: tuple[str, int]) -> None:
        use(key)
        methods[key].sample(backbone.expert(context), noise, policy.trained_steps)

    def whole_chunk(key: tuple[str, int]) -> None:
        use(key)
        policy.predict_action_chunk(batch, noise=noise)

    lerobot = lerobot_pi05_policy(policy)
    nfe = LEROBOT[1]

    def lerobot_chunk() -> torch.Tensor:
        use(("flow", nfe))  # the shared module: no variance head, as in pi0.5
        return lerobot.predict_action_chunk(batch, noise=noise, num_steps=nfe)

    fns: dict[tuple, object] = {}
    for key in methods:
        fns[("sampling", *key)] = partial(sampling, key)
        fns[("chunk", *key)] = partial(whole_chunk, key)
    fns[("sampling", *LEROBOT)] = lambda: lerobot_sampling(backbone.pi05, context, noise, nfe)
    fns[("chunk", *LEROBOT)] = lerobot_chunk
    times = timed(fns, args)
    results = [
        {
            "method": label,
            "nfe": nfe,
            "sampling_ms": summary(times[("sampling", label, nfe)]),
            "chunk_ms": summary(times[("chunk", label, nfe)]),
        }
        for label, nfe in [*methods, LEROBOT]
    ]
    # the same chunk from both code paths (the plugin's flow NFE 10 is LeRobot's sampler on the same weights)
    use(("flow", nfe))
    ours = policy.predict_action_chunk(batch, noise=noise).float()
    theirs = lerobot_chunk().float()
    agreement = {"flow10_vs_lerobot_max_abs_diff": float((ours - theirs).abs().max())}
    use(("cf", 2))
    by_key = {(r["method"], r["nfe"]): r for r in results}
    cf, flow10, pi05 = by_key[("cf", 2)], by_key[("flow", 10)], by_key[LEROBOT]
    ratios = {
        "sampling_cf2_over_flow10": cf["sampling_ms"]["median"] / flow10["sampling_ms"]["median"],
        "chunk_cf2_over_flow10": cf["chunk_ms"]["median"] / flow10["chunk_ms"]["median"],
        "sampling_cf2_over_lerobot_pi05": cf["sampling_ms"]["median"] / pi05["sampling_ms"]["median"],
        "chunk_cf2_over_lerobot_pi05": cf["chunk_ms"]["median"] / pi05["chunk_ms"]["median"],
        "sampling_flow10_over_lerobot_pi05": flow10["sampling_ms"]["median"] / pi05["sampling_ms"]["median"],
        "paper_sampling_cf2_over_flow10": PAPER["cf_sampling_ms"] / PAPER["flow10_sampling_ms"],
        "paper_chunk_cf2_over_flow10": PAPER["cf_chunk_ms"] / PAPER["flow10_chunk_ms"],
    }
    parameters = sum(p.numel() for p in policy.parameters())
    settings = {
        **vars(args),
        "parameters": parameters,
        "prefix_tokens": int(context.prefix_pad_masks.shape[1]),
        "lerobot_row": "LeRobot's PI05Policy.predict_action_chunk (sampling: its euler_integrate over denoise_step) "
        "run on the cfvla rows' own PI05Pytorch subclass module, one copy of the weights",
    }
    return {
        "settings": settings,
        "environment": environment(args),
        "results": results,
        "ratios": ratios,
        "agreement": agreement,
        "peak_rss_mb": peak_rss_mb(),
    }


def table(report: dict) -> str:
    rows = [
        "| method | NFE | action sampling ms (median / p90) | predict_action_chunk ms (median / p90) |",
        "| --- | --- | --- | --- |",
    ]
    for r in report["results"]:
        s, c = r["sampling_ms"], r["chunk_ms"]
        rows.append(
            f"| {r['method']} | {r['nfe']} | {s['median']:.2f} / {s['p90']:.2f} | {c['median']:.2f} / {c['p90']:.2f} |"
        )
    ratios = report["ratios"]
    rows.append("")
    rows.append(
        f"cf NFE 2 / flow NFE 10: sampling {ratios['sampling_cf2_over_flow10']:.3f} "
        f"(paper {ratios['paper_sampling_cf2_over_flow10']:.3f}), whole chunk {ratios['chunk_cf2_over_flow10']:.3f} "
        f"(paper {ratios['paper_chunk_cf2_over_flow10']:.3f})"
    )
    rows.append(
        f"cf NFE 2 / LeRobot PI05Policy NFE 10: sampling {ratios['sampling_cf2_over_lerobot_pi05']:.3f}, whole chunk "
        f"{ratios['chunk_cf2_over_lerobot_pi05']:.3f}; plugin flow NFE 10 / LeRobot sampling "
        f"{ratios['sampling_flow10_over_lerobot_pi05']:.3f}; same chunk max |diff| "
        f"{report['agreement']['flow10_vs_lerobot_max_abs_diff']:.2e}; peak RSS {report['peak_rss_mb']:.0f} MB"
    )
    return "\n".join(rows)


def main() -> None:
    args = parse_args()
    report = run(args)
    out = (
        Path(args.out)
        if args.out
        else ROOT / "results" / f"latency_{args.size}_{args.device.split(':')[0]}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    settings = report["settings"]
    print(
        f"pi05 {args.size} ({settings['parameters'] / 1e6:.1f}M parameters, {settings['prefix_tokens']} prefix "
        f"tokens) on {report['environment']['device_name']}, {args.dtype}, batch {args.batch_size}, "
        f"chunk {args.chunk_size}, {args.repeats} repeats"
    )
    print(table(report))
    out.with_suffix(".md").write_text(table(report) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
