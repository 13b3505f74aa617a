"""Where the route goes next: per-frame sub-goal targets of a trajectory in the built-in world.

A dense auxiliary target for the policy (issue 17): at every frame, the room type the agent must
reach next along its route. It depends on both the instruction (which rooms the route passes, in
order) and the observations (which room the agent is in now), so a head trained on it needs the
instruction at every turn, not only at the opening one.

Definition, for an agent at position p_t (frames in order) on a route of waypoints w_0..w_n:
- progress j_t: the nearest waypoint to p_t among w_{j_{t-1}} .. w_{j_{t-1} + LOOKAHEAD}
  (j_{-1} = 0), so progress never runs backwards and never jumps to a later pass of the route
  near the same spot;
- the sub-goal: the room type of the first waypoint at or after j_t whose room differs from the
  room the agent stands in, else (the rest of the route is in this room) the route's last room.
Room types index `ROOM_TYPES`; a point in no room (a wall crossing) takes the next waypoint's room.

`route_turns` is the second target, the direction the route goes on from here: at frame t, the
bearing of the route point `TURN_AHEAD_M` ahead of the progress waypoint (the first waypoint at or
after j_t at least that far from p_t, else the route's end), relative to the agent's heading, in
turns of the agent's turn angle: class k = round(bearing / turn) mod (360° / turn), so 0 is straight
ahead, 1, 2, ... that many left turns, the last classes right turns, and the middle one (12 at 15°)
behind. It says at every frame how far the agent has still to turn (the opening turn of an episode
included, which the action label, one turn at a time, does not), and it needs the instruction where
the route could go more than one way. A frame within `TURN_MIN_M` of that point has no target (-1).
`goal_distance_bins` is the third, a dense progress target (the goal-distance supervision issue 17
allows): the geodesic distance from the frame's position to the goal, in the bins of
`GOAL_DISTANCE_EDGES_M` (class i: edges[i-1] <= d < edges[i]; finer near the 3 m success radius,
where STOP is decided), -1 where the goal is unreachable. It needs no instruction to define, but
the policy must read the goal from the instruction and the frames to predict it.
`here_rooms` is the fourth: the room type the agent stands in at each frame (`room_types` of its
positions), which the room hints of a dialogue policy name (`ProcessorConfig.room_template`).
`goal_in_view` is the fifth: 1 where the frame sees the instruction's goal landmark within
`GOAL_VIEW_M` (the success radius) in the camera's field of view, else 0 (`envs.world.goal_view`;
for a goal named by its room, standing in that room). It is what a STOP the view can tell needs:
the goal's phrase from the instruction and the object from the frame.
`door_next` is the sixth: whether the doorway the frame looks at is the one the route takes, by
the words' measure. Of the agent's room's doorways whose centre is in the field of view within
`DOOR_NEXT_M`, the nearest (`goal_view.doorway_in_view`): class 0 where there is none, 1 where it
opens into a room of the type the route enters next (the frame's `subgoal_rooms`), 2 where it opens
into another type. It is the comparison the explorer teacher makes at each look (the room beyond,
from the frame, against the route's next room, from the instruction), asked at every frame that
faces a doorway instead of at the looks alone.
`route_targets` gives the six targets of one trajectory, as collection and STOP relabelling
store them.

`route_rooms_walked` says how far a walk got along its route's rooms (`room_sequence`: the rooms
passed, in order), which an evaluation records per episode (`evaluation.outcomes`).
"""

from __future__ import annotations

import math

import numpy as np

from adageovln.constants import SUBGOAL_FIELDS, SUCCESS_DISTANCE
from adageovln.envs.world.house import ROOM_TYPES, House

LOOKAHEAD = 12  # waypoints progress may advance per frame (the gt routes' waypoints are ~0.25 m apart)
TURN_AHEAD_M = 1.0  # how far along the route `route_turns` aims
TURN_MIN_M = 0.3  # closer than this to the aim point the direction is undefined: no target
GOAL_DISTANCE_EDGES_M = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.5, 8.0, 10.0)  # `goal_distance_bins`
GOAL_VIEW_M = 3.0  # `goal_in_view`: how near the goal landmark must be (the VLN-CE success radius)
DOOR_NEXT_M = 3.0  # `door_next`: how near the doorway looked at must be (m)
DOOR_NEXT_CLASSES = ("no doorway", "the route's next room", "another room")  # `door_next` class names


