"""Per-frame loss multipliers of trajectories (`frame_weights`), and the roots that carry them.

A trajectory may carry `frame_weights` in its annotation's extra fields: one number ≥ 0 per frame,
which SFT multiplies into the weight of the turn that frame shows (`step_samples`, `sft`). Two
writers put them where the labels need the most of the model:

- `mark_partings` (`sibling_pairs`, `adageovln mark-partings`): the frames where a path and its
  sibling part, which only the instruction can tell apart;
- `mark_label_changes` (`adageovln mark-label-changes`): the frames where the label changes after a
  run of at least `min_run` equal labels — the end of a turn run (the first MOVE_FORWARD once the
  agent faces the route) above all. A dialogue policy sees its previous answer, so copying it is right
  at every frame inside a run and wrong at exactly these; session 26 measured the shipped policy
  right on 98.9% of the turn frames of its own training trajectories' openings but on 32.8% of the
  frames that end those turn runs.

Both write new roots over the old frames (`data.annotations.write_linked_root`): the same ids and
frames, so the source roots' feature caches serve them unchanged.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from adageovln.constants import ACTION_NAMES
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
