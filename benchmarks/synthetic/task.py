"""A state-conditioned action-chunk distribution with K known modes (the synthetic tier's data).

Observation: ``observation.state = (cos theta, sin theta)`` with ``theta ~ U[-r/2, r/2)`` (r = ``theta_range``),
or, with ``num_states = n > 0``, theta uniform on n evenly spaced angles of that range (centres of n equal bins).

The default range is 90 degrees. Over the whole circle a small lite flow model first learns the marginal (a ring
of trajectories in every direction) and only becomes state-conditional after ~2000 steps; over 90 degrees it is
conditional within ~600. The state still matters: a sampler that ignored it would spread each mode over a
90-degree fan, and most of its samples would miss the valid-mode threshold.
Mode k (k = 0..K-1, equal weights) is a curved trajectory of H points leaving the origin in direction
``phi_k = theta + 2 pi k / K``:  ``m_k[h] = length * s_h * (cos(phi_k + bend * s_h), sin(phi_k + bend * s_h))``
with ``s_h = (h + 1) / H``. An action chunk is a mode's trajectory plus i.i.d. Gaussian noise
(``noise_std`` per coordinate). With K >= 2 the modes are spread evenly around the circle, so the conditional
mean ``E[a | o]`` is the zero trajectory, far from every mode; K = 1 is the unimodal control.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

ACTION_DIM = 2
STATE_DIM = 2


@dataclass(frozen=True)
class SyntheticTask:
    """Parameters of the mode mixture (all in raw action units)."""

    num_modes: int = 3
    horizon: int = 8
    length: float = 1.0
    bend: float = 0.6
    noise_std: float = 0.03
    num_states: int = 0  # 0: continuous theta; n > 0: n evenly spaced observation angles
    theta_range: float = 0.5 * math.pi  # width of the observation-angle range (see the module docstring)

    def __post_init__(self) -> None:
        if self.num_modes < 1:
            raise ValueError(f"num_modes must be >= 1, got {self.num_modes}.")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}.")
        if self.num_states < 0:
            raise ValueError(f"num_states must be >= 0 (0 = continuous), got {self.num_states}.")
        if not 0.0 < self.theta_range <= 2.0 * math.pi:
            raise ValueError(f"theta_range must lie in (0, 2 pi], got {self.theta_range}.")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}.")

    @property
    def name(self) -> str:
        return f"K{self.num_modes}"

    def as_dict(self) -> dict:
        return asdict(self)

    def sample_theta(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` observation angles drawn from the task's observation distribution."""
        if self.num_states:
            return self.eval_theta(0)[rng.integers(0, self.num_states, size=n)]
        return rng.uniform(-0.5 * self.theta_range, 0.5 * self.theta_range, size=n)

    def eval_theta(self, n: int) -> np.ndarray:
        """Fixed evaluation angles: the whole grid for a discrete task, else ``n`` evenly spaced ones."""
        n = self.num_states or n
        return ((np.arange(n) + 0.5) / n - 0.5) * self.theta_range

    @staticmethod
    def states(theta: np.ndarray) -> np.ndarray:
        """Observation states (N, 2) for angles ``theta`` (N,)."""
        return np.stack([np.cos(theta), np.sin(theta)], axis=-1).astype(np.float32)

    def modes(self, theta: np.ndarray) -> np.ndarray:
        """Noise-free mode trajectories (N, K, H, 2) for angles ``theta`` (N,)."""
        theta = np.asarray(theta, dtype=np.float64)
        s = (np.arange(self.horizon) + 1.0) / self.horizon  # (H,)
        offsets = 2.0 * math.pi * np.arange(self.num_modes) / self.num_modes  # (K,)
        angle = theta[:, None, None] + offsets[None, :, None] + self.bend * s[None, None, :]  # (N, K, H)
        radius = self.length * s[None, None, :]
        return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=-1)

    def draw(self, theta: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One action chunk per angle: (N, H, 2) float32 actions and the (N,) mode each came from."""
        modes = self.modes(theta)
        which = rng.integers(0, self.num_modes, size=len(theta))
        actions = modes[np.arange(len(theta)), which]
        actions = actions + self.noise_std * rng.standard_normal(actions.shape)
        return actions.astype(np.float32), which

    def draw_many(self, theta: float, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` ground-truth action chunks (n, H, 2) for one observation angle."""
        return self.draw(np.full(n, theta), rng)[0]


@dataclass
class SyntheticDataset:
    """A fixed training set: angles, states, action chunks, modes, and the normalisation statistics."""

    theta: np.ndarray  # (N,)
    state: np.ndarray  # (N, 2) float32
    action: np.ndarray  # (N, H, 2) float32
    mode: np.ndarray  # (N,) int

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """LeRobot-style per-feature stats (mean, std, min, max); actions are pooled over the chunk."""
        flat = self.action.reshape(-1, self.action.shape[-1])
        out = {}
        for key, values in (("observation.state", self.state), ("action", flat)):
            out[key] = {
                "mean": values.mean(0).astype(np.float32),
                "std": values.std(0).astype(np.float32),
                "min": values.min(0).astype(np.float32),
                "max": values.max(0).astype(np.float32),
                "count": np.array([len(values)]),
            }
        return out


def make_dataset(task: SyntheticTask, size: int, seed: int) -> SyntheticDataset:
    """``size`` i.i.d. (state, chunk) pairs; the same ``seed`` gives the same data (every row trains on it)."""
    rng = np.random.default_rng(seed)
    theta = task.sample_theta(size, rng)
    action, mode = task.draw(theta, rng)
    return SyntheticDataset(theta=theta, state=task.states(theta), action=action, mode=mode)


def save_dataset(dataset: SyntheticDataset, path: str) -> None:
    """Write the dataset to an ``.npz`` file (for inspection or another trainer)."""
    np.savez_compressed(
        path, theta=dataset.theta, state=dataset.state, action=dataset.action, mode=dataset.mode
    )


def load_dataset(path: str) -> SyntheticDataset:
    """Read a dataset written by ``save_dataset``."""
    with np.load(path) as data:
        return SyntheticDataset(
            theta=data["theta"], state=data["state"], action=data["action"], mode=data["mode"]
        )
