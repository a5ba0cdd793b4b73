"""The tier's lerobot-train runner: which leftover output folders resume, and the losses of a resumed log."""

import json
import sys
from pathlib import Path

import pytest

from benchmarks.sim.rows import SIM_ROWS_BY_ID
from benchmarks.sim.train import (
    RESUME_MARK,
    checkpoint_dir,
    logged_losses,
    resumable_step,
    run_training,
    saved_step,
)

STEPS = 6000


def command(out_dir: Path, *extra: str) -> list[str]:
    return [
        "lerobot-train",
        f"--output_dir={out_dir}",
        f"--steps={STEPS}",
        "--seed=0",
        "--log_freq=600",
        *extra,
    ]


def fake_checkpoint(
    out_dir: Path, step: int, steps: int = STEPS, seed: int = 0, saved_dir: Path | None = None
):
    """A ``checkpoints/last`` as lerobot-train leaves it after saving ``step`` (configs only, no weights)."""
    saved = out_dir / "checkpoints" / f"{step:06d}"
    (saved / "pretrained_model").mkdir(parents=True)
    (saved / "training_state").mkdir()
    (saved / "pretrained_model" / "config.json").write_text("{}")
    config = {"steps": steps, "seed": seed, "output_dir": str(saved_dir or out_dir)}
    (saved / "pretrained_model" / "train_config.json").write_text(json.dumps(config))
    (saved / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    last = out_dir / "checkpoints" / "last"
    if last.is_symlink():
        last.unlink()
    last.symlink_to(saved.name)
    return saved / "pretrained_model"


def test_an_interrupted_run_of_the_same_command_resumes_from_its_last_checkpoint(tmp_path):
    run = tmp_path / "run"
    assert saved_step(fake_checkpoint(run, 1000)) == 1000
    assert resumable_step(run, command(run)) == 1000
    assert checkpoint_dir(run).resolve().parent.name == "001000"


def test_other_settings_a_moved_folder_a_fine_tuning_or_damaged_state_do_not_resume(tmp_path):
    fake_checkpoint(tmp_path / "seed1", 1000, seed=1)
    assert resumable_step(tmp_path / "seed1", command(tmp_path / "seed1")) is None
    fake_checkpoint(tmp_path / "longer", 1000, steps=8000)
    assert resumable_step(tmp_path / "longer", command(tmp_path / "longer")) is None
    # copied from elsewhere: lerobot-train would write to the folder its config names
    fake_checkpoint(tmp_path / "copy", 1000, saved_dir=tmp_path / "original")
    assert resumable_step(tmp_path / "copy", command(tmp_path / "copy")) is None
    fake_checkpoint(tmp_path / "ft", 500)
    assert resumable_step(tmp_path / "ft", command(tmp_path / "ft", "--policy.path=/base")) is None
    for damage in ("", "{", '{"step": "1000"}'):
        run = tmp_path / f"damaged{len(damage)}"
        fake_checkpoint(run, 1000)
        (run / "checkpoints" / "001000" / "training_state" / "training_step.json").write_text(damage)
        assert resumable_step(run, command(run)) is None and saved_step(checkpoint_dir(run)) is None
    assert resumable_step(tmp_path / "missing", command(tmp_path / "missing")) is None


def test_a_finished_run_whose_record_was_lost_is_not_trained_again(tmp_path):
    run = tmp_path / "done"
    fake_checkpoint(run, STEPS)
    run.with_name("done.log").write_text("step:600 smpl:19K loss:0.810\nstep:6K smpl:192K loss:0.260\n")
    assert resumable_step(run, command(run)) == STEPS
    record = run_training(SIM_ROWS_BY_ID["flow10"], None, tmp_path, run, 0, command=command(run))
    assert record["resumed_from_step"] == STEPS and record["train_seconds"] < 1.0
    assert record["logged_losses"] == [("600", 0.81), ("6K", 0.26)]
    assert record["checkpoint"] == str(checkpoint_dir(run))


def test_a_run_that_stops_short_of_its_steps_is_an_error(tmp_path):
    run = tmp_path / "short"
    fake = [
        sys.executable,
        "-c",
        "print('step:600 loss:0.8')",
        f"--output_dir={run}",
    ]  # exits 0, saves nothing
    fake += [f"--steps={STEPS}", "--seed=0", "--log_freq=600"]
    with pytest.raises(RuntimeError, match="stopped before step 6000"):
        run_training(SIM_ROWS_BY_ID["flow10"], None, tmp_path, run, 0, command=fake)


def test_a_resumed_log_keeps_the_losses_up_to_its_checkpoint_then_the_resumed_runs():
    # the killed run logged 600, 1200 ("1K") and 1800 ("2K"), then resumed from its checkpoint at 1200
    log = (
        "step:600 smpl:19K loss:0.810\nstep:1K smpl:38K loss:0.487\nstep:2K smpl:58K loss:0.405\n"
        f"{RESUME_MARK}1200: lerobot-train --resume=true\n"
        "step:2K smpl:58K loss:0.401\nstep:2K smpl:77K loss:0.370\n"
    )
    cmd = command(Path("x"))
    assert logged_losses(log, cmd) == [("600", 0.81), ("1K", 0.487), ("2K", 0.401), ("2K", 0.37)]
    assert logged_losses(log.split(RESUME_MARK)[0], cmd) == [("600", 0.81), ("1K", 0.487), ("2K", 0.405)]
    # killed again after a checkpoint at 2400, before logging it, and resumed once more
    twice = log + f"{RESUME_MARK}2400: lerobot-train --resume=true\nstep:3K smpl:96K loss:0.337\n"
    assert [s for s, _ in logged_losses(twice, cmd)] == ["600", "1K", "2K", "2K", "3K"]
