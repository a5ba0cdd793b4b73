"""Offline CPU test: record MetaWorld expert demos and check they match what lerobot-eval feeds a policy."""

from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
from lerobot.envs.utils import env_to_policy_features, preprocess_observation
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_policy_cfvla.data.metaworld_demos import main, make_recording_env, record_metaworld_demos

pytest.importorskip("metaworld")

TASK = "button-press-topdown-v3"
REPO_ID = "local/test_metaworld_demos"
EPISODES = 2
SEED = 0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, LeRobotDataset]:
    root = tmp_path_factory.mktemp("mw") / "demos"
    returned = record_metaworld_demos([TASK], EPISODES, root, repo_id=REPO_ID, seed=SEED, progress=False)
    return root, returned


@pytest.fixture(scope="module")
def eval_env_cfg() -> MetaworldEnvConfig:
    return MetaworldEnvConfig(task=TASK)


@pytest.fixture(scope="module")
def eval_reset(eval_env_cfg) -> tuple[dict, str]:
    """Policy observation and task string lerobot-eval's vector env gives after ``reset(seed=SEED)``."""
    envs = eval_env_cfg.create_envs(n_envs=1, use_async_envs=False)
    vec_env = next(iter(next(iter(envs.values())).values()))
    try:
        obs, _ = vec_env.reset(seed=[SEED])
        eval_task = next(iter(vec_env.call("task_description")))
    finally:
        vec_env.close()
    return preprocess_observation(obs), eval_task


def test_features_match_metaworld_env_config(recorded, eval_env_cfg):
    root, _ = recorded
    ds = LeRobotDataset(REPO_ID, root=root)
    features = ds.meta.features
    cfg_features = eval_env_cfg.features
    fmap = eval_env_cfg.features_map

    image, state, action = fmap["pixels/top"], fmap["agent_pos"], fmap["action"]
    assert (image, state, action) == ("observation.image", "observation.state", "action")
    assert features[image]["dtype"] == "image"
    assert tuple(features[image]["shape"]) == tuple(cfg_features["pixels/top"].shape) == (480, 480, 3)
    assert features[state]["dtype"] == "float32"
    assert tuple(features[state]["shape"]) == tuple(cfg_features["agent_pos"].shape) == (4,)
    assert features[action]["dtype"] == "float32"
    assert tuple(features[action]["shape"]) == tuple(cfg_features["action"].shape) == (4,)
    # What lerobot-train derives from the dataset equals what lerobot-eval derives from the env config.
    assert dataset_to_policy_features(features) == env_to_policy_features(eval_env_cfg)
    assert ds.meta.fps == eval_env_cfg.fps

    item = ds[0]
    assert item[image].shape == (3, 480, 480) and item[image].dtype == torch.float32
    assert item[image].min() >= 0.0 and item[image].max() <= 1.0
    assert item[state].shape == (4,) and item[action].shape == (4,)
    assert item[action].abs().max() <= 1.0


def test_episodes_tasks_and_stats(recorded, eval_reset):
    root, returned = recorded
    _, eval_task = eval_reset
    ds = LeRobotDataset(REPO_ID, root=root)
    assert ds.meta.total_episodes == EPISODES == returned.meta.total_episodes
    assert ds.num_frames == returned.num_frames > EPISODES
    tasks = list(ds.meta.tasks.index)
    assert tasks == [eval_task] and eval_task.strip()
    assert {ds[i]["task"] for i in (0, ds.num_frames - 1)} == {eval_task}

    # Every kept episode ends in success (only_successful=True is the default).
    success = np.asarray(ds.hf_dataset["next.success"]).reshape(-1)
    ends = ds.meta.episodes["dataset_to_index"]
    assert all(success[end - 1] for end in ends)

    for key in ("observation.state", "action"):
        for stat in ("mean", "std"):
            value = np.asarray(ds.meta.stats[key][stat])
            assert value.shape == (4,) and np.all(np.isfinite(value))
        assert np.any(np.asarray(ds.meta.stats[key]["std"]) > 0)


def test_first_frame_equals_lerobot_eval_observation(recorded, eval_reset):
    """Frame 0 of episode 0 equals what lerobot-eval's vector env gives a policy after reset(seed=SEED)."""
    root, _ = recorded
    policy_obs, eval_task = eval_reset
    ds = LeRobotDataset(REPO_ID, root=root)
    item = ds[0]
    assert item["task"] == eval_task
    torch.testing.assert_close(item["observation.image"], policy_obs["observation.image"][0])
    torch.testing.assert_close(item["observation.state"], policy_obs["observation.state"][0])


def test_reset_is_deterministic_per_seed():
    env = make_recording_env(TASK)
    try:
        env.reset(seed=3)
        first = env.last_raw_obs.copy()
        env.reset(seed=4)
        other = env.last_raw_obs.copy()
        env.reset(seed=3)
        again = env.last_raw_obs.copy()
    finally:
        env.close()
    assert first.shape == (39,)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_bad_task_name_raises(tmp_path):
    with pytest.raises(ValueError, match="not-a-task-v3") as err:
        record_metaworld_demos(["not-a-task-v3"], 1, tmp_path / "bad", progress=False)
    assert TASK in str(err.value)  # the message lists valid names
    assert not (tmp_path / "bad").exists()


