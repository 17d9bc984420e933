"""The simulated world: rooms, doorways, wall styles, posters, props, start poses, variants.

A world is a TOML (or JSON) file, documented in docs/world-format.md. This module holds the file
model as frozen dataclasses and answers the questions mapping and test code ask: which room is
this point in, which doors connect which rooms, is this place free for the robot. Validation
(every error a WorldError naming the file and the element) is in hal.sim.world_check, loading
and saving (load -> save -> load gives an equal object) in hal.sim.world_io; both are
re-exported here.

Walls are derived, not written: every room edge is a wall; where two rooms touch the edge is a
shared wall, and a door is a gap in a shared wall. Each room owns the inner half of its walls, so
the two faces of a shared wall carry the two rooms' own textures.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import networkx as nx
import numpy as np

from hal.sim.geometry import (
    PASSAGE_RADIUS_M,
    Circle,
    Pose2D,
    Rect,
    Shape,
    distance_grid,
    footprint,
    overlaps,
)
from hal.types import HalConfigError

WORLDS_DIR = Path(__file__).with_name("worlds")
SIDES = ("north", "south", "east", "west")
_TOL = 1e-6
MIN_DOOR_WIDTH_M = 0.8


class WorldError(HalConfigError):
    """A world file is malformed or describes an impossible world. The message names the element."""


# ------------------------------------------------------------------------------- file model


@dataclass(frozen=True)
class Room:
    """An axis-aligned room ``rect = (x0, y0, x1, y1)`` in metres, walls on all four edges."""

    name: str
    rect: tuple[float, float, float, float]
    style: str
    seed: int
    label: str = ""  # a human name for plans ("Loading dock"); empty = use ``name``

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.rect
        return (x0 + x1) / 2, (y0 + y1) / 2

    def contains(self, x: float, y: float) -> bool:
        """Half-open [x0, x1) x [y0, y1): a point on a shared wall belongs to exactly one room."""
        x0, y0, x1, y1 = self.rect
        return x0 <= x < x1 and y0 <= y < y1


@dataclass(frozen=True)
class Door:
    """A doorway: a gap of ``width`` metres centred at ``at`` on a wall shared by two rooms."""

    name: str
    at: tuple[float, float]
    width: float


@dataclass(frozen=True)
class Poster:
    """A textured board on a room's wall. ``along`` = centre, metres from the wall's left end as
    seen from inside the room; ``z`` = centre height; ``size`` = (width, height)."""

    name: str
    room: str
    wall: str
    along: float
    seed: int
    z: float = 1.0
    size: tuple[float, float] = (1.0, 0.75)
    covered: bool = False  # hidden behind a plain sheet (set by a variant's ``cover``)


@dataclass(frozen=True)
class Shelf:
    """A pallet rack: footprint ``size = (length, depth, height)`` centred at ``at``; boxes on its
    ``levels`` are drawn from ``seed``."""

    name: str
    at: tuple[float, float]
    size: tuple[float, float, float]
    seed: int
    yaw_deg: float = 0.0
    levels: int = 4


@dataclass(frozen=True)
class Pillar:
    name: str
    at: tuple[float, float]
    radius: float = 0.2


@dataclass(frozen=True)
class Box:
    """A box on the floor, ``size = (sx, sy, sz)``; its colour comes from ``seed``."""

    name: str
    at: tuple[float, float]
    size: tuple[float, float, float]
    seed: int = 0
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Marking:
    """A painted floor line from ``start`` to ``end``: seen by the camera, not an obstacle."""

    name: str
    start: tuple[float, float]
    end: tuple[float, float]
    width: float = 0.1
    color: tuple[int, int, int] = (230, 190, 30)


@dataclass(frozen=True)
class Light:
    """A directional light (no position, no shadows): ``direction`` it shines toward."""

    direction: tuple[float, float, float]
    intensity: float


@dataclass(frozen=True)
class Lighting:
    ambient: float = 0.35
    headlight: float = 0.35  # a light at the camera: keeps every wall lit whatever its normal
    lights: tuple[Light, ...] = (Light((0.4, 0.3, -1.0), 0.4), Light((-0.3, -0.5, -0.6), 0.25))

    def scaled(self, factor: float) -> Lighting:
        return Lighting(
            self.ambient * factor,
            self.headlight * factor,
            tuple(Light(li.direction, li.intensity * factor) for li in self.lights),
        )


@dataclass(frozen=True)
class StartPose:
    name: str
    at: tuple[float, float]
    yaw_deg: float = 0.0

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.at[0], self.at[1], math.radians(self.yaw_deg))


@dataclass(frozen=True)
class Tour:
    """A scripted drive: waypoints joined by straight segments, from the start pose ``start``.

    Validated in the base scene: every segment keeps the robot's half width plus a margin clear
    of everything, and every waypoint leaves room to turn in place. Mapping drives and route
    tests follow tours with a simple waypoint follower.
    """

    name: str
    start: str
    points: tuple[tuple[float, float], ...]
    description: str = ""


@dataclass(frozen=True)
class Move:
    """A variant's move of a box, pillar or shelf to ``at`` (and ``yaw_deg`` if given)."""

    name: str
    at: tuple[float, float]
    yaw_deg: float | None = None


