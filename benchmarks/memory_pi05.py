"""Peak memory of loading pi0.5 and predicting one chunk: LeRobot's ``PI05Policy`` against CF-VLA, a process per row.

One process cannot tell the rows apart (at full size one copy of the weights is ~10 GB in bf16, and a process's
peak is set by how it was built), so each row runs in a fresh process that loads its policy the way its users do,
predicts one action chunk, and reports its peak resident set (``ru_maxrss``) after loading and after the chunk:

- ``lerobot``: ``PI05Policy.from_pretrained(<pi0.5 checkpoint>)`` (``lerobot-eval --policy.path`` on a pi0.5),
  then its NFE 10 chunk;
- ``cfvla_init``: ``CFVLAPolicy`` with ``pi05_weights=<the same checkpoint>`` (how ``lerobot-train
  --policy.type=cfvla --policy.pi05_weights=...`` starts), then a cf NFE 2 chunk; after its measurements it saves
  itself as the CF-VLA checkpoint of the next row;
- ``cfvla_reload``: ``CFVLAPolicy.from_pretrained(<that CF-VLA checkpoint>)`` (``lerobot-eval --policy.path``),
  then a cf NFE 2 chunk.

The pi0.5 checkpoint (random weights: memory does not depend on the values) is written once by LeRobot's own
``PI05Policy.save_pretrained``, in a process of its own, and kept under ``--workdir``. Inputs are
``latency_pi05.py``'s synthetic batch (224x224 cameras, a right-padded prompt).

    python benchmarks/memory_pi05.py --size tiny                              # what CI-size machines can run
    python benchmarks/memory_pi05.py --size full --dtype bfloat16 --threads 2

``PYTHONPATH=<another checkout>/src`` measures that checkout's plugin with this script (a before/after).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))  # run as a script: the benchmarks package

from benchmarks import latency_pi05  # noqa: E402
from benchmarks.common.results import git_commit  # noqa: E402
from benchmarks.common.tiny_pi05 import lerobot_pi05_at_tiny_sizes  # noqa: E402

ROWS = {
    "lerobot": "LeRobot PI05Policy.from_pretrained(pi0.5 checkpoint), NFE 10 chunk",
    "cfvla_init": "CFVLAPolicy(pi05_weights=pi0.5 checkpoint), cf NFE 2 chunk",
    "cfvla_reload": "CFVLAPolicy.from_pretrained(CF-VLA checkpoint), cf NFE 2 chunk",
}
RESULT = "MEMORY_ROW "  # prefix of the line a row's process prints its measurements on


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--cameras", type=int, default=1)
    parser.add_argument("--prompt-tokens", type=int, default=64, help="real tokens of the 200-token prompt")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    parser.add_argument(
        "--workdir",
        default=None,
        help="where the checkpoints are kept (default: ~/.cache/lerobot_policy_cfvla/bench/memory_pi05/<settings>)",
    )
    parser.add_argument(
        "--out",
        default=None,
        help="JSON path (default: results/memory_pi05_<size>_<dtype>_<cameras>cam.json)",
    )
    parser.add_argument("--child", choices=["prepare", *ROWS], default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def settings_name(args: argparse.Namespace) -> str:
    return f"{args.size}_{args.dtype}_{args.cameras}cam"


def workdir(args: argparse.Namespace) -> Path:
    if args.workdir:
        return Path(args.workdir)
    return Path.home() / ".cache" / "lerobot_policy_cfvla" / "bench" / "memory_pi05" / settings_name(args)


def latency_args(args: argparse.Namespace, weights: str | None) -> argparse.Namespace:
    """``latency_pi05``'s settings for the same sizes, cameras, dtype and prompt (its config and batch builders)."""
    argv = ["--size", args.size, "--dtype", args.dtype, "--cameras", str(args.cameras)]
    argv += ["--prompt-tokens", str(args.prompt_tokens)] + (["--weights", weights] if weights else [])
    return latency_pi05.parse_args(argv)


def lerobot_sizes(args: argparse.Namespace):
    """LeRobot's pi0.5 modules at the plugin's tiny sizes for ``--size tiny``; as they ship for ``--size full``."""
    return lerobot_pi05_at_tiny_sizes() if args.size == "tiny" else nullcontext()


