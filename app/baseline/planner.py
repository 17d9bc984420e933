"""The global planner: A* on the inflated occupancy grid (Nav2's NavFn / Smac 2D, simplified).

Cells are drivable when their centre is at least ``inflation_m`` from the map's obstacles (the
robot's footprint, 0.6 x 0.5 m, fits with margin). Like a costmap's inflation layer, a cell closer
than ``preferred_clearance_m`` costs more to cross, so paths keep to the middle of aisles and
pass doorways straight through their middle instead of grazing a jamb. The planner runs on a
coarser grid (every ``stride``-th map cell) than the sensor model: 10 cm is fine for a path.

``ObstacleLayer`` is the costmap's obstacle layer: echoes the map does not explain (a moved pallet,
a new box) are marked on the planner's grid, and the planner treats marked cells as obstacles, so
a path around them can be planned (Nav2 plans on a global costmap with such a layer).
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from app.baseline.occupancy import FREE, OccupancyMap, distance_transform

__all__ = ["ObstacleLayer", "PathPlanner", "PlannerConfig", "path_length"]

_NEIGHBOURS: Final = tuple((dj, di) for dj in (-1, 0, 1) for di in (-1, 0, 1) if dj or di)

Point = tuple[float, float]


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    # least clearance of a path cell: the protective field reaches 0.43 m to each side (guard margin
    # included) and the footprint turning in place sweeps 0.39 m; 3 cm more for steering error
    inflation_m: float = 0.46
    end_clearance_m: float = 0.35  # within ``end_radius_m`` of the start and goal this much will do
    end_radius_m: float = 0.6
    preferred_clearance_m: float = 1.0  # closer than this a metre costs up to 1 + cost_scale metres
    cost_scale: float = 3.0
    stride: int = 2  # plan on every stride-th map cell (5 cm map -> 10 cm plan)


def path_length(points: list[Point]) -> float:
    return float(sum(math.dist(a, b) for a, b in itertools.pairwise(points)))


class PathPlanner:
    """A* from a start to a goal point on the inflated map; ``plan`` returns the cell centres."""

    def __init__(self, occupancy: OccupancyMap, cfg: PlannerConfig | None = None) -> None:
        self.map = occupancy
        self.cfg = cfg or PlannerConfig()
        k = self.cfg.stride
        self.res = occupancy.res * k
        free = occupancy.cells[::k, ::k] == FREE
        self.static_clearance = np.where(free, occupancy.clearance[::k, ::k], 0.0)
        self.clearance = self.static_clearance
        self.cell_cost = self._cost(self.clearance)

    def _cost(self, clearance: np.ndarray) -> np.ndarray:
        """Cost per metre crossed: 1 in the open, up to 1 + cost_scale beside an obstacle."""
        pref = self.cfg.preferred_clearance_m
        out: np.ndarray = 1.0 + self.cfg.cost_scale * np.maximum(0.0, pref - clearance) / pref
        return out

    def set_obstacles(self, marks: np.ndarray | None) -> None:
        """Plan around these marked cells (the obstacle layer's, on the map's grid) as well as the
        map's obstacles."""
        if marks is None or not marks.any():
            self.clearance = self.static_clearance
        else:
            # a mark says "an echo somewhere in this cell": distances from the cell's near side
            res = self.map.res
            cap = self.cfg.preferred_clearance_m + res / 2
            near = np.maximum(distance_transform(marks, res, cap) - res / 2, 0.0)
            k = self.cfg.stride
            self.clearance = np.minimum(self.static_clearance, near[::k, ::k])
        self.cell_cost = self._cost(self.clearance)

    def _cell(self, p: Point) -> tuple[int, int] | None:
        i = round((p[0] - self.map.x0) / self.res)
        j = round((p[1] - self.map.y0) / self.res)
        rows, cols = self.clearance.shape
        return (j, i) if 0 <= j < rows and 0 <= i < cols else None

    def _point(self, cell: tuple[int, int]) -> Point:
        return self.map.x0 + cell[1] * self.res, self.map.y0 + cell[0] * self.res

    def required_clearance(self, points: np.ndarray, start: Point, goal: Point) -> np.ndarray:
        """The clearance ``plan`` demanded of each of ``points`` on a path from start to goal."""
        c = self.cfg
        near = np.zeros(points.shape[0], dtype=bool)
        for px, py in (start, goal):
            near |= np.hypot(points[:, 0] - px, points[:, 1] - py) <= c.end_radius_m
        out: np.ndarray = np.where(near, c.end_clearance_m, c.inflation_m)
        return out

    def allowed(self, start: Point, goal: Point) -> np.ndarray:
        c = self.cfg
        ok = self.clearance >= c.inflation_m
        rows, cols = self.clearance.shape
        jj, ii = np.mgrid[0:rows, 0:cols]
        xs, ys = self.map.x0 + ii * self.res, self.map.y0 + jj * self.res
        for px, py in (start, goal):
            # a start beside a box (or a goal near a wall) still has a way out
            ok |= (np.hypot(xs - px, ys - py) <= c.end_radius_m) & (self.clearance >= c.end_clearance_m)
        return ok

    def plan(self, start: Point, goal: Point) -> list[Point] | None:
        """Cell centres from ``start`` to ``goal`` (both replaced by the exact points), or None."""
        s, g = self._cell(start), self._cell(goal)
        if s is None or g is None:
            return None
        ok = self.allowed(start, goal)
        ok[s] = ok[g] = True
        rows, cols = ok.shape
        cost = self.cell_cost
        best = {s: 0.0}
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        queue = [(0.0, 0.0, s)]
        while queue:
            _, d, cell = heapq.heappop(queue)
            if cell == g:
                cells = [cell]
                while cells[-1] in parent:
                    cells.append(parent[cells[-1]])
                cells.reverse()
                return [start, *(self._point(c) for c in cells[1:-1]), goal]
            if d > best.get(cell, math.inf):
                continue
            j, i = cell
            for dj, di in _NEIGHBOURS:
                nj, ni = j + dj, i + di
                if not (0 <= nj < rows and 0 <= ni < cols and ok[nj, ni]):
                    continue
                nd = d + self.res * math.hypot(dj, di) * float(cost[nj, ni])
                if nd < best.get((nj, ni), math.inf):
                    best[(nj, ni)] = nd
                    parent[(nj, ni)] = cell
                    h = self.res * math.hypot(g[0] - nj, g[1] - ni)  # admissible: cost >= 1 per metre
                    heapq.heappush(queue, (nd + h, nd, (nj, ni)))
        return None


