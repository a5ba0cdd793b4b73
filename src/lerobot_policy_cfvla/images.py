"""The one image resize shared by the lite backbone and the dataset recorders.

Recorders that store smaller frames use it too, so that training on pre-resized frames and evaluating on
full-size env frames see the same pixels.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


def resize_square(images: Tensor, size: int) -> Tensor:
    """Bilinear, antialiased resize of (B, C, H, W) float images to (B, C, size, size); no-op if already so."""
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def resize_uint8_hwc(image: np.ndarray, size: int) -> np.ndarray:
    """``resize_square`` for one (H, W, C) uint8 frame, as stored in a LeRobotDataset (rounded back to uint8)."""
    chw = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
    out = resize_square(chw, size)[0].permute(1, 2, 0).mul(255.0).round().clamp(0, 255)
    return out.to(torch.uint8).numpy()
