"""Sample-quality metrics against known modes, in normalised action space.

Distances between chunks are root-mean-square over the H steps of the per-step Euclidean distance:
``d(a, b) = sqrt(mean_h |a_h - b_h|^2)``. Per observation (N samples, K modes):

* ``coverage``: fraction of the K modes that at least one sample lands on (within ``threshold``);
* ``valid_share``: fraction of samples within ``threshold`` of some mode;
* ``nearest_mode_error``: mean distance of a sample to its nearest mode;
* ``mean_distance``: mean distance of a sample to the conditional mean ``E[a|o]`` (the weighted average of the
  modes; equal weights here): ~0 for a sampler that averages the modes;
* ``energy_distance``: energy distance between the samples and fresh ground-truth draws (flattened chunks,
  unbiased U-statistics, so it is ~0 for a perfect sampler and can be slightly negative).

Observation-level values are averaged over observations.
"""

from __future__ import annotations

import numpy as np


def chunk_distances(samples: np.ndarray, modes: np.ndarray) -> np.ndarray:
    """RMS-over-steps distances (N, K) between samples (N, H, d) and modes (K, H, d)."""
    diff = samples[:, None] - modes[None]  # (N, K, H, d)
    return np.sqrt((diff**2).sum(-1).mean(-1))


def _pairwise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    sq = (x**2).sum(1)[:, None] + (y**2).sum(1)[None] - 2.0 * x @ y.T
    return np.sqrt(np.clip(sq, 0.0, None))


def energy_distance(x: np.ndarray, y: np.ndarray) -> float:
    """Energy distance ``2 E|X-Y| - E|X-X'| - E|Y-Y'|`` between sample sets (n, D) and (m, D), U-statistics."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    y = np.asarray(y, dtype=np.float64).reshape(len(y), -1)
    if len(x) < 2 or len(y) < 2:
        raise ValueError("energy_distance needs at least 2 points per set.")
    xy = _pairwise(x, y).mean()
    xx = _pairwise(x, x).sum() / (len(x) * (len(x) - 1))
    yy = _pairwise(y, y).sum() / (len(y) * (len(y) - 1))
    return float(2.0 * xy - xx - yy)


def observation_metrics(
    samples: np.ndarray, modes: np.ndarray, reference: np.ndarray, threshold: float
) -> dict[str, float]:
    """Metrics of samples (N, H, d) for one observation with equally likely modes (K, H, d) and reference draws."""
    dist = chunk_distances(samples, modes)  # (N, K)
    conditional_mean = modes.mean(0, keepdims=True)
    nearest = dist.min(1)
    hit = dist <= threshold  # (N, K)
    return {
        "coverage": float(hit.any(0).mean()),
        "valid_share": float(hit.any(1).mean()),
        "nearest_mode_error": float(nearest.mean()),
        "mean_distance": float(chunk_distances(samples, conditional_mean).mean()),
        "energy_distance": energy_distance(samples, reference),
    }


def mean_metrics(per_observation: list[dict[str, float]]) -> dict[str, float]:
    """Average per-observation metrics over observations."""
    keys = per_observation[0].keys()
    return {k: float(np.mean([m[k] for m in per_observation])) for k in keys}
