"""The examples run as users run them (subprocesses) on a LeRobotDataset written by the test."""

import subprocess
import sys
from pathlib import Path

import pytest
from helpers import write_tiny_dataset

EXAMPLES = Path(__file__).parents[1] / "examples"


@pytest.mark.slow
def test_python_api_example_trains_saves_reloads_and_samples(tmp_path):
    write_tiny_dataset(tmp_path / "dataset", episodes=2, frames=16, image_size=32)
    proc = subprocess.run(
        [
            sys.executable,
            str(EXAMPLES / "python_api.py"),
            "--root",
            str(tmp_path / "dataset"),
            "--repo-id",
            "local/cfvla_tiny",
            "--steps",
            "6",
            "--batch-size",
            "4",
            "--out",
            str(tmp_path / "out"),
            "--lite-dim",
            "32",
            "--chunk-size",
            "8",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    lines = proc.stdout.splitlines()
    assert any("phase=1.0" in line for line in lines) and any("phase=2.0" in line for line in lines)
    assert (tmp_path / "out" / "model.safetensors").is_file()
    samples = [line for line in lines if line.startswith("cf ")]
    assert len(samples) == 3 and all("first action [" in line for line in samples)
