"""Can the robot drive forward through a doorway with its scanner's protective field clear?

The world check's passage rule (``World.blocked_doors``) asks for a clear corridor as wide as the
robot: enough for the footprint, not for the robot we ship. Its S300's protective field (0.8 m
wide, 0.5 m ahead of the scanner) stops the drives whenever an echo is inside it, the interlock
lets it turn in place only with nothing inside its turning radius, and the scanner cannot see
behind: a doorway half blocked by a box, with a cone on its axis a metre before it, can leave a
corridor for the footprint and still no way through for the robot. This is a hybrid-A* search
over (x, y, yaw) with the robot's own motions: forward along straight lines and arcs no tighter
than the interlock's, and turns in place where nothing is inside the turning radius; every pose
on the way keeps the footprint and the protective field, both grown by the avoidance's margin,
clear of the scene. It needs the world's geometry, so it is a check for scene authors
(tests/test_passage.py runs it on every door of the shipped worlds and their variants), not
something the robot runs.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

from hal.config import ScannerFieldConfig
from hal.sim.geometry import ROBOT_LENGTH_M, ROBOT_WIDTH_M, Pose2D, Rect, footprint
from hal.sim.scene import LidarSpec
from hal.sim.world import Doorway, World

__all__ = ["PassageRules", "drive_through"]


@dataclass(frozen=True, slots=True)
class PassageRules:
    """The robot's motion and field rules, as the interlock and the avoidance apply them."""

    margin_m: float = 0.03  # app: policy.avoidance.field_margin_m, also around the footprint
    field_range_m: float = ScannerFieldConfig().protective_range_m
    field_half_width_m: float = ScannerFieldConfig().protective_half_width_m
    scanner_x_m: float = LidarSpec().forward_m  # the scanner ahead of the axle
    # app: safety.turning_radius(): the footprint's circumscribed radius + turn_margin_m (0.1)
    turn_radius_m: float = math.hypot(ROBOT_LENGTH_M / 2, ROBOT_WIDTH_M / 2) + 0.1
    start_m: float = 2.0  # the robot starts this far in front of the doorway, facing it
    past_m: float = 0.8  # ... and is through with its axle this far past the doorway's plane
    step_m: float = 0.1  # length of one motion
    # app.avoidance.field_guard refuses a command whose next second would bring an echo into the
    # field: at the 0.1 m/s of a careful pass, the pose this far on along the same arc stays clear
    look_ahead_m: float = 0.1
    turn_step_rad: float = math.radians(10.0)
    cell_m: float = 0.05  # the search's bins: position ...
    yaw_bin_rad: float = math.radians(5.0)  # ... and heading
    max_expansions: int = 200_000


