"""The whole CF-VLA benchmark in one resumable command: synthetic, MetaWorld (pixels and state), bypass, gates.

    python benchmarks/run_benchmark.py --profile quick   # every tier's quick profile
    python benchmarks/run_benchmark.py --profile full    # every tier's full profile (not timed from scratch)

The MetaWorld state tier runs ``sim_tier.py --profile state`` (``state_quick`` for the quick profile). The gates
tiers run in the full profile only, so that the quick profile stays a 15-minute smoke run (the bypass tier's quick
profile smoke-runs the same code): ``bypass_tier.py --task gates`` (into ``benchmarks/results/gates_full``), the
closed-gates probe (``--task gates_closed``, its five sampler rows, into ``gates_closed_probe``), and the two
hidden-closure tiers (``--task gates_hidden_inner`` and ``gates_hidden_outer``, into ``<task>_full``). The full
profile also evaluates the bypass tier's main rows on 100 episodes per seed (``--eval-episodes 100``, on the same
cached trainings, into ``bypass_full_episodes100``: the README's headline bypass table).
Each tier caches every finished run under its results folder (``benchmarks/results/synthetic_<profile>``,
``benchmarks/results/sim_<profile>``, ``benchmarks/results/bypass_<profile>``), so rerunning the command after
an interruption continues where it stopped. ``--out-root`` and ``--work-dir`` put the results, and the datasets
and checkpoints, elsewhere: two empty folders time a run from scratch without touching the committed results.
``--lanes 2`` (the quick profile's default) runs two tiers at a time, each with half the CPU threads, its output in
``run.log`` in its results folder and no latency columns (a side-by-side timing needs the cores to itself); the
full profile runs one tier at a time unless told otherwise.
Extra arguments after ``--`` go to the MetaWorld pixel tier (``benchmarks/sim_tier.py --help``), not to the state
tier. The state tier's full profile is several hours per training seed on 2 CPU cores (``--skip-state`` leaves it
out).
"""

from __future__ import annotations

import argparse
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

HERE = Path(__file__).resolve().parent
# The full profile's gates tiers: (task, results folder, extra bypass_tier.py arguments). The closed-gates probe
# reproduces its committed report (the samplers of one flow training); the others run their task's rows.
PROBE_ROWS = ("flow10", "flow2", "flow1", "shortcut_ftnfeall2", "shortcut_ft2")
GATES_TIERS = (
    ("gates", "gates_full", ()),
    ("gates_closed", "gates_closed_probe", ("--rows", ",".join(PROBE_ROWS))),
    ("gates_hidden_inner", "gates_hidden_inner_full", ()),
    ("gates_hidden_outer", "gates_hidden_outer_full", ()),
)
# The bypass rows evaluated on 100 episodes per seed in the full profile (the stochastic main rows; MIP and ACT repeat
# one trajectory from the fixed start, so more episodes add nothing)
BYPASS_WIDE_ROWS = (
    *("cf", "flow10", "flow2", "flow1", "shortcut2", "shortcut_ft1", "shortcut_ft2", "shortcut_ft4"),
    *(
        "shortcut_ftnfe2",
        "shortcut_ftnfeall2",
        "shortcut_ftnfeall1",
        "shortcut_ftonpol1",
        "shortcut_ftonpol2",
    ),
    "diffusion",
)


# Rough cost of each results folder's tier (minutes: the quick profile's measured from scratch on 2 cores on
# 2026-12-24; the full profile's as recorded in benchmarks/results/README.md), only to start the longest first
# when tiers share lanes.
TIER_MINUTES = {
    **{"sim_state_quick": 6.6, "sim_quick": 5.6, "bypass_quick": 4.8, "synthetic": 3.9},
    **{"sim_state": 1640, "gates_full": 490, "bypass_full": 440, "gates_hidden_inner_full": 418},
    **{"gates_hidden_outer_full": 277, "sim_full": 210, "gates_closed_probe": 66, "synthetic_full": 30},
}


def folder_of(command: Sequence[str]) -> Path:
    """The results folder a tier command writes (its ``--out``)."""
    return Path(command[list(command).index("--out") + 1])