def route_waypoints(env, episode) -> np.ndarray:
    """float64 [n, 3] waypoints an agent follows on `episode` in `env` (a world env): the build's
    gt route (duplicates dropped, the start left out) when the env holds the split's gt, else the
    episode's reference path."""
    gt = (getattr(env, "gt", None) or {}).get(str(episode.episode_id))
    if gt is None:
        return np.asarray(episode.reference_path, dtype=np.float64).reshape(-1, 3)
    route = np.asarray(gt.locations, dtype=np.float64)
    keep = np.r_[True, np.linalg.norm(np.diff(route, axis=0), axis=1) > 1e-6]
    return route[keep][1:] if keep.sum() > 1 else route[-1:]


def room_types(house: House, points: np.ndarray) -> np.ndarray:
    """int [n]: ROOM_TYPES index of each point's room (`points` [n, 3] world x, y, z); points in no
    room (a doorway) take the next known one, and all are -1 in a house without rooms."""
    rooms = [house.room_at(float(p[0]), float(p[2])) for p in points]
    for i in range(len(rooms) - 2, -1, -1):
        if rooms[i] < 0:
            rooms[i] = rooms[i + 1]
    if rooms and rooms[-1] < 0:
        known = [r for r in rooms if r >= 0]
        fill = known[-1] if known else -1
        rooms = [fill if r < 0 else r for r in rooms]
    return np.array([ROOM_TYPES.index(house.rooms[r].type) if r >= 0 else -1 for r in rooms], dtype=np.int64)


def left_room(house: House, room: int, points) -> bool:
    """Whether any of `points` ([x, y, z] world) stands in a room of `house` (an index of
    `house.rooms`) other than `room` (points in no room, a doorway, do not count)."""
    return any((other := house.room_at(float(p[0]), float(p[2]))) >= 0 and other != room for p in points)


def room_sequence(house: House, points) -> list[int]:
    """The room indices `points` ([n, 3] world, in order) pass through, in order: consecutive repeats
    and points in no room (doorways) dropped."""
    rooms: list[int] = []
    for p in points:
        room = house.room_at(float(p[0]), float(p[2]))
        if room >= 0 and (not rooms or rooms[-1] != room):
            rooms.append(room)
    return rooms


def route_rooms_walked(house: House, waypoints, positions) -> dict:
    """How far the walk `positions` ([T, 3], from the start) got along the rooms of the route
    `waypoints` ([n, 3], from the start): `route_rooms` (the rooms the route passes, in order, L),
    `route_rooms_reached` (k: the walk entered the route's rooms 1..k in that order, detours
    allowed; 1 = only the start room), `reached_goal_room` (it stood in the route's last room),
    `first_room_on_route` (the first room it entered after the start room is the route's second;
    None where the walk or the route never leaves the start room) and `start_room_neighbours`
    (the rooms a doorway of the start room leads to: a walk choosing one at random would be
    `first_room_on_route` 1 / that often)."""
    route, walk = room_sequence(house, waypoints), room_sequence(house, positions)
    if not route or not walk:
        raise ValueError("route_rooms_walked needs a route and a walk that stand in a room")
    reached = 0
    for room in walk:
        if reached < len(route) and room == route[reached]:
            reached += 1
    start = walk[0]
    neighbours = {b if a == start else a for a, b in (d.rooms for d in house.doorways) if start in (a, b)}
    return {"route_rooms": len(route), "route_rooms_reached": reached, "reached_goal_room": route[-1] in walk,
            "first_room_on_route": walk[1] == route[1] if len(walk) > 1 and len(route) > 1 else None,
            "start_room_neighbours": len(neighbours)}


def subgoal_classes(target: str, turn_angle_deg: float = 15.0) -> int:
    """How many classes the sub-goal head has for `target` (a key of `SUBGOAL_FIELDS`)."""
    if target not in SUBGOAL_FIELDS:
        raise ValueError(f"sub-goal target must be one of {sorted(SUBGOAL_FIELDS)}, got {target!r}")
    if target == "distance":
        return len(GOAL_DISTANCE_EDGES_M) + 1
    if target == "goal_view":
        return 2
    if target == "door_next":
        return len(DOOR_NEXT_CLASSES)
    return len(ROOM_TYPES) if target in ("rooms", "room_words", "here") else int(round(360.0 / turn_angle_deg))


