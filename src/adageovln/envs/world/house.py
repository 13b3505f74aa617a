"""The data model of a procedural house: rooms, walls, doorways and objects, as plain dataclasses.

Coordinates are Habitat's: Y up, metres; the floor is the plane y = 0 (flat floors only), the house
footprint is the rectangle [0, width] x [0, depth] in (x, z). A `Prim` is one renderable solid;
`footprint` rectangles are (x0, z0, x1, z1) in the floor plane.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from adageovln.config import config_from_dict

ROOM_TYPES = ("bedroom", "kitchen", "living room", "bathroom", "hallway", "office", "dining room")


@dataclass
class Prim:
    """One solid: kind in {"box", "cylinder", "cone", "sphere"}; `center` and `size` (full extents
    x, y, z) in metres; `rgb` in [0, 1]; `material` a texture name from `textures.MATERIALS`."""

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    rgb: tuple[float, float, float]
    material: str = "plain"


@dataclass
class Room:
    index: int
    type: str
    rect: tuple[float, float, float, float]
    floor_material: str
    floor_rgb: tuple[float, float, float]
    wall_material: str
    wall_rgb: tuple[float, float, float]

    @property
    def center(self) -> tuple[float, float]:
        x0, z0, x1, z1 = self.rect
        return ((x0 + x1) / 2.0, (z0 + z1) / 2.0)

    @property
    def area(self) -> float:
        x0, z0, x1, z1 = self.rect
        return (x1 - x0) * (z1 - z0)


@dataclass
class Doorway:
    """A gap of `width` in the wall on line `axis` = const ("x": the wall is the line x = const).
    `center` is the gap centre (x, z); `rooms` the two rooms it joins."""

    rooms: tuple[int, int]
    axis: str
    center: tuple[float, float]
    width: float


@dataclass
class WorldObject:
    """A furnishing or landmark. `collider` objects block the agent within `footprint`."""

    category: str
    color: str
    room: int
    footprint: tuple[float, float, float, float]
    prims: list[Prim]
    collider: bool = True

    @property
    def center(self) -> tuple[float, float]:
        x0, z0, x1, z1 = self.footprint
        return ((x0 + x1) / 2.0, (z0 + z1) / 2.0)

    def phrase(self) -> str:
        """The noun phrase an instruction uses, e.g. "red sofa", "fireplace"."""
        return f"{self.color} {self.category}" if self.color else self.category


@dataclass
class House:
    """A whole flat. `walls` are wall solids (their footprints block the agent); `name` is the scene id."""

    name: str
    width: float
    depth: float
    wall_height: float
    rooms: list[Room]
    doorways: list[Doorway]
    walls: list[Prim]
    objects: list[WorldObject]
    generator_version: int = 1
    ceiling_rgb: tuple[float, float, float] = (0.93, 0.93, 0.9)

    def room_at(self, x: float, z: float) -> int:
        """Index of the room containing (x, z), or -1 outside every room."""
        for room in self.rooms:
            x0, z0, x1, z1 = room.rect
            if x0 <= x <= x1 and z0 <= z <= z1:
                return room.index
        return -1

    def obstacle_footprints(self) -> list[tuple[float, float, float, float]]:
        """Footprints of everything that blocks the agent: walls and collider objects."""
        rects = [_prim_footprint(p) for p in self.walls if p.center[1] - p.size[1] / 2.0 < 1.0]
        rects += [o.footprint for o in self.objects if o.collider]
        return rects

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, where: str | None = None) -> House:
        """Strict and typed (`adageovln.config.config_from_dict`); `where` names the source in errors."""
        name = data.get("name", "?") if isinstance(data, dict) else "?"
        return config_from_dict(cls, data, where or f"house {name!r}")

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> House:
        try:
            return cls.from_dict(json.loads(Path(path).read_text()), str(path))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc}); expected a house description") from exc


def _prim_footprint(p: Prim) -> tuple[float, float, float, float]:
    return (p.center[0] - p.size[0] / 2.0, p.center[2] - p.size[2] / 2.0, p.center[0] + p.size[0] / 2.0, p.center[2] + p.size[2] / 2.0)
