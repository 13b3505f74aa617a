"""The seeded house generator."""

import pytest

from adageovln.envs.world.generator import generate_house, house_name, parse_house_name
from adageovln.envs.world.house import ROOM_TYPES, House
from adageovln.envs.world.mesh import house_mesh
from adageovln.envs.world.navgrid import NavGrid


def test_same_arguments_give_the_same_house_and_others_differ():
    a = generate_house("train", 5, seed=2)
    assert a.to_dict() == generate_house("train", 5, seed=2).to_dict()
    assert a.to_dict() != generate_house("train", 6, seed=2).to_dict()
    assert a.to_dict() != generate_house("val_unseen", 5, seed=2).to_dict()
    assert a.to_dict() != generate_house("train", 5, seed=3).to_dict()


def test_house_json_round_trip(tmp_path):
    house = generate_house("train", 1)
    house.save(tmp_path / "h.json")
    again = House.load(tmp_path / "h.json")
    assert again.to_dict() == house.to_dict()
    assert house_mesh(again).shape == house_mesh(house).shape


def test_scene_names_round_trip_and_reject_foreign_ids():
    assert parse_house_name(house_name("val_unseen", 12, 3)) == ("val_unseen", 12, 3)
    assert parse_house_name("data/scene_datasets/world/train_0004_s0.house") == ("train", 4, 0)
    with pytest.raises(ValueError, match="not a built-in world house"):
        parse_house_name("mp3d/7y3sRwLe3Va/7y3sRwLe3Va.glb")


@pytest.mark.parametrize("index", range(6))
def test_houses_are_connected_multi_room_flats_with_landmarks(index):
    house = generate_house("train", index)
    types = {r.type for r in house.rooms}
    assert {"hallway", "living room", "bathroom"} <= types <= set(ROOM_TYPES)
    assert len(house.rooms) >= 4 and len(house.doorways) >= len(house.rooms) - 1
    categories = {o.category for o in house.objects}
    assert len(categories) >= 8 and "door" in categories
    grid = NavGrid(house.obstacle_footprints(), (0, 0, house.width, house.depth), radius=0.18, resolution=0.05)
    # every room is reachable from the hallway for the largest supported agent radius
    hall = next(r for r in house.rooms if r.type == "hallway")
    hx, hz = hall.center
    start = grid.cell_center(*grid._nearest_free_cell([hx, 0, hz]))
    field = grid.distance_field(start)
    for room in house.rooms:
        x0, z0, x1, z1 = room.rect
        r0, c0 = grid.cell_of([x0, 0, z0])
        r1, c1 = grid.cell_of([x1, 0, z1])
        assert (field[r0:r1, c0:c1] < float("inf")).any(), f"{room.type} unreachable in {house.name}"
