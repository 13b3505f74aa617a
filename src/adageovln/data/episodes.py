"""R2R-CE and RxR-CE episode and gt files (VLN-CE and StreamVLN/JanusVLN layouts).

Layouts understood by `find_episode_file(root, dataset, split, role)`:
- VLN-CE:     {root}/{split}/{split}.json.gz           (R2R_VLNCE_v1-3_preprocessed)
              {root}/{split}/{split}_{role}.json.gz    (RxR_VLNCE_v0)
- StreamVLN / JanusVLN: {root}/r2r/{split}/{split}.json.gz, {root}/rxr/{split}/{split}_{role}.json.gz
  (root = data/datasets); InternNav's English-only {split}_{role}_en.json.gz is accepted as well.
GT files sit beside them as {stem}_gt.json.gz: {episode_id: {locations, actions, forward_steps}}.
R2R files carry `instruction_vocab` (mandatory for habitat's R2RVLN-v1), RxR files do not.
A malformed file is one `DatasetError` naming the file, the episode and the field: positions
(start, goal, reference path, gt locations) must be finite numbers.
"""

from __future__ import annotations

import gzip
import json
import math
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adageovln.constants import SUCCESS_DISTANCE
from adageovln.errors import DatasetError, DatasetNotFound

DEFAULT_RXR_LANGUAGES = ("en-US", "en-IN")


@dataclass
class Episode:
    """One VLN-CE episode. Positions are world [x, y, z] (Y up), rotations [x, y, z, w].

    `instruction` keeps the file's whole instruction record (RxR adds language, instruction_id,
    timed_instruction, ...); `info` keeps the file's info (geodesic_distance for R2R, role for RxR).
    """

    episode_id: str
    trajectory_id: str
    scene_id: str
    start_position: tuple[float, float, float]
    start_rotation: tuple[float, float, float, float]
    goal_position: tuple[float, float, float]
    goal_radius: float
    reference_path: list[tuple[float, float, float]]
    instruction_text: str
    instruction: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    dataset: str = "r2r"
    split: str = ""

    @property
    def language(self) -> str | None:
        return self.instruction.get("language")

    @property
    def role(self) -> str | None:
        return self.info.get("role")

    def to_json(self) -> dict[str, Any]:
        """The episode as it appears in a VLN-CE episode file."""
        out: dict[str, Any] = {
            "episode_id": _maybe_int(self.episode_id) if self.dataset == "r2r" else self.episode_id,
            "trajectory_id": _maybe_int(self.trajectory_id) if self.dataset == "r2r" else self.trajectory_id,
            "scene_id": self.scene_id,
            "start_position": list(self.start_position),
            "start_rotation": list(self.start_rotation),
            "info": dict(self.info),
            "goals": [{"position": list(self.goal_position), "radius": self.goal_radius}],
            "reference_path": [list(p) for p in self.reference_path],
            "instruction": {**self.instruction, "instruction_text": self.instruction_text},
        }
        return out


@dataclass
class GroundTruth:
    """gt of one episode: agent locations float [T+1, 3] of the oracle, its action ids [T] (ending
    with STOP = 0) and the number of MOVE_FORWARD actions."""

    locations: list[tuple[float, float, float]]
    actions: list[int]
    forward_steps: int


def _maybe_int(v: str) -> int | str:
    return int(v) if str(v).isdigit() else v


def _read_json_gz(path: Path) -> Any:
    if not path.exists():
        raise DatasetNotFound(f"{path}: file not found")
    try:
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not a readable (gzipped) JSON file ({exc})") from exc


