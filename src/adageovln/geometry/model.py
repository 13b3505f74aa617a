"""VGGT: the aggregator and its heads, wired as upstream (`aggregator`, `camera_head`,
`depth_head`, `point_head`; the track head is not implemented and its checkpoint keys are skipped).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch
from torch import nn

from adageovln.geometry.aggregator import Aggregator
from adageovln.geometry.config import VGGTConfig
from adageovln.geometry.heads import CameraHead, DPTHead

HEADS = ("camera", "depth", "point")


class VGGT(nn.Module):
    """Visual Geometry Grounded Transformer.

    `forward(images: float [B, S, 3, H, W] or [S, 3, H, W] in [0, 1])` returns upstream's names:
    `pose_enc [B, S, 9]`, `pose_enc_list` (4 × [B, S, 9]), `depth [B, S, H, W, 1]`,
    `depth_conf [B, S, H, W]`, `world_points [B, S, H, W, 3]`, `world_points_conf [B, S, H, W]`,
    and, when `depths` is given, `features {i: [B, S, P, 2C]}` with P = 5 + grid_h·grid_w.
    H and W must be multiples of the patch size (14).
    """

    def __init__(self, config: VGGTConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or VGGTConfig()
        dim = config.feature_dim
        self.aggregator = Aggregator(config)
        self.camera_head = CameraHead(dim, config.camera_head) if config.enable_camera else None
        self.point_head = (
            DPTHead(dim, config.patch_size, 4, "inv_log", config.dpt) if config.enable_point else None
        )
        self.depth_head = DPTHead(dim, config.patch_size, 2, "exp", config.dpt) if config.enable_depth else None

    @classmethod
    def from_preset(cls, name: str) -> VGGT:
        return cls(VGGTConfig.preset(name))

    @classmethod
    def random(
        cls, config: VGGTConfig | str, dtype: torch.dtype = torch.float32, device: str = "cpu", seed: int = 0
    ) -> VGGT:
        """A randomly initialised model built directly in `dtype` (no float32 copy of the whole
        model): linear/conv weights N(0, 0.02²), zero biases, unit LayerNorms, LayerScale at its
        init value, special tokens N(0, 1). For benchmarks and tests of the real dimensions."""
        from adageovln.geometry.layers import LayerScale

        config = VGGTConfig.preset(config) if isinstance(config, str) else config
        with torch.device("meta"):
            model = cls(config)
        model = model.to_empty(device=device).to(dtype)
        generator = torch.Generator(device=device).manual_seed(seed)
        with torch.no_grad():
            for name, module in model.named_modules():
                if isinstance(module, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
                    module.weight.normal_(0.0, 0.02, generator=generator)
                    if module.bias is not None:
                        module.bias.zero_()
                elif isinstance(module, nn.LayerNorm) and module.weight is not None:
                    module.weight.fill_(1.0)
                    module.bias.zero_()
                elif isinstance(module, LayerScale):
                    init = config.dino.init_values if name.startswith("aggregator.patch_embed") else config.init_values
                    module.gamma.fill_(init)
            for param in (model.aggregator.camera_token, model.aggregator.register_token):
                param.normal_(0.0, 1.0, generator=generator)
            if config.patch_embed == "dinov2":
                dino = model.aggregator.patch_embed
                for param in (dino.pos_embed, dino.cls_token, dino.register_tokens, dino.mask_token):
                    param.normal_(0.0, 0.02, generator=generator)
            if model.camera_head is not None:
                model.camera_head.empty_pose_tokens.zero_()
        model.aggregator.reset_buffers(device)
        return model.eval()

    @classmethod
    def from_pretrained(cls, path: str | Path, dtype: torch.dtype = torch.float32, device: str = "cpu", **kwargs) -> VGGT:
        """Load a local official checkpoint (see `adageovln.geometry.checkpoint.load_vggt`)."""
        from adageovln.geometry.checkpoint import load_vggt

        return load_vggt(path, dtype=dtype, device=device, **kwargs)

    def save_pretrained(self, folder: str | Path) -> None:
        """Write `config.json` + `model.safetensors` (official key names) to `folder`."""
        from adageovln.geometry.checkpoint import save_vggt

        save_vggt(self, folder)

    def head(self, name: str) -> nn.Module:
        module = {"camera": self.camera_head, "depth": self.depth_head, "point": self.point_head}[name]
        if module is None:
            raise ValueError(f"this VGGT was built without its {name} head (enable_{name}=False)")
        return module

    def check_heads(self, heads: Iterable[str]) -> tuple[str, ...]:
        heads = tuple(heads)
        for name in heads:
            if name not in HEADS:
                raise ValueError(f"unknown head {name!r}; choose from {HEADS}")
            self.head(name)
        return heads

    def layers_needed(self, heads: Iterable[str], depths: Iterable[int]) -> set[int]:
        """Aggregator layers whose outputs the given heads and requested depths read."""
        needed = set(depths)
        for depth in needed:
            if not 0 <= depth < self.config.depth:
                raise ValueError(f"aggregator depth {depth} out of range [0, {self.config.depth})")
        heads = set(heads)
        if heads & {"depth", "point"}:
            needed |= set(self.config.dpt.intermediate_layer_idx)
        if "camera" in heads:
            needed.add(self.config.depth - 1)
        return needed

    def run_heads(
        self,
        layers: dict[int, torch.Tensor],
        image_hw: tuple[int, int],
        heads: Iterable[str],
        causal: bool = False,
        camera_caches=None,
    ) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """Apply the requested heads to aggregator outputs `{i: [B, S, P, 2C]}`."""
        out: dict[str, torch.Tensor | list[torch.Tensor]] = {}
        start = self.aggregator.patch_start_idx
        heads = set(heads)
        if "camera" in heads:
            camera_tokens = layers[self.config.depth - 1][:, :, 0]
            poses = self.head("camera")(camera_tokens, causal=causal, caches=camera_caches)
            out["pose_enc"], out["pose_enc_list"] = poses[-1], poses
        if "depth" in heads:
            out["depth"], out["depth_conf"] = self.head("depth")(layers, image_hw, start)
        if "point" in heads:
            out["world_points"], out["world_points_conf"] = self.head("point")(layers, image_hw, start)
        return out

    def default_heads(self) -> tuple[str, ...]:
        return tuple(name for name in HEADS if getattr(self, f"{name}_head") is not None)

    def forward(
        self,
        images: torch.Tensor,
        causal: bool = False,
        heads: Iterable[str] | None = None,
        depths: Iterable[int] = (),
    ) -> dict:
        """Batch forward; bidirectional global attention, or frame-causal with `causal=True`."""
        if images.dim() == 4:
            images = images.unsqueeze(0)
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, S, 3, H, W] or [S, 3, H, W], got {tuple(images.shape)}")
        heads = self.check_heads(self.default_heads() if heads is None else heads)
        depths = tuple(depths)
        layers, _ = self.aggregator(images, causal=causal, keep_layers=self.layers_needed(heads, depths))
        out = self.run_heads(layers, tuple(images.shape[-2:]), heads, causal=causal)
        if depths:
            out["features"] = {d: layers[d] for d in depths}
        return out
