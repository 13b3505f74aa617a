"""VGGT's training losses, written from the VGGT paper's description (track loss omitted).

Targets follow VGGT's conventions: the world frame is the first frame's camera (OpenCV axes: x
right, y down, z forward); extrinsics are camera-from-world `[R | t]`; points are expressed in that
world frame; the whole sequence's ground truth (depth, points, translations) is divided by one
scale, the mean distance of the valid ground-truth points to the origin (predictions are not
normalised: the model learns the normalised scale).

- camera: `Σ_iterations γ^(n-1-i) · mean Huber(pose_enc_i − target)` on absT_quaR_FoV
  `[t(3), quaternion xyzw (4), fov_h, fov_w]`; later refinement iterations weigh more.
- depth / points: the aleatoric, confidence-weighted regression
  `mean_valid( c·|ŷ − y| + c·|∇ŷ − ∇y| − α·log c )` with c ∈ (1, ∞) the head's confidence, |·| the
  absolute error for depth and the Euclidean norm for points, ∇ finite differences along x and y
  (only between two valid pixels), at `gradient_scales` image scales.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class GeometryLossConfig:
    """Weights of VGGT's loss terms.

    - `camera_weight`, `depth_weight`, `point_weight`: the term weights (VGGT: camera 5, others 1).
    - `iteration_gamma`: γ, the decay of earlier camera refinement iterations.
    - `huber_delta`: δ of the camera Huber loss.
    - `alpha`: α of the −α·log c confidence regulariser.
    - `gradient_weight`: weight of the gradient term; `gradient_scales`: how many 2× image scales
      it is evaluated at (1 = full resolution only).
    - `scale_normalise`: divide the ground truth by the sequence's mean point distance (VGGT).
    """

    camera_weight: float = 5.0
    depth_weight: float = 1.0
    point_weight: float = 1.0
    iteration_gamma: float = 0.6
    huber_delta: float = 1.0
    alpha: float = 0.2
    gradient_weight: float = 1.0
    gradient_scales: int = 2
    scale_normalise: bool = True

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def rotation_to_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """Rotation matrices `[..., 3, 3]` → unit quaternions `[..., 4]` as [x, y, z, w] with w ≥ 0."""
    m = rotation
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = torch.stack(
        [
            torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
            torch.stack([1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
            torch.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]], -1),
        ],
        dim=-2,
    )  # [..., 4 candidates, 4]; candidate k is exact where its pivot (w, x, y, z resp.) is largest
    pivots = torch.stack([1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                          1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = pivots.argmax(-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., 3:4] < 0, -q, q)


def relative_extrinsics(extrinsics: torch.Tensor) -> torch.Tensor:
    """Camera-from-world `[B, S, 3, 4]` → camera-from-first-camera `[B, S, 3, 4]` (frame 0 becomes identity)."""
    b, s = extrinsics.shape[:2]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=extrinsics.dtype, device=extrinsics.device)
    full = torch.cat([extrinsics, bottom.expand(b, s, 1, 4)], dim=-2)
    first_inv = torch.linalg.inv(full[:, :1])
    return (full @ first_inv)[..., :3, :]


def pose_encoding(extrinsics: torch.Tensor, intrinsics: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """absT_quaR_FoV `[..., 9]` of camera-from-world `extrinsics [..., 3, 4]` and pinhole
    `intrinsics [..., 3, 3]` (pixels of an image of `image_hw`): [t, quaternion xyzw, fov_h, fov_w]."""
    h, w = image_hw
    quat = rotation_to_quaternion(extrinsics[..., :3, :3])
    fov_h = 2 * torch.atan((h / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((w / 2) / intrinsics[..., 0, 0])
    return torch.cat([extrinsics[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1)


def unproject_depth(depth: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """World points `[B, S, H, W, 3]` of z-depth maps `[B, S, H, W]` seen by cameras with
    camera-from-world `extrinsics [B, S, 3, 4]` and `intrinsics [B, S, 3, 3]` (pixel centres at +0.5)."""
    _b, _s, h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=depth.dtype, device=depth.device) + 0.5,
                            torch.arange(w, dtype=depth.dtype, device=depth.device) + 0.5, indexing="ij")
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    cam = torch.stack([(xs - cx) / fx * depth, (ys - cy) / fy * depth, depth], dim=-1)  # [B, S, H, W, 3]
    rot, trans = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    # world = R^T (cam - t)
    return torch.einsum("bsji,bshwj->bshwi", rot, cam - trans[:, :, None, None, :])


@dataclass
class GeometryTargets:
    """Normalised ground truth of a batch of sequences (see `make_targets`).

    `depth [B, S, H, W]`, `points [B, S, H, W, 3]` (first-camera frame), `valid bool [B, S, H, W]`,
    `pose_enc [B, S, 9]`, `scale [B]` (the metres per normalised unit).
    """

    depth: torch.Tensor
    points: torch.Tensor
    valid: torch.Tensor
    pose_enc: torch.Tensor
    scale: torch.Tensor


def make_targets(
    depth: torch.Tensor,
    extrinsics: torch.Tensor,
    intrinsics: torch.Tensor,
    max_depth: float = 50.0,
    scale_normalise: bool = True,
) -> GeometryTargets:
    """Targets of rendered sequences: metric z-depth `[B, S, H, W]` (0 or non-finite = invalid),
    camera-from-world OpenCV `extrinsics [B, S, 3, 4]`, `intrinsics [B, S, 3, 3]` in pixels of H × W."""
    depth = depth.float()
    valid = torch.isfinite(depth) & (depth > 0) & (depth < max_depth)
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    rel = relative_extrinsics(extrinsics.double()).float()
    points = unproject_depth(depth, rel, intrinsics.float())
    b = depth.shape[0]
    if scale_normalise:
        dist = points.norm(dim=-1) * valid
        count = valid.flatten(1).sum(1).clamp_min(1)
        scale = (dist.flatten(1).sum(1) / count).clamp_min(1e-3)
    else:
        scale = torch.ones(b, dtype=depth.dtype, device=depth.device)
    rel = torch.cat([rel[..., :3], rel[..., 3:] / scale[:, None, None, None]], dim=-1)
    pose = pose_encoding(rel, intrinsics.float(), tuple(depth.shape[-2:]))
    return GeometryTargets(
        depth=depth / scale[:, None, None, None],
        points=points / scale[:, None, None, None, None],
        valid=valid,
        pose_enc=pose,
        scale=scale,
    )


def camera_loss(pose_enc_list: list[torch.Tensor], target: torch.Tensor, gamma: float, delta: float) -> torch.Tensor:
    """Σ_i γ^(n-1-i) · mean Huber(pose_enc_list[i] − target); each `[B, S, 9]`."""
    n = len(pose_enc_list)
    total = target.new_zeros(())
    for i, pred in enumerate(pose_enc_list):
        total = total + gamma ** (n - 1 - i) * F.huber_loss(pred.float(), target, delta=delta)
    return total


def _error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-pixel error: |·| for `[..., 1]`-less maps, Euclidean norm over the last axis of point maps."""
    diff = pred - target
    return diff.abs() if diff.dim() == 4 else diff.norm(dim=-1)