def drive_through(
    world: World, door: str, from_room: str, rules: PassageRules | None = None
) -> list[Pose2D] | None:
    """The poses of a forward drive through ``door`` from ``from_room`` under ``rules``, or None
    when there is none (within ``rules.max_expansions``: a search that runs out says None too)."""
    r = rules or PassageRules()
    d = world.doorway(door)
    if from_room not in d.rooms:
        raise ValueError(f"door {door!r} joins {d.rooms}, not {from_room!r}")
    sign = 1.0 if from_room == d.rooms[0] else -1.0
    nx, ny = sign * d.normal[0], sign * d.normal[1]  # through the doorway, away from from_room
    cx, cy = d.center

    def along(x: float, y: float) -> float:
        return (x - cx) * nx + (y - cy) * ny

    def lateral(x: float, y: float) -> float:
        return -(x - cx) * ny + (y - cy) * nx

    m = r.margin_m
    field_c = r.scanner_x_m + r.field_range_m / 2

    def free(x: float, y: float, yaw: float) -> bool:
        if world.room_at(x, y) is None or abs(lateral(x, y)) > 2.5 or along(x, y) < -r.start_m - 1.5:
            return False
        body = footprint(Pose2D(x, y, yaw), ROBOT_LENGTH_M + 2 * m, ROBOT_WIDTH_M + 2 * m)
        if world.collision(body) is not None:
            return False
        c, s = math.cos(yaw), math.sin(yaw)
        field = Rect(x + field_c * c, y + field_c * s, r.field_range_m / 2 + m, r.field_half_width_m + m, yaw)
        return world.collision(field) is None

    def can_turn(x: float, y: float) -> bool:
        return world.is_free(x, y, r.turn_radius_m)

    starts = _starts(world, d, cx - r.start_m * nx, cy - r.start_m * ny, math.atan2(ny, nx), free)
    if not starts:
        return None

    n_yaw = round(2 * math.pi / r.yaw_bin_rad)

    def key(p: Pose2D) -> tuple[int, int, int]:
        return round(p.x / r.cell_m), round(p.y / r.cell_m), round(p.yaw / r.yaw_bin_rad) % n_yaw

    def h(p: Pose2D) -> float:
        return max(0.0, r.past_m - along(p.x, p.y))

    heap: list[tuple[float, float, int, Pose2D]] = []
    parent: dict[tuple[int, int, int], tuple[Pose2D, tuple[int, int, int] | None]] = {}
    best: dict[tuple[int, int, int], float] = {}
    tie = 0
    for p in starts:
        k = key(p)
        best[k] = 0.0
        parent[k] = (p, None)
        heapq.heappush(heap, (h(p), 0.0, tie, p))
        tie += 1
    kappas = (0.0, 1.0, -1.0, 1.0 / 0.5, -1.0 / 0.5)  # arcs no tighter than 0.5 m (interlock: 0.49)
    expansions = 0
    while heap and expansions < r.max_expansions:
        _, g, _, p = heapq.heappop(heap)
        k = key(p)
        if g > best.get(k, math.inf):
            continue
        expansions += 1
        if along(p.x, p.y) >= r.past_m and abs(lateral(p.x, p.y)) < d.width / 2:
            path = []
            node: tuple[int, int, int] | None = k
            while node is not None:
                pose, node = parent[node]
                path.append(pose)
            return path[::-1]
        moves: list[tuple[Pose2D, float]] = []
        for kappa in kappas:
            q = _arc(p, kappa, r.step_m)
            mid = _arc(p, kappa, r.step_m / 2)
            ahead = _arc(p, kappa, r.step_m + r.look_ahead_m)
            if free(mid.x, mid.y, mid.yaw) and free(q.x, q.y, q.yaw) and free(ahead.x, ahead.y, ahead.yaw):
                moves.append((q, r.step_m * (1.0 + 0.2 * abs(kappa))))
        if can_turn(p.x, p.y):
            for dth in (r.turn_step_rad, -r.turn_step_rad):
                q = Pose2D(p.x, p.y, _wrap(p.yaw + dth))
                if free(q.x, q.y, q.yaw):
                    moves.append((q, 0.1))
        for q, cost in moves:
            kq = key(q)
            gq = g + cost
            if gq < best.get(kq, math.inf):
                best[kq] = gq
                parent[kq] = (q, k)
                heapq.heappush(heap, (gq + h(q), gq, tie, q))
                tie += 1
    return None


def _starts(world: World, d: Doorway, x0: float, y0: float, yaw0: float, free: object) -> list[Pose2D]:
    """Free poses facing the doorway near (x0, y0): the point itself, else rings round it (a box
    may stand on the axis where a robot would come from)."""
    out = []
    for radius in (0.0, 0.25, 0.5, 0.75, 1.0):
        for a in [0.0] if radius == 0.0 else [i * math.pi / 6 for i in range(12)]:
            x, y = x0 + radius * math.cos(a), y0 + radius * math.sin(a)
            yaw = math.atan2(d.center[1] - y, d.center[0] - x)
            if free(x, y, yaw):  # type: ignore[operator]
                out.append(Pose2D(x, y, yaw))
        if out:
            return out
    return out


def _arc(p: Pose2D, kappa: float, ds: float) -> Pose2D:
    if kappa == 0.0:
        return Pose2D(p.x + ds * math.cos(p.yaw), p.y + ds * math.sin(p.yaw), p.yaw)
    yaw = p.yaw + ds * kappa
    return Pose2D(p.x + (math.sin(yaw) - math.sin(p.yaw)) / kappa,
                  p.y - (math.cos(yaw) - math.cos(p.yaw)) / kappa, _wrap(yaw))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))
