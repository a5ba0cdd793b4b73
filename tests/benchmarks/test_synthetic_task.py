import math

import numpy as np
import pytest

from benchmarks.synthetic.task import SyntheticTask, load_dataset, make_dataset, save_dataset


def test_modes_are_where_claimed():
    task = SyntheticTask(num_modes=4, horizon=8, length=1.0, bend=0.0, noise_std=0.0)
    theta = np.array([0.3])
    modes = task.modes(theta)  # (1, K, H, 2)
    assert modes.shape == (1, 4, 8, 2)
    for k in range(4):
        phi = 0.3 + k * math.pi / 2
        end = modes[0, k, -1]
        assert end == pytest.approx([math.cos(phi), math.sin(phi)])
        # Straight trajectories (bend 0): every step lies on the ray, at radius (h + 1) / H.
        radii = np.linalg.norm(modes[0, k], axis=-1)
        assert radii == pytest.approx((np.arange(8) + 1) / 8)
        assert modes[0, k, 2] / radii[2] == pytest.approx(end)
    # Evenly spread around the circle: the conditional mean is the zero trajectory.
    assert modes.mean(1) == pytest.approx(np.zeros((1, 8, 2)), abs=1e-12)


def test_bend_rotates_along_the_chunk():
    task = SyntheticTask(num_modes=1, horizon=4, bend=0.8)
    m = task.modes(np.array([0.0]))[0, 0]
    angles = np.arctan2(m[:, 1], m[:, 0])
    assert angles == pytest.approx(0.8 * (np.arange(4) + 1) / 4)


def test_unimodal_variant_is_one_trajectory_per_state():
    task = SyntheticTask(num_modes=1, noise_std=0.0)
    rng = np.random.default_rng(0)
    actions = task.draw_many(1.2, 20, rng)
    assert actions.shape == (20, task.horizon, 2)
    assert np.allclose(actions, actions[0])
    assert actions[0] == pytest.approx(task.modes(np.array([1.2]))[0, 0], abs=1e-6)


def test_draws_sit_on_their_mode_with_the_stated_noise():
    task = SyntheticTask(num_modes=3, noise_std=0.05)
    rng = np.random.default_rng(1)
    theta = rng.uniform(0, 2 * math.pi, 4000)
    actions, which = task.draw(theta, rng)
    residual = actions - task.modes(theta)[np.arange(len(theta)), which]
    assert residual.std() == pytest.approx(0.05, rel=0.03)
    assert np.bincount(which, minlength=3) / len(which) == pytest.approx([1 / 3] * 3, abs=0.03)


def test_dataset_is_deterministic_and_round_trips(tmp_path):
    task = SyntheticTask(num_modes=2)
    a, b = make_dataset(task, 64, seed=5), make_dataset(task, 64, seed=5)
    assert np.array_equal(a.action, b.action) and np.array_equal(a.state, b.state)
    assert not np.array_equal(a.action, make_dataset(task, 64, seed=6).action)
    assert a.state == pytest.approx(np.stack([np.cos(a.theta), np.sin(a.theta)], -1), abs=1e-6)
    assert a.action.dtype == np.float32 and a.action.shape == (64, task.horizon, 2)
    stats = a.stats()
    assert stats["action"]["mean"].shape == (2,) and stats["action"]["std"].min() > 0
    assert stats["action"]["mean"] == pytest.approx(a.action.reshape(-1, 2).mean(0), abs=1e-6)
    save_dataset(a, str(tmp_path / "d.npz"))
    c = load_dataset(str(tmp_path / "d.npz"))
    assert np.array_equal(c.action, a.action) and np.array_equal(c.mode, a.mode)


def test_task_validates():
    with pytest.raises(ValueError):
        SyntheticTask(num_modes=0)
    with pytest.raises(ValueError):
        SyntheticTask(noise_std=-1.0)
