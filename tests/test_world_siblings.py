"""Sibling paths: the same start pose as a split's path, a goal in another room, an oracle that reaches it."""

from __future__ import annotations

import numpy as np
import pytest

from adageovln.data.episodes import load_episodes, load_gt
from adageovln.envs.world.build import SplitSizes, WorldBuildConfig, build_world
from adageovln.envs.world.siblings import SIBLING_ID_OFFSET, build_siblings
from adageovln.errors import DatasetError, RunFolderError


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("sib") / "w"
    build_world(out, WorldBuildConfig(train_houses=2, val_unseen_houses=0, r2r_paths=SplitSizes(6, 0, 0),
                                      rxr_paths=SplitSizes(0, 0, 0), r2r_instructions_per_path=2), progress=False)
    return out


def test_siblings_share_the_start_and_end_in_another_room(world):
    from adageovln.envs.world.scenes import SceneStore

    summary = build_siblings(world, "train", paths=(1, 5), seed=3, progress=False)
    assert summary["source_paths"] == 4 and summary["paths"] + summary["dropped_paths"] == 4 and summary["paths"] >= 3
    sources = {e.trajectory_id: e for e in load_episodes(world, "r2r", "train")}
    siblings = load_episodes(world, "r2r", "train_siblings")
    gt = load_gt(world / "r2r" / "train_siblings" / "train_siblings_gt.json.gz")
    assert len(siblings) == 2 * summary["paths"] and set(gt) == {e.episode_id for e in siblings}
    store = SceneStore(scenes_dir=world / "scenes")
    for sib in siblings:
        src = sources[sib.info["sibling_of"]]
        assert int(sib.trajectory_id) == SIBLING_ID_OFFSET + int(src.trajectory_id)
        assert 1 <= int(src.trajectory_id) < 5
        assert sib.scene_id == src.scene_id and sib.split == "train_siblings"
        assert np.allclose(sib.start_position, src.start_position) and np.allclose(sib.start_rotation, src.start_rotation)
        house = store.house(sib.scene_id)
        room = house.room_at(sib.goal_position[0], sib.goal_position[2])
        assert room not in (house.room_at(src.start_position[0], src.start_position[2]),
                            house.room_at(src.goal_position[0], src.goal_position[2]))
        assert house.rooms[room].type != "hallway"
        assert sib.instruction_text != src.instruction_text and sib.instruction["instruction_tokens"]
        path = gt[sib.episode_id].locations
        assert np.allclose(path[0], sib.start_position, atol=1e-3)
        assert np.hypot(path[-1][0] - sib.goal_position[0], path[-1][2] - sib.goal_position[2]) < 3.0  # the oracle arrives


def test_siblings_are_deterministic_and_never_overwrite(world, tmp_path):
    import shutil

    again = tmp_path / "w"
    shutil.copytree(world, again, ignore=shutil.ignore_patterns("train_siblings"))
    for name in ("a", "b"):
        build_siblings(again, "train", out_split=name, paths=(1, 5), seed=3, progress=False)
    a, b = (load_episodes(again, "r2r", name) for name in ("a", "b"))
    assert [(e.goal_position, e.instruction_text) for e in a] == [(e.goal_position, e.instruction_text) for e in b]
    with pytest.raises(RunFolderError, match="exists"):
        build_siblings(again, "train", out_split="a", progress=False)
    with pytest.raises(DatasetError, match="no R2R paths in the range"):
        build_siblings(again, "train", out_split="empty", paths=(50, 60), progress=False)
    assert not (again / "r2r" / "empty").exists()
    with pytest.raises(DatasetError, match="config.json"):
        build_siblings(tmp_path / "nowhere", progress=False)