@dataclass(frozen=True)
class Variant:
    """A named scene change applied on top of the base world."""

    name: str
    description: str = ""
    move: tuple[Move, ...] = ()
    add_boxes: tuple[Box, ...] = ()
    add_pillars: tuple[Pillar, ...] = ()
    remove: tuple[str, ...] = ()  # posters, boxes, pillars, shelves, markings
    cover: tuple[str, ...] = ()  # posters
    light_scale: float = 1.0
    lighting: Lighting | None = None  # replaces the world's lighting (before light_scale)


# --------------------------------------------------------------------------- derived geometry


@dataclass(frozen=True)
class WallPiece:
    """One box of wall owned by ``room`` on ``side``: its floor-plan rectangle, its height range,
    and the stretch ``s0..s1`` of the side's face it covers (metres from the face's left end as
    seen from the room), which is the stretch of the side texture it shows."""

    room: str
    side: str
    rect: Rect
    z0: float
    z1: float
    s0: float
    s1: float

    @property
    def name(self) -> str:
        return f"wall {self.room}/{self.side}"


@dataclass(frozen=True)
class SideFrame:
    """Where a room's side lies: the face's left end, the viewer-right direction along it, the
    inward normal, the face length, and the coordinate along the wall line (x or y)."""

    left: tuple[float, float]
    right: tuple[float, float]
    normal: tuple[float, float]
    length: float

    def point(self, s: float, inset: float = 0.0) -> tuple[float, float]:
        """World point ``s`` metres from the left end, ``inset`` metres in front of the face."""
        return (
            self.left[0] + s * self.right[0] + inset * self.normal[0],
            self.left[1] + s * self.right[1] + inset * self.normal[1],
        )

    def s_of(self, x: float, y: float) -> float:
        return (x - self.left[0]) * self.right[0] + (y - self.left[1]) * self.right[1]


@dataclass(frozen=True)
class Doorway:
    """A door with what the file leaves implicit: the two rooms it joins and its direction."""

    name: str
    center: tuple[float, float]
    width: float
    rooms: tuple[str, str]  # (a, b) sorted by name
    normal: tuple[float, float]  # unit vector across the doorway, from rooms[0] toward rooms[1]

    def approach_point(self, room: str, distance: float = 1.0) -> tuple[float, float]:
        """A point ``distance`` metres in front of the doorway on ``room``'s side."""
        sign = -1.0 if room == self.rooms[0] else 1.0
        d = sign * distance
        return self.center[0] + d * self.normal[0], self.center[1] + d * self.normal[1]


@dataclass(frozen=True)
class Obstacle:
    """Something the robot can hit, as a floor-plan shape; ``name`` names it in messages."""

    name: str
    kind: str  # "wall" | "poster" | "shelf" | "pillar" | "box"
    shape: Shape


@dataclass(frozen=True)
class FreeGrid:
    """Free space on a grid: ``free[j, i]`` is the cell centred at (x0 + i*res, y0 + j*res)."""

    free: np.ndarray
    x0: float
    y0: float
    resolution: float
    clearance: float

    def index(self, x: float, y: float) -> tuple[int, int] | None:
        i, j = round((x - self.x0) / self.resolution), round((y - self.y0) / self.resolution)
        if 0 <= j < self.free.shape[0] and 0 <= i < self.free.shape[1]:
            return j, i
        return None

    def is_free(self, x: float, y: float) -> bool:
        ij = self.index(x, y)
        return ij is not None and bool(self.free[ij])


# ------------------------------------------------------------------------------------- world


