"""`adageovln world build`: R2R-CE- and RxR-CE-format datasets over generated houses.

Output folder (the StreamVLN/JanusVLN layout; `{out}/r2r` alone is the VLN-CE R2R layout):
  config.json                      the WorldBuildConfig used
  summary.json                     counts, path statistics, oracle results, build time
  scenes/{house}.json              every house, loaded by WorldEnv(scenes_dir=...)
  r2r/{split}/{split}.json.gz      episodes + instruction_vocab;  {split}_gt.json.gz
  rxr/{split}/{split}_guide.json.gz  episodes (language, role);   {split}_guide_gt.json.gz
Splits: train and val_seen over the "train" houses (different paths), val_unseen over new houses.
A house index the generator cannot connect is skipped for the next one (summary.json's
`unconnected_indices`), so a build always has the houses it asked for.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from adageovln.constants import MAX_STEPS, SUCCESS_DISTANCE
from adageovln.data.episodes import Episode, GroundTruth, write_episodes, write_gt
from adageovln.envs.base import heading_to_quaternion
from adageovln.envs.world.env import AgentConfig, WorldEnv, WorldEnvConfig
from adageovln.envs.world.generator import HouseGenConfig, UnconnectedLayout, house_name
from adageovln.envs.world.instructions import describe_path, r2r_instruction, rxr_instruction
from adageovln.envs.world.oracle import rollout
from adageovln.envs.world.scenes import SceneStore, scene_file

SPLITS = ("train", "val_seen", "val_unseen")
_SPLIT_CODE = {"train": 1, "val_seen": 2, "val_unseen": 3}


@dataclass
class SplitSizes:
    """Number of distinct paths per split (>= 0); each path gets `instructions_per_path` episodes."""

    train: int = 1000
    val_seen: int = 80
    val_unseen: int = 150

    def __post_init__(self) -> None:
        for split in SPLITS:
            if getattr(self, split) < 0:
                raise ValueError(f"the number of {split} paths must be >= 0, got {getattr(self, split)}")


@dataclass
class WorldBuildConfig:
    seed: int = 0
    train_houses: int = 40
    val_unseen_houses: int = 10
    r2r_paths: SplitSizes = field(default_factory=SplitSizes)
    rxr_paths: SplitSizes = field(default_factory=lambda: SplitSizes(train=500, val_seen=50, val_unseen=100))
    r2r_instructions_per_path: int = 3
    rxr_instructions_per_path: int = 2
    r2r_geodesic: tuple[float, float] = (4.0, 18.0)
    rxr_geodesic: tuple[float, float] = (4.0, 20.0)
    rxr_max_path: float = 32.0
    agent: AgentConfig = field(default_factory=AgentConfig)
    house: HouseGenConfig = field(default_factory=HouseGenConfig)
    max_steps: int = MAX_STEPS

    def __post_init__(self) -> None:
        """Counts that the build can honour: houses for every split that draws paths, >= 1
        instruction per path, geodesic ranges 0 < lo <= hi."""
        for name in ("train_houses", "val_unseen_houses"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for kind in ("r2r", "rxr"):
            sizes = getattr(self, f"{kind}_paths")
            if (sizes.train or sizes.val_seen) and self.train_houses < 1:
                raise ValueError(f"{kind} train / val_seen paths need train_houses >= 1, got {self.train_houses}")
            if sizes.val_unseen and self.val_unseen_houses < 1:
                raise ValueError(f"{kind} val_unseen paths need val_unseen_houses >= 1, got {self.val_unseen_houses}")
            if getattr(self, f"{kind}_instructions_per_path") < 1:
                raise ValueError(f"{kind}_instructions_per_path must be >= 1")
            lo, hi = getattr(self, f"{kind}_geodesic")
            if not 0 < lo <= hi:
                raise ValueError(f"{kind}_geodesic must be (lo, hi) with 0 < lo <= hi metres, got {(lo, hi)}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")


def tokenize(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+|[^\sa-z0-9]", text.lower())


def _resample(path: list[np.ndarray], spacing: float = 2.0) -> list[list[float]]:
    """Reference-path nodes: every polyline corner plus points at most `spacing` m apart."""
    out = [path[0]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(math.ceil(np.linalg.norm((b - a)[[0, 2]]) / spacing)))
        for k in range(1, n + 1):
            out.append(a + (b - a) * k / n)
    return [[round(float(v), 4) for v in p] for p in out]


def route_keys(house, path: list[np.ndarray], step: float = 0.1) -> list[np.ndarray]:
    """Points where `path` crosses from one room into another (its doorways), in order: with the
    goal they pin the oracle to the route the instruction describes."""
    keys = []
    prev_room, prev_point = None, None
    for a, b in itertools.pairwise(path):
        n = max(1, int(math.ceil(np.linalg.norm((b - a)[[0, 2]]) / step)))
        for k in range(n + 1):
            q = a + (b - a) * k / n
            room = house.room_at(q[0], q[2])
            if room < 0:
                continue
            if prev_room is not None and room != prev_room:
                keys.append((prev_point + q) / 2)
            prev_room, prev_point = room, q
    return keys


def _route(grid, start: np.ndarray, goal: np.ndarray, lo: float, hi: float):
    """(shortest path, geodesic) from `start` to `goal` when the geodesic lies in [lo, hi], else None."""
    geo = grid.geodesic_distance(start, goal)
    if not (lo <= geo <= hi):
        return None
    path = grid.shortest_path(start, goal)
    return None if path is None else (path, geo)


class PathSampler:
    """Draws the build's paths over a scene store: free start and goal points in rooms, a geodesic
    in the build's range, the shortest path and the doorways the oracle must pass (`sample`), or the
    same from a given start pose (`sample_from`, `world siblings`)."""

    def __init__(self, store: SceneStore, cfg: WorldBuildConfig):
        self.store = store
        self.cfg = cfg
        self._free: dict[str, np.ndarray] = {}

    def free_points(self, scene: str) -> np.ndarray:
        """Centres of free cells in the largest component with clearance >= 0.3 m: float [M, 3]."""
        if scene not in self._free:
            from scipy.ndimage import distance_transform_edt, label

            grid = self.store.grid(scene, self.cfg.agent.radius)
            labels, _n = label(grid.free, structure=np.ones((3, 3)))
            sizes = np.bincount(labels.ravel())
            sizes[0] = 0
            main = labels == sizes.argmax()
            clear = distance_transform_edt(grid.free) * grid.resolution >= 0.3 - self.cfg.agent.radius
            cells = np.argwhere(main & clear)
            self._free[scene] = np.stack([grid.cell_center(r, c) for r, c in cells])
        return self._free[scene]

    def point_in_room(self, rng, scene: str, room: int, near_object: bool) -> np.ndarray | None:
        house = self.store.house(scene)
        pts = self.free_points(scene)
        x0, z0, x1, z1 = house.rooms[room].rect
        inside = pts[(pts[:, 0] > x0 + 0.2) & (pts[:, 0] < x1 - 0.2) & (pts[:, 2] > z0 + 0.2) & (pts[:, 2] < z1 - 0.2)]
        if len(inside) == 0:
            return None
        if near_object:
            objs = [o for o in house.objects if o.room == room and o.category not in ("door", "window", "rug", "painting")]
            if objs:
                o = objs[int(rng.integers(len(objs)))]
                fp = o.footprint
                dx = np.maximum(np.maximum(fp[0] - inside[:, 0], 0), inside[:, 0] - fp[2])
                dz = np.maximum(np.maximum(fp[1] - inside[:, 2], 0), inside[:, 2] - fp[3])
                d = np.hypot(dx, dz)
                band = inside[(d > 0.35) & (d < 0.9)]
                if len(band):
                    return band[int(rng.integers(len(band)))].copy()
        return inside[int(rng.integers(len(inside)))].copy()

    def sample_from(self, rng, scene: str, start: np.ndarray, heading: float, exclude_rooms: set[int]):
        """An R2R path as `sample` gives it, but from a given start pose to a goal in a room that is
        neither a hallway nor in `exclude_rooms`; None after 30 tries."""
        house = self.store.house(scene)
        grid = self.store.grid(scene, self.cfg.agent.radius)
        rooms = [r.index for r in house.rooms if r.index not in exclude_rooms and r.type != "hallway"]
        lo, hi = self.cfg.r2r_geodesic
        for _ in range(30 if rooms else 0):
            goal = self.point_in_room(rng, scene, int(rng.choice(rooms)), near_object=rng.random() < 0.8)
            route = None if goal is None else _route(grid, start, goal, lo, hi)
            if route is not None:
                path, geo = route
                return start, heading, path, geo, route_keys(house, path) + [path[-1]]
        return None

    def sample(self, rng, scene: str, kind: str):
        """(start, heading, path polyline, geodesic, key waypoints) for one path of `kind` ("r2r" /
        "rxr"), or None. Key waypoints are what the oracle visits: the goal, or a via point and the goal."""
        house = self.store.house(scene)
        grid = self.store.grid(scene, self.cfg.agent.radius)
        rooms = [r.index for r in house.rooms]
        lo, hi = self.cfg.r2r_geodesic if kind == "r2r" else self.cfg.rxr_geodesic
        for _ in range(30):
            vias = []
            goal_room = int(rng.choice([r for r in rooms if house.rooms[r].type != "hallway"] or rooms))
            start_room = int(rng.choice([r for r in rooms if r != goal_room]))
            goal = self.point_in_room(rng, scene, goal_room, near_object=rng.random() < 0.8)
            start = self.point_in_room(rng, scene, start_room, near_object=False)
            if goal is None or start is None:
                continue
            route = _route(grid, start, goal, lo, hi)
            if route is None:
                continue
            path, geo = route
            if kind == "rxr":
                others = [r for r in rooms if r not in (goal_room, start_room)]
                if others and rng.random() < 0.8:
                    via = self.point_in_room(rng, scene, int(rng.choice(others)), near_object=rng.random() < 0.5)
                    first = grid.shortest_path(start, via) if via is not None else None
                    second = grid.shortest_path(via, goal) if via is not None else None
                    if first is not None and second is not None:
                        combined = first + second[1:]
                        length = sum(np.linalg.norm((b - a)[[0, 2]]) for a, b in itertools.pairwise(combined))
                        if length <= self.cfg.rxr_max_path:
                            path, vias = combined, [(first, second)]
            if vias:
                first, second = vias[0]
                keys = route_keys(house, first) + [first[-1]] + route_keys(house, second) + [second[-1]]
            else:
                keys = route_keys(house, path) + [path[-1]]
            heading = float(rng.uniform(-math.pi, math.pi))
            return start, heading, path, geo, keys
        return None


def path_episodes(env, house, sample, kind: str, split: str, trajectory_id: str, per_path: int, rng,
                  first_id: int, info: dict | None = None):
    """The episodes of one sampled path (`PathSampler.sample`): `per_path` instructions of it,
    episode ids from `first_id`, each with the oracle's ground truth. None when the oracle does not
    reach the goal along the path's key waypoints. Returns (episodes, {id: GroundTruth}, the
    oracle's {"spl", "steps"}); `info` joins each episode's info field."""
    start, heading, path, geo, keys = sample
    scene = house.name
    ref = _resample(path)
    probe = Episode("probe", trajectory_id, scene, tuple(start), tuple(heading_to_quaternion(heading)),
                    tuple(path[-1]), SUCCESS_DISTANCE, [tuple(p) for p in ref], "", dataset=kind, split=split)
    g, _, result = rollout(env, probe, waypoints=keys)
    m = result["metrics"]
    if m["success"] != 1.0:
        return None
    desc = describe_path(house, path, heading)
    episodes, gt = [], {}
    for j in range(per_path):
        eid = str(first_id + j)
        text = r2r_instruction(desc, rng) if kind == "r2r" else rxr_instruction(desc, rng)
        instruction = {"instruction_text": text}
        info_field = {"geodesic_distance": round(float(geo), 4), **(info or {})}
        if kind == "rxr":
            instruction.update({"instruction_id": eid, "language": "en-US", "annotator_id": "world",
                                "edit_distance": 0.0})
            info_field["role"] = "guide"
        episodes.append(Episode(eid, trajectory_id, scene, tuple(round(float(v), 4) for v in start),
                                tuple(float(v) for v in heading_to_quaternion(heading)),
                                tuple(round(float(v), 4) for v in path[-1]), SUCCESS_DISTANCE,
                                [tuple(p) for p in ref], text, instruction, info_field, kind, split))
        gt[eid] = GroundTruth([tuple(p) for p in g["locations"]], g["actions"], g["forward_steps"])
    return episodes, gt, {"spl": m["spl"], "steps": len(g["actions"])}


def build_world_in_place(out: str | Path, config: WorldBuildConfig, overwrite: bool = False, progress: bool = True) -> dict:
    """`build_world` into a temporary folder beside `out`, then moved in place: a failed or killed
    build never leaves a half-written `out`. A non-empty `out` is refused unless `overwrite` (it
    is then replaced once the build is done); returns the summary."""
    import os
    import shutil

    from adageovln.errors import RunFolderError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file; pass a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise RunFolderError(f"--out {out} exists and is not empty; pass --overwrite to replace it, or another --out")
    tmp = out.with_name(f"{out.name}.building.{os.getpid()}")
    try:
        summary = build_world(tmp, config, progress=progress)
        if out.is_dir():
            old = out.with_name(f"{out.name}.replaced.{os.getpid()}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


def connected_houses(store: SceneStore, group: str, count: int, seed: int) -> tuple[list[str], list[int]]:
    """The first `count` house names of `group` the generator can connect, in index order, and the
    indices it skipped (`UnconnectedLayout`; summary.json lists them). Raises ValueError when
    more than `count` + 16 indices are skipped (a house config the generator seldom connects)."""
    names: list[str] = []
    skipped: list[int] = []
    index = 0
    while len(names) < count:
        name = house_name(group, index, seed)
        try:
            store.house(name)
            names.append(name)
        except UnconnectedLayout:
            skipped.append(index)
            if len(skipped) > count + 16:
                raise ValueError(f"world build: the generator connected only {len(names)} of {group} houses "
                                 f"0..{index} (seed {seed}); loosen the house config") from None
        index += 1
    return names, skipped


def build_world(out: str | Path, config: WorldBuildConfig | None = None, progress: bool = True) -> dict:
    """Build every dataset into `out`; returns the summary (also written to summary.json)."""
    cfg = config or WorldBuildConfig()
    cfg.__post_init__()  # the counts may have been changed since construction
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    store = SceneStore(house_config=cfg.house, max_houses=max(cfg.train_houses, cfg.val_unseen_houses) + 2)
    scenes_dir = out / "scenes"
    scenes_dir.mkdir(exist_ok=True)
    houses, unconnected = {}, {}
    for group, count in (("train", cfg.train_houses), ("val_unseen", cfg.val_unseen_houses)):
        houses[group], unconnected[group] = connected_houses(store, group, count, cfg.seed)
        for name in houses[group]:
            store.house(name).save(scene_file(scenes_dir, name))
    env = WorldEnv(WorldEnvConfig(agent=cfg.agent, max_steps=cfg.max_steps, render_rgb=False, render_depth=False),
                   store=store)
    sampler = PathSampler(store, cfg)
    summary: dict = {"houses": {k: len(v) for k, v in houses.items()}, "unconnected_indices": unconnected,
                     "datasets": {}}
    for kind in ("r2r", "rxr"):
        sizes = cfg.r2r_paths if kind == "r2r" else cfg.rxr_paths
        per_path = cfg.r2r_instructions_per_path if kind == "r2r" else cfg.rxr_instructions_per_path
        split_records = {}
        for split in SPLITS:
            pool = houses["val_unseen" if split == "val_unseen" else "train"]
            rng = np.random.default_rng([cfg.seed, _SPLIT_CODE[split], 7 if kind == "r2r" else 11])
            episodes, gt = [], {}
            stats = {"paths": 0, "dropped_paths": 0, "oracle_spl": [], "geodesic": [], "words": [], "steps": []}
            n_paths = getattr(sizes, split)
            for k in range(n_paths):
                scene = pool[k % len(pool)]
                sample = sampler.sample(rng, scene, kind)
                made = None if sample is None else path_episodes(env, store.house(scene), sample, kind, split, str(k),
                                                                per_path, rng, len(episodes) + 1)
                if made is None:
                    stats["dropped_paths"] += 1
                    continue
                new, new_gt, oracle = made
                stats["paths"] += 1
                stats["oracle_spl"].append(oracle["spl"])
                stats["geodesic"].append(sample[3])
                stats["steps"].append(oracle["steps"])
                stats["words"] += [len(e.instruction_text.split()) for e in new]
                episodes += new
                gt.update(new_gt)
                if progress and (k + 1) % 100 == 0:
                    print(f"  {kind} {split}: {k + 1}/{n_paths} paths ({time.perf_counter() - t0:.0f} s)", flush=True)
            split_records[split] = (episodes, gt)
            summary["datasets"][f"{kind}/{split}"] = {
                "episodes": len(episodes), "paths": stats["paths"], "dropped_paths": stats["dropped_paths"],
                "mean_geodesic_m": float(np.mean(stats["geodesic"])) if stats["geodesic"] else None,
                "mean_oracle_steps": float(np.mean(stats["steps"])) if stats["steps"] else None,
                "mean_oracle_spl": float(np.mean(stats["oracle_spl"])) if stats["oracle_spl"] else None,
                "min_oracle_spl": float(np.min(stats["oracle_spl"])) if stats["oracle_spl"] else None,
                "mean_words": float(np.mean(stats["words"])) if stats["words"] else None,
            }
        vocab = None
        if kind == "r2r":
            words = sorted({w for eps, _ in split_records.values() for e in eps for w in tokenize(e.instruction_text)})
            word_list = ["<PAD>", "<UNK>"] + words
            index = {w: i for i, w in enumerate(word_list)}
            vocab = {"word_list": word_list, "word2idx_dict": index, "num_vocab": len(word_list),
                     "UNK_INDEX": 1, "PAD_INDEX": 0}
        for split, (episodes, gt) in split_records.items():
            folder = out / kind / split
            stem = split if kind == "r2r" else f"{split}_guide"
            if vocab is not None:
                for e in episodes:
                    e.instruction["instruction_tokens"] = [vocab["word2idx_dict"].get(w, 1) for w in tokenize(e.instruction_text)]
            write_episodes(folder / f"{stem}.json.gz", episodes, vocab)
            write_gt(folder / f"{stem}_gt.json.gz", gt)
    summary["build_seconds"] = round(time.perf_counter() - t0, 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
