"""VGGT's prediction heads: the DPT dense head (depth, world points) and the camera head.

DPT: four aggregator layers → LayerNorm → 1×1 projections → resampling to 4×, 2×, 1×, ½× of the
patch grid → bottom-up RefineNet fusion → bilinear (align_corners) upsampling to the image size →
output convs; the last channel is the confidence, `1 + exp(x)` ∈ (1, ∞). Depth uses `exp`, points
`sign(x)·(exp|x| − 1)`. A sinusoidal UV position embedding (×0.1) is added after the projections and
after the upsampling.

Camera: the layer-23 camera token, 4 refinement iterations of an adaLN-modulated transformer trunk,
pose encoding absT_quaR_FoV `[T(3), quaternion xyzw (4, not normalised), fov_h, fov_w]` with
linear T and quaternion and relu FoV.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from adageovln.geometry.config import CameraHeadConfig, DPTHeadConfig
from adageovln.geometry.layers import Block, Mlp


def uv_position_embedding(height: int, width: int, channels: int, aspect: float, dtype, device) -> torch.Tensor:
    """Sinusoidal embedding of a centred UV grid spanning the image diagonal, `[channels, height, width]`.

    u spans ±aspect/√(aspect²+1)·(W−1)/W, v spans ±1/√(aspect²+1)·(H−1)/H; the first half of the
    channels encodes u, the second v, each as [sin(pos·ω), cos(pos·ω)] with ω = 100^(−k/(C/4)).
    """
    diag = math.sqrt(aspect**2 + 1.0)
    span_x, span_y = aspect / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width, device=device)
    ys = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, height, device=device)
    quarter = channels // 4
    omega = 1.0 / 100.0 ** (torch.arange(quarter, dtype=torch.float64, device=device) / quarter)

    def encode(pos: torch.Tensor) -> torch.Tensor:
        angles = pos.to(torch.float64)[:, None] * omega[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=1).float()

    emb_u = encode(xs)[None, :, :].expand(height, width, -1)  # varies along x
    emb_v = encode(ys)[:, None, :].expand(height, width, -1)  # varies along y
    return torch.cat([emb_u, emb_v], dim=-1).permute(2, 0, 1).to(dtype)


class ResidualConvUnit(nn.Module):
    """relu → conv3×3 → relu → conv3×3, plus the skip. As in the reference DPT, the first relu acts
    in place on the input, so the skip carries relu(x)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None, size: Sequence[int] | None = None) -> torch.Tensor:
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Scratch(nn.Module):
    def __init__(self, in_channels: Sequence[int], features: int) -> None:
        super().__init__()
        for k, ch in enumerate(in_channels, start=1):
            setattr(self, f"layer{k}_rn", nn.Conv2d(ch, features, 3, padding=1, bias=False))
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)


