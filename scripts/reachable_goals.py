"""Whether WorldEnv's grid reaches each episode's goal from its start, in a built world.

    python scripts/reachable_goals.py WORLD_DIR [--dataset r2r] [--split train] [--episodes 4426 1354]

With --episodes: for each of those episode ids of (dataset, split), the scene, the env's
`distance_to_goal()` at reset and the file's `info.geodesic_distance` (the builder's 0.1 m grid).
Without: `WorldEnv.check_episode` on one episode per (scene, start, goal) of the split, and a count
of those whose goal is unreachable (each one's error is printed).
"""

from __future__ import annotations

import argparse
import time

from adageovln.data.episodes import find_episode_file, load_episodes
from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
from adageovln.errors import DatasetError


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("world", help="a built world folder (adageovln world build --out)")
    parser.add_argument("--dataset", default="r2r", choices=["r2r", "rxr"])
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", nargs="*", default=None, help="episode ids to print distance_to_goal of")
    args = parser.parse_args()
    episodes = load_episodes(find_episode_file(args.world, args.dataset, args.split))
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=f"{args.world}/scenes")
    if args.episodes:
        by_id = {str(e.episode_id): e for e in episodes}
        missing = [i for i in args.episodes if i not in by_id]
        if missing:
            raise SystemExit(f"--episodes {' '.join(missing)}: not in {args.dataset}/{args.split} of {args.world}")
        for eid in args.episodes:
            episode = by_id[eid]
            env.reset(episode)
            print(f"{eid:>8} {episode.scene_id:<24} distance_to_goal {env.distance_to_goal():8.4f}  "
                  f"file geodesic {episode.info.get('geodesic_distance')}")
        return
    unique = {}
    for e in episodes:
        unique.setdefault((e.scene_id, tuple(e.start_position), tuple(e.goal_position)), e)
    t0, unreachable = time.perf_counter(), 0
    for key in sorted(unique):
        try:
            env.check_episode(unique[key])
        except DatasetError as exc:
            unreachable += 1
            print(f"  {exc}")
    seconds = time.perf_counter() - t0
    print(f"{args.dataset}/{args.split}: {len(episodes)} episodes, {len(unique)} (scene, start, goal), "
          f"{unreachable} failing check_episode; {seconds / max(len(unique), 1):.4f} s each")


if __name__ == "__main__":
    main()