@dataclass(frozen=True)
class World:
    name: str
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...] = ()
    posters: tuple[Poster, ...] = ()
    shelves: tuple[Shelf, ...] = ()
    pillars: tuple[Pillar, ...] = ()
    boxes: tuple[Box, ...] = ()
    markings: tuple[Marking, ...] = ()
    starts: tuple[StartPose, ...] = ()
    tours: tuple[Tour, ...] = ()
    variants: tuple[Variant, ...] = ()
    lighting: Lighting = field(default_factory=Lighting)
    description: str = ""
    wall_height: float = 2.5
    wall_thickness: float = 0.2
    door_height: float = 2.1
    # simulated seconds an evaluation episode gets by default (`roomnav eval missions --max-time`):
    # the world's size sets how long a mission may take
    mission_time_s: float = 400.0
    variant: str = ""  # the variant applied to this world, "" for the base scene

    # ------------------------------------------------------------------------- look-ups

    def room(self, name: str) -> Room:
        for r in self.rooms:
            if r.name == name:
                return r
        raise KeyError(f"world {self.name!r} has no room {name!r}")

    def room_at(self, x: float, y: float) -> str | None:
        """The room containing (x, y), or None outside every room."""
        for r in self.rooms:
            if r.contains(x, y):
                return r.name
        return None

    def start(self, name: str | None = None) -> Pose2D:
        """A named start pose (the first one when ``name`` is None)."""
        if not self.starts:
            raise WorldError(f"{self.name}: the world has no start poses")
        if name is None:
            return self.starts[0].pose
        for s in self.starts:
            if s.name == name:
                return s.pose
        valid = ", ".join(s.name for s in self.starts)
        raise WorldError(f"{self.name}: no start pose {name!r} (valid: {valid})")

    def tour(self, name: str) -> Tour:
        for t in self.tours:
            if t.name == name:
                return t
        valid = ", ".join(t.name for t in self.tours) or "none"
        raise WorldError(f"{self.name}: no tour {name!r} (valid: {valid})")

    def variant_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.variants)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        xs0, ys0, xs1, ys1 = zip(*(r.rect for r in self.rooms), strict=True)
        return min(xs0), min(ys0), max(xs1), max(ys1)

    # --------------------------------------------------------------------- derived geometry

    def side_frame(self, room: str, side: str) -> SideFrame:
        x0, y0, x1, y1 = self.room(room).rect
        h = self.wall_thickness / 2
        if side == "north":
            return SideFrame((x0, y1 - h), (1.0, 0.0), (0.0, -1.0), x1 - x0)
        if side == "south":
            return SideFrame((x1, y0 + h), (-1.0, 0.0), (0.0, 1.0), x1 - x0)
        if side == "east":
            return SideFrame((x1 - h, y1 - h), (0.0, -1.0), (-1.0, 0.0), y1 - y0 - 2 * h)
        if side == "west":
            return SideFrame((x0 + h, y0 + h), (0.0, 1.0), (1.0, 0.0), y1 - y0 - 2 * h)
        raise KeyError(side)

    @cached_property
    def doorways(self) -> tuple[Doorway, ...]:
        """Doors with the rooms they join (the true room adjacency). Assumes a valid world."""
        out = []
        for d in self.doors:
            hits = rooms_on_line(self, d.at)
            if len(hits) != 2:
                continue
            (ra, sa), (rb, _) = sorted(hits)
            nx_, ny_ = self.side_frame(ra, sa).normal
            out.append(Doorway(d.name, d.at, d.width, (ra, rb), (-nx_, -ny_)))
        return tuple(out)

    def doorway(self, name: str) -> Doorway:
        for d in self.doorways:
            if d.name == name:
                return d
        raise KeyError(f"world {self.name!r} has no door {name!r}")

    def doors_of(self, room: str) -> tuple[Doorway, ...]:
        return tuple(d for d in self.doorways if room in d.rooms)

    def adjacency(self) -> dict[str, set[str]]:
        adj: dict[str, set[str]] = {r.name: set() for r in self.rooms}
        for d in self.doorways:
            a, b = d.rooms
            adj[a].add(b)
            adj[b].add(a)
        return adj

    def graph(self) -> nx.Graph[str]:
        """Rooms as nodes, one edge per pair of rooms joined by a door (``door`` attribute)."""
        g: nx.Graph[str] = nx.Graph()
        for r in self.rooms:
            g.add_node(r.name, center=r.center, style=r.style)
        for d in self.doorways:
            g.add_edge(*d.rooms, door=d.name, center=d.center)
        return g

    def door_gaps(self, room: str, side: str) -> list[tuple[float, float, str]]:
        """Door gaps on a side as (s0, s1, door name) in the side's face coordinate."""
        frame = self.side_frame(room, side)
        gaps = []
        for d in self.doors:
            for r, s in rooms_on_line(self, d.at):
                if r == room and s == side:
                    c = frame.s_of(*d.at)
                    gaps.append((c - d.width / 2, c + d.width / 2, d.name))
        return sorted(gaps)

    @cached_property
    def walls(self) -> tuple[WallPiece, ...]:
        """Every wall box (full-height pieces between doors, and lintels over doors)."""
        pieces: list[WallPiece] = []
        h = self.wall_thickness / 2
        for room in self.rooms:
            for side in SIDES:
                frame = self.side_frame(room.name, side)
                gaps = self.door_gaps(room.name, side)
                s = 0.0
                spans: list[tuple[float, float, float, float]] = []
                for g0, g1, _ in gaps:
                    spans.append((s, g0, 0.0, self.wall_height))
                    spans.append((g0, g1, self.door_height, self.wall_height))
                    s = g1
                spans.append((s, frame.length, 0.0, self.wall_height))
                for s0, s1, z0, z1 in spans:
                    if s1 - s0 <= _TOL:
                        continue
                    a, b = frame.point(s0, -h / 2), frame.point(s1, -h / 2)
                    cx, cy = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
                    half = (s1 - s0) / 2
                    along_x = frame.right[0] != 0.0
                    rect = Rect(cx, cy, half, h / 2) if along_x else Rect(cx, cy, h / 2, half)
                    pieces.append(WallPiece(room.name, side, rect, z0, z1, s0, s1))
        return tuple(pieces)

    @cached_property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """Everything the robot can hit, as floor-plan shapes."""
        obs = [Obstacle(w.name, "wall", w.rect) for w in self.walls if w.z0 < 0.5]
        for p in self.posters:
            obs.append(Obstacle(f"poster '{p.name}'", "poster", poster_rect(self, p)))
        for s in self.shelves:
            obs.append(Obstacle(f"shelf '{s.name}'", "shelf", shelf_rect(s)))
        for pi in self.pillars:
            obs.append(Obstacle(f"pillar '{pi.name}'", "pillar", Circle(pi.at[0], pi.at[1], pi.radius)))
        for b in self.boxes:
            obs.append(Obstacle(f"box '{b.name}'", "box", box_rect(b)))
        return tuple(obs)

    @cached_property
    def _obstacle_bounds(self) -> np.ndarray:
        return np.array([o.shape.bounds() for o in self.obstacles], dtype=np.float64).reshape(-1, 4)

    # ----------------------------------------------------------------------- free space

    def collision(self, shape: Shape, kinds: Iterable[str] | None = None) -> Obstacle | None:
        """The first obstacle ``shape`` overlaps (broad phase on bounding boxes, then exact)."""
        bx0, by0, bx1, by1 = shape.bounds()
        b = self._obstacle_bounds
        cand = np.nonzero((b[:, 0] < bx1) & (b[:, 2] > bx0) & (b[:, 1] < by1) & (b[:, 3] > by0))[0]
        allowed = set(kinds) if kinds is not None else None
        for i in cand:
            o = self.obstacles[int(i)]
            if (allowed is None or o.kind in allowed) and overlaps(shape, o.shape):
                return o
        return None

    def inside_rooms(self, shape: Shape) -> bool:
        """True when every corner of the shape's bounding box lies in some room."""
        x0, y0, x1, y1 = shape.bounds()
        return all(self.room_at(x, y) is not None for x, y in ((x0, y0), (x1, y0), (x0, y1), (x1, y1)))

    def is_free(self, x: float, y: float, clearance: float = 0.0) -> bool:
        """True when a disc of radius ``clearance`` at (x, y) is inside the rooms and hits nothing."""
        disc = Circle(x, y, max(clearance, 1e-6))
        return self.room_at(x, y) is not None and self.collision(disc) is None

    def footprint_free(self, pose: Pose2D, length: float | None = None, width: float | None = None) -> bool:
        fp = footprint(pose) if length is None or width is None else footprint(pose, length, width)
        return self.room_at(pose.x, pose.y) is not None and self.collision(fp) is None

    def probe_point(self, room: str, clearance: float = 0.6) -> tuple[float, float]:
        """The free point nearest the room's centre (rings of 0.25 m): where to stand to look
        around a room, for contact sheets and tests."""
        r = self.room(room)
        cx, cy = r.center
        for radius in np.arange(0.0, max(r.rect[2] - r.rect[0], r.rect[3] - r.rect[1]), 0.25):
            for a in np.linspace(0.0, 2 * math.pi, 16, endpoint=False):
                x, y = cx + radius * math.cos(a), cy + radius * math.sin(a)
                if self.room_at(x, y) == room and self.is_free(x, y, clearance):
                    return float(x), float(y)
        raise WorldError(f"{self.name}: room '{room}': no free point with {clearance} m clearance")

    def free_grid(self, resolution: float = 0.05, clearance: float = PASSAGE_RADIUS_M) -> FreeGrid:
        """Cells whose centre is at least ``clearance`` from every obstacle and inside a room."""
        x0, y0, x1, y1 = self.bounds
        xs = np.arange(x0, x1 + resolution / 2, resolution)
        ys = np.arange(y0, y1 + resolution / 2, resolution)
        free = np.zeros((len(ys), len(xs)), dtype=bool)
        for r in self.rooms:
            rx0, ry0, rx1, ry1 = r.rect
            free[np.ix_((ys >= ry0) & (ys <= ry1), (xs >= rx0) & (xs <= rx1))] = True
        for o in self.obstacles:
            bx0, by0, bx1, by1 = o.shape.bounds()
            ii = np.nonzero((xs >= bx0 - clearance) & (xs <= bx1 + clearance))[0]
            jj = np.nonzero((ys >= by0 - clearance) & (ys <= by1 + clearance))[0]
            if len(ii) == 0 or len(jj) == 0:
                continue
            d = distance_grid(o.shape, xs[ii], ys[jj])
            free[jj[0] : jj[-1] + 1, ii[0] : ii[-1] + 1] &= d >= clearance
        return FreeGrid(free, float(x0), float(y0), resolution, clearance)

    def blocked_doors(self, clearance: float = PASSAGE_RADIUS_M) -> list[str]:
        """Doors the robot cannot get through: no free cell on the doorway line connects the
        main free areas of its two rooms."""
        grid = self.free_grid(0.05, clearance)
        _, labels = cv2.connectedComponents(grid.free.astype(np.uint8), connectivity=8)
        res = grid.resolution
        main: dict[str, int] = {}
        for r in self.rooms:
            rx0, ry0, rx1, ry1 = r.rect
            i0, i1 = math.ceil((rx0 - grid.x0) / res), math.floor((rx1 - grid.x0) / res)
            j0, j1 = math.ceil((ry0 - grid.y0) / res), math.floor((ry1 - grid.y0) / res)
            lab = labels[j0 : j1 + 1, i0 : i1 + 1]
            counts = np.bincount(lab[lab > 0].ravel())
            main[r.name] = int(np.argmax(counts)) if counts.size else -1
        blocked = []
        for d in self.doorways:
            a, b = d.rooms
            tx, ty = -d.normal[1], d.normal[0]
            ok = False
            for t in np.arange(-d.width / 2, d.width / 2 + _TOL, res / 2):
                ij = grid.index(d.center[0] + t * tx, d.center[1] + t * ty)
                if ij is not None and grid.free[ij] and labels[ij] == main[a] == main[b]:
                    ok = True
                    break
            if not ok:
                blocked.append(d.name)
        return blocked

    # ------------------------------------------------------------------------- variants

    def with_variant(self, name: str | None) -> World:
        """This world with the named variant applied (``None`` or "" = the base scene)."""
        if not name:
            return self
        if self.variant:
            raise WorldError(f"{self.name}: variant {self.variant!r} is already applied")
        for v in self.variants:
            if v.name == name:
                from hal.sim.world_check import validate_world  # the checks need the whole model

                where = f"{self.name}: variant '{name}'"
                world = apply_variant(self, v, where)
                validate_world(world, where)
                return world
        valid = ", ".join(self.variant_names()) or "none"
        raise WorldError(f"{self.name}: no variant {name!r} (valid: {valid})")


