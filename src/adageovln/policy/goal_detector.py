"""A learned goal detector: does the current frame show the instruction's goal landmark up close?

Every landmark instruction of the built-in world ends with a stop clause that names the goal's
landmark by its phrase ("... then stand beside the white bookshelf"). A detector carries the
phrases it knows and the verbs that open a stop clause ("stand beside", "stop by", ...; both
written by `training.goal_detector_fit` from the world's vocabulary), and
`GoalDetector.goal_phrase(instruction)` reads the phrase of the instruction's last stop clause
(the longest phrase first), or None where the instruction ends in a room ("stop in the kitchen").

`GoalDetector` is a small convolutional network of its own (it shares nothing with the policy):
an RGB frame `[B, H, W, 3]` uint8, resized to `image_size`², gives one logit per phrase, trained
with a per-phrase sigmoid to say whether a landmark of that phrase stands in the agent's room
inside the field of view within `view_m` m, and a second head the type of the room the agent
stands in (softmax over `room_classes`; `training.goal_detector_fit` trains both). The
instruction names the goal's room last (`policy.goal_room.GoalRoomWords` over the detector's
`room_names`), so `GoalDetector.goal_room(instruction)` gives the room type a STOP should stand
in: the same landmark phrase ("window", "green plant") recurs in other rooms. The policy's own
vision tower reads an unseen house's landmarks at about 0.4 balanced accuracy (session 33); a
separate network trained on thousands of generated houses is the detector a modular VLN agent
would bring.

`GoalDetectorRule(detector, threshold, calls, with_room)` is the Agent's `goal_detector` STOP
rule: STOP at the first call at which the goal's score reached `threshold` at each of the last
`calls` calls, the score being P(goal phrase in view), times P(standing in the goal's room type)
with `with_room` (where the instruction names a room); an instruction without a goal phrase never
fires it.

A detector is a folder: `detector.json` (its `GoalDetectorConfig`) and `model.safetensors`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from adageovln.errors import CheckpointError
from adageovln.policy.goal_room import GoalRoomWords

CONFIG_FILE = "detector.json"
WEIGHTS_FILE = "model.safetensors"
TRAIN_HINT = "train one with `adageovln train-goal-detector --data ROOT --world BUILD --out DIR`"


@dataclass
class GoalDetectorConfig:
    """- `phrases`: the output classes (landmark phrases, "red sofa"); `stop_verbs`: the words that
      open a stop clause before the phrase ("stop by"); `image_size`: the side the frame is
      resized to; `widths`: channels of the stride-2 stages.
    - `room_classes`: the room types of the room head; `room_names`: {phrase: class} of the words
      that name them in instructions (`GoalRoomWords`).
    - `view_m` / `hfov_deg`: the view it was trained to tell."""

    phrases: tuple[str, ...] = ()
    stop_verbs: tuple[str, ...] = ()
    room_classes: tuple[str, ...] = ()
    room_names: dict = field(default_factory=dict)
    image_size: int = 112
    widths: tuple[int, ...] = (24, 48, 96, 192)
    view_m: float = 2.5
    hfov_deg: float = 90.0
    report: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.phrases = tuple(self.phrases)
        self.stop_verbs = tuple(self.stop_verbs)
        self.room_classes = tuple(self.room_classes)
        self.widths = tuple(int(w) for w in self.widths)
        if not self.phrases or len(set(self.phrases)) != len(self.phrases):
            raise ValueError(f"a goal detector needs distinct phrases, got {list(self.phrases)}")
        if not self.stop_verbs or not all(v.strip() for v in self.stop_verbs):
            raise ValueError(f"a goal detector needs the non-empty verbs of a stop clause, got {list(self.stop_verbs)}")
        if not self.room_classes:
            raise ValueError("a goal detector needs the room types of its room head (room_classes)")
        if self.image_size < 16 or len(self.widths) < 2 or min(self.widths) < 1:
            raise ValueError(f"a goal detector needs image_size >= 16 and >= 2 positive stage widths, got "
                             f"{self.image_size} and {list(self.widths)}")
        if not (self.view_m > 0 and 0 < self.hfov_deg <= 360):
            raise ValueError(f"a goal detector's view needs view_m > 0 and hfov_deg in (0, 360], got {self.view_m}, "
                             f"{self.hfov_deg}")


def _stage(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
    )


class GoalDetector(nn.Module):
    """`forward(rgb [B, H, W, 3] uint8)` -> logits `[B, len(config.phrases)]` (module docstring)."""

    def __init__(self, config: GoalDetectorConfig) -> None:
        super().__init__()
        self.config = config
        widths = (3, *self.config.widths)
        self.trunk = nn.Sequential(*[_stage(a, b) for a, b in itertools.pairwise(widths)])
        self.head = nn.Linear(2 * widths[-1], len(self.config.phrases))
        self.room_head = nn.Linear(2 * widths[-1], len(self.config.room_classes))
        self.rooms = GoalRoomWords(list(self.config.room_classes), dict(self.config.room_names))
        self.index = {p: i for i, p in enumerate(self.config.phrases)}
        verbs = sorted(self.config.stop_verbs, key=len, reverse=True)
        names = sorted(self.config.phrases, key=len, reverse=True)
        self._stop_clause = re.compile(r"\b(?:" + "|".join(re.escape(v.lower()) for v in verbs) + r")\s+(?:the\s+)?(" +
                                       "|".join(re.escape(n.lower()) for n in names) + r")\b")
        self._lowered = {p.lower(): p for p in self.config.phrases}

    def goal_phrase(self, instruction: str) -> str | None:
        """The landmark phrase of `instruction`'s last stop clause ("stop by the red sofa" -> "red
        sofa"), or None where it has none."""
        found = self._stop_clause.findall(instruction.lower())
        return self._lowered[found[-1]] if found else None

    def pixels(self, rgb: torch.Tensor | np.ndarray) -> torch.Tensor:
        """uint8 `[B, H, W, 3]` (or one `[H, W, 3]` frame) -> float `[B, 3, S, S]` in [-1, 1]."""
        x = torch.as_tensor(np.asarray(rgb)) if not isinstance(rgb, torch.Tensor) else rgb
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"a goal detector reads RGB frames [B, H, W, 3], got shape {tuple(x.shape)}")
        x = x.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)
        size = self.config.image_size
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        return x

    def forward(self, rgb) -> tuple[torch.Tensor, torch.Tensor]:
        """(phrase logits `[B, phrases]`, room logits `[B, room_classes]`)."""
        features = self.trunk(self.pixels(rgb).to(self.head.weight.device))
        pooled = torch.cat([features.mean((2, 3)), features.amax((2, 3))], dim=1)
        return self.head(pooled), self.room_head(pooled)

    def goal_room(self, instruction: str) -> int | None:
        """The room class `instruction` names last (the goal's), or None where it names none."""
        return self.rooms.room(instruction)

    @torch.no_grad()
    def probabilities(self, rgb, phrase: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(P(a landmark of `phrase` in view within `view_m` m) `[B]`, the room softmax
        `[B, room_classes]`) for frames `[B, H, W, 3]` (or one `[H, W, 3]`) uint8."""
        if phrase not in self.index:
            raise ValueError(f"this goal detector knows no phrase {phrase!r}; it knows {list(self.config.phrases)}")
        phrases, rooms = self(rgb)  # `load` returns the detector in eval mode; nothing here flips it (a server shares it)
        return torch.sigmoid(phrases[:, self.index[phrase]]), torch.softmax(rooms.float(), dim=-1)

    def save(self, folder: str | Path) -> None:
        from safetensors.torch import save_model

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / CONFIG_FILE).write_text(json.dumps(dataclasses.asdict(self.config), indent=1) + "\n")
        save_model(self, str(folder / WEIGHTS_FILE))

    @classmethod
    def load(cls, folder: str | Path) -> GoalDetector:
        from safetensors.torch import load_model

        folder = Path(folder)
        try:
            raw = json.loads((folder / CONFIG_FILE).read_text())
            detector = cls(GoalDetectorConfig(**raw))
            load_model(detector, str(folder / WEIGHTS_FILE), strict=True)
        except FileNotFoundError as exc:
            raise CheckpointError(f"no goal detector at {folder} ({Path(exc.filename).name} missing); "
                                  f"{TRAIN_HINT}") from None
        except (json.JSONDecodeError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{folder} is not a goal detector ({exc}); {TRAIN_HINT}") from None
        detector.eval()
        return detector


@dataclass(frozen=True)
class GoalDetectorRule:
    """The Agent's `goal_detector` STOP rule (module docstring): `calls` N >= 1, `threshold` in
    (0, 1], `with_room`: the score includes P(the goal's room type)."""

    detector: GoalDetector
    threshold: float = 0.5
    calls: int = 2
    with_room: bool = True

    def __post_init__(self) -> None:
        check_detector_values(self.threshold, self.calls)

    def score(self, rgb: np.ndarray, phrase: str, room: int | None) -> tuple[float, float | None]:
        """(P(`phrase` in view), P(room class `room`) or None) for one frame `[H, W, 3]` uint8."""
        p_phrase, p_rooms = self.detector.probabilities(rgb, phrase)
        return float(p_phrase[0]), None if room is None else float(p_rooms[0, room])

    def fires(self, phrase_p: list[float], room_p: list[float | None]) -> bool:
        """Whether the rule fires at the last call of the per-call probabilities (oldest first)."""
        scores = goal_scores(phrase_p[-self.calls:], room_p[-self.calls:], self.with_room)
        return first_firing_call(scores, self.threshold, self.calls) is not None


def goal_scores(phrase_p: list[float], room_p: list[float | None], with_room: bool) -> list[float]:
    """The rule's per-call scores: P(phrase), times P(room) `with_room` where it is known."""
    return [p * r if with_room and r is not None else p for p, r in zip(phrase_p, room_p, strict=True)]


def check_detector_values(threshold, calls) -> None:
    """One ValueError unless `threshold` lies in (0, 1] and `calls` is an integer >= 1."""
    if isinstance(calls, bool) or not isinstance(calls, int) or calls < 1:
        raise ValueError(f"the goal-detector rule waits for calls >= 1 consecutive calls, got {calls!r}")
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"the goal-detector rule's threshold must lie in (0, 1], got {threshold!r}")


def first_firing_call(probabilities: list[float], threshold: float, calls: int) -> int | None:
    """The first call index at which the rule fires on per-call `probabilities`, or None."""
    run = 0
    for i, p in enumerate(probabilities):
        run = run + 1 if p >= threshold else 0
        if run >= calls:
            return i
    return None
