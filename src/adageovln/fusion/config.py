"""Configuration of the hierarchical GFM→VLM fusion and the named depth→layer mappings.

A mapping is a list of fusion sites `(depth, layer)`: the GFM aggregator output at `depth` (G^depth)
is projected and added after decoder layer `layer` (L_layer) at image-token positions. Named
mappings (paper Table III):

- `none`: no site (geometry-free policy);
- `single_deep`: G²³→L₂;
- `deep_x3`: G²³→L₀, L₁, L₂ (the matched control: same sites as hierarchical, one depth);
- `hierarchical`: G¹¹→L₀, G¹⁷→L₁, G²³→L₂ (ours, eq. 2).

Each site has its own branch (RMSNorm, adapter Φ, gate Γ, scale s), so `deep_x3` has as many
parameters as `hierarchical` and differs only in which representation feeds each site.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from adageovln.config import config_from_dict, preset_lookup

MAPPINGS: dict[str, tuple[tuple[int, int], ...]] = {
    "none": (),
    "single_deep": ((23, 2),),
    "deep_x3": ((23, 0), (23, 1), (23, 2)),
    "hierarchical": ((11, 0), (17, 1), (23, 2)),
}


def resolve_mapping(mapping: str | list | tuple) -> tuple[tuple[int, int], ...]:
    """Fusion sites of a named mapping or of an explicit list of `(depth, layer)` pairs."""
    if isinstance(mapping, str):
        return preset_lookup(MAPPINGS, mapping, "fusion mapping", " or give explicit (depth, layer) pairs")
    sites = []
    for pair in mapping:
        if len(pair) != 2 or not all(isinstance(v, int) and v >= 0 for v in pair):
            raise ValueError(f"fusion mapping entry {pair!r} must be a (depth, layer) pair of non-negative ints")
        sites.append((int(pair[0]), int(pair[1])))
    if len(set(sites)) != len(sites):
        raise ValueError(f"fusion mapping {list(mapping)!r} repeats a (depth, layer) site")
    return tuple(sites)


@dataclass
class FusionConfig:
    """Dimensions of every fusion branch (eqs. 3–6).

    - `feature_dim`: 2C, the GFM feature width (2048 for VGGT-1B, 192 `small`, 64 `tiny`).
    - `hidden_size`: D, the VLM decoder width (2560 for Qwen3.5-4B).
    - `adapter_hidden`: Φ's hidden width (4096 in the paper).
    - `gate_hidden`: Γ's hidden width; None means `feature_dim` (2048 in the paper).
    - `scale_init`: initial s_m. 0 makes every branch a no-op at initialisation, so a pretrained
      VLM starts unchanged, while Φ keeps its random (non-zero) weights: the relevance encoder
      u = Φ_11(Z) that navigation retention reads is informative from the first step, which a
      zero-initialised last Φ layer would not be. s_m receives gradient at once and Φ, Γ from
      the first update on.
    """

    feature_dim: int
    hidden_size: int
    mapping: str | tuple = "hierarchical"
    adapter_hidden: int = 4096
    gate_hidden: int | None = None
    rms_eps: float = 1e-6
    scale_init: float = 0.0
    sites: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.mapping, str):
            self.mapping = tuple(tuple(p) for p in self.mapping)
        self.sites = resolve_mapping(self.mapping)
        for name in ("feature_dim", "hidden_size", "adapter_hidden"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"FusionConfig.{name} must be positive, got {getattr(self, name)}")
        if self.gate_hidden is not None and self.gate_hidden <= 0:
            raise ValueError(f"FusionConfig.gate_hidden must be positive or None, got {self.gate_hidden}")

    @property
    def depths(self) -> tuple[int, ...]:
        """GFM depths read by at least one site, ascending."""
        return tuple(sorted({d for d, _ in self.sites}))

    @property
    def layers(self) -> tuple[int, ...]:
        """Decoder layers that receive at least one site, ascending."""
        return tuple(sorted({k for _, k in self.sites}))

    def to_dict(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        if not isinstance(data["mapping"], str):
            data["mapping"] = [list(p) for p in data["mapping"]]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "FusionConfig") -> FusionConfig:
        """Strict and typed (`adageovln.config.config_from_dict`)."""
        return config_from_dict(cls, data, where)
