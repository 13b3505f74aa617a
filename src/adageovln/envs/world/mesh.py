"""Triangle mesh of a house for the renderer.

`house_mesh` returns float32 [N, 12] vertices, three per triangle: position (3), normal (3),
colour (3, linear RGB in [0, 1]), texture uv (2, world-metre based) and texture layer (1).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from adageovln.envs.world.house import House, Prim
from adageovln.envs.world.textures import MATERIAL_INDEX, TEXTURE_SCALE

_EXTERIOR = ("plaster", (0.75, 0.75, 0.75))


class _Builder:
    def __init__(self) -> None:
        self.chunks: list[np.ndarray] = []

    def quad(self, corners, normal, rgb, material, uvs) -> None:
        """corners: 4 points counter-clockwise seen from the normal side; uvs: 4 (u, v) in metres."""
        scale = TEXTURE_SCALE[material]
        layer = MATERIAL_INDEX[material]
        rows = []
        for i in (0, 1, 2, 0, 2, 3):
            rows.append([*corners[i], *normal, *rgb, uvs[i][0] / scale, uvs[i][1] / scale, layer])
        self.chunks.append(np.asarray(rows, dtype=np.float32))

    def triangles(self, verts: np.ndarray) -> None:
        self.chunks.append(verts.astype(np.float32))

    def array(self) -> np.ndarray:
        return np.concatenate(self.chunks, axis=0) if self.chunks else np.zeros((0, 12), np.float32)


def _box_faces(b: _Builder, center, size, material_for_face) -> None:
    cx, cy, cz = center
    hx, hy, hz = (s / 2.0 for s in size)
    x0, x1, y0, y1, z0, z1 = cx - hx, cx + hx, cy - hy, cy + hy, cz - hz, cz + hz
    faces = [
        ((1, 0, 0), [(x1, y0, z1), (x1, y0, z0), (x1, y1, z0), (x1, y1, z1)], lambda p: (-p[2], p[1])),
        ((-1, 0, 0), [(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)], lambda p: (p[2], p[1])),
        ((0, 0, 1), [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], lambda p: (p[0], p[1])),
        ((0, 0, -1), [(x1, y0, z0), (x0, y0, z0), (x0, y1, z0), (x1, y1, z0)], lambda p: (-p[0], p[1])),
        ((0, 1, 0), [(x0, y1, z1), (x1, y1, z1), (x1, y1, z0), (x0, y1, z0)], lambda p: (p[0], -p[2])),
        ((0, -1, 0), [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], lambda p: (p[0], p[2])),
    ]
    for normal, corners, uvf in faces:
        face_center = (np.mean([c[0] for c in corners]), np.mean([c[1] for c in corners]), np.mean([c[2] for c in corners]))
        rgb, material = material_for_face(normal, face_center)
        if rgb is None:
            continue
        b.quad(corners, normal, rgb, material, [uvf(c) for c in corners])


def _revolved(b: _Builder, prim: Prim, profile: list[tuple[float, float]], segments: int = 16) -> None:
    """Surface of revolution about the prim's vertical axis; profile = [(radius fraction, y fraction)]."""
    cx, cy, cz = prim.center
    rx, ry, rz = (s / 2.0 for s in prim.size)
    scale = TEXTURE_SCALE[prim.material]
    layer = MATERIAL_INDEX[prim.material]
    rows = []
    angles = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    for (r0, f0), (r1, f1) in itertools.pairwise(profile):
        y0, y1 = cy - ry + 2 * ry * f0, cy - ry + 2 * ry * f1
        slope = (r0 - r1) * max(rx, rz) / max(y1 - y0, 1e-6)
        for a0, a1 in itertools.pairwise(angles):
            pts = []
            for r, y, a in ((r0, y0, a0), (r0, y0, a1), (r1, y1, a1), (r1, y1, a0)):
                am = (a0 + a1) / 2.0 if r == 0 else a
                n = np.array([math.cos(am), slope, math.sin(am)])
                n /= np.linalg.norm(n)
                pos = (cx + r * rx * math.cos(a), y, cz + r * rz * math.sin(a))
                pts.append((pos, n, (a * max(rx, rz) / scale, y / scale)))
            for i in (0, 2, 1, 0, 3, 2):
                pos, n, uv = pts[i]
                rows.append([*pos, *n, *prim.rgb, *uv, layer])
    # caps
    for f, r, ny in ((profile[0][1], profile[0][0], -1.0), (profile[-1][1], profile[-1][0], 1.0)):
        if r <= 0:
            continue
        y = cy - ry + 2 * ry * f
        for a0, a1 in itertools.pairwise(angles):
            p0 = (cx, y, cz)
            p1 = (cx + r * rx * math.cos(a0), y, cz + r * rz * math.sin(a0))
            p2 = (cx + r * rx * math.cos(a1), y, cz + r * rz * math.sin(a1))
            order = (p0, p2, p1) if ny > 0 else (p0, p1, p2)
            for p in order:
                rows.append([*p, 0.0, ny, 0.0, *prim.rgb, p[0] / scale, p[2] / scale, layer])
    b.triangles(np.asarray(rows, dtype=np.float32))


_SPHERE_PROFILE = [(math.sin(math.pi * i / 8), (1 - math.cos(math.pi * i / 8)) / 2) for i in range(9)]


def _prim(b: _Builder, prim: Prim) -> None:
    if prim.kind == "box":
        _box_faces(b, prim.center, prim.size, lambda n, c: (prim.rgb, prim.material))
    elif prim.kind == "cylinder":
        _revolved(b, prim, [(1.0, 0.0), (1.0, 1.0)])
    elif prim.kind == "cone":
        _revolved(b, prim, [(1.0, 0.0), (0.3, 1.0)])
    elif prim.kind == "sphere":
        _revolved(b, prim, _SPHERE_PROFILE, segments=12)
    else:
        raise ValueError(f"unknown prim kind {prim.kind!r}; expected box, cylinder, cone or sphere")


def house_mesh(house: House) -> np.ndarray:
    """float32 [N, 12] triangle vertices of the whole house (objects, walls, then floors and ceiling)."""
    b = _Builder()

    def wall_face(normal, center):
        if normal[1] != 0:
            return ((0.85, 0.85, 0.85), "plain") if normal[1] < 0 else (None, None)
        probe = (center[0] + 0.08 * normal[0], center[2] + 0.08 * normal[2])
        idx = house.room_at(*probe)
        if idx < 0:
            return _EXTERIOR[1], _EXTERIOR[0]
        room = house.rooms[idx]
        return room.wall_rgb, room.wall_material

    for wall in house.walls:
        _box_faces(b, wall.center, wall.size, wall_face)
    for obj in house.objects:
        for prim in obj.prims:
            _prim(b, prim)
    # large surfaces last: what walls and furniture hide is rejected by the early depth test
    for room in house.rooms:
        x0, z0, x1, z1 = room.rect
        corners = [(x0, 0.0, z1), (x1, 0.0, z1), (x1, 0.0, z0), (x0, 0.0, z0)]
        b.quad(corners, (0, 1, 0), room.floor_rgb, room.floor_material, [(c[0], -c[2]) for c in corners])
    h = house.wall_height
    w, d = house.width, house.depth
    corners = [(0.0, h, 0.0), (w, h, 0.0), (w, h, d), (0.0, h, d)]
    b.quad(corners, (0, -1, 0), house.ceiling_rgb, "ceiling", [(c[0], c[2]) for c in corners])
    return b.array()
