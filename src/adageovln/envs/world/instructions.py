"""Instructions grounded in a path through a house.

`describe_path` extracts events along a path (the initial turn, rooms left and entered, doorways,
turns, landmarks passed on either side, the landmark and room at the goal); `r2r_instruction` and
`rxr_instruction` realise them as text with varied templates and synonyms: R2R-style (about 30
words, 2-5 sub-steps) and RxR-style (longer, more landmarks, sides and distances).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from adageovln.envs.base import wrap_angle
from adageovln.envs.world.goal_view import goal_landmark, landmarks
from adageovln.envs.world.house import House

ROOM_NAMES = {  # the words an instruction names each room type with (repeats weigh the draw)
    "bedroom": ["bedroom"],
    "kitchen": ["kitchen"],
    "living room": ["living room", "lounge", "living room"],
    "bathroom": ["bathroom", "washroom", "bathroom"],
    "hallway": ["hallway", "corridor", "hall"],
    "office": ["office", "study"],
    "dining room": ["dining room", "dining area"],
}
_WALK = ["walk", "go", "head", "move", "continue"]
_ENTER = ["enter the {r}", "go into the {r}", "step into the {r}", "walk into the {r}"]
_EXIT = ["exit the {r}", "leave the {r}", "walk out of the {r}", "go out of the {r}"]
_THROUGH = ["through the doorway", "through the door", "via the doorway", "through the open door"]
_MOVE = ["walk out of the {a} into the {b}", "go from the {a} into the {b}", "leave the {a} and enter the {b}",
         "exit the {a} into the {b}", "head out of the {a} and into the {b}"]
_PASS = ["pass the {o}", "walk past the {o}", "go past the {o}", "continue past the {o}"]
STOP_AT = ["stop next to the {o}", "stop by the {o}", "wait near the {o}", "stop in front of the {o}",
            "stand beside the {o}", "halt next to the {o}"]
_STOP_IN = ["stop in the {r}", "wait inside the {r}", "stop once you are in the {r}", "stand in the {r}"]
_TURN = {
    "left": ["turn left", "make a left", "go left", "take a left"],
    "right": ["turn right", "make a right", "go right", "take a right"],
    "slight left": ["bear left", "veer slightly left", "turn slightly left"],
    "slight right": ["bear right", "veer slightly right", "turn slightly right"],
    "around": ["turn around", "turn back", "face the other way"],
}
_CONNECT = ["then", "and", "then", "after that", "next"]
MIN_VISIT_M = 0.6  # a room a path crosses for less than this (a doorway's corner) is not named


@dataclass
class PathEvent:
    kind: str  # "start_turn", "exit", "enter", "turn", "pass", "goal"
    s: float  # arc length along the path (m)
    room: str = ""
    direction: str = ""
    landmark: str = ""
    side: str = ""
    doorway: bool = False


@dataclass
class PathDescription:
    events: list[PathEvent] = field(default_factory=list)
    start_room: str = ""
    goal_room: str = ""
    goal_landmark: str = ""
    length: float = 0.0


def _heading(d: np.ndarray) -> float:
    return math.atan2(-d[0], -d[2])


def _turn_word(delta: float) -> str | None:
    a = math.degrees(abs(delta))
    side = "left" if delta > 0 else "right"
    if a < 25:
        return None
    if a < 55:
        return f"slight {side}"
    if a < 140:
        return side
    return "around"


def _room_visits(house: House, path) -> tuple[np.ndarray, np.ndarray, list[int], list[list]]:
    """The rooms `path` (world points [n, 3]) passes as its instruction names them: the path
    sampled every 0.2 m (`s_dense` [m] arc lengths, `dense` [m, 3] points), each sample's room
    (`rooms` [m], a wall crossing takes the next known room) and the visits in order
    (`[room, s_in, s_out]`, visits shorter than `MIN_VISIT_M` inside the path dropped, a room
    left and re-entered around one merged)."""
    pts = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    seg = np.linalg.norm(np.diff(pts[:, [0, 2]], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    s_dense = np.linspace(0.0, total, max(2, int(total / 0.2) + 1))
    dense = np.stack([np.interp(s_dense, cum, pts[:, k]) for k in range(3)], axis=1)
    rooms = [house.room_at(p[0], p[2]) for p in dense]
    for i in range(len(rooms) - 2, -1, -1):
        if rooms[i] < 0:
            rooms[i] = rooms[i + 1]
    runs: list[list] = []
    for i, r in enumerate(rooms):
        if not runs or runs[-1][0] != r:
            runs.append([r, s_dense[i], s_dense[i]])
        else:
            runs[-1][2] = s_dense[i]
    runs = [r for k, r in enumerate(runs) if k in (0, len(runs) - 1) or r[2] - r[1] >= MIN_VISIT_M]
    merged: list[list] = []
    for r in runs:
        if merged and merged[-1][0] == r[0]:
            merged[-1][2] = r[2]
        else:
            merged.append(r)
    return s_dense, dense, rooms, merged


def route_rooms(house: House, path) -> list[int]:
    """The room indices (`house.rooms`) an instruction of `path` ([n, 3] world points) names, in
    order: the path's room visits of at least `MIN_VISIT_M` (the start and goal rooms always)."""
    return [int(room) for room, _, _ in _room_visits(house, path)[3]]


