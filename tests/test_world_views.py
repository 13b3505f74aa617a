"""Random views of freshly generated houses (`envs.world.views`, `adageovln world views`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from adageovln.data.trajectories import Trajectories
from adageovln.envs.base import forward_vector
from adageovln.envs.world.goal_view import nearest_in_view
from adageovln.envs.world.navgrid import NavGrid
from adageovln.envs.world.scenes import SceneStore
from adageovln.envs.world.views import AIM_M, FRAMES_DIR, heading_towards, write_views


def test_heading_towards_faces_the_target():
    for target in ((3.0, 0.0, 1.0), (-2.0, 0.0, 0.5), (0.0, 0.0, -4.0), (1.0, 0.0, 5.0)):
        f = forward_vector(heading_towards((0.0, 0.0, 0.0), target))
        d = np.array(target) / np.linalg.norm(target)
        assert np.allclose(f, d, atol=1e-9)


def test_views_stand_in_free_cells_and_the_aimed_ones_see_a_landmark(tmp_path, capsys):
    from adageovln.cli import main

    stats = write_views(tmp_path / "views", houses=2, per_house=8, progress=False)
    assert (stats.houses, stats.frames, stats.skipped_existing) == (2, 16, 0)
    root = Trajectories(tmp_path / "views" / FRAMES_DIR)
    store = SceneStore(tmp_path / "views" / "scenes")
    seen = 0
    for j, entry in enumerate(root.entries):
        assert entry.extra["scene_id"].startswith("world/views_") and entry.num_frames == 8
        assert root.rgb(j, [0])[0].shape == (224, 224, 3)
        house = store.house(entry.extra["scene_id"])
        grid = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth), radius=0.1, resolution=0.1)
        for k, (x, y, z, heading) in enumerate(entry.extra["poses"]):
            assert grid.is_navigable((x, y, z))
            if k % 2 == 1:  # aimed at a landmark of its room, within AIM_M m, at most 20 degrees off
                seen += nearest_in_view(house, (x, y, z), heading, AIM_M + 1e-6, 90.0) is not None
    assert seen >= 6  # of the 8 aimed views (one without a free cell near its landmark falls back to random)
    again = write_views(tmp_path / "views", houses=3, per_house=8, progress=False)
    assert (again.houses, again.skipped_existing) == (1, 2)  # resumed
    assert main(["world", "views", "--out", str(tmp_path / "cli"), "--houses", "1", "--per-house", "2", "--quiet"]) == 0
    assert "1 houses written (2 views)" in capsys.readouterr().out
    gap = write_views(tmp_path / "gap", houses=1, per_house=2, first_index=197, progress=False)
    assert (gap.houses, gap.unconnected) == (0, 1)  # views_0197_s0 has no connected layout: skipped
    with pytest.raises(ValueError, match="houses >= 1"):
        write_views(tmp_path / "bad", houses=0, per_house=2)
    assert math.isfinite(heading_towards((1.0, 0.0, 1.0), (1.0, 0.0, 1.0)))  # a target underfoot: any heading
