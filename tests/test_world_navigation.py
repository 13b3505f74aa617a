"""Navigation geometry and agent dynamics of the built-in world."""

import itertools
import math

import numpy as np
import pytest

from adageovln.envs.world.generator import generate_house
from adageovln.envs.world.navgrid import NavGrid

BOX = (0.0, 0.0, 10.0, 6.0)


def test_empty_room_geodesic_is_euclidean_within_two_percent():
    grid = NavGrid([], BOX, radius=0.1, resolution=0.1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.array([rng.uniform(0.5, 9.5), 0.0, rng.uniform(0.5, 5.5)])
        b = np.array([rng.uniform(0.5, 9.5), 0.0, rng.uniform(0.5, 5.5)])
        d = np.linalg.norm(a - b)
        g = grid.geodesic_distance(a, b)
        assert d - 0.02 <= g <= d * 1.02 + 0.02


def test_geodesic_around_a_wall_matches_the_taut_string_length():
    # wall x in [4.9, 5.1], z in [0, 4]; the agent (r = 0.1) passes its end at z = 4.1
    grid = NavGrid([(4.9, 0.0, 5.1, 4.0)], BOX, radius=0.1, resolution=0.05)
    a, b = np.array([3.0, 0.0, 1.0]), np.array([7.0, 0.0, 1.0])
    expected = 2 * math.hypot(5.0 - 3.0, 4.1 - 1.0)  # over (5, 4.1), up to the rounded inflated corner
    g = grid.geodesic_distance(a, b)
    assert expected * 0.99 <= g <= expected * 1.03
    path = grid.shortest_path(a, b)
    assert path is not None and all(grid.is_navigable(p) for p in path)
    length = sum(np.linalg.norm(q - p) for p, q in itertools.pairwise(path))
    assert length == pytest.approx(g, rel=0.03)


def test_unreachable_goal_is_inf_and_has_no_path():
    grid = NavGrid([(4.9, 0.0, 5.1, 6.0)], BOX, radius=0.1, resolution=0.1)
    a, b = np.array([2.0, 0.0, 3.0]), np.array([8.0, 0.0, 3.0])
    assert grid.geodesic_distance(a, b) == math.inf
    assert grid.shortest_path(a, b) is None


def test_a_passage_narrower_than_a_cell_joins_the_grid_as_it_joins_the_dynamics():
    # a wall x in [4.94, 5.06] with a gap whose navigable band z in [3.03, 3.07] (agent r = 0.1) holds no
    # cell centre at 0.05 m resolution (3.025, 3.075): the cells split left / right, the agent walks through
    grid = NavGrid([(4.94, 0.0, 5.06, 2.93), (4.94, 3.17, 5.06, 6.0)], BOX, radius=0.1, resolution=0.05)
    inside = np.array([5.0, 0.0, 3.05])
    row, col = grid.cell_of(inside)
    assert grid.is_navigable(inside) and not grid.free[row - 1:row + 2, col - 1:col + 2].any()
    walked, hit = grid.try_move([4.7, 0.0, 3.05], [0.6, 0.0, 0.0])
    assert not hit and walked[0] == pytest.approx(5.3)
    a, b = np.array([2.0, 0.0, 3.0]), np.array([8.0, 0.0, 3.0])
    g = grid.geodesic_distance(a, b)
    assert 6.0 <= g <= 6.0 * 1.02 + 0.05
    path = grid.shortest_path(a, b)
    assert path is not None and all(grid.segment_clear(p, q) for p, q in itertools.pairwise(path))
    # in the gap every nearby cell is blocked: read through a cell in clear view
    assert 3.0 <= grid.geodesic_distance(inside, b) <= 3.0 * 1.02 + 0.05


@pytest.mark.parametrize("gap", [0.219, 0.203])
def test_a_gap_between_a_wall_end_and_a_long_face_joins_the_grid_as_the_agent_slides_through_it(gap):
    # issue s39 (world_v4 train_0455_s2, train_0085_s2): a wall x in [4.98, 5.02] ends at z = 3, a block's
    # face lies `gap` beyond it and runs to the far wall, so the halves x < 5 and x > 5 meet only in the
    # gap; its band of agent centres z in [3.1, 2.9 + gap] (19 mm, 3 mm) holds no cell centre (3.075,
    # 3.125) and the cell centres beyond it are blocked by the face: no straight segment between cell
    # centres crosses it, while the agent, sliding along the face, walks through
    grid = NavGrid([(4.98, 0.0, 5.02, 3.0), (3.5, 3.0 + gap, 6.5, 6.0)], BOX, radius=0.1, resolution=0.05)
    p, step = np.array([4.0, 0.0, 2.95]), 0.25 * np.array([math.cos(math.radians(15)), 0.0, math.sin(math.radians(15))])
    for _ in range(6):
        p, _hit = grid.try_move(p, step)
    assert p[0] > 5.3 and grid.is_navigable(p)
    a, b = np.array([4.0, 0.0, 2.0]), np.array([6.0, 0.0, 2.0])
    taut = 2 * math.hypot(1.0, 1.1)  # over the wall's end at (5, 3.1)
    g = grid.geodesic_distance(a, b)
    assert taut <= g <= taut * 1.05
    for smooth in (False, True):  # the grid path walks the bridge's points in the gap, not through the wall's end
        path = grid.shortest_path(a, b, smooth=smooth)
        assert path is not None and all(grid.segment_clear(p, q) for p, q in itertools.pairwise(path))
    # a wall without the gap still splits the house
    closed = NavGrid([(4.98, 0.0, 5.02, 3.0), (3.5, 3.0 + 0.19, 6.5, 6.0)], BOX, radius=0.1, resolution=0.05)
    assert closed.geodesic_distance(a, b) == math.inf


def test_sliding_does_not_take_the_agent_where_the_grid_cannot_read_a_distance():
    # the obstacle leaves a band of agent centres z in [5.8984, 5.9] (1.6 mm) along the house's far
    # wall: navigable, but no cell centre lies in it and, from inside, none is in clear view
    grid = NavGrid([(3.0, 3.0, 7.0, 5.7984)], BOX, radius=0.1, resolution=0.1)
    inside = np.array([5.0, 0.0, 5.899])
    assert grid.is_navigable(inside) and not grid.on_grid(inside[None])[0]
    assert grid.geodesic_distance(inside, [1.0, 0.0, 1.0]) == math.inf
    p, hits = np.array([2.6, 0.0, 5.899]), 0
    for _ in range(12):  # walk +x along the wall, into the band
        p, hit = grid.try_move(p, [0.25, 0.0, 0.0])
        hits += hit
        assert grid.is_navigable(p) and math.isfinite(grid.geodesic_distance(p, [1.0, 0.0, 1.0]))
    assert p[0] < 3.5 and hits >= 10  # stopped at the band's mouth
    # the narrower-than-a-cell passage that the grid bridges stays open (see the test above)
    passage = NavGrid([(4.94, 0.0, 5.06, 2.93), (4.94, 3.17, 5.06, 6.0)], BOX, radius=0.1, resolution=0.05)
    walked, hit = passage.try_move([4.7, 0.0, 3.05], [0.6, 0.0, 0.0])
    assert not hit and walked[0] == pytest.approx(5.3)


def test_is_navigable_respects_radius_and_bounds():
    grid = NavGrid([(4.0, 2.0, 6.0, 4.0)], BOX, radius=0.2, resolution=0.1)
    assert grid.is_navigable([1.0, 0.0, 1.0])
    assert not grid.is_navigable([5.0, 0.0, 3.0])  # inside the obstacle
    assert not grid.is_navigable([3.85, 0.0, 3.0])  # 0.15 m from it, radius 0.2
    assert grid.is_navigable([3.79, 0.0, 3.0])
    assert not grid.is_navigable([0.1, 0.0, 3.0])  # closer than the radius to the outer wall


def test_move_into_a_wall_slides_or_stops():
    grid = NavGrid([(4.9, 0.0, 5.1, 6.0)], BOX, radius=0.1, resolution=0.1)
    p = np.array([4.65, 0.0, 3.0])
    d = 0.25 * np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    slid, hit = grid.try_move(p, d, allow_sliding=True)
    assert hit and grid.is_navigable(slid)
    assert slid[0] <= 4.8 + 1e-9 and slid[2] > p[2] + 0.1  # reached contact, then slid along +z
    stopped, hit2 = grid.try_move(p, d, allow_sliding=False)
    assert hit2 and np.array_equal(stopped, p)
    free, hit3 = grid.try_move(np.array([2.0, 0.0, 3.0]), np.array([0.25, 0.0, 0.0]))
    assert not hit3 and free[0] == pytest.approx(2.25)


@pytest.mark.parametrize("sliding", [True, False])
def test_random_walks_never_enter_obstacles(sliding):
    house = generate_house("train", 3)
    grid = NavGrid(house.obstacle_footprints(), (0, 0, house.width, house.depth), radius=0.1, resolution=0.1)
    rng = np.random.default_rng(1)
    free = grid.free_cells()
    p = grid.cell_center(*free[rng.integers(len(free))])
    heading = 0.0
    collisions = 0
    for _ in range(1500):
        if rng.random() < 0.3:
            heading += rng.choice([-1, 1]) * math.radians(15)
        else:
            p, hit = grid.try_move(p, 0.25 * np.array([-math.sin(heading), 0.0, -math.cos(heading)]), sliding)
            collisions += hit
        assert grid.is_navigable(p)
        assert grid.clearance(p) >= grid.radius - 1e-9
    assert collisions > 10  # the walk did push against walls and furniture


def test_the_world_grid_reaches_the_cells_behind_passages_narrower_than_its_old_cells():
    """Issue 19: in house val_unseen_0006_s0 the agent slides through a band whose 0.1 m cell centres
    are all blocked, into cells from which the 0.1 m grid reads no distance to the goal. WorldEnv's
    grid has the generator's connectivity resolution (0.05 m), which reaches them. (The 0.1 m grid
    now reaches the second position through a throat bridge, not the first.)"""
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.envs.world.generator import CONNECTIVITY_RESOLUTION

    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False))
    scene, goal = "world/val_unseen_0006_s0", [1.15, 0.0, 4.35]
    positions = np.array([[7.751, 0.0, 1.615], [5.608, 0.0, 0.962]])
    grid = env.store.grid(scene, env.config.agent.radius)
    house = env.store.house(scene)
    coarse = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth), radius=0.1, resolution=0.1)
    assert grid.resolution == CONNECTIVITY_RESOLUTION and all(grid.is_navigable(p) for p in positions)
    assert np.isinf(coarse.lookup_many(coarse.distance_field(goal), positions[:1])).all()
    distances = grid.lookup_many(grid.distance_field(goal), positions)
    assert np.isfinite(distances).all() and (distances >= np.hypot(*(positions - goal)[:, [0, 2]].T)).all()


def test_the_follower_passes_over_a_waypoint_the_grid_does_not_join_to_the_agent():
    import warnings

    from adageovln.constants import STOP
    from adageovln.envs.world.oracle import PathFollower

    grid = NavGrid([(4.9, 0.0, 5.1, 6.0)], BOX, radius=0.1, resolution=0.1)  # a wall splits the house
    start, beyond, near = [2.0, 0.0, 3.0], [8.0, 0.0, 3.0], [2.0, 0.0, 1.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # inf - inf distances once warned here and read as NaN
        assert PathFollower(grid, [beyond]).act(start, 0.0) == STOP
        follower = PathFollower(grid, [beyond, near])
        action = follower.act(start, 0.0)  # heading 0 faces -z, away from `near`
    assert follower.index == 1 and action != STOP