def describe_path(house: House, path, start_heading: float) -> PathDescription:
    """Events along `path` (world points [x, y, z], the agent's route) for an agent starting with
    `start_heading` (radians about +Y)."""
    pts = np.asarray(path, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts[:, [0, 2]], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    s_dense, dense, rooms, merged = _room_visits(house, pts)
    desc = PathDescription(length=total)
    desc.start_room = house.rooms[rooms[0]].type
    desc.goal_room = house.rooms[rooms[-1]].type
    events: list[PathEvent] = []
    if len(pts) > 1 and seg[0] > 0:
        delta = wrap_angle(_heading(pts[1] - pts[0]) - start_heading)
        word = _turn_word(delta)
        if word:
            events.append(PathEvent("start_turn", 0.0, direction=word))
    for (ra, _, end_a), (rb, start_b, _) in itertools.pairwise(merged):
        s = (end_a + start_b) / 2
        events.append(PathEvent("exit", s, room=house.rooms[ra].type, doorway=True))
        events.append(PathEvent("enter", s + 0.01, room=house.rooms[rb].type, doorway=True))
    # turns at path corners
    for i in range(1, len(pts) - 1):
        if seg[i - 1] < 0.3 or seg[i] < 0.3:
            continue
        delta = wrap_angle(_heading(pts[i + 1] - pts[i]) - _heading(pts[i] - pts[i - 1]))
        word = _turn_word(delta)
        if word and word != "around":
            events.append(PathEvent("turn", float(cum[i]), direction=word,
                                    room=house.rooms[rooms[min(len(rooms) - 1, int(cum[i] / 0.2 + 0.5))]].type))
    # landmarks passed and at the goal
    objs = landmarks(house)
    goal_obj = goal_landmark(house, pts[-1], rooms[-1])
    if goal_obj is not None:
        desc.goal_landmark = goal_obj.phrase()
    used = {id(goal_obj)}
    for o in objs:
        if id(o) in used:
            continue
        c = np.array([o.center[0], 0.0, o.center[1]])
        d = np.linalg.norm((dense - c)[:, [0, 2]], axis=1)
        i = int(d.argmin())
        if d[i] > 1.8 or rooms[i] != o.room or s_dense[i] < 0.5 or total - s_dense[i] < 1.0:
            continue
        j = min(i + 1, len(dense) - 1)
        k = max(i - 1, 0)
        fwd = dense[j] - dense[k]
        to = c - dense[i]
        cross = fwd[2] * to[0] - fwd[0] * to[2]  # > 0: object on the left (forward x up-axis convention)
        side = "left" if cross > 0 else "right"
        events.append(PathEvent("pass", float(s_dense[i]), room=house.rooms[o.room].type, landmark=o.phrase(), side=side))
        used.add(id(o))
    events.append(PathEvent("goal", total, room=desc.goal_room, landmark=desc.goal_landmark))
    events.sort(key=lambda e: e.s)
    desc.events = events
    return desc


def _pick(rng: np.random.Generator, options: list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _room(rng, room_type: str) -> str:
    return _pick(rng, ROOM_NAMES[room_type])


def _distance_phrase(rng, metres: float) -> str:
    if metres < 1.5:
        return _pick(rng, ["a few steps", "a short distance", "a couple of steps"])
    return _pick(rng, [f"about {round(metres)} meters", f"roughly {round(metres)} meters", f"around {round(metres)} meters"])


def _clause(rng, e: PathEvent, verbose: bool) -> str:
    if e.kind == "start_turn":
        return _pick(rng, _TURN[e.direction])
    if e.kind == "exit":
        text = _pick(rng, _EXIT).format(r=_room(rng, e.room))
        return text + (" " + _pick(rng, _THROUGH) if verbose or rng.random() < 0.4 else "")
    if e.kind == "enter":
        return _pick(rng, _ENTER).format(r=_room(rng, e.room))
    if e.kind == "move":  # an exit and the next entry in one clause; `direction` holds the room left
        return _pick(rng, _MOVE).format(a=_room(rng, e.direction), b=_room(rng, e.room))
    if e.kind == "turn":
        return _pick(rng, _TURN[e.direction])
    if e.kind == "pass":
        text = _pick(rng, _PASS).format(o=e.landmark)
        if verbose or rng.random() < 0.3:
            text += f" on your {e.side}"
        return text
    if e.kind == "goal":
        if e.landmark:
            text = _pick(rng, STOP_AT).format(o=e.landmark)
            if verbose or rng.random() < 0.4:
                text += " in the " + _room(rng, e.room)
            return text
        return _pick(rng, _STOP_IN).format(r=_room(rng, e.room))
    raise ValueError(f"unknown path event {e.kind!r}")


def _join(rng, clauses: list[str]) -> str:
    sentences = []
    i = 0
    while i < len(clauses):
        if i + 1 < len(clauses) and rng.random() < 0.6:
            sentences.append(f"{clauses[i]} {_pick(rng, _CONNECT)} {clauses[i + 1]}")
            i += 2
        else:
            sentences.append(clauses[i])
            i += 1
    return " ".join(s[0].upper() + s[1:] + "." for s in sentences)


def r2r_instruction(desc: PathDescription, rng: np.random.Generator, max_words: int = 38) -> str:
    """An R2R-style instruction: 2-5 sub-steps, about 30 words."""
    events = desc.events
    goal = events[-1]
    body: list[PathEvent] = []
    for e in events[:-1]:  # pair each exit with the entry that follows it
        if e.kind == "enter" and body and body[-1].kind == "exit":
            left = body.pop()
            body.append(PathEvent("move", left.s, room=e.room, direction=left.room, doorway=True))
        else:
            body.append(e)
    moves = [i for i, e in enumerate(body) if e.kind == "move"]
    # drop lowest-priority events first: landmarks passed, turns, transitions through the middle
    rank = {"pass": 0, "turn": 1, "exit": 2, "enter": 2, "move": 2, "start_turn": 3}
    if moves:
        rank_of = {i: 4 for i in (moves[0], moves[-1])}
    else:
        rank_of = {}

    def words(evts):
        return sum(len(_clause(np.random.default_rng(0), e, False).split()) for e in evts)

    order = sorted(range(len(body)), key=lambda i: (rank_of.get(i, rank[body[i].kind]), rng.random()))
    removed = set()
    for i in order:
        kept = [e for k, e in enumerate(body) if k not in removed]
        if len(kept) + 1 <= 5 and words(kept) + 6 <= max_words:
            break
        removed.add(i)
    keep = [e for k, e in enumerate(body) if k not in removed]
    clauses = [_clause(rng, e, verbose=False) for e in keep]
    if len(clauses) < 1 or (len(clauses) < 2 and rng.random() < 0.8):
        clauses.append(f"{_pick(rng, _WALK)} {_pick(rng, ['forward', 'straight ahead', 'ahead'])}")
    clauses.append(_clause(rng, goal, verbose=False))
    return _join(rng, clauses)


def rxr_instruction(desc: PathDescription, rng: np.random.Generator) -> str:
    """An RxR-style instruction: every event, landmark sides, distances and what is visible."""
    parts = []
    if desc.start_room:
        parts.append(_pick(rng, ["You are starting in the {r}", "You begin in the {r}", "You are standing in the {r}"])
                     .format(r=_room(rng, desc.start_room)))
    last_s = 0.0
    for e in desc.events:
        gap = e.s - last_s
        if gap > 2.0 and e.kind in ("turn", "exit", "pass", "goal"):
            parts.append(f"{_pick(rng, _WALK)} forward {_distance_phrase(rng, gap)}")
        if e.kind == "pass" and rng.random() < 0.5:
            parts.append(_pick(rng, ["you will see the {o} on your {s}", "there is the {o} to your {s}",
                                     "keep the {o} on your {s}"]).format(o=e.landmark, s=e.side))
        else:
            parts.append(_clause(rng, e, verbose=True))
        if e.kind == "goal" and e.landmark:
            parts.append(_pick(rng, ["that is your goal", "you are done", "that is where you stop"]))
        last_s = e.s
    return _join(rng, parts)
