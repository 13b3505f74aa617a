"""The built-in world's evaluation splits, built on first use.

`{data_root}/world_eval/{dataset}_{split}_g{GENERATOR_VERSION}_{hash}/` holds what `adageovln world
build` writes (config.json, summary.json, scenes/, {dataset}/{split}/...json.gz and its gt), for one
split only: the default `WorldBuildConfig` with every other split's path count set to 0. The folder
is named after the house generator's version and a hash of that build config, so a split built by
an older generator or with other defaults is never reused silently: a changed world builds anew. Each split's episodes are drawn
from their own random stream (seeded by seed, split and dataset), so the episodes equal those of
the same split in a full default `world build`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from adageovln.config import closest_key_error
from adageovln.errors import DatasetNotFound
from adageovln.evaluation.config import WORLD_EVAL_FOLDER, data_root


@dataclass(frozen=True)
class WorldSplit:
    """Where one split of a built world lives."""

    root: Path  # the build folder (scenes/ inside)
    episode_file: Path
    gt_file: Path

    @property
    def scenes_dir(self) -> Path:
        return self.root / "scenes"


def locate_split(root: str | Path, dataset: str, split: str) -> WorldSplit:
    """The split files inside a world build folder; a clear error if they are not there."""
    from adageovln.data.episodes import find_episode_file, find_gt_file

    root = Path(root)
    if not (root / "scenes").is_dir():
        raise DatasetNotFound(
            f"{root} is not a built-in world folder (no scenes/); build one with "
            f"`adageovln world build --out {root}` or leave --data-dir out to build the evaluation split on first use"
        )
    episode_file = find_episode_file(root / dataset, dataset, split)
    return WorldSplit(root, episode_file, find_gt_file(episode_file))


def split_build_config(dataset: str, split: str):
    """The default `WorldBuildConfig` reduced to one split of one dataset."""
    from adageovln.envs.world.build import SplitSizes, WorldBuildConfig

    cfg = WorldBuildConfig()
    defaults = {"r2r": cfg.r2r_paths, "rxr": cfg.rxr_paths}
    cfg.r2r_paths = SplitSizes(0, 0, 0)
    cfg.rxr_paths = SplitSizes(0, 0, 0)
    sizes = cfg.r2r_paths if dataset == "r2r" else cfg.rxr_paths
    setattr(sizes, split, getattr(defaults[dataset], split))
    if split == "val_unseen":
        cfg.train_houses = 1  # no train paths are drawn; one house keeps the build's pools non-empty
    return cfg


def split_folder_name(dataset: str, split: str, cfg) -> str:
    """`{dataset}_{split}_g{generator version}_{first 8 hex of the build config's sha256}`."""
    from adageovln.envs.world.generator import GENERATOR_VERSION

    digest = hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    return f"{dataset}_{split}_g{GENERATOR_VERSION}_{digest}"


def remove_stale_builds(folder: Path) -> list[Path]:
    """Delete the `*.building.<pid>` folders in `folder` whose process is gone (a build killed
    early); returns what was removed. A build of a live process is left alone."""
    removed = []
    for path in sorted(folder.glob("*.building.*")) if folder.is_dir() else []:
        pid = path.name.rsplit(".", 1)[-1]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def ensure_world_split(dataset: str, split: str, root: str | Path | None = None, progress: bool = True) -> WorldSplit:
    """The split in `root` (a world build folder), or in the default evaluation folder, which is
    built on first use (into a temporary folder renamed into place, so concurrent ranks and a
    killed build never leave a half-written split)."""
    if root is not None:
        return locate_split(root, dataset, split)
    from adageovln.envs.world.build import SPLITS, build_world

    if split not in SPLITS:
        raise closest_key_error("--split", split, SPLITS, "split of the built-in world")
    cfg = split_build_config(dataset, split)
    target = data_root() / WORLD_EVAL_FOLDER / split_folder_name(dataset, split, cfg)
    remove_stale_builds(target.parent)
    if not (target / "summary.json").is_file():
        if progress:
            print(f"building the built-in world's {dataset} {split} split into {target} (first use) ...", flush=True)
        tmp = target.with_name(f"{target.name}.building.{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        build_world(tmp, cfg, progress=progress)
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            tmp.rename(target)
        except OSError:  # another process finished first
            shutil.rmtree(tmp, ignore_errors=True)
            if not (target / "summary.json").is_file():
                raise
    return locate_split(target, dataset, split)
