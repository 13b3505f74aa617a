"""WorldEnv: the NavEnv protocol, dynamics, episode ends and live measures."""

import math

import numpy as np
import pytest

from adageovln.constants import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from adageovln.data.episodes import Episode
from adageovln.envs.base import NavEnv, heading_to_quaternion
from adageovln.envs.world.env import AgentConfig, WorldEnv, WorldEnvConfig
from adageovln.envs.world.generator import house_name
from adageovln.envs.world.scenes import SceneStore

SCENE = house_name("train", 0)


@pytest.fixture(scope="module")
def store():
    return SceneStore()


def _open_point(store, radius=0.1):
    """A point with at least 1 m clearance, and a goal 2 m from it in the same open area."""
    grid = store.grid(SCENE, radius)
    for r, c in grid.free_cells()[::7]:
        p = grid.cell_center(r, c)
        if grid.clearance(p) > 1.3:
            return p
    raise AssertionError("no open point")


def _episode(start, goal, heading=0.0, eid="1"):
    return Episode(eid, eid, SCENE, tuple(start), tuple(heading_to_quaternion(heading)), tuple(goal), 3.0,
                   [tuple(start), tuple(goal)], "walk ahead and stop")


def test_world_env_is_a_nav_env(store):
    assert isinstance(WorldEnv(store=store), NavEnv)


def test_actions_move_and_turn_as_habitat(store):
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), store=store)
    p = _open_point(store)
    obs = env.reset(_episode(p, p + [0.0, 0.0, -2.0]))
    assert obs.rgb is None and obs.step == 0
    _, done, info = env.step(MOVE_FORWARD)
    assert not done and np.allclose(env.position, p + [0.0, 0.0, -0.25])  # heading 0 looks along -z
    assert info["path_length"] == pytest.approx(0.25) and info["steps"] == 1.0
    assert info["distance_to_goal"] == pytest.approx(1.75, abs=0.03)
    env.step(TURN_LEFT)
    assert env.heading == pytest.approx(math.radians(15))
    env.step(TURN_RIGHT)
    env.step(TURN_RIGHT)
    assert env.heading == pytest.approx(math.radians(-15))
    obs, done, info = env.step(STOP)
    assert done and info["metrics"]["success"] == 1.0 and info["metrics"]["steps"] == 5.0
    assert info["trajectory"]["actions"] == [1, 2, 3, 3, 0]
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(MOVE_FORWARD)


def test_timeout_without_stop_fails(store):
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False, max_steps=5), store=store)
    p = _open_point(store)
    env.reset(_episode(p, p + [0.0, 0.0, -1.0]))
    done = False
    for i in range(5):
        assert not done
        _, done, info = env.step(TURN_LEFT)
    assert done and info["metrics"]["success"] == 0.0 and info["metrics"]["oracle_success"] == 1.0


def test_bad_inputs_are_named(store):
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), store=store)
    p = _open_point(store)
    with pytest.raises(ValueError, match="not navigable"):
        env.reset(_episode([-5.0, 0.0, -5.0], p))
    env.reset(_episode(p, p))
    with pytest.raises(ValueError, match="unknown action id 7"):
        env.step(7)


def test_check_episode_names_an_episode_whose_goal_the_grid_cannot_reach(tmp_path):
    from adageovln.envs.world.house import House, Room, WorldObject
    from adageovln.envs.world.scenes import scene_file
    from adageovln.errors import DatasetError

    scene = "world/train_0000_s9"  # a saved house stands in for the generated one of that name
    room = Room(0, "living room", (0.0, 0.0, 6.0, 4.0), "plain", (0.5, 0.5, 0.5), "plain", (0.8, 0.8, 0.8))
    shelf = WorldObject("shelf", "white", 0, (2.9, 0.0, 3.1, 4.0), [])  # spans the house: x < 2.9 and x > 3.1 never meet
    house = House(scene, 6.0, 4.0, 2.6, [room], [], [], [shelf])
    house.save(scene_file(tmp_path, scene))
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=tmp_path)

    def episode(goal):
        return Episode("7", "7", scene, (1.0, 0.0, 2.0), tuple(heading_to_quaternion(0.0)), goal, 3.0,
                       [(1.0, 0.0, 2.0), goal], "walk ahead and stop")

    env.check_episode(episode((2.0, 0.0, 3.0)))
    with pytest.raises(DatasetError, match=r"episode 7: .*unreachable .* in world/train_0000_s9 .*drop that episode"):
        env.check_episode(episode((5.0, 0.0, 2.0)))


def test_observation_pose_and_sensors(store):
    env = WorldEnv(WorldEnvConfig(camera_preset="streamvln_640x480", agent=AgentConfig(turn_angle_deg=30.0)), store=store)
    p = _open_point(store)
    obs = env.reset(_episode(p, p + [1.0, 0.0, 0.0], heading=0.5))
    assert obs.rgb.shape == (480, 640, 3) and obs.depth.shape == (480, 640)
    assert np.allclose(obs.camera_to_world[:3, 3], p + [0.0, 1.25, 0.0])
    assert np.allclose(obs.rotation, heading_to_quaternion(0.5))
    ext = obs.camera_from_world_opencv()
    assert np.allclose(ext @ np.append(obs.camera_to_world[:3, 3], 1.0), 0.0)
    obs2, _, _ = env.step(TURN_LEFT)
    assert env.heading == pytest.approx(0.5 + math.radians(30))
    assert not np.array_equal(obs.rgb, obs2.rgb)
    env.close()


def test_env_config_json_round_trip_is_strict(tmp_path):
    from adageovln.config import load_config, save_config
    from adageovln.envs.base import CameraConfig

    cfg = WorldEnvConfig(camera=CameraConfig(width=96, height_px=64, hfov_deg=70.0), agent=AgentConfig(radius=0.18))
    save_config(cfg, tmp_path / "env.json")
    again = load_config(WorldEnvConfig, tmp_path / "env.json")
    assert again == cfg and again.resolved_camera().width == 96
    (tmp_path / "bad.json").write_text('{"agent": {"raduis": 0.2}}')
    with pytest.raises(KeyError, match="did you mean 'radius'"):
        load_config(WorldEnvConfig, tmp_path / "bad.json")
