"""Builders for the upstream parity fixtures in shared/fixtures/vggt (see its README)."""

from __future__ import annotations

import torch
from conftest import require_fixture
from safetensors.torch import load_file

from adageovln.geometry import VGGT, CameraHeadConfig, DinoConfig, DPTHeadConfig, VGGTConfig


def tiny_fixture_config(patch_embed: str = "conv") -> VGGTConfig:
    """The architecture of fixtures A/B (conv patch embed) or C (tiny DINO patch embed)."""
    return VGGTConfig(
        embed_dim=64,
        depth=4,
        num_heads=4,
        patch_embed=patch_embed,
        dino=DinoConfig(embed_dim=64, depth=1, num_heads=4),
        camera_head=CameraHeadConfig(trunk_depth=2, num_heads=4, mlp_ratio=2.0),
        dpt=DPTHeadConfig(features=8, out_channels=(8, 16, 32, 32), intermediate_layer_idx=(0, 1, 2, 3)),
    )


def load_tiny_model(patch_embed: str = "conv") -> VGGT:
    state = load_file(require_fixture("vggt/tiny_conv/weights.safetensors"))
    if patch_embed == "dinov2":
        state = {k: v for k, v in state.items() if not k.startswith("aggregator.patch_embed.proj.")}
        state.update(load_file(require_fixture("vggt/dino_patch_embed/weights.safetensors")))
    model = VGGT(tiny_fixture_config(patch_embed)).eval()
    model.load_state_dict(state, strict=True)
    return model


def fixture_images() -> torch.Tensor:
    """`[1, 3, 3, 42, 56]` float32 in [0, 1)."""
    return load_file(require_fixture("vggt/tiny_conv/inputs.safetensors"))["images"]


def fixture_outputs(name: str) -> dict[str, torch.Tensor]:
    return load_file(require_fixture(f"vggt/{name}/outputs.safetensors"))
