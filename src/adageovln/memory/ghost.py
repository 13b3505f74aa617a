"""`ghost`: GHOST's geometry-aware importance eviction (notes: vggt_family.md §3.2).

Scores come from the GFM's own predictions, shared by all heads of a layer:
- frame level F_f = w_cam·σ(‖T_f − T_{f−1}‖ + 1 − |⟨q_f, q_{f−1}⟩|) + w_geo·σ(Var‖∇depth_f‖)
  + w_time·σ((f + 1) / (t + 1)), divided by its maximum over the layer's candidate frames
  (frame 0 has no predecessor: camera term σ(0) = 0.5). Pose T, q from `pose_enc` (absT_quaR_FoV).
- token level T_{f,p} = (w_sal·σ(‖∇ DINO patch tokens‖) + w_dc·σ(pool(depth_conf)) + w_pc·σ(pool(point_conf)))
  divided by its maximum over the frame's patches, where ∇ is the finite difference on the patch
  grid and pool averages a confidence map over each patch's pixels.
- patch score w_frame·F_f + w_token·T_{f,p}; special tokens score F_f + 0.3 (privilege) + 1e-6·(rank,
  camera first). (GHOST then divides by the maximum, which does not change the ranking; omitted.)
- Anchor: all tokens of frame 0 are kept; the other B_g − anchor entries are the top scores (ties:
  newer first). Budgets are static: B_g = floor(ρ_g·B_total) with GHOST's published proportions
  (`ghost-vggt-1b`) and the `1.2M` preset by default.
Interpretation where the notes leave it open: our selection runs after frame t's pass, so the current
frame is scored from its own predictions (upstream gives it fixed 0.5 camera/geometry terms because
it evicts before predicting); the temporal term is recomputed every step with t the newest frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from adageovln.memory.budgets import BudgetSpec
from adageovln.memory.retention import UNCHANGED, FrameEvidence, RetentionPolicy, register_retention
from adageovln.memory.signals import top_entries
from adageovln.memory.store import KVMemory


@dataclass(frozen=True)
class GhostWeights:
    """GHOST's default importance weights (configs/importance_weights_default.json)."""

    camera: float = 0.55
    geometry: float = 0.55
    temporal: float = 0.25
    saliency: float = 0.28
    depth_conf: float = 0.45
    point_conf: float = 0.35
    frame: float = 0.5
    token: float = 0.5
    special_boost: float = 0.3
    special_tiebreak: float = 1e-6


