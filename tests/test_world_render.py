"""Headless rendering, cameras and poses."""

import math

import numpy as np
import pytest

from adageovln.envs.base import (
    CameraConfig,
    camera_preset,
    camera_to_world,
    heading_to_quaternion,
    opencv_camera_from_world,
    quaternion_to_heading,
)
from adageovln.envs.world.generator import generate_house
from adageovln.envs.world.house import House, Prim, Room
from adageovln.envs.world.renderer import Renderer, projection_matrix


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def _box_room() -> House:
    room = Room(0, "living room", (0.0, 0.0, 6.0, 4.0), "wood_floor", (0.6, 0.4, 0.3), "plaster", (0.9, 0.9, 0.9))
    t = 0.1
    walls = [Prim("box", (3.0, 1.3, -t / 2), (6.0 + 2 * t, 2.6, t), (0.9, 0.9, 0.9)),
             Prim("box", (3.0, 1.3, 4.0 + t / 2), (6.0 + 2 * t, 2.6, t), (0.9, 0.9, 0.9)),
             Prim("box", (-t / 2, 1.3, 2.0), (t, 2.6, 4.0), (0.9, 0.9, 0.9)),
             Prim("box", (6.0 + t / 2, 1.3, 2.0), (t, 2.6, 4.0), (0.9, 0.9, 0.9))]
    return House("test/box", 6.0, 4.0, 2.6, [room], [], walls, [])


def test_presets_and_intrinsics():
    vln = camera_preset("vlnce_224")
    assert (vln.width, vln.height_px, vln.hfov_deg, vln.height) == (224, 224, 90.0, 1.25)
    assert vln.intrinsics()[0, 0] == pytest.approx(112.0)
    sv = camera_preset("streamvln_640x480")
    assert (sv.width, sv.height_px, sv.hfov_deg) == (640, 480, 79.0)
    assert sv.intrinsics()[0, 0] == pytest.approx(320 / math.tan(math.radians(39.5)))
    with pytest.raises(KeyError, match="streamvln_640x480"):
        camera_preset("streamvln_640")


def test_quaternion_heading_round_trip_and_forward_axis():
    for h in (-3.0, -1.2, 0.0, 0.4, 2.9):
        assert quaternion_to_heading(heading_to_quaternion(h)) == pytest.approx(h)
    c2w = camera_to_world([1.0, 0.0, 2.0], math.radians(90), 1.25)
    # heading +90 deg (one quarter turn left) looks along -x; the camera sits 1.25 m above the base
    assert np.allclose(c2w[:3, 3], [1.0, 1.25, 2.0])
    assert np.allclose(c2w[:3, :3] @ [0, 0, -1], [-1, 0, 0])
    ext = opencv_camera_from_world(c2w)
    ahead = ext @ np.array([0.0, 1.25, 2.0, 1.0])  # one metre in front of the camera
    assert np.allclose(ahead, [0.0, 0.0, 1.0])
    above = ext @ np.array([1.0, 2.25, 2.0, 1.0])
    assert above[1] == pytest.approx(-1.0)  # OpenCV y points down


def test_same_state_renders_the_same_image(renderer):
    house = generate_house("train", 2)
    renderer.set_house(house)
    cam = camera_preset("vlnce_224")
    x, z = house.rooms[0].center
    c2w = camera_to_world([x, 0.0, z], 0.7, cam.height)
    rgb1, depth1 = renderer.render(c2w, cam)
    renderer.render(camera_to_world([x, 0.0, z], -2.0, cam.height), cam)  # something else in between
    rgb2, depth2 = renderer.render(c2w, cam)
    assert rgb1.dtype == np.uint8 and rgb1.shape == (224, 224, 3)
    assert depth1.dtype == np.float32 and depth1.shape == (224, 224)
    assert np.array_equal(rgb1, rgb2) and np.array_equal(depth1, depth2)
    assert rgb1.std() > 10  # textured, not a flat colour


def test_depth_is_metric_z_depth(renderer):
    renderer.set_house(_box_room())
    cam = CameraConfig(width=64, height_px=48, hfov_deg=90.0, height=1.25)
    # looking along -z from z = 3: the wall face at z = 0 is 3 m away
    _rgb, depth = renderer.render(camera_to_world([3.0, 0.0, 3.0], 0.0, cam.height), cam)
    assert depth[24, 32] == pytest.approx(3.0, abs=0.01)
    # z-depth (not range) is constant along the image row that sees the flat wall
    assert depth[24, 10] == pytest.approx(3.0, abs=0.01)
    # the floor pixel at the bottom row: ray hits y = 0 at the depth given by the intrinsics
    k = cam.intrinsics()
    v = 47.5
    expected = 1.25 * k[1, 1] / (v - k[1, 2])
    assert depth[47, 32] == pytest.approx(expected, rel=0.02)


def test_projection_matches_intrinsics():
    cam = CameraConfig(width=160, height_px=120, hfov_deg=70.0)
    p = projection_matrix(cam)
    k = cam.intrinsics()
    point = np.array([0.3, -0.2, -2.0, 1.0])  # OpenGL camera coordinates
    clip = p @ point
    ndc = clip[:3] / clip[3]
    u = (ndc[0] + 1) / 2 * cam.width
    v = (1 - ndc[1]) / 2 * cam.height_px  # image rows go down
    cv = np.array([0.3, 0.2, 2.0])  # the same point in OpenCV axes
    assert u == pytest.approx(k[0, 0] * cv[0] / cv[2] + k[0, 2])
    assert v == pytest.approx(k[1, 1] * cv[1] / cv[2] + k[1, 2])


def test_topdown_map_draws_path_trajectory_and_goal():
    from adageovln.envs.world.topdown import topdown_map

    house = generate_house("train", 0)
    ref = [(1.0, 0.0, 1.0), (3.0, 0.0, 1.0)]
    traj = [(1.0, 0.0, 2.0), (3.0, 0.0, 2.0)]
    img = np.asarray(topdown_map(house, ref, traj, goal=(3.0, 0.0, 1.0), pixels_per_metre=40))
    assert img.shape == (int(np.ceil(house.depth * 40)) + 1, int(np.ceil(house.width * 40)) + 1, 3)
    assert tuple(img[40, 80]) == (20, 170, 60)  # reference path at (2, 1)
    assert tuple(img[80, 80]) == (40, 90, 230)  # trajectory at (2, 2)
    assert tuple(img[40, 120]) == (220, 30, 30)  # goal dot at (3, 1)


def test_renderer_that_cannot_start_says_what_to_install(monkeypatch):
    import moderngl

    from adageovln.envs.world import renderer as renderer_module

    def fail(**kwargs):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(RuntimeError, match="libegl1 libgl1-mesa-dri libegl-mesa0"):
        renderer_module.create_context()