class ObstacleLayer:
    """Unmapped obstacles on the map's grid, marked from scan endpoints; see the module docstring.

    The grid is the map's (5 cm), not the planner's: a 10 cm mark may stand 5 cm in front of the
    face it saw, and with the inflation the protective field needs, that closed gaps of 1.05 m
    that the robot passes (measured). A cell becomes an obstacle once ``hits`` scans have put an
    unmapped echo in it (one stray echo, or a moment of poor localisation, marks nothing). Marks
    are kept for the mission: the changed scenes are static, and raytrace clearing also clears
    the faces of boxes that beams graze on their way to the wall behind (measured: the planner
    then routed back through a gap it had seen to be blocked).
    """

    def __init__(
        self, planner: PathPlanner, *, unmapped_m: float = 0.15, range_m: float = 2.5, hits: int = 2
    ) -> None:
        self.planner = planner
        self.map = planner.map
        self.res = planner.map.res
        self.counts: npt.NDArray[np.int32] = np.zeros(planner.map.shape, dtype=np.int32)
        self.unmapped_m = unmapped_m
        self.range_m = range_m
        self.hits = hits

    def clear(self) -> None:
        """Forget every mark (Nav2's clear-costmap recovery)."""
        self.counts[:] = 0

    @property
    def marks(self) -> npt.NDArray[np.bool_]:
        out: npt.NDArray[np.bool_] = self.counts >= self.hits
        return out

    def _cells(self, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.rint((xs - self.map.x0) / self.res).astype(np.int64)
        j = np.rint((ys - self.map.y0) / self.res).astype(np.int64)
        rows, cols = self.counts.shape
        ok = (i >= 0) & (i < cols) & (j >= 0) & (j < rows)
        return j[ok], i[ok]

    def update(self, origin: tuple[float, float], ex: np.ndarray, ey: np.ndarray) -> None:
        """One scan, as map-frame endpoints ``ex, ey`` seen from the scanner at ``origin``: the
        unmapped endpoints in range count a hit for their cell (once per scan)."""
        near = np.hypot(ex - origin[0], ey - origin[1]) <= self.range_m
        far = self.map.lookup(self.map.distance, ex, ey, np.inf) > self.unmapped_m
        j, i = self._cells(ex[near & far], ey[near & far])
        if j.size:
            cells = np.unique(j * self.counts.shape[1] + i)
            self.counts.flat[cells] += 1

    def blocks(self, points: np.ndarray, clearance_m: float | np.ndarray) -> bool:
        """Some of ``points`` (path points, (n, 2)) nearer a marked cell than ``clearance_m`` (one
        value, or one per point)."""
        marks = self.marks
        if not marks.any() or points.shape[0] == 0:
            return False
        mj, mi = np.nonzero(marks)
        mx, my = self.map.x0 + mi * self.res, self.map.y0 + mj * self.res
        d = np.hypot(points[:, 0][:, None] - mx[None, :], points[:, 1][:, None] - my[None, :])
        need = np.broadcast_to(np.asarray(clearance_m, dtype=np.float64), (points.shape[0],))
        # from the cell's near side, as the planner measures it
        return bool((d - self.res / 2 < need[:, None] - 1e-9).any())
