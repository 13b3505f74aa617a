"""Geometry pretraining: VGGT's targets and losses, one step lowers the loss, depth metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.training.geometry_clips import GeometryClips
from adageovln.training.geometry_losses import (
    camera_loss,
    confidence_regression_loss,
    depth_metrics,
    make_targets,
    rotation_to_quaternion,
)
from adageovln.training.loop import LoopConfig
from adageovln.training.pretrain_geometry import GeometryTask, evaluate_depth, geometry_preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def test_rotation_to_quaternion_inverts_quaternion_to_rotation():
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(64, 4, generator=g, dtype=torch.float64), dim=-1)
    q = torch.where(q[:, 3:] < 0, -q, q)
    q[0] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # 180° about y: w = 0, the trace-negative branch
    back = rotation_to_quaternion(_quat_to_matrix(q))
    assert torch.allclose(_quat_to_matrix(back), _quat_to_matrix(q), atol=1e-9)
    assert torch.allclose(back[1:], q[1:], atol=1e-9)  # w > 0: the same sign convention


def test_targets_are_in_the_first_camera_frame_and_scale_normalised(tmp_path):
    write_synthetic(tmp_path, num_trajectories=1, frames=5, size=28)
    clips = GeometryClips(tmp_path, (28, 28), clip_frames=3, max_stride=1)
    clip = clips.batch([0], [0])
    t = make_targets(clip.depth, clip.extrinsics, clip.intrinsics)
    # frame 0 is the world frame: identity pose, its points' z equal its (normalised) depth
    assert torch.allclose(t.pose_enc[0, 0, :7], torch.tensor([0, 0, 0, 0, 0, 0, 1.0]), atol=1e-6)
    assert torch.allclose(t.pose_enc[0, :, 7:], torch.full((3, 2), math.pi / 2), atol=1e-5)
    assert torch.allclose(t.points[0, 0, ..., 2], t.depth[0, 0], atol=1e-5)
    # scale: the mean distance of valid normalised points to the origin is 1
    dist = t.points.norm(dim=-1)[t.valid]
    assert abs(float(dist.mean()) - 1.0) < 1e-4
    # a point of frame 2 maps back into frame 2's camera at its depth through the relative pose
    q, tr = t.pose_enc[0, 2, 3:7], t.pose_enc[0, 2, :3]
    cam = t.points[0, 2].reshape(-1, 3) @ _quat_to_matrix(q).T + tr
    assert torch.allclose(cam[:, 2], t.depth[0, 2].reshape(-1), atol=1e-4)


def test_confidence_loss_terms():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(1, 2, 8, 8, generator=g) + 0.5
    valid = torch.ones_like(target, dtype=torch.bool)
    conf = torch.full_like(target, 2.0)
    perfect = confidence_regression_loss(target.clone(), conf, target, valid, alpha=0.2, gradient_scales=2)
    assert float(perfect["regression"]) == 0 and float(perfect["gradient"]) == 0
    assert math.isclose(float(perfect["total"]), -0.2 * math.log(2.0), rel_tol=1e-6)
    shifted = confidence_regression_loss(target + 0.1, conf, target, valid, alpha=0.2, gradient_scales=2)
    assert math.isclose(float(shifted["regression"]), 2.0 * 0.1, rel_tol=1e-5)  # c·|Δ|
    assert float(shifted["gradient"]) < 1e-6  # a constant offset keeps every gradient
    invalid = valid.clone()
    invalid[..., :4] = False
    wrong_where_invalid = target.clone()
    wrong_where_invalid[..., :4] += 5.0
    masked = confidence_regression_loss(wrong_where_invalid, conf, target, invalid, alpha=0.2)
    assert float(masked["regression"]) == 0 and float(masked["gradient"]) == 0


def test_camera_loss_weighs_later_iterations_more():
    target = torch.zeros(1, 2, 9)
    early_bad = [torch.ones(1, 2, 9), torch.zeros(1, 2, 9)]
    late_bad = [torch.zeros(1, 2, 9), torch.ones(1, 2, 9)]
    assert float(camera_loss(early_bad, target, 0.6, 1.0)) == pytest.approx(0.6 * 0.5)
    assert float(camera_loss(late_bad, target, 0.6, 1.0)) == pytest.approx(0.5)


def test_depth_metrics_are_scale_invariant():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(2, 6, 6, generator=g) + 1
    valid = torch.ones_like(target, dtype=torch.bool)
    m = depth_metrics(3.0 * target, target, valid)
    assert m["abs_rel_sum"] / m["pixels"] < 1e-6 and m["delta1_sum"] == m["pixels"] == 72
    noisy = depth_metrics(target * (1 + 0.5 * torch.rand(2, 6, 6, generator=g)), target, valid)
    assert noisy["abs_rel_sum"] / noisy["pixels"] > 0.05


def test_one_step_lowers_the_loss_on_a_fixed_batch(tmp_path):
    write_synthetic(tmp_path, num_trajectories=2, frames=4, size=28)
    config = geometry_preset("tiny")
    config.data = str(tmp_path)
    torch.manual_seed(0)
    task = GeometryTask(config)
    model = task.model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    indices, positions = [0, 5], [0, 1]
    before, _ = task.micro_loss(model, indices, positions)
    before.backward()
    opt.step()
    after, terms = task.micro_loss(model, indices, positions)
    assert float(after.detach()) < float(before.detach())
    assert {"camera", "depth_regression", "depth_gradient", "point_regression", "point_confidence"} <= set(terms)


def test_evaluate_depth_reports_abs_rel_and_delta(tmp_path):
    write_synthetic(tmp_path, num_trajectories=1, frames=4, size=28)
    config = geometry_preset("tiny")
    config.data = config.val_data = str(tmp_path)
    task = GeometryTask(config)
    result = evaluate_depth(task.model, task.val, 2)
    assert 0 <= result["delta1"] <= 1 and result["abs_rel"] > 0 and result["clips"] == 2


def test_clip_sampling_depends_only_on_the_position(tmp_path):
    write_synthetic(tmp_path, num_trajectories=2, frames=7, size=16)
    a = GeometryClips(tmp_path, (14, 14), clip_frames=3, max_stride=3, seed=1)
    b = GeometryClips(tmp_path, (14, 14), clip_frames=3, max_stride=3, seed=1)
    for index, position in [(0, 0), (6, 11), (9, 3)]:
        key, frames = a.frame_indices(index, position)
        assert (key, frames) == b.frame_indices(index, position)
        assert frames == sorted(frames) and 0 <= frames[0] and frames[-1] < 7
    assert len(a) == 14
    assert np.array_equal(a.clip(3, 5).depth.numpy(), b.clip(3, 5).depth.numpy())
    with pytest.raises(ValueError, match="no trajectory has depth"):
        write_synthetic(tmp_path / "plain", num_trajectories=1, frames=2, size=16, geometry=False)
        GeometryClips(tmp_path / "plain", (14, 14))


def test_tiny_preset_and_unknown_preset():
    assert geometry_preset("tiny").loop == LoopConfig(max_steps=4, global_batch=2, save_every=2, log_every=1)
    with pytest.raises(KeyError, match="did you mean|Did you mean"):
        geometry_preset("smal")
