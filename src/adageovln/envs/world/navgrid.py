"""Navigable space of a house for a disc-shaped agent: occupancy grid, exact collision tests,
cached geodesic distance fields, shortest paths and the MOVE_FORWARD dynamics.

A point is navigable when it lies inside the house and at least `radius` from every obstacle
footprint (walls, collider furniture) -- an exact test in the plane, used by the dynamics. The grid
(cell size `resolution`) marks a cell free when its centre is navigable; geodesics are Dijkstra
distances on the grid with a 32-neighbourhood (moves up to (3, 2) cells whose swept cells are all
free), whose worst-case excess over the euclidean length is about 1%. Where a passage the agent
walks through holds no chain of free cells, bridge edges join the grid's components
(`_component_bridges`, `_throat_bridges`). Unreachable -> inf.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections import OrderedDict

import numpy as np

_OFFSETS = [(0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1),
            (1, 3), (3, 1), (1, -3), (3, -1), (2, 3), (3, 2), (2, -3), (3, -2)]  # (dz, dx); undirected


BRIDGE_LENGTH = 0.6  # m: the longest straight segment that joins two grid components (`_component_bridges`)
ENTRY_REACH = 1.0  # m: how far a position off the grid's cells looks for a cell in clear view (`_entry_cell`)


def _polyline_length(points) -> float:
    """Length (m, in the plane) of the polyline through world points float [3]."""
    return float(sum(math.hypot(*(q - p)[[0, 2]]) for p, q in itertools.pairwise(points)))


@functools.cache
def _swept_cells(dz: int, dx: int) -> list[tuple[int, int]]:
    cells = set()
    for t in np.linspace(0.0, 1.0, 64):
        cells.add((int(math.floor(t * dz + 0.5)), int(math.floor(t * dx + 0.5))))
    return sorted(cells)


class NavGrid:
    """Navigation geometry of one house for one agent radius.

    obstacles: float64 [N, 4] footprints (x0, z0, x1, z1); bounds (x0, z0, x1, z1) of the house;
    positions are world [x, y, z] (y ignored, the floor is flat at `floor_y`).
    """

    def __init__(self, obstacles, bounds, radius: float = 0.1, resolution: float = 0.05, floor_y: float = 0.0,
                 cache_size: int = 64):
        if radius < 0 or resolution <= 0:
            raise ValueError(f"NavGrid: radius must be >= 0 and resolution > 0, got {radius}, {resolution}")
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
        self.bounds = tuple(float(b) for b in bounds)
        self.radius = float(radius)
        self.resolution = float(resolution)
        self.floor_y = float(floor_y)
        bx0, bz0, bx1, bz1 = self.bounds
        self.nx = int(math.ceil((bx1 - bx0) / resolution))
        self.nz = int(math.ceil((bz1 - bz0) / resolution))
        xs = bx0 + (np.arange(self.nx) + 0.5) * resolution
        zs = bz0 + (np.arange(self.nz) + 0.5) * resolution
        gx, gz = np.meshgrid(xs, zs)
        self.free = self._navigable_xz(gx.ravel(), gz.ravel()).reshape(self.nz, self.nx)
        self._fields: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cache_size = cache_size
        self._graph = None
        self._node = None

    # ----------------------------------------------------------------- point tests
    def _navigable_xz(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        bx0, bz0, bx1, bz1 = self.bounds
        ok = (x >= bx0 + self.radius) & (x <= bx1 - self.radius) & (z >= bz0 + self.radius) & (z <= bz1 - self.radius)
        o = self.obstacles
        if x.size and x.size < 4096:  # keep only obstacles near the queried points
            r = self.radius
            near = ((o[:, 0] <= x.max() + r) & (o[:, 2] >= x.min() - r) & (o[:, 1] <= z.max() + r) & (o[:, 3] >= z.min() - r))
            o = o[near]
        for start in range(0, len(o), 64):
            ob = o[start:start + 64]
            dx = np.maximum(np.maximum(ob[:, 0, None] - x[None], 0.0), x[None] - ob[:, 2, None])
            dz = np.maximum(np.maximum(ob[:, 1, None] - z[None], 0.0), z[None] - ob[:, 3, None])
            ok &= ((dx * dx + dz * dz) >= self.radius * self.radius).all(axis=0)
        return ok

    def is_navigable(self, position) -> bool:
        """Whether the agent (a disc of `radius`) fits at world position [x, y, z]."""
        p = np.asarray(position, dtype=np.float64)
        return bool(self._navigable_xz(p[0:1], p[2:3])[0])

    def clearance(self, position) -> float:
        """Distance (m) from [x, y, z] to the nearest obstacle footprint or house boundary."""
        p = np.asarray(position, dtype=np.float64)
        o = self.obstacles
        dx = np.maximum(np.maximum(o[:, 0] - p[0], 0.0), p[0] - o[:, 2])
        dz = np.maximum(np.maximum(o[:, 1] - p[2], 0.0), p[2] - o[:, 3])
        bx0, bz0, bx1, bz1 = self.bounds
        wall = min(p[0] - bx0, bx1 - p[0], p[2] - bz0, bz1 - p[2])
        return float(min(np.sqrt(dx * dx + dz * dz).min(initial=np.inf), wall))

    def cell_of(self, position) -> tuple[int, int]:
        """(row, col) = (z index, x index) of the cell containing [x, y, z] (clipped to the grid)."""
        row, col = self._cells_of(np.asarray(position, dtype=np.float64).reshape(1, 3))
        return int(row[0]), int(col[0])

    def _cells_of(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`cell_of` for float [K, 3] positions -> (row int64 [K], col int64 [K])."""
        col = np.clip((p[:, 0] - self.bounds[0]) // self.resolution, 0, self.nx - 1).astype(np.int64)
        row = np.clip((p[:, 2] - self.bounds[1]) // self.resolution, 0, self.nz - 1).astype(np.int64)
        return row, col

    def cell_center(self, row: int, col: int) -> np.ndarray:
        return np.array([self.bounds[0] + (col + 0.5) * self.resolution, self.floor_y,
                         self.bounds[1] + (row + 0.5) * self.resolution])

    def free_cells(self) -> np.ndarray:
        """int64 [M, 2] (row, col) of all free cells."""
        return np.argwhere(self.free)

    def segment_clear(self, a, b, step: float | None = None) -> bool:
        """Whether every point of the segment a -> b (world [x, y, z]) is navigable (sampled)."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        step = step or self.resolution / 2.0
        n = max(2, int(math.ceil(np.linalg.norm((b - a)[[0, 2]]) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)
        return bool(self._navigable_xz(a[0] + t * (b[0] - a[0]), a[2] + t * (b[2] - a[2])).all())

    # ----------------------------------------------------------------- geodesics
    def _build_graph(self):
        import scipy.sparse as sp

        free = self.free
        nz, nx = free.shape
        node = -np.ones((nz, nx), dtype=np.int64)
        flat = np.flatnonzero(free)
        node.flat[flat] = np.arange(len(flat))
        rows, cols, weights = [], [], []
        self._move_ok = {}
        for dz, dx in _OFFSETS:
            ok = np.zeros_like(free)
            z0, z1 = max(0, -dz), nz - max(0, dz)
            x0, x1 = max(0, -dx), nx - max(0, dx)
            if z1 <= z0 or x1 <= x0:
                continue
            valid = np.ones((z1 - z0, x1 - x0), dtype=bool)
            for cz, cx in _swept_cells(dz, dx):
                valid &= free[z0 + cz:z1 + cz, x0 + cx:x1 + cx]
            ok[z0:z1, x0:x1] = valid
            self._move_ok[(dz, dx)] = ok
            zz, xx = np.nonzero(ok)
            rows.append(node[zz, xx])
            cols.append(node[zz + dz, xx + dx])
            weights.append(np.full(len(zz), math.hypot(dz, dx) * self.resolution))
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        w = np.concatenate(weights)
        n = len(flat) + 1  # the last node is the virtual source of `distance_field`
        local = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(n, n))
        self._node = node
        self._bridges = {}
        straight = [(cell, other, []) for cell, other in self._component_bridges(local[:-1, :-1])]
        local = self._add_bridges(local, straight)
        self._graph = self._add_bridges(local, self._throat_bridges(local[:-1, :-1]))

    def _add_bridges(self, graph, bridges):
        """`graph` (sparse [n, n]) plus an undirected edge per bridge (cell, other cell, points walked
        between their centres: float [3] each), weighted by the polyline's length; the bridges are
        kept in `_bridges` for `shortest_path`."""
        import scipy.sparse as sp

        if not bridges:
            return graph
        a = np.array([self._node[cell] for cell, _, _ in bridges])
        b = np.array([self._node[other] for _, other, _ in bridges])
        w = np.array([_polyline_length([self.cell_center(*cell), *via, self.cell_center(*other)]) if via
                      else math.hypot(cell[0] - other[0], cell[1] - other[1]) * self.resolution
                      for cell, other, via in bridges])
        for cell, other, via in bridges:
            self._bridges.setdefault(cell, []).append((other, via))
            self._bridges.setdefault(other, []).append((cell, via[::-1]))
        return graph + sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([a, b]), np.concatenate([b, a]))),
                                     shape=graph.shape)

    def _component_bridges(self, graph) -> list[tuple[tuple[int, int], tuple[int, int]]]:
        """Edges joining the grid's connected components where the dynamics join them.

        A passage narrower than a cell (its cell centres blocked, points in it navigable) splits
        the grid while the agent still walks through it. From every boundary cell of each
        component but the largest, the nearest cell of another component within
        `BRIDGE_LENGTH` whose centre it sees along a clear straight segment becomes a neighbour
        (cells (row, col), pairs as found).
        """
        from scipy.sparse.csgraph import connected_components

        count, labels = connected_components(graph, directed=False)
        if count < 2:
            return []
        label = -np.ones(self.free.shape, dtype=np.int64)
        label[self.free] = labels
        largest = int(np.argmax(np.bincount(labels)))
        blocked = np.pad(~self.free, 1, constant_values=True)
        near_blocked = np.zeros_like(self.free)
        for dz in (0, 1, 2):
            for dx in (0, 1, 2):
                near_blocked |= blocked[dz:dz + self.nz, dx:dx + self.nx]
        k = int(math.ceil(BRIDGE_LENGTH / self.resolution))
        bridges = []
        for row, col in np.argwhere(self.free & near_blocked & (label != largest)):
            r0, c0 = max(row - k, 0), max(col - k, 0)
            window = label[r0:row + k + 1, c0:col + k + 1]
            rows, cols = np.nonzero((window >= 0) & (window != label[row, col]))
            rows, cols = rows + r0, cols + c0
            length = np.hypot(rows - row, cols - col) * self.resolution
            keep = length <= BRIDGE_LENGTH
            rows, cols, length = rows[keep], cols[keep], length[keep]
            i = self._first_in_view(self.cell_center(row, col)[[0, 2]], rows, cols, length)
            if i is not None:
                bridges.append(((int(row), int(col)), (int(rows[i]), int(cols[i]))))
        return bridges

    def _throat_bridges(self, graph) -> list[tuple[tuple[int, int], tuple[int, int], list[np.ndarray]]]:
        """Bridges through the throats of gaps that the grid's components do not cross.

        Between a wall's end and a long obstacle face, a gap a little wider than the agent leaves
        a band of navigable centres that can lie between two rows of cell centres, with every cell
        centre beyond the band blocked by the face: no straight segment between cell centres
        crosses it (`_component_bridges` finds none), while the agent slides along the face
        through it. A throat is the point of largest clearance between two footprints (or one and
        the house's edge) whose gap leaves a band under two cells wide; the agent crosses it along
        the line through that point perpendicular to the gap. Each component that sees a point of
        that line (reached from the throat along it, within BRIDGE_LENGTH / 2) along a clear
        straight segment is joined to the others through those points: (cell, other cell,
        [entry point, exit point] as float [3]).
        """
        from scipy.sparse.csgraph import connected_components

        count, labels = connected_components(graph, directed=False)
        if count < 2:
            return []
        label = -np.ones(self.free.shape, dtype=np.int64)
        label[self.free] = labels
        bridges = []
        for throat, axis in self._throats():
            rows, cols, _ = self._cells_in_reach(throat, self.free, BRIDGE_LENGTH)
            if len(np.unique(label[rows, cols])) < 2:
                continue
            ports = self._axis_points(throat, axis)
            best: dict[int, tuple[float, tuple[int, int], np.ndarray]] = {}
            for port in ports:
                along = float(np.linalg.norm((port - throat)[[0, 2]]))
                for comp in np.unique(label[rows, cols]):
                    mine = label[rows, cols] == comp
                    leg = np.hypot(self.bounds[0] + (cols[mine] + 0.5) * self.resolution - port[0],
                                   self.bounds[1] + (rows[mine] + 0.5) * self.resolution - port[2])
                    i = self._first_in_view(port[[0, 2]], rows[mine], cols[mine], leg)
                    if i is not None and along + leg[i] < best.get(int(comp), (math.inf,))[0]:
                        best[int(comp)] = (along + float(leg[i]), (int(rows[mine][i]), int(cols[mine][i])), port)
            joined = sorted(best.values(), key=lambda entry: entry[0])
            for (_, cell, port), (_, other, exit_port) in itertools.combinations(joined, 2):
                bridges.append((cell, other, [port, exit_port]))
        return bridges

    def _throats(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(throat float [3], unit crossing direction float [3]) for each pair of footprints, the
        house's edges counted as footprints outside its bounds, whose gap d leaves a band of
        navigable centres narrower than two cells (2 radius <= d < 2 radius + 2 resolution) and
        whose point of largest clearance between them (the throat) is navigable."""
        bx0, bz0, bx1, bz1 = self.bounds
        edges = [(bx0 - 1.0, bz0 - 1.0, bx0, bz1 + 1.0), (bx1, bz0 - 1.0, bx1 + 1.0, bz1 + 1.0),
                 (bx0 - 1.0, bz0 - 1.0, bx1 + 1.0, bz0), (bx0 - 1.0, bz1, bx1 + 1.0, bz1 + 1.0)]
        o = np.concatenate([self.obstacles, np.array(edges)])
        a, b = np.triu_indices(len(o), k=1)
        gap_x = np.maximum(o[b, 0] - o[a, 2], o[a, 0] - o[b, 2])  # > 0: apart along x, by that much
        gap_z = np.maximum(o[b, 1] - o[a, 3], o[a, 1] - o[b, 3])
        gx = np.where(o[b, 0] > o[a, 2], 1.0, -1.0) * np.maximum(gap_x, 0.0)  # from footprint a towards b
        gz = np.where(o[b, 1] > o[a, 3], 1.0, -1.0) * np.maximum(gap_z, 0.0)
        d = np.hypot(gx, gz)
        keep = (d > 0.0) & (d >= 2 * self.radius) & (d < 2 * self.radius + 2 * self.resolution)
        out = []
        for i, j, dx, dz, length in zip(a[keep], b[keep], gx[keep], gz[keep], d[keep], strict=True):
            lo, hi = np.maximum(o[i], o[j]), np.minimum(o[i], o[j])
            throat = np.array([(lo[0] + hi[2]) / 2.0, self.floor_y, (lo[1] + hi[3]) / 2.0])
            if self.is_navigable(throat):
                out.append((throat, np.array([-dz, 0.0, dx]) / length))
        return out

    def _axis_points(self, throat: np.ndarray, axis: np.ndarray) -> list[np.ndarray]:
        """Points float [3] of the line through `throat` along `axis`, half a cell apart, that the
        agent reaches from the throat along it (every sample between navigable), within
        BRIDGE_LENGTH / 2 on either side; the throat first."""
        step = self.resolution / 2.0
        points = [throat]
        for sign in (1.0, -1.0):
            for k in range(1, int(BRIDGE_LENGTH / 2 / step) + 1):
                q = throat + sign * k * step * axis
                if not self.segment_clear(q - sign * step * axis, q):
                    break
                points.append(q)
        return points

    def _first_in_view(self, origin: np.ndarray, rows: np.ndarray, cols: np.ndarray, key: np.ndarray) -> int | None:
        """Index of the cell (rows[i], cols[i]) with the smallest `key` whose centre `origin` (x, z)
        sees along a navigable straight segment (sampled at most half a cell apart); None if none."""
        if not len(rows):
            return None
        order = np.argsort(key, kind="stable")
        ends = np.stack([self.bounds[0] + (cols[order] + 0.5) * self.resolution,
                         self.bounds[1] + (rows[order] + 0.5) * self.resolution], axis=1)
        span = float(np.linalg.norm(ends - origin, axis=1).max())
        t = np.linspace(0.0, 1.0, max(2, int(math.ceil(span / (self.resolution / 2.0))) + 1))
        x = origin[0] + (ends[:, 0, None] - origin[0]) * t[None]
        z = origin[1] + (ends[:, 1, None] - origin[1]) * t[None]
        clear = self._navigable_xz(x.ravel(), z.ravel()).reshape(x.shape).all(axis=1)
        return int(order[int(np.argmax(clear))]) if clear.any() else None

    def _nearest_free_cell(self, position, max_cells: int = 10) -> tuple[int, int] | None:
        row, col = self.cell_of(position)
        p = np.asarray(position, dtype=np.float64)
        best, best_d = None, np.inf
        for r in range(max(0, row - max_cells), min(self.nz, row + max_cells + 1)):
            for c in range(max(0, col - max_cells), min(self.nx, col + max_cells + 1)):
                if self.free[r, c]:
                    d = np.hypot(*(self.cell_center(r, c) - p)[[0, 2]])
                    if d < best_d:
                        best, best_d = (r, c), d
            if best is not None and best_d < (abs(r - row) - 1) * self.resolution:
                break
        return best

    def distance_field(self, goal) -> np.ndarray:
        """float64 [nz, nx] geodesic distance (m) from every cell centre to world point `goal`
        (inf where unreachable or blocked). Cached per goal position (LRU).

        Dijkstra starts from a virtual source joined to the free cells around the goal by their
        euclidean distance to it, so the goal's offset from cell centres adds no error.
        """
        import scipy.sparse as sp
        from scipy.sparse.csgraph import dijkstra

        g = np.asarray(goal, dtype=np.float64)
        key = (round(float(g[0]), 6), round(float(g[2]), 6))
        if key in self._fields:
            self._fields.move_to_end(key)
            return self._fields[key]
        field = np.full((self.nz, self.nx), np.inf)
        seeds = self._goal_seeds(g)
        if seeds:
            if self._graph is None:
                self._build_graph()
            n = self._graph.shape[0] - 1
            cells, weights = zip(*seeds, strict=True)
            extra = sp.csr_matrix((np.asarray(weights), (np.full(len(cells), n), [self._node[c] for c in cells])),
                                  shape=self._graph.shape)
            dist = dijkstra(self._graph + extra, directed=True, indices=n)
            field[self.free] = dist[:n]
        self._fields[key] = field
        if len(self._fields) > self._cache_size:
            self._fields.popitem(last=False)
        return field

    def _goal_seeds(self, g: np.ndarray) -> list[tuple[tuple[int, int], float]]:
        """Free cells within two cells of the goal (or, failing that, the nearest free cell within
        0.5 m) with their euclidean distance to it."""
        row, col = self.cell_of(g)
        seeds = []
        for r in range(max(0, row - 2), min(self.nz, row + 3)):
            for c in range(max(0, col - 2), min(self.nx, col + 3)):
                if self.free[r, c]:
                    seeds.append(((r, c), float(np.hypot(*(self.cell_center(r, c) - g)[[0, 2]]))))
        if not seeds:
            cell = self._nearest_free_cell(g, max_cells=int(math.ceil(0.5 / self.resolution)))
            if cell is not None:
                seeds.append((cell, float(np.hypot(*(self.cell_center(*cell) - g)[[0, 2]]))))
        return seeds

    def geodesic_distance(self, start, goal) -> float:
        """Shortest navigable path length (m) from `start` to `goal` (world [x, y, z]); inf if unreachable."""
        return self.lookup(self.distance_field(goal), start)

    def lookup(self, field: np.ndarray, position) -> float:
        """Distance at a continuous position from a cell field: min over the 3x3 nearby free cells c
        of field[c] + |position - centre(c)|; where none of them is finite, through the best cell
        of `_entry_cell` (a clear straight segment away, within 1 m)."""
        x, z = float(position[0]), float(position[2])
        res, bx, bz = self.resolution, self.bounds[0], self.bounds[1]
        col = min(max(int((x - bx) // res), 0), self.nx - 1)
        row = min(max(int((z - bz) // res), 0), self.nz - 1)
        best = math.inf
        for r in range(max(row - 1, 0), min(row + 2, self.nz)):
            cz = bz + (r + 0.5) * res
            for c in range(max(col - 1, 0), min(col + 2, self.nx)):
                f = field[r, c]
                if f < math.inf:
                    best = min(best, f + math.hypot(bx + (c + 0.5) * res - x, cz - z))
        if best < math.inf:
            return float(best)
        return float(self.lookup_many(field, np.asarray(position, dtype=np.float64)[None])[0])

    def lookup_many(self, field: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """`lookup` for float [K, 3] positions -> float64 [K]."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        row, col = self._cells_of(p)
        best = np.full(len(p), np.inf)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r = np.clip(row + dr, 0, self.nz - 1)
                c = np.clip(col + dc, 0, self.nx - 1)
                cx = self.bounds[0] + (c + 0.5) * self.resolution
                cz = self.bounds[1] + (r + 0.5) * self.resolution
                best = np.minimum(best, field[r, c] + np.hypot(cx - p[:, 0], cz - p[:, 2]))
        for i in np.flatnonzero(~np.isfinite(best)):
            entry = self._entry_cell(field, p[i])
            if entry is not None:
                best[i] = entry[1]
        return best

    def _entry_cell(self, field: np.ndarray, position) -> tuple[tuple[int, int], float] | None:
        """The cell c within `ENTRY_REACH` minimising field[c] + |position - centre(c)| among those
        with a finite field whose centre the agent reaches from `position` in a clear straight line,
        with that value; None if there is none.

        A navigable position can lie off the grid's component of the goal: in a cell whose centre
        is blocked, next to a pocket that the grid joins to the rest only through a passage
        narrower than its cells (the dynamics, which test points exactly, still pass there).
        """
        p = np.asarray(position, dtype=np.float64)
        rows, cols, euclid = self._cells_in_reach(p, np.isfinite(field))
        values = field[rows, cols] + euclid
        i = self._first_in_view(p[[0, 2]], rows, cols, values)
        return None if i is None else ((int(rows[i]), int(cols[i])), float(values[i]))

    def _cells_in_reach(self, p: np.ndarray, mask: np.ndarray, reach: float = ENTRY_REACH
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, euclidean distance) of the cells where bool [nz, nx] `mask` holds whose
        centre lies within `reach` (m) of world point `p`."""
        row, col = self.cell_of(p)
        k = int(math.ceil(reach / self.resolution))
        r0, c0 = max(row - k, 0), max(col - k, 0)
        rows, cols = np.nonzero(mask[r0:row + k + 1, c0:col + k + 1])
        rows, cols = rows + r0, cols + c0
        euclid = np.hypot(self.bounds[0] + (cols + 0.5) * self.resolution - p[0],
                          self.bounds[1] + (rows + 0.5) * self.resolution - p[2])
        near = euclid <= reach
        return rows[near], cols[near], euclid[near]

    def on_grid(self, positions: np.ndarray) -> np.ndarray:
        """bool [K] for float [K, 3] positions: whether the grid reaches the position, i.e. whether
        `lookup` can read a distance there: a free cell in its 3x3 window, or a free cell within
        `ENTRY_REACH` whose centre it sees in a clear straight line (the `_entry_cell` rule)."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        row, col = self._cells_of(p)
        ok = np.zeros(len(p), dtype=bool)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                ok |= self.free[np.clip(row + dr, 0, self.nz - 1), np.clip(col + dc, 0, self.nx - 1)]
        for i in np.flatnonzero(~ok):
            rows, cols, euclid = self._cells_in_reach(p[i], self.free)
            ok[i] = self._first_in_view(p[i, [0, 2]], rows, cols, euclid) is not None
        return ok

    def shortest_path(self, start, goal, smooth: bool = True, margin: float = 0.2) -> list[np.ndarray] | None:
        """Waypoints float64 [3] from `start` to `goal` along the geodesic; None if unreachable.

        The grid path is shortened by line-of-sight ("string pulling"), preferring segments that keep
        `margin` extra clearance, so the polyline is collision-free for the agent.
        """
        field = self.distance_field(goal)
        start = np.asarray(start, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        if not np.isfinite(self.lookup(field, start)):
            return None
        cell = self._nearest_free_cell(start, max_cells=4)
        if cell is None or not np.isfinite(field[cell]):
            entry = self._entry_cell(field, start)
            cell = entry[0] if entry is not None else cell
        cells = [cell]
        walked: list[list[np.ndarray]] = [[]]  # walked[i]: the points between cells[i - 1] and cells[i]
        moves = []  # (dz, dx, mask, mask is indexed at the source (True) or at the target (False))
        for (dz, dx), ok in self._move_ok.items():
            moves.append((dz, dx, ok, True))
            moves.append((-dz, -dx, ok, False))
        while True:
            r, c = cells[-1]
            best, best_v, best_via = None, field[r, c], []
            for dz, dx, ok, at_source in moves:
                rr, cc = r + dz, c + dx
                if not (0 <= rr < self.nz and 0 <= cc < self.nx):
                    continue
                if not (ok[r, c] if at_source else ok[rr, cc]):
                    continue
                v = field[rr, cc]
                if v < best_v - 1e-9:
                    best, best_v = (rr, cc), v
            for other, via in self._bridges.get((r, c), ()):
                if field[other] < best_v - 1e-9:
                    best, best_v, best_via = other, field[other], via
            if best is None:
                break
            cells.append(best)
            walked.append(best_via)
        points = [start] + [p for (r, c), via in zip(cells[1:], walked[1:], strict=True)
                            for p in (*via, self.cell_center(r, c))] + [goal]
        points = [np.array([p[0], start[1], p[2]]) for p in points]
        if not smooth:
            return points
        return self._string_pull(points, margin)

    def inflated(self, margin: float) -> NavGrid:
        """A view for point and segment tests with radius + margin (the grid and fields are shared,
        so only `is_navigable`, `segment_clear` and `clearance`-style tests change)."""
        view = NavGrid.__new__(NavGrid)
        view.__dict__.update(self.__dict__)
        view.radius = self.radius + margin
        return view

    def _string_pull(self, points: list[np.ndarray], margin: float) -> list[np.ndarray]:
        safe = self.inflated(margin)
        out = [points[0]]
        i = 0
        while i < len(points) - 1:
            j = i + 1
            k = i + 2
            while k < len(points):
                grid = safe if (safe.is_navigable(points[i]) and safe.is_navigable(points[k])) else self
                if not grid.segment_clear(points[i], points[k]):
                    break
                j = k
                k += 1 if len(points) - k < 4 else 2
            out.append(points[j])
            i = j
        if not np.allclose(out[-1], points[-1]):
            out.append(points[-1])
        return out

    # ----------------------------------------------------------------- dynamics
    def try_move(self, position, displacement, allow_sliding: bool = True) -> tuple[np.ndarray, bool]:
        """Move the agent from `position` by `displacement` (world [3], horizontal).

        Returns (new position, collided). Without sliding a blocked move leaves the agent where it
        was; with sliding the agent advances to contact (1 cm resolution) and slides the rest of the
        way along the blocking surface's axis. The result is always navigable when `position` is.
        A move does not end where the grid cannot reach (`on_grid`), as a navmesh bounds its agent:
        it ends at contact instead, or where it started, and counts as a collision. Without that,
        sliding along a wall could take the agent into a band of positions narrower than a cell
        where no distance to the goal can be read.
        """
        new, collided = self.try_move_many(position, np.asarray(displacement, dtype=np.float64)[None], allow_sliding)
        return new[0], bool(collided[0])

    def try_move_many(self, position, displacements, allow_sliding: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """`try_move` from one position for float [K, 3] displacements -> (float [K, 3], bool [K])."""
        p = np.asarray(position, dtype=np.float64)
        d = np.asarray(displacements, dtype=np.float64).reshape(-1, 3)
        frac = self._free_fractions(p, d)
        collided = frac < 1.0
        new = p + d * (frac[:, None] if allow_sliding else (frac[:, None] >= 1.0))
        if allow_sliding and collided.any():
            for i in np.flatnonzero(collided):
                contact = new[i].copy()
                rest = p + d[i] - contact
                parts = np.array([[rest[0], 0.0, 0.0], [0.0, 0.0, rest[2]]])
                f = self._free_fractions(contact, parts)
                cands = contact + parts * f[:, None]
                moved = np.linalg.norm((cands - p)[:, [0, 2]], axis=1)
                j = int(np.argmax(moved))
                if moved[j] > np.linalg.norm((contact - p)[[0, 2]]):
                    new[i] = cands[j]
        off = ~self.on_grid(new)
        if off.any():
            contact = p + d[off] * frac[off, None]
            new[off] = np.where(self.on_grid(contact)[:, None], contact, p)
            collided |= off
        return new, collided

    def _free_fractions(self, p: np.ndarray, d: np.ndarray, resolution: float = 0.01) -> np.ndarray:
        """For each displacement row of float [K, 3]: the largest sampled t in [0, 1] such that every
        sample p + s d with s <= t is navigable (1.0: the whole segment is clear)."""
        length = float(np.linalg.norm(d[:, [0, 2]], axis=1).max(initial=0.0))
        n = max(2, int(math.ceil(length / resolution)) + 1)
        t = np.linspace(0.0, 1.0, n)[1:]
        x = p[0] + d[:, 0, None] * t[None]
        z = p[2] + d[:, 2, None] * t[None]
        ok = self._navigable_xz(x.ravel(), z.ravel()).reshape(len(d), len(t))
        first_bad = np.where(ok.all(axis=1), len(t), np.argmin(ok, axis=1))
        return np.where(first_bad == len(t), 1.0, np.where(first_bad == 0, 0.0, t[np.maximum(first_bad - 1, 0)]))
