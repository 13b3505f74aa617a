"""Which instruction an evaluated episode reads: its own, or another path's (a language control).

A policy that follows its instruction should fail when it is given the instruction of another
path in the same house: the start pose and the goal stay, the words now lead elsewhere. A policy
that navigates by habit (walk through the next door, stop in the next room) keeps its SR. The
unimodal baselines of VLN (Thomason et al., NAACL 2019) make the same point; `adageovln compare`
of an `own` and an `other_path` run over the same episodes measures it, episode by episode.

`other_path`: the episodes of each scene are grouped by path (`trajectory_id`, in sorted order);
an episode of the k-th path reads the instruction of the same rank among the (k+1)-th path's
(cyclic; its first one when that path has fewer). A scene with a single path takes the first path
of the next scene (scenes sorted, cyclic). The choice depends only on the split's episode file, not
on how many episodes a run plans, so every run of the split gives an episode the same instruction.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict

from adageovln.errors import DatasetError

INSTRUCTION_SOURCES = ("own", "other_path")


def other_path_sources(episodes: list) -> dict[str, object]:
    """episode id -> the episode (of another path) whose instruction it reads under `other_path`."""
    paths: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for episode in episodes:
        paths[episode.scene_id][str(episode.trajectory_id)].append(episode)
    if sum(len(p) for p in paths.values()) < 2:
        raise DatasetError("instruction source 'other_path' needs a split with at least two paths; "
                           "this one has one (use --instruction own)")
    scenes = sorted(paths)
    sources: dict[str, object] = {}
    for s, scene in enumerate(scenes):
        names = sorted(paths[scene])
        for k, name in enumerate(names):
            if len(names) > 1:
                donor = paths[scene][names[(k + 1) % len(names)]]
            else:  # a single path here: the first path of the next scene
                nxt = scenes[(s + 1) % len(scenes)]
                donor = paths[nxt][min(paths[nxt])]
            for rank, episode in enumerate(paths[scene][name]):
                sources[str(episode.episode_id)] = donor[rank] if rank < len(donor) else donor[0]
    return sources


def with_instructions(planned: list, episodes: list, source: str) -> list:
    """`planned` (episodes of the split `episodes`) reading the instructions `source` names; an
    episode given another's instruction records the donor's id in `info["instruction_from"]`."""
    if source not in INSTRUCTION_SOURCES:
        raise ValueError(f"instruction source must be one of {INSTRUCTION_SOURCES}, got {source!r}")
    if source == "own":
        return planned
    sources = other_path_sources(episodes)
    out = []
    for episode in planned:
        donor = sources[str(episode.episode_id)]
        out.append(dataclasses.replace(episode, instruction_text=donor.instruction_text, instruction=donor.instruction,
                                       info={**episode.info, "instruction_from": str(donor.episode_id)}))
    return out
