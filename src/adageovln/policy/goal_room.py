"""Which type of room an instruction's goal lies in, read from its words: the room it names last.

A VLN-CE instruction names the rooms of its route in order ("walk out of the bedroom into the
hall, leave the hallway and enter the kitchen, stop by the stove"), so the last room it names is
the goal's. `GoalRoomWords` holds the phrases that name each room type (`names`: phrase -> class,
the class an index into `classes`) and answers, for an instruction, the class of the last phrase
in it (`room`), or None where it names no room. Phrases match whole words, the longest first
("hallway" before "hall"), case-insensitively.

The classes are those of the policy's `here` sub-goal head (the type of the room the agent stands
in), so the Agent's `goal_room` STOP rule compares the two (`GoalRoomRule`): STOP at the first call
at which the head has given the goal's room type a probability of at least `threshold` at each of
the last `calls` calls, once the agent's odometry has reached `after` × the distance its
`route_distance` model predicts (0: from the first call). An instruction that names no room never
fires it.

A model is written from a dataset's vocabulary and checked on its episodes by
`training.goal_room_fit` (`adageovln goal-room-words`); `save(path)` / `GoalRoomWords.load(path)`
(JSON, with that check's report).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adageovln.errors import DatasetError

WRITE_HINT = "write one with `adageovln goal-room-words --episodes ROOT --out FILE.json`"


@dataclass(frozen=True)
class GoalRoomRule:
    """The Agent's `goal_room` STOP rule (module docstring): `words` (a `GoalRoomWords`), `calls`
    N >= 1, `threshold` in (0, 1], `after` >= 0 (a fraction of the predicted route distance; > 0
    needs the Agent's `route_distance` model)."""

    words: GoalRoomWords
    calls: int = 4
    threshold: float = 0.5
    after: float = 0.0

    def __post_init__(self) -> None:
        check_rule_values(self.calls, self.threshold, self.after)


def check_rule_values(calls, threshold, after) -> None:
    """One ValueError unless `calls` is an integer >= 1, `threshold` lies in (0, 1] and `after` is
    a finite fraction >= 0 (the checks of `GoalRoomRule`, for a config that holds the values before
    the words file is read)."""
    if isinstance(calls, bool) or not isinstance(calls, int) or calls < 1:
        raise ValueError(f"the goal-room rule waits for calls >= 1 consecutive calls, got {calls!r}")
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"the goal-room rule's threshold must lie in (0, 1], got {threshold!r}")
    if not (after >= 0.0 and math.isfinite(after)):
        raise ValueError(f"the goal-room rule's after must be a fraction >= 0 of the predicted route distance, "
                         f"got {after!r}")


def check_goal_room_head(policy, rule: GoalRoomRule) -> None:
    """One clear error unless `policy` has a sub-goal head of the room it stands in ("here") with
    one class per room type of `rule.words`."""
    c = policy.config
    if c.subgoal_target != "here" or c.subgoal_classes != len(rule.words.classes):
        head = f"a {c.subgoal_target!r} head of {c.subgoal_classes} classes" if c.subgoal_classes else "no sub-goal head"
        raise ValueError(f"the goal-room rule reads a sub-goal head of the room the agent stands in (target 'here', "
                         f"{len(rule.words.classes)} classes); this policy has {head}: train one with `adageovln train "
                         f"--init POLICY --heads-only --subgoal-weight 1 --subgoal-target here ...`")


@dataclass
class GoalRoomWords:
    """`classes` [C] room type names; `names` {phrase: class index}; `report`: how it was written
    and checked (free-form JSON)."""

    classes: list[str]
    names: dict[str, int]
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.classes or not self.names:
            raise ValueError(f"a GoalRoomWords needs room classes and phrases, got {self.classes!r} and {self.names!r}")
        bad = {p: c for p, c in self.names.items() if not (isinstance(c, int) and 0 <= c < len(self.classes))
               or not p.strip()}
        if bad:
            raise ValueError(f"GoalRoomWords phrases must be non-empty and name a class 0..{len(self.classes) - 1}, "
                             f"got {bad}")
        phrases = sorted(self.names, key=lambda p: (-len(p), p))
        self._pattern = re.compile(r"\b(" + "|".join(re.escape(p.lower()) for p in phrases) + r")\b")
        self._lower = {p.lower(): c for p, c in self.names.items()}

    def room(self, instruction: str) -> int | None:
        """The class of the room `instruction` names last, or None where it names none."""
        found = self._pattern.findall(instruction.lower())
        return self._lower[found[-1]] if found else None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"classes": self.classes, "names": self.names, "report": self.report},
                                         indent=1))

    @classmethod
    def load(cls, path: str | Path) -> GoalRoomWords:
        file = Path(path)
        try:
            raw = json.loads(file.read_text())
            return cls(list(raw["classes"]), {str(k): int(v) for k, v in raw["names"].items()}, raw.get("report", {}))
        except FileNotFoundError:
            raise DatasetError(f"no goal-room words file at {file}; {WRITE_HINT}") from None
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{file} is not a goal-room words file ({exc}); {WRITE_HINT}") from None
