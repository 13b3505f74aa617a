"""2D rotary position embedding of VGGT's frame and global attention, and the token positions.

The first half of each head's channels is rotated by the token's row (y), the second half by its
column (x), in "rotate-half" style with base frequency 100. Patches sit at (row + 1, col + 1) and
the special tokens (camera, registers) at (0, 0), where the rotation is the identity. Positions are
the same for every frame: there is no temporal encoding.
"""

from __future__ import annotations

import torch
from torch import nn


def token_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(y, x) positions of one frame's tokens, `[num_special + grid_h * grid_w, 2]` int64."""
    ys = torch.arange(grid_h, device=device).repeat_interleave(grid_w)
    xs = torch.arange(grid_w, device=device).repeat(grid_h)
    patches = torch.stack([ys, xs], dim=-1) + 1
    special = torch.zeros(num_special, 2, dtype=torch.int64, device=device)
    return torch.cat([special, patches], dim=0)


class RotaryEmbedding2D(nn.Module):
    """Applies the 2D RoPE to `tokens: [B, heads, N, head_dim]` given `positions: [N, 2]` or `[B, N, 2]`.

    Holds no parameters and no state-dict entries; cos/sin tables are cached per (length, device, dtype).
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = base
        self._tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _table(self, dim: int, length: int, device: torch.device, dtype: torch.dtype):
        key = (dim, length, device, dtype)
        if key not in self._tables:
            inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=device).float() / dim))
            angles = torch.outer(torch.arange(length, device=device, dtype=torch.float32), inv_freq).to(dtype)
            angles = torch.cat([angles, angles], dim=-1)
            self._tables[key] = (angles.cos().to(dtype), angles.sin().to(dtype))
        return self._tables[key]

    @staticmethod
    def _rotate_half(x: torch.Tensor) -> torch.Tensor:
        x1, x2 = x.chunk(2, dim=-1)
        return torch.cat([-x2, x1], dim=-1)

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        half = tokens.shape[-1] // 2
        cos_table, sin_table = self._table(half, int(positions.max()) + 1, tokens.device, tokens.dtype)
        if positions.dim() == 2:
            positions = positions.unsqueeze(0)
        out = []
        for axis, part in enumerate(tokens.chunk(2, dim=-1)):
            index = positions[..., axis]
            cos = cos_table[index].unsqueeze(1)  # [B, 1, N, half]
            sin = sin_table[index].unsqueeze(1)
            out.append(part * cos + self._rotate_half(part) * sin)
        return torch.cat(out, dim=-1)
