"""The goal landmark an instruction names, and whether a pose sees it (`envs.world.goal_view`)."""

from __future__ import annotations

import math

import pytest

from adageovln.data.episodes import load_episodes
from adageovln.envs.world.goal_view import GoalView, doorway_in_view, goal_landmark, nearest_in_view
from adageovln.envs.world.house import ROOM_TYPES, Doorway, House, Room, WorldObject
from adageovln.envs.world.instructions import ROOM_NAMES
from adageovln.envs.world.scenes import SceneStore
from adageovln.evaluation.world_data import locate_split


def _room(index, kind, rect):
    return Room(index, kind, rect, "plain", (0.5, 0.5, 0.5), "plain", (0.8, 0.8, 0.8))


def _house(objects):
    """Two 4 m x 4 m rooms side by side along x: a kitchen [0, 4] and a bedroom [4, 8]."""
    rooms = [_room(0, "kitchen", (0.0, 0.0, 4.0, 4.0)), _room(1, "bedroom", (4.0, 0.0, 8.0, 4.0))]
    return House("test_house", 8.0, 4.0, 2.5, rooms, [], [], objects)


def _object(category, color, room, centre, half=0.3):
    x, z = centre
    return WorldObject(category, color, room, (x - half, z - half, x + half, z + half), [], collider=False)


PLANT = _object("plant", "green", 0, (1.0, 1.0))
FRIDGE = _object("fridge", "white", 0, (3.0, 3.0))
DOOR = _object("door", "brown", 0, (2.0, 2.0))


def test_the_landmark_is_the_goal_rooms_object_nearest_the_goal_doors_excluded():
    house = _house([PLANT, FRIDGE, DOOR, _object("bed", "blue", 1, (4.4, 1.0))])
    assert goal_landmark(house, (1.5, 0.0, 1.5), 0) is PLANT
    assert goal_landmark(house, (2.9, 0.0, 2.5), 0) is FRIDGE
    assert goal_landmark(house, (2.0, 0.0, 2.0), 0) in (PLANT, FRIDGE)  # the door stands exactly there
    assert goal_landmark(house, (3.9, 0.0, 0.1), 0) is None  # beyond reach: the instruction names the room
    assert GoalView(house, (3.9, 0.0, 1.0)).landmark is FRIDGE  # the bed, nearer, stands in the other room


def test_a_pose_sees_the_landmark_in_its_room_within_the_distance_and_the_field_of_view():
    view = GoalView(_house([PLANT, FRIDGE]), (1.2, 0.0, 1.2))
    assert view.landmark is PLANT
    # the agent looks along -z at heading 0 and along -x at heading pi/2 (envs.base.forward_vector)
    assert view.sees((1.0, 0.0, 2.5), 0.0, 2.0, 90.0)  # 1.5 m straight ahead
    assert not view.sees((1.0, 0.0, 2.5), math.pi, 2.0, 90.0)  # behind it
    assert view.sees((1.0, 0.0, 2.5), math.pi, 2.0, 360.0)  # every heading
    assert not view.sees((1.0, 0.0, 2.5), 0.0, 1.0, 90.0)  # farther than 1 m
    assert view.sees((2.5, 0.0, 1.0), math.pi / 2, 2.0, 90.0)  # ahead along -x
    assert not view.sees((2.5, 0.0, 1.0), 0.0, 2.0, 89.0)  # 90 degrees to the side, outside 89
    assert view.sees((2.5, 0.0, 1.0), 0.0, 2.0, 180.0)  # on the edge of 180
    far = GoalView(_house([PLANT]), (3.9, 0.0, 3.9))  # no landmark within reach: the goal's room
    assert far.landmark is None
    assert far.sees((0.5, 0.0, 0.5), 0.0, 0.1, 1.0) and not far.sees((5.0, 0.0, 1.0), 0.0, 10.0, 360.0)


def test_a_pose_in_another_room_does_not_see_it():
    bed = _object("bed", "blue", 1, (4.6, 1.0))
    view = GoalView(_house([bed]), (5.0, 0.0, 1.0))
    assert view.landmark is bed
    assert not view.sees((3.8, 0.0, 1.0), -math.pi / 2, 2.0, 90.0)  # 0.8 m away, through the wall
    assert view.sees((4.3, 0.0, 1.0), -math.pi / 2, 2.0, 90.0)


def test_bad_input_is_one_clear_error():
    house = _house([PLANT])
    with pytest.raises(ValueError, match="lies in no room"):
        GoalView(house, (9.0, 0.0, 1.0))
    view = GoalView(house, (1.0, 0.0, 1.5))
    with pytest.raises(ValueError, match="max_distance > 0"):
        view.sees((1.0, 0.0, 2.0), 0.0, 0.0, 90.0)
    with pytest.raises(ValueError, match="hfov_deg"):
        view.sees((1.0, 0.0, 2.0), 0.0, 1.0, 0.0)