def run_chain(chain: Sequence[Sequence[str]]) -> int:
    """Run one tier's commands in turn, printing as they go; stop at the first failure."""
    for command in chain:
        start = time.perf_counter()
        print("+ python " + " ".join(command), flush=True)
        code = subprocess.run([sys.executable, *command], check=False).returncode
        print(f"({(time.perf_counter() - start) / 60:.1f} min)", flush=True)
        if code:
            return code
    return 0


class Lanes:
    """Tier chains run ``lanes`` at a time, each command's output in ``run.log`` in its results folder.

    A failing chain (or one whose lane raised) lets the running ones finish and starts no other. An interrupt of
    the parent (Ctrl-C) terminates every running tier before it propagates.
    """

    def __init__(self, lanes: int, env: dict[str, str]) -> None:
        self.lanes, self.env = lanes, env
        self.codes: list[int] = []
        self.errors: list[BaseException] = []
        self.running: set[subprocess.Popen] = set()
        self.lock = threading.Lock()
        self.stopped = threading.Event()

    def run(self, chains: list[list[list[str]]]) -> int:
        todo: queue.Queue[list[list[str]]] = queue.Queue()
        for chain in chains:
            todo.put(chain)
        workers = [threading.Thread(target=self._lane, args=(todo,), daemon=True) for _ in range(self.lanes)]
        for worker in workers:
            worker.start()
        try:
            while any(worker.is_alive() for worker in workers):
                for worker in workers:
                    worker.join(timeout=0.2)
        except KeyboardInterrupt:
            self.stop()
            for worker in workers:  # their tiers are gone: let them report and return
                worker.join(timeout=5)
            raise
        if self.errors:
            raise self.errors[0]
        return next((code for code in self.codes if code), 0)

    def stop(self) -> None:
        """Start nothing more and terminate the running tiers (waiting for each)."""
        with self.lock:  # a lane starts its tiers under the lock: none starts after this
            self.stopped.set()
            running = list(self.running)
        for process in running:
            process.terminate()
        for process in running:
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

    def _failed(self) -> bool:
        return self.stopped.is_set() or bool(self.errors) or any(self.codes)

    def _lane(self, todo: queue.Queue[list[list[str]]]) -> None:
        while not self._failed():
            try:
                chain = todo.get_nowait()
            except queue.Empty:
                return
            try:
                self.codes.append(self._chain(chain))
            except BaseException as error:  # re-raised in the main thread
                self.errors.append(error)

    def _chain(self, chain: list[list[str]]) -> int:
        for command in chain:
            if self.stopped.is_set():
                return 1
            log = folder_of(command) / "run.log"
            log.parent.mkdir(parents=True, exist_ok=True)
            start = time.perf_counter()
            print(f"+ python {' '.join(command)}  (output: {log})", flush=True)
            with log.open("a") as out:  # a resumed run adds to the earlier runs' output
                out.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')}: python {' '.join(command)}\n")
                out.flush()
                with self.lock:
                    if self.stopped.is_set():
                        return 1
                    process = subprocess.Popen(
                        [sys.executable, *command], stdout=out, stderr=subprocess.STDOUT, env=self.env
                    )
                    self.running.add(process)
                code = process.wait()
                with self.lock:
                    self.running.discard(process)
            print(f"({(time.perf_counter() - start) / 60:.1f} min: {folder_of(command).name})", flush=True)
            if code and not self.stopped.is_set():
                tail = log.read_text(errors="replace").splitlines()[-30:]
                print(f"{folder_of(command).name} failed (exit {code}); the end of {log}:", *tail, sep="\n")
            if code:
                return code
        return 0