def _gradient_error(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, conf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Σ c·|∇ŷ − ∇y| over pixel pairs (x and y neighbours) that are both valid, and the pair count."""
    total = pred.new_zeros(())
    count = pred.new_zeros(())
    for axis in (2, 3):  # H, W of [B, S, H, W, ...]
        n = pred.shape[axis]
        a, b = (slice(1, n), slice(0, n - 1))
        idx_a = [slice(None)] * pred.dim()
        idx_b = [slice(None)] * pred.dim()
        idx_a[axis], idx_b[axis] = a, b
        vidx_a = [slice(None)] * 4
        vidx_b = [slice(None)] * 4
        vidx_a[axis], vidx_b[axis] = a, b
        both = valid[tuple(vidx_a)] & valid[tuple(vidx_b)]
        err = _error(pred[tuple(idx_a)] - pred[tuple(idx_b)], target[tuple(idx_a)] - target[tuple(idx_b)])
        c = 0.5 * (conf[tuple(vidx_a)] + conf[tuple(vidx_b)])
        total = total + (c * err * both).sum()
        count = count + both.sum()
    return total, count


def _downsample(pred, target, valid, conf):
    """2× average pooling of maps `[B, S, H, W(, C)]`, keeping only fully valid 2×2 cells."""
    def pool(x):
        channels_last = x.dim() == 5
        b, s = x.shape[:2]
        y = x.flatten(0, 1)
        y = y.permute(0, 3, 1, 2) if channels_last else y[:, None]
        y = F.avg_pool2d(y, 2)
        y = y.permute(0, 2, 3, 1) if channels_last else y[:, 0]
        return y.reshape(b, s, *y.shape[1:])

    v = pool(valid.float()) > 0.999
    return pool(pred), pool(target), v, pool(conf)


def confidence_regression_loss(
    pred: torch.Tensor,
    conf: torch.Tensor,
    target: torch.Tensor,
    valid: torch.Tensor,
    alpha: float,
    gradient_weight: float = 1.0,
    gradient_scales: int = 1,
) -> dict[str, torch.Tensor]:
    """VGGT's aleatoric loss for a depth map `[B, S, H, W]` or point map `[B, S, H, W, 3]`
    with confidence `conf [B, S, H, W]` in (1, ∞) and `valid bool [B, S, H, W]`.

    Returns `{"regression", "gradient", "confidence", "total"}`; each term is a mean over valid
    pixels (pixel pairs for the gradient term); total = regression + gradient_weight · gradient −
    α · mean log c.
    """
    pred, target, conf = pred.float(), target.float(), conf.float()
    n_valid = valid.sum().clamp_min(1)
    regression = (conf * _error(pred, target) * valid).sum() / n_valid
    log_conf = (conf.log() * valid).sum() / n_valid
    grad_total, grad_count = pred.new_zeros(()), pred.new_zeros(())
    p, t, v, c = pred, target, valid, conf
    for scale in range(gradient_scales):
        if scale:
            if min(p.shape[2], p.shape[3]) < 4:
                break
            p, t, v, c = _downsample(p, t, v, c)
        total, count = _gradient_error(p, t, v, c)
        grad_total, grad_count = grad_total + total, grad_count + count
    gradient = grad_total / grad_count.clamp_min(1)
    return {
        "regression": regression,
        "gradient": gradient,
        "confidence": -alpha * log_conf,
        "total": regression + gradient_weight * gradient - alpha * log_conf,
    }


def geometry_loss(outputs: dict, targets: GeometryTargets, config: GeometryLossConfig) -> dict[str, torch.Tensor]:
    """Weighted sum of the camera, depth and point losses of a VGGT `forward` output.

    Returns the named terms and `loss` (the scalar to minimise). Heads that did not run are skipped.
    """
    terms: dict[str, torch.Tensor] = {}
    loss = targets.depth.new_zeros(())
    if "pose_enc_list" in outputs:
        terms["camera"] = camera_loss(outputs["pose_enc_list"], targets.pose_enc, config.iteration_gamma, config.huber_delta)
        loss = loss + config.camera_weight * terms["camera"]
    if "depth" in outputs:
        d = confidence_regression_loss(outputs["depth"][..., 0], outputs["depth_conf"], targets.depth, targets.valid,
                                       config.alpha, config.gradient_weight, config.gradient_scales)
        terms.update({f"depth_{k}": v for k, v in d.items()})
        loss = loss + config.depth_weight * d["total"]
    if "world_points" in outputs:
        p = confidence_regression_loss(outputs["world_points"], outputs["world_points_conf"], targets.points,
                                       targets.valid, config.alpha, config.gradient_weight, config.gradient_scales)
        terms.update({f"point_{k}": v for k, v in p.items()})
        loss = loss + config.point_weight * p["total"]
    terms["loss"] = loss
    return terms


def depth_metrics(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """AbsRel and δ<1.25 of depth maps `[N, H, W]` after per-map median scaling (scale-invariant,
    as the model predicts normalised depth): sums and the pixel count, so batches can be pooled."""
    abs_rel_sum, delta_sum, count = 0.0, 0.0, 0
    for p, t, v in zip(pred.float(), target.float(), valid):
        if not v.any():
            continue
        pv, tv = p[v], t[v]
        pv = pv * (tv.median() / pv.median().clamp_min(1e-8))
        ratio = torch.maximum(pv / tv, tv / pv.clamp_min(1e-8))
        abs_rel_sum += float(((pv - tv).abs() / tv).sum())
        delta_sum += float((ratio < 1.25).sum())
        count += int(v.sum())
    return {"abs_rel_sum": abs_rel_sum, "delta1_sum": delta_sum, "pixels": count}

