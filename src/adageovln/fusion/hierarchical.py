"""Hierarchical fusion: one branch per (depth, layer) site, and its injection into decoder layers.

Injection (eq. 6) is a forward hook on decoder layer L_k that adds Δ to the layer's output rows
at image-token positions only; text rows are untouched at L_k and change downstream only
through attention. The hook works the same for a whole training batch (every frame of every
sample) and for one chunk of a streaming prompt fed on top of a KV cache: the caller says which
rows of the current input are image tokens, and gives the Δ rows in the same order.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import nn

from adageovln.fusion.branch import FusionBranch
from adageovln.fusion.config import FusionConfig


def site_key(depth: int, layer: int) -> str:
    return f"g{depth}_l{layer}"


@dataclass
class InjectionPlan:
    """What to add after each decoder layer for one forward call.

    `rows: (batch_index [N], position_index [N])` of the image tokens in the current input, in
    the order of `deltas[layer]: [N, D]` (row-major over batch, then sequence position).
    """

    rows: tuple[torch.Tensor, torch.Tensor]
    deltas: dict[int, torch.Tensor]

    @classmethod
    def from_mask(cls, image_mask: torch.Tensor, deltas: dict[int, torch.Tensor]) -> InjectionPlan:
        """`image_mask: bool [B, T]` of image-token positions; `deltas[layer]: [N, D]`, N = mask.sum()."""
        b, t = image_mask.nonzero(as_tuple=True)
        for layer, delta in deltas.items():
            if delta.shape[0] != b.numel():
                raise ValueError(
                    f"fusion: {delta.shape[0]} geometry tokens for layer {layer} but the input holds "
                    f"{b.numel()} image tokens; every image in the prompt needs its frame's GFM features"
                )
        return cls(rows=(b, t), deltas=deltas)


class HierarchicalFusion(nn.Module):
    """All fusion branches of one mapping (`FusionConfig.sites`)."""

    def __init__(self, config: FusionConfig) -> None:
        super().__init__()
        self.config = config
        gate_hidden = config.gate_hidden or config.feature_dim
        self.branches = nn.ModuleDict(
            {
                site_key(d, k): FusionBranch(
                    config.feature_dim,
                    config.hidden_size,
                    config.adapter_hidden,
                    gate_hidden,
                    eps=config.rms_eps,
                    scale_init=config.scale_init,
                )
                for d, k in config.sites
            }
        )

    @property
    def sites(self) -> tuple[tuple[int, int], ...]:
        return self.config.sites

    def deltas(
        self,
        features: dict[int, torch.Tensor],
        grid_h: int,
        grid_w: int,
        projections: dict[str, torch.Tensor] | None = None,
    ) -> dict[int, torch.Tensor]:
        """Δ per decoder layer, summed over the sites that target it.

        `features[depth]: [F, grid_h * grid_w, 2C]` for F frames → `{layer: [F * grid_h * grid_w / 4, D]}`
        with frame-major rows (frame 0's merged tokens first), i.e. the order of those frames'
        image tokens in the prompt. `projections[site_key]: [F, grid_h * grid_w / 4, D]`: Φ of that
        site's branch on these features, already computed (the relevance encoder's output), reused.
        """
        projections = projections or {}
        unknown = set(projections) - {site_key(d, k) for d, k in self.sites}
        if unknown:
            raise KeyError(f"fusion: projections for {sorted(unknown)}, but the sites are {[site_key(*s) for s in self.sites]}")
        out: dict[int, torch.Tensor] = {}
        for depth, layer in self.sites:
            if depth not in features:
                raise KeyError(
                    f"fusion site G{depth}→L{layer} needs GFM depth {depth}; got depths {sorted(features)}"
                )
            key = site_key(depth, layer)
            delta = self.branches[key](features[depth], grid_h, grid_w, projections.get(key))
            delta = delta.reshape(-1, delta.shape[-1])
            out[layer] = delta if layer not in out else out[layer] + delta
        return out

    def relevance_encoder(self, grid_h: int, grid_w: int, depth: int = 11, keep_last: bool = False) -> RelevanceEncoder:
        """u = Φ_depth(Group2x2(RMSNorm(G^depth))) before gating and scaling, for retention, from the
        first branch reading `depth` (see `RelevanceEncoder`)."""
        branches = [k for d, k in self.sites if d == depth]
        if not branches:
            raise ValueError(
                f"the relevance encoder needs a fusion branch reading depth {depth} (Φ_{depth}); "
                f"this mapping has sites {list(self.sites)}. Use a mapping such as 'hierarchical'."
            )
        key = site_key(depth, branches[0])
        return RelevanceEncoder(self.branches[key], key, grid_h, grid_w, keep_last)

    @contextmanager
    def inject(self, decoder_layers: nn.ModuleList, plan: InjectionPlan | None) -> Iterator[None]:
        """Within the block, decoder layer k's output gains `plan.deltas[k]` at the plan's rows.

        Thread-safe: each target layer carries one persistent hook that reads the plan of the
        calling thread, so concurrent forward passes (one per serving session) never see each
        other's geometry.
        """
        if plan is None or not plan.deltas:
            yield
            return
        for layer in plan.deltas:
            if layer >= len(decoder_layers):
                raise ValueError(f"fusion targets decoder layer {layer} but the VLM has {len(decoder_layers)} layers")
            _install_hook(decoder_layers[layer], layer)
        previous = getattr(_ACTIVE, "plan", None)
        _ACTIVE.plan = plan
        try:
            yield
        finally:
            _ACTIVE.plan = previous


class RelevanceEncoder:
    """u = Φ(Group2x2(RMSNorm(G))) of one fusion branch (`site`), before gating and scaling.

    Called with patch tokens `[grid_h * grid_w, 2C]` (row-major) it returns
    `[(grid_h // 2) * (grid_w // 2), D]` float32 in row-major group order (see `group_2x2`), without
    gradient. With `keep_last`, the last output is also kept in the branch's dtype until `take()`,
    so that the fusion Δ of the same frame reuses it instead of running Φ a second time
    (`HierarchicalFusion.deltas(..., projections={encoder.site: ...})`).
    """

    def __init__(self, branch: FusionBranch, site: str, grid_h: int, grid_w: int, keep_last: bool = False) -> None:
        self.branch, self.site, self.grid_h, self.grid_w = branch, site, grid_h, grid_w
        self.keep_last = keep_last
        self._last: torch.Tensor | None = None

    def __call__(self, patch_tokens: torch.Tensor) -> torch.Tensor:
        if patch_tokens.dim() != 2:
            raise ValueError(f"relevance encoder: expected [grid_h * grid_w, 2C], got {tuple(patch_tokens.shape)}")
        with torch.no_grad():
            u = self.branch.project(patch_tokens.to(self.branch.norm.weight.device), self.grid_h, self.grid_w)
        if self.keep_last:
            self._last = u
        return u.float()

    def take(self) -> torch.Tensor | None:
        """The output of the last call in the branch's dtype (None if none since the last take), then forget it."""
        u, self._last = self._last, None
        return u


_ACTIVE = threading.local()  # the injection plan of the forward pass running in this thread


def _install_hook(module: nn.Module, layer: int) -> None:
    """Give `module` (decoder layer `layer`) its injection hook, once."""
    if getattr(module, "_adageovln_fusion_layer", None) == layer:
        return

    def hook(module, args, output):
        plan = getattr(_ACTIVE, "plan", None)
        if plan is None or layer not in plan.deltas:
            return output
        b, t = plan.rows
        hidden = output[0] if isinstance(output, tuple) else output
        delta = plan.deltas[layer]
        added = hidden.index_put((b.to(hidden.device), t.to(hidden.device)), delta.to(hidden), accumulate=True)
        return (added, *output[1:]) if isinstance(output, tuple) else added

    module.register_forward_hook(hook)
    module._adageovln_fusion_layer = layer
