"""Frozen-GFM features of training trajectories, computed once and cached on disk.

The GFM never trains in SFT, so each trajectory's per-frame outputs are computed once by
streaming it through `GeometryStream` (causal, with the configured retention policy, as at
inference) and stored in safetensors shards:

    {cache}/cache_config.json        FeatureCacheConfig (+ the GFM's fingerprint): must match to reuse
    {cache}/shard_00000.safetensors  tensors "{trajectory id}/g{depth}" float16 [T, grid_h·grid_w, 2C]
                                     (+ "{id}/depth_conf", "{id}/point_conf" [T, H, W] if stored)
    {cache}/index.json               trajectory id -> shard file, written after each shard

Shards are written to a temporary name and renamed, then the index is updated, so an
interrupted build resumes with the trajectories it has not cached yet.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from adageovln.constants import FUSION_DEPTHS
from adageovln.data.trajectories import Trajectories

CACHE_CONFIG = "cache_config.json"
INDEX = "index.json"
DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}


@dataclass
class FeatureCacheConfig:
    """What the cached features are.

    - `depths`: aggregator depths stored (the fusion's, e.g. 11/17/23).
    - `retention` / `retention_kwargs`: the retention policy the stream ran with (a
      `build_retention` name); `full` keeps every frame.
    - `image_size`: the GFM input (H, W) frames are resized to (the processor's `gfm_image_size`).
    - `store_confidences`: also store the depth/point confidence maps.
    - `dtype`: storage dtype; `shard_size`: trajectories per shard.
    """

    depths: tuple[int, ...] = FUSION_DEPTHS
    retention: str = "full"
    retention_kwargs: dict = dataclasses.field(default_factory=dict)
    image_size: tuple[int, int] = (112, 112)
    store_confidences: bool = False
    dtype: str = "float16"
    shard_size: int = 16

    def __post_init__(self) -> None:
        self.depths = tuple(int(d) for d in self.depths)
        self.image_size = tuple(int(v) for v in self.image_size)
        if self.dtype not in DTYPES:
            raise ValueError(f"FeatureCacheConfig.dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}


def gfm_fingerprint(gfm) -> str:
    """sha256 over the GFM's config and weights: a cache is only reused with the same GFM."""
    digest = hashlib.sha256(json.dumps(gfm.config.to_dict(), sort_keys=True).encode())
    for name, tensor in sorted(gfm.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().float().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def _frames(trajectories: Trajectories, key, size: tuple[int, int]) -> torch.Tensor:
    from adageovln.geometry.frames import gfm_frames

    return gfm_frames(np.stack(trajectories.rgb(key)), size)


@torch.no_grad()
def trajectory_features(gfm, frames: torch.Tensor, config: FeatureCacheConfig) -> dict[str, torch.Tensor]:
    """Features of one trajectory streamed frame by frame through `GeometryStream` (as the Agent
    does), `frames: float [T, 3, H, W] in [0, 1]` → {"g{d}": [T, n, 2C], ...}. Streaming computes
    only the causal attention, so for long trajectories it is also cheaper than the masked batch
    forward (with `full` retention both give the same features)."""
    from adageovln.geometry import GeometryStream
    from adageovln.memory import build_retention

    dtype = DTYPES[config.dtype]
    heads = ("depth", "point") if config.store_confidences else ()
    stream = GeometryStream(gfm, retention=build_retention(config.retention, **config.retention_kwargs),
                            depths=config.depths, heads=heads)
    steps = stream.run(frames)
    out = {f"g{d}": torch.stack([s.features[d] for s in steps]).to(dtype) for d in config.depths}
    if config.store_confidences:
        out["depth_conf"] = torch.stack([s.depth_conf for s in steps]).to(dtype)
        out["point_conf"] = torch.stack([s.point_conf for s in steps]).to(dtype)
    return out


class FeatureCache:
    """Read access to a built cache (memory-mapped safetensors shards)."""

    def __init__(self, folder: str | Path) -> None:
        from safetensors import safe_open

        self.folder = Path(folder)
        path = self.folder / CACHE_CONFIG
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found; build the cache first (adageovln cache-features)")
        meta = json.loads(path.read_text())
        self.config = FeatureCacheConfig(**meta["config"])
        self.gfm_fingerprint = meta["gfm_fingerprint"]
        self.index: dict[str, str] = json.loads((self.folder / INDEX).read_text()) if (self.folder / INDEX).is_file() else {}
        self._open = safe_open
        self._handles: dict[str, object] = {}

    def __contains__(self, trajectory_id: str) -> bool:
        return trajectory_id in self.index

    def features(self, trajectory_id: str, frames: list[int] | None = None) -> dict[int, torch.Tensor]:
        """`{depth: float32 [len(frames), n, 2C]}` of one trajectory (all frames by default), read
        from the stored dtype (float32 so that they mix with any autocast dtype downstream)."""
        if trajectory_id not in self.index:
            raise KeyError(f"trajectory {trajectory_id!r} is not in the feature cache {self.folder}; rebuild or extend it")
        shard = self.index[trajectory_id]
        if shard not in self._handles:
            self._handles[shard] = self._open(str(self.folder / shard), framework="pt")
        handle = self._handles[shard]
        out = {}
        for d in self.config.depths:
            stored = handle.get_tensor(f"{trajectory_id}/g{d}")
            out[d] = (stored if frames is None else stored[torch.tensor(frames, dtype=torch.long)]).float()
        return out


class FeatureCacheWriter:
    """Appends trajectories' features to a cache folder (new, or one built with the same config
    and GFM): `add` buffers them, every `shard_size` trajectories a shard is written and the index
    updated (so an interruption loses at most the unflushed ones); `flush` writes the rest."""

    def __init__(self, folder: str | Path, config: FeatureCacheConfig, fingerprint: str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.config = config
        meta = {"config": config.to_dict(), "gfm_fingerprint": fingerprint}
        meta_path = self.folder / CACHE_CONFIG
        if meta_path.is_file():
            saved = json.loads(meta_path.read_text())
            if saved != meta:
                raise ValueError(
                    f"{self.folder} caches features of another GFM or config ({saved.get('config')} with GFM "
                    f"{saved.get('gfm_fingerprint')}, asked {meta['config']} with GFM {meta['gfm_fingerprint']}); "
                    "use a new cache folder"
                )
        else:
            meta_path.write_text(json.dumps(meta, indent=2) + "\n")
        index_path = self.folder / INDEX
        self.index: dict[str, str] = json.loads(index_path.read_text()) if index_path.is_file() else {}
        self._shard_no = len({*self.index.values()})
        self._pending: dict[str, dict[str, torch.Tensor]] = {}

    def __contains__(self, trajectory_id: str) -> bool:
        return trajectory_id in self.index or trajectory_id in self._pending

    def add(self, trajectory_id: str, features: dict[str, torch.Tensor]) -> None:
        """`features`: {"g{d}": [T, n, 2C]} for every cached depth d (+ confidences if stored)."""
        missing = [f"g{d}" for d in self.config.depths if f"g{d}" not in features]
        if missing:
            raise ValueError(f"features of {trajectory_id} lack {missing}, which the cache {self.folder} stores")
        dtype = DTYPES[self.config.dtype]
        self._pending[trajectory_id] = {k: v.detach().to("cpu", dtype).contiguous() for k, v in features.items()}
        if len(self._pending) >= self.config.shard_size:
            self.flush()

    def flush(self) -> None:
        from safetensors.torch import save_file

        if not self._pending:
            return
        tensors = {f"{tid}/{k}": v for tid, feats in self._pending.items() for k, v in feats.items()}
        name = f"shard_{self._shard_no:05d}.safetensors"
        tmp = self.folder / (name + ".tmp")
        save_file(tensors, str(tmp), metadata={"retention": self.config.retention})
        os.replace(tmp, self.folder / name)
        self.index.update({tid: name for tid in self._pending})
        index_tmp = self.folder / (INDEX + ".tmp")
        index_tmp.write_text(json.dumps(self.index) + "\n")
        os.replace(index_tmp, self.folder / INDEX)
        self._shard_no += 1
        self._pending = {}


def build_feature_cache(gfm, trajectories: Trajectories, folder: str | Path, config: FeatureCacheConfig,
                        progress: bool = True, limit: int | None = None) -> FeatureCache:
    """Compute (or complete) the cache of the (first `limit`) trajectories of `trajectories` into `folder`."""
    gfm = gfm.eval()
    writer = FeatureCacheWriter(folder, config, gfm_fingerprint(gfm))
    entries = trajectories.entries[:limit] if limit is not None else trajectories.entries
    todo = [e.id for e in entries if e.id not in writer]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="cache GFM features", unit="traj")
    try:
        for tid in todo:
            writer.add(tid, trajectory_features(gfm, _frames(trajectories, tid, config.image_size).to(_device(gfm)), config))
            if bar is not None:
                bar.update(1)
    finally:  # an interrupted build keeps every trajectory it computed
        writer.flush()
        if bar is not None:
            bar.close()
    return FeatureCache(folder)


def _device(gfm) -> torch.device:
    return gfm.aggregator.camera_token.device
