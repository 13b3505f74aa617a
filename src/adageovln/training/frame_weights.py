"""Per-frame loss multipliers of trajectories (`frame_weights`), and the roots that carry them.

A trajectory may carry `frame_weights` in its annotation's extra fields: one number ≥ 0 per frame,
which SFT multiplies into the weight of the turn that frame shows (`step_samples`, `sft`). Three
writers put them where the labels need the most of the model:

- `mark_partings` (`sibling_pairs`, `adageovln mark-partings`): the frames where a path and its
  sibling part, which only the instruction can tell apart;
- `mark_label_changes` (`adageovln mark-label-changes`): the frames where the label changes after a
  run of at least `min_run` equal labels — the end of a turn run (the first MOVE_FORWARD once the
  agent faces the route) above all. A dialogue policy sees its previous answer, so copying it is right
  at every frame inside a run and wrong at exactly these; session 26 measured the shipped policy
  right on 98.9% of the turn frames of its own training trajectories' openings but on 32.8% of the
  frames that end those turn runs.

- `mark_looks` (`adageovln mark-looks`): the frames of explorer-teacher trajectories
  (`collect-trajectories --teacher explorer`) where the teacher has just looked through a doorway
  and goes through it or on to the next one (`envs.world.explorer.DoorExplorer.looks`, found by
  replaying the recorded moves): the room the instruction names against the room the view shows.

All three write new roots over the old frames (`data.annotations.write_linked_root`): the same ids and
frames, so the source roots' feature caches serve them unchanged.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from adageovln.constants import ACTION_NAMES, STOP
from adageovln.data.annotations import Annotation, check_new_root, write_linked_root
from adageovln.data.trajectories import Trajectories
from adageovln.errors import DatasetError

TURNS = frozenset({ACTION_NAMES.index("TURN_LEFT"), ACTION_NAMES.index("TURN_RIGHT")})


def read_frame_weights(entry: Annotation) -> list[float] | None:
    """A trajectory's `frame_weights` (one number ≥ 0 per frame), checked; None where it has none."""
    weights = entry.extra.get("frame_weights")
    if weights is None:
        return None
    if len(weights) != entry.num_frames or any(not (float(w) >= 0) for w in weights):
        raise DatasetError(f"trajectory {entry.id}: frame_weights must hold one number >= 0 per frame ({entry.num_frames}), "
                           f"got {len(weights)} values; write them again with mark-partings or mark-label-changes")
    return [float(w) for w in weights]


def scale_frames(entry: Annotation, frames: list[int], weight: float) -> Annotation:
    """`entry` with its `frame_weights` (1 where it has none) multiplied by `weight` at `frames`
    (indices of its frames)."""
    weights = read_frame_weights(entry) or [1.0] * entry.num_frames
    for f in frames:
        weights[f] *= weight
    return replace(entry, extra={**entry.extra, "frame_weights": weights})


def checked_marking(writer: str, roots: list[str | Path], out: str | Path, weight: float, span: int) -> list[Path]:
    """The checks of a writer of marked roots (`writer`: its name, for the errors), before the slow
    work: weight > 0, span ≥ 1, root names that differ (each goes to `out/NAME`) and no root written
    over itself. Returns the roots as paths."""
    if not weight > 0 or span < 1:
        raise ValueError(f"{writer} needs weight > 0 and span >= 1, got weight {weight} and span {span}")
    paths = [Path(r) for r in roots]
    names = [r.name for r in paths]
    if len(set(names)) != len(names):
        raise ValueError(f"{writer} writes out/NAME per root, but the roots' names repeat: {names}")
    for root in paths:
        check_new_root(root, Path(out) / root.name)
    return paths


def label_changes(labels: list[int], min_run: int = 1, after: frozenset[int] | None = None) -> list[int]:
    """The frames f ≥ 1 whose label differs from frame f − 1's, where the run of equal labels ending
    at f − 1 is at least `min_run` long and (with `after`) its label is one of `after`.
    `labels [T]`: per-frame labels (`Annotation.step_labels`)."""
    if min_run < 1:
        raise ValueError(f"label_changes needs min_run >= 1, got {min_run}")
    changes, run = [], 1
    for f in range(1, len(labels)):
        if labels[f] == labels[f - 1]:
            run += 1
            continue
        if run >= min_run and (after is None or labels[f - 1] in after):
            changes.append(f)
        run = 1
    return changes