def prepare(args: argparse.Namespace, pi05_dir: Path) -> None:
    """Write a random-weight pi0.5 checkpoint with LeRobot's own ``PI05Policy.save_pretrained``."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_policy_cfvla.backbones.pi05 import pi05_config

    config = pi05_config(latency_pi05.build_config(latency_args(args, None)))
    torch.manual_seed(0)
    with lerobot_sizes(args):
        PI05Policy(config).save_pretrained(pi05_dir)


def run_row(args: argparse.Namespace, row: str, pi05_dir: Path, cfvla_dir: Path) -> dict:
    """Load ``row``'s policy, predict one chunk; the process's peak RSS and RSS after each, and the times."""
    import lerobot_policy_cfvla
    from lerobot_policy_cfvla import CFVLAPolicy

    plugin = Path(lerobot_policy_cfvla.__file__).resolve().parent
    start = time.perf_counter()
    if row == "lerobot":
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy

        with lerobot_sizes(args):
            policy = PI05Policy.from_pretrained(pi05_dir)
        config = latency_pi05.build_config(latency_args(args, str(pi05_dir)))
    elif row == "cfvla_init":
        config = latency_pi05.build_config(latency_args(args, str(pi05_dir)))
        policy = CFVLAPolicy(config)
    else:
        policy = CFVLAPolicy.from_pretrained(cfvla_dir)
        config = policy.config
    policy = policy.eval()
    load_s = time.perf_counter() - start
    after_load = {
        "load_s": load_s,
        "peak_rss_mb": latency_pi05.peak_rss_mb(),
        "rss_mb": latency_pi05.current_rss_mb(),
    }
    batch = latency_pi05.synthetic_batch(config, latency_args(args, None), 1)
    noise = torch.randn(
        1, config.chunk_size, config.max_action_dim, generator=torch.Generator().manual_seed(0)
    )
    start = time.perf_counter()
    with torch.no_grad():
        if row == "lerobot":
            chunk = policy.predict_action_chunk(batch, noise=noise, num_steps=10)
        else:
            chunk = policy.predict_action_chunk(batch, noise=noise)
    report = {
        "row": row,
        "what": ROWS[row],
        "after_load": after_load,
        "chunk_s": time.perf_counter() - start,
        "chunk_shape": list(chunk.shape),
        "chunk_finite": bool(torch.isfinite(chunk).all()),
        "peak_rss_mb": latency_pi05.peak_rss_mb(),
        "rss_mb": latency_pi05.current_rss_mb(),
        "parameters": sum(p.numel() for p in policy.parameters()),
        "plugin": str(plugin),
        "plugin_commit": git_commit(plugin),
        "torch_threads": torch.get_num_threads(),
    }
    if row == "cfvla_init" and not (cfvla_dir / "model.safetensors").exists():
        policy.save_pretrained(cfvla_dir)  # the next row's checkpoint, after this row's measurements
    return report


def child(args: argparse.Namespace) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
    base = workdir(args)
    pi05_dir, cfvla_dir = base / "pi05", base / "cfvla"
    if args.child == "prepare":
        prepare(args, pi05_dir)
        print(RESULT + json.dumps({"row": "prepare", "peak_rss_mb": latency_pi05.peak_rss_mb()}), flush=True)
        return
    print(RESULT + json.dumps(run_row(args, args.child, pi05_dir, cfvla_dir)), flush=True)


def spawn(args: argparse.Namespace, which: str) -> dict:
    """Run ``which`` in a fresh process; stream its log; return the measurements it printed."""
    argv = [sys.executable, __file__, "--child", which, "--size", args.size, "--dtype", args.dtype]
    argv += [
        "--cameras",
        str(args.cameras),
        "--prompt-tokens",
        str(args.prompt_tokens),
        "--workdir",
        str(workdir(args)),
    ]
    argv += ["--threads", str(args.threads)] if args.threads else []
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    result = None
    for line in process.stdout:
        if line.startswith(RESULT):
            result = json.loads(line[len(RESULT) :])
        else:
            print(f"  [{which}] {line}", end="", flush=True)
    if process.wait() != 0 or result is None:
        raise RuntimeError(f"the {which} process failed (exit {process.returncode}); its log is above")
    return result


def table(report: dict) -> str:
    rows = report["results"]
    reference = rows.get("lerobot", {}).get("peak_rss_mb")
    lines = [
        "| row | loads | load s | peak RSS after loading (GB) | peak RSS after a chunk (GB) | RSS after (GB) "
        "| chunk s | peak vs PI05Policy |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, r in rows.items():
        ratio = f"{r['peak_rss_mb'] / reference:.2f}x" if reference else "-"
        lines.append(
            f"| {name} | {r['what']} | {r['after_load']['load_s']:.1f} | {r['after_load']['peak_rss_mb'] / 1024:.2f} "
            f"| {r['peak_rss_mb'] / 1024:.2f} | {r['rss_mb'] / 1024:.2f} | {r['chunk_s']:.1f} | {ratio} |"
        )
    return "\n".join(lines)


def main() -> None:
    args = parse_args()
    if args.child:
        child(args)
        return
    out = Path(args.out) if args.out else ROOT / "results" / f"memory_pi05_{settings_name(args)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    base = workdir(args)
    report = {
        "environment": latency_pi05.environment(latency_args(args, None)),
        "settings": vars(args) | {"workdir": str(base)},
        "results": {},
    }
    if not (base / "pi05" / "model.safetensors").exists():
        print(f"writing a random-weight pi0.5 checkpoint ({args.size}) to {base / 'pi05'}", flush=True)
        report["prepare"] = spawn(args, "prepare")
    for row in args.rows:
        if row == "cfvla_reload" and not (base / "cfvla" / "model.safetensors").exists():
            raise SystemExit(
                f"cfvla_reload needs the CF-VLA checkpoint that cfvla_init writes to {base / 'cfvla'}"
            )
        print(f"row {row}: {ROWS[row]}", flush=True)
        report["results"][row] = spawn(args, row)
        out.write_text(json.dumps(report, indent=2) + "\n")
        out.with_suffix(".md").write_text(table(report) + "\n")
    print(table(report))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
