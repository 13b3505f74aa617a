"""Furniture and landmark builders: each turns a footprint into prims in a local frame.

Local frame of an item: u runs along the wall it stands against (-w/2 .. w/2), v points away from
that wall into the room (0 .. d), y is up. `place` maps local prims to world prims for one wall side.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from adageovln.envs.world.house import Prim

COLORS = {
    "red": (0.72, 0.12, 0.1),
    "blue": (0.16, 0.3, 0.72),
    "green": (0.2, 0.55, 0.22),
    "yellow": (0.9, 0.78, 0.2),
    "white": (0.92, 0.92, 0.9),
    "black": (0.1, 0.1, 0.11),
    "grey": (0.5, 0.5, 0.52),
    "brown": (0.42, 0.26, 0.14),
    "orange": (0.9, 0.48, 0.12),
    "purple": (0.45, 0.2, 0.58),
    "pink": (0.9, 0.55, 0.65),
    "wooden": (0.62, 0.43, 0.26),
}
WOOD = COLORS["wooden"]
WHITE = COLORS["white"]
DARK = (0.08, 0.08, 0.09)
FOLIAGE = (0.18, 0.5, 0.16)
TERRACOTTA = (0.7, 0.36, 0.22)


@dataclass
class LocalPrim:
    kind: str
    u: float
    y: float
    v: float
    su: float
    sy: float
    sv: float
    rgb: tuple[float, float, float]
    material: str = "plain"


def _box(u, y, v, su, sy, sv, rgb, material="plain", kind="box") -> LocalPrim:
    return LocalPrim(kind, u, y, v, su, sy, sv, rgb, material)


def _legs(w, d, h, rgb, inset=0.05, size=0.05) -> list[LocalPrim]:
    out = []
    for su in (-1, 1):
        for sv in (0, 1):
            u = su * (w / 2 - inset)
            v = inset if sv == 0 else d - inset
            out.append(_box(u, h / 2, v, size, h, size, rgb, "wood"))
    return out


def sofa(w, d, rgb):
    return [
        _box(0, 0.21, d / 2, w, 0.42, d, rgb, "fabric"),
        _box(0, 0.64, 0.1, w, 0.44, 0.2, rgb, "fabric"),
        _box(-w / 2 + 0.09, 0.54, d / 2, 0.18, 0.24, d, rgb, "fabric"),
        _box(w / 2 - 0.09, 0.54, d / 2, 0.18, 0.24, d, rgb, "fabric"),
    ]


def bed(w, d, rgb):
    return [
        _box(0, 0.15, d / 2, w, 0.3, d, WOOD, "wood"),
        _box(0, 0.4, d / 2 + 0.02, w - 0.06, 0.2, d - 0.08, WHITE, "fabric"),
        _box(0, 0.53, d * 0.65, w - 0.02, 0.07, d * 0.7, rgb, "fabric"),
        _box(0, 0.55, 0.3, w * 0.7, 0.12, 0.32, WHITE, "fabric"),
        _box(0, 0.55, 0.04, w, 1.1, 0.08, WOOD, "wood"),
    ]


def table(w, d, rgb, height=0.75, chairs=True):
    mat = "wood" if rgb == WOOD else "plain"
    parts = [_box(0, height - 0.025, d / 2, w, 0.05, d, rgb, mat)] + _legs(w, d, height - 0.05, rgb)
    if chairs:
        for v in (-0.3, d + 0.3):
            parts.append(_box(0, 0.23, v, 0.42, 0.46, 0.42, WOOD, "wood"))
            back_v = v - 0.19 if v < 0 else v + 0.19
            parts.append(_box(0, 0.7, back_v, 0.42, 0.5, 0.04, WOOD, "wood"))
    return parts


def coffee_table(w, d, rgb):
    return table(w, d, rgb, height=0.42, chairs=False)


def desk(w, d, rgb):
    mat = "wood" if rgb == WOOD else "plain"
    return [
        _box(0, 0.735, d / 2, w, 0.05, d, rgb, mat),
        _box(-w / 2 + 0.03, 0.355, d / 2, 0.05, 0.71, d, rgb, mat),
        _box(w / 2 - 0.03, 0.355, d / 2, 0.05, 0.71, d, rgb, mat),
        _box(0, 0.95, 0.08, 0.5, 0.35, 0.04, DARK, "screen"),
    ]


def plant(w, d, rgb, tall=False):
    parts = [_box(0, 0.18, d / 2, w * 0.6, 0.36, d * 0.6, TERRACOTTA, "plain", "cylinder")]
    if tall:
        parts.append(_box(0, 0.95, d / 2, w, 1.2, d, rgb, "fabric", "cone"))
    else:
        parts.append(_box(0, 0.68, d / 2, w, 0.7, d, rgb, "fabric", "sphere"))
    return parts


def lamp(w, d, rgb):
    return [
        _box(0, 0.02, d / 2, w * 0.8, 0.04, d * 0.8, DARK, "plain", "cylinder"),
        _box(0, 0.75, d / 2, 0.04, 1.45, 0.04, DARK, "plain", "cylinder"),
        _box(0, 1.5, d / 2, w, 0.35, d, rgb, "fabric", "cone"),
    ]


def tv(w, d, rgb):
    return [
        _box(0, 0.25, d / 2, w, 0.5, d, rgb, "wood" if rgb == WOOD else "plain"),
        _box(0, 0.85, 0.12, w * 0.85, 0.6, 0.05, DARK, "screen"),
    ]


def fireplace(w, d, rgb):
    return [
        _box(0, 0.55, d / 2, w, 1.1, d, rgb, "brick"),
        _box(0, 0.33, d + 0.001, w * 0.5, 0.5, 0.02, DARK, "plain"),
        _box(0, 1.14, d / 2 + 0.03, w + 0.15, 0.08, d + 0.06, WHITE, "plain"),
    ]


def fridge(w, d, rgb):
    return [
        _box(0, 0.93, d / 2, w, 1.86, d, rgb, "plain"),
        _box(0, 1.25, d + 0.002, w, 0.015, 0.01, DARK, "plain"),
        _box(w / 2 - 0.08, 1.0, d + 0.02, 0.03, 0.4, 0.03, (0.7, 0.7, 0.72), "plain"),
    ]


def counter(w, d, rgb):
    return [
        _box(0, 0.43, d / 2, w, 0.86, d, rgb, "wood" if rgb == WOOD else "plain"),
        _box(0, 0.88, d / 2, w + 0.02, 0.04, d + 0.02, (0.25, 0.25, 0.27), "tiles"),
    ]


def stove(w, d, rgb):
    parts = [_box(0, 0.45, d / 2, w, 0.9, d, rgb, "plain"), _box(0, 0.905, d / 2, w, 0.01, d, DARK, "plain")]
    for du in (-0.15, 0.15):
        for dv in (-0.12, 0.12):
            parts.append(_box(du, 0.915, d / 2 + dv, 0.14, 0.01, 0.14, (0.3, 0.3, 0.3), "plain", "cylinder"))
    return parts


def sink(w, d, rgb):
    return [
        _box(0, 0.4, d / 2, w, 0.8, d, rgb, "wood" if rgb == WOOD else "plain"),
        _box(0, 0.83, d / 2, w * 0.7, 0.06, d * 0.7, WHITE, "plain", "cylinder"),
        _box(0, 1.45, 0.02, w * 0.8, 0.7, 0.03, (0.75, 0.85, 0.9), "screen"),
    ]


def toilet(w, d, rgb):
    return [
        _box(0, 0.2, d * 0.6, w * 0.85, 0.4, d * 0.75, rgb, "plain", "cylinder"),
        _box(0, 0.55, 0.1, w, 0.4, 0.18, rgb, "plain"),
    ]


def bathtub(w, d, rgb):
    return [
        _box(0, 0.28, d / 2, w, 0.56, d, rgb, "plain"),
        _box(0, 0.5, d / 2, w - 0.16, 0.1, d - 0.16, (0.7, 0.8, 0.85), "plain"),
    ]


def bookshelf(w, d, rgb):
    mat = "wood" if rgb == WOOD else "plain"
    parts = [_box(0, 0.95, 0.02, w, 1.9, 0.04, rgb, mat)]
    parts += [_box(s * (w / 2 - 0.02), 0.95, d / 2, 0.04, 1.9, d, rgb, mat) for s in (-1, 1)]
    book_colors = [COLORS["red"], COLORS["blue"], COLORS["yellow"], COLORS["green"], COLORS["white"]]
    for i, y in enumerate((0.02, 0.5, 0.98, 1.46, 1.88)):
        parts.append(_box(0, y, d / 2, w, 0.03, d, rgb, mat))
        if y < 1.8:
            parts.append(_box(0, y + 0.17, d / 2, w - 0.12, 0.3, d - 0.08, book_colors[i % 5], "stripes"))
    return parts


def cabinet(w, d, rgb):
    return [
        _box(0, 0.45, d / 2, w, 0.9, d, rgb, "wood" if rgb == WOOD else "plain"),
        _box(0, 0.45, d + 0.003, 0.01, 0.8, 0.01, DARK, "plain"),
    ]


def wardrobe(w, d, rgb):
    return [
        _box(0, 1.0, d / 2, w, 2.0, d, rgb, "wood" if rgb == WOOD else "plain"),
        _box(0, 1.0, d + 0.003, 0.015, 1.85, 0.01, DARK, "plain"),
    ]


def nightstand(w, d, rgb):
    return [_box(0, 0.28, d / 2, w, 0.56, d, rgb, "wood" if rgb == WOOD else "plain")]


def rug(w, d, rgb):
    return [_box(0, 0.006, d / 2, w, 0.012, d, rgb, "carpet")]


def painting(w, d, rgb):
    return [
        _box(0, 1.55, 0.015, w + 0.08, 0.08 + d, 0.03, DARK, "plain"),
        _box(0, 1.55, 0.032, w, d, 0.01, rgb, "dots"),
    ]


def window(w, d, rgb):
    return [
        _box(0, 1.55, 0.012, w + 0.1, 1.3, 0.024, WHITE, "plain"),
        _box(0, 1.55, 0.026, w, 1.2, 0.01, rgb, "screen"),
    ]


@dataclass
class ItemSpec:
    """How a category is sized, coloured, placed ("wall", "center") and built."""

    build: Callable
    width: tuple[float, float]
    depth: tuple[float, float]
    colors: tuple[str, ...]
    placement: str = "wall"
    collider: bool = True
    named_color: bool = True  # whether instructions say the colour ("red sofa" vs "fireplace")
    clearance: float = 0.0  # extra free space wanted in front of the item (v beyond d)


ITEMS: dict[str, ItemSpec] = {
    "sofa": ItemSpec(sofa, (1.6, 2.2), (0.8, 0.95), ("red", "blue", "green", "grey", "brown", "yellow"), clearance=0.5),
    "armchair": ItemSpec(sofa, (0.85, 1.0), (0.8, 0.9), ("red", "blue", "green", "grey", "brown", "orange"), clearance=0.4),
    "bed": ItemSpec(bed, (1.4, 1.8), (1.9, 2.1), ("blue", "red", "green", "grey", "white", "yellow", "purple"), clearance=0.5),
    "table": ItemSpec(table, (1.2, 1.6), (0.8, 0.9), ("wooden", "white", "black"), placement="center"),
    "coffee table": ItemSpec(coffee_table, (0.9, 1.2), (0.5, 0.6), ("wooden", "black", "white"), placement="center"),
    "desk": ItemSpec(desk, (1.1, 1.5), (0.6, 0.7), ("wooden", "white", "black"), clearance=0.6),
    "plant": ItemSpec(plant, (0.5, 0.6), (0.5, 0.6), ("green",)),
    "tall plant": ItemSpec(lambda w, d, rgb: plant(w, d, rgb, tall=True), (0.5, 0.6), (0.5, 0.6), ("green",)),
    "lamp": ItemSpec(lamp, (0.4, 0.45), (0.4, 0.45), ("white", "yellow", "black", "red", "orange")),
    "TV": ItemSpec(tv, (1.2, 1.6), (0.4, 0.45), ("black", "wooden", "white"), named_color=False, clearance=0.6),
    "fireplace": ItemSpec(fireplace, (1.3, 1.6), (0.4, 0.5), ("brown", "grey", "white", "red"), named_color=False),
    "fridge": ItemSpec(fridge, (0.7, 0.8), (0.65, 0.7), ("white", "grey", "black", "red"), clearance=0.6),
    "counter": ItemSpec(counter, (1.6, 2.4), (0.6, 0.62), ("white", "wooden", "grey", "blue"), clearance=0.6),
    "stove": ItemSpec(stove, (0.6, 0.62), (0.6, 0.62), ("white", "black", "grey"), named_color=False, clearance=0.6),
    "sink": ItemSpec(sink, (0.55, 0.7), (0.45, 0.5), ("white", "wooden", "grey"), named_color=False, clearance=0.5),
    "toilet": ItemSpec(toilet, (0.42, 0.45), (0.65, 0.7), ("white",), named_color=False, clearance=0.4),
    "bathtub": ItemSpec(bathtub, (1.5, 1.7), (0.7, 0.75), ("white",), named_color=False),
    "bookshelf": ItemSpec(bookshelf, (0.8, 1.2), (0.32, 0.38), ("wooden", "white", "black"), clearance=0.4),
    "cabinet": ItemSpec(cabinet, (0.8, 1.2), (0.42, 0.48), ("wooden", "white", "blue", "grey", "green"), clearance=0.4),
    "wardrobe": ItemSpec(wardrobe, (1.0, 1.5), (0.58, 0.62), ("wooden", "white", "grey"), clearance=0.6),
    "nightstand": ItemSpec(nightstand, (0.42, 0.48), (0.38, 0.42), ("wooden", "white", "black"), named_color=False),
    "rug": ItemSpec(rug, (1.4, 2.2), (1.0, 1.6), ("red", "blue", "green", "grey", "purple", "orange"), placement="center", collider=False),
    "painting": ItemSpec(painting, (0.6, 1.0), (0.5, 0.8), ("blue", "red", "yellow", "green", "orange"), collider=False),
    "window": ItemSpec(window, (1.0, 1.6), (0.03, 0.03), ("white",), collider=False, named_color=False),
}


def place(local: list[LocalPrim], side: str, rect: tuple[float, float, float, float], anchor: float, v0: float) -> list[Prim]:
    """Map local prims to world prims for an item against wall `side` of room interior `rect`.

    side: "z0" (wall at z = z0, facing +z), "z1", "x0", "x1"; anchor: the along-wall world coordinate
    of u = 0; v0: offset of v = 0 from the wall (0 for wall items).
    """
    x0, z0, x1, z1 = rect
    out = []
    for p in local:
        v = p.v + v0
        if side == "z0":
            cx, cz, sx, sz = anchor + p.u, z0 + v, p.su, p.sv
        elif side == "z1":
            cx, cz, sx, sz = anchor - p.u, z1 - v, p.su, p.sv
        elif side == "x0":
            cx, cz, sx, sz = x0 + v, anchor - p.u, p.sv, p.su
        elif side == "x1":
            cx, cz, sx, sz = x1 - v, anchor + p.u, p.sv, p.su
        else:
            raise ValueError(f"unknown wall side {side!r}; expected z0, z1, x0 or x1")
        out.append(Prim(p.kind, (cx, p.y, cz), (sx, p.sy, sz), p.rgb, p.material))
    return out


def local_footprint(side: str, rect, anchor: float, v0: float, w: float, d: float, front: float = 0.0):
    """World footprint (x0, z0, x1, z1) of local u in [-w/2, w/2], v in [v0, v0 + d + front]."""
    x0, z0, x1, z1 = rect
    a, b = anchor - w / 2, anchor + w / 2
    v1 = v0 + d + front
    if side == "z0":
        return (a, z0 + v0, b, z0 + v1)
    if side == "z1":
        return (a, z1 - v1, b, z1 - v0)
    if side == "x0":
        return (x0 + v0, a, x0 + v1, b)
    return (x1 - v1, a, x1 - v0, b)
