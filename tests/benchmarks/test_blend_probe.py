"""benchmarks/blend_probe.py: the nearest-neighbour policies on both route tasks, and its refusals."""

from __future__ import annotations

import json

import pytest

from benchmarks import blend_probe


def test_the_mean_collides_one_neighbour_passes_and_the_blends_are_reported(tmp_path):
    out = tmp_path / "probe.json"
    blend_probe.main(["--episodes", "8", "--demos", "200", "--weights", "0.75", "--out", str(out)])
    report = json.loads(out.read_text())
    for task in ("bypass", "gates"):
        results = report["tasks"][task]["policies"]
        assert set(results) == {"mean", "one", "blend_0.75"}
        for cell in results.values():
            assert sum(cell["outcomes"].values()) == 8 and cell["collisions"]["episodes"] == 8
        assert results["mean"]["collisions"]["rate"] >= 0.75 and results["one"]["successes"]["rate"] >= 0.75


@pytest.mark.parametrize("argv", [["--demos", "42"], ["--weights", "1.0"], ["--episodes", "0"]])
def test_settings_that_cannot_run_are_refused(argv, capsys):
    with pytest.raises(SystemExit):
        blend_probe.main(argv)
    assert "--demos a multiple of 4" in capsys.readouterr().err
