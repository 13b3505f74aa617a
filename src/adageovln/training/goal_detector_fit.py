"""Training the goal detector (`adageovln.policy.goal_detector`) on the built-in world's frames.

Each frame of the trajectory roots (`world views` folders, oracle or DAgger walks: any root whose
entries carry a `scene_id` and per-frame `poses`) is labelled from its house: the multi-hot set of
landmark phrases (`world_phrases`) it sees within `view_m` m (`envs.world.goal_view.phrases_in_view`), and the type of the room it stands in (none in a
doorway's gap: left out). Houses are read from the world builds given (`--world`, one or more; a
scene found in two is an error). The loss is the per-phrase binary cross-entropy, positives
weighted by `positive_weight`, plus the room head's cross-entropy; frames are flipped left-right
at random (the labels are symmetric).

Validation (`val_data`, other houses) asks what the STOP rule asks: for each frame and each phrase
of a landmark of that frame's house, the detector's probability against whether the frame sees it:
`val_auc` (ROC AUC over those pairs), `val_precision` / `val_recall` at 0.5, `val_pairs`,
`val_positives`; and the room head's `val_room_accuracy`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from adageovln.data.trajectories import Trajectories
from adageovln.errors import ConfigError, DatasetError
from adageovln.policy.goal_detector import GoalDetector, GoalDetectorConfig
from adageovln.training.distributed import DistContext
from adageovln.training.loop import LoopConfig, OptimConfig, config_dict, finished_before, save_recipe, train


def world_phrases() -> tuple[str, ...]:
    """Every phrase the world's instructions may name a landmark with: "{colour} {category}" for
    each colour of an item whose colour they say, the category alone otherwise (sorted)."""
    from adageovln.envs.world.furniture import ITEMS

    phrases = set()
    for category, spec in ITEMS.items():
        if spec.named_color:
            phrases.update(f"{color} {category}" for color in spec.colors)
        else:
            phrases.add(category)
    return tuple(sorted(phrases))


def world_stop_verbs() -> tuple[str, ...]:
    """The words that open the world's stop clauses before "the {landmark}" ("stop by", ...)."""
    from adageovln.envs.world.instructions import STOP_AT

    return tuple(t.split("{o}")[0].removesuffix(" the ").strip() for t in STOP_AT)


def world_detector_config(**fields) -> GoalDetectorConfig:
    """A `GoalDetectorConfig` with the world's phrases, stop verbs and room words (`fields` set the rest)."""
    from adageovln.training.goal_room_fit import world_goal_room_words

    rooms = world_goal_room_words()
    return GoalDetectorConfig(phrases=world_phrases(), stop_verbs=world_stop_verbs(), room_classes=tuple(rooms.classes),
                              room_names=dict(rooms.names), **fields)


@dataclass
class GoalDetectorFitConfig:
    """- `data` / `val_data`: trajectory roots; `world` / `val_world`: the builds whose `scenes/`
      hold their houses (`val_world` defaults to `world`).
    - `detector`: the network and its view; `positive_weight`: weight of a positive label in the BCE.
    - `val_frames`: validation frames, spread evenly over `val_data`."""

    data: list[str] = field(default_factory=list)
    world: list[str] = field(default_factory=list)
    val_data: list[str] = field(default_factory=list)
    val_world: list[str] = field(default_factory=list)
    detector: GoalDetectorConfig = field(default_factory=world_detector_config)
    positive_weight: float = 4.0
    val_frames: int = 2048
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=2e-3, weight_decay=1e-4, warmup_steps=50))
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(max_steps=2000, global_batch=64, save_every=100,
                                                                log_every=20, val_every=250))

    def __post_init__(self) -> None:
        if not self.positive_weight > 0:
            raise ConfigError(f"positive_weight must be > 0, got {self.positive_weight}")


class HouseIndex:
    """Scene id -> `House`, read from the `scenes/` folders of one or more world builds."""

    def __init__(self, worlds: list[str]) -> None:
        from adageovln.envs.world.scenes import SceneStore

        if not worlds:
            raise ConfigError("the goal detector's frames are labelled from their houses: pass --world BUILD [BUILD ...]")
        self.stores = []
        for w in worlds:
            scenes = Path(w) / "scenes"
            if not scenes.is_dir():
                raise DatasetError(f"{w} has no scenes/ folder; pass a world build (`adageovln world build`) or a "
                                   f"`world views` folder")
            self.stores.append((scenes, SceneStore(scenes)))
        self._houses: dict = {}

    def house(self, scene_id: str):
        if scene_id not in self._houses:
            from adageovln.envs.world.scenes import scene_file

            found = [store for scenes, store in self.stores if scene_file(scenes, scene_id).exists()]
            if len(found) != 1:
                where = [str(s) for s, _ in self.stores]
                raise DatasetError(f"scene {scene_id} is in {len(found)} of the worlds {where}; pass the builds so "
                                   f"that each scene is in exactly one")
            self._houses[scene_id] = found[0].house(scene_id)
        return self._houses[scene_id]


