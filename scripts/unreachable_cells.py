"""Count navigable points of the built-in world whose geodesic distance reads inf on the grid
although a fine grid reaches them (issue 19: the world's unreachable cells).

    python scripts/unreachable_cells.py [--resolutions 0.1 0.05] [--points 300] [--out runs/unreachable.json]

Per split of the default world build (train and val_seen draw from the train houses, val_unseen
from its own houses), for `--goals` goals per house drawn like episode goals (free cells of the
largest component with 0.3 m clearance, `PathSampler.free_points`) and `--points` uniformly
random positions per goal that are navigable for the agent (the dynamics' exact test), it counts
the positions whose `NavGrid.lookup` is inf at each resolution under test, and of those how many
a reference grid of `--reference` m reaches (finite): the latter are the unreachable cells, the
former minus the latter are pockets no grid reaches. Prints a table and writes JSON with --out.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from adageovln.envs.world.build import SPLITS, PathSampler, WorldBuildConfig
from adageovln.envs.world.generator import house_name
from adageovln.envs.world.navgrid import NavGrid
from adageovln.envs.world.scenes import SceneStore

_SPLIT_SEED = {"train": 1, "val_seen": 2, "val_unseen": 3}


def navigable_points(grid: NavGrid, rng: np.random.Generator, n: int) -> np.ndarray:
    """`n` uniformly random positions float [n, 3] inside the house that the agent may stand on."""
    x0, z0, x1, z1 = grid.bounds
    out = []
    while sum(len(o) for o in out) < n:
        x, z = rng.uniform(x0, x1, 4 * n), rng.uniform(z0, z1, 4 * n)
        ok = grid._navigable_xz(x, z)
        out.append(np.stack([x[ok], np.full(ok.sum(), grid.floor_y), z[ok]], axis=1))
    return np.concatenate(out)[:n]


def count_split(split: str, houses: list[str], resolutions: list[float], reference: float, goals: int, points: int,
                cfg: WorldBuildConfig) -> dict:
    sampler = PathSampler(SceneStore(house_config=cfg.house), cfg)
    result = {"houses": len(houses), "goals": 0, "points": 0,
              "inf": {str(r): 0 for r in resolutions}, "inf_but_reachable": {str(r): 0 for r in resolutions},
              "examples": []}
    for scene in houses:
        house = sampler.store.house(scene)
        grids = {r: NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth), radius=cfg.agent.radius,
                            resolution=r) for r in resolutions}
        fine = None
        rng = np.random.default_rng([cfg.seed, _SPLIT_SEED[split], int(scene.split("_")[-2])])
        free = sampler.free_points(scene)
        for goal in free[rng.choice(len(free), size=goals, replace=False)]:
            pts = navigable_points(grids[resolutions[0]], rng, points)
            result["goals"] += 1
            result["points"] += len(pts)
            for r, grid in grids.items():
                bad = np.flatnonzero(~np.isfinite(grid.lookup_many(grid.distance_field(goal), pts)))
                result["inf"][str(r)] += len(bad)
                if len(bad):
                    if fine is None:
                        fine = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth),
                                       radius=cfg.agent.radius, resolution=reference)
                    reached = np.isfinite(fine.lookup_many(fine.distance_field(goal), pts[bad]))
                    result["inf_but_reachable"][str(r)] += int(reached.sum())
                    for p in pts[bad][reached][:2]:
                        result["examples"].append({"resolution": r, "scene": scene, "goal": goal.round(3).tolist(),
                                                   "position": p.round(3).tolist()})
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolutions", type=float, nargs="+", default=[0.1, 0.05], help="grid cell sizes under test (m)")
    parser.add_argument("--reference", type=float, default=0.025, help="cell size of the reference grid (m)")
    parser.add_argument("--goals", type=int, default=2, help="goals per house")
    parser.add_argument("--points", type=int, default=300, help="navigable positions per goal")
    parser.add_argument("--splits", nargs="+", default=list(SPLITS), choices=SPLITS)
    parser.add_argument("--out", help="write the counts as JSON here")
    args = parser.parse_args()
    cfg = WorldBuildConfig()
    pools = {"train": [house_name("train", i, cfg.seed) for i in range(cfg.train_houses)],
             "val_unseen": [house_name("val_unseen", i, cfg.seed) for i in range(cfg.val_unseen_houses)]}
    rows = {}
    print(f"{'split':<11} {'houses':>6} {'points':>7} " + " ".join(f"{'inf @' + str(r):>10} {'reachable':>9}"
                                                               for r in args.resolutions) + "   seconds")
    for split in args.splits:
        start = time.perf_counter()
        houses = pools["val_unseen" if split == "val_unseen" else "train"]
        goals = args.goals * (len(pools["train"]) // len(houses))  # about as many points per split
        row = count_split(split, houses, args.resolutions, args.reference, goals, args.points, cfg)
        row["seconds"] = round(time.perf_counter() - start, 1)
        rows[split] = row
        print(f"{split:<11} {row['houses']:>6} {row['points']:>7} " + " ".join(
            f"{row['inf'][str(r)]:>10} {row['inf_but_reachable'][str(r)]:>9}" for r in args.resolutions)
              + f"   {row['seconds']:>7}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"reference": args.reference, "agent_radius": cfg.agent.radius,
                                              "splits": rows}, indent=2, allow_nan=False) + "\n")


if __name__ == "__main__":
    main()
