"""Each closed-loop episode of one bypass checkpoint: outcome, route, length, where it ended, how near the goal came.

For reading a row of the bypass tier: a time-out whose agent flew above the goal's height, with its closest approach
a few tenths from the goal, is a near miss of the goal (imprecise actions); one that never passed the obstacle is a
stall.

    python benchmarks/bypass_episodes.py <checkpoint> --policy num_inference_steps=2 --episodes 50
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import replace

import numpy as np
import torch

from benchmarks.bypass.runner import PROFILES, evaluate
from lerobot_policy_cfvla.bypass import GOAL, BypassGeometry


def describe(states: np.ndarray, episode: dict) -> dict:
    """One episode's summary from its agent positions (T, 2) and its ``classify`` record."""
    distance = np.linalg.norm(states - GOAL, axis=1)
    return {
        **episode,
        "steps": len(states),
        "end": [round(float(v), 3) for v in states[-1]],
        "closest_to_goal": round(float(distance.min()), 3),
        "passed_goal_height": bool(states[:, 1].max() > GOAL[1]),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint")
    parser.add_argument(
        "--policy", nargs="*", default=[], help="evaluation overrides, field=value (JSON values)"
    )
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--profile", choices=sorted(PROFILES), default="full")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.policy)}
    profile = replace(PROFILES[args.profile], eval_episodes=args.episodes)
    result = evaluate(args.checkpoint, overrides, profile, keep_states=True)
    rows = [describe(s, e) for s, e in zip(result["states"], result["episodes"], strict=True)]
    for i, row in enumerate(rows):
        print(f"episode {i:3d}: " + ", ".join(f"{k} {v}" for k, v in row.items()))
    print(
        "outcomes:",
        dict(Counter(r["outcome"] for r in rows)),
        "routes:",
        dict(Counter(r["route"] for r in rows)),
    )
    timeouts = [r for r in rows if r["outcome"] == "timeout"]
    if timeouts:
        above = sum(r["passed_goal_height"] for r in timeouts)
        closest = np.median([r["closest_to_goal"] for r in timeouts])
        print(
            f"time-outs: {len(timeouts)}, {above} of them flew above the goal's height; median closest approach "
            f"{closest:.2f} (goal radius {BypassGeometry().goal_radius})"
        )


if __name__ == "__main__":
    main()
