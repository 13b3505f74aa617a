"""The one image rule of the models: uint8 RGB → float frames, resized bilinearly with antialiasing.

The policy processor (GFM and VLM inputs), the GFM pretraining clips, the feature cache and the
budget calibration all resize through `resize_frames`, so a model sees at inference exactly the
pixels it was trained and calibrated on.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def rgb_to_float(rgb: np.ndarray | torch.Tensor) -> torch.Tensor:
    """`rgb: uint8 [..., H, W, 3]` (numpy or torch) → `float [..., 3, H, W] in [0, 1]`."""
    if isinstance(rgb, np.ndarray):
        rgb = torch.from_numpy(np.ascontiguousarray(rgb))
    return rgb.movedim(-1, -3).float().div_(255.0)


def resize_frames(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """`images: float [..., 3, H, W] in [0, 1]` → `float [..., 3, h, w] in [0, 1]` at `size` (h, w):
    bilinear, antialiased, `align_corners=False`; returned as given when already that size."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:])
    out = F.interpolate(flat, size=tuple(size), mode="bilinear", antialias=True, align_corners=False).clamp_(0, 1)
    return out.reshape(*lead, *out.shape[-3:])


def gfm_frames(rgb: np.ndarray | torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """`rgb: uint8 [..., H, W, 3]` → `float [..., 3, h, w] in [0, 1]` at `size` (h, w) (`resize_frames`)."""
    return resize_frames(rgb_to_float(rgb), size)