# --------------------------------------------------------------------------- prop footprints


def shelf_rect(s: Shelf) -> Rect:
    return Rect(s.at[0], s.at[1], s.size[0] / 2, s.size[1] / 2, math.radians(s.yaw_deg))


def box_rect(b: Box) -> Rect:
    return Rect(b.at[0], b.at[1], b.size[0] / 2, b.size[1] / 2, math.radians(b.yaw_deg))


POSTER_DEPTH_M = 0.02
COVER_DEPTH_M = 0.02


def poster_rect(world: World, p: Poster) -> Rect:
    """The poster's board (and its cover, when covered) as a thin floor-plan rectangle."""
    frame = world.side_frame(p.room, p.wall)
    depth = POSTER_DEPTH_M + (COVER_DEPTH_M if p.covered else 0.0)
    cx, cy = frame.point(p.along, depth / 2)
    if frame.right[0] != 0.0:
        return Rect(cx, cy, p.size[0] / 2, depth / 2)
    return Rect(cx, cy, depth / 2, p.size[0] / 2)


def rooms_on_line(world: World, at: tuple[float, float]) -> list[tuple[str, str]]:
    """(room, side) pairs whose edge line passes through ``at`` (within the edge's extent)."""
    x, y = at
    hits = []
    for r in world.rooms:
        x0, y0, x1, y1 = r.rect
        if x0 - _TOL <= x <= x1 + _TOL:
            if abs(y - y1) < 1e-3:
                hits.append((r.name, "north"))
            elif abs(y - y0) < 1e-3:
                hits.append((r.name, "south"))
        if y0 - _TOL <= y <= y1 + _TOL:
            if abs(x - x1) < 1e-3:
                hits.append((r.name, "east"))
            elif abs(x - x0) < 1e-3:
                hits.append((r.name, "west"))
    return hits


