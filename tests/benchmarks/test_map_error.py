import json

import pytest
from helpers import tiny_config, write_tiny_dataset

from benchmarks import map_error
from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.processor_cfvla import make_cfvla_pre_post_processors


def _save(path, dataset_root, **overrides):
    """A tiny lite checkpoint (weights, config and processors) for the tiny dataset's features and statistics."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    config = tiny_config(**overrides)
    pre, post = make_cfvla_pre_post_processors(
        config, LeRobotDatasetMetadata("local/cfvla_tiny", root=dataset_root).stats
    )
    CFVLAPolicy(config).save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return str(path)


def test_the_teacher_at_the_reference_steps_has_no_error_and_fewer_steps_do(tmp_path):
    write_tiny_dataset(tmp_path / "data", episodes=2, frames=8, image_size=32)
    flow = _save(tmp_path / "flow", tmp_path / "data", method="flow")
    shortcut = _save(tmp_path / "shortcut", tmp_path / "data", method="shortcut")
    out = tmp_path / "map_error.json"
    args = ["--dataset-root", str(tmp_path / "data"), "--frames", "6", "--noises", "2", "--threads", "1"]
    map_error.main([flow, f"{shortcut}@4", *args, "--reference-steps", "10", "--out", str(out)])
    result = json.loads(out.read_text())
    mse = {entry["label"]: entry["mse"] for entry in result["samplers"]}
    assert list(mse) == ["flow NFE 1", "flow NFE 2", "flow NFE 10", "shortcut NFE 4"]
    assert mse["flow NFE 10"] == 0.0  # the reference itself: the same weights, observations and noise
    assert len(result["frame_state"]) == 6 and len(result["frame_state"][0]) == 2  # the tiny data's (x, y)
    assert all(len(entry["per_frame"]) == 6 for entry in result["samplers"])
    assert mse["flow NFE 1"] > 0.0 and mse["shortcut NFE 4"] > 0.0 and result["mean_policy_mse"] > 0.0
    with pytest.raises(SystemExit, match="method=shortcut checkpoint; the reference is a flow's"):
        map_error.main([shortcut, *args])
    too_many = [a if a != "6" else "17" for a in args]  # the tiny data has 2 x 8 frames
    with pytest.raises(SystemExit, match="--frames 17 exceeds the 16 frames of the dataset"):
        map_error.main([flow, *too_many])
    with pytest.raises(SystemExit):  # closed-loop frames come from a bypass row's episodes only
        map_error.main([flow, *args, "--rollouts", "2"])


def test_a_target_names_its_nfe_or_keeps_the_saved_one():
    assert map_error.parse_target("/ck@2") == ("/ck", {"num_inference_steps": 2})
    assert map_error.parse_target("/ck") == ("/ck", {})


def test_the_bypass_mode_names_a_row_whose_checkpoint_is_gone(tmp_path):
    with pytest.raises(SystemExit, match="shortcut_ft2 checkpoint of seed 0 is not on disk"):
        map_error.bypass_targets(0, ["shortcut_ft2"], tmp_path / "results", tmp_path / "work")
    with pytest.raises(SystemExit, match=r"bypass_tier\.py --task gates --seeds 1 --rows flow10"):
        map_error.bypass_targets(1, [], tmp_path / "results", tmp_path / "work", "gates")
