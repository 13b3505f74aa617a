"""The per-token signals of navigation-aware retention (paper §III-C) and the z-score that joins them.

Grid conventions: a frame has `grid_h × grid_w` patches (row-major). The relevance encoder groups
them 2×2 into `(grid_h // 2) × (grid_w // 2)` groups (row-major over the group grid; group (i, j)
covers patch rows 2i, 2i+1 and columns 2j, 2j+1). With an odd grid (37×28 at 518×392) the last patch
row (or column) belongs to no group; those patches take the signal of the nearest group, i.e. the
group of the row (column) just before them (`patch_to_group`). Pixels under those patches are left
out of confidence pooling, so every group pools exactly the pixels of its four patches.

All signals are float32 and finite by construction:
- relevance r ∈ [0, 1]; 0.5 where a vector is zero or when there is no instruction;
- confidence c ∈ [0, 1]; a pooled confidence that is not finite (NaN) gives 0 (untrusted);
- novelty ν ∈ [0, 1]; 0 while only one frame has been observed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def group_grid(grid_h: int, grid_w: int) -> tuple[int, int]:
    """Shape of the 2×2 group grid; needs at least a 2×2 patch grid."""
    if grid_h < 2 or grid_w < 2:
        raise ValueError(f"2x2 grouping needs a patch grid of at least 2x2, got {grid_h}x{grid_w}")
    return grid_h // 2, grid_w // 2


def patch_to_group(grid_h: int, grid_w: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Group index of every patch, `[grid_h * grid_w]` int64 (uncovered last row/col → nearest group)."""
    gh, gw = group_grid(grid_h, grid_w)
    rows = torch.clamp(torch.arange(grid_h, device=device) // 2, max=gh - 1)
    cols = torch.clamp(torch.arange(grid_w, device=device) // 2, max=gw - 1)
    return (rows[:, None] * gw + cols[None, :]).reshape(-1)


def relevance(u: torch.Tensor, segments: torch.Tensor | None) -> torch.Tensor:
    """r_p = (1 + max_j cos(u_p − ū, e_j − ē)) / 2 for one frame.

    `u: [G, D]` projected grouped tokens (before gating/scaling); `segments: [J, D]` L2-normalised
    segment embeddings, or None / J = 0 for no instruction (then r = 0.5 everywhere). With J = 1 the
    text side is not centred. Returns `[G]` in [0, 1].
    """
    if u.dim() != 2:
        raise ValueError(f"relevance: u must be [G, D], got {tuple(u.shape)}")
    if segments is None or segments.shape[0] == 0:
        return torch.full((u.shape[0],), 0.5, dtype=torch.float32, device=u.device)
    if segments.dim() != 2 or segments.shape[1] != u.shape[1]:
        raise ValueError(
            f"relevance: segment embeddings must be [J, {u.shape[1]}] (the encoder's output width), got {tuple(segments.shape)}"
        )
    u = u.float()
    e = segments.to(device=u.device, dtype=torch.float32)
    uc = F.normalize(u - u.mean(dim=0, keepdim=True), dim=1)
    ec = F.normalize(e - e.mean(dim=0, keepdim=True) if e.shape[0] > 1 else e, dim=1)
    best = (uc @ ec.T).max(dim=1).values
    return ((1.0 + best) / 2.0).clamp_(0.0, 1.0)


def pool_to_groups(conf: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """Average-pool a per-pixel map `[H, W]` onto the 2×2 group grid, `[G]` (G = (grid_h//2)(grid_w//2)).

    H and W must be multiples of the grid (H = grid_h · patch). NaN pixels make their group NaN.
    """
    if conf.dim() != 2 or conf.shape[0] % grid_h or conf.shape[1] % grid_w:
        raise ValueError(f"pool_to_groups: map must be [H, W] with H, W multiples of the {grid_h}x{grid_w} grid, got {tuple(conf.shape)}")
    ph, pw = conf.shape[0] // grid_h, conf.shape[1] // grid_w
    gh, gw = group_grid(grid_h, grid_w)
    covered = conf[: gh * 2 * ph, : gw * 2 * pw].float()
    return F.avg_pool2d(covered[None, None], kernel_size=(2 * ph, 2 * pw)).reshape(-1)


def confidence(depth_conf: torch.Tensor, point_conf: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """c = min(1 − 1/c̃_depth, 1 − 1/c̃_point) per group, `[G]` in [0, 1].

    `depth_conf, point_conf: [H, W]` in (1, ∞). Pooled values ≤ 1 clamp to 0; non-finite → 0.
    """
    cd = 1.0 - 1.0 / pool_to_groups(depth_conf, grid_h, grid_w)
    cp = 1.0 - 1.0 / pool_to_groups(point_conf, grid_h, grid_w)
    c = torch.minimum(cd, cp)
    return torch.nan_to_num(c, nan=0.0, posinf=1.0, neginf=0.0).clamp_(0.0, 1.0)


def descriptor(u: torch.Tensor) -> torch.Tensor:
    """d_f = normalize(mean_p u_p), `[D]` float32 (zero when the mean is zero)."""
    return F.normalize(u.float().mean(dim=0), dim=0)


class NoveltyTracker:
    """ν_f = (1 − max_{f' ≠ f} cos(d_f, d_f')) / 2 over all observed frames, kept up to date.

    Each frame's nearest-neighbour similarity is updated in O(F·D) when a frame arrives, which equals
    recomputing the full F×F maximum every step. Descriptors outlive KV eviction.
    """

    def __init__(self) -> None:
        self._d: torch.Tensor | None = None  # [capacity, D]
        self._best: torch.Tensor | None = None  # [capacity] max cosine to any other frame
        self.count = 0

    def add(self, d: torch.Tensor) -> None:
        """Add the next frame's descriptor `d: [D]` (L2-normalised)."""
        d = d.float()
        if self._d is None:
            self._d = d.new_empty(16, d.shape[0])
            self._best = d.new_full((16,), -1.0)
        elif self.count == self._d.shape[0]:
            grow = self._d.shape[0]
            self._d = torch.cat([self._d, self._d.new_empty(grow, self._d.shape[1])])
            self._best = torch.cat([self._best, self._best.new_full((grow,), -1.0)])
        if self.count:
            sims = self._d[: self.count] @ d
            self._best[: self.count] = torch.maximum(self._best[: self.count], sims)
            self._best[self.count] = sims.max()
        self._d[self.count] = d
        self.count += 1

    def novelty(self) -> torch.Tensor:
        """`[F]` float32 in [0, 1] for the frames observed so far (zeros when F ≤ 1)."""
        if self.count <= 1:
            device = self._d.device if self._d is not None else "cpu"
            return torch.zeros(self.count, dtype=torch.float32, device=device)
        return ((1.0 - self._best[: self.count]) / 2.0).clamp(0.0, 1.0)


def zscore(x: torch.Tensor) -> torch.Tensor:
    """(x − mean) / std over all entries (population std, float64 statistics), float32.

    Zero variance — a single candidate, or equal values — gives all zeros: the signal then does not
    rank anything. Empty input returns empty.
    """
    if x.numel() == 0:
        return x.float()
    x64 = x.double()
    mean = x64.mean()
    std = (x64 - mean).square().mean().sqrt()
    varies = std > 1e-12 * (1.0 + mean.abs())
    z = (x64 - mean) / torch.where(varies, std, torch.ones_like(std))
    return torch.where(varies, z, torch.zeros_like(z)).float()


def top_entries(score: torch.Tensor, ids: torch.Tensor, count: int, prefer: torch.Tensor | None = None) -> torch.Tensor:
    """Mask `[N]` bool of the `count` highest scores (TopK). Ties: entries where `prefer` is True
    first, then newer (higher) token ids. `score: [N]` float (±inf allowed, no NaN), `ids: [N]` int64 in
    [0, 2^31).

    One int64 key orders (score, prefer, id) exactly: the float32 score's bits mapped to an
    order-preserving int32 in the high half, the tie-break in the low half; a small top-k then finds
    the entries to drop (or to keep, whichever is fewer), with no full sort.
    """
    n = ids.shape[0]
    if count >= n:
        return torch.ones_like(ids, dtype=torch.bool)
    if count <= 0:
        return torch.zeros_like(ids, dtype=torch.bool)
    bits = (score.float() + 0.0).view(torch.int32)  # + 0.0 turns -0.0 into +0.0
    ordered = torch.where(bits < 0, bits ^ 0x7FFFFFFF, bits).to(torch.int64)
    tiebreak = ids if prefer is None else ids + (prefer.to(torch.int64) << 31)
    key = (ordered << 32) + tiebreak
    if count >= n - count:
        mask = torch.ones_like(ids, dtype=torch.bool)
        mask[torch.topk(key, n - count, largest=False, sorted=False).indices] = False
    else:
        mask = torch.zeros_like(ids, dtype=torch.bool)
        mask[torch.topk(key, count, largest=True, sorted=False).indices] = True
    return mask
