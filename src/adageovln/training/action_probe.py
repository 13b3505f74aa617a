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

Four targets (`ProbeConfig.target`): `actions`, each frame's oracle label; `rooms`, the type
of the room the agent stands in (`ROOM_TYPES`, from the built-in world's houses and the frame's
pose: `envs.world.subgoals.room_types`); `objects`, the category of the nearest landmark the
frame sees within `view_m` m in its room and field of view `hfov_deg` (`OBJECT_CLASSES`:
"nothing" or one of the world's furniture categories; `envs.world.goal_view.nearest_in_view`);
`colors`, that landmark's colour as instructions name it (`COLOR_CLASSES`; "unnamed" for a
category whose colour they do not say, e.g. "the fireplace"); `doors`, the type of the room that
the nearest doorway in view (of the agent's room, within `goal_view.DOORWAY_VIEW_M`) opens into
(`DOOR_CLASSES`: "no doorway" or a room type; `envs.world.goal_view.doorway_in_view`).
The rooms probe asks whether the features carry what the instructions name after their opening
phrase ("into the kitchen"), the objects probe whether they carry what an instruction's goal names
("stand beside the green plant"): a policy cannot follow a name it cannot see. Both need
trajectories of the built-in world (`scene_id` and per-frame `poses`) and the build's folder,
whose `scenes/` hold the houses.

With a policy (`action_probe(..., policy=...)`) the inputs are that policy's own image tokens
instead (its VLM vision tower and merger, `AdaGeoVLNPolicy.encode_images`, what the decoder reads
for a frame before any fusion Δ): `linear` then reads the mean token and its change from the
previous frame, `token_mean` the tokens.

With `marked_only` only the frames whose `frame_weights` differ from 1 are probed (both sets):
on roots written by `mark-looks`, the frames where the explorer teacher looked through a doorway,
so the doors target asks what a policy's tokens tell of the room beyond at the moment it must
decide.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from adageovln.constants import ACTION_NAMES
from adageovln.data.trajectories import Annotation, Trajectories
from adageovln.envs.world.furniture import COLORS, ITEMS
from adageovln.envs.world.house import ROOM_TYPES
from adageovln.errors import ConfigError, DatasetError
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
    target: str = "actions"  # or "rooms", "objects", "colors" (see the module doc)
    marked_only: bool = False  # only the frames whose frame_weights differ from 1 (see the module doc)
    view_m: float = 3.0  # objects / colors: how far a landmark may stand from the agent
    hfov_deg: float = 90.0  # objects / colors: the camera's horizontal field of view (the VLN-CE R2R camera's)

    def __post_init__(self) -> None:
        if self.readout not in READOUTS:
            raise ValueError(f"ProbeConfig.readout must be one of {READOUTS}, got {self.readout!r}")
        if self.target not in TARGET_CLASSES:
            raise ValueError(f"ProbeConfig.target must be one of {tuple(TARGET_CLASSES)}, got {self.target!r}")


READOUTS = ("linear", "token_mean")
OBJECT_CLASSES = ("nothing", *ITEMS)  # the objects target: what the nearest landmark in view is
COLOR_CLASSES = ("nothing", "unnamed", *COLORS)  # the colors target: its colour ("unnamed": instructions say none)
DOOR_CLASSES = ("no doorway", *ROOM_TYPES)  # the doors target: the room the doorway in view opens into
TARGET_CLASSES = {"actions": ACTION_NAMES, "rooms": ROOM_TYPES, "objects": OBJECT_CLASSES,
                  "colors": COLOR_CLASSES, "doors": DOOR_CLASSES}  # target -> class names
TARGET_DESCRIPTIONS = {"actions": "action", "rooms": "room type", "objects": "object in view",
                       "colors": "colour in view", "doors": "room beyond the doorway in view"}  # what a probe reads


class TokenMeanReadout(nn.Module):
    """`x: [B, tokens, F]` → class logits `[B, classes]` (the 4 actions by default): head(mean over
    tokens of MLP(x + position))."""

    def __init__(self, tokens: int, width: int, hidden: int, position: bool = True,
                 classes: int = len(ACTION_NAMES)) -> None:
        super().__init__()
        self.position = nn.Parameter(torch.zeros(tokens, width)) if position else None
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.head = nn.Linear(hidden, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.position is not None:
            x = x + self.position
        return self.head(self.mlp(x).mean(1))


def frame_targets(target: str, world: str | Path | None = None, view_m: float = 3.0,
                  hfov_deg: float = 90.0) -> Callable[[Annotation], list[int]]:
    """The per-frame classes of `target` for one trajectory entry (-1: no class, the frame is left
    out): its action labels, the ROOM_TYPES index of the room at each pose, or the OBJECT_CLASSES
    (COLOR_CLASSES) index of the nearest landmark (its colour) each pose sees within `view_m` m
    (field of view `hfov_deg`), or the DOOR_CLASSES index of the room the nearest doorway in view
    opens into (within `DOORWAY_VIEW_M`), the last four read from the houses of the world build `world`."""
    if target == "actions":
        return lambda entry: entry.step_labels()[: entry.num_frames]
    if target not in TARGET_CLASSES:
        raise ValueError(f"probe target must be one of {tuple(TARGET_CLASSES)}, got {target!r}")
    if world is None or not (Path(world) / "scenes").is_dir():
        raise DatasetError(f"the {target} probe reads the houses of a world build: {world!r} has no scenes/ folder; "
                           "pass the folder `adageovln world build --out` wrote (e.g. runs/world_v2)")
    from adageovln.envs.world.goal_view import DOORWAY_VIEW_M, doorway_in_view, nearest_in_view
    from adageovln.envs.world.scenes import SceneStore
    from adageovln.envs.world.subgoals import room_types

    store = SceneStore(Path(world) / "scenes")

    def poses(entry: Annotation) -> np.ndarray:
        poses = entry.extra.get("poses")
        if "scene_id" not in entry.extra or poses is None or len(poses) < entry.num_frames:
            raise DatasetError(f"trajectory {entry.id} has no scene_id or no pose per frame: the {target} probe needs "
                               "trajectories collected in the built-in world (collect-trajectories)")
        return np.asarray(poses, dtype=np.float64)[: entry.num_frames]

    def rooms(entry: Annotation) -> list[int]:
        points = poses(entry)[:, :3]
        return room_types(store.house(entry.extra["scene_id"]), points).tolist()

    def nearest(entry: Annotation) -> list:
        frames = poses(entry)
        house = store.house(entry.extra["scene_id"])
        return [nearest_in_view(house, pose[:3], float(pose[3]), view_m, hfov_deg) for pose in frames]

    def objects(entry: Annotation) -> list[int]:
        return [0 if o is None else OBJECT_CLASSES.index(o.category) for o in nearest(entry)]

    def colors(entry: Annotation) -> list[int]:
        return [0 if o is None else COLOR_CLASSES.index(o.color or "unnamed") for o in nearest(entry)]

    def doors(entry: Annotation) -> list[int]:
        house = store.house(entry.extra["scene_id"])
        seen = [doorway_in_view(house, pose[:3], float(pose[3]), DOORWAY_VIEW_M, hfov_deg) for pose in poses(entry)]
        return [0 if d is None else DOOR_CLASSES.index(house.rooms[d[1]].type) for d in seen]

    return {"rooms": rooms, "objects": objects, "colors": colors, "doors": doors}[target]


def marked_frames_only(targets: Callable[[Annotation], list[int]]) -> Callable[[Annotation], list[int]]:
    """`targets` with every frame whose `frame_weights` entry is 1 (or that has none) given no class (-1)."""
    from adageovln.training.frame_weights import read_frame_weights

    def marked(entry: Annotation) -> list[int]:
        weights = read_frame_weights(entry) or [1.0] * entry.num_frames
        return [y if w != 1.0 else -1 for y, w in zip(targets(entry), weights, strict=True)]

    return marked


def _stacked(xs: list[torch.Tensor], ys: list[int], data: str | Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The probe inputs of every kept frame of `data`, or one clear error when no frame has a class."""
    if not ys:
        raise DatasetError(f"{data}: no frame has a class for this probe (with --marked-only: no frame_weights other "
                           "than 1; mark the root first, e.g. adageovln mark-looks)")
    return torch.cat(xs), torch.tensor(ys, dtype=torch.long)


def _cached_grids(data: str | Path, cache: str | Path, depth: int, limit: int | None,
                  targets: Callable[[Annotation], list[int]]):
    """Per trajectory of `data` (its first `limit`): (features `[T, grid_h · grid_w, 2C]` float32
    in row-major patch order, grid_h, grid_w, the T frame targets of `targets`)."""
    trajectories = _first_trajectories(data, limit)
    features = FeatureCache(cache)
    if depth not in features.config.depths:
        raise ValueError(f"feature cache {cache} holds depths {list(features.config.depths)}, not {depth}; "
                         "choose one of them with --depth")
    height, width = features.config.image_size
    for entry in trajectories.entries:
        tokens = features.features(entry.id)[depth].float()  # [T, gh*gw, 2C]
        rows = round((tokens.shape[1] * height / width) ** 0.5)  # the patch grid has the image's aspect
        entry_targets = targets(entry)
        yield tokens, rows, tokens.shape[1] // rows, entry_targets


def _first_trajectories(data: str | Path, limit: int | None) -> Trajectories:
    """The trajectory root `data`, cut to its first `limit` entries when given."""
    trajectories = Trajectories(data)
    if limit is not None:
        trajectories.entries = trajectories.entries[:limit]
    return trajectories


def _with_change(x: torch.Tensor) -> torch.Tensor:
    """Per-frame vectors `[T, F]` of one trajectory and their change from the previous frame (zero
    at frame 0): `[T, 2F]`."""
    return torch.cat([x, x - torch.cat([x[:1], x[:-1]])], dim=1)


def _kept(x: torch.Tensor, labels: list[int]) -> tuple[torch.Tensor, list[int]]:
    """The rows of `x` (one per frame) and the labels of the frames that have a class (label >= 0)."""
    keep = [i for i, y in enumerate(labels) if y >= 0]
    return x[keep], [labels[i] for i in keep]


def probe_features(data: str | Path, cache: str | Path, depth: int, pool: tuple[int, int],
                   limit: int | None = None, targets: Callable[[Annotation], list[int]] | None = None,
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """`linear` inputs: (X `[samples, 2 · 2C · rows · cols]` float32, y `[samples]` class ids) of
    every frame of the trajectories in `data` (its first `limit` only, if given) that has a class
    in `targets` (`frame_targets`; default the action labels), from their feature `cache` (see
    the module doc)."""
    xs, ys = [], []
    for tokens, rows, cols, labels in _cached_grids(data, cache, depth, limit, targets or frame_targets("actions")):
        grid = tokens.reshape(tokens.shape[0], rows, cols, -1).permute(0, 3, 1, 2)
        pooled = F.adaptive_avg_pool2d(grid, pool).flatten(1)
        x, y = _kept(_with_change(pooled), labels)
        xs.append(x)
        ys.extend(y)
    return _stacked(xs, ys, data)


def token_features(data: str | Path, cache: str | Path, depth: int, limit: int | None = None,
                   targets: Callable[[Annotation], list[int]] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """`token_mean` inputs: (X `[samples, (grid_h/2)·(grid_w/2), 4 · 2C]`, the 2×2-grouped tokens of
    each frame, y `[samples]`), frames in the order of `probe_features`."""
    xs, ys = [], []
    for tokens, rows, cols, labels in _cached_grids(data, cache, depth, limit, targets or frame_targets("actions")):
        x, y = _kept(group_2x2(tokens, rows, cols), labels)
        xs.append(x)
        ys.extend(y)
    return _stacked(xs, ys, data)


@torch.no_grad()
def image_token_features(data: str | Path, policy, pooled: bool, limit: int | None = None,
                         targets: Callable[[Annotation], list[int]] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Probe inputs from `policy`'s image tokens, frames in the order of `probe_features` (the
    frames `targets` gives a class): (X, y `[samples]`), X the tokens `[samples, tokens_per_image, D]`
    (`token_mean`), or with `pooled` the mean token and its change from the previous frame (zero at
    a trajectory's first frame), `[samples, 2D]` (`linear`). Without `pooled` only the frames with
    a class are encoded."""
    trajectories = _first_trajectories(data, limit)
    targets = targets or frame_targets("actions")
    xs, ys = [], []
    for j, entry in enumerate(trajectories.entries):
        labels = targets(entry)
        # the change from the previous frame needs every frame; the tokens alone only the kept ones
        frames = list(range(entry.num_frames)) if pooled else [i for i, y in enumerate(labels) if y >= 0]
        if not frames:
            continue
        pixels = torch.cat([policy.processor.preprocess(np.ascontiguousarray(rgb))[1]
                            for rgb in trajectories.rgb(j, frames)])
        tokens = policy.encode_images(pixels.to(policy.device, policy.dtype), len(frames)).float().cpu()
        tokens = tokens.reshape(len(frames), -1, tokens.shape[-1])
        if pooled:
            x, y = _kept(_with_change(tokens.mean(1)), labels)
        else:
            x, y = tokens, [labels[i] for i in frames]
        xs.append(x)
        ys.extend(y)
    return _stacked(xs, ys, data)


def fit_probe(x_train: torch.Tensor, y_train: torch.Tensor, x_val: torch.Tensor, y_val: torch.Tensor,
              config: ProbeConfig | None = None) -> dict:
    """Train the probe of `config.readout` on (x_train, y_train) (`[N, F]` for `linear`,
    `[N, tokens, F]` for `token_mean`; y: class ids of `config.target`); per-class recall and
    balanced accuracy on both sets, next to the majority-class baseline (balanced accuracy
    1 / number of classes present)."""
    config = config or ProbeConfig()
    names = TARGET_CLASSES[config.target]
    expected = 2 if config.readout == "linear" else 3
    if x_train.dim() != expected or x_val.dim() != expected:
        raise ValueError(f"the {config.readout} probe takes inputs of {expected} dimensions, got "
                         f"{tuple(x_train.shape)} and {tuple(x_val.shape)}")
    torch.manual_seed(config.seed)
    dims = tuple(range(x_train.dim() - 1))  # statistics per feature channel
    mean, std = x_train.mean(dims), x_train.std(dims) + 1e-5
    x_train, x_val = (x_train - mean) / std, (x_val - mean) / std
    weights = action_weights(y_train.tolist(), config.class_balance, len(names))
    if config.readout == "linear":
        probe = nn.Linear(x_train.shape[1], len(names))
    else:
        probe = TokenMeanReadout(x_train.shape[1], x_train.shape[2], config.hidden, config.position, len(names))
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
        train = per_action_recall(probe(x_train).argmax(1), y_train, names)
        val = per_action_recall(probe(x_val).argmax(1), y_val, names)
    majority = int(torch.bincount(y_train, minlength=len(names)).argmax())
    return {"train": train, "val": val,
            "majority_baseline_val": per_action_recall(torch.full_like(y_val, majority), y_val, names),
            "samples": {"train": len(y_train), "val": len(y_val)}, "features": int(x_train[0].numel())}


def action_probe(data: str | Path, cache: str | Path | None, val_data: str | Path, val_cache: str | Path | None,
                 config: ProbeConfig | None = None, world: str | Path | None = None, policy=None,
                 val_world: str | Path | None = None) -> dict:
    """`fit_probe` on the features of two trajectory sets (train on `data`, score `val_data`):
    their cached GFM features at `config.depth`, or with `policy` its image tokens (the caches are
    then not read); `world`: the world build whose houses the world targets ("rooms", "objects",
    ...) read, `val_world` the held-out set's where it comes from another build (default `world`)."""
    config = config or ProbeConfig()

    def of(build):
        targets = frame_targets(config.target, build, config.view_m, config.hfov_deg)
        return marked_frames_only(targets) if config.marked_only else targets

    targets = of(world)
    val_targets = targets if val_world is None else of(val_world)
    if policy is not None:
        pooled = config.readout == "linear"
        x_train, y_train = image_token_features(data, policy, pooled, config.train_limit, targets)
        x_val, y_val = image_token_features(val_data, policy, pooled, targets=val_targets)
    elif cache is None or val_cache is None:
        raise ConfigError("the action probe reads cached GFM features: give the feature cache of both trajectory "
                          "sets (probe-actions --cache and --val-cache, made by adageovln cache-features), or a "
                          "policy to probe its image tokens (--policy CKPT)")
    elif config.readout == "linear":
        x_train, y_train = probe_features(data, cache, config.depth, config.pool, config.train_limit, targets)
        x_val, y_val = probe_features(val_data, val_cache, config.depth, config.pool, targets=val_targets)
    else:
        x_train, y_train = token_features(data, cache, config.depth, config.train_limit, targets)
        x_val, y_val = token_features(val_data, val_cache, config.depth, targets=val_targets)
    result = fit_probe(x_train, y_train, x_val, y_val, config)
    result["config"] = dataclasses.asdict(config)
    return result
