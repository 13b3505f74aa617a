"""Synthetic streams for the retention tests: a KV memory filled frame by frame with random K/V and
random evidence, and a small real relevance encoder (RMSNorm → 2×2 grouping → Linear-GELU-Linear)."""

from __future__ import annotations

import torch
from torch import nn

from adageovln.memory import FrameEvidence, KVMemory, TokenLayout


class GroupedEncoder(nn.Module):
    """Patch tokens `[h*w, C]` → `[(h//2)*(w//2), D]`: RMSNorm, 2×2 groups in row-major group order."""

    def __init__(self, grid_h: int, grid_w: int, channels: int, out_dim: int, hidden: int = 32) -> None:
        super().__init__()
        self.grid_h, self.grid_w = grid_h, grid_w
        self.norm = nn.RMSNorm(channels)
        self.mlp = nn.Sequential(nn.Linear(4 * channels, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        gh, gw = self.grid_h // 2, self.grid_w // 2
        x = self.norm(tokens).reshape(self.grid_h, self.grid_w, -1)[: 2 * gh, : 2 * gw]
        x = x.reshape(gh, 2, gw, 2, -1).permute(0, 2, 1, 3, 4).reshape(gh * gw, -1)
        return self.mlp(x)


def make_memory(layout: TokenLayout, num_layers: int = 3, num_heads: int = 2, head_dim: int = 4,
                dtype: torch.dtype = torch.float32) -> KVMemory:
    return KVMemory(layout, num_layers, num_heads, head_dim, dtype)


def make_evidence(layout: TokenLayout, frame_index: int, gen: torch.Generator, channels: int = 8,
                  depth: int = 11, patch: int = 2) -> FrameEvidence:
    h, w = layout.grid_h * patch, layout.grid_w * patch
    return FrameEvidence(
        frame_index=frame_index,
        features={depth: torch.randn(layout.num_patches, channels, generator=gen)},
        depth=torch.rand(h, w, generator=gen) + 0.5,
        depth_conf=1.0 + torch.rand(h, w, generator=gen) * 5,
        point_conf=1.0 + torch.rand(h, w, generator=gen) * 5,
        pose_enc=torch.randn(9, generator=gen),
        patch_embed_tokens=torch.randn(layout.num_patches, channels // 2, generator=gen),
    )


def append_frame(memory: KVMemory, gen: torch.Generator) -> int:
    """Append one frame of random K/V to every layer; returns the frame index."""
    t = memory.frames_seen
    ids = memory.layout.frame_ids(t)
    for layer in memory.layers:
        shape = (layer.num_heads, memory.layout.tokens_per_frame, layer.head_dim)
        layer.append(torch.randn(shape, generator=gen).to(layer.dtype), torch.randn(shape, generator=gen).to(layer.dtype), ids)
    memory.frames_seen += 1
    return t


def run_stream(policy, memory: KVMemory, frames: int, gen: torch.Generator, on_step=None, channels: int = 8):
    """Stream `frames` synthetic frames through `policy` (append, then select), as GeometryStream does."""
    for _ in range(frames):
        t = append_frame(memory, gen)
        evidence = make_evidence(memory.layout, t, gen, channels=channels)
        if on_step is not None:
            on_step("before", t, memory, evidence)
        policy.select(memory, evidence)
        if on_step is not None:
            on_step("after", t, memory, evidence)