def test_bad_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="episodes_per_task"):
        record_metaworld_demos([TASK], 0, tmp_path / "zero", progress=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(FileExistsError, match="full"):
        record_metaworld_demos([TASK], 1, tmp_path / "full", progress=False)


def test_cli_help_documents_options(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for option in (
        "--tasks",
        "--episodes-per-task",
        "--root",
        "--repo-id",
        "--seed",
        "--action-noise-std",
        "--max-steps",
        "--keep-failed",
        "--use-videos",
        "--no-progress",
    ):
        assert option in out


def test_failed_episodes_are_skipped_or_kept(tmp_path):
    # One step never solves the task: with only_successful the bounded retries end in a clear error ...
    with pytest.raises(RuntimeError, match=r"succeeded 0/20 times on task 'button-press-topdown-v3'"):
        record_metaworld_demos([TASK], 1, tmp_path / "skip", max_steps=1, progress=False)
    # ... and with only_successful=False the failed (truncated) episodes are written.
    ds = record_metaworld_demos(
        [TASK], 2, tmp_path / "keep", max_steps=2, only_successful=False, action_noise_std=0.1, progress=False
    )
    assert ds.meta.total_episodes == 2 and ds.num_frames == 4
    assert not np.asarray(ds.hf_dataset["next.success"]).any()
    assert np.asarray(ds.hf_dataset["next.done"]).reshape(-1).tolist() == [False, True, False, True]


def test_resized_recording_matches_the_policy_resize_of_eval_frames(tmp_path, eval_reset):
    """Frames stored at image_size equal the lite backbone's resize of the full-size eval frame (to 1/255)."""
    from lerobot_policy_cfvla.images import resize_square

    ds = record_metaworld_demos(
        [TASK], 1, tmp_path / "small", repo_id=REPO_ID, seed=SEED, image_size=32, progress=False
    )
    assert ds.meta.features["observation.image"]["shape"] == (32, 32, 3)
    policy_obs, _ = eval_reset
    expected = resize_square(policy_obs["observation.image"][:1], 32)[0]
    torch.testing.assert_close(ds[0]["observation.image"], expected, rtol=0, atol=0.5 / 255 + 1e-6)
    with pytest.raises(ValueError, match="image_size"):
        record_metaworld_demos([TASK], 1, tmp_path / "tiny", image_size=2, progress=False)


def test_fast_render_recording_matches_metaworld_fast_eval(tmp_path):
    from lerobot_policy_cfvla.envs import RenderSettings

    render = RenderSettings(
        image_size=64, shadows=False, multisampling=False, reflections=False, max_episode_steps=30
    )
    root = tmp_path / "fast"
    ds = record_metaworld_demos(
        [TASK], 1, root, repo_id=REPO_ID, seed=SEED, progress=False, render=render, only_successful=False
    )
    assert tuple(ds.meta.features["observation.image"]["shape"]) == (64, 64, 3)
    assert ds.meta.total_frames <= 30  # the episode cap applies to recording as to evaluation
    frame = ds[0]["observation.image"]
    assert tuple(frame.shape) == (3, 64, 64)

    from lerobot_policy_cfvla.envs import MetaworldFastEnv

    env = MetaworldFastEnv(task=TASK, image_size=64, max_episode_steps=30).make_single_env(TASK)
    try:
        obs, _ = env.reset(seed=SEED)
    finally:
        env.close()
    recorded = (frame.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    assert np.abs(recorded.astype(int) - obs["pixels"].astype(int)).max() <= 1  # identical rendering


def test_cli_fast_render_flag(tmp_path, capsys):
    root = tmp_path / "cli_fast"
    main(
        [
            "--tasks",
            TASK,
            "--episodes-per-task",
            "1",
            "--root",
            str(root),
            "--fast-render",
            "--image-size",
            "48",
            "--no-progress",
            "--keep-failed",
            "--max-steps",
            "5",
        ]
    )
    ds = LeRobotDataset("local/metaworld_demos", root=root)
    assert tuple(ds.meta.features["observation.image"]["shape"]) == (48, 48, 3)
    assert ds.meta.total_frames == 5


def test_state_mode_recording_matches_metaworld_fast_state_eval(tmp_path):
    from lerobot_policy_cfvla.envs import ENV_STATE_DIM, STATE_OBS, MetaworldFastEnv

    root = tmp_path / "state"
    main(
        [
            "--tasks",
            TASK,
            "--episodes-per-task",
            "1",
            "--root",
            str(root),
            "--obs-type",
            STATE_OBS,
            "--no-progress",
            "--seed",
            str(SEED),
        ]
    )
    ds = LeRobotDataset("local/metaworld_demos", root=root)
    assert "observation.image" not in ds.meta.features and not ds.meta.camera_keys
    assert tuple(ds.meta.features["observation.environment_state"]["shape"]) == (ENV_STATE_DIM,)
    assert len(ds.meta.features["observation.environment_state"]["names"]) == ENV_STATE_DIM
    assert bool(ds[ds.meta.total_frames - 1]["next.success"])  # the expert still solves it
    cfg = MetaworldFastEnv(task=TASK, obs_type=STATE_OBS)
    vec = cfg.create_envs(n_envs=1)[TASK][0]
    try:
        obs, _ = vec.reset(seed=[SEED])
    finally:
        vec.close()
    policy_obs = preprocess_observation(obs)
    for key in ("observation.environment_state", "observation.state"):
        torch.testing.assert_close(ds[0][key], policy_obs[key][0].float())
    stats = ds.meta.stats["observation.environment_state"]
    assert np.asarray(stats["std"]).shape == (ENV_STATE_DIM,)
