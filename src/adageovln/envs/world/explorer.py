"""A teacher that finds the route's next room by looking through doorways, not by knowing where it is.

The geodesic follower (`oracle.PathFollower`) walks from a hallway straight through the one of its
4–7 doorways that leads to the route's next room. The frames cannot tell an agent which doorway
that is until it looks through it, so a policy imitating the follower learns a guess there.
`DoorExplorer` acts only on what an agent could know:

- the rooms the route passes, in order (`instructions.route_rooms`: the rooms its instruction
  names);
- the doorways of the room it stands in (it sees them) and where they are;
- which rooms it knows: every room it has stood in, the room beyond a doorway it has looked through
  (stood within `PEEK_M` of the doorway's centre with the centre inside the `PEEK_HFOV_DEG` field of
  view), and, by elimination, the room beyond the one doorway of its room still unlooked-at when
  the next route room is unknown (the instruction says that room adjoins this one).

Per call (`act(position, heading)`, the poses in order, as `PathFollower.act`), with k the last
route room reached in order (a later route room entered directly counts as reached) and "here" the
room the agent stands in (in a doorway: the last room it stood in):
- here is the route's last room: the geodesic follower to the goal, STOP within `goal_radius`;
- here is route room k and route room k + 1 is known: through the doorway joining them, to a point
  `THROUGH_M` beyond its centre;
- here is route room k and route room k + 1 is unknown: to the peek point (`PEEK_STAND_M` in front of
  the doorway, on this side) of the doorway nearest on the geodesic among those leading to unknown
  rooms, then turning to face it; the doorway stays the target until its room is known (or, when
  it cannot be looked through from there, it is given up);
- anywhere else (a room off the route, or an earlier one): back through a doorway into route room
  k, or along the geodesic to the route's first point in it.

A room of the route's next type that is not the route's room counts as not it: the words cannot
tell two bedrooms apart, so such a peek is a label the frames cannot explain; `same_type_peeks`
counts them. `looks` lists every look (the call it came at, and whether it showed the route's next
room): the frames where a policy must read the instruction's room against the view
(`training.frame_weights.mark_looks` finds them in recorded trajectories). The explorer knows the
house's doorways and rooms and the route, so, like the follower, it is a teacher (collection's
labels), never a policy's input.
"""

from __future__ import annotations

import math

import numpy as np

from adageovln.constants import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from adageovln.envs.base import wrap_angle
from adageovln.envs.world.goal_view import view_distance
from adageovln.envs.world.house import Doorway, House
from adageovln.envs.world.instructions import route_rooms
from adageovln.envs.world.navgrid import NavGrid
from adageovln.envs.world.oracle import PathFollower

PEEK_M = 1.2  # a doorway is looked through from at most this far (m) ...
PEEK_HFOV_DEG = 60.0  # ... with its centre inside this field of view
PEEK_STAND_M = (0.6, 0.8, 0.45, 1.0)  # where the peek point may stand in front of a doorway (first free)
THROUGH_M = (0.6, 0.9, 0.4, 1.2)  # how far beyond a doorway's centre going through it aims (first free)
ARRIVE_M = 0.3  # a peek point is reached this close


