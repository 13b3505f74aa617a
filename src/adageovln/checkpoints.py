"""Where a policy checkpoint is, and what identifies one (stdlib only, so the CLI stays fast).

The shipped small checkpoint (the main job's policy) is found, in order, at:
1. `$ADAGEOVLN_CHECKPOINT` (a policy folder), if set;
2. `adageovln/shipped_checkpoints/small` inside the installed package (a wheel ships it there);
3. `checkpoints/small` of the checkout the package is imported from (an editable install or
   `PYTHONPATH=src`),
so `adageovln eval` finds it from any working directory.

`checkpoint_digest(folder)` is the sha256 of the files that make up a checkpoint (every file under
the folder but its `*.md` notes, by relative path and content): two paths to the same checkpoint,
or two copies of it, have the same digest, and a retrained checkpoint a different one.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from adageovln.errors import CheckpointError, CheckpointNotFound

CHECKPOINT_ENV = "ADAGEOVLN_CHECKPOINT"
SHIPPED_NAME = "small"
_PACKAGE = Path(__file__).resolve().parent
_DIGESTS: dict[tuple, str] = {}


def shipped_candidates() -> list[Path]:
    """Where the shipped checkpoint is looked for, in order (see the module docstring)."""
    if os.environ.get(CHECKPOINT_ENV):
        return [Path(os.environ[CHECKPOINT_ENV]).expanduser()]
    return [_PACKAGE / "shipped_checkpoints" / SHIPPED_NAME, _PACKAGE.parent.parent / "checkpoints" / SHIPPED_NAME]


def shipped_checkpoint() -> Path:
    """The shipped small checkpoint's folder (absolute), or a CheckpointNotFound saying how to fix it."""
    candidates = shipped_candidates()
    for folder in candidates:
        if (folder / "config.json").is_file():
            return folder.resolve()
    if os.environ.get(CHECKPOINT_ENV):
        raise CheckpointNotFound(f"${CHECKPOINT_ENV}={candidates[0]} holds no policy checkpoint (no config.json); "
                                 f"point it at a folder written by AdaGeoVLNPolicy.save_pretrained, or unset it")
    raise CheckpointNotFound(
        "the shipped small checkpoint is not installed with this package (looked in "
        + ", ".join(str(c) for c in candidates)
        + f"); set {CHECKPOINT_ENV}=PATH or pass --checkpoint PATH to a folder written by AdaGeoVLNPolicy.save_pretrained"
    )


def resolve_checkpoint(checkpoint: str | os.PathLike | None) -> Path:
    """The absolute folder of `checkpoint` (None: the shipped one); a CheckpointNotFound if it
    is not a policy folder."""
    if checkpoint is None:
        return shipped_checkpoint()
    folder = Path(checkpoint).expanduser().resolve()
    if not (folder / "config.json").is_file():
        what = "does not exist" if not folder.exists() else "holds no config.json"
        raise CheckpointNotFound(
            f"checkpoint folder {checkpoint} {what}; pass --checkpoint PATH to a folder written by "
            f"AdaGeoVLNPolicy.save_pretrained, or leave --checkpoint out for the shipped small checkpoint"
        )
    return folder


def checkpoint_digest(folder: str | os.PathLike) -> str:
    """sha256 (hex) of the checkpoint's files (relative path and bytes of each, `*.md` left out).
    Memoised per process on the files' sizes and modification times."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix != ".md")
    if not files:
        raise CheckpointError(f"checkpoint folder {folder} holds no files")
    key = (str(folder), *((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files))
    if key not in _DIGESTS:
        digest = hashlib.sha256()
        for path in files:
            digest.update(f"{path.relative_to(folder).as_posix()}\0{path.stat().st_size}\0".encode())
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
        _DIGESTS[key] = digest.hexdigest()
    return _DIGESTS[key]


def check_safetensors(path: str | os.PathLike) -> None:
    """A CheckpointError naming `path` unless it is a complete safetensors file (its header is
    read and checked against the file's size; no tensor is loaded)."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFound(f"{path} not found; the checkpoint is incomplete (copy it again or retrain it)")
    try:
        with safe_open(str(path), framework="pt"):
            pass
    except SafetensorError as exc:
        raise CheckpointError(f"{path} is not a complete safetensors file ({exc}); the checkpoint is damaged: "
                              "copy it again or retrain it") from None


def untied(state: dict) -> dict:
    """A state dict (`{name: torch.Tensor}`) without the entries that share storage with an earlier
    one (tied embeddings), as safetensors' save_model drops them."""
    seen, out = set(), {}
    for key, tensor in state.items():
        ptr = (tensor.untyped_storage().data_ptr(), tensor.storage_offset(), tuple(tensor.shape))
        if ptr in seen:
            continue
        seen.add(ptr)
        out[key] = tensor
    return out
