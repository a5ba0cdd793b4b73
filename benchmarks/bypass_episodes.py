"""Each closed-loop episode of one bypass or gates checkpoint: outcome, route, length, where it ended, how near
the goal came, and which obstacle a collision hit.

For reading a row of the bypass tier: a time-out whose agent flew above the goal's height, with its closest approach
a few tenths from the goal, is a near miss of the goal (imprecise actions); one that never passed the obstacle is a
stall.

    python benchmarks/bypass_episodes.py <checkpoint> --policy num_inference_steps=2 --episodes 50
    python benchmarks/bypass_episodes.py <checkpoint> --task gates --episodes 100 --out episodes.json
    python benchmarks/bypass_episodes.py <checkpoint> --task gates_closed --episodes 100   # per layout too

On the gates task the collisions' posts tell a sampler that shrinks toward the mean of the routes (it hits the
posts between gates, x = 0 and +-0.5) from one that is imprecise at the outer gates (x = +-1).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script (python benchmarks/bypass_episodes.py), as documented
    sys.path.insert(0, str(ROOT))

from benchmarks.bypass.runner import PROFILES, TASK_NAMES, evaluate  # noqa: E402
from benchmarks.common.results import run_metadata  # noqa: E402
from lerobot_policy_cfvla.bypass import GOAL, BypassEnv  # noqa: E402
from lerobot_policy_cfvla.gates import GatesEnv  # noqa: E402


def describe(states: np.ndarray, episode: dict, env: BypassEnv | None = None) -> dict:
    """One episode's summary from its agent positions (T, 2) and its ``classify`` record; a collision names the
    obstacle it hit (``hit_x``: the x of the nearest obstacle's centre, a closed gate's plug included when the
    record names its ``layout``; ``env`` defaults to the bypass task's)."""
    env = env or BypassEnv()
    if "layout" in episode and isinstance(env, GatesEnv):
        env.use_layout(episode["layout"])
    distance = np.linalg.norm(states - GOAL, axis=1)
    summary = {
        **episode,
        "steps": len(states),
        "end": [round(float(v), 3) for v in states[-1]],
        "closest_to_goal": round(float(distance.min()), 3),
        "passed_goal_height": bool(states[:, 1].max() > GOAL[1]),
    }
    if episode["outcome"] == "collision":
        centre = min((c for c, _ in env.obstacles()), key=lambda c: np.linalg.norm(states[-1] - c))
        summary["hit_x"] = round(float(centre[0]), 3)
    return summary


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
    parser.add_argument("--task", choices=TASK_NAMES, default="bypass")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="also write the episodes and counts as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.policy)}
    profile = replace(PROFILES[args.profile].for_task(args.task), eval_episodes=args.episodes)
    env = profile.env_config().env_class()
    result = evaluate(args.checkpoint, overrides, profile, keep_states=True)
    rows = [describe(s, e, env) for s, e in zip(result["states"], result["episodes"], strict=True)]
    for i, row in enumerate(rows):
        print(f"episode {i:3d}: " + ", ".join(f"{k} {v}" for k, v in row.items()))
    counts = {
        "outcomes": dict(Counter(r["outcome"] for r in rows)),
        "routes": dict(Counter(r["route"] for r in rows)),
        "collisions_by_obstacle_x": dict(sorted(Counter(r["hit_x"] for r in rows if "hit_x" in r).items())),
    }
    if any("layout" in r for r in rows):
        counts["outcomes_by_layout"] = {
            layout: dict(Counter(r["outcome"] for r in rows if r["layout"] == layout))
            for layout in sorted({r["layout"] for r in rows})
        }
    print(", ".join(f"{k}: {v}" for k, v in counts.items()))
    if args.out:
        meta = run_metadata(["python", "benchmarks/bypass_episodes.py", *(argv or [])])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps({"meta": meta, "counts": counts, "episodes": rows}, indent=1, default=str)
        )
    timeouts = [r for r in rows if r["outcome"] == "timeout"]
    if timeouts:
        above = sum(r["passed_goal_height"] for r in timeouts)
        closest = np.median([r["closest_to_goal"] for r in timeouts])
        print(
            f"time-outs: {len(timeouts)}, {above} of them flew above the goal's height; median closest approach "
            f"{closest:.2f} (goal radius {env.geometry.goal_radius})"
        )


if __name__ == "__main__":
    main()
