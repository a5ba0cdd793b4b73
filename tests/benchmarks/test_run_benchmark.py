"""benchmarks/run_benchmark.py: which tier commands it runs, and where their results and caches go."""

import subprocess
from pathlib import Path

import pytest

from benchmarks import run_benchmark
from benchmarks.bypass.runner import PROFILE_ROWS as BYPASS_ROWS
from benchmarks.bypass.runner import ROW_IDS
from benchmarks.sim.rows import PROFILE_ROWS as SIM_ROWS
from benchmarks.sim.rows import SIM_ROWS_BY_ID


def commands(monkeypatch, argv, code=0):
    ran = []

    def fake_run(command, check):
        ran.append(command[1:])  # without the interpreter
        return subprocess.CompletedProcess(command, code)

    monkeypatch.setattr(run_benchmark.subprocess, "run", fake_run)
    assert run_benchmark.main(argv) == code
    return ran


def value(command, flag):
    return command[command.index(flag) + 1]


def test_every_tier_writes_under_out_root_and_caches_under_work_dir(monkeypatch, tmp_path):
    ran = commands(monkeypatch, ["--profile", "quick", "--out-root", str(tmp_path / "r"), "--work-dir", "/w"])
    scripts = [Path(c[0]).name for c in ran]
    assert scripts == ["synthetic_tier.py", "sim_tier.py", "sim_tier.py", "bypass_tier.py"]
    outs = [Path(value(c, "--out")) for c in ran]
    assert outs == [tmp_path / "r" / n for n in ("synthetic", "sim_quick", "sim_state_quick", "bypass_quick")]
    assert [value(c, "--profile") for c in ran] == ["quick", "quick", "state_quick", "quick"]
    assert all(value(c, "--work-dir") == "/w" for c in ran[1:])  # the synthetic tier records no dataset


def test_full_profile_defaults_to_the_committed_results_and_stops_at_a_failing_tier(monkeypatch):
    ran = commands(monkeypatch, ["--profile", "full", "--skip-synthetic"], code=3)
    assert len(ran) == 1  # the pixel tier failed: nothing after it runs
    assert Path(value(ran[0], "--out")) == run_benchmark.HERE / "results" / "sim_full"
    assert "--work-dir" not in ran[0]


def test_pixel_arguments_go_to_the_pixel_tier_only(monkeypatch):
    ran = commands(monkeypatch, ["--skip-synthetic", "--skip-bypass", "--", "--steps", "7"])
    assert value(ran[0], "--steps") == "7" and "--steps" not in ran[1]


@pytest.mark.parametrize(
    "rows, known", [(SIM_ROWS["quick"], SIM_ROWS_BY_ID), (BYPASS_ROWS["quick"], ROW_IDS)]
)
def test_quick_profiles_run_a_cf_a_flow_and_a_shortcut_row(rows, known):
    assert set(rows) <= set(known)
    assert {"cf", "flow10", "flow2", "shortcut2"} <= set(rows)
