"""Top-down map of a house with a reference path, an agent trajectory and the goal (for reports)."""

from __future__ import annotations

import numpy as np

from adageovln.constants import SUCCESS_DISTANCE
from adageovln.envs.world.house import House


def topdown_map(house: House, reference_path=None, trajectory=None, goal=None, success_distance: float = SUCCESS_DISTANCE,
                grid=None, pixels_per_metre: int = 40):
    """A PIL RGB image: rooms (floor colour), walls, furniture, the navigable area of `grid` (a
    NavGrid) shaded, the reference path in green, the trajectory in blue, start (white dot), goal
    (red dot) and the success circle. Image x = world x, image y = world z."""
    from PIL import Image, ImageDraw

    s = pixels_per_metre
    w, h = int(np.ceil(house.width * s)) + 1, int(np.ceil(house.depth * s)) + 1
    img = Image.new("RGB", (w, h), (30, 30, 30))
    draw = ImageDraw.Draw(img)

    def px(x, z):
        return (x * s, z * s)

    for room in house.rooms:
        x0, z0, x1, z1 = room.rect
        c = tuple(int(160 + 80 * v) for v in room.floor_rgb)
        draw.rectangle([*px(x0, z0), *px(x1, z1)], fill=c)
    if grid is not None:
        arr = np.asarray(img).copy()
        rows, cols = np.nonzero(~grid.free)
        ys = ((grid.bounds[1] + (rows + 0.5) * grid.resolution) * s).astype(int)
        xs = ((grid.bounds[0] + (cols + 0.5) * grid.resolution) * s).astype(int)
        keep = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        arr[ys[keep], xs[keep]] = (arr[ys[keep], xs[keep]] * 0.75).astype(np.uint8)
        img = Image.fromarray(arr)
        draw = ImageDraw.Draw(img)
    for obj in house.objects:
        if obj.category in ("window", "painting"):
            continue
        x0, z0, x1, z1 = obj.footprint
        rgb = obj.prims[-1].rgb if obj.category != "door" else obj.prims[0].rgb
        draw.rectangle([*px(x0, z0), *px(x1, z1)], fill=tuple(int(255 * v) for v in rgb),
                       outline=(0, 0, 0) if obj.collider else None)
    for wall in house.walls:
        if wall.center[1] - wall.size[1] / 2 > 1.0:
            continue  # lintel above a doorway
        x0, z0 = wall.center[0] - wall.size[0] / 2, wall.center[2] - wall.size[2] / 2
        draw.rectangle([*px(x0, z0), *px(x0 + wall.size[0], z0 + wall.size[2])], fill=(20, 20, 20))
    if goal is not None:
        gx, gz = goal[0], goal[2]
        r = success_distance * s
        draw.ellipse([gx * s - r, gz * s - r, gx * s + r, gz * s + r], outline=(220, 60, 60), width=2)
    for path, color, width in ((reference_path, (20, 170, 60), 4), (trajectory, (40, 90, 230), 2)):
        if path is not None and len(path) > 1:
            draw.line([px(p[0], p[2]) for p in path], fill=color, width=width)
    for point, color in (((reference_path or trajectory or [None])[0], (255, 255, 255)), (goal, (220, 30, 30))):
        if point is not None:
            draw.ellipse([point[0] * s - 6, point[2] * s - 6, point[0] * s + 6, point[2] * s + 6], fill=color,
                         outline=(0, 0, 0))
    return img
