"""Train and run CF-VLA from Python on a local LeRobotDataset, without the CLIs.

    python examples/python_api.py --root outputs/quickstart/dataset --repo-id local/cfvla_quickstart --steps 200

It builds the policy and processors exactly as lerobot-train does (make_policy / make_pre_post_processors),
trains a few steps (Phase I, then Phase II) with the config's AdamW preset (a plain loop: no LR schedule, unlike
lerobot-train), saves, reloads, and samples one chunk with each CF inference setting (posterior sample, posterior
mean, no refinement) on the same checkpoint.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_policy_cfvla import CFVLAConfig, CFVLAPolicy


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", type=Path, required=True, help="LeRobotDataset folder")
    parser.add_argument("--repo-id", default="local/dataset", help="its repo id (nothing is downloaded)")
    parser.add_argument("--steps", type=int, default=200, help="optimizer steps")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument(
        "--out", type=Path, default=Path("outputs/python_api"), help="where the policy is saved"
    )
    parser.add_argument("--lite-dim", type=int, default=128, help="lite backbone width")
    parser.add_argument("--chunk-size", type=int, default=20)
    args = parser.parse_args(argv)

    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    config = CFVLAConfig(
        backbone="lite",
        device="cpu",
        chunk_size=args.chunk_size,
        n_action_steps=args.chunk_size // 2,
        phase1_steps=args.steps // 3,
        lite_dim=args.lite_dim,
        push_to_hub=False,
    )
    policy: CFVLAPolicy = make_policy(config, ds_meta=meta)
    pre, post = make_pre_post_processors(config, dataset_stats=meta.stats)
    delta = {"action": [i / meta.fps for i in config.action_delta_indices]}
    dataset = LeRobotDataset(args.repo_id, root=args.root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, drop_last=True)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())

    policy.train()
    step = 0
    while step < args.steps:
        for batch in loader:
            loss, logs = policy.forward(pre(batch))
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
            optimizer.step()
            optimizer.zero_grad()
            policy.update()  # advances the Phase I -> Phase II counter, as lerobot-train does
            step += 1
            if step % max(1, args.steps // 10) == 0 or step == args.steps:
                terms = " ".join(f"{k}={v:.4f}" for k, v in logs.items())
                print(f"step {step:5d} loss={loss.item():.4f} {terms}")
            if step >= args.steps:
                break

    policy.save_pretrained(args.out)
    pre.save_pretrained(args.out)
    post.save_pretrained(args.out)
    policy = CFVLAPolicy.from_pretrained(args.out)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(args.out))

    frame = dataset[0]
    observation = {k: v for k, v in frame.items() if k.startswith("observation.")}
    observation["task"] = frame["task"]
    batch = pre(observation)
    # Inference-time switches work on the same checkpoint, the way lerobot-eval applies --policy.<field>=...
    for label, overrides in [
        ("cf posterior sample (NFE 2)", []),
        ("cf posterior mean (NFE 2)", ["--coarse_inference=mean"]),
        ("cf w/o refinement (NFE 1)", ["--refinement=false"]),
    ]:
        variant_config = PreTrainedConfig.from_pretrained(args.out, cli_overrides=overrides)
        variant = CFVLAPolicy.from_pretrained(args.out, config=variant_config)
        chunk = post(variant.predict_action_chunk(batch))[0]  # (chunk_size, action_dim), unnormalised
        print(f"{label:30s} first action {[round(v, 3) for v in chunk[0].tolist()]}")
    print(f"dataset action                 {[round(v, 3) for v in frame['action'][0].tolist()]}")


if __name__ == "__main__":
    main()
