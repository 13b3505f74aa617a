"""The explorer teacher: it finds the route's next room by looking through doorways, so two routes
that share a start act alike until the frames can tell them apart."""

import functools
import math

import numpy as np
import pytest

from adageovln.constants import MOVE_FORWARD, STOP, TURN_LEFT
from adageovln.envs.base import forward_vector, wrap_angle
from adageovln.envs.world.explorer import DoorExplorer
from adageovln.envs.world.generator import generate_house
from adageovln.envs.world.instructions import route_rooms
from adageovln.envs.world.navgrid import NavGrid
from adageovln.envs.world.oracle import PathFollower


def _walk(teacher, grid, start, heading, max_steps=600):
    """Drive `teacher` with the world env's dynamics: (actions, positions before each action)."""
    p, h = np.asarray(start, dtype=np.float64), heading
    actions, where = [], []
    for _ in range(max_steps):
        a = teacher.act(p, h)
        actions.append(a)
        where.append(p.copy())
        if a == STOP:
            break
        if a == MOVE_FORWARD:
            p, _ = grid.try_move(p, 0.25 * forward_vector(h))
        else:
            h = wrap_angle(h + (1 if a == TURN_LEFT else -1) * math.radians(15))
    return actions, where


@pytest.fixture(scope="module")
def hall_house():
    """A generated house, its grid, the hallway with the most doorways and a room beside it."""
    house = generate_house("train", 3, 0)
    grid = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth), radius=0.1, resolution=0.05)
    hall = max((r.index for r in house.rooms if r.type == "hallway"),
               key=lambda i: sum(i in d.rooms for d in house.doorways))
    beside = [d.rooms[1] if d.rooms[0] == hall else d.rooms[0] for d in house.doorways if hall in d.rooms]
    assert len(set(beside)) >= 4, "the test needs a hallway of at least four rooms"
    return house, grid, hall, beside


@functools.cache
def _free_points(grid):
    return np.array([grid.cell_center(r, c) for r, c in grid.free_cells()])


def _route(house, grid, start_room, goal_room):
    a = np.array([*house.rooms[start_room].center[:1], 0.0, house.rooms[start_room].center[1]])
    b = np.array([house.rooms[goal_room].center[0], 0.0, house.rooms[goal_room].center[1]])
    free = _free_points(grid)
    a, b = (free[np.argmin(np.linalg.norm((free - q)[:, [0, 2]], axis=1))] for q in (a, b))
    path = grid.shortest_path(a, b)
    assert path is not None
    return np.asarray(path)


def test_it_reaches_every_room_beyond_the_hallway_and_stops_only_there(hall_house):
    house, grid, hall, beside = hall_house
    start = beside[0]
    for goal in sorted(set(beside[1:]) - {start}):
        route = _route(house, grid, start, goal)
        if route_rooms(house, route) != [start, hall, goal]:
            continue
        explorer = DoorExplorer(house, grid, route, route[-1])
        actions, where = _walk(explorer, grid, route[0], 0.0)
        assert actions[-1] == STOP and STOP not in actions[:-1]
        assert np.linalg.norm((where[-1] - route[-1])[[0, 2]]) <= 0.25 + 1e-9
        assert house.room_at(where[-1][0], where[-1][2]) == goal


def test_routes_that_share_a_start_act_alike_until_a_doorway_shows_one_of_their_rooms(hall_house):
    house, grid, hall, beside = hall_house
    start = beside[0]
    routes = {g: _route(house, grid, start, g) for g in sorted(set(beside) - {start})}
    goals = [g for g, route in routes.items() if route_rooms(house, route) == [start, hall, g]]
    assert len(goals) >= 3
    origin = routes[goals[0]][0]  # every route starts at the start room's centre
    assert all(np.array_equal(routes[g][0], origin) for g in goals)
    runs = {}
    for g in goals:
        explorer = DoorExplorer(house, grid, routes[g], routes[g][-1])
        actions, _ = _walk(explorer, grid, origin, 0.0)
        runs[g] = (actions, explorer)
    lengths = [len(a) for a, _ in runs.values()]
    prefix = 0
    while all(prefix < n for n in lengths) and len({runs[g][0][prefix] for g in goals}) == 1:
        prefix += 1
    # a geodesic follower parts the routes where the hallway begins; the explorer only after
    # it has walked the hallway to a doorway and looked through it
    followers = {g: _walk(PathFollower(grid, [routes[g][-1]]), grid, origin, 0.0)[0] for g in goals}
    follower_prefix = 0
    while follower_prefix < 600 and len({tuple(followers[g][follower_prefix:follower_prefix + 1]) for g in goals}) == 1:
        follower_prefix += 1
    assert prefix > follower_prefix, (prefix, follower_prefix)
    assert all(a[-1] == STOP for a, _ in runs.values())


def test_from_a_room_off_the_route_it_finds_the_way_back_and_on_to_the_goal(hall_house):
    """A DAgger state: the learner stands in a room the route does not pass."""
    house, grid, hall, beside = hall_house
    start, goal = beside[0], None
    for g in beside[1:]:
        if g != start and route_rooms(house, _route(house, grid, start, g)) == [start, hall, g]:
            goal = g
            break
    off = next(r for r in beside if r not in (start, goal))
    route = _route(house, grid, start, goal)
    explorer = DoorExplorer(house, grid, route, route[-1])
    elsewhere = _route(house, grid, off, goal)[0]
    actions, where = _walk(explorer, grid, elsewhere, 0.0)
    assert actions[-1] == STOP
    assert house.room_at(where[-1][0], where[-1][2]) == goal


def test_a_route_outside_the_rooms_is_one_clear_error():
    house = generate_house("train", 3, 0)
    grid = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth), radius=0.1, resolution=0.1)
    outside = np.array([[-5.0, 0.0, -5.0], [-4.0, 0.0, -5.0]])
    with pytest.raises(ValueError, match="does not stand in the house's rooms"):
        DoorExplorer(house, grid, outside, outside[-1])
