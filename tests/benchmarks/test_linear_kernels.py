"""linear_kernels: the vision tower's layer shapes and the whole tower on both float32 CPU kernels."""

from __future__ import annotations

import json

import pytest

from benchmarks import linear_kernels
from lerobot_policy_cfvla.backbones.pi05_network import FULL_SIZES, TINY_SIZES
from lerobot_policy_cfvla.backbones.pi05_packed_vision import packing_available

pytestmark = pytest.mark.skipif(not packing_available(), reason="this PyTorch has no oneDNN packed linear")


def test_the_full_tower_shapes_are_so400m_and_its_projector():
    shapes = linear_kernels.tower_shapes(FULL_SIZES)
    assert shapes == {(1152, 1152): 4 * 27, (1152, 4304): 27, (4304, 1152): 27, (1152, 2048): 1}


def test_a_tiny_run_times_both_kernels_and_they_agree(tmp_path):
    out = tmp_path / "kernels.json"
    report = linear_kernels.main(["--size", "tiny", "--repeats", "2", "--threads", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    shapes = linear_kernels.tower_shapes(TINY_SIZES)
    assert {(row["in_features"], row["out_features"]): row["layers"] for row in report["layers"]} == shapes
    tokens = (TINY_SIZES.image_size // TINY_SIZES.vision_patch_size) ** 2
    for row in report["layers"] + [report["tower"]]:
        assert set(row["ms"]) == {"mkl", "packed"} and all(
            t["n"] == 2 and t["median"] > 0 for t in row["ms"].values()
        )
        # float32 both ways: only the order of the sums differs
        assert row["max_abs_diff"] <= 1e-5 * max(1.0, row["output_abs_max"])
    assert all(row["tokens"] == tokens for row in report["layers"])
    assert report["tower"]["linear_layers"] == sum(shapes.values()) - 1  # the projector is not in the tower
    estimate = report["linear_ms_per_camera"]
    assert estimate["mkl"] == pytest.approx(
        sum(r["layers"] * r["ms"]["mkl"]["median"] for r in report["layers"])
    )


def test_bad_repeats_are_refused():
    with pytest.raises(SystemExit):
        linear_kernels.parse_args(["--repeats", "0"])
