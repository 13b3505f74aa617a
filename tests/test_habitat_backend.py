"""The Habitat backend's pure parts, tested without importing habitat: presets, config overrides,
episode conversion (RxR-CE through R2RVLN-v1), measure plumbing and rotation conversion."""

from __future__ import annotations

import gzip
import json
import math
import sys

import numpy as np
import pytest

from adageovln.data.episodes import Episode, GroundTruth, load_episodes
from adageovln.envs import habitat as hb
from adageovln.envs.measures import episode_metrics


def _episode(dataset="rxr"):
    instruction = {"instruction_text": "Walk to the sofa and stop.", "language": "en-US", "instruction_id": "7",
                   "timed_instruction": [{"word": "Walk", "start_time": 0.0, "end_time": 0.4}], "edit_distance": 0.1}
    return Episode("7", "3", "mp3d/abc/abc.glb", (1.0, 0.0, 2.0), (0.0, 0.0, 0.0, 1.0), (4.0, 0.0, 6.0), 3.0,
                   [(1.0, 0.0, 2.0), (4.0, 0.0, 6.0)], instruction["instruction_text"], instruction,
                   {"role": "guide"}, dataset, "val_unseen")


def test_pure_parts_never_import_habitat(tmp_path):
    """A `habitat` package that raises on import shadows any real one: the pure parts still work."""
    import subprocess

    from eval_support import cli_env

    (tmp_path / "habitat").mkdir()
    (tmp_path / "habitat" / "__init__.py").write_text("raise RuntimeError('habitat was imported')\n")
    code = ("from adageovln.envs import habitat as hb; p = hb.habitat_preset('streamvln'); "
            "hb.habitat_overrides(p, 'x', 'y', 'val_unseen'); print('ok')")
    env = cli_env()
    env["PYTHONPATH"] = f"{tmp_path}:{env['PYTHONPATH']}"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=False)
    assert done.stdout.strip() == "ok", done.stderr[-1500:]
    broken = subprocess.run([sys.executable, "-c", "import habitat"], env=env, capture_output=True, text=True, timeout=60, check=False)
    assert "habitat was imported" in broken.stderr  # the shadow package is what `import habitat` finds


def test_presets_follow_the_protocol_notes():
    s = hb.habitat_preset("streamvln")
    assert (s.width, s.height, s.hfov, s.sensor_height, s.turn_angle, s.forward_step) == (640, 480, 79.0, 1.25, 15.0, 0.25)
    assert (s.agent_radius, s.agent_height, s.max_steps, s.success_distance) == (0.1, 1.5, 500, 3.0)
    assert hb.DEFAULT_PRESET == "streamvln"
    v = hb.habitat_preset("vlnce_224")
    assert (v.width, v.height, v.hfov) == (224, 224, 90.0)
    r = hb.habitat_preset("rxr_challenge")
    assert (r.sensor_height, r.agent_radius, r.agent_height, r.turn_angle, r.allow_sliding) == (0.88, 0.18, 0.88, 30.0, False)
    assert r.camera().intrinsics()[0, 0] == pytest.approx(320 / math.tan(math.radians(79) / 2))
    with pytest.raises(KeyError, match="streamvln"):
        hb.habitat_preset("streamvl")


def test_overrides_set_every_preset_field():
    o = hb.habitat_overrides(hb.habitat_preset("rxr_challenge"), "d/{split}/{split}.json.gz", "scenes", "val_unseen", 400)
    values = dict(item.split("=", 1) for item in o)
    rgb = "habitat.simulator.agents.main_agent.sim_sensors.rgb_sensor"
    assert values[f"{rgb}.width"] == "640" and values[f"{rgb}.height"] == "480" and values[f"{rgb}.hfov"] == "79"
    assert values[f"{rgb}.position"] == "[0.0,0.88,0.0]"
    assert values["habitat.simulator.agents.main_agent.radius"] == "0.18"
    assert values["habitat.simulator.turn_angle"] == "30" and values["habitat.simulator.forward_step_size"] == "0.25"
    assert values["habitat.simulator.habitat_sim_v0.allow_sliding"] == "False"
    assert values["habitat.environment.max_episode_steps"] == "400"
    assert values["habitat.task.measurements.success.success_distance"] == "3"
    assert values["habitat.dataset.type"] == "R2RVLN-v1" and values["habitat.dataset.split"] == "val_unseen"
    assert values["habitat.dataset.data_path"] == "d/{split}/{split}.json.gz"
    assert len(values) == len(o)  # no key set twice


