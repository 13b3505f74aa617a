"""One fusion branch (eqs. 3–5) and the 2×2 grouping that aligns GFM patches with merged image tokens."""

from __future__ import annotations

import torch
from torch import nn


def group_2x2(tokens: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """Concatenate each 2×2 block of patch tokens into one token.

    `tokens: [..., grid_h * grid_w, F]` (row-major patches) → `[..., (grid_h // 2) * (grid_w // 2), 4F]`.
    Group (i, j) holds patch rows 2i, 2i+1 and columns 2j, 2j+1; groups are in row-major order
    and the four patches inside a group in row-major order ((0,0), (0,1), (1,0), (1,1)). This is
    the order in which Qwen's patch merger concatenates a 2×2 unit and emits merged image
    tokens, so merged token n of an image and GFM group n cover the same pixels.
    """
    if grid_h % 2 or grid_w % 2:
        raise ValueError(f"group_2x2: the patch grid {grid_h}x{grid_w} must have even sides")
    *lead, n, f = tokens.shape
    if n != grid_h * grid_w:
        raise ValueError(f"group_2x2: got {n} tokens for a {grid_h}x{grid_w} patch grid ({grid_h * grid_w} expected)")
    x = tokens.reshape(*lead, grid_h // 2, 2, grid_w // 2, 2, f)
    x = x.transpose(-4, -3)  # [..., gh/2, gw/2, 2 (row), 2 (col), F]
    return x.reshape(*lead, (grid_h // 2) * (grid_w // 2), 4 * f)


class FusionBranch(nn.Module):
    """Δ = s · σ(Γ(Z)) · Φ(Z) with Z = Group2x2(RMSNorm(G)).

    Φ: 4F → adapter_hidden → D (GELU); Γ: 4F → gate_hidden → 1 (GELU); s: a learned scalar.
    """

    def __init__(
        self,
        feature_dim: int,
        hidden_size: int,
        adapter_hidden: int,
        gate_hidden: int,
        eps: float = 1e-6,
        scale_init: float = 0.0,
    ) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.norm = nn.RMSNorm(feature_dim, eps=eps)
        self.adapter = nn.Sequential(
            nn.Linear(4 * feature_dim, adapter_hidden), nn.GELU(), nn.Linear(adapter_hidden, hidden_size)
        )
        self.gate = nn.Sequential(nn.Linear(4 * feature_dim, gate_hidden), nn.GELU(), nn.Linear(gate_hidden, 1))
        self.scale = nn.Parameter(torch.tensor(float(scale_init)))

    def group(self, features: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
        """Z: `[..., grid_h * grid_w, F]` → `[..., grid_h * grid_w / 4, 4F]` (eq. 3)."""
        if features.shape[-1] != self.feature_dim:
            raise ValueError(
                f"fusion branch expects GFM features of width {self.feature_dim}, got {features.shape[-1]}"
            )
        weight = self.norm.weight
        return group_2x2(self.norm(features.to(weight.dtype)), grid_h, grid_w)

    def project(self, features: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
        """Φ(Z) before gating and scaling: `[..., grid_h * grid_w / 4, D]`."""
        return self.adapter(self.group(features, grid_h, grid_w))

    def forward(
        self, features: torch.Tensor, grid_h: int, grid_w: int, projection: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Δ: `features [..., grid_h * grid_w, F]` → `[..., grid_h * grid_w / 4, D]` (eq. 5).

        `projection`: Φ(Z) of these same features, already computed (`project`, e.g. by the
        relevance encoder for retention), `[..., grid_h * grid_w / 4, D]`; Φ then does not run again.
        """
        z = self.group(features, grid_h, grid_w)
        if projection is None:
            projection = self.adapter(z)
        elif projection.shape[:-1] != z.shape[:-1] or projection.shape[-1] != self.adapter[-1].out_features:
            raise ValueError(
                f"fusion branch: projection {tuple(projection.shape)} does not match the features' groups "
                f"{tuple(z.shape[:-1])} × D={self.adapter[-1].out_features}"
            )
        return self.scale * torch.sigmoid(self.gate(z)) * projection.to(z.dtype)
