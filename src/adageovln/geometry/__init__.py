"""The geometry foundation model: VGGT, its checkpoint loading and the streaming session."""

from adageovln.geometry.config import PRESETS, CameraHeadConfig, DinoConfig, DPTHeadConfig, VGGTConfig

__all__ = ["PRESETS", "CameraHeadConfig", "DPTHeadConfig", "DinoConfig", "VGGTConfig"]
