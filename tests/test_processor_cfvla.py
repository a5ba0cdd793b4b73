import pytest
import torch
from helpers import TASK, raw_batch, tiny_config, tiny_stats
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from lerobot_policy_cfvla import make_cfvla_pre_post_processors
from lerobot_policy_cfvla.processor_cfvla import ByteTaskTokenizerStep


def test_byte_tokenizer_roundtrips_utf8_and_pads():
    step = ByteTaskTokenizerStep(max_length=12)
    ids, mask = step.tokenize(["héllo", "a"])
    assert ids.shape == (2, 12) and mask.dtype == torch.bool
    assert bytes((ids[0][mask[0]] - 1).tolist()).decode("utf-8") == "héllo"
    assert mask.sum(1).tolist() == [6, 1]
    _long_ids, long_mask = step.tokenize(["x" * 100])
    assert long_mask.all()


def test_preprocessor_tokenizes_normalizes_and_batches():
    config = tiny_config()
    stats = tiny_stats()
    stats["observation.state"]["mean"] = stats["observation.state"]["mean"] + 1.0
    pre, post = make_cfvla_pre_post_processors(config, stats)
    raw = raw_batch(3, with_actions=False)
    out = pre(raw)
    assert out[OBS_LANGUAGE_TOKENS].shape == (3, 16)
    torch.testing.assert_close(out["observation.state"], raw["observation.state"] - 1.0)
    torch.testing.assert_close(
        out["observation.image"], raw["observation.image"]
    )  # images are not normalised
    action = post(torch.zeros(3, 2))
    torch.testing.assert_close(action, torch.zeros(3, 2))  # action mean 0, std 1


def test_empty_task_is_an_error_unless_a_fallback_is_configured():
    raw = raw_batch(2, with_actions=False)
    raw["task"] = ["", TASK]
    pre, _ = make_cfvla_pre_post_processors(tiny_config(), tiny_stats())
    with pytest.raises(ValueError, match="task_when_missing"):
        pre(raw)
    pre, _ = make_cfvla_pre_post_processors(tiny_config(task_when_missing=TASK), tiny_stats())
    tokens = pre(raw)[OBS_LANGUAGE_TOKENS]
    assert torch.equal(tokens[0], tokens[1])


def test_missing_stats_are_named():
    with pytest.raises(ValueError, match="needs dataset statistics"):
        make_cfvla_pre_post_processors(tiny_config(), None)
    stats = tiny_stats()
    del stats["action"]["std"]
    with pytest.raises(ValueError, match=r"'action' lack \['std'\]"):
        make_cfvla_pre_post_processors(tiny_config(), stats)
    stats = tiny_stats()
    del stats["observation.state"]
    with pytest.raises(ValueError, match=r"observation\.state"):
        make_cfvla_pre_post_processors(tiny_config(), stats)


def test_saved_pipelines_reload_through_lerobot_factory(tmp_path):
    config = tiny_config(task_when_missing=TASK)
    pre, post = make_cfvla_pre_post_processors(config, tiny_stats())
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(config, pretrained_path=str(tmp_path))
    raw = raw_batch(2, with_actions=False)
    raw["task"] = ["", TASK]
    a, b = pre(dict(raw)), pre2(dict(raw))
    for key in ("observation.state", OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
        assert torch.equal(a[key], b[key])
    torch.testing.assert_close(post(torch.ones(2, 2)), post2(torch.ones(2, 2)))