def _pool_to_patches(conf: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """Average of a `[H, W]` map over each patch's pixels, `[grid_h * grid_w]`."""
    if conf.dim() != 2 or conf.shape[0] % grid_h or conf.shape[1] % grid_w:
        raise ValueError(f"ghost: confidence map must be [H, W] with H, W multiples of the {grid_h}x{grid_w} grid, got {tuple(conf.shape)}")
    ph, pw = conf.shape[0] // grid_h, conf.shape[1] // grid_w
    pooled = F.avg_pool2d(conf.float()[None, None], kernel_size=(ph, pw)).reshape(-1)
    return torch.nan_to_num(pooled, nan=1.0)


def _gradient_magnitude(grid: torch.Tensor) -> torch.Tensor:
    """‖(∂x, ∂y)‖ of a `[h, w, C]` grid by forward differences (zero at the far edge), `[h, w]`."""
    dx = torch.zeros_like(grid)
    dy = torch.zeros_like(grid)
    dx[:, :-1] = grid[:, 1:] - grid[:, :-1]
    dy[:-1] = grid[1:] - grid[:-1]
    return (dx.square().sum(-1) + dy.square().sum(-1)).sqrt()


class GhostRetention(RetentionPolicy):
    name = "ghost"
    needs = frozenset({"depth", "depth_conf", "point_conf", "pose_enc", "patch_embed_tokens"})

    def __init__(self, budgets="1.2M", budget_profile: str | Path = "ghost-vggt-1b", weights: GhostWeights | None = None) -> None:
        super().__init__()
        self.budget_spec = BudgetSpec(budgets, budget_profile)
        self.weights = weights or GhostWeights()
        self.reset()

    def reset(self, segment_embeddings=UNCHANGED) -> None:
        super().reset(segment_embeddings)
        self._camera: list[float] = []  # per frame, σ(pose change)
        self._geometry: list[float] = []  # per frame, σ(var of depth-gradient magnitude)
        self._token: torch.Tensor | None = None  # [frames, num_patches] token-level scores
        self._last_pose: torch.Tensor | None = None

    def _insert(self, evidence: FrameEvidence, grid_h: int, grid_w: int) -> None:
        w = self.weights
        for name in ("depth", "depth_conf", "point_conf", "pose_enc", "patch_embed_tokens"):
            if getattr(evidence, name) is None:
                raise ValueError(f"ghost: FrameEvidence.{name} is None; the stream must fill every field in policy.needs")
        pose = evidence.pose_enc.float().reshape(-1)
        if self._last_pose is None:
            change = 0.0
        else:
            dt = float((pose[:3] - self._last_pose[:3]).norm())
            q0 = F.normalize(self._last_pose[3:7], dim=0)
            q1 = F.normalize(pose[3:7], dim=0)
            change = dt + 1.0 - abs(float((q0 * q1).sum()))
        self._last_pose = pose
        self._camera.append(float(torch.sigmoid(torch.tensor(change))))
        depth = evidence.depth.float()
        grad = _gradient_magnitude(depth[..., None])
        geo = torch.nan_to_num(grad.var(), nan=0.0)
        self._geometry.append(float(torch.sigmoid(geo)))
        tokens = evidence.patch_embed_tokens.float().reshape(grid_h, grid_w, -1)
        saliency = torch.sigmoid(_gradient_magnitude(tokens).reshape(-1))
        dc = torch.sigmoid(_pool_to_patches(evidence.depth_conf, grid_h, grid_w))
        pc = torch.sigmoid(_pool_to_patches(evidence.point_conf, grid_h, grid_w))
        token = w.saliency * saliency + w.depth_conf * dc + w.point_conf * pc
        token = token / token.max()
        row = token.to(torch.float32)[None]
        self._token = row if self._token is None else torch.cat([self._token, row.to(self._token.device)])

    def frame_scores(self, newest: int) -> torch.Tensor:
        """Unnormalised frame-level scores of frames 0..newest, `[newest + 1]`."""
        w = self.weights
        f = torch.arange(newest + 1, dtype=torch.float32)
        temporal = torch.sigmoid((f + 1) / (newest + 1))
        return w.camera * torch.tensor(self._camera) + w.geometry * torch.tensor(self._geometry) + w.temporal * temporal

    def evict(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        layout = memory.layout
        if evidence.frame_index != len(self._camera):
            raise ValueError(
                f"ghost: got frame {evidence.frame_index} after {len(self._camera)} frames; call policy.reset() at episode start"
            )
        self._insert(evidence, layout.grid_h, layout.grid_w)
        budgets = self.budget_spec.resolve(layout.tokens_per_frame, len(memory))
        frame_all = self.frame_scores(evidence.frame_index)
        w = self.weights
        for g, layer in enumerate(memory.layers):
            budget = budgets[g]
            if layer.length <= budget:
                continue
            if budget < layout.tokens_per_frame:
                raise ValueError(
                    f"ghost: layer {g} budget {budget} is below the frame-0 anchor ({layout.tokens_per_frame} tokens)"
                )
            ids = layer.ids[0]
            frame = layout.frame_of(ids)
            frame_cpu = frame.cpu()
            present = torch.unique(frame_cpu)
            f_score = frame_all / frame_all[present].max()
            f_tok = f_score[frame_cpu].to(ids.device)
            patch = layout.patch_index(ids)
            special = patch < 0
            token = self._token.to(ids.device)[frame, patch.clamp(min=0)]
            slot = layout.slot_of(ids).float()
            special_score = f_tok + w.special_boost + w.special_tiebreak * (layout.num_special - slot)
            score = torch.where(special, special_score, w.frame * f_tok + w.token * token)
            anchor = frame == 0
            score = score.masked_fill(anchor, float("inf"))
            keep = top_entries(score, ids, budget)
            layer.retain(keep)


register_retention("ghost", GhostRetention)
