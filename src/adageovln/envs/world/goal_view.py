"""Where the instruction's goal landmark is, and whether the agent sees it from a pose.

Every instruction of the built-in world ends at the goal with its landmark ("stand beside the
green plant") or, where no landmark stands near the goal, with the goal's room ("stop in the
kitchen"). `goal_landmark` finds that landmark the way the instruction generator picked it: the
object of the goal's room whose footprint edge lies nearest the goal, if nearer than
`GOAL_LANDMARK_REACH_M`.

`GoalView(house, goal).sees(position, heading, max_distance, hfov_deg)` says whether an agent at
`position` looking along `heading` sees that landmark: it stands in the landmark's room, the
landmark's centre lies within `max_distance` m and inside the horizontal field of view. Walls are
the rooms' bounds, so "the same room" stands for a clear line of sight; furniture in between is
not checked. For a goal without a landmark it is whether the agent stands in the goal's room.

`nearest_in_view(house, position, heading, max_distance, hfov)` is the same view without a
goal: the nearest landmark the pose sees (the target of `probe-actions --target objects`), and
`phrases_in_view` the names of every landmark it sees (what a goal detector is trained to tell,
`adageovln.policy.goal_detector`).
`doorway_in_view(house, position, heading, max_distance, hfov)` is the nearest doorway of the
agent's room whose centre lies in view, with the room it leads to (`--target doors`: which room
a doorway the agent sees opens into, what "enter the kitchen" asks it to find).

This knows the goal, so it is never an input to a policy: it scores what a perfect goal detector
would do on a walk (`adageovln.evaluation.stop_rules`) and places visually grounded STOP labels
(`adageovln.training.relabel`).
"""

from __future__ import annotations

import math

import numpy as np

from adageovln.envs.base import forward_vector
from adageovln.envs.world.house import Doorway, House, WorldObject

GOAL_LANDMARK_REACH_M = 2.2  # the generator names a landmark whose footprint edge is this close to the goal
GOAL_LANDMARK_SKIP = ("door",)  # categories an instruction never names as a landmark
DOORWAY_VIEW_M = 6.0  # `doorway_in_view` as the doors target reads it: a doorway seen up to this far (m)


def landmarks(house: House) -> list[WorldObject]:
    """The objects an instruction may name (every object but doors)."""
    return [o for o in house.objects if o.category not in GOAL_LANDMARK_SKIP]


def goal_landmark(house: House, goal, goal_room: int) -> WorldObject | None:
    """The landmark an instruction ending at `goal` (world [x, y, z]) in room `goal_room` names, or
    None where no object of that room stands within `GOAL_LANDMARK_REACH_M` (then the instruction
    names the room)."""
    goal = np.asarray(goal, dtype=np.float64)
    best, found = GOAL_LANDMARK_REACH_M, None
    for o in landmarks(house):
        if o.room != goal_room:
            continue
        centre = np.array([o.center[0], 0.0, o.center[1]])
        half_short_side = 0.5 * min(o.footprint[2] - o.footprint[0], o.footprint[3] - o.footprint[1])
        edge = float(np.linalg.norm((centre - goal)[[0, 2]])) - half_short_side
        if edge < best:
            best, found = edge, o
    return found


class GoalView:
    """The goal of one episode as an agent may see it: its room and its landmark (None: the
    instruction names the room). `sees(position, heading, max_distance, hfov_deg)` (see module doc)."""

    def __init__(self, house: House, goal) -> None:
        self.house = house
        self.goal = np.asarray(goal, dtype=np.float64).reshape(3)
        self.room = house.room_at(float(self.goal[0]), float(self.goal[2]))
        if self.room < 0:
            raise ValueError(f"goal {self.goal.tolist()} lies in no room of house {house.name}")
        self.landmark = goal_landmark(house, self.goal, self.room)

    def sees(self, position, heading: float, max_distance: float, hfov_deg: float) -> bool:
        """Whether an agent at `position` (world [x, y, z]) facing `heading` (radians about +Y) sees
        the goal's landmark within `max_distance` m; without a landmark, whether it stands in the
        goal's room."""
        _check_view(max_distance, hfov_deg)
        here = self.house.room_at(float(position[0]), float(position[2]))
        if self.landmark is None:
            return here == self.room
        return here == self.landmark.room and view_distance(self.landmark, position, heading, hfov_deg) <= max_distance

    def seen_along(self, poses, max_distance: float, hfov_deg: float) -> list[bool]:
        """`sees` at every pose of `poses` ([T, 4] rows x, y, z, heading, as trajectories record them)."""
        return [self.sees(pose[:3], float(pose[3]), max_distance, hfov_deg) for pose in poses]