def run_in_lanes(chains: list[list[list[str]]], lanes: int) -> int:
    """Run the chains ``lanes`` at a time (the longest first), each with its share of the CPU threads."""
    threads = max(1, (os.cpu_count() or 1) // lanes)
    ordered = sorted(chains, key=lambda c: -TIER_MINUTES.get(folder_of(c[0]).name, 0.0))
    laned = [[[*command, *lane_flags(command, threads)] for command in chain] for chain in ordered]
    return Lanes(lanes, {**os.environ, "OMP_NUM_THREADS": str(threads)}).run(laned)


def lane_flags(command: Sequence[str], threads: int) -> list[str]:
    """What a tier gets in a lane: its share of the threads, and no sampler timing while another lane runs.

    A ``--threads`` already given (after ``--``) is kept; the synthetic tier keeps its own default (1: its tiny
    networks get slower with more).
    """
    script = Path(command[0]).name
    flags = [] if "--threads" in command or script == "synthetic_tier.py" else ["--threads", str(threads)]
    if script == "sim_tier.py" and "--no-latency" not in command:
        flags.append("--no-latency")
    return flags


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
        "--skip-closed", action="store_true", help="do not run the closed-gates probe (full profile)"
    )
    parser.add_argument(
        "--skip-hidden", action="store_true", help="do not run the two hidden-closure tiers (full profile)"
    )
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
    parser.add_argument(
        "--lanes",
        type=int,
        default=None,
        help="tiers run side by side, each with CPU threads / lanes torch threads (default: 2 for quick, 1 for full)",
    )
    parser.add_argument("sim_args", nargs=argparse.REMAINDER, help="-- then arguments for sim_tier.py")
    args = parser.parse_args(argv)
    lanes = args.lanes if args.lanes is not None else (2 if args.profile == "quick" else 1)
    if lanes < 1:
        parser.error(f"--lanes must be at least 1, got {lanes}")
    sim_args = [a for a in args.sim_args if a != "--"]
    work = ["--work-dir", str(args.work_dir)] if args.work_dir else []

    def tier(script: str, profile: str, folder: str, *extra: str, uses_work_dir: bool = True) -> list[str]:
        """A tier's command: its profile, its results folder under --out-root, and the work dir if it keeps one."""
        out = ["--out", str(args.out_root / folder)]
        return [str(HERE / script), "--profile", profile, *out, *(work if uses_work_dir else []), *extra]

    chains: list[list[list[str]]] = []  # each tier's commands, run in turn
    if not args.skip_synthetic:  # the synthetic tier keeps no datasets or checkpoints: no --work-dir
        folder = "synthetic" if args.profile == "quick" else "synthetic_full"
        chains.append([tier("synthetic_tier.py", args.profile, folder, uses_work_dir=False)])
    chains.append([tier("sim_tier.py", args.profile, f"sim_{args.profile}", "--no-progress", *sim_args)])
    if not args.skip_state:
        state = "state" if args.profile == "full" else "state_quick"
        # The extra arguments are the pixel tier's: its tasks, steps or rows do not fit the state profile.
        chains.append([tier("sim_tier.py", state, f"sim_{state}", "--no-progress")])
    if not args.skip_bypass:
        chains.append([tier("bypass_tier.py", args.profile, f"bypass_{args.profile}")])
        if args.profile == "full":  # the same trainings, their main rows on 100 episodes per seed: after them
            wide = ("--eval-episodes", "100", "--runs", str(args.out_root / "bypass_full" / "runs"))
            rows = ("--rows", ",".join(BYPASS_WIDE_ROWS))
            chains[-1].append(tier("bypass_tier.py", "full", "bypass_full_episodes100", *wide, *rows))
    skipped = {"gates": args.skip_gates, "gates_closed": args.skip_closed}
    skipped |= {"gates_hidden_inner": args.skip_hidden, "gates_hidden_outer": args.skip_hidden}
    for task, folder, extra in GATES_TIERS if args.profile == "full" else ():
        if not skipped[task]:
            chains.append([tier("bypass_tier.py", "full", folder, "--task", task, *extra)])
    total = time.perf_counter()
    if lanes == 1:
        code = next((c for c in (run_chain(chain) for chain in chains) if c), 0)
    else:
        print(f"{len(chains)} tiers in {lanes} lanes", flush=True)
        code = run_in_lanes(chains, lanes)
    if code:
        return code
    print(
        f"every tier of the {args.profile} profile: {(time.perf_counter() - total) / 60:.1f} min", flush=True
    )
    if args.profile != "full":  # the quick profile's smoke runs rank nothing
        return 0
    # the main pairs of every tier that ran, in one table (results/verdicts.md under --out-root)
    glance = [sys.executable, str(HERE / "verdicts.py"), "--results-root", str(args.out_root)]
    print("+ python " + " ".join(glance[1:]), flush=True)
    return subprocess.run(glance, check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
