"""A way round what the scanner sees: a wavefront over a small grid about the robot.

The exit search and the search vantage points drive to a point (``app.seek.drive_to``) and leave
obstacles to the dynamic window (``app.avoidance.avoid``). The window only looks 1-2 s ahead, so
a point behind a shelf's end is a local minimum: the goal's heading points past the corner, the
window slows there, and the robot stands beside the shelf until its time-out (warehouse-8 base
episode 2 stood at the east end of storage's rack-3, 0.07 m from its top edge, on every commit
measured, its archive doorway 3 m beyond).

``carrot`` plans on the echoes of this moment (and the remembered rear) in the axle frame: a
``2 * radius_m`` square grid at ``cell_m``, each cell costing more the nearer it is to an echo
(``LETHAL`` times more within ``lethal_m``, a ramp out to ``soft_m``), costs-to-go by wavefront
relaxation from the goal (or, for a goal beyond the grid, from the grid's edge, as if free space
lay beyond), and the steepest descent from the robot's cell. It returns the farthest point of that
path, up to ``lookahead_m`` along it, seen from the robot along a straight line that keeps clear of
the echoes; where the straight line to the goal is clear it is the goal's own direction, and
nothing changes. Cells no echo explains are free: the plan is optimistic, the window, the field
guard and the interlock still judge every command.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

LETHAL = 200.0  # cost multiplier for a cell within lethal_m of an echo (finite: a robot already
#                 that close must still find the way out)
SOFT = 3.0  # ... rising to 1 + SOFT at lethal_m along the ramp from soft_m
RADIUS_M = 3.0  # the grid reaches this far each way from the robot (6 m square)
_STEPS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def clearance_grid(points: FloatArray, n: int, cell_m: float, radius_m: float, reach_m: float) -> FloatArray:
    """Distance (m) from each cell centre to the nearest echo, capped at ``reach_m``; (n, n), [iy, ix]."""
    d = np.full((n, n), reach_m)
    if points.shape[0] == 0:
        return d
    ix = np.floor((points[:, 0] + radius_m) / cell_m).astype(int)
    iy = np.floor((points[:, 1] + radius_m) / cell_m).astype(int)
    ok = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    occ = np.zeros((n, n), dtype=bool)
    occ[iy[ok], ix[ok]] = True
    k = math.ceil(reach_m / cell_m)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            r = math.hypot(dx, dy) * cell_m
            if r >= reach_m:
                continue
            # cells (y, x) with an echo at (y + dy, x + dx): clearance at most r
            src = occ[max(dy, 0): n + min(dy, 0), max(dx, 0): n + min(dx, 0)]
            dst = d[max(-dy, 0): n + min(-dy, 0), max(-dx, 0): n + min(-dx, 0)]
            np.minimum(dst, np.where(src, r, reach_m), out=dst)
    return d


def cost_to_go(weight: FloatArray, seeds: FloatArray, cell_m: float, max_iter: int = 400) -> FloatArray:
    """Least path cost from every cell to a seed (``seeds``: the starting cost, inf where none).

    Wavefront relaxation, 8-connected, each step costing its length times the mean weight of its
    two cells; sweeps (each direction in place, so a sweep carries the front far along its own
    direction) until one improves nothing."""
    n = weight.shape[0]
    cost = seeds.copy()
    moves = []
    for dy, dx in _STEPS:
        there = (slice(max(dy, 0), n + min(dy, 0)), slice(max(dx, 0), n + min(dx, 0)))  # (y+dy, x+dx)
        here = (slice(max(-dy, 0), n + min(-dy, 0)), slice(max(-dx, 0), n + min(-dx, 0)))
        step = cell_m * math.hypot(dx, dy) * 0.5 * (weight[there] + weight[here])
        moves.append((here, there, step))
    prev = np.empty_like(cost)
    for _ in range(max_iter):
        prev[...] = cost
        for here, there, step in moves:
            np.minimum(cost[here], cost[there] + step, out=cost[here])
        if np.array_equal(prev, cost):
            break
    return cost


def carrot(
    points: FloatArray,
    goal: tuple[float, float],
    *,
    radius_m: float = RADIUS_M,
    cell_m: float = 0.1,
    lethal_m: float = 0.45,
    soft_m: float = 0.9,
    lookahead_m: float = 2.0,
) -> tuple[float, float]:
    """The point (axle frame) to head for on the way to ``goal`` (axle frame) round the echoes
    ``points`` (axle frame, (n, 2))."""
    gx, gy = goal
    if points.shape[0] == 0 or _line_clear(points, gx, gy, lethal_m):
        return goal  # nothing in the way: the goal itself
    n = round(2 * radius_m / cell_m)
    d = clearance_grid(points, n, cell_m, radius_m, soft_m)
    ramp = np.clip((soft_m - d) / (soft_m - lethal_m), 0.0, 1.0)
    weight = np.where(d < lethal_m, LETHAL, 1.0 + SOFT * ramp)
    centres = (np.arange(n) + 0.5) * cell_m - radius_m
    seeds = np.full((n, n), np.inf)
    gix, giy = math.floor((gx + radius_m) / cell_m), math.floor((gy + radius_m) / cell_m)
    if 0 <= gix < n and 0 <= giy < n:
        seeds[giy, gix] = 0.0
    else:
        # beyond the grid: leave it from its edge, as if the way on from there were free
        edge = np.zeros((n, n), dtype=bool)
        edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
        cx, cy = np.meshgrid(centres, centres)
        seeds[edge] = np.hypot(gx - cx[edge], gy - cy[edge]) * weight[edge]
    cost = cost_to_go(weight, seeds, cell_m)
    # steepest descent from the robot's cell
    iy = ix = n // 2
    path: list[tuple[int, int]] = [(iy, ix)]
    for _ in range(int(lookahead_m / cell_m)):
        best = (cost[iy, ix], iy, ix)
        for dy, dx in _STEPS:
            y, x = iy + dy, ix + dx
            if 0 <= y < n and 0 <= x < n and cost[y, x] < best[0]:
                best = (cost[y, x], y, x)
        if best[1] == iy and best[2] == ix:
            break  # at the goal (or the edge it is left from)
        _, iy, ix = best
        path.append((iy, ix))
    # the farthest point of the path the robot sees along a clear straight line
    for y, x in reversed(path[1:]):
        px, py = float(centres[x]), float(centres[y])
        if _line_clear(points, px, py, lethal_m):
            return px, py
    y, x = path[min(len(path) - 1, 3)]
    return float(centres[x]), float(centres[y])


def _line_clear(points: FloatArray, x1: float, y1: float, clear_m: float) -> bool:
    """No echo within ``clear_m`` of the segment from the robot (the origin) to (x1, y1), apart
    from those within ``clear_m`` of the robot (it may stand close to a wall it is leaving)."""
    ln2 = x1 * x1 + y1 * y1
    if ln2 < 1e-12:
        return True
    px, py = points[:, 0], points[:, 1]
    t = np.clip((px * x1 + py * y1) / ln2, 0.0, 1.0)
    dist = np.hypot(px - t * x1, py - t * y1)
    near_start = np.hypot(px, py) < clear_m
    return not bool(np.any((dist < clear_m) & ~near_start))
