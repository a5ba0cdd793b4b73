from benchmarks.memory_steadiness import growth, rss_mb


def test_growth_is_measured_from_the_end_of_the_warm_up():
    samples = [(0, 100.0), (50, 180.0), (100, 185.0), (500, 190.0), (1000, 230.0)]
    assert growth(samples) == {"after_warm_up_mb": 185.0, "at_end_mb": 230.0, "growth_mb": 45.0}
    assert 10 < rss_mb() < 1e6  # this process's resident memory, in MiB
