"""benchmarks/latency_pi05.py at tiny size: every row runs, and LeRobot's own PI05Policy row shares the weights."""

from __future__ import annotations

import sys

from benchmarks import latency_pi05


def test_the_latency_benchmark_times_lerobots_pi05_on_the_same_module_and_gets_the_same_chunk(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["latency_pi05.py", "--size", "tiny", "--repeats", "1", "--warmup", "0"])
    report = latency_pi05.run(latency_pi05.parse_args())
    rows = {(r["method"], r["nfe"]) for r in report["results"]}
    assert rows == {("cf", 2), ("flow", 10), ("flow", 2), latency_pi05.LEROBOT}
    # LeRobot's PI05Policy sampled the plugin's own module: flow NFE 10 is the same chunk, to the bit in fp32
    assert report["agreement"]["flow10_vs_lerobot_max_abs_diff"] == 0.0
    assert report["ratios"]["sampling_cf2_over_lerobot_pi05"] > 0 and report["peak_rss_mb"] > 0
    assert "one copy of the weights" in report["settings"]["lerobot_row"]
    assert "| lerobot PI05Policy | 10 |" in latency_pi05.table(report)
