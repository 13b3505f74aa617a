"""The geometry foundation model: VGGT, its checkpoint loading and the streaming session."""

from adageovln.geometry.config import PRESETS, CameraHeadConfig, DinoConfig, DPTHeadConfig, VGGTConfig
from adageovln.geometry.model import VGGT
from adageovln.geometry.stream import GeometryStream, StreamStep

__all__ = [
    "PRESETS",
    "VGGT",
    "CameraHeadConfig",
    "DPTHeadConfig",
    "DinoConfig",
    "GeometryStream",
    "StreamStep",
    "VGGTConfig",
]
