"""Compact copies of trained checkpoints (for shipping in the repository).

`export_checkpoint` copies a policy folder (save_pretrained layout, with its `gfm/`) and stores
every floating-point weight in float16: half the bytes. Loading is unchanged: both
`AdaGeoVLNPolicy.from_pretrained` and `VGGT.from_pretrained` cast the stored tensors into the
model's dtype (float32 by default), so the exported model computes in float32 with weights rounded
to float16 (relative rounding ≤ 2^-11).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16}


def export_checkpoint(source: str | Path, target: str | Path, dtype: str = "float16") -> dict[str, int]:
    """Copy `source` to `target` with `*.safetensors` weights in `dtype`; returns bytes before/after."""
    source, target = Path(source), Path(target)
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if not (source / "config.json").is_file():
        raise FileNotFoundError(f"{source} is not a checkpoint folder (no config.json)")
    if target.exists():
        raise FileExistsError(f"{target} exists; remove it or choose another folder")
    tmp = target.with_name(target.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(source, tmp, ignore=shutil.ignore_patterns("*.tmp"))
    before = after = 0
    for path in sorted(tmp.rglob("*.safetensors")):
        before += path.stat().st_size
        tensors = load_file(str(path))
        save_file({k: v.to(DTYPES[dtype]) if v.is_floating_point() else v for k, v in tensors.items()}, str(path))
        after += path.stat().st_size
    tmp.rename(target)
    return {"weights_bytes_before": before, "weights_bytes_after": after}
