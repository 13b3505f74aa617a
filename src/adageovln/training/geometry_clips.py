"""Clips of rendered frames with depth and cameras, for geometry pretraining.

A clip is `clip_frames` frames of one trajectory (with geometry: see `Trajectories.has_geometry`),
taken every `stride` frames; sample i of the dataset starts at the i-th frame over all
trajectories, and its stride is drawn in [1, max_stride] from (seed, position), so the data a step
reads depends only on its position (exact resume, identical across process counts).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from adageovln.data.trajectories import Trajectories
from adageovln.geometry.frames import gfm_frames


@dataclass
class Clip:
    """`images float [S, 3, H, W] in [0, 1]`, `depth float [S, H, W]` metres (0 = invalid),
    `extrinsics float [S, 3, 4]` camera-from-world (OpenCV), `intrinsics float [S, 3, 3]` (pixels of H × W)."""

    images: torch.Tensor
    depth: torch.Tensor
    extrinsics: torch.Tensor
    intrinsics: torch.Tensor


def position_random(seed: int, position: int, salt: str = "") -> float:
    """A uniform number in [0, 1) that depends only on (seed, position, salt)."""
    digest = hashlib.blake2b(f"{seed}:{position}:{salt}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2**64


def resize_clip(images: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]):
    """uint8 [S, H, W, 3], float [S, H, W], [S, 3, 3] → tensors at `size` (h, w): images by the
    models' rule (`gfm_frames`), depth nearest (no mixed depths at edges), intrinsics scaled."""
    h, w = images.shape[1:3]
    img = gfm_frames(images, size)
    dep = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
    k = torch.from_numpy(np.asarray(intrinsics, dtype=np.float64)).clone()
    if (h, w) != tuple(size):
        dep = F.interpolate(dep[:, None], size=size, mode="nearest-exact")[:, 0]
        k[:, 0, :] *= size[1] / w
        k[:, 1, :] *= size[0] / h
    return img, dep, k.float()


class GeometryClips:
    """Clips over the trajectories of a root that carry depth and cameras."""

    def __init__(self, root, image_size: tuple[int, int], clip_frames: int = 4, max_stride: int = 3, seed: int = 0) -> None:
        self.trajectories = Trajectories(root)
        self.image_size = tuple(image_size)
        self.clip_frames = clip_frames
        self.max_stride = max_stride
        self.seed = seed
        self.keys = [i for i in range(len(self.trajectories)) if self.trajectories.has_geometry(i)]
        if not self.keys:
            raise ValueError(f"{root}: no trajectory has depth and camera.json; collect with geometry (with_geometry=True)")
        self.frames = [self.trajectories.entry(i).num_frames for i in self.keys]
        self.starts = np.cumsum([0, *self.frames])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def frame_indices(self, index: int, position: int) -> tuple[int, list[int]]:
        """(trajectory key, frame indices) of sample `index` read at global `position`."""
        j = int(np.searchsorted(self.starts, index, side="right") - 1)
        n = self.frames[j]
        stride = 1 + int(position_random(self.seed, position, "stride") * self.max_stride)
        span = (self.clip_frames - 1) * stride
        if span >= n:
            stride = max(1, (n - 1) // max(1, self.clip_frames - 1))
            span = (self.clip_frames - 1) * stride
        start = min(index - int(self.starts[j]), max(0, n - 1 - span))
        frames = [min(n - 1, start + k * stride) for k in range(self.clip_frames)]
        return self.keys[j], frames

    def clip(self, index: int, position: int) -> Clip:
        key, frames = self.frame_indices(index, position)
        t = self.trajectories
        rgb = np.stack(t.rgb(key, frames))
        depth = np.stack(t.depth(key, frames))
        cams = t.cameras(key)
        images, depth_t, k = resize_clip(rgb, depth, cams.intrinsics[frames], self.image_size)
        return Clip(images, depth_t, torch.from_numpy(cams.extrinsics[frames]).float(), k)

    def batch(self, indices: list[int], positions: list[int]) -> Clip:
        """Clips stacked along a batch axis: images [B, S, 3, H, W], depth [B, S, H, W], ..."""
        clips = [self.clip(i, p) for i, p in zip(indices, positions)]
        return Clip(*(torch.stack([getattr(c, f) for c in clips]) for f in ("images", "depth", "extrinsics", "intrinsics")))
