"""Relabel STOP near the goal in collected trajectories (a label augmentation).

The oracle answers STOP within 0.25 m of the goal while success allows 3 m, so a path holds one
STOP frame that looks like the MOVE_FORWARD frames before it, and SFT at small scale never learns
to win with STOP. `relabel_stop` labels STOP at every frame closer than `radius` m (geodesic) to
the goal instead. The frames, ids and frame counts stay the same, so a feature cache of the
source root serves the relabelled root unchanged.

With `in_view` (m), STOP is labelled only where the frame also shows the instruction's goal
landmark within `in_view` m, in the camera's field of view (`adageovln.envs.world.goal_view`; for a
goal the instruction names by its room, where the agent stands in it): a visually grounded STOP,
one the view can tell, so that a wide `radius` (the 3 m of success) does not label STOP at frames
that face a wall. It needs the entries' recorded `poses`.

Distances come from replaying each trajectory's executed actions in the world it was collected in
(`executed_actions` for DAgger data, the labels themselves for oracle data); the world's dynamics
are deterministic, so the replay visits the recorded states.

`relabel_root(src, dst, env, episodes, radius, in_view=None)` writes `dst/annotations.json` and links the frame
folders of `src` into `dst`. Each entry keeps its original labels under `original_actions`, the
radius under `stop_relabel_radius`, its step labels before relabelling under `original_labels`
(a relabelled root relabelled again starts from them: relabel(relabel(x, 3 m), 1 m) labels as
relabel(x, 1 m)), and the actions that moved the agent under `executed_actions`
(an oracle trajectory's original labels), so a dialogue window shows them as its answers and
supervises the relabelled STOP (`adageovln.training.step_samples`).

In the built-in world, an entry with recorded `poses` also gets its per-frame sub-goal targets
(`subgoal_rooms`, `route_turns`, `goal_distance_bins`, ...: `adageovln.envs.world.subgoals.route_targets`)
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


def recorded_moves(entry: Annotation) -> list[int]:
    """The T − 1 actions that took the agent from each frame of `entry` (T frames) to the next:
    `executed_actions` for DAgger data, the labels themselves for oracle data."""
    executed = entry.extra.get("executed_actions")
    moves = list(executed[:-1]) if executed is not None else list(entry.actions[1:])
    if len(moves) != entry.num_frames - 1:
        raise DatasetError(f"trajectory {entry.id}: {len(moves)} executed moves for {entry.num_frames} frames")
    return moves


def goal_distances(env, episode, entry: Annotation) -> list[float]:
    """Geodesic distance to the goal at each frame 0..T of `entry`, by replaying its moves from
    `episode`'s start through the episode loop (`env` a `WorldEnv` of the split it was collected in)."""
    moves = recorded_moves(entry)
    distances: list[float] = []
    replay = iter(moves)
    done = rollout(env, episode, lambda env_, episode_: lambda obs, info: next(replay),
                   observe=lambda obs, finished: distances.append(float(env.distance_to_goal())), max_actions=len(moves))
    if len(done.actions) < len(moves):
        raise DatasetError(f"trajectory {entry.id}: the replay ended after {len(done.actions)} of {len(moves)} moves; "
                           "was it collected in another world or split?")
    return distances


def relabel_stop(entry: Annotation, distances: list[float], radius: float,
                 sees: list[bool] | None = None) -> tuple[Annotation, int]:
    """`entry` with STOP labelled at every frame whose distance is below `radius` (m) and, where
    `sees` (per frame) is given, that sees the goal, and the number of frames whose label changed
    to STOP. The labels relabelled are those before any earlier relabelling (`original_labels`),
    so relabelling a relabelled entry equals relabelling its source: radii do not stack."""
    if radius <= 0:
        raise ConfigError(f"radius must be > 0 m, got {radius}")
    labels = _labels_before_relabelling(entry)
    if len(distances) != len(labels) or (sees is not None and len(sees) != len(labels)):
        raise DatasetError(f"trajectory {entry.id}: {len(distances)} distances"
                           f"{'' if sees is None else f' and {len(sees)} views'} for {len(labels)} frames")
    sees = [True] * len(labels) if sees is None else sees
    new = [STOP if d < radius and seen else label for label, d, seen in zip(labels, distances, sees, strict=True)]
    changed = sum(a != b for a, b in zip(labels, new, strict=True))
    extra = {k: v for k, v in entry.extra.items() if k != "final_label"}
    if new[-1] != STOP:
        extra["final_label"] = new[-1]
    extra["original_actions"] = list(entry.extra.get("original_actions", entry.actions))
    extra["executed_actions"] = list(entry.extra.get("executed_actions", labels))  # what moved the agent
    extra["original_labels"] = labels  # a later relabel starts from these, so radii never stack
    extra["stop_relabel_radius"] = radius
    return replace(entry, actions=[-1, *new[:-1]], extra=extra), changed


def _labels_before_relabelling(entry: Annotation) -> list[int]:
    """The step labels `entry` had before any STOP relabelling: its own, or those an earlier
    relabel kept (`original_labels`). An entry relabelled before they were kept cannot say which
    of its STOPs are the teacher's: one clear error instead of STOP labels that stack."""
    if "original_labels" in entry.extra:
        return [int(a) for a in entry.extra["original_labels"]]
    if "stop_relabel_radius" in entry.extra:
        raise DatasetError(f"trajectory {entry.id} was relabelled (radius {entry.extra['stop_relabel_radius']} m) by a "
                           "version that did not keep its original labels, so relabelling it again would keep that "
                           "run's STOP labels; relabel its source root (the collected one) instead")
    return entry.step_labels()


def goal_seen(env, episode, entry: Annotation, in_view: float) -> list[bool]:
    """Per frame of `entry`, whether its recorded pose sees `episode`'s goal landmark within
    `in_view` m in the field of view of `env`'s camera (`env` a `WorldEnv`)."""
    from adageovln.envs.world.goal_view import GoalView

    poses = entry.extra.get("poses")
    if poses is None or len(poses) != entry.num_frames:
        raise DatasetError(f"trajectory {entry.id}: relabelling STOP in view needs its per-frame poses "
                           f"({0 if poses is None else len(poses)} for {entry.num_frames} frames); collect it with "
                           "this version of collect-trajectories, or relabel without --in-view")
    view = GoalView(env.store.house(episode.scene_id), episode.goal_position)
    return view.seen_along(poses, in_view, env.camera.hfov_deg)


def relabel_root(src: str | Path, dst: str | Path, env, episodes: list, radius: float,
                 in_view: float | None = None) -> RelabelStats:
    """Relabel every trajectory of root `src` into root `dst` (see module doc)."""
    if in_view is not None and not in_view > 0:
        raise ConfigError(f"in_view must be > 0 m (or None), got {in_view}")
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
        distances = goal_distances(env, episode, entry)
        sees = None if in_view is None else goal_seen(env, episode, entry, in_view)
        relabelled, changed = relabel_stop(entry, distances, radius, sees)
        if in_view is not None:
            relabelled.extra["stop_relabel_in_view"] = in_view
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
