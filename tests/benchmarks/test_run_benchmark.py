"""benchmarks/run_benchmark.py: which tier commands it runs, and where their results and caches go."""

import _thread
import json
import subprocess
import threading
import time
from pathlib import Path
from typing import ClassVar

import pytest

from benchmarks import bypass_tier, run_benchmark, sim_tier, synthetic_tier
from benchmarks.bypass.runner import GATES_ROW_IDS, HIDDEN_ROW_IDS, ROW_IDS
from benchmarks.bypass.runner import PROFILE_ROWS as BYPASS_ROWS
from benchmarks.sim.rows import PROFILE_ROWS as SIM_ROWS

PARSERS = {
    "synthetic_tier.py": synthetic_tier.parse_args,
    "sim_tier.py": sim_tier.parse_args,
    "bypass_tier.py": bypass_tier.parse_args,
}


def commands(monkeypatch, argv, code=0, with_glance=False):
    """The commands ``run_benchmark.main(argv)`` runs, each tier's exiting with ``code`` (without the closing
    ``verdicts.py`` unless ``with_glance``)."""
    ran = []

    def fake_run(command, check, **_output):
        ran.append(command[1:])  # without the interpreter
        return subprocess.CompletedProcess(command, code)

    monkeypatch.setattr(run_benchmark.subprocess, "run", fake_run)
    monkeypatch.setattr(run_benchmark.subprocess, "Popen", None)  # one tier at a time (lanes: FakeTier)
    argv = argv if "--lanes" in argv else ["--lanes", "1", *argv]
    assert run_benchmark.main(argv) == code
    return ran if with_glance else [c for c in ran if Path(c[0]).name != "verdicts.py"]


def test_a_finished_run_ends_with_the_pairs_at_a_glance_of_its_results(monkeypatch, tmp_path):
    from benchmarks import verdicts

    ran = commands(monkeypatch, ["--profile", "full", "--out-root", str(tmp_path)], with_glance=True)
    assert Path(ran[-1][0]).name == "verdicts.py"
    assert ran[-1][1:] == ["--results-root", str(tmp_path)]
    written = {Path(value(c, "--out")).name for c in ran[:-1]}
    for (
        tier
    ) in verdicts.TIERS:  # every column reads a folder the full profile writes (or a wider rerun of one)
        assert {Path(tier.results).parent.name, Path(tier.fallback or tier.results).parent.name} & written
    quick = commands(monkeypatch, ["--profile", "quick", "--out-root", str(tmp_path)], with_glance=True)
    assert len(quick) == 4 and not any(
        Path(c[0]).name == "verdicts.py" for c in quick
    )  # smoke runs: no verdicts
    failed = commands(monkeypatch, ["--profile", "full", "--skip-synthetic"], code=3, with_glance=True)
    assert not any(Path(c[0]).name == "verdicts.py" for c in failed)  # a failed tier stops the run first


def value(command, flag):
    return command[command.index(flag) + 1]


def test_every_tier_writes_under_out_root_and_caches_under_work_dir(monkeypatch, tmp_path):
    argv = ["--profile", "quick", "--lanes", "1", "--out-root", str(tmp_path / "r"), "--work-dir", "/w"]
    ran = commands(monkeypatch, argv)
    scripts = [Path(c[0]).name for c in ran]
    assert scripts == ["synthetic_tier.py", "sim_tier.py", "sim_tier.py", "bypass_tier.py"]
    outs = [Path(value(c, "--out")) for c in ran]
    assert outs == [tmp_path / "r" / n for n in ("synthetic", "sim_quick", "sim_state_quick", "bypass_quick")]
    assert [value(c, "--profile") for c in ran] == ["quick", "quick", "state_quick", "quick"]
    assert all(value(c, "--work-dir") == "/w" for c in ran[1:])  # the synthetic tier records no dataset
    for command in ran:  # each tier's own parser accepts what it is given, and reads the folders from it
        args = PARSERS[Path(command[0]).name](command[1:])
        assert Path(args.out) == Path(value(command, "--out"))


def test_full_profile_defaults_to_the_committed_results_and_stops_at_a_failing_tier(monkeypatch):
    ran = commands(monkeypatch, ["--profile", "full", "--skip-synthetic"], code=3)
    assert len(ran) == 1  # the pixel tier failed: nothing after it runs
    assert Path(value(ran[0], "--out")) == run_benchmark.HERE / "results" / "sim_full"
    assert "--work-dir" not in ran[0]


