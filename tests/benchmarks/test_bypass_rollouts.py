import numpy as np
import pytest
import torch

from benchmarks.bypass.rollouts import read_stats, split_episodes, write_union
from benchmarks.sim.dataset import REPO_ID
from lerobot_policy_cfvla.data.bypass_demos import record_bypass_demos


def eval_like(steps, size=16, seed=0):
    """Episode data shaped as eval_policy returns it: images scaled to [0, 1] channel-first, the policy's actions
    (unclipped), and after each episode's steps its final observation with a copy of the last action."""
    rng = np.random.default_rng(seed)
    pixels = [rng.integers(0, 256, (n + 1, size, size, 3), dtype=np.uint8) for n in steps]
    actions = [rng.uniform(-1.3, 1.3, (n, 2)).astype(np.float32) for n in steps]
    data = {
        "episode_index": torch.cat([torch.full((n + 1,), i) for i, n in enumerate(steps)]),
        "observation.image": torch.from_numpy(np.concatenate(pixels)).permute(0, 3, 1, 2).float() / 255,
        "observation.state": torch.from_numpy(
            rng.uniform(-1, 1, (sum(steps) + len(steps), 2)).astype(np.float32)
        ),
        "action": torch.from_numpy(np.concatenate([np.concatenate([a, a[-1:]]) for a in actions])),
    }
    return data, [p[:-1] for p in pixels], actions


def test_episodes_split_as_the_demos_record_them():
    data, pixels, actions = eval_like([3, 5, 2])
    episodes = split_episodes(data, 2)  # a third, from the last batch of envs, was not asked for
    assert [len(e["state"]) for e in episodes] == [3, 5]  # the steps taken: no final observation
    for episode, original, action in zip(episodes, pixels, actions, strict=False):
        assert episode["pixels"].dtype == np.uint8 and np.array_equal(episode["pixels"], original)
        assert np.array_equal(episode["action"], np.clip(action, -1, 1))  # as the env executes them
    assert np.abs(np.concatenate(actions)).max() > 1  # the clipping is tested
    assert np.array_equal(episodes[1]["state"], data["observation.state"][4:9].numpy())
    with pytest.raises(ValueError, match="fewer than the 4 asked for"):
        split_episodes(data, 4)
    with pytest.raises(ValueError, match="channel-first"):
        split_episodes({**data, "observation.image": data["observation.image"].permute(0, 2, 3, 1)}, 2)


def test_the_union_holds_demos_and_rollouts_with_the_demos_statistics(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    demos = tmp_path / "demos"
    summary = record_bypass_demos(demos, 2, image_size=16)
    data, pixels, _ = eval_like([4, 6])
    data["observation.state"] += 3.0  # far from the demos: merged statistics would move
    counts = write_union(demos, split_episodes(data, 2), tmp_path / "union", 16)
    assert counts == {
        "episodes": 4,
        "frames": summary.frames + 10,
        "demo_episodes": 2,
        "demo_frames": summary.frames,
    }
    assert read_stats(tmp_path / "union") == read_stats(demos)
    union = LeRobotDataset(REPO_ID, root=tmp_path / "union")
    assert union.meta.stats["observation.state"]["mean"].tolist() == pytest.approx(
        read_stats(demos)["observation.state"]["mean"]
    )
    frame = union[summary.frames + 4 + 2]  # the second rollout's third frame
    assert int(frame["episode_index"]) == 3
    image = torch.round(frame["observation.image"].permute(1, 2, 0) * 255).to(torch.uint8).numpy()
    assert np.array_equal(image, pixels[1][2])
    assert torch.equal(frame["observation.state"], data["observation.state"][5 + 2])
    assert union[0]["task"] == frame["task"]  # one task: the demos'
    assert not (tmp_path / "union.rollouts").exists()
    with pytest.raises(FileExistsError, match="new folder"):
        write_union(demos, split_episodes(data, 2), tmp_path / "union", 16)


def test_a_union_with_closed_gates_keeps_the_gate_flags_and_the_gates_task(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_cfvla.gates import GATES_TASK

    demos = tmp_path / "demos"
    summary = record_bypass_demos(demos, 3, image_size=16, task="gates", closure_prob=1.0)
    data, _, _ = eval_like([4, 6])
    flags = torch.tensor(
        [[1.0, 0.0, 0.0, 1.0]] * 5 + [[0.0, 1.0, 1.0, 0.0]] * 7
    )  # inner shut, then outer shut
    with pytest.raises(ValueError, match="environment_state"):  # rollouts without the flags the demos have
        write_union(demos, split_episodes(data, 2), tmp_path / "no_flags", 16)
    data["observation.environment_state"] = flags
    episodes = split_episodes(data, 2)
    assert episodes[1]["environment_state"].tolist() == [[0.0, 1.0, 1.0, 0.0]] * 6  # the final frame dropped
    write_union(demos, episodes, tmp_path / "union", 16)
    union = LeRobotDataset(REPO_ID, root=tmp_path / "union")
    rollout_frame = union[summary.frames + 4]  # the second rollout's first frame
    assert rollout_frame["observation.environment_state"].tolist() == [0.0, 1.0, 1.0, 0.0]
    assert rollout_frame["task"] == union[0]["task"] == GATES_TASK
