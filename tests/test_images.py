import numpy as np
import torch

from lerobot_policy_cfvla.images import resize_square, resize_uint8_hwc


def test_resize_square_is_identity_at_size_and_averages_when_shrinking():
    images = torch.rand(2, 3, 16, 16)
    assert resize_square(images, 16) is images
    checker = torch.zeros(1, 1, 64, 64)
    checker[..., ::2, ::2] = 1.0
    checker[..., 1::2, 1::2] = 1.0
    small = resize_square(checker, 8)
    assert small.shape == (1, 1, 8, 8)
    torch.testing.assert_close(small, torch.full_like(small, 0.5), rtol=0, atol=0.02)  # antialiased


def test_uint8_frames_resize_like_float_images_to_half_a_grey_level():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, size=(48, 40, 3), dtype=np.uint8)
    stored = resize_uint8_hwc(frame, 24)
    assert stored.shape == (24, 24, 3) and stored.dtype == np.uint8
    as_float = torch.from_numpy(frame).permute(2, 0, 1)[None].float() / 255
    expected = resize_square(as_float, 24)[0].permute(1, 2, 0).numpy()
    assert np.abs(stored / 255 - expected).max() <= 0.5 / 255 + 1e-6