def test_the_gates_tiers_run_in_the_full_profile_only(monkeypatch, tmp_path):
    ran = commands(
        monkeypatch, ["--profile", "full", "--skip-synthetic", "--skip-state", "--out-root", str(tmp_path)]
    )
    assert [Path(c[0]).name for c in ran] == ["sim_tier.py", *["bypass_tier.py"] * 6]
    tiers = [bypass_tier.parse_args(c[1:]) for c in ran[1:]]
    tasks = ["bypass", "bypass", "gates", "gates_closed", "gates_hidden_inner", "gates_hidden_outer"]
    assert [t.task for t in tiers] == tasks and all(t.profile == "full" for t in tiers[1:])
    folders = ["gates_full", "gates_closed_probe", "gates_hidden_inner_full", "gates_hidden_outer_full"]
    assert [Path(t.out) for t in tiers[2:]] == [tmp_path / f for f in folders]
    assert [t.runs for t in tiers[2:]] == [None] * 4  # each caches under its own results folder
    # the bypass tier's main rows again on 100 episodes per seed, from the full profile's cached trainings
    assert (tiers[0].runs, tiers[0].eval_episodes) == (None, None)
    wide = tiers[1]
    assert (Path(wide.out), Path(wide.runs)) == (
        tmp_path / "bypass_full_episodes100",
        tmp_path / "bypass_full" / "runs",
    )
    assert wide.eval_episodes == 100 and "diffusion" in wide.rows.split(",")
    quick = commands(monkeypatch, ["--profile", "quick", "--lanes", "1", "--skip-synthetic", "--skip-state"])
    assert [bypass_tier.parse_args(c[1:]).task for c in quick[1:]] == ["bypass"]
    for flag, gone in (("--skip-gates", "gates"), ("--skip-closed", "gates_closed")):
        left = commands(monkeypatch, ["--profile", "full", "--skip-synthetic", "--skip-state", flag])
        assert [bypass_tier.parse_args(c[1:]).task for c in left[1:]] == [t for t in tasks if t != gone]
    left = commands(monkeypatch, ["--profile", "full", "--skip-synthetic", "--skip-state", "--skip-hidden"])
    assert [bypass_tier.parse_args(c[1:]).task for c in left[1:]] == tasks[:4]


@pytest.mark.parametrize(
    "task, folder",
    [(t, f) for t, f, _ in run_benchmark.GATES_TIERS] + [("bypass", "bypass_full_episodes100")],
)
def test_each_gates_tier_runs_at_least_the_rows_and_seeds_of_its_committed_report(monkeypatch, task, folder):
    command = next(
        c for c in commands(monkeypatch, ["--profile", "full"]) if value(c, "--out").endswith(folder)
    )
    profile, rows = bypass_tier.select(bypass_tier.parse_args(command[1:]))
    report = json.loads((run_benchmark.HERE / "results" / folder / "bypass_results.json").read_text())
    assert set(report["rows"]) <= {r.id for r in rows}  # rerunning the command reproduces every committed row
    seeds = {e["seed"] for e in report["evaluations"]}
    assert seeds <= set(profile.seeds) and profile.task == task


def test_pixel_arguments_go_to_the_pixel_tier_only(monkeypatch):
    ran = commands(monkeypatch, ["--lanes", "1", "--skip-synthetic", "--skip-bypass", "--", "--steps", "7"])
    assert value(ran[0], "--steps") == "7" and "--steps" not in ran[1]


def test_quick_profiles_select_their_rows_and_every_row_otherwise():
    _, rows = sim_tier.select(sim_tier.parse_args(["--profile", "quick"]))
    assert [r.id for r in rows] == list(SIM_ROWS["quick"])
    _, rows = bypass_tier.select(bypass_tier.parse_args(["--profile", "quick"]))
    assert [r.id for r in rows] == list(BYPASS_ROWS["quick"])
    _, rows = bypass_tier.select(bypass_tier.parse_args(["--profile", "full"]))
    assert [r.id for r in rows] == list(ROW_IDS)
    profile, rows = bypass_tier.select(bypass_tier.parse_args(["--profile", "full", "--task", "gates"]))
    assert [r.id for r in rows] == list(GATES_ROW_IDS) and profile.task == "gates"
    for task in (
        "gates_hidden_inner",
        "gates_hidden_outer",
    ):  # the closed-loop rows, ACT and diffusion too
        profile, rows = bypass_tier.select(bypass_tier.parse_args(["--profile", "full", "--task", task]))
        assert [r.id for r in rows] == list(HIDDEN_ROW_IDS) and profile.closure_hidden
        assert {"cf", "flow10", "flow2", "mip", "shortcut_ft2", "act", "diffusion"} <= set(HIDDEN_ROW_IDS)
    quick = synthetic_tier.PROFILES["quick"]
    assert synthetic_tier.select_rows(quick, None) == list(synthetic_tier.CORE_ROWS)
    every = [row.id for row in synthetic_tier.TIER_ROWS]
    assert synthetic_tier.select_rows(synthetic_tier.PROFILES["full"], None) == every
    assert synthetic_tier.select_rows(quick, "cf, mip") == ["cf", "mip"]
    for quick in (
        SIM_ROWS["quick"],
        BYPASS_ROWS["quick"],
        synthetic_tier.CORE_ROWS,
    ):  # a smoke run of cf, flow and the shortcut
        assert {"cf", "flow10", "flow2", "shortcut2"} <= set(quick)