def apply_variant(world: World, v: Variant, where: str) -> World:
    movable = {b.name for b in world.boxes} | {p.name for p in world.pillars}
    movable |= {s.name for s in world.shelves}
    removable = movable | {p.name for p in world.posters} | {m.name for m in world.markings}
    for name in v.remove:
        if name not in removable:
            raise WorldError(f"{where}: remove {name!r}: no poster, box, pillar, shelf or marking so named")
    posters = {p.name for p in world.posters}
    for name in v.cover:
        if name not in posters:
            raise WorldError(f"{where}: cover {name!r}: no poster of that name")
    moves = {m.name: m for m in v.move}
    for name in moves:
        if name not in movable:
            raise WorldError(f"{where}: move {name!r}: no box, pillar or shelf of that name")
    gone = set(v.remove)

    def moved(item: Any) -> Any:
        m = moves.get(item.name)
        if m is None:
            return item
        changes: dict[str, Any] = {"at": m.at}
        if m.yaw_deg is not None and hasattr(item, "yaw_deg"):
            changes["yaw_deg"] = m.yaw_deg
        return dataclasses.replace(item, **changes)

    lighting = v.lighting or world.lighting
    if v.light_scale != 1.0:
        lighting = lighting.scaled(v.light_scale)
    return dataclasses.replace(
        world,
        posters=tuple(
            dataclasses.replace(p, covered=p.covered or p.name in v.cover)
            for p in world.posters
            if p.name not in gone
        ),
        boxes=tuple(moved(b) for b in world.boxes if b.name not in gone) + v.add_boxes,
        pillars=tuple(moved(p) for p in world.pillars if p.name not in gone) + v.add_pillars,
        shelves=tuple(moved(s) for s in world.shelves if s.name not in gone),
        markings=tuple(m for m in world.markings if m.name not in gone),
        lighting=lighting,
        variant=v.name,
    )


# Re-exported so that ``hal.sim.world`` is the one import for world files; imported last because
# both modules build on the classes above.
from hal.sim.world_check import validate_world  # noqa: E402
from hal.sim.world_io import (  # noqa: E402
    dumps_toml,
    load_world,
    parse_world,
    save_world,
    shipped_worlds,
    world_path,
    world_to_dict,
)

__all__ = [
    "SIDES", "WORLDS_DIR", "Box", "Door", "Doorway", "FreeGrid", "Light", "Lighting", "Marking", "Move",
    "Obstacle", "Pillar", "Poster", "Room", "Shelf", "SideFrame", "StartPose", "Tour", "Variant", "WallPiece",
    "World", "WorldError", "box_rect", "dumps_toml", "load_world", "parse_world", "poster_rect", "save_world",
    "shelf_rect", "shipped_worlds", "validate_world", "world_path", "world_to_dict",
]