class PhraseFrames:
    """Every frame of `roots` with its phrases in view: `index[i]` = (root, entry, frame),
    `labels [N, P]` (float 0/1) over `phrases`, `rooms [N]` the room class it stands in (-1: none),
    `house_phrases[i]` the phrase indices of frame i's house's landmarks."""

    def __init__(self, roots: list[str], houses: HouseIndex, config: GoalDetectorConfig) -> None:
        from adageovln.envs.world.goal_view import landmarks, phrases_in_view

        if not roots:
            raise ConfigError("the goal detector trains on trajectory roots: pass --data ROOT [ROOT ...]")
        column = {p: i for i, p in enumerate(config.phrases)}
        room_class = {r: i for i, r in enumerate(config.room_classes)}
        room_rows: list[int] = []
        self.roots = [Trajectories(r) for r in roots]
        self.index: list[tuple[int, int, int]] = []
        rows: list[np.ndarray] = []
        self.house_phrases: list[list[int]] = []
        for r, root in enumerate(self.roots):
            for j, entry in enumerate(root.entries):
                scene, poses = entry.extra.get("scene_id"), entry.extra.get("poses")
                if not scene or poses is None or len(poses) < entry.num_frames:
                    raise DatasetError(f"{root.root}: trajectory {entry.id} has no scene_id or per-frame poses; the "
                                       f"goal detector trains on built-in world roots (collect-trajectories, world views)")
                house = houses.house(scene)
                present = sorted({column[o.phrase()] for o in landmarks(house) if o.phrase() in column})
                for k in range(entry.num_frames):
                    pose = poses[k]
                    seen = phrases_in_view(house, pose[:3], float(pose[3]), config.view_m, config.hfov_deg)
                    row = np.zeros(len(config.phrases), dtype=np.float32)
                    row[[column[p] for p in seen if p in column]] = 1.0
                    rows.append(row)
                    here = house.room_at(float(pose[0]), float(pose[2]))
                    room_rows.append(room_class.get(house.rooms[here].type, -1) if here >= 0 else -1)
                    self.index.append((r, j, k))
                    self.house_phrases.append(present)
        self.labels = torch.from_numpy(np.stack(rows))
        self.rooms = torch.tensor(room_rows, dtype=torch.long)
        self._paths: dict[tuple[int, int], list] = {}

    def __len__(self) -> int:
        return len(self.index)

    def frames(self, indices: list[int]) -> np.ndarray:
        """uint8 `[len(indices), H, W, 3]`."""
        from adageovln.data.trajectories import read_rgb

        out = []
        for i in indices:
            r, j, k = self.index[i]
            if (r, j) not in self._paths:
                self._paths[(r, j)] = self.roots[r].rgb_paths(j)
            out.append(read_rgb(self._paths[(r, j)][k]))
        return np.stack(out)


class GoalDetectorTask:
    """The `training.loop.Task` of the goal detector (loss units: frames)."""

    def __init__(self, config: GoalDetectorFitConfig) -> None:
        self.config = config
        torch.manual_seed(config.loop.seed)
        self.model = GoalDetector(config.detector)
        self.frames = PhraseFrames(list(config.data), HouseIndex(list(config.world)), config.detector)
        self.val = None
        if config.val_data:
            self.val = PhraseFrames(list(config.val_data), HouseIndex(list(config.val_world or config.world)),
                                    config.detector)
        self._flip = np.random.default_rng(config.loop.seed)

    def num_samples(self) -> int:
        return len(self.frames)

    def units(self, indices: list[int], positions: list[int]) -> float:
        return float(len(indices))

    def micro_loss(self, module, indices: list[int], positions: list[int]):
        rgb = torch.from_numpy(self.frames.frames(indices))
        flip = torch.from_numpy(self._flip.random(len(indices)) < 0.5)
        rgb[flip] = rgb[flip].flip(2)
        logits, room_logits = module(rgb)
        target = self.frames.labels[indices].to(logits.device)
        weight = 1.0 + (self.config.positive_weight - 1.0) * target
        bce = F.binary_cross_entropy_with_logits(logits, target, weight=weight, reduction="none").sum(1).sum()
        rooms = self.frames.rooms[indices].to(logits.device)
        room_ce = F.cross_entropy(room_logits, rooms, ignore_index=-1, reduction="sum")
        hits = ((logits > 0).float() == target).float().mean(1)
        return bce + room_ce, {"bce": float(bce.detach()), "room_ce": float(room_ce.detach()),
                               "label_acc": float(hits.sum()), "room_acc": float((room_logits.argmax(1) == rooms).sum())}

    def save_pretrained(self, folder: Path, state_dict: dict | None = None) -> None:
        if state_dict is not None:
            raise NotImplementedError("the goal detector trains with DDP only (--sharding none)")
        self.model.save(folder)

    def load_pretrained(self, folder: Path) -> None:
        from safetensors.torch import load_model

        from adageovln.policy.goal_detector import WEIGHTS_FILE

        load_model(self.model, str(Path(folder) / WEIGHTS_FILE), strict=True)

    @torch.no_grad()
    def validate(self, step: int) -> dict[str, float] | None:
        return None if self.val is None else evaluate_detector(self.model, self.val, self.config.val_frames)