def test_rxr_episodes_convert_to_a_file_r2rvln_accepts(tmp_path):
    path = hb.write_habitat_dataset(tmp_path / "val_unseen" / "val_unseen.json.gz", [_episode()])
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    assert data["instruction_vocab"] == {"word_list": []}  # R2RVLN-v1 raises KeyError without it
    ep = data["episodes"][0]
    assert ep["instruction"] == {"instruction_text": "Walk to the sofa and stop."}  # InstructionData takes no RxR extras
    assert ep["episode_id"] == "7" and ep["goals"] == [{"position": [4.0, 0.0, 6.0], "radius": 3.0}]
    assert ep["start_rotation"] == [0.0, 0.0, 0.0, 1.0] and ep["info"] == {}
    back = load_episodes(path, "r2r", "val_unseen")
    assert back[0].instruction_text == "Walk to the sofa and stop." and back[0].reference_path == _episode().reference_path


def test_measure_bridge_gives_vlnce_metrics_and_keeps_habitat_s():
    ep = _episode()
    gt = GroundTruth([(1.0, 0.0, 2.0), (1.0, 0.0, 1.75), (1.0, 0.0, 1.5)], [1, 1, 0], 2)
    bridge = hb.MeasureBridge(ep, [1.0, 0.0, 2.0], 5.0, gt)
    positions = [[1.0, 0.0, 2.0], [1.0, 0.0, 1.75], [1.0, 0.0, 1.75], [1.0, 0.0, 1.5]]
    distances = [5.0, 4.0, 4.0, 2.5]
    actions = [1, 2, 0]
    info = None
    for i, a in enumerate(actions):
        done = i == len(actions) - 1
        info = bridge.step(a, positions[i + 1], {"distance_to_goal": np.float32(distances[i + 1]), "success": 1.0,
                                                "spl": 0.9}, done)
    expected = episode_metrics(positions, distances, True, gt.locations)
    assert info["metrics"] == pytest.approx(expected)
    assert info["metrics"]["success"] == 1.0 and info["metrics"]["steps"] == 3
    assert info["habitat_metrics"] == {"distance_to_goal": pytest.approx(2.5), "success": 1.0, "spl": 0.9}
    assert info["trajectory"]["actions"] == actions and info["trajectory"]["stop"] is True


def test_unreachable_goal_stays_non_finite():
    bridge = hb.MeasureBridge(_episode(), [0.0, 0.0, 0.0], float("nan"))
    info = bridge.step(0, [0.0, 0.0, 0.0], {"distance_to_goal": float("inf")}, True)
    assert math.isinf(info["metrics"]["distance_to_goal"]) and math.isnan(info["metrics"]["spl"])
    assert info["trajectory"]["distance_to_goal"] == [None, None]


def test_quaternions_from_habitat_sim_types():
    class NpQuaternion:  # numpy-quaternion's attribute layout (habitat-sim agent state)
        w, x, y, z = 0.5, 0.1, 0.7, 0.2

    assert hb.quaternion_xyzw(NpQuaternion()).tolist() == [0.1, 0.7, 0.2, 0.5]
    assert hb.quaternion_xyzw([0, 1, 0, 0]).tolist() == [0.0, 1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="quaternion"):
        hb.quaternion_xyzw([1, 2, 3])


def test_missing_habitat_is_one_clear_error(tmp_path):
    import importlib.util

    if importlib.util.find_spec("habitat") is not None:
        pytest.skip("habitat is installed here")
    with pytest.raises(ImportError, match="docs/habitat.md"):
        hb.HabitatEnv([_episode()], tmp_path, tmp_path)


def test_habitat_runs_need_a_data_folder():
    from adageovln.evaluation.config import EvalConfig

    with pytest.raises(ValueError, match="--data-dir"):
        hb.make_habitat_env(EvalConfig(backend="habitat"))
