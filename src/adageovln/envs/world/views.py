"""Random views of freshly generated houses: vision pretraining data beyond the episodes' houses.

Probes of every visual feature the policy has tell the nearest landmark in view far better in the
training houses than in unseen ones (session 33: token-mean balanced accuracy 0.53–0.60 against
0.26–0.28), so what they lack is houses, not frames of the same ones. The generator makes as many
houses as wanted: `write_views(out, houses, per_house)` generates houses of the group
`VIEWS_GROUP` (never one of a build's train or val_unseen houses), saves them as a world build's
`scenes/` under `out`, and renders `per_house` views of each into a trajectory root `out/frames`
(one "trajectory" per house, its frames the views, per-frame `poses` and `scene_id` as
collection writes them; its instruction only names the house, and its STOP labels are read by
nothing). Half the views stand
at a random free position with a random heading; the other half look at a random landmark from a
free position of its room within `AIM_M` m, the heading jittered by up to `AIM_JITTER_DEG`, so
that objects fill more frames than a walk shows. `pretrain-vision --data OUT/frames --world OUT`
then labels every view from its house and pose. Houses already written are skipped (resumable), and
so is an index whose layout the generator cannot connect (`ViewStats.unconnected`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adageovln.constants import DEFAULT_CAMERA_PRESET, STOP

VIEWS_GROUP = "views"
AIM_M = 3.5  # an aimed view stands at most this far from its landmark
AIM_JITTER_DEG = 20.0  # and turns up to this far off it
FRAMES_DIR = "frames"


@dataclass
class ViewStats:
    houses: int = 0
    skipped_existing: int = 0
    unconnected: int = 0  # indices the generator gives no connected house for (skipped)
    frames: int = 0


def heading_towards(position, target) -> float:
    """The heading (radians about +Y, `envs.base.forward_vector`) of an agent at `position` facing
    `target` (both world [x, y, z] or [x, z] on the floor as (x, z) = (p[0], p[-1]))."""
    dx, dz = float(target[0]) - float(position[0]), float(target[-1]) - float(position[-1])
    return math.atan2(-dx, -dz)


def sample_poses(house, grid, count: int, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    """`count` (position [3], heading) poses of free cells of `grid` (the house's NavGrid): even ones
    at random, odd ones aimed at a random landmark of the house (see the module doc)."""
    from adageovln.envs.world.goal_view import landmarks

    free = grid.free_cells()
    if len(free) == 0:
        raise ValueError(f"house {house.name} has no free cell to stand in")
    centres = np.array([grid.cell_center(int(r), int(c)) for r, c in free])
    rooms = np.array([house.room_at(float(p[0]), float(p[2])) for p in centres])
    objects = landmarks(house)
    poses = []
    for k in range(count):
        if k % 2 == 1 and objects:
            target = objects[int(rng.integers(len(objects)))]
            near = np.hypot(centres[:, 0] - target.center[0], centres[:, 2] - target.center[1]) <= AIM_M
            choice = np.flatnonzero(near & (rooms == target.room))
            if len(choice):
                p = centres[int(rng.choice(choice))]
                jitter = math.radians(float(rng.uniform(-AIM_JITTER_DEG, AIM_JITTER_DEG)))
                poses.append((p, heading_towards(p, target.center) + jitter))
                continue
        poses.append((centres[int(rng.integers(len(centres)))], float(rng.uniform(0.0, 2.0 * math.pi))))
    return poses


def write_views(out: str | Path, houses: int, per_house: int, seed: int = 0, first_index: int = 0,
                camera_preset: str = DEFAULT_CAMERA_PRESET, image_format: str = "png",
                progress: bool = True) -> ViewStats:
    """Generate houses `first_index` .. `first_index + houses - 1` of `VIEWS_GROUP` (seed `seed`)
    and write `per_house` views of each (see the module doc) under `out`."""
    from adageovln.data.trajectories import TrajectoryWriter
    from adageovln.envs.base import camera_preset as preset_camera
    from adageovln.envs.base import camera_to_world
    from adageovln.envs.world.generator import UnconnectedLayout, generate_house, house_name
    from adageovln.envs.world.navgrid import NavGrid
    from adageovln.envs.world.renderer import Renderer
    from adageovln.envs.world.scenes import scene_file

    if houses < 1 or per_house < 1:
        raise ValueError(f"world views needs houses >= 1 and per_house >= 1, got {houses} and {per_house}")
    out = Path(out)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    writer = TrajectoryWriter(out / FRAMES_DIR, image_format=image_format)
    camera = preset_camera(camera_preset)
    stats = ViewStats()
    renderer = None
    try:
        for index in range(first_index, first_index + houses):
            name = house_name(VIEWS_GROUP, index, seed)
            trajectory_id = name.split("/")[-1]
            if writer.has(trajectory_id):
                stats.skipped_existing += 1
                continue
            try:
                house = generate_house(VIEWS_GROUP, index, seed)
            except UnconnectedLayout:  # no house of that index
                stats.unconnected += 1
                continue
            house.save(scene_file(out / "scenes", name))
            grid = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth), radius=0.1,
                           resolution=0.1)
            rng = np.random.default_rng([seed, index])
            poses = sample_poses(house, grid, per_house, rng)
            if renderer is None:
                renderer = Renderer()
            renderer.set_house(house)
            frames = [renderer.render(camera_to_world(p, h, camera.height), camera, with_depth=False)[0] for p, h in poses]
            rows = [[float(p[0]), float(p[1]), float(p[2]), float(h)] for p, h in poses]
            writer.add(trajectory_id, [f"Views of {name}."], [-1, *[STOP] * (len(frames) - 1)], frames,
                       extra={"scene_id": name, "poses": rows, "views_of": camera_preset})
            stats.houses += 1
            stats.frames += len(frames)
            if progress:
                print(f"  {trajectory_id}: {len(frames)} views ({stats.houses} houses written)", flush=True)
    finally:
        if renderer is not None:
            renderer.close()
    return stats
