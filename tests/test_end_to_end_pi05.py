"""lerobot-train / lerobot-eval with backbone=pi05 (tiny sizes) started from a pi0.5 checkpoint, offline.

The pi0.5 checkpoint is written by LeRobot's own PI05Policy, the PaliGemma-style tokenizer is trained here, the
dataset is a LeRobotDataset written here; lerobot-eval runs one PushT episode.
"""

from __future__ import annotations

import json
import re
import shutil

import pytest
from helpers import (
    eval_pusht_episode,
    resume_training,
    train_from_tiny_pi05,
    trained_steps,
)
from safetensors.torch import load_file

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def pi05_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e_pi05")
    first, out_dir, pi05 = train_from_tiny_pi05(work)
    pi05_state = load_file(str(pi05 / "model.safetensors"))
    shutil.rmtree(pi05)  # resume and eval must not need the pi0.5 checkpoint any more
    resumed = resume_training(out_dir, from_step=2, steps=4, cwd=work)
    return work, out_dir, first, resumed, pi05_state, pi05


def test_train_from_a_pi05_checkpoint_checkpoints_and_resumes_across_the_phase_switch(pi05_run):
    _, out_dir, first, resumed, pi05_state, pi05 = pi05_run
    assert "is a pi0.5 checkpoint: initialising a fresh CF-VLA policy" in first
    assert "Parameters the method adds, initialised here (not in pi0.5): log_var_head.weight (zeros)" in first
    for step, counter in (("000002", 2), ("000004", 4)):
        pretrained = out_dir / "checkpoints" / step / "pretrained_model"
        assert trained_steps(pretrained) == counter
        config = json.loads((pretrained / "config.json").read_text())
        assert (config["type"], config["backbone"], config["pi05_weights"]) == ("cfvla", "pi05", str(pi05))
        assert config["normalization_mapping"]["ACTION"] == "QUANTILES"
        steps = [
            s["registry_name"]
            for s in json.loads((pretrained / "policy_preprocessor.json").read_text())["steps"]
        ]
        assert "pi05_prepare_state_tokenizer_processor_step" in steps and "cfvla_pi05_tokenizer" in steps
    # Phase I for steps 0..2, Phase II from step 3 (phase1_steps=3), split across the resume.
    assert "loss_endpoint" in first and "loss_fine" not in first
    assert "loss_fine" in resumed and "loss_kl" in resumed
    assert re.search(r"Phase I warm-up done after 3 steps", resumed)
    # the first checkpoint started from pi0.5: parameters the 2 optimizer steps cannot have moved far
    saved = load_file(str(out_dir / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors"))
    key = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    drift = (saved[key.replace("model.", "model.backbone.pi05.", 1)] - pi05_state[key]).abs().max()
    assert drift < 1e-2  # lr 3e-4 x 2 steps; a random init would differ by ~1


def test_pi05_checkpoint_runs_in_lerobot_eval_on_pusht(pi05_run):
    work, out_dir, *_ = pi05_run
    eval_pusht_episode(out_dir / "checkpoints" / "000004" / "pretrained_model", work / "eval", work)


def test_pi05_checkpoint_runs_in_lerobot_eval_with_an_int8_prefix(pi05_run):
    work, out_dir, *_ = pi05_run
    overall = eval_pusht_episode(
        out_dir / "checkpoints" / "000004" / "pretrained_model",
        work / "eval_int8",
        work,
        episode_length=40,
        extra=("--policy.pi05_int8_prefix=true",),
    )
    converted = re.search(r"pi05_int8_prefix: (\d+) prefix linear layers now compute in int8", overall["log"])
    assert converted and int(converted.group(1)) > 0
