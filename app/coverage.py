"""Coverage routes for simulated mapping drives: every room, every doorway in both directions.

A mapping drive must cross each door both ways (the map needs both directed edges a->b and b->a,
each with its own transit set) and see each room from all sides (RoomNet training, exemplars).
``coverage_route`` plans such a drive on the world's geometry:

1. **Door order.** Every doorway gives two directed crossings; the directed multigraph of the
   rooms is then balanced (in = out everywhere), so an Euler circuit from the start room crosses
   every door exactly once in each direction and ends where it began (Hierholzer's algorithm).
   The seed shuffles the order in which each room tries its doors: other seeds, other orders.
2. **Crossings.** Each door is crossed straight along its normal: a waypoint ``far`` (up to 2 m)
   in front of the door on the source side, where the robot lines up, then one ``exit`` point
   (about 1 m) behind it. The line is shifted along the door to where it is clearest (a variant's
   box half-blocking a doorway pushes it aside). The frames of the last seconds before a door
   then face it, which is what a transit set is made of.
3. **Paths in a room.** Between crossings the robot stays in the room: A* on a 10 cm clearance
   grid of that room only (so no path sneaks through a third room), cells at least
   ``TURN_CLEARANCE_M`` from everything (the robot turns in place at every waypoint; its 0.6 x
   0.5 m footprint sweeps a 0.39 m circle), costs rising near obstacles so paths keep to the
   middle; the cell path is shortened to straight segments that keep the same clearance.
4. **Look-around.** At the first visit of each room the robot goes to a look point (nearest
   the middle for seed 0, a random open spot for other seeds) and turns once in place, slowly
   (``LOOK_RATE_RAD_S``): all four walls for RoomNet and the exemplars. The drive ends at the
   start room's look point.

``check_route`` verifies a route on the geometry alone (the footprint along every segment and
turning at every waypoint, the door crossings); driving it through the simulator is the other
check (tests/test_coverage.py).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Final

import numpy as np
import numpy.typing as npt

from app.sim_drive import Goto, Route, TwistSegment
from hal.sim.geometry import ROBOT_LENGTH_M, ROBOT_WIDTH_M, Circle, Pose2D, Shape, distance_grid
from hal.sim.world import Doorway, World, WorldError

GRID_RES_M: Final = 0.1
CLEARANCE_CAP_M: Final = 2.0  # distances beyond this do not change any decision
# Turning in place sweeps the footprint's circumcircle (0.39 m); 6 cm of margin on top.
TURN_CLEARANCE_M: Final = math.hypot(ROBOT_LENGTH_M / 2, ROBOT_WIDTH_M / 2) + 0.06
MIN_TURN_CLEARANCE_M: Final = math.hypot(ROBOT_LENGTH_M / 2, ROBOT_WIDTH_M / 2) + 0.03
# Driving straight with up to 0.3 rad of heading error (the follower's turn threshold) the
# footprint reaches 0.33 m across the line; 3 cm of margin on top.
DRIVE_CLEARANCE_M: Final = 0.36
PREFERRED_CLEARANCE_M: Final = 0.9  # A* pays extra closer than this: paths keep to the middle
FAR_APPROACH_M: Final = (2.0, 1.6, 1.3, 1.0, 0.8, 0.6)  # line up this far before a door (longest that fits)
EXIT_M: Final = (1.0, 1.2, 0.8, 1.5, 0.6)  # and drive this far through it (first that fits)
LOOK_CLEARANCE_M: Final = 0.7
LOOK_RATE_RAD_S: Final = 0.5  # slow: 10 frames per 29 degrees at 10 Hz, 12.6 s per turn


class CoverageError(WorldError):
    """No coverage route: a room cannot be reached, a door has no clear straight crossing..."""


# ------------------------------------------------------------------------------- clearance map


@dataclass(frozen=True, eq=False)
class ClearanceMap:
    """Distance from each grid cell centre to the nearest obstacle (walls, props), and its room.

    ``clearance[j, i]`` is exact (geometry, not a pixel distance transform) for the cell centred
    at ``(x0 + i*res, y0 + j*res)``, capped at ``CLEARANCE_CAP_M``; 0 outside every room.
    ``room[j, i]`` is the index in ``world.rooms`` of the room holding the centre, -1 for none.
    """

    world: World
    clearance: npt.NDArray[np.float64]
    room: npt.NDArray[np.int32]
    x0: float
    y0: float
    res: float

    @staticmethod
    def of(world: World, res: float = GRID_RES_M) -> ClearanceMap:
        x0, y0, x1, y1 = world.bounds
        xs = np.arange(x0, x1 + res / 2, res)
        ys = np.arange(y0, y1 + res / 2, res)
        room = np.full((len(ys), len(xs)), -1, dtype=np.int32)
        gx, gy = np.meshgrid(xs, ys)
        for k, r in enumerate(world.rooms):
            rx0, ry0, rx1, ry1 = r.rect
            room[(gx >= rx0) & (gx < rx1) & (gy >= ry0) & (gy < ry1) & (room < 0)] = k
        clear = np.full(room.shape, CLEARANCE_CAP_M)
        for o in world.obstacles:
            bx0, by0, bx1, by1 = o.shape.bounds()
            ii = np.nonzero((xs >= bx0 - CLEARANCE_CAP_M) & (xs <= bx1 + CLEARANCE_CAP_M))[0]
            jj = np.nonzero((ys >= by0 - CLEARANCE_CAP_M) & (ys <= by1 + CLEARANCE_CAP_M))[0]
            if len(ii) and len(jj):
                block = clear[jj[0] : jj[-1] + 1, ii[0] : ii[-1] + 1]
                np.minimum(block, distance_grid(o.shape, xs[ii], ys[jj]), out=block)
        clear[room < 0] = 0.0
        return ClearanceMap(world, clear, room, float(x0), float(y0), res)

    @cached_property
    def room_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.world.rooms)

    def index(self, x: float, y: float) -> tuple[int, int] | None:
        i, j = round((x - self.x0) / self.res), round((y - self.y0) / self.res)
        if 0 <= j < self.clearance.shape[0] and 0 <= i < self.clearance.shape[1]:
            return j, i
        return None

    def point(self, j: int, i: int) -> tuple[float, float]:
        return self.x0 + i * self.res, self.y0 + j * self.res

    @cached_property
    def _obstacle_bounds(self) -> npt.NDArray[np.float64]:
        return np.array([o.shape.bounds() for o in self.world.obstacles], dtype=np.float64).reshape(-1, 4)

    def exact_clearance(
        self, xs: npt.NDArray[np.float64], ys: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        """Exact clearance of points from the geometry (capped; 0 outside every room)."""
        out = np.full(xs.shape, CLEARANCE_CAP_M)
        b = self._obstacle_bounds
        cap = CLEARANCE_CAP_M
        near = (b[:, 0] - cap < xs.max()) & (b[:, 2] + cap > xs.min())
        near &= (b[:, 1] - cap < ys.max()) & (b[:, 3] + cap > ys.min())
        for k in np.nonzero(near)[0]:
            np.minimum(out, _shape_distance(self.world.obstacles[int(k)].shape, xs, ys), out=out)
        inside = np.array(
            [self.world.room_at(float(x), float(y)) is not None for x, y in zip(xs, ys, strict=True)]
        )
        return np.where(inside, out, 0.0)

    def at(self, x: float, y: float) -> float:
        """Exact clearance of one point (not of its cell)."""
        return float(self.exact_clearance(np.array([x]), np.array([y]))[0])

    def grid_clearance(
        self, xs: npt.NDArray[np.float64], ys: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        """Clearance of points from their nearest cell, less the most a point can be off its cell
        centre (res / sqrt 2): never more than the exact value, fast for many points."""
        i = np.clip(np.rint((xs - self.x0) / self.res).astype(int), 0, self.clearance.shape[1] - 1)
        j = np.clip(np.rint((ys - self.y0) / self.res).astype(int), 0, self.clearance.shape[0] - 1)
        return np.maximum(self.clearance[j, i] - self.res / math.sqrt(2.0), 0.0)

    def segment_clearance(
        self, a: tuple[float, float], b: tuple[float, float], step: float = 0.05, exact: bool = False
    ) -> float:
        """The least clearance of points along a-b, every ``step`` metres (``exact``: from the
        geometry, slower; else the conservative grid value)."""
        n = max(1, math.ceil(math.dist(a, b) / step))
        f = np.linspace(0.0, 1.0, n + 1)
        xs, ys = a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f
        return float((self.exact_clearance(xs, ys) if exact else self.grid_clearance(xs, ys)).min())


def _shape_distance(
    shape: Shape, xs: npt.NDArray[np.float64], ys: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Distance from each point (xs[k], ys[k]) to ``shape`` (0 inside)."""
    if isinstance(shape, Circle):
        return np.maximum(np.hypot(xs - shape.cx, ys - shape.cy) - shape.r, 0.0)
    (ux, uy), (vx, vy) = shape.axes()
    dx, dy = xs - shape.cx, ys - shape.cy
    u = np.abs(dx * ux + dy * uy) - shape.hx
    v = np.abs(dx * vx + dy * vy) - shape.hy
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))