def test_bypass_tier_names_an_unknown_row_and_the_known_ones():
    with pytest.raises(SystemExit, match=r"unknown row 'flow3'; choose from .*'flow10'"):
        bypass_tier.select(bypass_tier.parse_args(["--rows", "cf, flow3"]))
    with pytest.raises(KeyError, match="unknown row 'flow3'"):  # a library caller gets a KeyError
        bypass_tier.tier_row("flow3")
    _, rows = bypass_tier.select(bypass_tier.parse_args(["--rows", "cf_release"]))  # a MetaWorld row runs too
    assert [r.id for r in rows] == ["cf_release"]


class FakeTier:
    """A stand-in for ``subprocess.Popen`` of a tier: writes a line to its log, then exits with ``code``."""

    instances: ClassVar[list] = []
    code = 0
    both_running: threading.Barrier | None = None
    release = threading.Event()  # set: ``wait`` returns at once; else it blocks until terminated

    def __init__(self, command, stdout, stderr, env):
        self.command, self.log, self.env, self.terminated = command[1:], stdout.name, env, False
        FakeTier.instances.append(self)
        stdout.write(f"the output of {Path(command[1]).name}\n")

    def wait(self, timeout=None):
        if FakeTier.both_running is not None and len(FakeTier.instances) <= 2:
            FakeTier.both_running.wait()
        while not (FakeTier.release.is_set() or self.terminated):
            time.sleep(0.01)
        return -15 if self.terminated else FakeTier.code

    def terminate(self):
        self.terminated = True


@pytest.fixture
def fake_tiers(monkeypatch):
    monkeypatch.setattr(run_benchmark.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(run_benchmark.subprocess, "Popen", FakeTier)
    FakeTier.instances, FakeTier.code, FakeTier.both_running = [], 0, None
    FakeTier.release.set()
    return FakeTier


def test_the_quick_profile_runs_its_tiers_in_two_lanes_each_on_its_share_of_the_threads(
    fake_tiers, tmp_path, monkeypatch
):
    fake_tiers.both_running = threading.Barrier(
        2, timeout=10
    )  # the first two tiers must run at the same time
    assert run_benchmark.main(["--profile", "quick", "--out-root", str(tmp_path), "--", "--steps", "9"]) == 0
    folders = [Path(value(t.command, "--out")).name for t in fake_tiers.instances]
    assert sorted(folders) == ["bypass_quick", "sim_quick", "sim_state_quick", "synthetic"]
    assert set(folders[:2]) == {"sim_state_quick", "sim_quick"}  # the two longest first
    for tier in fake_tiers.instances:
        script = Path(tier.command[0]).name
        args = PARSERS[script](tier.command[1:])  # each tier's own parser takes the extra flags
        assert tier.env["OMP_NUM_THREADS"] == "1"
        assert ("--threads" in tier.command) == (script != "synthetic_tier.py")  # synthetic: its own default
        assert args.threads == 1
        assert ("--no-latency" in tier.command) == (script == "sim_tier.py")  # no timing beside another lane
        assert Path(tier.log) == Path(value(tier.command, "--out")) / "run.log"
        assert Path(tier.log).read_text().splitlines()[1].startswith("the output of")  # after the header
    sequential = commands(monkeypatch, ["--profile", "quick", "--lanes", "1", "--out-root", str(tmp_path)])
    assert not any("--threads" in c or "--no-latency" in c for c in sequential)  # each tier's own defaults


def test_threads_given_after_the_dashes_are_kept_in_a_lane(fake_tiers, tmp_path):
    argv = [
        "--skip-synthetic",
        "--skip-state",
        "--skip-bypass",
        "--out-root",
        str(tmp_path),
        "--",
        "--threads",
        "2",
    ]
    assert run_benchmark.main(argv) == 0
    (tier,) = fake_tiers.instances
    assert sim_tier.parse_args(tier.command[1:]).threads == 2


def test_a_failing_tier_stops_the_lanes_and_shows_its_log(fake_tiers, tmp_path, capsys):
    fake_tiers.code = 5
    argv = ["--profile", "full", "--lanes", "2", "--skip-synthetic", "--out-root", str(tmp_path)]
    assert run_benchmark.main(argv) == 5
    assert 1 <= len(fake_tiers.instances) <= 2  # at most the two lanes' first tiers of seven; no verdicts
    assert "the output of" in capsys.readouterr().out  # the end of the failed tier's log
    with pytest.raises(SystemExit):
        run_benchmark.main(["--lanes", "0"])


def test_a_lane_that_raises_fails_the_run(fake_tiers, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("no such interpreter")

    monkeypatch.setattr(run_benchmark.subprocess, "Popen", broken)
    with pytest.raises(OSError, match="no such interpreter"):
        run_benchmark.main(["--profile", "quick", "--out-root", str(tmp_path)])


def test_an_interrupt_terminates_the_running_tiers(fake_tiers, tmp_path):
    fake_tiers.release.clear()  # the tiers run until terminated
    threading.Timer(0.5, _thread.interrupt_main).start()
    with pytest.raises(KeyboardInterrupt):
        run_benchmark.main(["--profile", "quick", "--out-root", str(tmp_path)])
    assert len(fake_tiers.instances) == 2 and all(t.terminated for t in fake_tiers.instances)
