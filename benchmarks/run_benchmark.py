"""The whole CF-VLA benchmark in one resumable command: synthetic, MetaWorld (pixels and state), bypass, gates.

    python benchmarks/run_benchmark.py --profile quick   # every tier's quick profile
    python benchmarks/run_benchmark.py --profile full    # every tier's full profile (not timed from scratch)

The MetaWorld state tier runs ``sim_tier.py --profile state`` (``state_quick`` for the quick profile); the gates
tier (``bypass_tier.py --task gates``, into ``benchmarks/results/gates_full``) runs in the full profile only, so
that the quick profile stays a 15-minute smoke run (the bypass tier's quick profile smoke-runs the same code).
Each tier caches every finished run under its results folder (``benchmarks/results/synthetic_<profile>``,
``benchmarks/results/sim_<profile>``, ``benchmarks/results/bypass_<profile>``), so rerunning the command after
an interruption continues where it stopped. ``--out-root`` and ``--work-dir`` put the results, and the datasets
and checkpoints, elsewhere: two empty folders time a run from scratch without touching the committed results.
Extra arguments after ``--`` go to the MetaWorld pixel tier (``benchmarks/sim_tier.py --help``), not to the state
tier. The state tier's full profile is several hours per training seed on 2 CPU cores (``--skip-state`` leaves it
out).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--profile", choices=("quick", "full"), default="quick")
    parser.add_argument("--skip-synthetic", action="store_true", help="do not run the synthetic tier")
    parser.add_argument("--skip-bypass", action="store_true", help="do not run the bypass tier")
    parser.add_argument("--skip-state", action="store_true", help="do not run the MetaWorld state tier")
    parser.add_argument("--skip-gates", action="store_true", help="do not run the gates tier (full profile)")
    parser.add_argument(
        "--out-root",
        type=Path,
        default=HERE / "results",
        help="where each tier's results folder goes (default benchmarks/results, the committed results)",
    )
    parser.add_argument(
        "--work-dir",
        type=Path,
        default=None,
        help="datasets and checkpoints of the MetaWorld and bypass tiers (default ~/.cache/lerobot_policy_cfvla/bench)",
    )
    parser.add_argument("sim_args", nargs=argparse.REMAINDER, help="-- then arguments for sim_tier.py")
    args = parser.parse_args(argv)
    sim_args = [a for a in args.sim_args if a != "--"]
    work = ["--work-dir", str(args.work_dir)] if args.work_dir else []

    def tier(script: str, profile: str, folder: str, *extra: str, uses_work_dir: bool = True) -> list[str]:
        """A tier's command: its profile, its results folder under --out-root, and the work dir if it keeps one."""
        out = ["--out", str(args.out_root / folder)]
        return [str(HERE / script), "--profile", profile, *out, *(work if uses_work_dir else []), *extra]

    steps = []
    if not args.skip_synthetic:  # the synthetic tier keeps no datasets or checkpoints: no --work-dir
        folder = "synthetic" if args.profile == "quick" else "synthetic_full"
        steps.append(tier("synthetic_tier.py", args.profile, folder, uses_work_dir=False))
    steps.append(tier("sim_tier.py", args.profile, f"sim_{args.profile}", "--no-progress", *sim_args))
    if not args.skip_state:
        state = "state" if args.profile == "full" else "state_quick"
        # The extra arguments are the pixel tier's: its tasks, steps or rows do not fit the state profile.
        steps.append(tier("sim_tier.py", state, f"sim_{state}", "--no-progress"))
    if not args.skip_bypass:
        steps.append(tier("bypass_tier.py", args.profile, f"bypass_{args.profile}"))
    if args.profile == "full" and not args.skip_gates:
        steps.append(tier("bypass_tier.py", "full", "gates_full", "--task", "gates"))
    total = time.perf_counter()
    for command in steps:
        start = time.perf_counter()
        print("+ python " + " ".join(command), flush=True)
        code = subprocess.run([sys.executable, *command], check=False).returncode
        print(f"({(time.perf_counter() - start) / 60:.1f} min)", flush=True)
        if code:
            return code
    print(
        f"every tier of the {args.profile} profile: {(time.perf_counter() - total) / 60:.1f} min", flush=True
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
