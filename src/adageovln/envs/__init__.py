"""Navigation environments: the backend-neutral `NavEnv` protocol (base.py) and the built-in world."""

from adageovln.constants import ACTION_NAMES, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from adageovln.envs.base import (
    CAMERA_PRESETS,
    CameraConfig,
    NavEnv,
    Observation,
    camera_preset,
)

__all__ = [
    "ACTION_NAMES",
    "CAMERA_PRESETS",
    "MOVE_FORWARD",
    "STOP",
    "TURN_LEFT",
    "TURN_RIGHT",
    "CameraConfig",
    "NavEnv",
    "Observation",
    "camera_preset",
]
