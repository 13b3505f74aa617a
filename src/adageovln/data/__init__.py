"""R2R-CE / RxR-CE episode and ground-truth files: loading, validation and writing."""

from adageovln.data.episodes import (
    Episode,
    GroundTruth,
    find_episode_file,
    find_gt_file,
    load_episodes,
    load_gt,
    write_episodes,
    write_gt,
)

__all__ = [
    "Episode",
    "GroundTruth",
    "find_episode_file",
    "find_gt_file",
    "load_episodes",
    "load_gt",
    "write_episodes",
    "write_gt",
]
