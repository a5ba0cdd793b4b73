import pytest

from lerobot_policy_cfvla.bypass import TASK
from lerobot_policy_cfvla.data.bypass_demos import main


def test_recorded_demos_hold_both_routes_and_load_as_a_lerobot_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    summary = main(["--root", str(tmp_path / "demos"), "--episodes", "12", "--image-size", "16"])
    assert summary.episodes == 12 and summary.left > 0 and summary.right > 0
    assert summary.left + summary.right == 12 and summary.attempts >= 12
    dataset = LeRobotDataset("local/cfvla_bypass_demos", root=tmp_path / "demos")
    assert dataset.num_episodes == 12 and dataset.num_frames == summary.frames
    frame = dataset[0]
    assert frame["observation.image"].shape == (3, 16, 16) and frame["observation.state"].shape == (2,)
    assert frame["task"] == TASK
    # the recorded episodes start on the centre line and leave it to both sides
    xs = [float(dataset[i]["observation.state"][0]) for i in range(dataset.num_frames)]
    assert min(xs) < -0.4 and max(xs) > 0.4
    with pytest.raises(FileExistsError):
        main(["--root", str(tmp_path / "demos"), "--episodes", "1"])
