"""Where the route goes next: per-frame sub-goal rooms of a trajectory in the built-in world.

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
"""

from __future__ import annotations

import numpy as np

from adageovln.envs.world.house import ROOM_TYPES, House

LOOKAHEAD = 12  # waypoints progress may advance per frame (the gt routes' waypoints are ~0.25 m apart)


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


def _room_types(house: House, points: np.ndarray) -> np.ndarray:
    """int [n]: ROOM_TYPES index of each point's room; points in no room take the next known one."""
    rooms = [house.room_at(float(p[0]), float(p[2])) for p in points]
    for i in range(len(rooms) - 2, -1, -1):
        if rooms[i] < 0:
            rooms[i] = rooms[i + 1]
    if rooms and rooms[-1] < 0:
        known = [r for r in rooms if r >= 0]
        fill = known[-1] if known else -1
        rooms = [fill if r < 0 else r for r in rooms]
    return np.array([ROOM_TYPES.index(house.rooms[r].type) if r >= 0 else -1 for r in rooms], dtype=np.int64)


def subgoal_rooms(house: House, waypoints, positions) -> list[int]:
    """Per position (`positions` [T, 3] world points, frames in order) the ROOM_TYPES index of the
    room the route enters next (see the module docstring); -1 where the house has no room at all."""
    route = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    where = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(route) == 0:
        raise ValueError("subgoal_rooms needs at least one waypoint")
    route_rooms = _room_types(house, route)
    here_rooms = _room_types(house, where)
    out, progress = [], 0
    for p, here in zip(where, here_rooms, strict=True):
        stop = min(len(route), progress + LOOKAHEAD + 1)
        d = np.linalg.norm((route[progress:stop] - p)[:, [0, 2]], axis=1)
        progress += int(d.argmin())
        ahead = route_rooms[progress:]
        other = ahead[ahead != here]
        out.append(int(other[0]) if len(other) else int(route_rooms[-1]))
    return out