class _Progress:
    """The progress waypoint along `route` [n, 3] (module docstring), advanced one position at a time."""

    def __init__(self, route: np.ndarray) -> None:
        self.route, self.index = route, 0

    def advance(self, p: np.ndarray) -> int:
        """The progress waypoint's index after the agent's next position `p` [3]."""
        stop = min(len(self.route), self.index + LOOKAHEAD + 1)
        d = np.linalg.norm((self.route[self.index:stop] - p)[:, [0, 2]], axis=1)
        self.index += int(d.argmin())
        return self.index


def _progress(route: np.ndarray, where: np.ndarray) -> list[int]:
    """Per position (frames in order) the index of its progress waypoint (see the module docstring)."""
    progress = _Progress(route)
    return [progress.advance(p) for p in where]


def _next_room(route_rooms: np.ndarray, progress: int, here: int) -> int:
    """The room type of the first route waypoint at or after `progress` outside room type `here`,
    else the route's last room."""
    ahead = route_rooms[progress:]
    other = ahead[ahead != here]
    return int(other[0]) if len(other) else int(route_rooms[-1])


def _route_and_positions(waypoints, positions) -> tuple[np.ndarray, np.ndarray]:
    route = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    if len(route) == 0:
        raise ValueError("a sub-goal target needs at least one waypoint")
    return route, np.asarray(positions, dtype=np.float64).reshape(-1, 3)


def subgoal_rooms(house: House, waypoints, positions) -> list[int]:
    """Per position (`positions` [T, 3] world points, frames in order) the ROOM_TYPES index of the
    room the route enters next (see the module docstring); -1 where the house has no room at all."""
    route, where = _route_and_positions(waypoints, positions)
    route_rooms = room_types(house, route)
    return [_next_room(route_rooms, progress, int(here))
            for progress, here in zip(_progress(route, where), room_types(house, where), strict=True)]


class NextRoomOracle:
    """`subgoal_rooms` online, for an agent driven in the world (`eval --room-oracle` of a policy
    whose room hints name the next room): `see(position)` at every frame in order, `room()` the
    ROOM_TYPES index of the room the route enters next from the last position seen. One deviation
    from `subgoal_rooms`, which sees the whole trajectory: a position in no room (a doorway) counts
    as in none, where the recorded targets give it the room of the frame after it."""

    def __init__(self, house: House, waypoints) -> None:
        route, _ = _route_and_positions(waypoints, np.zeros((0, 3)))
        self.house, self.route_rooms, self._progress = house, room_types(house, route), _Progress(route)
        self._room: int | None = None

    def see(self, position) -> None:
        p = np.asarray(position, dtype=np.float64).reshape(1, 3)
        self._room = _next_room(self.route_rooms, self._progress.advance(p[0]), int(room_types(self.house, p)[0]))

    def room(self) -> int:
        if self._room is None:
            raise RuntimeError("NextRoomOracle.room() before any see(position)")
        return self._room


def door_next(house: House, poses, next_rooms, hfov_deg: float) -> list[int]:
    """Per pose (`poses` [T, 4] rows [x, y, z, heading]) its `door_next` class (module docstring),
    given the ROOM_TYPES index of the room the route enters next at each frame (`next_rooms` [T],
    `subgoal_rooms`); the camera's horizontal field of view `hfov_deg`."""
    from adageovln.envs.world.goal_view import doorway_in_view

    rows = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    if len(next_rooms) != len(rows):
        raise ValueError(f"door_next needs one next room per pose, got {len(next_rooms)} for {len(rows)} poses")
    out = []
    for row, nxt in zip(rows, next_rooms, strict=True):
        seen = doorway_in_view(house, row[:3], float(row[3]), DOOR_NEXT_M, hfov_deg)
        if seen is None:
            out.append(0)
        else:
            out.append(1 if ROOM_TYPES.index(house.rooms[seen[1]].type) == int(nxt) else 2)
    return out


