"""A way through a doorway half blocked: hybrid A* over the robot's own motions, on the echoes.

Passing a doorway (``app.seek.DoorPass``) lines the robot up on the doorway's axis at its
approach point, 1.5 m out, turns it to face through and drives straight. That needs the axis to
be free. Where a box stands in the doorway and a cone on its axis a metre before it (warehouse-4
obstacles, dock-storage: a 0.95 m passage, 0.15 m wider than the scanner's protective field),
the approach point is beside the cone, lining up is impossible, and on every commit measured the
robot stood before the cone until the leg's time-out (episodes 2, 4 and 15 from the dock side;
11, 5 and 14 came through storage, whose approach point has a box beside it).

``plan_through`` searches (x, y, yaw) in the odometry frame from the robot's pose to a pose
``passed_m`` or more beyond the doorway where it may look round, with the motions the interlock
allows: forward along straight lines and arcs no tighter than ``min_radius_m`` (the interlock's
turning radius, for arcs near things), straight back at a crawl, and turns in place where no echo
lies within the turning radius. Every pose reached, and the stretch a field guard looks ahead of
it at the path's pace, keeps the footprint and the protective field, both grown by ``margin_m``,
off every echo: the scan's and the rear memory's.
The path is the least (length + turning) one; ``DoorPath`` follows it (pure pursuit at a walking
pace, turns in place where the path has them) and says when the robot has left it, to plan again.

On a scene's exact outlines it is also the scene authors' check that every doorway can be driven
through (tests/test_passage.py). On the robot it sees only what the scanner saw: a doorway's far
side is half hidden from before it, which is why the loop plans again as it goes. Planning costs
milliseconds in open floor and up to ``max_expansions`` expansions where the way is tight
(``roomnav bench control``'s ``door_plan``).
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from app.config import AvoidanceConfig, FootprintConfig
from hal.types import Twist

FloatArray = npt.NDArray[np.float64]
Pose = tuple[float, float, float]  # x, y, yaw in the odometry frame
Key = tuple[int, int, int]  # a pose's search bin

__all__ = ["DoorPath", "DoorPlanConfig", "Echoes", "Passage", "plan_through"]


@dataclass(frozen=True, slots=True)
class DoorPlanConfig:
    margin_m: float = 0.03  # footprint and protective field grown by this (the field guard's margin)
    step_m: float = 0.1  # one motion's length
    min_radius_m: float = 0.5  # the tightest arc (the interlock allows 0.49 m beside echoes)
    turn_step_rad: float = math.radians(10.0)  # one turn in place
    cell_m: float = 0.05  # the search's bins: position ...
    yaw_bin_rad: float = math.radians(5.0)  # ... and heading
    speed_m_s: float = 0.15  # the pace the path is followed at (the guard's look-ahead with it) ...
    turn_rad_s: float = 0.2  # ... and the rate its turns in place are made at
    reverse_m_s: float = 0.05  # ... and its reverses (half the interlock's blind-reversing limit)
    lookahead_m: float = 0.25  # pure pursuit's look-ahead
    off_path_m: float = 0.1  # farther than this from the path: plan again
    reverse_cost: float = 4.0  # a metre backwards costs this many forwards
    heuristic_weight: float = 1.5  # weighted A*: a little longer path, far fewer expansions
    max_expansions: int = 6000
    grid_cell_m: float = 0.025  # the clearance grid's cells (a fast "nothing near" test)


@dataclass(frozen=True, slots=True)
class Passage:
    """The doorway to go through, odometry frame: centre, unit normal through it, width."""

    x: float
    y: float
    nx: float
    ny: float
    width: float
    passed_m: float  # through once the axle is this far beyond the doorway's plane


class Echoes:
    """The echoes near the search, for "footprint and field clear of them" tests at any pose."""

    def __init__(self, pts: FloatArray, fp: FootprintConfig, av: AvoidanceConfig, cfg: DoorPlanConfig,
                 turn_radius_m: float) -> None:
        m = cfg.margin_m
        g = cfg.grid_cell_m
        if len(pts):  # one echo per grid cell: the rear memory holds the same wall many times over
            _, first = np.unique(np.floor(pts / g).astype(np.int64), axis=0, return_index=True)
            pts = pts[first]
        self.pts = pts
        self.back = fp.rear_m + m
        self.front = fp.front_m + m
        self.half = fp.half_width_m + m
        self.f0 = fp.scanner_x_m
        self.f1 = fp.scanner_x_m + av.field_front_m + m
        self.fhalf = av.field_half_width_m + m
        # beyond this from the axle no echo can touch the footprint or the field
        self.reach = max(math.hypot(self.f1, self.fhalf), math.hypot(self.back, self.half))
        self.turn_radius = turn_radius_m
        if len(pts):
            self.x0, self.y0 = float(pts[:, 0].min()) - 2.0, float(pts[:, 1].min()) - 2.0
            nx = int((float(pts[:, 0].max()) + 2.0 - self.x0) / g) + 1
            ny = int((float(pts[:, 1].max()) + 2.0 - self.y0) / g) + 1
            free = np.full((ny, nx), 255, dtype=np.uint8)
            ix = ((pts[:, 0] - self.x0) / g).astype(int)
            iy = ((pts[:, 1] - self.y0) / g).astype(int)
            free[iy, ix] = 0
            # distance from a cell's centre to the nearest occupied cell's centre, less a cell's
            # diagonal for where in its cell the echo lies: never more than the true clearance
            self.dist = cv2.distanceTransform(free, cv2.DIST_L2, 5).astype(np.float64) * g - g * math.sqrt(2)
        self.g = g

    def clearance(self, x: float, y: float) -> float:
        if not len(self.pts):
            return math.inf
        i, j = int((x - self.x0) / self.g), int((y - self.y0) / self.g)
        if 0 <= j < self.dist.shape[0] and 0 <= i < self.dist.shape[1]:
            return float(self.dist[j, i])
        return 2.0  # off the grid: at least the grid's 2 m border from every echo

    def near(self, x: float, y: float, within: float) -> FloatArray:
        """The echoes within ``within`` of (x, y) (the tests of one expansion look only at these)."""
        if self.clearance(x, y) > within:
            return self.pts[:0]
        return self.pts[np.hypot(self.pts[:, 0] - x, self.pts[:, 1] - y) < within]

    def free(self, x: float, y: float, yaw: float) -> bool:
        """Footprint and field at (x, y, yaw) clear of every echo."""
        if self.clearance(x, y) > self.reach:
            return True
        return bool(self.free_many(np.array([[x, y, yaw]]), self.pts)[0])

    def free_many(self, poses: FloatArray, pts: FloatArray) -> npt.NDArray[np.bool_]:
        """``free`` for each row (x, y, yaw) of ``poses``, against ``pts``."""
        if not len(pts):
            return np.ones(len(poses), dtype=bool)
        dx = pts[None, :, 0] - poses[:, 0:1]
        dy = pts[None, :, 1] - poses[:, 1:2]
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        u, v = c * dx + s * dy, np.abs(-s * dx + c * dy)
        body = (u >= -self.back) & (u <= self.front) & (v <= self.half)
        field = (u >= self.f0) & (u <= self.f1) & (v <= self.fhalf)
        out: npt.NDArray[np.bool_] = np.logical_not(np.any(body | field, axis=1))
        return out

    def can_turn(self, x: float, y: float) -> bool:
        return self.clearance(x, y) > self.turn_radius


def _arc(x: float, y: float, yaw: float, kappa: float, ds: float) -> tuple[float, float, float]:
    if kappa == 0.0:
        return x + ds * math.cos(yaw), y + ds * math.sin(yaw), yaw
    y1 = yaw + ds * kappa
    return x + (math.sin(y1) - math.sin(yaw)) / kappa, y - (math.cos(y1) - math.cos(yaw)) / kappa, y1


def plan_through(
    pts: FloatArray,
    start: tuple[float, float, float],
    door: Passage,
    fp: FootprintConfig,
    av: AvoidanceConfig,
    turn_radius_m: float,
    cfg: DoorPlanConfig | None = None,
) -> list[tuple[float, float, float]] | None:
    """Poses (x, y, yaw) from ``start`` through ``door``, all in the frame of the echoes ``pts``
    ((n, 2)), or None when the search finds none within ``cfg.max_expansions``."""
    c = cfg or DoorPlanConfig()
    gx, gy = door.x + (door.passed_m + 1.0) * door.nx, door.y + (door.passed_m + 1.0) * door.ny
    bound = math.hypot(gx - start[0], gy - start[1]) + 1.5
    keep = np.hypot(pts[:, 0] - (start[0] + gx) / 2, pts[:, 1] - (start[1] + gy) / 2) < bound / 2 + 2.5
    echoes = Echoes(pts[keep], fp, av, c, turn_radius_m)
    # the search heads for the nearest place past the doorway with room to look round (below)
    spots = [(a, b) for a in np.arange(door.passed_m, door.passed_m + 1.55, 0.1)
             for b in np.arange(-1.5, 1.55, 0.1)]
    spots.sort(key=lambda ab: math.hypot(ab[0] - door.passed_m, ab[1]))
    for a, b in spots:
        x, y = door.x + a * door.nx - b * door.ny, door.y + a * door.ny + b * door.nx
        if echoes.clearance(x, y) > echoes.reach:
            gx, gy = x, y
            break
    look = c.speed_m_s * av.guard_horizon_s  # the field guard's look-ahead along the same arc
    n_yaw = round(2 * math.pi / c.yaw_bin_rad)
    kappas = (0.0, 0.5 / c.min_radius_m, -0.5 / c.min_radius_m, 1.0 / c.min_radius_m, -1.0 / c.min_radius_m)

    def key(x: float, y: float, yaw: float) -> tuple[int, int, int]:
        return round(x / c.cell_m), round(y / c.cell_m), round(yaw / c.yaw_bin_rad) % n_yaw

    def h(x: float, y: float) -> float:
        return c.heuristic_weight * math.hypot(gx - x, gy - y)

    def through(x: float, y: float) -> bool:
        # Past the doorway's plane (the wall leaves no other way there), and where the next leg's
        # look round can be made: nothing within the field's sweep, so that the field guard lets a
        # full turn through (warehouse-4 obstacles episode 4 stopped 1 m past the dock-storage
        # doorway with the storage box 0.6 m off; the guard refused its look round, and backing
        # off to make room took it into the doorway, where no turn is allowed); or, where the room
        # beyond has no such place near, a metre further on where the interlock allows a turn.
        rx, ry = x - door.x, y - door.y
        along = rx * door.nx + ry * door.ny
        if along < door.passed_m or abs(-rx * door.ny + ry * door.nx) > 1.5:
            return False
        roomy = echoes.clearance(x, y) > echoes.reach
        return roomy or (along >= door.passed_m + 1.0 and echoes.can_turn(x, y))

    k0 = key(*start)
    best = {k0: 0.0}
    parent: dict[Key, tuple[Pose, Key | None]] = {k0: (start, None)}
    heap: list[tuple[float, float, int, Pose]] = [(h(start[0], start[1]), 0.0, 0, start)]
    tie = 1
    for _ in range(c.max_expansions):
        if not heap:
            return None
        _, g, _, p = heapq.heappop(heap)
        k = key(*p)
        if g > best.get(k, math.inf):
            continue
        if through(p[0], p[1]):
            path = []
            node: tuple[int, int, int] | None = k
            while node is not None:
                pose, node = parent[node]
                path.append(pose)
            return path[::-1]
        x, y, yaw = p
        near = echoes.near(x, y, echoes.reach + c.step_m + look + 0.05)
        # every motion's poses to test, judged in one go: (motion, end pose, cost, poses tested)
        cands: list[tuple[Pose, float, list[Pose]]] = []
        for kappa in kappas:
            q = _arc(x, y, yaw, kappa, c.step_m)
            if math.hypot(q[0] - gx, q[1] - gy) <= bound:
                tests = [_arc(x, y, yaw, kappa, c.step_m / 2), q, _arc(x, y, yaw, kappa, c.step_m + look)]
                cands.append((q, c.step_m * (1.0 + 0.3 * abs(kappa)), tests))
        # straight back, slowly and blind (the interlock's reverse limit; the rear memory's echoes
        # are among pts): out of a pose where every turn would sweep the field onto something
        q = _arc(x, y, yaw, 0.0, -c.step_m)
        back_ahead = _arc(x, y, yaw, 0.0, -c.step_m - c.reverse_m_s * av.guard_horizon_s)
        cands.append((q, c.reverse_cost * c.step_m, [_arc(x, y, yaw, 0.0, -c.step_m / 2), q, back_ahead]))
        if echoes.can_turn(x, y):
            turn_look = c.turn_rad_s * av.guard_horizon_s  # the guard sweeps the field on as far
            for d in (c.turn_step_rad, -c.turn_step_rad):
                q = (x, y, yaw + d)
                cands.append((q, 0.15, [q, (x, y, yaw + math.copysign(abs(d) + turn_look, d))]))
        ok = echoes.free_many(np.array([t for *_, tests in cands for t in tests]), near)
        moves: list[tuple[Pose, float]] = []
        i = 0
        for q, cost, tests in cands:
            if ok[i: i + len(tests)].all():
                moves.append((q, cost))
            i += len(tests)
        for q, cost in moves:
            kq = key(*q)
            gq = g + cost
            if gq < best.get(kq, math.inf):
                best[kq] = gq
                parent[kq] = (q, k)
                heapq.heappush(heap, (gq + h(q[0], q[1]), gq, tie, q))
                tie += 1
    return None


class DoorPath:
    """Following a planned path: pure pursuit along its forward stretches, and its turns in place
    and straight reverses as such, each begun only once the robot stands where the path has it."""

    def __init__(self, poses: list[tuple[float, float, float]], cfg: DoorPlanConfig | None = None) -> None:
        self.poses = poses
        self.cfg = cfg or DoorPlanConfig()
        self.i = 0  # the path pose the robot is at (never goes back)
        # kind of the motion from pose k to k + 1: "fwd", "turn" or "back"
        self.kinds = [_kind(a, b) for a, b in itertools.pairwise(poses)]

    def twist(self, x: float, y: float, yaw: float) -> Twist | None:
        """This cycle's twist, or None once the robot is off the path (plan again)."""
        c, poses = self.cfg, self.poses
        window = range(self.i, min(len(poses), self.i + 8))
        j = min(window, key=lambda k: math.hypot(poses[k][0] - x, poses[k][1] - y))
        if math.hypot(poses[j][0] - x, poses[j][1] - y) > c.off_path_m:
            return None
        if self.i < len(self.kinds) and self.kinds[self.i] != "fwd":
            j = self.i  # a turn or a reverse is not skipped by being near a later pose
        self.i = j
        if j >= len(self.kinds):
            return Twist()
        kind = self.kinds[j]
        if kind == "turn":
            k = j
            while k < len(self.kinds) and self.kinds[k] == "turn":
                k += 1
            err = _wrap(poses[k][2] - yaw)
            if abs(err) > 0.05:
                return Twist(0.0, max(-c.turn_rad_s, min(c.turn_rad_s, 1.5 * err)))
            self.i = k
            return Twist()
        if kind == "back":
            k = j
            while k < len(self.kinds) and self.kinds[k] == "back":
                k += 1
            bx, by, byaw = poses[k]
            # how far the robot still is in front of the reverse's end, along its heading
            left = (x - bx) * math.cos(byaw) + (y - by) * math.sin(byaw)
            if left > 0.01:
                return Twist(-c.reverse_m_s, 0.0)
            self.i = k
            return Twist()
        # forward: pure pursuit for the first pose the look-ahead away, not past the next cusp
        k = j
        while k < len(self.kinds) and self.kinds[k] == "fwd":
            k += 1
            if math.hypot(poses[k][0] - x, poses[k][1] - y) >= c.lookahead_m:
                break
        t = poses[k]
        dx, dy = t[0] - x, t[1] - y
        dist = math.hypot(dx, dy)
        if dist < 0.03:
            self.i = k
            return Twist()
        alpha = _wrap(math.atan2(dy, dx) - yaw)
        if abs(alpha) > 0.8:  # (a pose it drifted past)
            return None
        v = c.speed_m_s * max(0.0, math.cos(alpha)) * min(1.0, dist / c.lookahead_m + 0.3)
        return Twist(v, 2.0 * v * math.sin(alpha) / dist)

    def done(self) -> bool:
        return self.i >= len(self.poses) - 1


def _kind(a: tuple[float, float, float], b: tuple[float, float, float]) -> str:
    dx, dy = b[0] - a[0], b[1] - a[1]
    if math.hypot(dx, dy) < 1e-6:
        return "turn"
    return "fwd" if dx * math.cos(a[2]) + dy * math.sin(a[2]) > 0 else "back"


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))
