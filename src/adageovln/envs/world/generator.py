"""Seeded generator of multi-room flats.

Layout: a rectangular flat with a hallway (corridor) across it, rooms on both sides of the corridor
and, often, an open living room across the whole depth at one end. Every room has a doorway to the
hallway (or the living room), some neighbouring rooms have doorways between them. Rooms get a type,
floor/wall textures and colours, and furniture that serves as landmarks. Floors are flat (y = 0).

The house is a deterministic function of (group, index, seed, config): `group` is the house pool
("train" houses serve the train and val_seen splits, "val_unseen" houses are never trained on).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import numpy as np

from adageovln.envs.world.furniture import COLORS, ITEMS, local_footprint, place
from adageovln.envs.world.house import Doorway, House, Prim, Room, WorldObject

GENERATOR_VERSION = 1
_Q = 0.05  # layout coordinates are multiples of 5 cm
# m: the grid on which every house is checked connected; WorldEnv's geodesic grid uses the same, so
# that whatever the check let through (a passage narrower than a coarser cell) the grid reaches too
CONNECTIVITY_RESOLUTION = 0.05


@dataclass
class HouseGenConfig:
    width: tuple[float, float] = (9.0, 15.0)
    depth: tuple[float, float] = (7.5, 11.0)
    wall_height: float = 2.6
    wall_thickness: float = 0.12
    corridor_width: tuple[float, float] = (1.4, 1.8)
    room_width: tuple[float, float] = (2.8, 4.8)
    door_width: tuple[float, float] = (0.9, 1.1)
    open_living_probability: float = 0.6
    extra_door_probability: float = 0.3
    validation_radius: float = 0.18  # houses stay connected for agents up to this radius

    def __post_init__(self) -> None:
        if self.depth[0] < 2 * 2.6 + self.corridor_width[1]:
            raise ValueError(f"HouseGenConfig.depth {self.depth} too small for two room rows and a corridor")
        if self.room_width[1] < 2 * self.room_width[0] / 1.5:
            raise ValueError(f"HouseGenConfig.room_width {self.room_width}: range too narrow to partition a side")


_FLOORS = {
    "bedroom": [("carpet", "grey"), ("wood_floor", "wooden"), ("carpet", "blue")],
    "kitchen": [("tiles", "white"), ("checker", "white"), ("tiles", "grey")],
    "living room": [("wood_floor", "wooden"), ("wood_floor", "brown"), ("carpet", "grey")],
    "bathroom": [("tiles", "white"), ("checker", "blue"), ("tiles", "blue")],
    "hallway": [("wood_floor", "wooden"), ("tiles", "grey"), ("checker", "white")],
    "office": [("carpet", "grey"), ("wood_floor", "wooden"), ("carpet", "green")],
    "dining room": [("wood_floor", "wooden"), ("tiles", "white"), ("wood_floor", "brown")],
}
_WALLS = {
    "bedroom": [("stripes", (0.85, 0.8, 0.95)), ("plaster", (0.95, 0.9, 0.8)), ("dots", (0.8, 0.9, 0.95))],
    "kitchen": [("tiles", (0.95, 0.95, 0.92)), ("plaster", (0.95, 0.93, 0.75)), ("plaster", (0.85, 0.95, 0.85))],
    "living room": [("plaster", (0.95, 0.9, 0.82)), ("brick", (0.8, 0.5, 0.4)), ("stripes", (0.9, 0.88, 0.8))],
    "bathroom": [("tiles", (0.8, 0.9, 0.95)), ("tiles", (0.95, 0.95, 0.95)), ("plaster", (0.8, 0.95, 0.9))],
    "hallway": [("plaster", (0.92, 0.92, 0.9)), ("stripes", (0.85, 0.9, 0.85)), ("plaster", (0.9, 0.85, 0.75))],
    "office": [("plaster", (0.85, 0.88, 0.95)), ("dots", (0.92, 0.92, 0.85)), ("plaster", (0.9, 0.95, 0.85))],
    "dining room": [("dots", (0.95, 0.88, 0.85)), ("plaster", (0.95, 0.85, 0.7)), ("stripes", (0.9, 0.8, 0.8))],
}
# (category, probability, max count)
_FURNISH = {
    "bedroom": [("bed", 1.0, 1), ("wardrobe", 0.7, 1), ("nightstand", 0.7, 1), ("lamp", 0.4, 1), ("plant", 0.35, 1),
                ("desk", 0.3, 1), ("rug", 0.5, 1), ("painting", 0.6, 1)],
    "living room": [("sofa", 1.0, 1), ("TV", 0.9, 1), ("coffee table", 0.8, 1), ("fireplace", 0.5, 1),
                    ("armchair", 0.6, 1), ("bookshelf", 0.5, 1), ("tall plant", 0.6, 1), ("plant", 0.5, 1),
                    ("lamp", 0.6, 1), ("rug", 0.7, 1), ("painting", 0.6, 2)],
    "kitchen": [("fridge", 1.0, 1), ("counter", 1.0, 1), ("stove", 0.8, 1), ("table", 0.6, 1), ("cabinet", 0.4, 1),
                ("plant", 0.3, 1)],
    "bathroom": [("toilet", 1.0, 1), ("sink", 1.0, 1), ("bathtub", 0.7, 1), ("plant", 0.2, 1), ("rug", 0.3, 1)],
    "office": [("desk", 1.0, 1), ("bookshelf", 0.8, 2), ("plant", 0.6, 1), ("lamp", 0.5, 1), ("cabinet", 0.4, 1),
               ("armchair", 0.3, 1), ("painting", 0.5, 1)],
    "dining room": [("table", 1.0, 1), ("cabinet", 0.6, 1), ("tall plant", 0.6, 1), ("lamp", 0.3, 1),
                    ("painting", 0.6, 2), ("bookshelf", 0.2, 1)],
    "hallway": [("plant", 0.6, 1), ("tall plant", 0.3, 1), ("painting", 0.8, 2), ("cabinet", 0.3, 1)],
}


def house_name(group: str, index: int, seed: int = 0) -> str:
    """The scene id of a generated house, e.g. "world/train_0007_s0"."""
    if not re.fullmatch(r"[a-z_]+", group):
        raise ValueError(f"house group {group!r} must be lowercase letters and underscores (e.g. 'train')")
    return f"world/{group}_{index:04d}_s{seed}"


def parse_house_name(name: str) -> tuple[str, int, int]:
    """Inverse of `house_name`: (group, index, seed). Accepts an optional suffix such as ".house"."""
    m = re.fullmatch(r"(?:.*/)?world/([a-z_]+)_(\d+)_s(\d+)(?:\.\w+)?", name)
    if not m:
        raise ValueError(f"scene id {name!r} is not a built-in world house (expected 'world/<group>_<index>_s<seed>')")
    return m.group(1), int(m.group(2)), int(m.group(3))


def _q(v: float) -> float:
    return round(round(v / _Q) * _Q, 4)


def _partition(rng: np.random.Generator, length: float, lo: float, hi: float) -> list[float]:
    """Split `length` into pieces in [lo, hi] (quantised); the last piece absorbs the remainder."""
    pieces = []
    rest = length
    while rest > hi:
        w = _q(rest / 2) if rest < 2 * lo else _q(rng.uniform(lo, min(hi, rest - lo)))
        pieces.append(w)
        rest = _q(rest - w)
    pieces.append(_q(rest))
    return pieces


class UnconnectedLayout(RuntimeError):
    """The generator gives no connected house for this (group, index, seed): its room layout leaves
    a room or doorway unreachable for the validation radius. Callers skip the index."""


def generate_house(group: str, index: int, seed: int = 0, config: HouseGenConfig | None = None) -> House:
    """Generate house (group, index, seed); the same arguments always give the same house."""
    from adageovln.envs.world.navgrid import NavGrid

    config = config or HouseGenConfig()
    name = house_name(group, index, seed)
    rng = np.random.default_rng([seed, zlib.crc32(group.encode()), index, GENERATOR_VERSION])
    rooms, doorways, width, depth = _layout(rng, config)
    walls = _walls(rooms, doorways, width, depth, config)
    for attempt in range(6):
        frng = np.random.default_rng([seed, zlib.crc32(group.encode()), index, GENERATOR_VERSION, 1 + attempt])
        objects = _doors(frng, rooms, doorways, config)
        if attempt < 5:
            objects += _furnish(frng, rooms, doorways, objects, width, depth, config)
        house = House(name, width, depth, config.wall_height, rooms, doorways, walls, objects, GENERATOR_VERSION)
        grid = NavGrid(house.obstacle_footprints(), (0.0, 0.0, width, depth), radius=config.validation_radius,
                       resolution=CONNECTIVITY_RESOLUTION)
        if _connected(house, grid):
            return house
    raise UnconnectedLayout(f"house {name}: the layout itself is not connected for radius {config.validation_radius}")


def _connected(house: House, grid) -> bool:
    """Every room and every doorway centre lies in one connected free component."""
    from scipy.ndimage import label

    labels, _ = label(grid.free, structure=np.ones((3, 3)))
    comps = set()
    for door in house.doorways:
        r, c = grid.cell_of((door.center[0], 0.0, door.center[1]))
        if labels[r, c] == 0:
            return False
        comps.add(labels[r, c])
    for room in house.rooms:
        x0, z0, x1, z1 = room.rect
        r0, c0 = grid.cell_of((x0, 0, z0))
        r1, c1 = grid.cell_of((x1, 0, z1))
        ids = set(np.unique(labels[r0:r1 + 1, c0:c1 + 1])) - {0}
        if not ids & comps:
            return False
        comps |= ids & comps
    return len(comps) == 1


def _layout(rng, cfg: HouseGenConfig):
    width = _q(rng.uniform(*cfg.width))
    depth = _q(rng.uniform(*cfg.depth))
    cw = _q(rng.uniform(*cfg.corridor_width))
    zc = _q(rng.uniform(2.6, depth - cw - 2.6))
    open_living = rng.random() < cfg.open_living_probability and width >= 10.0
    xa = _q(rng.uniform(3.6, 5.0)) if open_living else 0.0
    rects: list[tuple[float, float, float, float]] = []
    sides: list[int] = []  # 0: below the corridor, 1: above, 2: corridor, 3: open living room
    for side, (z0, z1) in enumerate(((0.0, zc), (_q(zc + cw), depth))):
        x = xa
        for w in _partition(rng, width - xa, *cfg.room_width):
            rects.append((x, z0, _q(x + w), z1))
            sides.append(side)
            x = _q(x + w)
    rects.append((xa, zc, width, _q(zc + cw)))
    sides.append(2)
    if open_living:
        rects.append((0.0, 0.0, xa, depth))
        sides.append(3)

    # room types
    types = [""] * len(rects)
    types[sides.index(2)] = "hallway"
    side_rooms = [i for i, s in enumerate(sides) if s in (0, 1)]
    areas = {i: (rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]) for i in side_rooms}
    if open_living:
        types[sides.index(3)] = "living room"
        pool = list(side_rooms)
    else:
        living = max(side_rooms, key=lambda i: areas[i])
        types[living] = "living room"
        pool = [i for i in side_rooms if i != living]
    pool_sorted = sorted(pool, key=lambda i: areas[i])
    if pool_sorted:
        types[pool_sorted[0]] = "bathroom"
    rest = [i for i in pool if not types[i]]
    rng.shuffle(rest)
    required = ["kitchen", "bedroom"]
    optional = ["bedroom", "office", "dining room", "bedroom", "bathroom", "office"]
    for k, i in enumerate(rest):
        choices = [t for t in optional if t != "bathroom" or areas[i] < 9.0]
        types[i] = required[k] if k < len(required) else choices[int(rng.integers(len(choices)))]

    rooms = []
    for i, (rect, t) in enumerate(zip(rects, types, strict=True)):
        fm, fc = _FLOORS[t][int(rng.integers(len(_FLOORS[t])))]
        wm, wc = _WALLS[t][int(rng.integers(len(_WALLS[t])))]
        rooms.append(Room(i, t, rect, fm, COLORS[fc], wm, tuple(wc)))

    corridor = sides.index(2)
    doorways: list[Doorway] = []

    def door_on(i: int, j: int, axis: str, const: float, lo: float, hi: float, wide: bool = False) -> None:
        w = _q(min(hi - lo - 0.2, rng.uniform(1.4, 2.0))) if wide else _q(rng.uniform(*cfg.door_width))
        margin = 0.1 if wide else 0.3
        lo2, hi2 = lo + margin + w / 2, hi - margin - w / 2
        if hi2 < lo2:
            return
        c = _q(rng.uniform(lo2, hi2))
        center = (const, c) if axis == "x" else (c, const)
        doorways.append(Doorway((i, j), axis, center, w))

    for i in side_rooms:
        x0, z0, x1, z1 = rects[i]
        const = z1 if sides[i] == 0 else z0
        door_on(i, corridor, "z", const, x0, x1)
    if open_living:
        liv = sides.index(3)
        _, cz0, _, cz1 = rects[corridor]
        door_on(liv, corridor, "x", xa, cz0, cz1, wide=True)
        for i in side_rooms:
            if abs(rects[i][0] - xa) < 1e-6 and rng.random() < 0.5:
                door_on(liv, i, "x", xa, rects[i][1], rects[i][3])
    for a in side_rooms:
        for b in side_rooms:
            if sides[a] == sides[b] and abs(rects[a][2] - rects[b][0]) < 1e-6 and rng.random() < cfg.extra_door_probability:
                door_on(a, b, "x", rects[a][2], rects[a][1], rects[a][3])
    return rooms, doorways, width, depth


def _walls(rooms, doorways, width, depth, cfg: HouseGenConfig) -> list[Prim]:
    """Wall solids along every room edge, with gaps (and lintels above them) at doorways."""
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for room in rooms:
        x0, z0, x1, z1 = room.rect
        for axis, const, a, b in (("x", x0, z0, z1), ("x", x1, z0, z1), ("z", z0, x0, x1), ("z", z1, x0, x1)):
            lines.setdefault((axis, round(const, 4)), []).append((a, b))
    t, h = cfg.wall_thickness, cfg.wall_height
    color = (0.9, 0.9, 0.88)
    prims = []
    for (axis, const), spans in sorted(lines.items()):
        spans.sort()
        merged = [list(spans[0])]
        for a, b in spans[1:]:
            if a <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        gaps = sorted(
            (d.center[1] if axis == "x" else d.center[0], d.width)
            for d in doorways if d.axis == axis and abs((d.center[0] if axis == "x" else d.center[1]) - const) < 1e-6
        )
        for a, b in merged:
            pieces = []
            cur = a - t / 2
            for c, w in gaps:
                if a < c < b:
                    pieces.append((cur, c - w / 2))
                    cur = c + w / 2
                    prims.append(_wall_box(axis, const, c - w / 2, c + w / 2, 2.1, h, t, color))
            pieces.append((cur, b + t / 2))
            for lo, hi in pieces:
                if hi - lo > 1e-6:
                    prims.append(_wall_box(axis, const, lo, hi, 0.0, h, t, color))
    return prims


def _wall_box(axis, const, lo, hi, y0, y1, t, color) -> Prim:
    mid, length, ymid, hgt = (lo + hi) / 2, hi - lo, (y0 + y1) / 2, y1 - y0
    if axis == "x":
        return Prim("box", (const, ymid, mid), (t, hgt, length), color, "plaster")
    return Prim("box", (mid, ymid, const), (length, hgt, t), color, "plaster")


def _interior(room: Room, cfg: HouseGenConfig):
    x0, z0, x1, z1 = room.rect
    h = cfg.wall_thickness / 2
    return (x0 + h, z0 + h, x1 - h, z1 - h)


def _door_zones(doorways, cfg: HouseGenConfig) -> list[tuple[float, float, float, float]]:
    """Rectangles around each doorway kept free of furniture (1.1 m deep on both sides)."""
    zones = []
    for d in doorways:
        cx, cz = d.center
        half = d.width / 2 + 0.25
        if d.axis == "x":
            zones.append((cx - 1.1, cz - half, cx + 1.1, cz + half))
        else:
            zones.append((cx - half, cz - 1.1, cx + half, cz + 1.1))
    return zones


def _overlap(a, b, margin: float = 0.0) -> bool:
    return a[0] < b[2] + margin and b[0] < a[2] + margin and a[1] < b[3] + margin and b[1] < a[3] + margin


def _bbox(prims: list[Prim]):
    return (min(p.center[0] - p.size[0] / 2 for p in prims), min(p.center[2] - p.size[2] / 2 for p in prims),
            max(p.center[0] + p.size[0] / 2 for p in prims), max(p.center[2] + p.size[2] / 2 for p in prims))


def _doors(rng, rooms, doorways, cfg: HouseGenConfig) -> list[WorldObject]:
    """A door frame at every narrow doorway and an open door leaf standing into one of its rooms."""
    objects = []
    t = cfg.wall_thickness
    for d in doorways:
        if d.width > 1.25:
            continue
        color = ("wooden", "white")[int(rng.integers(2))]
        rgb = COLORS[color]
        cx, cz = d.center
        leaf_len = d.width - 0.06
        # the leaf swings into a non-hallway room deep enough to leave at least 1.2 m free beyond it
        options = []
        for r in d.rooms:
            x0, z0, x1, z1 = rooms[r].rect
            extent = (x1 - x0) if d.axis == "x" else (z1 - z0)
            if rooms[r].type != "hallway" and extent >= leaf_len + 1.2:
                options.append(r)
        room = options[int(rng.integers(len(options)))] if options else d.rooms[0]
        rx, rz = rooms[room].center
        hinge_sign = 1 if rng.random() < 0.5 else -1
        frame = []
        if d.axis == "x":
            for s in (-1, 1):
                frame.append(Prim("box", (cx, 1.05, cz + s * (d.width / 2 - 0.03)), (t + 0.04, 2.1, 0.06), rgb, "wood"))
            frame.append(Prim("box", (cx, 2.07, cz), (t + 0.04, 0.06, d.width), rgb, "wood"))
            into = 1 if rx > cx else -1
            hz = cz + hinge_sign * (d.width / 2 - 0.05)
            leaf = Prim("box", (cx + into * (t / 2 + leaf_len / 2), 1.02, hz), (leaf_len, 2.04, 0.04), rgb, "wood")
        else:
            for s in (-1, 1):
                frame.append(Prim("box", (cx + s * (d.width / 2 - 0.03), 1.05, cz), (0.06, 2.1, t + 0.04), rgb, "wood"))
            frame.append(Prim("box", (cx, 2.07, cz), (d.width, 0.06, t + 0.04), rgb, "wood"))
            into = 1 if rz > cz else -1
            hx = cx + hinge_sign * (d.width / 2 - 0.05)
            leaf = Prim("box", (hx, 1.02, cz + into * (t / 2 + leaf_len / 2)), (0.04, 2.04, leaf_len), rgb, "wood")
        if options:
            objects.append(WorldObject("door", color, room, _bbox([leaf]), frame + [leaf], collider=True))
        else:
            objects.append(WorldObject("door", color, room, _bbox(frame), frame, collider=False))
    return objects


def _furnish(rng, rooms, doorways, doors, width, depth, cfg: HouseGenConfig) -> list[WorldObject]:
    zones = _door_zones(doorways, cfg)
    occupied = [o.footprint for o in doors]
    objects: list[WorldObject] = []
    # windows on outer walls
    for room in rooms:
        if room.type == "hallway":
            continue
        inner = _interior(room, cfg)
        x0, z0, x1, z1 = room.rect
        outer = [s for s, on in (("z0", z0 == 0.0), ("z1", abs(z1 - depth) < 1e-6), ("x0", x0 == 0.0),
                                 ("x1", abs(x1 - width) < 1e-6)) if on]
        rng.shuffle(outer)
        for side in outer[: 1 + int(rng.random() < 0.3)]:
            spec = ITEMS["window"]
            w = _q(rng.uniform(*spec.width))
            lo, hi = (inner[0], inner[2]) if side in ("z0", "z1") else (inner[1], inner[3])
            if hi - lo < w + 0.6:
                continue
            anchor = _q(rng.uniform(lo + 0.3 + w / 2, hi - 0.3 - w / 2))
            prims = place(spec.build(w, 0.03, (0.7, 0.85, 0.95)), side, inner, anchor, 0.0)
            objects.append(WorldObject("window", "", room.index, _bbox(prims), prims, collider=False))
    for room in rooms:
        inner = _interior(room, cfg)
        rugs: list[tuple[float, float, float, float]] = []
        for category, prob, count in _FURNISH[room.type]:
            for _ in range(count):
                if rng.random() >= prob:
                    continue
                obj = _place_item(rng, category, room, inner, zones, occupied, rugs)
                if obj is None:
                    continue
                objects.append(obj)
                if obj.collider:
                    spec = ITEMS[category]
                    occupied.append(_grow(obj.footprint, spec.clearance / 2))
                elif category == "rug":
                    rugs.append(obj.footprint)
    return objects


def _grow(fp, margin: float):
    """A footprint grown by `margin` on every side (the free band kept around an item)."""
    return (fp[0] - margin, fp[1] - margin, fp[2] + margin, fp[3] + margin)


def _place_item(rng, category, room, inner, zones, occupied, rugs) -> WorldObject | None:
    spec = ITEMS[category]
    color = spec.colors[int(rng.integers(len(spec.colors)))]
    rgb = COLORS[color] if category not in ("plant", "tall plant") else (0.18, 0.5, 0.16)
    ix0, iz0, ix1, iz1 = inner
    for _ in range(25):
        w = _q(rng.uniform(*spec.width))
        d = _q(rng.uniform(*spec.depth)) if spec.depth[1] > spec.depth[0] else spec.depth[0]
        side = ("z0", "z1", "x0", "x1")[int(rng.integers(4))]
        lo, hi = (ix0, ix1) if side in ("z0", "z1") else (iz0, iz1)
        span_v = (iz1 - iz0) if side in ("z0", "z1") else (ix1 - ix0)
        if spec.placement == "wall":
            v0 = 0.0
        else:
            free_v = span_v - d - 1.2
            if free_v < 0:
                continue
            v0 = 0.6 + rng.uniform(0, free_v) if category != "rug" else rng.uniform(0.3, max(0.3, span_v - d - 0.3))
        if hi - lo < w + 0.1:
            continue
        anchor = rng.uniform(lo + w / 2 + 0.05, hi - w / 2 - 0.05)
        if spec.placement == "center" and category != "rug":
            anchor = rng.uniform(lo + w / 2 + 0.6, hi - w / 2 - 0.6) if hi - lo > w + 1.2 else (lo + hi) / 2
        prims = place(spec.build(w, d, rgb), side, inner, anchor, v0)
        fp = _bbox(prims)
        if fp[0] < ix0 - 1e-6 or fp[1] < iz0 - 1e-6 or fp[2] > ix1 + 1e-6 or fp[3] > iz1 + 1e-6:
            continue
        if category == "painting":
            if any(_overlap(fp, z) for z in zones):
                continue
            return WorldObject(category, color, room.index, fp, prims, collider=False)
        if category == "rug":
            if any(_overlap(fp, r) for r in rugs):
                continue
            return WorldObject(category, color, room.index, fp, prims, collider=False)
        front = local_footprint(side, inner, anchor, v0, w, d, spec.clearance)
        if any(_overlap(fp, z) or _overlap(front, z) for z in zones):
            continue
        if any(_overlap(fp, o, 0.05) for o in occupied):
            continue
        shown = color if spec.named_color else ""
        category_name = "plant" if category == "tall plant" else category
        return WorldObject(category_name, shown, room.index, fp, prims, collider=spec.collider)
    return None


def house_summary(house: House) -> str:
    """One line per room: type, size and landmarks (for logs and reports)."""
    lines = [f"{house.name}: {house.width:.2f} x {house.depth:.2f} m, {len(house.rooms)} rooms, {len(house.doorways)} doorways"]
    for room in house.rooms:
        x0, z0, x1, z1 = room.rect
        things = [o.phrase() for o in house.objects if o.room == room.index and o.category not in ("window",)]
        lines.append(f"  {room.index}: {room.type:<11} {x1 - x0:.1f}x{z1 - z0:.1f} m  {', '.join(things)}")
    return "\n".join(lines)


