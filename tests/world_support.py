"""Shared piece of the tests that label frames from a built-in world house: a trajectory root
whose poses stand in a generated house saved as a world build's scenes/."""

from __future__ import annotations

import json

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.envs.world.generator import generate_house
from adageovln.envs.world.scenes import scene_file


def world_root(tmp_path, trajectories: int = 2, frames: int = 5):
    """`tmp_path/traj`: `trajectories` synthetic trajectories of `frames` frames standing, frame by
    frame, at the centres of a generated house's rooms in order (heading 0), with the house saved
    in `tmp_path/world/scenes/`; returns the house."""
    house = generate_house("train", 3, 0)
    scene_id = "world/train_0003_s0"
    (tmp_path / "world" / "scenes").mkdir(parents=True)
    house.save(scene_file(tmp_path / "world" / "scenes", scene_id))
    write_synthetic(tmp_path / "traj", num_trajectories=trajectories, frames=frames, size=64)
    path = tmp_path / "traj" / "annotations.json"
    entries = json.loads(path.read_text())
    centres = [[r.center[0], 0.0, r.center[1], 0.0] for r in house.rooms]
    for entry in entries:
        entry["scene_id"] = scene_id
        entry["poses"] = (centres * frames)[:frames]
    path.write_text(json.dumps(entries))
    return house
