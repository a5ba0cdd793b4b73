"""benchmarks/memory_pi05.py at tiny size: every row loads its way and predicts a chunk; the report and table."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from benchmarks import memory_pi05


@pytest.fixture(scope="module")
def args(tmp_path_factory):
    return memory_pi05.parse_args(["--size", "tiny", "--workdir", str(tmp_path_factory.mktemp("memory"))])


def test_every_row_loads_its_way_and_predicts_a_chunk(args):
    base = memory_pi05.workdir(args)
    memory_pi05.prepare(args, base / "pi05")
    assert (base / "pi05" / "config.json").exists()
    assert json.loads((base / "pi05" / "config.json").read_text())["type"] == "pi05"  # LeRobot's own format
    rows = {}
    for row in memory_pi05.ROWS:
        rows[row] = memory_pi05.run_row(args, row, base / "pi05", base / "cfvla")
        assert rows[row]["chunk_finite"] and rows[row]["chunk_shape"] == [1, 50, 7], row
        assert rows[row]["peak_rss_mb"] >= rows[row]["after_load"]["peak_rss_mb"] > 0
    assert (base / "cfvla" / "model.safetensors").exists()  # cfvla_init wrote the next row's checkpoint
    # the same network plus CF's log-variance head
    assert (
        rows["cfvla_init"]["parameters"] == rows["cfvla_reload"]["parameters"] > rows["lerobot"]["parameters"]
    )
    table = memory_pi05.table({"results": rows})
    assert table.count("\n") == 2 + len(rows) - 1 and "| lerobot |" in table and "1.00x" in table


def test_a_reload_without_its_checkpoint_stops_before_any_row(tmp_path):
    (tmp_path / "pi05").mkdir()
    (tmp_path / "pi05" / "model.safetensors").write_bytes(b"")  # looks prepared: no prepare process
    argv = [sys.executable, memory_pi05.__file__, "--size", "tiny", "--rows", "cfvla_reload"]
    argv += ["--workdir", str(tmp_path), "--out", str(tmp_path / "out.json")]
    result = subprocess.run(argv, capture_output=True, text=True)
    assert result.returncode != 0 and "needs the CF-VLA checkpoint that cfvla_init writes" in result.stderr
    assert not (tmp_path / "out.json").exists()
