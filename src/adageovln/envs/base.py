"""The navigation-environment contract shared by every backend (built-in world, Habitat later).

Conventions (Habitat's): Y-up world, metres, quaternions [x, y, z, w]; an agent with identity
rotation looks along -Z; TURN_LEFT is a positive rotation about +Y. Action ids are
HabitatSimActions' (`adageovln.constants`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from adageovln.config import preset_lookup


@dataclass
class CameraConfig:
    """A pinhole RGB-D camera on the agent. `height` is the sensor height above the agent base (m)."""

    width: int = 224
    height_px: int = 224
    hfov_deg: float = 90.0
    height: float = 1.25
    near: float = 0.05
    far: float = 50.0

    def __post_init__(self) -> None:
        if self.width < 8 or self.height_px < 8:
            raise ValueError(f"CameraConfig: image size {self.width}x{self.height_px} is too small (min 8x8)")
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"CameraConfig.hfov_deg must lie in [1, 170], got {self.hfov_deg}")

    def intrinsics(self) -> np.ndarray:
        """float64 [3, 3] pinhole matrix in pixels (square pixels, principal point at the image centre)."""
        fx = (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return np.array([[fx, 0.0, self.width / 2.0], [0.0, fx, self.height_px / 2.0], [0.0, 0.0, 1.0]])


CAMERA_PRESETS: dict[str, CameraConfig] = {
    # VLN-CE R2R task config: RGB 224x224, HFOV 90; sensor at habitat's default 1.25 m.
    "vlnce_224": CameraConfig(width=224, height_px=224, hfov_deg=90.0, height=1.25),
    # StreamVLN / JanusVLN config/vln_r2r.yaml: 640x480, HFOV 79, default sensor height 1.25 m.
    "streamvln_640x480": CameraConfig(width=640, height_px=480, hfov_deg=79.0, height=1.25),
    # NaVILA's VLN-CE task config: 512x512, HFOV 90.
    "navila_512": CameraConfig(width=512, height_px=512, hfov_deg=90.0, height=1.25),
    # VLN-CE RxR challenge: 640x480, HFOV 79, camera at 0.88 m (its agent: radius 0.18, 30 deg turns,
    # no sliding -- set those in the env's AgentConfig).
    "rxr_challenge_640x480": CameraConfig(width=640, height_px=480, hfov_deg=79.0, height=0.88),
}


def camera_preset(name: str) -> CameraConfig:
    """A copy of the named preset (`vlnce_224`, `streamvln_640x480`)."""
    p = preset_lookup(CAMERA_PRESETS, name, "camera preset", " or pass a CameraConfig")
    return CameraConfig(p.width, p.height_px, p.hfov_deg, p.height, p.near, p.far)


def heading_to_quaternion(heading: float) -> np.ndarray:
    """Rotation by `heading` radians about +Y as a quaternion float64 [4] = [x, y, z, w]."""
    return np.array([0.0, math.sin(heading / 2.0), 0.0, math.cos(heading / 2.0)])


def quaternion_to_heading(q: Any) -> float:
    """Heading (radians about +Y, in (-pi, pi]) of the agent's forward axis for quaternion [x, y, z, w]."""
    x, y, z, w = (float(v) for v in q)
    # forward = R @ (0, 0, -1); heading = atan2(-fx, -fz)
    fx = -(2.0 * (x * z + w * y))
    fz = -(1.0 - 2.0 * (x * x + y * y))
    return math.atan2(-fx, -fz)


def wrap_angle(angle: float) -> float:
    """`angle` (radians) wrapped into (-π, π]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def forward_vector(heading: float) -> np.ndarray:
    """Unit forward direction float64 [3] of an agent with this heading (identity looks along -Z)."""
    return np.array([-math.sin(heading), 0.0, -math.cos(heading)])


def camera_to_world(position: Any, heading: float, camera_height: float) -> np.ndarray:
    """float64 [4, 4] camera-to-world transform, OpenGL/Habitat camera axes (x right, y up, looks -z)."""
    c, s = math.cos(heading), math.sin(heading)
    m = np.eye(4)
    m[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    m[:3, 3] = np.asarray(position, dtype=np.float64) + [0.0, camera_height, 0.0]
    return m


_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_camera_from_world(camera_to_world_gl: np.ndarray) -> np.ndarray:
    """OpenCV extrinsics float64 [3, 4] = [R | t] mapping world points to camera coordinates with
    x right, y down, z forward (the convention of VGGT's pose encoding)."""
    return (_GL_TO_CV @ np.linalg.inv(camera_to_world_gl))[:3]


@dataclass
class Observation:
    """What one step shows the agent.

    rgb: uint8 [H, W, 3] (None when the env renders nothing); depth: float32 [H, W] metric z-depth
    (distance along the optical axis, m) or None when disabled;
    intrinsics: float64 [3, 3]; position: float64 [3] agent base (floor) position; rotation:
    float64 [4] quaternion [x, y, z, w]; camera_to_world: float64 [4, 4] (OpenGL camera axes);
    instruction: the episode's instruction text; step: actions taken so far.
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    intrinsics: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    camera_to_world: np.ndarray
    instruction: str
    step: int
    extras: dict[str, Any] = field(default_factory=dict)

    def camera_from_world_opencv(self) -> np.ndarray:
        """float64 [3, 4] OpenCV camera-from-world extrinsics for this frame."""
        return opencv_camera_from_world(self.camera_to_world)


@runtime_checkable
class NavEnv(Protocol):
    """A VLN-CE environment driven one episode at a time by a runner.

    reset(episode) starts an episode (an `adageovln.data.Episode`) and returns the first observation.
    step(action) applies one action id and returns (observation, done, info); `info` carries the live
    measures (distance_to_goal, path_length, steps, oracle_success, collisions, ...), and, once
    `done`, the full episode metrics under info["metrics"] and the saved trajectory under
    info["trajectory"] (the record `adageovln.evaluation.metrics` recomputes offline).
    """

    def reset(self, episode: Any) -> Observation: ...

    def step(self, action: int) -> tuple[Observation, bool, dict[str, Any]]: ...

    def close(self) -> None: ...