class DoorExplorer:
    """The explorer teacher (module docstring) of one episode in `house` on `grid`: `route`
    ([n, 3] world points from the start, the episode's route) and its `goal` ([3])."""

    def __init__(self, house: House, grid: NavGrid, route, goal, forward_step: float = 0.25,
                 turn_angle_deg: float = 15.0, goal_radius: float = 0.25, allow_sliding: bool = True):
        self.house, self.grid = house, grid
        self.route = np.asarray(route, dtype=np.float64).reshape(-1, 3)
        self.rooms = route_rooms(house, self.route)
        if not self.rooms or min(self.rooms) < 0:
            raise ValueError(f"DoorExplorer: the route in {house.name} does not stand in the house's rooms")
        self.goal = np.asarray(goal, dtype=np.float64).reshape(3)
        self.turn = math.radians(turn_angle_deg)
        self._follower_args = {"forward_step": forward_step, "turn_angle_deg": turn_angle_deg,
                               "allow_sliding": allow_sliding}
        self.goal_radius = goal_radius
        self.reached = 0  # k: the last route room reached in order
        self.known: set[int] = set()
        self.given_up: set[int] = set()  # doorway indices that could not be looked through
        self.same_type_peeks = 0
        self.calls = 0
        self.looks: list[tuple[int, bool]] = []  # (call index, the room beyond is the route's next) per look
        self._here = self.rooms[0]
        self._target: int | None = None  # the doorway being looked at
        self._followers: dict[tuple, PathFollower] = {}

    @classmethod
    def for_episode(cls, env, episode, goal_radius: float = 0.25) -> DoorExplorer:
        """The explorer of `episode` in a world env that has just been reset to it: the route the
        follower teacher takes (`subgoals.route_waypoints`) and the env's agent dynamics."""
        from adageovln.envs.world.subgoals import route_waypoints

        agent = env.config.agent
        return cls(env.house, env.grid, route_waypoints(env, episode), episode.goal_position, agent.forward_step,
                   agent.turn_angle_deg, goal_radius=goal_radius, allow_sliding=agent.allow_sliding)

    def act(self, position, heading: float) -> int:
        """The next action id for an agent at `position` (world [3]) facing `heading` (radians)."""
        p = np.asarray(position, dtype=np.float64).reshape(3)
        self.calls += 1
        room = self.house.room_at(float(p[0]), float(p[2]))
        if room >= 0:
            self._here = room
            self.known.add(room)
        here = self._here
        self._look(p, heading, here)
        later = [j for j in range(self.reached + 1, len(self.rooms)) if self.rooms[j] == here]
        if later:
            self.reached = later[0]
        last = len(self.rooms) - 1
        if here == self.rooms[self.reached]:
            if self.reached == last:
                return self._follow(("goal",), self.goal, self.goal_radius).act(p, heading)
            nxt = self.rooms[self.reached + 1]
            if nxt not in self.known:
                action = self._explore(p, heading, here, nxt)
                if action is not None:
                    return action
            return self._through(p, heading, here, nxt)
        return self._through(p, heading, here, self.rooms[self.reached])

    # what the agent sees
    def _look(self, p: np.ndarray, heading: float, here: int) -> None:
        nxt = self.rooms[min(self.reached + 1, len(self.rooms) - 1)]
        for i in self._doors_of(here):
            door = self.house.doorways[i]
            beyond = _other(door, here)
            if beyond not in self.known and view_distance(door, p, heading, PEEK_HFOV_DEG) <= PEEK_M:
                self.known.add(beyond)
                self.looks.append((self.calls - 1, beyond == nxt))
                if beyond != nxt and self.house.rooms[beyond].type == self.house.rooms[nxt].type:
                    self.same_type_peeks += 1

    def _doors_of(self, room: int) -> list[int]:
        """Indices (`house.doorways`) of the doorways of `room`."""
        return [i for i, d in enumerate(self.house.doorways) if room in d.rooms]

    # moving
    def _follow(self, key: tuple, point, radius: float) -> PathFollower:
        if key not in self._followers:
            self._followers[key] = PathFollower(self.grid, [point], goal_radius=radius, **self._follower_args)
        return self._followers[key]

    def _through(self, p: np.ndarray, heading: float, here: int, into: int) -> int:
        """Towards room `into`: through the doorway joining it to `here` nearest the agent, else
        along the geodesic to the route's first point in it."""
        doors = [i for i in self._doors_of(here) if _other(self.house.doorways[i], here) == into]
        if doors:
            i = min(doors, key=lambda i: np.hypot(*(np.array(self.house.doorways[i].center) - p[[0, 2]])))
            key, point = ("through", i, into), self._beside(self.house.doorways[i], into, THROUGH_M)
        else:
            inside = [q for q in self.route if self.house.room_at(float(q[0]), float(q[2])) == into]
            key, point = ("room", into), (inside[0] if inside else self.goal)
        action = self._follow(key, point, ARRIVE_M).act(p, heading)
        return MOVE_FORWARD if action == STOP else action  # not there yet: a STOP is only the goal's

    def _explore(self, p: np.ndarray, heading: float, here: int, nxt: int) -> int | None:
        """Towards the next doorway to look through, or None when the next route room is known
        (by elimination) or no doorway is left to look through."""
        unknown = [i for i in self._doors_of(here)
                   if _other(self.house.doorways[i], here) not in self.known and i not in self.given_up]
        if len(unknown) <= 1 or all(_other(self.house.doorways[i], here) != nxt for i in unknown):
            self.known.add(nxt)  # the one doorway left is the route's (or none can be looked through)
            return None
        if self._target not in unknown:  # the nearest on the geodesic
            self._target = min(unknown, key=lambda i: (self._peek(i, here).distance(p), i))
        door = self.house.doorways[self._target]
        action = self._peek(self._target, here).act(p, heading)
        if action != STOP:
            return action
        bearing = wrap_angle(math.atan2(-(door.center[0] - p[0]), -(door.center[1] - p[2])) - heading)
        if abs(bearing) <= self.turn / 2:  # facing it and still not looked through: give it up
            self.given_up.add(self._target)
            return self._explore(p, heading, here, nxt)
        return TURN_LEFT if bearing > 0 else TURN_RIGHT

    def _peek(self, door: int, here: int) -> PathFollower:
        """The follower to the peek point of doorway `door` on the side of room `here`."""
        return self._follow(("peek", door, here), self._beside(self.house.doorways[door], here, PEEK_STAND_M),
                            ARRIVE_M)

    def _beside(self, door: Doorway, room: int, offsets) -> np.ndarray:
        """The first navigable point `offsets` m from `door`'s centre into `room`, on the line across the doorway."""
        rect = self.house.rooms[room].rect
        axis = 0 if door.axis == "x" else 1  # the wall is the line x = const (axis 0) or z = const
        side = 1.0 if (rect[axis] + rect[axis + 2]) / 2.0 > door.center[axis] else -1.0
        for offset in offsets:
            q = np.array([door.center[0], 0.0, door.center[1]])
            q[0 if axis == 0 else 2] += side * offset
            if self.grid.is_navigable(q):
                return q
        return q


def _other(door: Doorway, room: int) -> int:
    return door.rooms[1] if door.rooms[0] == room else door.rooms[0]