def doorway_in_view(house: House, position, heading: float, max_distance: float,
                    hfov_deg: float) -> tuple[Doorway, int] | None:
    """The doorway of the agent's room whose centre is nearest `position` among those inside the
    field of view within `max_distance` m, and the index of the room it leads to; None when the
    agent stands in no room or sees no doorway of its room."""
    _check_view(max_distance, hfov_deg)
    here = house.room_at(float(position[0]), float(position[2]))
    if here < 0:
        return None
    door = _nearest_seen([d for d in house.doorways if here in d.rooms], position, heading, max_distance, hfov_deg)
    if door is None:
        return None
    return door, door.rooms[1] if door.rooms[0] == here else door.rooms[0]


def _nearest_seen(candidates: list, position, heading: float, max_distance: float, hfov_deg: float):
    """The candidate (a `WorldObject` or `Doorway`) whose centre is nearest `position` among those
    inside the field of view within `max_distance` m (the first of equals), or None."""
    seen = [(view_distance(c, position, heading, hfov_deg), i) for i, c in enumerate(candidates)]
    seen = [t for t in seen if t[0] <= max_distance]
    return candidates[min(seen)[1]] if seen else None


def _check_view(max_distance: float, hfov_deg: float) -> None:
    if not max_distance > 0 or not 0 < hfov_deg <= 360:
        raise ValueError(f"a view needs max_distance > 0 and hfov_deg in (0, 360], got {max_distance}, {hfov_deg}")


def view_distance(obj: WorldObject | Doorway, position, heading: float, hfov_deg: float) -> float:
    """The distance (m, on the floor) from `position` to `obj`'s centre if that centre lies inside
    the horizontal field of view `hfov_deg` of an agent facing `heading`, else inf. Rooms are not
    checked: callers keep to the agent's room."""
    offset = np.array([obj.center[0] - float(position[0]), obj.center[1] - float(position[2])])
    distance = float(np.linalg.norm(offset))
    if distance < 1e-6:
        return 0.0
    forward = forward_vector(heading)[[0, 2]]
    inside = float(forward @ offset) / distance >= math.cos(math.radians(hfov_deg) / 2.0) - 1e-12
    return distance if inside else math.inf


def nearest_in_view(house: House, position, heading: float, max_distance: float, hfov_deg: float) -> WorldObject | None:
    """The landmark (`landmarks`: any object but a door) of the agent's room whose centre is nearest
    `position` among those inside the field of view within `max_distance` m, or None (the agent
    stands in no room, or sees none)."""
    _check_view(max_distance, hfov_deg)
    here = house.room_at(float(position[0]), float(position[2]))
    if here < 0:
        return None
    return _nearest_seen([o for o in landmarks(house) if o.room == here], position, heading, max_distance, hfov_deg)


def phrases_in_view(house: House, position, heading: float, max_distance: float, hfov_deg: float) -> set[str]:
    """The instruction phrases (`WorldObject.phrase`, e.g. "white bookshelf") of every landmark of
    the agent's room whose centre lies inside the field of view within `max_distance` m (empty
    where the agent stands in no room or sees none)."""
    _check_view(max_distance, hfov_deg)
    here = house.room_at(float(position[0]), float(position[2]))
    if here < 0:
        return set()
    return {o.phrase() for o in landmarks(house)
            if o.room == here and view_distance(o, position, heading, hfov_deg) <= max_distance}
