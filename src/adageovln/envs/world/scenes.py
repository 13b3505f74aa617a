"""Scene ids -> houses and navigation grids (cached per process).

A scene id of the built-in world names a generated house ("world/train_0007_s0"). With a
`scenes_dir` (what `adageovln world build` writes), the saved house description is loaded instead
of regenerating it, so datasets stay valid even if the generator changes.
"""

from __future__ import annotations

from pathlib import Path

from adageovln.envs.world.generator import HouseGenConfig, generate_house, parse_house_name
from adageovln.envs.world.house import House
from adageovln.envs.world.navgrid import NavGrid


def scene_file(scenes_dir: str | Path, scene_id: str) -> Path:
    return Path(scenes_dir) / (scene_id.split("/")[-1].split(".")[0] + ".json")


class SceneStore:
    """Loads or generates houses and builds their NavGrid for a given agent radius (LRU-free cache)."""

    def __init__(self, scenes_dir: str | Path | None = None, house_config: HouseGenConfig | None = None,
                 resolution: float = 0.1, max_houses: int = 32):
        self.scenes_dir = Path(scenes_dir) if scenes_dir is not None else None
        self.house_config = house_config
        self.resolution = resolution
        self.max_houses = max_houses
        self._houses: dict[str, House] = {}
        self._grids: dict[tuple[str, float], NavGrid] = {}

    def house(self, scene_id: str) -> House:
        if scene_id not in self._houses:
            if len(self._houses) >= self.max_houses:
                old = next(iter(self._houses))
                del self._houses[old]
                self._grids = {k: v for k, v in self._grids.items() if k[0] != old}
            path = scene_file(self.scenes_dir, scene_id) if self.scenes_dir is not None else None
            if path is not None and path.exists():
                house = House.load(path)
            else:
                group, index, seed = parse_house_name(scene_id)
                house = generate_house(group, index, seed, self.house_config)
            self._houses[scene_id] = house
        return self._houses[scene_id]

    def grid(self, scene_id: str, radius: float) -> NavGrid:
        key = (scene_id, round(radius, 6))
        if key not in self._grids:
            house = self.house(scene_id)
            self._grids[key] = NavGrid(house.obstacle_footprints(), (0.0, 0.0, house.width, house.depth),
                                       radius=radius, resolution=self.resolution)
        return self._grids[key]