@torch.no_grad()
def detector_scores(model: GoalDetector, frames: PhraseFrames, chosen: list[int], batch: int = 64):
    """(scores [n], positive [n]) over every (frame of `chosen`, phrase of its house's landmarks)
    pair, and the room head's answer per chosen frame `[len(chosen)]`."""
    was = model.training
    model.eval()
    scores, positive, rooms = [], [], []
    for start in range(0, len(chosen), batch):
        part = chosen[start : start + batch]
        logits, room_logits = model(frames.frames(part))
        probs = torch.sigmoid(logits).cpu()
        rooms.append(room_logits.argmax(1).cpu())
        for row, i in enumerate(part):
            cols = frames.house_phrases[i]
            scores.append(probs[row, cols])
            positive.append(frames.labels[i, cols] > 0.5)
    model.train(was)
    return torch.cat(scores), torch.cat(positive), torch.cat(rooms)


def evaluate_detector(model: GoalDetector, frames: PhraseFrames, max_frames: int) -> dict[str, float]:
    """`val_auc`, `val_precision`, `val_recall` (at 0.5), `val_pairs`, `val_positives` and
    `val_room_accuracy` on up to `max_frames` frames of `frames`, spread evenly (module docstring)."""
    from adageovln.evaluation.stop_signal import rank_auc

    n = len(frames)
    chosen = sorted({int(i * n / max_frames) for i in range(min(n, max_frames))})
    score, positive, rooms = detector_scores(model, frames, chosen)
    true_rooms = frames.rooms[chosen]
    known = true_rooms >= 0
    predicted = score >= 0.5
    hits = float((predicted & positive).sum())
    auc = rank_auc(score, positive)
    return {"val_auc": float("nan") if auc is None else auc,
            "val_precision": hits / max(1.0, float(predicted.sum())),
            "val_recall": hits / max(1.0, float(positive.sum())),
            "val_pairs": float(len(score)), "val_positives": float(positive.sum()),
            "val_room_accuracy": float((rooms[known] == true_rooms[known]).float().mean()) if known.any() else float("nan")}


def fit_goal_detector(config: GoalDetectorFitConfig, out: str | Path, resume: bool = False,
                      ctx: DistContext | None = None, log=print):
    """Train (or resume) into `out`; the detector goes to `{out}/final` (`GoalDetector.save`) with
    `training_summary.json` holding its final validation. Returns (task, result); (None, result)
    for a resume of a run that had finished."""
    out = Path(out)
    ctx = ctx or DistContext()
    run_config = {"command": "train-goal-detector", **config_dict(config)}
    done = finished_before(out, run_config, config.loop.max_steps, ctx, log) if resume else None
    if done is not None:
        return None, done
    task = GoalDetectorTask(config)
    log(f"goal detector: {len(task.frames)} training frames, {float(task.frames.labels.sum()):.0f} positive labels"
        + (f"; {len(task.val)} validation frames" if task.val is not None else ""))
    save_recipe(config, out, ctx)
    result = train(task, config.optim, config.loop, out, run_config, ctx=ctx, resume=resume, log=log)
    if ctx.is_main and result.writes_final:
        task.save_pretrained(out / "final")
        summary = {**result.summary(), "config": dataclasses.asdict(config)}
        if task.val is not None:
            summary["validation"] = evaluate_detector(task.model, task.val, config.val_frames)
        (out / "final" / "training_summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return task, result
