import numpy as np
import pytest

from benchmarks.synthetic.metrics import chunk_distances, energy_distance, mean_metrics, observation_metrics
from benchmarks.synthetic.task import SyntheticTask


def _modes(k: int, theta: float = 0.4) -> np.ndarray:
    return SyntheticTask(num_modes=k).modes(np.array([theta]))[0]  # (K, H, 2)


def test_chunk_distance_is_rms_over_steps():
    a = np.zeros((1, 4, 2))
    b = np.zeros((1, 4, 2))
    b[0, :, 0] = [0.0, 0.0, 0.0, 2.0]  # one step off by 2: sqrt(4 / 4) = 1
    assert chunk_distances(a, b)[0, 0] == pytest.approx(1.0)


@pytest.mark.parametrize("k", [2, 3, 4])
def test_all_samples_on_one_mode_cover_one_of_k(k):
    modes = _modes(k)
    samples = np.repeat(modes[:1], 50, axis=0)
    m = observation_metrics(samples, modes, np.repeat(modes, 20, axis=0), threshold=0.3)
    assert m["coverage"] == pytest.approx(1 / k)
    assert m["valid_share"] == 1.0
    assert m["nearest_mode_error"] == pytest.approx(0.0, abs=1e-12)
    assert m["energy_distance"] > 0.1  # the other modes are missing


def test_exact_mode_samples_have_full_coverage_and_no_distance():
    modes = _modes(3)
    samples = np.repeat(modes, 200, axis=0)  # balanced, exactly on the modes
    reference = np.repeat(modes, 200, axis=0)
    m = observation_metrics(samples, modes, reference, threshold=0.3)
    assert m["coverage"] == 1.0 and m["valid_share"] == 1.0 and m["nearest_mode_error"] == pytest.approx(0.0)
    # U-statistics: unbiased for continuous draws, O(1/n) below 0 for repeated atoms.
    assert m["energy_distance"] == pytest.approx(0.0, abs=0.01)


def test_conditional_mean_is_invalid_everywhere():
    modes = _modes(3)
    mean = np.repeat(modes.mean(0, keepdims=True), 30, axis=0)
    m = observation_metrics(mean, modes, np.repeat(modes, 30, axis=0), threshold=0.3)
    assert m["coverage"] == 0.0 and m["valid_share"] == 0.0
    assert m["nearest_mode_error"] == pytest.approx(np.sqrt((modes[0] ** 2).sum(-1).mean()))
    assert m["mean_distance"] == pytest.approx(0.0, abs=1e-12)


def test_distance_to_the_conditional_mean():
    modes = _modes(2)
    m = observation_metrics(np.repeat(modes, 5, axis=0), modes, np.repeat(modes, 5, axis=0), threshold=0.3)
    half_gap = np.sqrt(((modes[0] - modes[1]) ** 2).sum(-1).mean()) / 2
    assert m["mean_distance"] == pytest.approx(half_gap)


def test_energy_distance_of_draws_from_the_same_distribution_is_near_zero():
    task = SyntheticTask(num_modes=3, noise_std=0.05)
    rng = np.random.default_rng(0)
    x, y = task.draw_many(1.0, 300, rng), task.draw_many(1.0, 300, rng)
    far = task.draw_many(2.5, 300, rng)
    assert abs(energy_distance(x, y)) < 0.05
    assert energy_distance(x, far) > 10 * abs(energy_distance(x, y))


def test_energy_distance_known_value_in_one_dimension():
    # Point masses at 0 and 1 (two copies each, so U-statistics within a set give 0): 2 * 1 - 0 - 0 = 2.
    assert energy_distance(np.zeros((2, 1)), np.ones((2, 1))) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        energy_distance(np.zeros((1, 1)), np.ones((3, 1)))


def test_mean_metrics_averages_observations():
    assert mean_metrics([{"a": 1.0, "b": 0.0}, {"a": 0.0, "b": 1.0}]) == {"a": 0.5, "b": 0.5}
