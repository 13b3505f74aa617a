"""Synthetic trajectories for tests and benchmarks: random frames, depth of a box room and cameras
that move forward and turn, written in the annotations.json layout (no renderer needed)."""

from __future__ import annotations

import math

import numpy as np

from adageovln.data.trajectories import FrameCameras, TrajectoryWriter

INSTRUCTIONS = (
    "Walk past the sofa and stop at the door.",
    "Turn left, go through the hall and wait by the plant.",
    "Go forward to the kitchen table and stop.",
)


def box_depth(position: np.ndarray, heading: float, size: int, hfov: float = math.pi / 2, half: float = 3.0) -> np.ndarray:
    """Metric z-depth float32 [size, size] of a camera at `position` (x, z) with `heading` inside an
    axis-aligned square room of half-width `half` (walls only; camera axes x right, y down, z forward)."""
    f = (size / 2) / math.tan(hfov / 2)
    xs = (np.arange(size) + 0.5 - size / 2) / f
    depth = np.empty((size, size), dtype=np.float32)
    forward = np.array([-math.sin(heading), -math.cos(heading)])
    right = np.array([math.cos(heading), -math.sin(heading)])
    for c, x in enumerate(xs):
        ray = forward + x * right  # z = 1 along forward
        ts = []
        for axis in (0, 1):
            if abs(ray[axis]) > 1e-9:
                for wall in (-half, half):
                    t = (wall - position[axis]) / ray[axis]
                    if t > 0:
                        ts.append(t)
        depth[:, c] = min(ts)
    return depth


def camera_from_world(position: np.ndarray, heading: float, height: float = 1.25) -> np.ndarray:
    """OpenCV camera-from-world [3, 4] of a camera at (x, height, z) looking along `heading` (Y up world)."""
    c, s = math.cos(heading), math.sin(heading)
    cam_to_world_gl = np.eye(4)
    cam_to_world_gl[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    cam_to_world_gl[:3, 3] = [position[0], height, position[1]]
    gl_to_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    return (gl_to_cv @ np.linalg.inv(cam_to_world_gl))[:3]


def write_synthetic(root, num_trajectories: int = 3, frames: int = 6, size: int = 64, seed: int = 0,
                    geometry: bool = True) -> list[str]:
    """Write `num_trajectories` trajectories of `frames` frames (random RGB, box-room depth, cameras)."""
    rng = np.random.default_rng(seed)
    writer = TrajectoryWriter(root, flush_every=100)
    ids = []
    f = (size / 2) / math.tan(math.pi / 4)
    intrinsics = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    for j in range(num_trajectories):
        actions = [int(a) for a in rng.integers(1, 4, size=frames - 1)]
        position, heading = rng.uniform(-1, 1, size=2), float(rng.uniform(-math.pi, math.pi))
        rgb, depth, extr = [], [], []
        for t in range(frames):
            if t:
                a = actions[t - 1]
                if a == 1:
                    position = position + 0.25 * np.array([-math.sin(heading), -math.cos(heading)])
                else:
                    heading += math.radians(15 if a == 2 else -15)
            rgb.append(rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8))
            depth.append(box_depth(position, heading, size))
            extr.append(camera_from_world(position, heading))
        tid = f"synthetic_{seed}_{j:03d}"
        cams = FrameCameras(np.tile(intrinsics, (frames, 1, 1)), np.stack(extr)) if geometry else None
        writer.add(tid, [INSTRUCTIONS[j % len(INSTRUCTIONS)], INSTRUCTIONS[(j + 1) % len(INSTRUCTIONS)]],
                   [-1, *actions], rgb, depth if geometry else None, cams)
        ids.append(tid)
    writer.flush()
    return ids
