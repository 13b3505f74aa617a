"""Budget calibration of a VGGT (paper eq. 9): its frames streamed through `GeometryStream` with
the full cache, the cosines measured by `adageovln.memory.calibration`.

Frames come as uint8 RGB `[H, W, 3]`, one iterable per sequence (a folder of images:
`image_sequences` + `load_rgb`; the built-in world's oracle rollouts:
`adageovln.envs.world.oracle.oracle_frames`), and are resized by the models' rule (`gfm_frames`),
as the policy processor resizes the GFM input.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from adageovln.geometry.frames import gfm_frames
from adageovln.geometry.model import VGGT
from adageovln.geometry.stream import GeometryStream
from adageovln.memory.budgets import GHOST_TEMPERATURE, BudgetProfile
from adageovln.memory.calibration import LayerCosines, calibrate_profile

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def calibrate_gfm(model: VGGT, sequences: Iterable[Iterable[np.ndarray]], size: tuple[int, int], name: str,
                  cosine: str = "per_channel", max_frames: int | None = 60, temperature: float = GHOST_TEMPERATURE,
                  source: str = "") -> tuple[BudgetProfile, LayerCosines]:
    """Stream each sequence of uint8 frames `[H, W, 3]`, resized to `size` (h, w), through `model`
    (at most `max_frames` each) and turn its global blocks' cosines into a `BudgetProfile`."""
    frames = ((gfm_frames(rgb, size) for rgb in sequence) for sequence in sequences)
    return calibrate_profile(model.aggregator.global_blocks, lambda: GeometryStream(model, depths=(), heads=()), frames,
                             name, cosine, max_frames, temperature, source)


def image_sequences(root: str | Path) -> list[list[Path]]:
    """Calibration sequences from a folder: its images (sorted by name) form one sequence, or each
    sub-folder's images form one."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"calibration images: {root} is not a folder")

    def images(folder: Path) -> list[Path]:
        return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    sequences = [images(root)] if images(root) else [images(d) for d in sorted(root.iterdir()) if d.is_dir()]
    sequences = [s for s in sequences if s]
    if not sequences:
        raise FileNotFoundError(f"calibration images: no {IMAGE_SUFFIXES} files in {root} or its sub-folders")
    return sequences


def load_rgb(paths: Iterable[Path]) -> Iterator[np.ndarray]:
    """The images of one sequence from `image_sequences` as uint8 `[H, W, 3]`, lazily."""
    try:
        from PIL import Image
    except ImportError as exc:  # Pillow is in the `world` extra
        raise ImportError("reading calibration images needs Pillow: pip install -e '.[world]'") from exc
    for path in paths:
        with Image.open(path) as image:
            yield np.asarray(image.convert("RGB"))


