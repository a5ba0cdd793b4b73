"""Camera inputs are checked the same way by every backbone: by name, float, channels first."""

import pytest
import torch
from helpers import STATE_DIM, pi05_batch, raw_batch, tiny_config, tiny_pi05_config
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.backbones.base import camera_images

TWO_CAMERAS = {
    "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
    "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
}


def _two_camera_batch(batch):
    image = batch.pop("observation.image")
    return {**batch, "observation.images.front": image, "observation.images.wrist": image.flip(-1)}


@pytest.mark.parametrize("make_config", [tiny_config, tiny_pi05_config], ids=["lite", "pi05"])
def test_a_missing_camera_is_named_with_the_trained_ones_never_shifted(make_config):
    torch.manual_seed(0)
    policy = CFVLAPolicy(make_config(input_features=dict(TWO_CAMERAS))).eval()
    pi05 = make_config is tiny_pi05_config
    batch = _two_camera_batch(pi05_batch(2, with_actions=False) if pi05 else _lite_batch())
    assert policy.predict_action_chunk(batch).shape[0] == 2
    del batch["observation.images.front"]  # a one-camera env under a two-camera checkpoint
    with pytest.raises(
        ValueError, match=r"lacks the camera\(s\) \['observation.images.front'\].*trained with"
    ):
        policy.predict_action_chunk(batch)


def _lite_batch():
    from lerobot_policy_cfvla.processor_cfvla import ByteTaskTokenizerStep

    raw = raw_batch(2, with_actions=False)
    ids, mask = ByteTaskTokenizerStep(max_length=16).tokenize(raw["task"])
    return {
        "observation.image": raw["observation.image"],
        "observation.state": raw["observation.state"],
        "observation.language.tokens": ids,
        "observation.language.attention_mask": mask,
    }


def test_uint8_and_channels_last_images_are_refused_with_the_conversion():
    keys = ["observation.images.front"]
    image = torch.rand(2, 3, 16, 16)
    assert camera_images({keys[0]: image}, keys)[keys[0]] is image
    with pytest.raises(TypeError, match=r"torch.uint8.*image.float\(\) / 255"):
        camera_images({keys[0]: (image * 255).to(torch.uint8)}, keys)
    with pytest.raises(ValueError, match=r"channels last.*permute\(0, 3, 1, 2\)"):
        camera_images({keys[0]: image.permute(0, 2, 3, 1)}, keys)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\) tensor"):
        camera_images({keys[0]: image[0]}, keys)
    assert camera_images({}, keys, optional=tuple(keys)) == {}
