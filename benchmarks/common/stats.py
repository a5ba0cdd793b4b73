"""Interval statistics for benchmark reports.

* ``mean_interval``: mean over training seeds with a two-sided Student-t interval,
  ``mean +- t_{1-(1-level)/2, n-1} * s / sqrt(n)`` (``s`` the sample standard deviation, ddof=1). It assumes the
  per-seed values are roughly normal and independent; with 3 seeds ``t = 4.303`` for 95%, so the interval is
  wide by construction. With one seed there is no interval (``low = high = nan``).
* ``wilson_interval``: Wilson score interval for a success proportion ``k / n`` (episodes of a simulator
  tier). Unlike the normal-approximation interval it stays inside [0, 1] and is not degenerate at 0 or n.

The t quantile is computed here (exact series of the t CDF for integer degrees of freedom, inverted by
bisection), so the benchmarks need no SciPy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist


@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided interval and the number of values it came from."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2.0

    def as_dict(self) -> dict[str, float | int]:
        return {"mean": self.mean, "low": self.low, "high": self.high, "n": self.n}


def t_two_sided_mass(t: float, df: int) -> float:
    """``P(|T| <= t)`` for Student's t with integer ``df`` (Abramowitz & Stegun 26.7.3 / 26.7.4)."""
    if df < 1 or int(df) != df:
        raise ValueError(f"df must be a positive integer, got {df}.")
    if t <= 0:
        return 0.0
    theta = math.atan(t / math.sqrt(df))
    c2 = math.cos(theta) ** 2
    s = math.sin(theta)
    if df % 2 == 1:
        # (2/pi) [theta + sin(theta) cos(theta) (1 + 2/3 c^2 + 2*4/(3*5) c^4 + ...)], df - 2 terms of cos.
        term, series = 1.0, 1.0 if df > 1 else 0.0
        for k in range(1, (df - 1) // 2):
            term *= (2 * k) / (2 * k + 1) * c2
            series += term
        return (2.0 / math.pi) * (theta + s * math.cos(theta) * series)
    # sin(theta) (1 + 1/2 c^2 + 1*3/(2*4) c^4 + ...), up to cos^(df-2).
    term, series = 1.0, 1.0
    for k in range(1, df // 2):
        term *= (2 * k - 1) / (2 * k) * c2
        series += term
    return s * series


def t_quantile(p: float, df: int) -> float:
    """Quantile ``t_p`` of Student's t with integer ``df`` (p in (0, 1)), to ~1e-12."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must lie in (0, 1), got {p}.")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    target = 2.0 * p - 1.0  # P(|T| <= t_p)
    low, high = 0.0, 1.0
    while t_two_sided_mass(high, df) < target:
        high *= 2.0
    for _ in range(200):
        mid = 0.5 * (low + high)
        if t_two_sided_mass(mid, df) < target:
            low = mid
        else:
            high = mid
        if high - low < 1e-13 * max(1.0, high):
            break
    return 0.5 * (low + high)


def mean_interval(values: Sequence[float], level: float = 0.95) -> Interval:
    """Mean and two-sided Student-t interval of ``values`` (e.g. one metric over training seeds)."""
    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        raise ValueError("mean_interval needs at least one value.")
    mean = math.fsum(xs) / n
    if n == 1:
        return Interval(mean, math.nan, math.nan, 1)
    sd = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    half = t_quantile(0.5 + level / 2.0, n - 1) * sd / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


def success_cell(successes: int, trials: int) -> dict[str, float | int]:
    """A tier's success cell: ``{"successes", "episodes", "rate", "low", "high"}`` with the Wilson 95% interval."""
    interval = wilson_interval(successes, trials)
    return {
        "successes": successes,
        "episodes": trials,
        "rate": interval.mean,
        "low": interval.low,
        "high": interval.high,
    }


def wilson_interval(successes: int, trials: int, level: float = 0.95) -> Interval:
    """Wilson score interval for ``successes / trials``; ``mean`` is the observed proportion."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}.")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials={trials}], got {successes}.")
    z = NormalDist().inv_cdf(0.5 + level / 2.0)
    p = successes / trials
    denom = 1.0 + z * z / trials
    center = (p + z * z / (2 * trials)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / trials + z * z / (4 * trials * trials))
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == trials else min(1.0, center + half)
    return Interval(p, low, high, trials)
