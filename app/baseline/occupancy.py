"""The baseline's metric map: an occupancy grid of the unchanged world, and its distance field.

A classical stack localises on a map built once (a SLAM run in the unchanged site). Here the map
is rasterised from the world file's *base* scene instead, which is the map such a run would give
at best: exact walls, racks, pillars and boxes, nothing the changed scenes move or add.

Cells, as in a ROS occupancy grid: ``OCCUPIED`` where an obstacle covers the cell, ``FREE`` inside
a room, ``UNKNOWN`` outside every room (behind the outer walls: no scan ever reaches it). The
rasterisation is ``app.coverage.ClearanceMap`` (exact distance of each cell centre to the
geometry); the distance field for the likelihood field is a Euclidean distance transform of the
``OCCUPIED`` cells, so endpoints behind a wall are scored by their distance to it, as AMCL does.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cache
from typing import Final

import numpy as np
import numpy.typing as npt

from app.coverage import ClearanceMap
from hal.sim.world import World, load_world

__all__ = [
    "FREE", "OCCUPIED", "UNKNOWN", "OccupancyMap", "distance_transform", "scan_plane_world", "shipped_map",
]

FREE: Final = 0
OCCUPIED: Final = 100
UNKNOWN: Final = -1
MAP_RES_M: Final = 0.05  # AMCL maps are typically 5 cm
MAX_DISTANCE_M: Final = 2.0  # AMCL's laser_likelihood_max_dist: farther is "far" for the sensor model

FloatGrid = npt.NDArray[np.float64]


def scan_plane_world(world: World) -> World:
    """``world`` as the scanner's plane (0.2 m) sees it: posters hang above it, so they are no part
    of a laser map (they would put a 2 cm ghost face in front of the wall)."""
    return dataclasses.replace(world, posters=())


def distance_transform(occupied: npt.NDArray[np.bool_], res: float, cap: float) -> FloatGrid:
    """Euclidean distance (metres) from each cell centre to the nearest occupied cell centre, exact
    up to ``cap`` (beyond it: ``cap``). Separable: the nearest occupied cell along each row within
    the cap, then the nearest of those along each column; both passes are shifts of whole arrays."""
    n = math.ceil(cap / res)
    rows = occupied.shape[0]
    big = float((n + 1) ** 2)
    # pass 1: squared distance (cells) to the nearest occupied cell in the same row
    row_d2 = np.where(occupied, 0.0, big)
    for k in range(1, n + 1):
        k2 = float(k * k)
        row_d2[:, k:] = np.minimum(row_d2[:, k:], np.where(occupied[:, :-k], k2, big))
        row_d2[:, :-k] = np.minimum(row_d2[:, :-k], np.where(occupied[:, k:], k2, big))
    # pass 2: min over the column offset dj of dj^2 + the row pass at (j + dj)
    d2 = row_d2.copy()
    for k in range(1, min(n, rows - 1) + 1):
        k2 = float(k * k)
        d2[k:, :] = np.minimum(d2[k:, :], row_d2[:-k, :] + k2)
        d2[:-k, :] = np.minimum(d2[:-k, :], row_d2[k:, :] + k2)
    out: FloatGrid = np.minimum(np.sqrt(d2) * res, cap)
    return out


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """Occupancy grid and distance field; cell ``[j, i]`` is centred at ``(x0 + i*res, y0 + j*res)``.

    ``clearance`` is the exact distance of each cell centre to the geometry (0 outside the rooms),
    for planning; ``distance`` is the distance to the nearest occupied cell, for the sensor model.
    """

    world: World
    cells: npt.NDArray[np.int8]
    clearance: FloatGrid
    distance: FloatGrid
    x0: float
    y0: float
    res: float

    @staticmethod
    def of(world: World | str, res: float = MAP_RES_M) -> OccupancyMap:
        """The map of ``world``'s base scene (a variant applied to ``world`` is refused: the map is
        of the unchanged site)."""
        base = load_world(world) if isinstance(world, str) else world
        if base.variant:
            raise ValueError(f"{base.name}: the baseline's map is of the base scene, not {base.variant!r}")
        cmap = ClearanceMap.of(scan_plane_world(base), res)
        cells = np.full(cmap.clearance.shape, UNKNOWN, dtype=np.int8)
        inside = cmap.room >= 0
        cells[inside] = FREE
        # an obstacle covers (about) the cell where it comes within half a cell of its centre
        occupied = inside & (cmap.clearance < res / 2)
        cells[occupied] = OCCUPIED
        distance = distance_transform(occupied, res, MAX_DISTANCE_M)
        return OccupancyMap(base, cells, cmap.clearance, distance, cmap.x0, cmap.y0, res)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.cells.shape[0]), int(self.cells.shape[1])

    def index(self, x: float, y: float) -> tuple[int, int] | None:
        i, j = round((x - self.x0) / self.res), round((y - self.y0) / self.res)
        if 0 <= j < self.shape[0] and 0 <= i < self.shape[1]:
            return j, i
        return None

    def point(self, j: int, i: int) -> tuple[float, float]:
        return self.x0 + i * self.res, self.y0 + j * self.res

    def lookup(
        self, grid: npt.NDArray[np.generic], xs: FloatGrid, ys: FloatGrid, outside: float
    ) -> FloatGrid:
        """``grid`` (one of this map's arrays) at points ``xs, ys`` (any shape), nearest cell;
        ``outside`` for points off the grid."""
        i = np.rint((xs - self.x0) / self.res).astype(np.int64)
        j = np.rint((ys - self.y0) / self.res).astype(np.int64)
        ok = (i >= 0) & (i < self.shape[1]) & (j >= 0) & (j < self.shape[0])
        out = np.full(xs.shape, outside, dtype=np.float64)
        out[ok] = grid[j[ok], i[ok]]
        return out

    def free(self, xs: FloatGrid, ys: FloatGrid) -> npt.NDArray[np.bool_]:
        """Points on free cells (a robot's centre can be there; not in a wall, not outside)."""
        flag: npt.NDArray[np.bool_] = self.lookup(self.cells, xs, ys, UNKNOWN) == FREE
        return flag


@cache
def shipped_map(world: str) -> OccupancyMap:
    """The map of a shipped world by name, built once per process (every episode uses it)."""
    return OccupancyMap.of(world)
