"""`adageovln world siblings`: new R2R paths that start where a split's paths start and end elsewhere.

Why: on oracle trajectories the next action is predictable from the frames and the actions shown
so far, so a policy can fit its labels without reading the instruction; the language control of
`adageovln eval --instruction other_path` measures the result (session 15: SR unchanged with
another house's instruction). A sibling path shares its source path's start position and heading
(so the first frames are the same) but leads to a goal in another room, with its own instruction.
Trained on both, the policy sees the same frames under two instructions with two label sequences
and can fit them only by reading the words.

For each source path (R2R, first-appearance order, optionally a range of them) one sibling is
drawn from the build's path sampler: the goal room is neither the start room, nor the source's
goal room, nor a hallway; the geodesic lies in the build's R2R range; the oracle must reach it
along the route's doorways, as in `world build`. A source whose start admits no such goal within
30 draws gets none (counted). The siblings are written as a new split of the same build, in its
R2R layout (`{root}/r2r/{out_split}/{out_split}.json.gz` and `_gt.json.gz`), so every command
that takes `--episodes ROOT --split NAME` reads them. Each episode's info names its source path
(`sibling_of`); its trajectory id is the source's plus 1,000,000 (the build's ids are numbers).
Words missing from the build's R2R vocabulary map to its UNK index.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from adageovln.errors import DatasetError, RunFolderError

SIBLING_SEED_CODE = 23  # keeps the siblings' random stream apart from the build's split streams
SIBLING_ID_OFFSET = 1_000_000  # the sibling of path k has trajectory id 1_000_000 + k


def build_siblings(root: str | Path, split: str = "train", out_split: str | None = None,
                   paths: tuple[int, int | None] | None = None, instructions_per_path: int | None = None,
                   seed: int = 0, progress: bool = True) -> dict:
    """Write the siblings of `split`'s R2R paths (`paths`: the range [start, stop) of them) as the
    split `out_split` (default `{split}_siblings`) of the build at `root`; returns its summary
    (also written as `{out_split}_summary.json` beside the episodes). `instructions_per_path`:
    default the build's."""
    from adageovln.config import config_from_dict
    from adageovln.data.episodes import (
        find_episode_file,
        group_by_path,
        load_episodes,
        load_instruction_vocab,
        write_episodes,
        write_gt,
    )
    from adageovln.envs.base import quaternion_to_heading
    from adageovln.envs.world.build import PathSampler, WorldBuildConfig, path_episodes, tokenize
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.envs.world.scenes import SceneStore

    root = Path(root)
    config_file = root / "config.json"
    if not config_file.is_file():
        raise DatasetError(f"{root} has no config.json: pass the folder `adageovln world build --out` wrote")
    cfg = config_from_dict(WorldBuildConfig, json.loads(config_file.read_text()), str(config_file))
    out_split = out_split or f"{split}_siblings"
    folder = root / "r2r" / out_split
    if folder.exists():
        raise RunFolderError(f"{folder} exists; pass another --out-split, or remove it to rebuild")
    source_file = find_episode_file(root, "r2r", split)
    groups = list(group_by_path(load_episodes(source_file, "r2r", split)).values())
    if paths is not None:
        groups = groups[paths[0] : paths[1]]
    if not groups:
        raise DatasetError(f"{source_file}: no R2R paths in the range {paths}; pick another --paths")
    per_path = instructions_per_path or cfg.r2r_instructions_per_path
    if per_path < 1:
        raise ValueError(f"instructions_per_path must be >= 1, got {per_path}")

    store = SceneStore(scenes_dir=root / "scenes", house_config=cfg.house)
    env = WorldEnv(WorldEnvConfig(agent=cfg.agent, max_steps=cfg.max_steps, render_rgb=False, render_depth=False),
                   store=store)
    sampler = PathSampler(store, cfg)
    rng = np.random.default_rng([cfg.seed, seed, SIBLING_SEED_CODE])
    episodes, gt, dropped = [], {}, 0
    for n, group in enumerate(groups):
        source = group[0]
        house = store.house(source.scene_id)
        start = np.asarray(source.start_position, dtype=np.float64)
        heading = quaternion_to_heading(source.start_rotation)
        excluded = {house.room_at(start[0], start[2]), house.room_at(source.goal_position[0], source.goal_position[2])}
        sample = sampler.sample_from(rng, source.scene_id, start, heading, excluded)
        made = None if sample is None else path_episodes(
            env, house, sample, "r2r", out_split, str(SIBLING_ID_OFFSET + int(source.trajectory_id)), per_path, rng,
            len(episodes) + 1, info={"sibling_of": str(source.trajectory_id)})
        if made is None:
            dropped += 1
            continue
        episodes += made[0]
        gt.update(made[1])
        if progress and (n + 1) % 100 == 0:
            print(f"  siblings: {n + 1}/{len(groups)} source paths", flush=True)
    env.close()
    if not episodes:
        raise DatasetError(f"no source path of {source_file} admitted a sibling; the houses may have too few rooms")
    vocab = load_instruction_vocab(source_file)
    for e in episodes:
        e.instruction["instruction_tokens"] = [vocab["word2idx_dict"].get(w, vocab["UNK_INDEX"])
                                               for w in tokenize(e.instruction_text)]
    folder.mkdir(parents=True)
    write_episodes(folder / f"{out_split}.json.gz", episodes, vocab)
    write_gt(folder / f"{out_split}_gt.json.gz", gt)
    summary = {"source_split": split, "split": out_split, "source_paths": len(groups), "paths": len(groups) - dropped,
               "dropped_paths": dropped, "episodes": len(episodes), "seed": seed,
               "paths_range": list(paths) if paths is not None else None}
    (folder / f"{out_split}_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
