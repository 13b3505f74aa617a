"""StreamVLN / JanusVLN trajectory annotations (`annotations.json`), read and written as is.

Layout of a trajectory dataset root::

    {root}/annotations.json        [{"id", "video", "instructions": [...], "actions": [-1, a1, ..., aT]}, ...]
    {root}/{video}/rgb/{NNN}.jpg   frame i (zero-padded index; .jpg or .png), i = 0..T
    {root}/{video}/depth/{NNN}.png optional: uint16 z-depth in millimetres (ours, for geometry pretraining)
    {root}/{video}/camera.json     optional: per-frame intrinsics and camera-from-world extrinsics (ours)

`actions[0] = -1` aligns with frame 0; frame i (i ≥ 1) is the observation after action `actions[i]`
(Habitat ids: 0 STOP, 1 MOVE_FORWARD, 2 TURN_LEFT, 3 TURN_RIGHT). The action taken *at* frame i is
therefore `actions[i + 1]`, and STOP at the last frame (StreamVLN's `actions[1:] + [0]`). DAgger
trajectories hold the teacher's labels in `actions` (the frames come from the learner's states);
extra keys (`executed_actions`, `final_label`, ...) are kept on reading and writing. `video` is
relative to the root (StreamVLN writes `images/{scene}_{dataset}_{episode:06d}`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from adageovln.errors import DatasetError, DatasetNotFound, RunFolderError

ANNOTATIONS_FILE = "annotations.json"
FRAME_SUFFIXES = (".jpg", ".jpeg", ".png")
VALID_ACTIONS = (0, 1, 2, 3)


@dataclass
class Annotation:
    """One trajectory of an `annotations.json`: `actions` keeps the leading −1 (see module doc)."""

    id: str
    video: str
    instructions: list[str]
    actions: list[int]
    extra: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.actions)

    def step_labels(self) -> list[int]:
        """The action to take at each frame 0..T: `actions[1:] + [STOP]` (StreamVLN), or, where a
        collector recorded one (a DAgger episode cut off before the teacher's STOP), `+ [final_label]`."""
        return [*self.actions[1:], int(self.extra.get("final_label", 0))]

    def to_json(self) -> dict:
        return {**self.extra, "id": self.id, "video": self.video, "instructions": list(self.instructions),
                "actions": list(self.actions)}


def _check(record, path: Path, index: int) -> Annotation:
    where = f"{path}: entry #{index}"
    if not isinstance(record, dict):
        raise DatasetError(f"{where} is a {type(record).__name__}; expected an object with id, video, instructions, actions")
    for key in ("id", "video", "instructions", "actions"):
        if key not in record:
            raise DatasetError(f"{where} (id {record.get('id', '?')}) lacks {key!r}; StreamVLN entries have id, video, instructions, actions")
    instructions = record["instructions"]
    if isinstance(instructions, str):
        instructions = [instructions]
    if not isinstance(instructions, list) or not instructions or not all(isinstance(t, str) and t.strip() for t in instructions):
        raise DatasetError(f"{where} (id {record['id']}): 'instructions' must be a non-empty list of non-empty strings")
    actions = record["actions"]
    if not isinstance(actions, list) or not actions or actions[0] != -1:
        raise DatasetError(f"{where} (id {record['id']}): 'actions' must be a list starting with -1 (aligned with frame 0)")
    bad = [a for a in actions[1:] if a not in VALID_ACTIONS]
    if bad:
        raise DatasetError(f"{where} (id {record['id']}): actions {bad[:5]} are not Habitat ids 0..3")
    extra = {k: v for k, v in record.items() if k not in ("id", "video", "instructions", "actions")}
    return Annotation(str(record["id"]), str(record["video"]), list(instructions), [int(a) for a in actions], extra)


def read_annotations(root_or_file: str | Path) -> list[Annotation]:
    """The entries of `{root}/annotations.json` (or of the given file), validated."""
    path = Path(root_or_file)
    if path.is_dir():
        path = path / ANNOTATIONS_FILE
    if not path.is_file():
        raise DatasetNotFound(f"{path} not found; a trajectory dataset root holds {ANNOTATIONS_FILE}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, list):
        raise DatasetError(f"{path}: expected a JSON list of trajectories (StreamVLN annotations.json), got {type(data).__name__}")
    entries = [_check(r, path, i) for i, r in enumerate(data)]
    ids = [e.id for e in entries]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})[:5]
        raise DatasetError(f"{path}: duplicate trajectory ids {dup}")
    return entries


def write_annotations(root_or_file: str | Path, entries: list[Annotation]) -> Path:
    """Write entries atomically (temporary file, then rename); returns the file path."""
    path = Path(root_or_file)
    if path.suffix != ".json":
        path = path / ANNOTATIONS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps([e.to_json() for e in entries], ensure_ascii=False, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def check_new_root(src: str | Path, dst: str | Path) -> None:
    """Refuse to write a root's new annotations over the root itself (call before the slow work)."""
    if Path(src).resolve() == Path(dst).resolve():
        raise RunFolderError(f"--out {dst} is the source root itself; write the new annotations into a new root")


def write_linked_root(src: str | Path, dst: str | Path, entries: list[Annotation]) -> Path:
    """A new trajectory root `dst` over `src`'s frames: `entries` (new annotations of `src`'s
    trajectories, same ids and frames) in `dst/annotations.json`, and a link to each of `src`'s
    top-level frame folders the entries use. Refuses `dst` = `src`, and a `dst` whose folder of that
    name is not already such a link. Returns the annotations file."""
    src, dst = Path(src), Path(dst)
    check_new_root(src, dst)
    dst.mkdir(parents=True, exist_ok=True)
    for top in sorted({Path(e.video).parts[0] for e in entries}):
        target, link = (src / top).resolve(), dst / top
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.exists() or link.is_symlink():
            raise RunFolderError(f"{link} exists and is not a link to {target}; pick a new --out")
        link.symlink_to(target, target_is_directory=True)
    return write_annotations(dst, entries)


def frame_paths(root: str | Path, entry: Annotation, kind: str = "rgb") -> list[Path]:
    """The frame files of `entry` in index order (`{root}/{video}/{kind}/*`); their count must equal
    the number of frames (len(actions))."""
    folder = Path(root) / entry.video / kind
    if not folder.is_dir():
        raise DatasetNotFound(f"trajectory {entry.id}: frame folder {folder} not found")
    suffixes = FRAME_SUFFIXES if kind == "rgb" else (".png",)
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in suffixes), key=lambda p: (len(p.stem), p.stem))
    if len(files) != entry.num_frames:
        raise DatasetError(
            f"trajectory {entry.id}: {folder} holds {len(files)} {kind} frames but its actions imply "
            f"{entry.num_frames} (one per action plus the start frame)"
        )
    return files
