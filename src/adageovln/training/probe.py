"""Linear action probe: how much of the oracle's next action is linearly readable from frozen-GFM
features, on held-out trajectories.

A diagnostic for SFT, independent of the VLM: if a linear classifier on cached GFM features
predicts the oracle's actions on unseen houses well above chance while the SFT policy stays at
the majority action, the bottleneck is the policy's optimisation, not the geometry features.

Features per frame t: the depth-`depth` features `[grid_h·grid_w, 2C]` of frame t, average-pooled
to a `pool` = (rows, cols) grid and flattened, concatenated with the same vector minus frame t−1's
(zero at t = 0), then standardised with the training set's statistics. Classifier: one linear
layer, AdamW, cross-entropy with the class-balance weights of SFT (`training.sft.action_weights`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from adageovln.data.feature_cache import FeatureCache
from adageovln.data.trajectories import Trajectories
from adageovln.policy.processor import ACTION_NAMES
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


def probe_features(data: str | Path, cache: str | Path, depth: int, pool: tuple[int, int],
                   limit: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(X `[samples, 2 · 2C · rows · cols]` float32, y `[samples]` action ids) of every frame of the
    trajectories in `data` (its first `limit` only, if given), from their feature `cache` (see the
    module doc)."""
    trajectories = Trajectories(data)
    if limit is not None:
        trajectories.entries = trajectories.entries[:limit]
    features = FeatureCache(cache)
    if depth not in features.config.depths:
        raise ValueError(f"feature cache {cache} holds depths {list(features.config.depths)}, not {depth}; "
                         "choose one of them with --depth")
    height, width = features.config.image_size
    xs, ys = [], []
    for entry in trajectories.entries:
        tokens = features.features(entry.id)[depth]  # [T, gh*gw, 2C]
        rows = round((tokens.shape[1] * height / width) ** 0.5)  # the patch grid has the image's aspect
        grid = tokens.reshape(tokens.shape[0], rows, tokens.shape[1] // rows, -1).permute(0, 3, 1, 2)
        pooled = F.adaptive_avg_pool2d(grid, pool).flatten(1)
        previous = torch.cat([pooled[:1], pooled[:-1]])
        xs.append(torch.cat([pooled, pooled - previous], dim=1))
        ys.extend(entry.step_labels()[: entry.num_frames])
    return torch.cat(xs), torch.tensor(ys, dtype=torch.long)


def fit_linear_probe(x_train: torch.Tensor, y_train: torch.Tensor, x_val: torch.Tensor, y_val: torch.Tensor,
                     config: ProbeConfig | None = None) -> dict:
    """Train the probe on (x_train, y_train); per-action recall and balanced accuracy on both sets,
    next to the majority-action baseline (balanced accuracy 1 / number of actions present)."""
    config = config or ProbeConfig()
    torch.manual_seed(config.seed)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-5
    x_train, x_val = (x_train - mean) / std, (x_val - mean) / std
    weights = action_weights(y_train.tolist(), config.class_balance)
    probe = torch.nn.Linear(x_train.shape[1], len(ACTION_NAMES))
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
            "samples": {"train": len(y_train), "val": len(y_val)}, "features": int(x_train.shape[1])}


def action_probe(data: str | Path, cache: str | Path, val_data: str | Path, val_cache: str | Path,
                 config: ProbeConfig | None = None) -> dict:
    """`fit_linear_probe` on the features of two trajectory sets (train on `data`, score `val_data`)."""
    config = config or ProbeConfig()
    x_train, y_train = probe_features(data, cache, config.depth, config.pool, config.train_limit)
    x_val, y_val = probe_features(val_data, val_cache, config.depth, config.pool)
    result = fit_linear_probe(x_train, y_train, x_val, y_val, config)
    result["config"] = {"depth": config.depth, "pool": list(config.pool), "epochs": config.epochs,
                        "class_balance": config.class_balance, "seed": config.seed,
                        "train_limit": config.train_limit}
    return result
