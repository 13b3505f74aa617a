"""The policy's configuration (saved as the checkpoint's `config.json`, loaded strictly)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adageovln.config import closest_key_error
from adageovln.fusion import FusionConfig

POLICY_CONFIG = "config.json"
DTYPES = ("float32", "bfloat16", "float16")


@dataclass
class PolicyConfig:
    """What to build a policy from.

    - `vlm_preset`: the preset it came from (`tiny`, `small`, `full`) or `custom`.
    - `vlm`: the complete `Qwen3_5Config` dictionary (the architecture, rebuilt exactly on load).
    - `fusion`: the `FusionConfig` dictionary.
    - GFM (frozen, never trained here), one of: `gfm_included` (weights in the folder's `gfm/`,
      for small models), `gfm_path` (a GFM checkpoint folder referenced by path, e.g. VGGT-1B),
      or `gfm_preset` alone (a randomly initialised GFM of that preset; tests and benchmarks).
    - `dtype`: parameter dtype of VLM and fusion.
    """

    vlm_preset: str
    vlm: dict
    fusion: dict
    gfm_preset: str | None = None
    gfm_path: str | None = None
    gfm_included: bool = False
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"PolicyConfig.dtype must be one of {DTYPES}, got {self.dtype!r}")
        FusionConfig.from_dict(self.fusion)  # validate early

    @property
    def fusion_config(self) -> FusionConfig:
        return FusionConfig.from_dict(self.fusion)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        valid = [f.name for f in dataclasses.fields(cls)]
        for key in data:
            if key not in valid:
                raise closest_key_error("PolicyConfig", key, valid)
        return cls(**data)

    def save(self, folder: str | Path) -> None:
        (Path(folder) / POLICY_CONFIG).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, folder: str | Path) -> PolicyConfig:
        path = Path(folder) / POLICY_CONFIG
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found; is {folder} an AdaGeoVLN policy checkpoint?")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc}); expected a PolicyConfig dictionary") from exc
        return cls.from_dict(data)
