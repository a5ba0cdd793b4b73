import math

import pytest

from benchmarks.common.stats import mean_interval, t_quantile, t_two_sided_mass, wilson_interval

# Two-sided 95% critical values of Student's t (standard tables).
T_975 = {
    1: 12.7062,
    2: 4.3027,
    3: 3.1824,
    4: 2.7764,
    5: 2.5706,
    9: 2.2622,
    10: 2.2281,
    29: 2.0452,
    120: 1.9799,
}


@pytest.mark.parametrize(("df", "expected"), sorted(T_975.items()))
def test_t_quantile_matches_tables(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=1e-4)


def test_t_quantile_other_levels_symmetry_and_normal_limit():
    assert t_quantile(0.95, 4) == pytest.approx(2.1318, abs=1e-4)
    assert t_quantile(0.995, 2) == pytest.approx(9.9248, abs=1e-4)
    assert t_quantile(0.025, 3) == pytest.approx(-t_quantile(0.975, 3))
    assert t_quantile(0.5, 7) == 0.0
    assert t_quantile(0.975, 5000) == pytest.approx(1.95996, abs=1e-3)
    # df = 1 is the Cauchy distribution: P(|T| <= t) = 2 atan(t) / pi.
    assert t_two_sided_mass(1.0, 1) == pytest.approx(0.5)
    # df = 2 has the closed form P(|T| <= t) = t / sqrt(2 + t^2).
    assert t_two_sided_mass(1.5, 2) == pytest.approx(1.5 / math.sqrt(2 + 1.5**2))


def test_t_quantile_against_scipy_when_available():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 3, 6, 11, 30, 200):
        for p in (0.6, 0.9, 0.975, 0.999):
            assert t_quantile(p, df) == pytest.approx(stats.t.ppf(p, df), rel=1e-9)


def test_t_quantile_rejects_bad_input():
    with pytest.raises(ValueError):
        t_quantile(1.0, 3)
    with pytest.raises(ValueError):
        t_quantile(0.9, 0)


def test_mean_interval_known_values():
    # mean 2, sd 1, n 3: half width = 4.3027 / sqrt(3).
    interval = mean_interval([1.0, 2.0, 3.0])
    assert interval.mean == pytest.approx(2.0)
    assert interval.half_width == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert (interval.low, interval.high, interval.n) == pytest.approx((2 - 2.484138, 2 + 2.484138, 3))
    # A 90% interval is narrower.
    assert mean_interval([1.0, 2.0, 3.0], level=0.9).half_width < interval.half_width


def test_mean_interval_degenerate_cases():
    same = mean_interval([0.5, 0.5, 0.5])
    assert (same.low, same.mean, same.high) == (0.5, 0.5, 0.5)
    single = mean_interval([0.7])
    assert single.mean == 0.7 and math.isnan(single.low) and math.isnan(single.high)
    with pytest.raises(ValueError):
        mean_interval([])


def test_wilson_interval_closed_forms():
    z2 = 1.959964**2
    n = 10
    assert wilson_interval(0, n).as_dict() == pytest.approx(
        {"mean": 0, "low": 0, "high": z2 / (n + z2), "n": n}
    )
    assert wilson_interval(n, n).low == pytest.approx(n / (n + z2))
    assert wilson_interval(n, n).high == 1.0
    half = wilson_interval(5, 10)
    assert (half.low, half.high) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert half.low + half.high == pytest.approx(1.0)


def test_wilson_bounds_are_score_test_roots():
    # Each bound p solves |k/n - p| = z sqrt(p (1 - p) / n) (the defining property of the Wilson interval).
    k, n, z = 81, 263, 1.959964
    interval = wilson_interval(k, n)
    for p in (interval.low, interval.high):
        assert abs(k / n - p) == pytest.approx(z * math.sqrt(p * (1 - p) / n), rel=1e-6)
    assert (interval.low, interval.high) == pytest.approx((0.25529, 0.36621), abs=1e-5)


def test_wilson_interval_validates():
    with pytest.raises(ValueError):
        wilson_interval(3, 0)
    with pytest.raises(ValueError):
        wilson_interval(4, 3)