# ------------------------------------------------------------------------------------ A* paths

_NEIGHBOURS: Final = tuple((dj, di) for dj in (-1, 0, 1) for di in (-1, 0, 1) if dj or di)


def plan_in_room(
    cmap: ClearanceMap,
    room: str,
    start: tuple[float, float],
    goal: tuple[float, float],
    min_clearance: float = TURN_CLEARANCE_M,
) -> list[tuple[float, float]]:
    """Waypoints from ``start`` to ``goal`` (both included) staying in ``room``, every segment
    at least ``min_clearance`` from obstacles; tries ``MIN_TURN_CLEARANCE_M`` before failing."""
    for level in dict.fromkeys((min_clearance, MIN_TURN_CLEARANCE_M)):
        cells = _astar(cmap, cmap.room_names.index(room), start, goal, level)
        if cells is not None:
            return _shorten(cmap, start, goal, cells, level)
    raise CoverageError(
        f"{cmap.world.name}: room '{room}': no path from ({start[0]:.2f}, {start[1]:.2f}) to "
        f"({goal[0]:.2f}, {goal[1]:.2f}) with {MIN_TURN_CLEARANCE_M:.2f} m clearance"
    )


def _astar(
    cmap: ClearanceMap, room: int, start: tuple[float, float], goal: tuple[float, float], level: float
) -> list[tuple[int, int]] | None:
    s, g = cmap.index(*start), cmap.index(*goal)
    if s is None or g is None:
        return None
    allowed = (cmap.room == room) & (cmap.clearance >= level)
    allowed[s] = allowed[g] = True  # the end points themselves are checked by their callers
    rows, cols = allowed.shape
    res = cmap.res
    best = {s: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    queue = [(0.0, 0.0, s)]
    while queue:
        _, cost, cell = heapq.heappop(queue)
        if cell == g:
            path = [cell]
            while path[-1] in parent:
                path.append(parent[path[-1]])
            return path[::-1]
        if cost > best.get(cell, math.inf):
            continue
        j, i = cell
        for dj, di in _NEIGHBOURS:
            nj, ni = j + dj, i + di
            if not (0 <= nj < rows and 0 <= ni < cols and allowed[nj, ni]):
                continue
            # Near obstacles a metre costs up to 4 m: the path keeps to the middle of passages.
            near = max(0.0, PREFERRED_CLEARANCE_M - float(cmap.clearance[nj, ni])) / PREFERRED_CLEARANCE_M
            new = cost + res * math.hypot(dj, di) * (1.0 + 3.0 * near)
            if new < best.get((nj, ni), math.inf):
                best[(nj, ni)] = new
                parent[(nj, ni)] = cell
                h = res * math.hypot(g[0] - nj, g[1] - ni)
                heapq.heappush(queue, (new + h, new, (nj, ni)))
    return None


def _shorten(
    cmap: ClearanceMap,
    start: tuple[float, float],
    goal: tuple[float, float],
    cells: list[tuple[int, int]],
    level: float,
) -> list[tuple[float, float]]:
    """String pulling: from each kept point, go on along the cell path while the straight line
    from it keeps clearance ``level``; the last point that does is the next waypoint."""
    points = [start, *(cmap.point(j, i) for j, i in cells[1:-1]), goal]
    out = [start]
    k = 0
    while k < len(points) - 1:
        nxt = k + 1
        while nxt + 1 < len(points) and cmap.segment_clearance(points[k], points[nxt + 1]) >= level:
            nxt += 1
        out.append(points[nxt])
        k = nxt
    return out


# ------------------------------------------------------------------------------- door crossings


@dataclass(frozen=True, slots=True)
class DoorPass:
    """How one door is crossed from ``src`` to ``dst``: line up at ``far``, drive to ``exit``."""

    door: str
    src: str
    dst: str
    far: tuple[float, float]
    exit: tuple[float, float]
    clearance: float  # least clearance along far -> exit


def plan_door_pass(cmap: ClearanceMap, door: Doorway, src: str) -> DoorPass:
    """The straight crossing of ``door`` from ``src``: a line along its normal, shifted along the
    door to where it is clear (comfortably clear first), with the longest line-up distance that
    fits in ``src`` and an exit distance that fits beyond it."""
    dst = door.rooms[1] if src == door.rooms[0] else door.rooms[0]
    sign = 1.0 if src == door.rooms[0] else -1.0
    nx_, ny_ = sign * door.normal[0], sign * door.normal[1]  # from src toward dst
    tx, ty = -ny_, nx_

    def at(t: float, d: float) -> tuple[float, float]:
        return door.center[0] + t * tx + d * nx_, door.center[1] + t * ty + d * ny_

    options = []
    for t in np.arange(-door.width / 2, door.width / 2 + 1e-9, 0.05):
        passage = cmap.segment_clearance(at(t, -0.6), at(t, 0.6), exact=True)
        if passage < DRIVE_CLEARANCE_M:
            continue
        far = _fit(cmap, src, [(d, at(t, -d)) for d in FAR_APPROACH_M], at(t, -0.6))
        exit_ = _fit(cmap, dst, [(d, at(t, d)) for d in EXIT_M], at(t, 0.6))
        if far is not None and exit_ is not None:
            # comfortable passage first, then the longest straight approach, then the clearest line
            options.append(
                ((passage >= TURN_CLEARANCE_M, far[0], round(passage, 2), -abs(t)), far[1], exit_[1])
            )
    where = f"{cmap.world.name}: door '{door.name}' ({src} -> {dst})"
    if not options:
        raise CoverageError(
            f"{where}: no straight line through it with {DRIVE_CLEARANCE_M:.2f} m clearance and room "
            "on both sides to line up"
        )
    _, far_point, exit_point = max(options, key=lambda o: o[0])
    clearance = cmap.segment_clearance(far_point, exit_point, exact=True)
    if clearance < DRIVE_CLEARANCE_M:  # the grid is conservative: this would be a bug
        raise CoverageError(f"{where}: the chosen line has only {clearance:.2f} m clearance")
    return DoorPass(door.name, src, dst, far_point, exit_point, clearance)


def _fit(
    cmap: ClearanceMap,
    room: str,
    candidates: list[tuple[float, tuple[float, float]]],
    door_side: tuple[float, float],
) -> tuple[float, tuple[float, float]] | None:
    """The first (distance, point) in ``room`` where the robot can turn, with a clear line to the door."""
    for d, p in candidates:
        if cmap.world.room_at(*p) != room:
            continue
        if cmap.at(*p) < TURN_CLEARANCE_M:
            continue
        if cmap.segment_clearance(p, door_side, exact=True) >= DRIVE_CLEARANCE_M:
            return d, p
    return None


def door_order(world: World, start_room: str, seed: int = 0) -> list[tuple[Doorway, str, str]]:
    """(door, from, to) for every door in both directions: an Euler circuit from ``start_room``.

    Hierholzer's algorithm; the seed shuffles which unused door each room tries next.
    """
    rng = np.random.default_rng(seed)
    unused: dict[str, list[tuple[Doorway, str]]] = {r.name: [] for r in world.rooms}
    for d in world.doorways:
        a, b = d.rooms
        unused[a].append((d, b))
        unused[b].append((d, a))
    reached = {start_room}
    frontier = [start_room]
    while frontier:
        room = frontier.pop()
        for _, other in unused[room]:
            if other not in reached:
                reached.add(other)
                frontier.append(other)
    cut = sorted(set(unused) - reached)
    if cut:
        raise CoverageError(f"{world.name}: rooms {', '.join(cut)} cannot be reached through doors")
    for room in unused:
        unused[room] = [unused[room][int(k)] for k in rng.permutation(len(unused[room]))]
    # Walk unused crossings until stuck; each dead end closes a sub-circuit, spliced in reverse.
    stack: list[tuple[str, tuple[Doorway, str, str] | None]] = [(start_room, None)]
    circuit: list[tuple[Doorway, str, str]] = []
    while stack:
        room, arc = stack[-1]
        if unused[room]:
            door, dst = unused[room].pop()
            stack.append((dst, (door, room, dst)))
        else:
            stack.pop()
            if arc is not None:
                circuit.append(arc)
    return circuit[::-1]


# ------------------------------------------------------------------------------- look points


def look_point(cmap: ClearanceMap, room: str, seed: int = 0) -> tuple[float, float]:
    """Where to turn around in ``room``: the open spot nearest its middle (seed 0), else a random
    open spot (clearance at least ``LOOK_CLEARANCE_M``, or 80 % of the room's best)."""
    k = cmap.room_names.index(room)
    inside = cmap.room == k
    best = float(cmap.clearance[inside].max()) if inside.any() else 0.0
    if best < TURN_CLEARANCE_M:
        raise CoverageError(f"{cmap.world.name}: room '{room}': nowhere to turn in place")
    js, is_ = np.nonzero(inside & (cmap.clearance >= min(LOOK_CLEARANCE_M, 0.8 * best)))
    points = [cmap.point(int(j), int(i)) for j, i in zip(js, is_, strict=True)]
    if seed == 0:
        cx, cy = cmap.world.room(room).center
        return min(points, key=lambda p: (math.hypot(p[0] - cx, p[1] - cy), p))
    rng = np.random.default_rng([seed, k])
    return points[int(rng.integers(len(points)))]


# ----------------------------------------------------------------------------------- the route


def look_around(rate_rad_s: float = LOOK_RATE_RAD_S) -> TwistSegment:
    """One full turn in place, counter-clockwise."""
    return TwistSegment(0.0, rate_rad_s, 2.0 * math.pi / rate_rad_s)


def resolve_start(world: World, start: str | Pose2D | None) -> Pose2D:
    return start if isinstance(start, Pose2D) else world.start(start)


def coverage_route(
    world: World,
    *,
    start: str | Pose2D | None = None,
    seed: int = 0,
    look_around_rate: float = LOOK_RATE_RAD_S,
) -> Route:
    """A drive from ``start`` (a start pose name, a pose, or the world's first start pose) that
    visits every room, crosses every door in both directions, straight along its normal, and
    turns once in place in every room. ``route.points`` are its waypoints. See the module doc."""
    pose = resolve_start(world, start)
    start_room = world.room_at(pose.x, pose.y)
    if start_room is None:
        raise CoverageError(f"{world.name}: start ({pose.x:.2f}, {pose.y:.2f}) is outside every room")
    cmap = ClearanceMap.of(world)
    looks = {r.name: look_point(cmap, r.name, seed) for r in world.rooms}
    builder = _RouteBuilder(cmap, (pose.x, pose.y), start_room, look_around_rate)
    builder.look(looks[start_room])
    for d, a, b in door_order(world, start_room, seed):
        builder.cross(plan_door_pass(cmap, d, a))
        if b not in builder.looked:
            builder.look(looks[b])
    builder.goto_in_room(looks[start_room])
    name = f"coverage {world.name}{'/' + world.variant if world.variant else ''} seed {seed}"
    return Route(tuple(builder.legs), name=name)


@dataclass
class _RouteBuilder:
    cmap: ClearanceMap
    here: tuple[float, float]
    room: str
    rate: float
    legs: list[Goto | TwistSegment] = field(default_factory=list)
    looked: set[str] = field(default_factory=set)

    def goto_in_room(self, target: tuple[float, float]) -> None:
        if math.dist(self.here, target) < 1e-6:
            return
        path = plan_in_room(self.cmap, self.room, self.here, target)
        self.legs += [Goto(x, y) for x, y in path[1:]]
        self.here = target

    def look(self, point: tuple[float, float]) -> None:
        self.goto_in_room(point)
        self.legs.append(look_around(self.rate))
        self.looked.add(self.room)

    def cross(self, p: DoorPass) -> None:
        if p.src != self.room:
            raise CoverageError(f"route: crossing {p.door} from {p.src} while in {self.room}")
        self.goto_in_room(p.far)
        self.legs.append(Goto(*p.exit))
        self.here, self.room = p.exit, p.dst


# ---------------------------------------------------------------------------- checking a route


@dataclass(frozen=True, slots=True)
class RouteCrossing:
    door: str  # "" when the rooms changed away from any door (a route through a wall)
    src: str
    dst: str


@dataclass(frozen=True)
class RouteCheck:
    """What a route does on the world's geometry, driven ideally (straight segments, turns in place)."""

    crossings: tuple[RouteCrossing, ...]
    rooms: tuple[str, ...]  # rooms in visiting order, deduplicated consecutive
    length_m: float
    min_clearance_m: float  # least clearance of the footprint centre along the segments
    problems: tuple[str, ...]  # footprint collisions, crossings away from doors

    def directions(self) -> set[tuple[str, str, str]]:
        return {(c.door, c.src, c.dst) for c in self.crossings}

    def missing_directions(self, world: World) -> list[str]:
        """Door directions the route never crosses, as "door: a -> b"."""
        seen = self.directions()
        return [
            f"{d.name}: {a} -> {b}"
            for d in world.doorways
            for a, b in (d.rooms, d.rooms[::-1])
            if (d.name, a, b) not in seen
        ]


def check_route(
    world: World, route: Route, start: str | Pose2D | None = None, step_m: float = 0.05
) -> RouteCheck:
    """Walk the route's waypoints from ``start`` as an ideal robot would (turn in place to face the
    next waypoint, drive straight to it): footprint free everywhere, each room change a door."""
    pose = resolve_start(world, start)
    cmap = ClearanceMap.of(world)
    here = (pose.x, pose.y)
    room = world.room_at(*here) or ""
    rooms, crossings, problems = [room], [], []
    length, least = 0.0, math.inf
    yaw = pose.yaw
    for target in route.points:
        if math.dist(here, target) < 1e-9:
            continue
        heading = math.atan2(target[1] - here[1], target[0] - here[0])
        for a in np.linspace(yaw, yaw + _wrap(heading - yaw), 9):  # the turn in place
            if not world.footprint_free(Pose2D(here[0], here[1], float(a))):
                problems.append(f"turning at ({here[0]:.2f}, {here[1]:.2f}) hits something")
                break
        n = max(1, math.ceil(math.dist(here, target) / step_m))
        least = min(least, cmap.segment_clearance(here, target, step=step_m, exact=True))
        for k in range(1, n + 1):
            p = (here[0] + (target[0] - here[0]) * k / n, here[1] + (target[1] - here[1]) * k / n)
            if not world.footprint_free(Pose2D(p[0], p[1], heading)):
                problems.append(
                    f"segment to ({target[0]:.2f}, {target[1]:.2f}) hits at ({p[0]:.2f}, {p[1]:.2f})"
                )
                break
            now = world.room_at(*p) or ""
            if now != room:
                door = _door_at(world, room, now, p)
                if not door:
                    problems.append(f"{room} -> {now} at ({p[0]:.2f}, {p[1]:.2f}) is not through a door")
                crossings.append(RouteCrossing(door, room, now))
                room = now
                if rooms[-1] != room:
                    rooms.append(room)
        length += math.dist(here, target)
        here, yaw = target, heading
    return RouteCheck(tuple(crossings), tuple(rooms), length, least, tuple(problems))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _door_at(world: World, a: str, b: str, p: tuple[float, float], within_m: float = 0.3) -> str:
    """The door joining rooms a and b whose gap holds ``p`` (within ``within_m`` of its line)."""
    for d in world.doorways:
        if set(d.rooms) != {a, b}:
            continue
        off_x, off_y = p[0] - d.center[0], p[1] - d.center[1]
        along = abs(-off_x * d.normal[1] + off_y * d.normal[0])
        across = abs(off_x * d.normal[0] + off_y * d.normal[1])
        if along <= d.width / 2 and across <= within_m:
            return d.name
    return ""


def nearest_door(world: World, a: str, b: str, x: float, y: float) -> str:
    """The door joining a and b nearest (x, y), "" when no door joins them."""
    doors = [d for d in world.doorways if set(d.rooms) == {a, b}]
    if not doors:
        return ""
    return min(doors, key=lambda d: math.hypot(x - d.center[0], y - d.center[1])).name


__all__ = [
    "DRIVE_CLEARANCE_M",
    "TURN_CLEARANCE_M",
    "ClearanceMap",
    "CoverageError",
    "DoorPass",
    "RouteCheck",
    "RouteCrossing",
    "check_route",
    "coverage_route",
    "door_order",
    "look_around",
    "look_point",
    "nearest_door",
    "plan_door_pass",
    "plan_in_room",
    "resolve_start",
]