class DPTHead(nn.Module):
    """`forward(layers {i: [B, S, P, 2C]}, image_hw, patch_start_idx) -> (pred [B, S, H, W, D], conf [B, S, H, W])`."""

    def __init__(self, dim_in: int, patch_size: int, output_dim: int, activation: str, config: DPTHeadConfig) -> None:
        super().__init__()
        oc = config.out_channels
        self.config = config
        self.patch_size = patch_size
        self.activation = activation
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, ch, 1) for ch in oc)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = _Scratch(oc, config.features)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(config.features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, output_dim, 1)
        )

    def _add_pos(self, x: torch.Tensor, aspect: float) -> torch.Tensor:
        emb = uv_position_embedding(x.shape[-2], x.shape[-1], x.shape[1], aspect, x.dtype, x.device)
        return x + 0.1 * emb

    def _forward_chunk(self, tokens: list[torch.Tensor], image_hw: tuple[int, int]) -> torch.Tensor:
        h, w = image_hw
        grid_h, grid_w = h // self.patch_size, w // self.patch_size
        aspect = w / h
        maps = []
        for k, x in enumerate(tokens):
            n = x.shape[0]
            # channels-last maps: oneDNN's convolutions run ~2× faster on them on CPU
            x = self.norm(x).reshape(n, grid_h, grid_w, -1).permute(0, 3, 1, 2)
            x = self._add_pos(self.projects[k](x), aspect)
            maps.append(self.resize_layers[k](x))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{k}_rn")(m) for k, m in enumerate(maps, start=1))
        out = s.refinenet4(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        out = s.refinenet1(out, l1)
        out = s.output_conv1(out)
        out = F.interpolate(out, size=(grid_h * self.patch_size, grid_w * self.patch_size), mode="bilinear", align_corners=True)
        out = self._add_pos(out, aspect)
        return s.output_conv2(out)

    def forward(
        self, layers: dict[int, torch.Tensor], image_hw: tuple[int, int], patch_start_idx: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        chosen = [layers[i][:, :, patch_start_idx:] for i in self.config.intermediate_layer_idx]
        b, s = chosen[0].shape[:2]
        flat = [x.reshape(b * s, x.shape[2], x.shape[3]) for x in chosen]
        step = self.config.frames_chunk_size or b * s
        raw = torch.cat([self._forward_chunk([x[i : i + step] for x in flat], image_hw) for i in range(0, b * s, step)])
        raw = raw.permute(0, 2, 3, 1)
        pred, conf = raw[..., :-1], raw[..., -1]
        if self.activation == "exp":
            pred = torch.exp(pred)
        elif self.activation == "inv_log":
            pred = torch.sign(pred) * torch.expm1(pred.abs())
        else:
            raise ValueError(f"unknown DPT activation {self.activation!r}")
        conf = 1 + conf.exp()
        return pred.reshape(b, s, *pred.shape[1:]), conf.reshape(b, s, *conf.shape[1:])


class CameraTrunkCache:
    """Streaming cache of one camera-trunk block (StreamVGGT): raw K/V `[B, H, entries, hd]`, one
    entry appended per refinement iteration of every frame."""

    def __init__(self) -> None:
        self.k: torch.Tensor | None = None
        self.v: torch.Tensor | None = None

    def extend(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.k = k if self.k is None else torch.cat([self.k, k], dim=2)
        self.v = v if self.v is None else torch.cat([self.v, v], dim=2)
        return self.k, self.v

    @property
    def nbytes(self) -> int:
        return 0 if self.k is None else 2 * self.k.numel() * self.k.element_size()


class CameraHead(nn.Module):
    """`forward(camera_tokens [B, S, 2C], causal, caches) -> list of pose encodings [B, S, 9]` (one per iteration).

    Streaming passes `caches[iteration][block]` (`CameraTrunkCache`s). Separate caches per
    iteration reproduce the frame-causal batch forward exactly; StreamVGGT's inference shares one
    cache per block across the iterations, so a frame's later iterations also see its earlier ones
    (pass the same list for every iteration to reproduce that).
    """

    def __init__(self, dim_in: int, config: CameraHeadConfig) -> None:
        super().__init__()
        self.config = config
        self.trunk = nn.Sequential(
            *(Block(dim_in, config.num_heads, config.mlp_ratio, config.init_values) for _ in range(config.trunk_depth))
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, 9))
        self.embed_pose = nn.Linear(9, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, 9)

    def forward(
        self,
        camera_tokens: torch.Tensor,
        causal: bool = False,
        caches: Sequence[Sequence[CameraTrunkCache]] | None = None,
    ) -> list[torch.Tensor]:
        b, s, _ = camera_tokens.shape
        tokens = self.token_norm(camera_tokens)
        mask = torch.ones(s, s, dtype=torch.bool, device=tokens.device).tril() if causal else None
        pose = None
        poses = []
        for iteration in range(self.config.num_iterations):
            pose_in = self.empty_pose_tokens.expand(b, s, -1) if pose is None else pose.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(pose_in)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            for j, block in enumerate(self.trunk):
                x = block(x, mask=mask, cache=None if caches is None else caches[iteration][j])
            delta = self.pose_branch(self.trunk_norm(x))
            pose = delta if pose is None else pose + delta
            poses.append(torch.cat([pose[..., :7], F.relu(pose[..., 7:])], dim=-1))
        return poses
