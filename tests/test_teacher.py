"""The shortcut teacher's statistics check: read from a local directory or the hub, a missing statistic refused."""

from pathlib import Path

import httpx
import huggingface_hub
import pytest
from helpers import tiny_config, tiny_stats
from safetensors.torch import load_file, save_file

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.processor_cfvla import make_cfvla_pre_post_processors
from lerobot_policy_cfvla.teacher import check_statistics, saved_normaliser

REPO = "someone/flow-teacher"


@pytest.fixture
def teacher_dir(tmp_path) -> Path:
    """A method=flow checkpoint saved with its processors (tiny_stats), as lerobot-train saves one."""
    config = tiny_config(method="flow")
    pre, _ = make_cfvla_pre_post_processors(config, tiny_stats())
    CFVLAPolicy(config).save_pretrained(tmp_path / "teacher")
    pre.save_pretrained(tmp_path / "teacher")
    return tmp_path / "teacher"


@pytest.fixture
def hub(teacher_dir, monkeypatch):
    """Serve ``teacher_dir`` as the hub repo ``REPO`` (this machine has no hub), any other id unreachable."""

    response = httpx.Response(404, request=httpx.Request("GET", "https://huggingface.co"))

    def download(repo_id, filename, revision=None, **_):
        if repo_id != REPO:
            raise huggingface_hub.errors.RepositoryNotFoundError(f"no repo {repo_id}", response=response)
        if not (teacher_dir / filename).is_file():
            raise huggingface_hub.errors.RemoteEntryNotFoundError(f"no {filename}", response=response)
        return str(teacher_dir / filename)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", download)


def shifted_stats() -> dict:
    stats = tiny_stats()
    stats["action"] = {**stats["action"], "mean": stats["action"]["mean"] + 0.5}
    return stats


def test_statistics_are_compared_for_a_hub_teacher_too(teacher_dir, hub):
    student = tiny_config(method="shortcut", shortcut_teacher_path=REPO)
    assert saved_normaliser(REPO) == saved_normaliser(teacher_dir)
    check_statistics(student, tiny_stats(), REPO)  # the same dataset: accepted
    with pytest.raises(ValueError, match=r"action\.mean differs"):
        check_statistics(student, shifted_stats(), REPO)  # before: only a warning for a hub id


def test_a_statistic_the_teacher_lacks_is_refused(teacher_dir):
    file = saved_normaliser(teacher_dir)
    state = load_file(str(file))
    del state["action.std"]  # its normaliser would pass actions through unscaled
    save_file(state, str(file))
    student = tiny_config(method="shortcut", shortcut_teacher_path=str(teacher_dir))
    with pytest.raises(ValueError, match=r"action\.std is missing from the teacher's statistics"):
        check_statistics(student, tiny_stats(), teacher_dir)


def test_a_teacher_saved_without_processors_is_warned_about_not_refused(teacher_dir, hub, caplog):
    for processor_file in teacher_dir.glob("policy_*processor*"):
        processor_file.unlink()
    student = tiny_config(method="shortcut", shortcut_teacher_path=REPO)
    assert saved_normaliser(REPO) is None and saved_normaliser(teacher_dir) is None
    check_statistics(student, shifted_stats(), REPO)
    assert "could not compare" in caplog.text and "saved without its processors" in caplog.text


def test_an_unreachable_hub_teacher_is_an_error_naming_the_download(hub):
    from lerobot_policy_cfvla.backbones.pi05_checkpoint import CheckpointUnreachableError

    with pytest.raises(CheckpointUnreachableError, match=r"hub download failed.*RepositoryNotFoundError"):
        saved_normaliser("someone/elsewhere")


def test_a_hub_teacher_cached_as_having_no_processors_is_warned_about_offline(
    teacher_dir, monkeypatch, caplog
):
    from huggingface_hub.errors import LocalEntryNotFoundError

    def offline(repo_id, filename, revision=None, **_):
        raise LocalEntryNotFoundError(f"{filename} is not in the cache and outgoing traffic is disabled")

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", offline)
    monkeypatch.setattr(  # an earlier online lookup recorded that the repo has no such file
        huggingface_hub, "try_to_load_from_cache", lambda *a, **k: huggingface_hub._CACHED_NO_EXIST
    )
    assert saved_normaliser(REPO) is None
    check_statistics(tiny_config(method="shortcut", shortcut_teacher_path=REPO), shifted_stats(), REPO)
    assert "could not compare" in caplog.text


def test_a_corrupt_preprocessor_file_is_an_error_naming_it(teacher_dir):
    (teacher_dir / "policy_preprocessor.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"policy_preprocessor\.json of the checkpoint .* is unreadable"):
        saved_normaliser(teacher_dir)


def test_a_wrong_teacher_is_named_when_lerobot_train_builds_the_policy_before_its_weights(
    tmp_path, monkeypatch
):
    cf_dir = tmp_path / "cf"
    CFVLAPolicy(tiny_config(method="cf")).save_pretrained(cf_dir)
    student = {"method": "shortcut", "shortcut_targets": "distill"}
    monkeypatch.setattr("sys.argv", ["lerobot-train", "--steps=10"])
    with pytest.raises(
        FileNotFoundError, match=r"shortcut_teacher_path='.*nope' could not be read.*not a local directory"
    ):
        CFVLAPolicy(tiny_config(shortcut_teacher_path=str(tmp_path / "nope"), **student))
    with pytest.raises(
        ValueError, match="trained with method=cf; the distillation teacher must be a method=flow"
    ):
        CFVLAPolicy(tiny_config(shortcut_teacher_path=str(cf_dir), **student))
    monkeypatch.setattr("sys.argv", ["lerobot-eval"])  # evaluating a student needs no teacher
    assert (
        CFVLAPolicy(tiny_config(shortcut_teacher_path=str(tmp_path / "nope"), **student)).config.method
        == "shortcut"
    )