def route_turns(waypoints, poses, turn_angle_deg: float = 15.0) -> list[int]:
    """Per pose (`poses` [T, 4] rows [x, y, z, heading], heading in radians, frames in order) the
    class of the turns still needed to face the route `TURN_AHEAD_M` ahead (module docstring):
    0 straight on, k < classes/2 k left turns, k > classes/2 classes − k right turns; -1 = none."""
    rows = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    route, where = _route_and_positions(waypoints, rows[:, :3])
    turn = math.radians(turn_angle_deg)
    classes = subgoal_classes("turns", turn_angle_deg)
    out = []
    for progress, p, heading in zip(_progress(route, where), where, rows[:, 3], strict=True):
        offsets = (route[progress:] - p)[:, [0, 2]]
        far = np.linalg.norm(offsets, axis=1) >= TURN_AHEAD_M
        dx, dz = offsets[int(np.argmax(far))] if far.any() else offsets[-1]
        if math.hypot(dx, dz) < TURN_MIN_M:
            out.append(-1)
            continue
        # heading h looks along (-sin h, 0, -cos h); a left turn adds to it
        bearing = math.atan2(-dx, -dz) - heading
        out.append(int(round(bearing / turn)) % classes)
    return out


def goal_distance_bins(distances) -> list[int]:
    """Per geodesic distance to the goal (m, frames in order) its class: the number of
    `GOAL_DISTANCE_EDGES_M` at or below it; -1 for an unreachable goal (inf or NaN)."""
    d = np.asarray(distances, dtype=np.float64).reshape(-1)
    bins = np.searchsorted(np.asarray(GOAL_DISTANCE_EDGES_M), d, side="right")
    return [int(b) if math.isfinite(x) else -1 for b, x in zip(bins, d, strict=True)]


def near_goal_bins(radius: float = SUCCESS_DISTANCE) -> int:
    """How many of the first `goal_distance_bins` classes lie strictly within `radius` m of the
    goal (6 for the 3 m success radius: bins 0-5 end at 0.5 ... 3.0 m). `radius` must be one of
    `GOAL_DISTANCE_EDGES_M`, else a ValueError."""
    if radius not in GOAL_DISTANCE_EDGES_M:
        raise ValueError(f"near-goal radius {radius} m is not a goal-distance bin edge {GOAL_DISTANCE_EDGES_M}")
    return GOAL_DISTANCE_EDGES_M.index(radius) + 1


def near_goal_probability(probs, radius: float = SUCCESS_DISTANCE):
    """P(distance to the goal < `radius`) from a distance head's class probabilities
    `probs [..., len(GOAL_DISTANCE_EDGES_M) + 1]` (a tensor or array): the sum of its first
    `near_goal_bins(radius)` classes, shape `[...]`."""
    return probs[..., : near_goal_bins(radius)].sum(-1)


def route_targets(env, episode, poses) -> dict[str, list[int]]:
    """The six sub-goal targets of one trajectory of `episode` in the world env `env` (reset to
    `episode`, so its goal is loaded), keyed by their trajectory extra field (`SUBGOAL_FIELDS`);
    `poses` [T, 4] as recorded."""
    from adageovln.envs.world.goal_view import GoalView

    waypoints = route_waypoints(env, episode)
    rows = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    view = GoalView(env.house, episode.goal_position)
    next_rooms = subgoal_rooms(env.house, waypoints, rows[:, :3])
    return {SUBGOAL_FIELDS["rooms"]: next_rooms,
            SUBGOAL_FIELDS["door_next"]: door_next(env.house, rows, next_rooms, env.camera.hfov_deg),
            SUBGOAL_FIELDS["here"]: room_types(env.house, rows[:, :3]).tolist(),
            SUBGOAL_FIELDS["turns"]: route_turns(waypoints, rows, env.config.agent.turn_angle_deg),
            SUBGOAL_FIELDS["distance"]: goal_distance_bins([env.distance_to_goal(p) for p in rows[:, :3]]),
            SUBGOAL_FIELDS["goal_view"]: [int(s) for s in view.seen_along(rows, GOAL_VIEW_M, env.camera.hfov_deg)]}