def _write_json_gz(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with gzip.open(tmp, "wt", encoding="utf-8", compresslevel=6) as f:
        json.dump(data, f, separators=(",", ":"))
    tmp.replace(path)


def _stem(dataset: str, split: str, role: str) -> str:
    return f"{split}" if dataset == "r2r" else f"{split}_{role}"


def find_episode_file(root: str | Path, dataset: str, split: str, role: str = "guide") -> Path:
    """The episode file of (dataset, split, role) under `root` in any supported layout."""
    if dataset not in ("r2r", "rxr"):
        raise DatasetError(f"dataset must be 'r2r' or 'rxr', got {dataset!r}")
    root = Path(root)
    stem = _stem(dataset, split, role)
    candidates = [root / split / f"{stem}.json.gz", root / dataset / split / f"{stem}.json.gz"]
    if dataset == "rxr":
        candidates += [root / split / f"{stem}_en.json.gz", root / dataset / split / f"{stem}_en.json.gz"]
    for c in candidates:
        if c.exists():
            return c
    raise DatasetNotFound(
        f"no {dataset} episode file for split {split!r} under {root}; looked for "
        + ", ".join(str(c) for c in candidates)
    )


def find_gt_file(episode_file: str | Path) -> Path:
    """The gt file beside an episode file: {stem}_gt.json.gz."""
    p = Path(episode_file)
    name = p.name
    for suffix in (".json.gz", ".json"):
        if name.endswith(suffix):
            return p.with_name(name[: -len(suffix)] + "_gt" + suffix)
    raise DatasetError(f"{p}: episode files end with .json.gz or .json")


def _field(record: dict, key: str, path: Path, index: int, kind=None):
    if key not in record:
        raise DatasetError(f"{path}: episode #{index} (id {record.get('episode_id', '?')}) lacks field {key!r}")
    value = record[key]
    if kind is not None and not isinstance(value, kind):
        raise DatasetError(f"{path}: episode #{index} field {key!r} must be {kind}, got {type(value).__name__}")
    return value


def _numbers(value: Any, what: str, length: int) -> tuple[float, ...]:
    """`value` as `length` finite floats; a DatasetError message tail `what ...` otherwise."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise DatasetError(f"{what} must be a list of {length} numbers, got {value!r}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise DatasetError(f"{what} must be {length} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _parse_episode(record: Any, path: Path, index: int, dataset: str, split: str) -> Episode:
    if not isinstance(record, dict):
        raise DatasetError(f"{path}: episode #{index} is a {type(record).__name__}, expected an object")
    episode_id = str(_field(record, "episode_id", path, index))
    where = f"{path}: episode #{index} (id {episode_id})"
    start = _field(record, "start_position", path, index)
    rot = _field(record, "start_rotation", path, index)
    goals = _field(record, "goals", path, index, list)
    if not goals or not isinstance(goals[0], dict) or "position" not in goals[0]:
        raise DatasetError(f"{where} field 'goals' needs at least one {{'position': [x, y, z]}}")
    instruction = _field(record, "instruction", path, index, dict)
    if "instruction_text" not in instruction:
        raise DatasetError(f"{where} field 'instruction' lacks 'instruction_text'")
    ref = _field(record, "reference_path", path, index, list)
    try:
        start = _numbers(start, "field 'start_position'", 3)
        rot = _numbers(rot, "field 'start_rotation'", 4)
        goal = _numbers(goals[0]["position"], "field 'goals[0].position'", 3)
        radius = _numbers([goals[0].get("radius", SUCCESS_DISTANCE)], "field 'goals[0].radius'", 1)[0]
        reference = [_numbers(p, f"field 'reference_path[{i}]'", 3) for i, p in enumerate(ref)]
    except DatasetError as exc:
        raise DatasetError(f"{where} {exc}; fix or drop that episode") from None
    return Episode(
        episode_id=episode_id,
        trajectory_id=str(record.get("trajectory_id", record["episode_id"])),
        scene_id=str(_field(record, "scene_id", path, index, str)),
        start_position=start,
        start_rotation=rot,
        goal_position=goal,
        goal_radius=radius,
        reference_path=reference,
        instruction_text=str(instruction["instruction_text"]),
        instruction=dict(instruction),
        info=dict(record.get("info") or {}),
        dataset=dataset,
        split=split,
    )


def load_episodes(
    source: str | Path,
    dataset: str | None = None,
    split: str | None = None,
    roles: tuple[str, ...] = ("guide",),
    languages: tuple[str, ...] | None = DEFAULT_RXR_LANGUAGES,
) -> list[Episode]:
    """Episodes of one file, or of (dataset, split, roles) under a dataset root.

    source: an episode file (.json.gz / .json) or a root in the VLN-CE or StreamVLN layout (then
    `dataset` and `split` are required). dataset: "r2r" or "rxr" (for a file: guessed from the
    presence of `instruction_vocab`). roles: RxR roles to load ("guide", "follower"; "*" for both).
    languages: RxR languages kept (default English: en-US, en-IN; None or ("*",) keeps all).
    """
    source = Path(source)
    if source.is_dir():
        if dataset is None or split is None:
            raise DatasetError(f"{source} is a folder: pass dataset ('r2r' or 'rxr') and split (e.g. 'val_unseen')")
        role_list = ("guide", "follower") if "*" in roles else roles
        files = [find_episode_file(source, dataset, split, role) for role in (role_list if dataset == "rxr" else ("",))]
    else:
        files = [source]
    episodes: list[Episode] = []
    for path in files:
        data = _read_json_gz(path)
        if not isinstance(data, dict) or "episodes" not in data:
            raise DatasetError(f"{path}: expected a top-level object with field 'episodes'")
        kind = dataset or ("r2r" if "instruction_vocab" in data else "rxr")
        if kind == "r2r" and "instruction_vocab" not in data:
            raise DatasetError(f"{path}: an R2R-CE file needs field 'instruction_vocab' (habitat's R2RVLN-v1 requires it)")
        if not isinstance(data["episodes"], list):
            raise DatasetError(f"{path}: field 'episodes' must be a list")
        name_split = split or path.parent.name
        for i, record in enumerate(data["episodes"]):
            ep = _parse_episode(record, path, i, kind, name_split)
            if kind == "rxr":
                if "*" not in roles and ep.role is not None and ep.role not in roles:
                    continue
                if languages and "*" not in languages and ep.language not in languages:
                    continue
            episodes.append(ep)
    return episodes


def load_gt(path: str | Path) -> dict[str, GroundTruth]:
    """gt records keyed by episode id (str) from a {split}_gt.json.gz file."""
    path = Path(path)
    data = _read_json_gz(path)
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: a gt file is an object keyed by episode_id")
    out = {}
    for key, rec in data.items():
        for name in ("locations", "actions"):
            if not isinstance(rec, dict) or name not in rec:
                raise DatasetError(f"{path}: gt of episode {key!r} lacks field {name!r}")
        locs = rec["locations"]
        if not isinstance(locs, list) or not locs:
            raise DatasetError(f"{path}: gt of episode {key!r} field 'locations' must be a non-empty list of [x, y, z]")
        try:
            points = [_numbers(p, f"field 'locations[{i}]'", 3) for i, p in enumerate(locs)]
        except DatasetError as exc:
            raise DatasetError(f"{path}: gt of episode {key!r} {exc}") from None
        if not isinstance(rec["actions"], list) or not all(isinstance(a, int) and not isinstance(a, bool)
                                                           for a in rec["actions"]):
            raise DatasetError(f"{path}: gt of episode {key!r} field 'actions' must be a list of integer action ids")
        actions = list(rec["actions"])
        fwd = rec.get("forward_steps", sum(1 for a in actions if a == 1))
        out[str(key)] = GroundTruth(points, actions, int(fwd))
    return out


def load_instruction_vocab(path: str | Path) -> dict[str, Any]:
    """The `instruction_vocab` of an R2R-CE episode file (word_list, word2idx_dict, UNK_INDEX, ...)."""
    data = _read_json_gz(Path(path))
    if not isinstance(data, dict) or "instruction_vocab" not in data:
        raise DatasetError(f"{path}: an R2R-CE file needs field 'instruction_vocab'")
    return data["instruction_vocab"]


def write_episodes(path: str | Path, episodes: list[Episode], vocab: dict[str, Any] | None = None) -> None:
    """Write a VLN-CE episode file; `vocab` (R2R only) becomes `instruction_vocab`."""
    data: dict[str, Any] = {"episodes": [e.to_json() for e in episodes]}
    if vocab is not None:
        data["instruction_vocab"] = vocab
    _write_json_gz(Path(path), data)


def write_gt(path: str | Path, gt: dict[str, GroundTruth]) -> None:
    _write_json_gz(
        Path(path),
        {k: {"locations": [list(p) for p in g.locations], "actions": list(g.actions), "forward_steps": g.forward_steps}
         for k, g in gt.items()},
    )


def path_key(scene: str, dataset: str, trajectory_id) -> str:
    """The trajectory id a reference path gets in collected data: `{scene}_{dataset}_{trajectory_id}`,
    the path's id zero-padded to 6 digits when it is a number (`scene`: the scene file's stem)."""
    text = str(trajectory_id)
    return f"{scene}_{dataset}_{int(text):06d}" if text.isdigit() else f"{scene}_{dataset}_{text}"


def group_by_path(episodes: Iterable) -> OrderedDict[str, list]:
    """Episodes keyed by trajectory id (`path_key`: one key per reference path)."""
    groups: OrderedDict[str, list] = OrderedDict()
    for ep in episodes:
        scene = str(ep.scene_id).split("/")[-1].split(".")[0]
        groups.setdefault(path_key(scene, ep.dataset, ep.trajectory_id), []).append(ep)
    return groups


def select_paths(episodes: list, paths: tuple[int, int | None] | None = None, one_per_path: bool = False) -> list:
    """The episodes of reference paths `[start, stop)` of `episodes` (paths in first-appearance
    order; None = all). With `one_per_path`, path i (counted over all paths, before the range) keeps
    only its episode i mod (its episode count): one instruction per path, the instructions taken in
    turn, so a range selects the same episodes as the whole list does."""
    groups = list(group_by_path(episodes).values())
    if one_per_path:
        groups = [[group[i % len(group)]] for i, group in enumerate(groups)]
    if paths is not None:
        groups = groups[paths[0] : paths[1]]
    return [ep for group in groups for ep in group]
