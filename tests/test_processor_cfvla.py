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


def test_a_task_longer_than_the_tokenizer_keeps_is_cut_with_one_warning(caplog):
    import logging

    from lerobot_policy_cfvla import CFVLAConfig

    libero = "put both the alphabet soup and the cream cheese box in the basket and put the bowl on the plate"
    assert len(libero.encode()) > 48 and CFVLAConfig(device="cpu").lite_max_task_tokens >= len(
        libero.encode()
    )
    step = ByteTaskTokenizerStep(max_length=8)
    with caplog.at_level(logging.WARNING, logger="lerobot_policy_cfvla"):
        _ids, mask = step.tokenize(["pick up the cup", "open the drawer"])
        step.tokenize(["pick up the cup"])
    assert mask.sum(1).tolist() == [8, 8]
    assert caplog.text.count("lite_max_task_tokens") == 1 and "15 UTF-8 bytes" in caplog.text


def test_a_dataset_with_only_the_environment_state_is_accepted_and_it_is_normalised():
    import numpy as np
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_policy_cfvla import CFVLAPolicy

    inputs = {"observation.environment_state": PolicyFeature(FeatureType.ENV, (5,))}
    config = tiny_config(input_features=inputs)
    stats = {
        "observation.environment_state": {
            "mean": np.full(5, 2.0, np.float32),
            "std": np.full(5, 4.0, np.float32),
        },
        "action": tiny_stats()["action"],
    }
    pre, _ = make_cfvla_pre_post_processors(config, stats)
    raw = {"observation.environment_state": torch.full((3, 5), 6.0), "task": [TASK] * 3}
    out = pre(raw)
    torch.testing.assert_close(out["observation.environment_state"], torch.ones(3, 5))  # (6 - 2) / 4
    policy = CFVLAPolicy(config).eval()
    assert policy.predict_action_chunk(out).shape == (3, config.chunk_size, 2)
    with pytest.raises(ValueError, match="environment_state"):
        make_cfvla_pre_post_processors(config, {"action": tiny_stats()["action"]})
