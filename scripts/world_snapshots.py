"""Write a few RGB frames, a depth frame and a top-down map of one built-in episode to a folder.

    python scripts/world_snapshots.py --out runs/world_snapshots [--group train] [--house 0] [--camera vlnce_224]

The episode is sampled like `adageovln world build` does; the oracle drives it, and every
`--every`-th frame is saved (rgb_XXX.png), plus depth_000.png (colour-mapped, near = bright),
depth_000.npy (metres), topdown.png (reference path green, oracle trajectory blue) and info.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from adageovln.data.episodes import Episode
from adageovln.envs.base import heading_to_quaternion
from adageovln.envs.world.build import WorldBuildConfig, _PathSampler, _resample
from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
from adageovln.envs.world.generator import house_name, house_summary
from adageovln.envs.world.instructions import describe_path, r2r_instruction
from adageovln.envs.world.oracle import rollout
from adageovln.envs.world.scenes import SceneStore
from adageovln.envs.world.topdown import topdown_map


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--group", default="train", help="house pool: train or val_unseen")
    ap.add_argument("--house", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--camera", default="vlnce_224")
    ap.add_argument("--every", type=int, default=8)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("rgb_*.png"):
        old.unlink()
    cfg = WorldBuildConfig(seed=args.seed)
    store = SceneStore()
    scene = house_name(args.group, args.house, args.seed)
    sampler = _PathSampler(store, cfg)
    rng = np.random.default_rng(args.seed)
    start, heading, path, geo, keys = sampler.sample(rng, scene, "r2r")
    text = r2r_instruction(describe_path(store.house(scene), path, heading), rng)
    episode = Episode("1", "1", scene, tuple(start), tuple(heading_to_quaternion(heading)), tuple(path[-1]), 3.0,
                      [tuple(p) for p in _resample(path)], text)
    env = WorldEnv(WorldEnvConfig(camera_preset=args.camera), store=store)
    gt, pairs, info = rollout(env, episode, waypoints=keys, collect_observations=True)
    for i, (obs, action) in enumerate(pairs):
        if i % args.every == 0 or i == len(pairs) - 1:
            Image.fromarray(obs.rgb).save(out / f"rgb_{i:03d}.png")
    depth = pairs[0][0].depth
    np.save(out / "depth_000.npy", depth)
    norm = np.clip(1.0 - depth / max(float(depth.max()), 1e-6), 0.0, 1.0)
    Image.fromarray((np.stack([norm, norm ** 2, 0.3 + 0.7 * (1 - norm)], axis=-1) * 255).astype(np.uint8)).save(
        out / "depth_000.png")
    topdown_map(store.house(scene), episode.reference_path, gt["locations"], episode.goal_position,
                grid=env.grid).save(out / "topdown.png")
    (out / "info.json").write_text(json.dumps({
        "scene": scene, "instruction": text, "geodesic_m": geo, "actions": gt["actions"],
        "metrics": info["metrics"], "depth_range_m": [float(depth.min()), float(depth.max())],
        "house": house_summary(store.house(scene)),
    }, indent=2) + "\n")
    print(f"wrote {len(list(out.iterdir()))} files to {out}\n{text}\n{house_summary(store.house(scene))}")
    env.close()


if __name__ == "__main__":
    main()