def mark_label_changes(sources: list[str | Path], out: str | Path, weight: float, min_run: int = 1,
                       span: int = 1, after_turns: bool = False) -> dict[str, int]:
    """Write `out/{name}` for each root of `sources` (names: the roots' folder names, which must
    differ): the same trajectories and frames (linked), with `frame_weights` multiplied by `weight`
    at each `label_changes` frame f (after runs of ≥ `min_run`; with `after_turns` only the ends of
    turn runs) and the `span` − 1 frames after it. Returns `trajectories` (with at least one
    weighted frame) and `frames` (weighted frames)."""
    roots = checked_marking("mark_label_changes", sources, out, weight, span)
    out = Path(out)
    marked = frames = 0
    for root in roots:
        entries = []
        for entry in Trajectories(root).entries:
            changes = label_changes(entry.step_labels(), min_run, TURNS if after_turns else None)
            chosen = sorted({f + d for f in changes for d in range(span) if f + d < entry.num_frames})
            if chosen:
                entry = scale_frames(entry, chosen, weight)
                marked += 1
                frames += len(chosen)
            entries.append(entry)
        write_linked_root(root, out / root.name, entries)
    if not frames:
        raise DatasetError(f"{[str(r) for r in roots]}: no label changes after runs of >= {min_run} "
                           f"{'turns' if after_turns else 'labels'}; lower --min-run")
    return {"trajectories": marked, "frames": frames}


def mark_looks(sources: list[str | Path], out: str | Path, world: str | Path, split: str, weight: float,
               span: int = 1, dataset: str = "r2r") -> dict[str, int]:
    """Write `out/{name}` for each root of `sources` (explorer-teacher trajectories of `split` of the
    built world `world`): the same trajectories and frames (linked), with
    `frame_weights` multiplied by `weight` at each frame where the teacher looked through a doorway
    (`_explorer_looks`) and the `span` − 1 frames after it. Returns `trajectories` (with a weighted
    frame), `frames` (weighted frames), `looks` and `looks_next` (looks that showed the route's next
    room)."""
    from adageovln.data.episodes import find_episode_file, find_gt_file, load_episodes, load_gt
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig

    roots = checked_marking("mark_looks", sources, out, weight, span)
    world, out = Path(world), Path(out)
    episodes = {str(e.episode_id): e for e in load_episodes(world, dataset, split)}
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=world / "scenes",
                   gt=load_gt(find_gt_file(find_episode_file(world, dataset, split))))
    counts = {"trajectories": 0, "frames": 0, "looks": 0, "looks_next": 0}
    try:
        for root in roots:
            entries = []
            for entry in Trajectories(root).entries:
                ids = entry.extra.get("episode_ids") or []
                episode = episodes.get(str(ids[0])) if ids else None
                if episode is None or episode.scene_id != entry.extra.get("scene_id", episode.scene_id):
                    raise DatasetError(f"trajectory {entry.id} of {root} (scene {entry.extra.get('scene_id')}): no such "
                                       f"episode in {world} {dataset}/{split}; mark-looks needs the world and split "
                                       "it was collected in (--episodes, --split)")
                looks = _explorer_looks(env, episode, entry, root)
                chosen = sorted({f + d for f, _ in looks for d in range(span) if f + d < entry.num_frames})
                counts["looks"] += len(looks)
                counts["looks_next"] += sum(nxt for _, nxt in looks)
                if chosen:
                    entry = scale_frames(entry, chosen, weight)
                    counts["trajectories"] += 1
                    counts["frames"] += len(chosen)
                entries.append(entry)
            write_linked_root(root, out / root.name, entries)
    finally:
        env.close()
    if not counts["frames"]:
        raise DatasetError(f"{[str(r) for r in roots]}: the explorer looked through no doorway on these trajectories; "
                           "were they collected with --teacher explorer?")
    return counts


def _explorer_looks(env, episode, entry: Annotation, root: Path) -> list[tuple[int, bool]]:
    """The explorer teacher's looks on `entry` (`DoorExplorer.looks`: frame, whether it showed the
    route's next room), found by replaying its recorded moves in `env` from `episode`'s start and
    asking a new explorer at every frame; its answers must be the trajectory's teacher labels."""
    from adageovln.envs.world.explorer import DoorExplorer
    from adageovln.evaluation.rollouts import rollout
    from adageovln.training.relabel import recorded_moves

    moves = recorded_moves(entry)
    original = entry.extra.get("original_actions")  # a relabelled root keeps the teacher's labels there
    labels = [*original[1:], STOP] if original is not None else entry.step_labels()
    answers: list[int] = []
    holder: dict[str, DoorExplorer] = {}

    def actor(env_, episode_):
        holder["explorer"] = explorer = DoorExplorer.for_episode(env_, episode_)
        replay = iter(moves)

        def act(obs, info) -> int:
            answers.append(explorer.act(env_.position, env_.heading))
            return next(replay)

        return act

    rollout(env, episode, actor, max_actions=len(moves))
    answers.append(holder["explorer"].act(env.position, env.heading))
    wrong = next((t for t, (a, b) in enumerate(zip(answers, labels, strict=False)) if a != b), None)
    if wrong is not None or len(answers) != len(labels):
        what = (f"the explorer teacher answers {answers[wrong]} at frame {wrong} where its label is {labels[wrong]}"
                if wrong is not None else f"the replay gave {len(answers)} of {len(labels)} frames")
        raise DatasetError(f"trajectory {entry.id} of {root}: {what}; mark-looks reads trajectories the explorer "
                           "teacher labelled (collect-trajectories --teacher explorer), in the world and split they "
                           "came from")
    return holder["explorer"].looks
