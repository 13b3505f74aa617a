"""Procedural grey-level textures; surfaces multiply them by their colour.

Every texture is a deterministic function of its name (fixed seeds), uint8 [S, S] with S = 256,
tiling seamlessly where the pattern allows. `TEXTURE_SCALE[m]` is the metres one tile covers.
"""

from __future__ import annotations

import numpy as np

SIZE = 256


def _smooth_noise(rng: np.random.Generator, cells: int) -> np.ndarray:
    """Tileable value noise in [0, 1], float64 [SIZE, SIZE]."""
    grid = rng.random((cells, cells))
    t = np.arange(SIZE) * cells / SIZE
    i0 = np.floor(t).astype(int)
    f = t - i0
    f = f * f * (3 - 2 * f)
    i1 = (i0 + 1) % cells
    rows = grid[i0][:, i0] * (1 - f)[None, :] + grid[i0][:, i1] * f[None, :]
    rows1 = grid[i1][:, i0] * (1 - f)[None, :] + grid[i1][:, i1] * f[None, :]
    return rows * (1 - f)[:, None] + rows1 * f[:, None]


def _fbm(rng: np.random.Generator, octaves=(4, 8, 16, 32)) -> np.ndarray:
    total = sum(_smooth_noise(rng, c) / (i + 1) for i, c in enumerate(octaves))
    return total / sum(1 / (i + 1) for i in range(len(octaves)))


def _plain(rng):
    return 0.93 + 0.07 * _fbm(rng)


def _plaster(rng):
    return 0.86 + 0.14 * _fbm(rng, (8, 16, 64))


def _ceiling(rng):
    return 0.95 + 0.05 * _fbm(rng, (16, 64))


def _wood_floor(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    plank = y // 32
    offsets = rng.integers(0, SIZE, size=SIZE // 32)
    shade = 0.7 + 0.3 * rng.random(SIZE // 32)
    grain = 0.5 + 0.5 * np.sin((x + offsets[plank]) * 0.09 + 6.0 * _smooth_noise(rng, 8))
    img = shade[plank] * (0.82 + 0.18 * grain)
    img[(y % 32) < 2] *= 0.55  # seams between planks
    seam_x = (x + offsets[plank]) % SIZE
    img[seam_x < 2] *= 0.6  # plank ends
    return img


def _wood(rng):
    y, _x = np.mgrid[0:SIZE, 0:SIZE]
    rings = 0.5 + 0.5 * np.sin(y * 0.18 + 9.0 * _smooth_noise(rng, 4))
    return 0.72 + 0.2 * rings + 0.08 * _fbm(rng, (16, 64))


def _tiles(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    tile = (y // 64) * 4 + (x // 64)
    shade = 0.85 + 0.15 * rng.random(16)
    img = shade[tile] * (0.95 + 0.05 * _fbm(rng, (32, 64)))
    grout = ((y % 64) < 3) | ((x % 64) < 3)
    img[grout] = 0.45
    return img


def _checker(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    img = np.where(((y // 64) + (x // 64)) % 2 == 0, 0.95, 0.42)
    return img * (0.94 + 0.06 * _fbm(rng, (32, 64)))


def _carpet(rng):
    return 0.78 + 0.12 * rng.random((SIZE, SIZE)) + 0.1 * _fbm(rng, (16, 32))


def _stripes(rng):
    x = np.arange(SIZE)[None, :].repeat(SIZE, 0)
    img = np.where((x // 16) % 2 == 0, 0.97, 0.8)
    return img * (0.95 + 0.05 * _fbm(rng, (8, 32)))


def _dots(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    d = np.hypot((x % 32) - 16, (y % 32) - 16 + 0.0)
    return np.where(d < 5, 0.7, 0.96) * (0.96 + 0.04 * _fbm(rng, (8, 32)))


def _brick(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    row = y // 32
    shifted = x + (row % 2) * 32
    brick = row * 8 + (shifted // 64) % 4
    shade = 0.7 + 0.3 * rng.random(8 * 8 + 8)
    img = shade[brick] * (0.9 + 0.1 * _fbm(rng, (32, 64)))
    mortar = ((y % 32) < 3) | ((shifted % 64) < 3)
    img[mortar] = 0.92
    return img


def _fabric(rng):
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    weave = 0.5 + 0.25 * (np.sin(x * 1.6) + np.sin(y * 1.6))
    return 0.8 + 0.12 * weave + 0.08 * _fbm(rng, (16, 32))


def _screen(rng):
    y = np.arange(SIZE)[:, None].repeat(SIZE, 1)
    return 0.25 + 0.5 * (1.0 - y / SIZE) ** 2


MATERIALS = {
    "plain": _plain,
    "plaster": _plaster,
    "ceiling": _ceiling,
    "wood_floor": _wood_floor,
    "wood": _wood,
    "tiles": _tiles,
    "checker": _checker,
    "carpet": _carpet,
    "stripes": _stripes,
    "dots": _dots,
    "brick": _brick,
    "fabric": _fabric,
    "screen": _screen,
}
MATERIAL_INDEX = {name: i for i, name in enumerate(MATERIALS)}

# metres covered by one texture tile
TEXTURE_SCALE = {
    "plain": 2.0, "plaster": 2.5, "ceiling": 3.0, "wood_floor": 2.0, "wood": 1.0, "tiles": 1.2,
    "checker": 1.2, "carpet": 1.0, "stripes": 1.5, "dots": 1.0, "brick": 1.6, "fabric": 0.6, "screen": 1.0,
}


def texture_stack() -> np.ndarray:
    """All textures, uint8 [len(MATERIALS), SIZE, SIZE], in `MATERIAL_INDEX` order."""
    out = np.empty((len(MATERIALS), SIZE, SIZE), dtype=np.uint8)
    for i, (name, fn) in enumerate(MATERIALS.items()):
        rng = np.random.default_rng(1000 + i)
        out[i] = np.clip(fn(rng) * 255.0, 0, 255).astype(np.uint8)
    return out
