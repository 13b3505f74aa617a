"""Configuration of the geometry foundation model (VGGT) and its named presets.

Every dimension is configurable. `vggt-1b` is the official facebook/VGGT-1B architecture (its
state-dict keys and shapes equal the official checkpoint's, track head aside); `small` and `tiny`
keep the 24 alternating frame/global layers, so aggregator depths 11/17/23 and 24-layer token
budgets apply unchanged, with small widths.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adageovln.config import config_from_dict, load_config, preset_lookup
from adageovln.memory.accounting import KVShape
from adageovln.memory.store import TokenLayout


@dataclass
class DinoConfig:
    """DINOv2-with-registers patch embedding (the aggregator's `patch_embed`).

    `pos_grid` is the side of the learned absolute position-embedding grid (518 / 14 = 37 upstream);
    other patch grids interpolate it bicubically with antialiasing, as upstream.
    """

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    pos_grid: int = 37
    init_values: float = 1.0


@dataclass
class CameraHeadConfig:
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4


@dataclass
class DPTHeadConfig:
    features: int = 256
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)
    frames_chunk_size: int = 8


@dataclass
class VGGTConfig:
    """The whole model. `patch_embed` is "dinov2" (official) or "conv" (one 14×14 conv)."""

    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    patch_embed: str = "dinov2"
    dino: DinoConfig = field(default_factory=DinoConfig)
    rope_freq: float = 100.0
    init_values: float = 0.01
    camera_head: CameraHeadConfig = field(default_factory=CameraHeadConfig)
    dpt: DPTHeadConfig = field(default_factory=DPTHeadConfig)
    enable_camera: bool = True
    enable_depth: bool = True
    enable_point: bool = True

    def __post_init__(self) -> None:
        if self.patch_embed not in ("dinov2", "conv"):
            raise ValueError(f"VGGTConfig.patch_embed must be 'dinov2' or 'conv', got {self.patch_embed!r}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"VGGTConfig: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if (self.embed_dim // self.num_heads) % 4:
            raise ValueError("VGGTConfig: head_dim must be a multiple of 4 for the 2D RoPE (two axes, cos/sin pairs)")
        if self.patch_embed == "dinov2" and self.dino.embed_dim != self.embed_dim:
            raise ValueError(
                f"VGGTConfig: dino.embed_dim ({self.dino.embed_dim}) must equal embed_dim ({self.embed_dim})"
            )
        if max(self.dpt.intermediate_layer_idx) >= self.depth:
            raise ValueError(
                f"VGGTConfig: dpt.intermediate_layer_idx {self.dpt.intermediate_layer_idx} must lie below depth {self.depth}"
            )

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def num_special_tokens(self) -> int:
        """Camera token + register tokens per frame."""
        return 1 + self.num_register_tokens

    @property
    def feature_dim(self) -> int:
        """Channels of one aggregator layer output (frame ‖ global) = 2 · embed_dim."""
        return 2 * self.embed_dim

    def token_layout(self, width: int, height: int) -> TokenLayout:
        """The tokens of one `width`×`height` frame (both multiples of `patch_size`): special tokens + patch grid."""
        return TokenLayout(self.num_special_tokens, height // self.patch_size, width // self.patch_size)

    def kv_shape(self, bytes_per_value: int) -> KVShape:
        """The global layers' K+V shape (for memory accounting) at `bytes_per_value` (2: bf16 / fp16)."""
        return KVShape(self.depth, self.num_heads, self.head_dim, bytes_per_value)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "VGGTConfig") -> VGGTConfig:
        """Strict and typed (`adageovln.config.config_from_dict`)."""
        return config_from_dict(cls, data, where)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> VGGTConfig:
        return load_config(cls, path)

    @classmethod
    def preset(cls, name: str) -> VGGTConfig:
        return preset_lookup(PRESETS, name, "geometry preset")()


def _vggt_1b() -> VGGTConfig:
    return VGGTConfig()


def _small() -> VGGTConfig:
    return VGGTConfig(
        embed_dim=96,
        num_heads=4,
        dino=DinoConfig(embed_dim=96, depth=4, num_heads=4),
        camera_head=CameraHeadConfig(trunk_depth=2, num_heads=4),
        dpt=DPTHeadConfig(features=32, out_channels=(32, 64, 96, 96)),
    )


def _tiny() -> VGGTConfig:
    return VGGTConfig(
        embed_dim=32,
        num_heads=2,
        dino=DinoConfig(embed_dim=32, depth=1, num_heads=2),
        camera_head=CameraHeadConfig(trunk_depth=1, num_heads=2, mlp_ratio=2.0),
        dpt=DPTHeadConfig(features=8, out_channels=(8, 16, 16, 16)),
    )


PRESETS = {"vggt-1b": _vggt_1b, "small": _small, "tiny": _tiny}
