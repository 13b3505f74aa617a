"""Loading and saving VGGT checkpoints in the official layout.

Accepted inputs (local only, nothing is downloaded):
- a folder with `model.safetensors` (+ optional `config.json`) or `model.pt` / `model.pth`;
- a `.safetensors`, `.pt` or `.pth` file.

`model.pt` is the official plain state dict (read with `torch.load(weights_only=True, mmap=True)`);
`model.safetensors` is read with safetensors. `config.json` is either ours (a `VGGTConfig`
dictionary) or upstream's hub-mixin one (only `img_size`, `patch_size`, `embed_dim`, `enable_*`
keys), which means the official VGGT-1B architecture. Without a config the `vggt-1b` preset is used.

Weights are cast tensor by tensor into a model built on the meta device, so loading in bf16 never
materialises an fp32 copy of the whole model. The official track head is not implemented: its
`track_head.*` keys are skipped, with one warning. Any other missing, unexpected or mis-shaped key
is one error that lists them.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from adageovln.errors import CheckpointError, CheckpointNotFound
from adageovln.geometry.config import VGGTConfig
from adageovln.geometry.model import HEADS, VGGT

UPSTREAM_CONFIG_KEYS = {"img_size", "patch_size", "embed_dim", "enable_camera", "enable_point", "enable_depth", "enable_track"}
SKIPPED_PREFIXES = ("track_head.",)


def _resolve(path: Path) -> tuple[Path, Path | None]:
    """(weights file, config.json or None)."""
    if not path.exists():
        raise CheckpointNotFound(f"VGGT checkpoint {path} does not exist; pass a folder with model.safetensors or model.pt")
    if path.is_dir():
        for name in ("model.safetensors", "model.pt", "model.pth"):
            if (path / name).is_file():
                config = path / "config.json"
                return path / name, config if config.is_file() else None
        raise CheckpointNotFound(f"{path} holds no model.safetensors, model.pt or model.pth")
    if path.suffix not in (".safetensors", ".pt", ".pth"):
        raise CheckpointError(f"{path}: unknown checkpoint type {path.suffix!r}; use .safetensors, .pt or .pth")
    config = path.parent / "config.json"
    return path, config if config.is_file() else None


def read_config(config_file: Path | None) -> VGGTConfig:
    """The architecture described by a checkpoint's config.json (ours or upstream's)."""
    if config_file is None:
        return VGGTConfig.preset("vggt-1b")
    try:
        data = json.loads(config_file.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{config_file}: not valid JSON ({exc})") from exc
    if isinstance(data, dict) and data and set(data) <= UPSTREAM_CONFIG_KEYS:
        config = VGGTConfig.preset("vggt-1b")
        if data.get("embed_dim", 1024) != 1024 or data.get("patch_size", 14) != 14:
            raise CheckpointError(
                f"{config_file}: upstream config with embed_dim {data.get('embed_dim')} / patch_size "
                f"{data.get('patch_size')}; only the official 1024 / 14 architecture has this format. "
                "Write our VGGTConfig JSON (VGGTConfig.save) for other sizes."
            )
        for head in HEADS:
            setattr(config, f"enable_{head}", bool(data.get(f"enable_{head}", True)))
        return config
    return VGGTConfig.from_dict(data, str(config_file))


def _iter_tensors(weights: Path) -> Iterator[tuple[str, torch.Tensor]]:
    try:
        if weights.suffix == ".safetensors":
            with safe_open(str(weights), framework="pt") as f:
                for key in f.keys():
                    yield key, f.get_tensor(key)
            return
        state = torch.load(str(weights), map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # corrupt or truncated files raise many types; report one clear error
        raise CheckpointError(
            f"{weights}: cannot read the checkpoint ({type(exc).__name__}: {exc}). The file is corrupt, "
            "truncated or not a state dict; re-copy it from the official release."
        ) from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{weights}: expected a plain state dict of tensors (the official model.pt)")
    yield from state.items()


def load_vggt(
    path: str | Path,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
    heads: Iterable[str] | None = None,
    config: VGGTConfig | None = None,
) -> VGGT:
    """Load a local VGGT checkpoint into `dtype` on `device`.

    `heads` limits which heads are built and loaded (e.g. `("depth", "point")`: the camera head's
    keys are then skipped); `config` overrides the checkpoint's config.json.
    """
    weights, config_file = _resolve(Path(path))
    config = config or read_config(config_file)
    if heads is not None:
        heads = set(heads)
        unknown = heads - set(HEADS)
        if unknown:
            raise ValueError(f"unknown heads {sorted(unknown)}; choose from {HEADS}")
        for head in HEADS:
            setattr(config, f"enable_{head}", getattr(config, f"enable_{head}") and head in heads)
    skipped_prefixes = SKIPPED_PREFIXES + tuple(f"{h}_head." for h in HEADS if not getattr(config, f"enable_{h}"))

    with torch.device("meta"):
        model = VGGT(config)
    expected = model.state_dict()
    loaded: dict[str, torch.Tensor] = {}
    unexpected, misshaped, skipped = [], [], 0
    for key, tensor in _iter_tensors(weights):
        if key.startswith(skipped_prefixes):
            skipped += key.startswith(SKIPPED_PREFIXES)
            continue
        if key not in expected:
            unexpected.append(key)
        elif tuple(tensor.shape) != tuple(expected[key].shape):
            misshaped.append(f"{key}: checkpoint {tuple(tensor.shape)} vs model {tuple(expected[key].shape)}")
        else:
            loaded[key] = tensor.to(device=device, dtype=dtype if tensor.is_floating_point() else tensor.dtype)
    missing = sorted(set(expected) - set(loaded) - {k.split(': ')[0] for k in misshaped})
    if missing or unexpected or misshaped:
        lines = [f"{weights} does not match the VGGT architecture ({len(expected)} keys expected):"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                shown = items[:20] + ([f"... and {len(items) - 20} more"] if len(items) > 20 else [])
                lines.append(f"  {title} ({len(items)}): " + ", ".join(shown))
        lines.append("Check that the config (config.json or `config=`) describes this checkpoint.")
        raise CheckpointError("\n".join(lines))
    if skipped:
        warnings.warn(f"{weights}: skipped {skipped} track_head.* keys (the track head is not implemented)", stacklevel=2)
    model.load_state_dict(loaded, strict=True, assign=True)
    model.aggregator.reset_buffers(device)
    return model.eval()


def save_vggt(model: VGGT, folder: str | Path) -> None:
    """Write `config.json` (our VGGTConfig) and `model.safetensors` (official key names)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    tmp = folder / "model.safetensors.tmp"
    save_file(state, str(tmp))
    tmp.replace(folder / "model.safetensors")
    model.config.save(folder / "config.json")
