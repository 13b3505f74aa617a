"""Action probes: how much of the oracle's next action a small readout of frozen-GFM features
predicts on held-out trajectories.

A diagnostic for SFT, independent of the VLM: if a linear classifier on cached GFM features
predicts the oracle's actions on unseen houses well above chance while the SFT policy stays at
the majority action, the bottleneck is the policy's optimisation, not the geometry features.

Two readouts (`ProbeConfig.readout`), both trained with AdamW and cross-entropy with the
class-balance weights of SFT (`training.sft.action_weights`), on inputs standardised with the
training set's statistics:

- `linear`: the depth-`depth` features `[grid_h·grid_w, 2C]` of frame t, average-pooled to a
  `pool` = (rows, cols) grid and flattened, concatenated with the same vector minus frame t−1's
  (zero at t = 0), into one linear layer.
- `token_mean`: the readout shape of the policy, which sees a frame as merged image tokens and
  reads them through attention: frame t's 2×2-grouped tokens `[(grid_h/2)·(grid_w/2), 4·2C]` (the
  fusion's Z, `fusion.branch.group_2x2`), plus a learned embedding per token position unless
  `position=False`, through a per-token MLP, averaged over the tokens, into a linear layer. With
  SFT's batch and step count it shows how many samples such a readout needs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from adageovln.constants import ACTION_NAMES
from adageovln.data.trajectories import Trajectories
from adageovln.fusion.branch import group_2x2
from adageovln.training.feature_cache import FeatureCache
from adageovln.training.sft import action_weights, per_action_recall


@dataclass
class ProbeConfig:
    depth: int = 23
    pool: tuple[int, int] = (2, 4)
    epochs: int = 30
    lr: float = 1e-3
    weight_decay: float = 0.1
    batch: int = 256
    class_balance: float = 0.5
    seed: int = 0
    train_limit: int | None = None  # use the first N training trajectories only
    readout: str = "linear"  # or "token_mean" (see the module doc)
    hidden: int = 64  # token_mean: width of the per-token MLP
    position: bool = True  # token_mean: add a learned embedding per token position

    def __post_init__(self) -> None:
        if self.readout not in READOUTS:
            raise ValueError(f"ProbeConfig.readout must be one of {READOUTS}, got {self.readout!r}")


READOUTS = ("linear", "token_mean")


class TokenMeanReadout(nn.Module):
    """`x: [B, tokens, F]` → action logits `[B, 4]`: head(mean over tokens of MLP(x + position))."""

    def __init__(self, tokens: int, width: int, hidden: int, position: bool = True) -> None:
        super().__init__()
        self.position = nn.Parameter(torch.zeros(tokens, width)) if position else None
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.head = nn.Linear(hidden, len(ACTION_NAMES))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.position is not None:
            x = x + self.position
        return self.head(self.mlp(x).mean(1))


def _cached_grids(data: str | Path, cache: str | Path, depth: int, limit: int | None):
    """Per trajectory of `data` (its first `limit`): (features `[T, grid_h · grid_w, 2C]` float32
    in row-major patch order, grid_h, grid_w, the T action labels)."""
    trajectories = Trajectories(data)
    if limit is not None:
        trajectories.entries = trajectories.entries[:limit]
    features = FeatureCache(cache)
    if depth not in features.config.depths:
        raise ValueError(f"feature cache {cache} holds depths {list(features.config.depths)}, not {depth}; "
                         "choose one of them with --depth")
    height, width = features.config.image_size
    for entry in trajectories.entries:
        tokens = features.features(entry.id)[depth].float()  # [T, gh*gw, 2C]
        rows = round((tokens.shape[1] * height / width) ** 0.5)  # the patch grid has the image's aspect
        yield tokens, rows, tokens.shape[1] // rows, entry.step_labels()[: entry.num_frames]


def probe_features(data: str | Path, cache: str | Path, depth: int, pool: tuple[int, int],
                   limit: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """`linear` inputs: (X `[samples, 2 · 2C · rows · cols]` float32, y `[samples]` action ids) of
    every frame of the trajectories in `data` (its first `limit` only, if given), from their
    feature `cache` (see the module doc)."""
    xs, ys = [], []
    for tokens, rows, cols, labels in _cached_grids(data, cache, depth, limit):
        grid = tokens.reshape(tokens.shape[0], rows, cols, -1).permute(0, 3, 1, 2)
        pooled = F.adaptive_avg_pool2d(grid, pool).flatten(1)
        previous = torch.cat([pooled[:1], pooled[:-1]])
        xs.append(torch.cat([pooled, pooled - previous], dim=1))
        ys.extend(labels)
    return torch.cat(xs), torch.tensor(ys, dtype=torch.long)


def token_features(data: str | Path, cache: str | Path, depth: int,
                   limit: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """`token_mean` inputs: (X `[samples, (grid_h/2)·(grid_w/2), 4 · 2C]`, the 2×2-grouped tokens of
    each frame, y `[samples]`), frames in the order of `probe_features`."""
    xs, ys = [], []
    for tokens, rows, cols, labels in _cached_grids(data, cache, depth, limit):
        xs.append(group_2x2(tokens, rows, cols))
        ys.extend(labels)
    return torch.cat(xs), torch.tensor(ys, dtype=torch.long)


def fit_probe(x_train: torch.Tensor, y_train: torch.Tensor, x_val: torch.Tensor, y_val: torch.Tensor,
              config: ProbeConfig | None = None) -> dict:
    """Train the probe of `config.readout` on (x_train, y_train) (`[N, F]` for `linear`,
    `[N, tokens, F]` for `token_mean`); per-action recall and balanced accuracy on both sets, next
    to the majority-action baseline (balanced accuracy 1 / number of actions present)."""
    config = config or ProbeConfig()
    expected = 2 if config.readout == "linear" else 3
    if x_train.dim() != expected or x_val.dim() != expected:
        raise ValueError(f"the {config.readout} probe takes inputs of {expected} dimensions, got "
                         f"{tuple(x_train.shape)} and {tuple(x_val.shape)}")
    torch.manual_seed(config.seed)
    dims = tuple(range(x_train.dim() - 1))  # statistics per feature channel
    mean, std = x_train.mean(dims), x_train.std(dims) + 1e-5
    x_train, x_val = (x_train - mean) / std, (x_val - mean) / std
    weights = action_weights(y_train.tolist(), config.class_balance)
    if config.readout == "linear":
        probe = nn.Linear(x_train.shape[1], len(ACTION_NAMES))
    else:
        probe = TokenMeanReadout(x_train.shape[1], x_train.shape[2], config.hidden, config.position)
    optimizer = torch.optim.AdamW(probe.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    for _ in range(config.epochs):
        order = torch.randperm(len(y_train))
        for start in range(0, len(order), config.batch):
            rows = order[start : start + config.batch]
            loss = F.cross_entropy(probe(x_train[rows]), y_train[rows], weight=weights)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        train = per_action_recall(probe(x_train).argmax(1), y_train)
        val = per_action_recall(probe(x_val).argmax(1), y_val)
    majority = int(torch.bincount(y_train, minlength=len(ACTION_NAMES)).argmax())
    return {"train": train, "val": val,
            "majority_baseline_val": per_action_recall(torch.full_like(y_val, majority), y_val),
            "samples": {"train": len(y_train), "val": len(y_val)}, "features": int(x_train[0].numel())}


def action_probe(data: str | Path, cache: str | Path, val_data: str | Path, val_cache: str | Path,
                 config: ProbeConfig | None = None) -> dict:
    """`fit_probe` on the features of two trajectory sets (train on `data`, score `val_data`)."""
    config = config or ProbeConfig()
    if config.readout == "linear":
        x_train, y_train = probe_features(data, cache, config.depth, config.pool, config.train_limit)
        x_val, y_val = probe_features(val_data, val_cache, config.depth, config.pool)
    else:
        x_train, y_train = token_features(data, cache, config.depth, config.train_limit)
        x_val, y_val = token_features(val_data, val_cache, config.depth)
    result = fit_probe(x_train, y_train, x_val, y_val, config)
    result["config"] = dataclasses.asdict(config)
    return result