def test_every_instruction_of_a_built_world_names_its_goals_landmark_or_room(tiny_world):
    split = locate_split(tiny_world, "r2r", "val_unseen")
    store = SceneStore(split.scenes_dir)
    episodes = load_episodes(split.episode_file, "r2r", "val_unseen")
    assert episodes
    for episode in episodes:
        house = store.house(episode.scene_id)
        view = GoalView(house, episode.goal_position)
        last = episode.instruction_text.lower().rstrip(".").split(". ")[-1]
        if view.landmark is not None:
            assert view.landmark.phrase() in last
        else:
            assert any(name in last for name in ROOM_NAMES[house.rooms[view.room].type])


def test_the_nearest_landmark_in_view_keeps_to_the_room_the_field_of_view_and_the_distance():
    bed = _object("bed", "blue", 1, (4.6, 2.5))
    house = _house([PLANT, FRIDGE, DOOR, bed])
    # facing -z (heading 0) from (1.5, 2.5): the plant 1.58 m ahead; the door, nearer, is no landmark
    assert nearest_in_view(house, (1.5, 0.0, 2.5), 0.0, 3.0, 90.0) is PLANT
    assert nearest_in_view(house, (1.5, 0.0, 2.5), 0.0, 1.5, 90.0) is None
    assert nearest_in_view(house, (2.5, 0.0, 2.0), math.pi, 3.0, 90.0) is FRIDGE  # facing +z
    assert nearest_in_view(house, (2.5, 0.0, 2.0), math.pi, 3.0, 30.0) is None  # 26.6 degrees off the axis
    assert nearest_in_view(house, (2.0, 0.0, 2.0), 0.0, 3.0, 360.0) is not DOOR  # doors are never landmarks
    # facing +x (heading -pi/2) from the kitchen: the bed, 0.6 m past the wall, is in the other room
    assert nearest_in_view(house, (3.5, 0.0, 2.5), -math.pi / 2, 3.0, 60.0) is None
    assert nearest_in_view(house, (4.2, 0.0, 2.5), -math.pi / 2, 3.0, 60.0) is bed
    assert nearest_in_view(house, (-1.0, 0.0, 2.0), 0.0, 9.0, 360.0) is None  # in no room
    with pytest.raises(ValueError, match="max_distance > 0"):
        nearest_in_view(house, (2.0, 0.0, 2.0), 0.0, 0.0, 90.0)


def test_the_doorway_in_view_is_the_nearest_of_the_agents_room_with_the_room_beyond():
    house = _house([])
    between = Doorway((0, 1), "x", (4.0, 2.0), 0.9)
    elsewhere = Doorway((1, 2), "z", (6.0, 4.0), 0.9)  # the bedroom's other door: not the kitchen's
    house.doorways = [between, elsewhere]
    # in the kitchen facing +x (heading -pi/2): the doorway 2 m ahead opens into the bedroom (room 1)
    assert doorway_in_view(house, (2.0, 0.0, 2.0), -math.pi / 2, 6.0, 90.0) == (between, 1)
    assert doorway_in_view(house, (2.0, 0.0, 2.0), -math.pi / 2, 1.5, 90.0) is None  # too far
    assert doorway_in_view(house, (2.0, 0.0, 2.0), math.pi / 2, 6.0, 90.0) is None  # facing away
    # from the bedroom: the same doorway leads back into the kitchen; the nearer one in view wins
    assert doorway_in_view(house, (5.0, 0.0, 2.0), math.pi / 2, 6.0, 90.0) == (between, 0)
    assert doorway_in_view(house, (6.0, 0.0, 3.0), math.pi, 6.0, 90.0) == (elsewhere, 2)
    assert doorway_in_view(house, (-1.0, 0.0, 2.0), 0.0, 6.0, 360.0) is None  # in no room
    with pytest.raises(ValueError, match="max_distance > 0"):
        doorway_in_view(house, (2.0, 0.0, 2.0), 0.0, -1.0, 90.0)


def test_door_next_tells_whether_the_doorway_looked_at_opens_into_the_routes_next_room_type():
    from adageovln.envs.world.subgoals import DOOR_NEXT_M, door_next

    house = _house([])
    house.doorways = [Doorway((0, 1), "x", (4.0, 2.0), 0.9)]
    bedroom, hallway = ROOM_TYPES.index("bedroom"), ROOM_TYPES.index("hallway")
    east, west = -math.pi / 2, math.pi / 2
    poses = [[2.0, 0.0, 2.0, east],  # the doorway 2 m ahead opens into the bedroom
             [2.0, 0.0, 2.0, east],
             [4.0 - DOOR_NEXT_M - 0.5, 0.0, 2.0, east],  # too far
             [2.0, 0.0, 2.0, west],  # facing away
             [5.0, 0.0, 2.0, west]]  # from the bedroom it leads back into the kitchen
    next_rooms = [bedroom, hallway, bedroom, bedroom, bedroom]
    assert door_next(house, poses, next_rooms, 90.0) == [1, 2, 0, 0, 2]
    assert door_next(house, poses[4:], [ROOM_TYPES.index("kitchen")], 90.0) == [1]
    with pytest.raises(ValueError, match="one next room per pose"):
        door_next(house, poses, next_rooms[:2], 90.0)

