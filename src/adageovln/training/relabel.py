"""Relabel STOP near the goal in collected trajectories (a label augmentation).

The oracle answers STOP within 0.25 m of the goal while success allows 3 m, so a path holds one
STOP frame that looks like the MOVE_FORWARD frames before it, and SFT at small scale never learns
to win with STOP. `relabel_stop` labels STOP at every frame closer than `radius` m (geodesic) to
the goal instead. The frames, ids and frame counts stay the same, so a feature cache of the
source root serves the relabelled root unchanged.

Distances come from replaying each trajectory's executed actions in the world it was collected in
(`executed_actions` for DAgger data, the labels themselves for oracle data); the world's dynamics
are deterministic, so the replay visits the recorded states.

`relabel_root(src, dst, env, episodes, radius)` writes `dst/annotations.json` and links the frame
folders of `src` into `dst`. Each entry keeps its original labels under `original_actions`, the
radius under `stop_relabel_radius`, and the actions that moved the agent under `executed_actions`
(an oracle trajectory's original labels), so a dialogue window shows them as its answers and
supervises the relabelled STOP (`adageovln.training.step_samples`).

In the built-in world, an entry with recorded `poses` also gets its per-frame sub-goal targets
(`subgoal_rooms`, `route_turns`, `goal_distance_bins`: `adageovln.envs.world.subgoals.route_targets`)
written anew, so trajectories collected before a target existed gain it here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from adageovln.constants import STOP
from adageovln.data.annotations import Annotation, check_new_root, read_annotations, write_linked_root
from adageovln.errors import ConfigError, DatasetError
from adageovln.evaluation.rollouts import rollout


@dataclass
class RelabelStats:
    trajectories: int = 0
    frames: int = 0
    relabelled: int = 0  # frames whose label became STOP
    stop_labels: int = 0  # STOP labels after relabelling, the last frames' included


def goal_distances(env, episode, entry: Annotation) -> list[float]:
    """Geodesic distance to the goal at each frame 0..T of `entry`, by replaying its moves from
    `episode`'s start through the episode loop (`env` a `WorldEnv` of the split it was collected in)."""
    executed = entry.extra.get("executed_actions")
    moves = list(executed[:-1]) if executed is not None else list(entry.actions[1:])
    if len(moves) != entry.num_frames - 1:
        raise DatasetError(f"trajectory {entry.id}: {len(moves)} executed moves for {entry.num_frames} frames")
    distances: list[float] = []
    replay = iter(moves)
    done = rollout(env, episode, lambda env_, episode_: lambda obs, info: next(replay),
                   observe=lambda obs, finished: distances.append(float(env.distance_to_goal())), max_actions=len(moves))
    if len(done.actions) < len(moves):
        raise DatasetError(f"trajectory {entry.id}: the replay ended after {len(done.actions)} of {len(moves)} moves; "
                           "was it collected in another world or split?")
    return distances


def relabel_stop(entry: Annotation, distances: list[float], radius: float) -> tuple[Annotation, int]:
    """`entry` with STOP labelled at every frame whose distance is below `radius` (m), and the
    number of frames whose label changed to STOP."""
    if radius <= 0:
        raise ConfigError(f"radius must be > 0 m, got {radius}")
    labels = entry.step_labels()
    if len(distances) != len(labels):
        raise DatasetError(f"trajectory {entry.id}: {len(distances)} distances for {len(labels)} frames")
    new = [STOP if d < radius else label for label, d in zip(labels, distances, strict=True)]
    changed = sum(a != b for a, b in zip(labels, new, strict=True))
    extra = {k: v for k, v in entry.extra.items() if k != "final_label"}
    if new[-1] != STOP:
        extra["final_label"] = new[-1]
    extra["original_actions"] = list(entry.extra.get("original_actions", entry.actions))
    extra["executed_actions"] = list(entry.extra.get("executed_actions", labels))  # what moved the agent
    extra["stop_relabel_radius"] = radius
    return replace(entry, actions=[-1, *new[:-1]], extra=extra), changed


def relabel_root(src: str | Path, dst: str | Path, env, episodes: list, radius: float) -> RelabelStats:
    """Relabel every trajectory of root `src` into root `dst` (see module doc)."""
    src, dst = Path(src), Path(dst)
    check_new_root(src, dst)
    by_id = {str(ep.episode_id): ep for ep in episodes}
    stats = RelabelStats()
    out = []
    for entry in read_annotations(src):
        ids = entry.extra.get("episode_ids") or []
        episode = by_id.get(str(ids[0])) if ids else None
        scene = entry.extra.get("scene_id")
        if episode is None or (scene is not None and episode.scene_id != scene):
            raise DatasetError(
                f"trajectory {entry.id} of {src}: its episode {ids[:1]} (scene {scene}) is not in the given split; "
                "pass the world dataset and split it was collected from (collect-trajectories writes episode_ids "
                "and scene_id)"
            )
        relabelled, changed = relabel_stop(entry, goal_distances(env, episode, entry), radius)
        if getattr(env, "house", None) is not None and len(entry.extra.get("poses", ())) == entry.num_frames:
            from adageovln.envs.world.subgoals import route_targets

            relabelled = replace(relabelled, extra={**relabelled.extra, **route_targets(env, episode, entry.extra["poses"])})
        out.append(relabelled)
        stats.trajectories += 1
        stats.frames += entry.num_frames
        stats.relabelled += changed
        stats.stop_labels += sum(label == STOP for label in relabelled.step_labels())
    write_linked_root(src, dst, out)
    return stats
