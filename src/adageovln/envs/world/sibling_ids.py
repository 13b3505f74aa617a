"""Sibling paths in collected data: their trajectory ids and where their labels part.

A sibling of reference path k (`adageovln world siblings`) is path `SIBLING_ID_OFFSET` + k of the
same house, so the two trajectories' ids (`data.episodes.path_key`) differ only in that number.
"""

from __future__ import annotations

from adageovln.data.episodes import path_key
from adageovln.envs.world.siblings import SIBLING_ID_OFFSET


def parting_step(source: list[int], sibling: list[int]) -> int | None:
    """The first frame whose labels differ (`source`, `sibling`: per-frame labels), None when the
    shorter list is a prefix of the longer one (the two never disagree on a shared frame)."""
    for t, (a, b) in enumerate(zip(source, sibling)):
        if a != b:
            return t
    return None


def sibling_key(source_id: str) -> str | None:
    """The trajectory id of the sibling of a collected path (`data.episodes.path_key`, the path's
    id + `SIBLING_ID_OFFSET`); None for an id with no `{scene}_{dataset}_` prefix and number."""
    prefix, _, number = source_id.rpartition("_")
    scene, _, dataset = prefix.rpartition("_")
    if not (scene and number.isdigit()):
        return None
    return path_key(scene, dataset, int(number) + SIBLING_ID_OFFSET)


def source_key(sibling_id: str) -> str | None:
    """The id of the path whose sibling `sibling_id` is (the inverse of `sibling_key`); None when
    `sibling_id` is no sibling's id."""
    prefix, _, number = sibling_id.rpartition("_")
    scene, _, dataset = prefix.rpartition("_")
    if not (scene and number.isdigit()) or int(number) < SIBLING_ID_OFFSET:
        return None
    return path_key(scene, dataset, int(number) - SIBLING_ID_OFFSET)


def scene_of(trajectory_id: str) -> str:
    """The house of a collected path (`{scene}_{dataset}_{number}`), the id itself when it has no such form."""
    return trajectory_id.rpartition("_")[0].rpartition("_")[0] or trajectory_id
