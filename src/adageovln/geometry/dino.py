"""Patch embeddings of the aggregator: DINOv2 with registers (official), or a single conv.

Key names follow the official checkpoint under `aggregator.patch_embed.`: `cls_token`, `pos_embed`,
`register_tokens`, `mask_token`, `patch_embed.proj`, `blocks.N.*`, `norm`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from adageovln.geometry.config import DinoConfig
from adageovln.geometry.layers import Block


class ConvPatchEmbed(nn.Module):
    """One `patch_size`-strided conv: `[B, 3, H, W]` → `[B, (H/p)(W/p), D]` row-major."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)


class DinoPatchEmbed(nn.Module):
    """DINOv2 ViT with register tokens; returns the final-norm patch tokens `[B, (H/p)(W/p), D]`.

    Token order inside: [cls, registers, patches]. The learned position table (a `pos_grid`² grid
    plus the cls entry) is added to cls and patches before the registers are inserted; for another
    patch grid it is resized bicubically with antialiasing to exactly (H/p, W/p).
    """

    def __init__(self, config: DinoConfig, patch_size: int) -> None:
        super().__init__()
        dim = config.embed_dim
        self.config = config
        self.patch_embed = ConvPatchEmbed(patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + config.pos_grid**2, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, config.num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)  # unused; kept for strict loading
        self.blocks = nn.ModuleList(
            Block(dim, config.num_heads, config.mlp_ratio, init_values=config.init_values, norm_eps=1e-6)
            for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        """Position table for a grid_h × grid_w patch grid, `[1, 1 + grid_h * grid_w, D]`."""
        m = self.config.pos_grid
        if grid_h == m and grid_w == m:
            return self.pos_embed
        table = self.pos_embed.float()
        cls_entry, grid = table[:, :1], table[:, 1:]
        grid = grid.reshape(1, m, m, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(grid_h, grid_w), mode="bicubic", antialias=True)
        grid = grid.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat([cls_entry, grid], dim=1).to(self.pos_embed.dtype)

    def prepare_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """`images: [B, 3, H, W]` (normalised) → tokens entering block 0, `[B, 1 + R + hw, D]`."""
        b, _, h, w = images.shape
        p = self.patch_embed.proj.kernel_size[0]
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_embed(h // p, w // p)
        return torch.cat([x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]], dim=1)

    def forward_features(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """All DINO outputs (as upstream's names) for `images: [B, 3, H, W]` normalised."""
        x = self.prepare_tokens(images)
        for block in self.blocks:
            x = block(x)
        x_norm = self.norm(x)
        r = self.config.num_register_tokens
        return {
            "x_norm_clstoken": x_norm[:, 0],
            "x_norm_regtokens": x_norm[:, 1 : r + 1],
            "x_norm_patchtokens": x_norm[:, r + 1 :],
            "x_prenorm": x,
        }

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.prepare_tokens(images)
        for block in self.blocks:
            x = block(x)
        return self.norm(x[:, 1 + self.config.num_register_tokens :])
