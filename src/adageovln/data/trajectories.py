"""Training trajectories on disk (the `annotations.json` layout, see `adageovln.data.annotations`).

`TrajectoryWriter` appends trajectories (frames, optional depth and cameras) and keeps
`annotations.json` current, so an interrupted collection resumes where it stopped; `Trajectories`
reads a root: annotations, RGB frames, and, where present, depth and camera parameters.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adageovln.data.annotations import Annotation, frame_paths, read_annotations, write_annotations
from adageovln.errors import ConfigError, DatasetError, DatasetNotFound

CAMERA_FILE = "camera.json"
DEPTH_UNIT = 0.001  # metres per uint16 step of the depth PNGs
VIDEO_DIR = "images"


def _pil():
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover - Pillow is in the world extra
        raise ImportError("reading trajectory frames needs Pillow: pip install 'adageovln[world]'") from exc
    return Image


def read_rgb(path: str | Path) -> np.ndarray:
    """uint8 [H, W, 3] of an image file."""
    with _pil().open(path) as image:
        return np.array(image.convert("RGB"))


def read_depth(path: str | Path) -> np.ndarray:
    """float32 [H, W] metres of a uint16 millimetre PNG (0 = invalid)."""
    with _pil().open(path) as image:
        return np.asarray(image, dtype=np.uint16).astype(np.float32) * DEPTH_UNIT


@dataclass
class FrameCameras:
    """Per-frame pinhole intrinsics float64 [T, 3, 3] (pixels) and OpenCV camera-from-world
    extrinsics float64 [T, 3, 4]."""

    intrinsics: np.ndarray
    extrinsics: np.ndarray


class Trajectories:
    """A trajectory dataset root: `entries` (annotations) and per-trajectory frame access."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.entries = read_annotations(self.root)
        self._index = {e.id: i for i, e in enumerate(self.entries)}

    def __len__(self) -> int:
        return len(self.entries)

    def entry(self, key: int | str) -> Annotation:
        return self.entries[self._index[key] if isinstance(key, str) else key]

    def rgb_paths(self, key: int | str) -> list[Path]:
        return frame_paths(self.root, self.entry(key), "rgb")

    def rgb(self, key: int | str, indices: list[int] | None = None) -> list[np.ndarray]:
        """uint8 [H, W, 3] frames (all, or those at `indices`)."""
        paths = self.rgb_paths(key)
        return [read_rgb(paths[i]) for i in (range(len(paths)) if indices is None else indices)]

    def has_geometry(self, key: int | str) -> bool:
        entry = self.entry(key)
        return (self.root / entry.video / CAMERA_FILE).is_file() and (self.root / entry.video / "depth").is_dir()

    def depth(self, key: int | str, indices: list[int] | None = None) -> list[np.ndarray]:
        paths = frame_paths(self.root, self.entry(key), "depth")
        return [read_depth(paths[i]) for i in (range(len(paths)) if indices is None else indices)]

    def cameras(self, key: int | str) -> FrameCameras:
        entry = self.entry(key)
        path = self.root / entry.video / CAMERA_FILE
        if not path.is_file():
            raise DatasetNotFound(f"trajectory {entry.id}: {path} not found (collected without geometry)")
        data = json.loads(path.read_text())
        cams = FrameCameras(np.asarray(data["intrinsics"], dtype=np.float64), np.asarray(data["extrinsics"], dtype=np.float64))
        if cams.intrinsics.shape != (entry.num_frames, 3, 3) or cams.extrinsics.shape != (entry.num_frames, 3, 4):
            raise DatasetError(
                f"{path}: intrinsics {cams.intrinsics.shape} / extrinsics {cams.extrinsics.shape} do not match "
                f"{entry.num_frames} frames ([T, 3, 3] and [T, 3, 4] expected)"
            )
        return cams


class TrajectoryWriter:
    """Writes trajectories under `root` and keeps `annotations.json` current.

    Existing entries are kept (resume): `has(id)` tells which trajectories are already complete.
    A trajectory's files are written into a temporary folder and renamed into place before its
    entry is added, so a kill never leaves a half-written trajectory in the annotations.
    """

    def __init__(self, root: str | Path, image_format: str = "png", flush_every: int = 1) -> None:
        if image_format not in ("png", "jpg"):
            raise ConfigError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.image_format = image_format
        self.flush_every = max(1, flush_every)
        try:
            self.entries = read_annotations(self.root)
        except FileNotFoundError:
            self.entries = []
        self._ids = {e.id for e in self.entries}
        self._pending = 0

    def has(self, trajectory_id: str) -> bool:
        return str(trajectory_id) in self._ids

    def add(
        self,
        trajectory_id: str,
        instructions: list[str],
        actions: list[int],
        rgb: list[np.ndarray],
        depth: list[np.ndarray] | None = None,
        cameras: FrameCameras | None = None,
        extra: dict | None = None,
    ) -> Annotation:
        """Write one trajectory: `actions` with the leading −1, one uint8 [H, W, 3] frame per entry
        of `actions`, optional float metres depth [H, W] per frame and cameras."""
        Image = _pil()
        trajectory_id = str(trajectory_id)
        if self.has(trajectory_id):
            raise DatasetError(f"trajectory {trajectory_id!r} is already in {self.root}")
        if len(rgb) != len(actions):
            raise DatasetError(f"trajectory {trajectory_id}: {len(rgb)} frames for {len(actions)} actions (incl. the leading -1)")
        video = f"{VIDEO_DIR}/{trajectory_id}"
        final = self.root / video
        tmp = self.root / VIDEO_DIR / f".{trajectory_id}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        (tmp / "rgb").mkdir(parents=True)
        width = max(3, len(str(len(rgb) - 1)))
        for i, frame in enumerate(rgb):
            Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).save(tmp / "rgb" / f"{i:0{width}d}.{self.image_format}")
        if depth is not None:
            (tmp / "depth").mkdir()
            for i, d in enumerate(depth):
                mm = np.clip(np.nan_to_num(np.asarray(d, dtype=np.float64) / DEPTH_UNIT, nan=0.0, posinf=0.0), 0, 65535)
                Image.fromarray(mm.astype(np.uint16)).save(tmp / "depth" / f"{i:0{width}d}.png")
        if cameras is not None:
            (tmp / CAMERA_FILE).write_text(json.dumps({"intrinsics": np.asarray(cameras.intrinsics).tolist(),
                                                       "extrinsics": np.asarray(cameras.extrinsics).tolist()}))
        if final.exists():  # a leftover of a killed run whose entry was never written
            shutil.rmtree(final)
        os.replace(tmp, final)
        entry = Annotation(trajectory_id, video, list(instructions), [int(a) for a in actions], dict(extra or {}))
        self.entries.append(entry)
        self._ids.add(trajectory_id)
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()
        return entry

    def discard(self, trajectory_ids) -> None:
        """Drop these trajectories' entries (their frames stay until a new `add` of the id replaces
        them) and rewrite `annotations.json`: a resumed collection then writes them again."""
        gone = {str(t) for t in trajectory_ids}
        self.entries = [e for e in self.entries if e.id not in gone]
        self._ids -= gone
        self.flush()

    def flush(self) -> None:
        write_annotations(self.root, self.entries)
        self._pending = 0
