"""The tier's lerobot-train runner: which leftover output folders resume, and the losses of a resumed log."""

import json
from pathlib import Path

from benchmarks.sim.train import RESUME_MARK, checkpoint_dir, logged_losses, resumable_step, saved_step

COMMAND = ["lerobot-train", "--steps=6000", "--seed=0", "--log_freq=600"]


def fake_checkpoint(out_dir: Path, step: int, steps: int = 6000, seed: int = 0) -> Path:
    """A ``checkpoints/last`` as lerobot-train leaves it after saving ``step`` (configs only, no weights)."""
    saved = out_dir / "checkpoints" / f"{step:06d}"
    (saved / "pretrained_model").mkdir(parents=True)
    (saved / "training_state").mkdir()
    (saved / "pretrained_model" / "config.json").write_text("{}")
    (saved / "pretrained_model" / "train_config.json").write_text(json.dumps({"steps": steps, "seed": seed}))
    (saved / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    (out_dir / "checkpoints" / "last").symlink_to(saved.name)
    return saved / "pretrained_model"


def test_an_interrupted_run_of_the_same_command_resumes_from_its_last_checkpoint(tmp_path):
    assert saved_step(fake_checkpoint(tmp_path / "run", 1000)) == 1000
    assert resumable_step(tmp_path / "run", COMMAND) == 1000
    assert checkpoint_dir(tmp_path / "run").resolve().parent.name == "001000"


def test_a_finished_other_or_stateless_run_does_not_resume(tmp_path):
    fake_checkpoint(tmp_path / "done", 6000)
    assert resumable_step(tmp_path / "done", COMMAND) is None  # nothing left to train
    fake_checkpoint(tmp_path / "seed1", 1000, seed=1)
    assert resumable_step(tmp_path / "seed1", COMMAND) is None
    fake_checkpoint(tmp_path / "longer", 1000, steps=8000)
    assert resumable_step(tmp_path / "longer", COMMAND) is None
    fake_checkpoint(tmp_path / "stateless", 1000)
    (tmp_path / "stateless" / "checkpoints" / "001000" / "training_state" / "training_step.json").unlink()
    assert resumable_step(tmp_path / "stateless", COMMAND) is None
    assert saved_step(checkpoint_dir(tmp_path / "stateless")) is None
    assert resumable_step(tmp_path / "missing", COMMAND) is None


def test_a_resumed_log_keeps_the_losses_up_to_its_checkpoint_then_the_resumed_runs():
    # the killed run logged 600, 1200 ("1K") and 1800 ("2K"), then resumed from its checkpoint at 1200
    log = (
        "step:600 smpl:19K loss:0.810\nstep:1K smpl:38K loss:0.487\nstep:2K smpl:58K loss:0.405\n"
        f"{RESUME_MARK}1200: lerobot-train --resume=true\n"
        "step:2K smpl:58K loss:0.401\nstep:2K smpl:77K loss:0.370\n"
    )
    assert logged_losses(log, COMMAND) == [("600", 0.81), ("1K", 0.487), ("2K", 0.401), ("2K", 0.37)]
    assert logged_losses(log.split(RESUME_MARK)[0], COMMAND) == [("600", 0.81), ("1K", 0.487), ("2K", 0.405)]
