"""Does a partial blend of two routes fail on the route tasks? Nearest-neighbour policies on the noisy expert demos.

Each policy (``benchmarks.common.route_demos.neighbour_policies``) looks up the 100 demo states nearest to the agent
(``features``) and returns
a 16-step chunk, of which 8 actions are executed (the tiers' chunking):

- ``mean``: the average of the 100 neighbours' chunks (the conditional mean, what an averaging sampler returns);
- ``one``: one neighbour's chunk (a sampler that keeps the modes);
- ``blend_w``: ``w`` x one neighbour's chunk + (1 - ``w``) x another's (a sampler that blurs two modes, e.g. 0.75:
  3:1, 0.5: the two averaged), the pair drawn anew at every chunk.

Outcomes (success / collision / timeout) over ``--episodes`` closed-loop episodes from env seed 1000, per task::

    python benchmarks/blend_probe.py --episodes 200 --out benchmarks/results/blend_probe.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common.route_demos import closed_loop, demo_chunks, neighbour_policies  # noqa: E402
from benchmarks.common.stats import success_cell  # noqa: E402

NEIGHBOURS = 100


def probe(task: str, demos: int, episodes: int, weights: list[float]) -> dict:
    """Outcome counts and Wilson intervals of every policy on one task."""
    from lerobot_policy_cfvla.bypass import BypassEnv
    from lerobot_policy_cfvla.gates import GatesEnv

    env_class = {"bypass": BypassEnv, "gates": GatesEnv}[task]
    states, chunks = demo_chunks(env_class, demos)
    results = {}
    for name, policy in neighbour_policies(states, chunks, NEIGHBOURS, tuple(weights)).items():
        outcomes = Counter(closed_loop(env_class, policy, episodes=episodes))
        results[name] = {
            "outcomes": dict(outcomes),
            "collisions": success_cell(outcomes["collision"], episodes),  # rate with its Wilson 95% interval
            "successes": success_cell(outcomes["success"], episodes),
        }
        print(f"{task:7s} {name:10s} {dict(outcomes)}", flush=True)
    return {"demos": demos, "demo_states": len(states), "episodes": episodes, "policies": results}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=["bypass", "gates"], choices=["bypass", "gates"])
    parser.add_argument(
        "--demos",
        type=int,
        default=200,
        help="noisy expert demos per task (a multiple of 4: the recorder balances the routes)",
    )
    parser.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per policy and task")
    parser.add_argument(
        "--weights", type=float, nargs="+", default=[0.75, 0.5], help="blend weights in (0, 1)"
    )
    parser.add_argument("--out", type=Path, default=None, help="JSON path (default: print only)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.demos < 4 or args.demos % 4 or not all(0 < w < 1 for w in args.weights):
        parser.error("--episodes must be >= 1, --demos a multiple of 4 and every --weights value in (0, 1)")
    started = time.perf_counter()
    report = {
        "command": " ".join(["python", *sys.argv]),
        "neighbours": NEIGHBOURS,
        "tasks": {task: probe(task, args.demos, args.episodes, args.weights) for task in args.tasks},
    }
    report["seconds"] = time.perf_counter() - started
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
