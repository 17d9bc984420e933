"""The simulated world: rooms, doorways, wall styles, posters, props, start poses, variants.

A world is a TOML (or JSON) file, documented in docs/world-format.md. This module holds the file
model as frozen dataclasses, loads and saves it (load -> save -> load gives an equal object),
validates it (every error is a WorldError that names the file and the element), and answers the
questions mapping and test code ask: which room is this point in, which doors connect which
rooms, is this place free for the robot.

Walls are derived, not written: every room edge is a wall; where two rooms touch the edge is a
shared wall, and a door is a gap in a shared wall. Each room owns the inner half of its walls, so
the two faces of a shared wall carry the two rooms' own textures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from collections.abc import Iterable, Mapping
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
from hal.sim.textures import STYLES
from hal.types import HalConfigError

WORLDS_DIR = Path(__file__).with_name("worlds")
SIDES = ("north", "south", "east", "west")
_TOL = 1e-6
_MIN_DOOR_WIDTH_M = 0.8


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
            hits = _rooms_on_line(self, d.at)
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
            for r, s in _rooms_on_line(self, d.at):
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
                where = f"{self.name}: variant '{name}'"
                world = _apply_variant(self, v, where)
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


def _rooms_on_line(world: World, at: tuple[float, float]) -> list[tuple[str, str]]:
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


def _apply_variant(world: World, v: Variant, where: str) -> World:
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


# -------------------------------------------------------------------------------- validation


def validate_world(world: World, where: str | None = None) -> None:
    """Raise WorldError naming the element for anything impossible in ``world``."""
    w = where or world.name
    _check_names(world, w)
    _check_rooms(world, w)
    _check_doors(world, w)
    _check_posters(world, w)
    _check_props(world, w)
    for m in world.markings:
        for x, y in (m.start, m.end):
            if world.room_at(x, y) is None:
                raise WorldError(f"{w}: marking '{m.name}': end ({x:g}, {y:g}) is outside every room")
    for s in world.starts:
        _check_start(world, s, w)
    if not world.variant:  # a variant's obstacles may cross a tour: the navigator's problem, not the file's
        for t in world.tours:
            _check_tour(world, t, w)
    blocked = world.blocked_doors()
    if blocked:
        raise WorldError(
            f"{w}: door '{blocked[0]}': blocked, the robot cannot pass "
            f"(needs a clear passage {2 * PASSAGE_RADIUS_M:.2f} m wide connecting both rooms)"
        )
    for v in world.variants if not world.variant else ():
        vw = f"{w}: variant '{v.name}'"
        if v.light_scale <= 0:
            raise WorldError(f"{vw}: light_scale must be > 0")
        validate_world(_apply_variant(world, v, vw), vw)


def _check_names(world: World, w: str) -> None:
    # rooms, doors and starts each have their own names; posters and props share one namespace
    # because variants refer to them by name
    groups: list[list[tuple[str, Iterable[Any]]]] = [
        [("room", world.rooms)],
        [("door", world.doors)],
        [("start", world.starts)],
        [("tour", world.tours)],
        [("poster", world.posters), ("shelf", world.shelves), ("pillar", world.pillars), ("box", world.boxes),
         ("marking", world.markings)],
    ]
    for group in groups:
        seen: dict[str, str] = {}
        for kind, items in group:
            for item in items:
                if not item.name:
                    raise WorldError(f"{w}: a {kind} has an empty name")
                if item.name in seen:
                    raise WorldError(f"{w}: {kind} '{item.name}': name already used by a {seen[item.name]}")
                seen[item.name] = kind
    vnames = [v.name for v in world.variants]
    for name in vnames:
        if vnames.count(name) > 1:
            raise WorldError(f"{w}: variant '{name}': defined twice")
    if not (0.5 < world.door_height < world.wall_height):
        raise WorldError(f"{w}: world: door_height must be between 0.5 m and wall_height")
    if not (0.02 <= world.wall_thickness <= 1.0):
        raise WorldError(f"{w}: world: wall_thickness must be between 0.02 and 1.0 m")


def _check_rooms(world: World, w: str) -> None:
    if not world.rooms:
        raise WorldError(f"{w}: the world has no rooms")
    for i, r in enumerate(world.rooms):
        x0, y0, x1, y1 = r.rect
        if x1 - x0 < 1.0 or y1 - y0 < 1.0:
            raise WorldError(f"{w}: room '{r.name}': rect {r.rect} must be x0 < x1, y0 < y1, >= 1 m each way")
        if r.style not in STYLES:
            valid = ", ".join(STYLES)
            raise WorldError(f"{w}: room '{r.name}': unknown texture style {r.style!r} (valid: {valid})")
        for other in world.rooms[:i]:
            ox0, oy0, ox1, oy1 = other.rect
            if min(x1, ox1) - max(x0, ox0) > _TOL and min(y1, oy1) - max(y0, oy0) > _TOL:
                raise WorldError(f"{w}: room '{r.name}': overlaps room '{other.name}'")


def _check_doors(world: World, w: str) -> None:
    t = world.wall_thickness
    spans: list[tuple[str, str, float, float, str]] = []
    for d in world.doors:
        where = f"{w}: door '{d.name}'"
        if d.width < _MIN_DOOR_WIDTH_M:
            raise WorldError(f"{where}: width {d.width:g} m is narrower than {_MIN_DOOR_WIDTH_M} m")
        hits = _rooms_on_line(world, d.at)
        at = f"({d.at[0]:g}, {d.at[1]:g})"
        if not hits:
            raise WorldError(f"{where}: at {at} is not on any room wall")
        if len(hits) == 1:
            raise WorldError(
                f"{where}: at {at} is on the outer {hits[0][1]} wall of room '{hits[0][0]}'; "
                "a door must be on a wall shared by two rooms"
            )
        if len(hits) > 2:
            raise WorldError(f"{where}: at {at} is at a corner where {len(hits)} room walls meet")
        for room, side in hits:
            frame = world.side_frame(room, side)
            c = frame.s_of(*d.at)
            if c - d.width / 2 < t or c + d.width / 2 > frame.length - t:
                raise WorldError(
                    f"{where}: {d.width:g} m wide at {at} runs past the wall shared by "
                    f"'{hits[0][0]}' and '{hits[1][0]}' (leave {t:g} m of wall at each end)"
                )
            for r2, s2, a0, a1, other in spans:
                if r2 == room and s2 == side and c - d.width / 2 < a1 and c + d.width / 2 > a0:
                    raise WorldError(f"{where}: overlaps door '{other}'")
            spans.append((room, side, c - d.width / 2, c + d.width / 2, d.name))


def _check_posters(world: World, w: str) -> None:
    rooms = {r.name for r in world.rooms}
    for p in world.posters:
        where = f"{w}: poster '{p.name}'"
        if p.room not in rooms:
            raise WorldError(f"{where}: no room {p.room!r}")
        if p.wall not in SIDES:
            raise WorldError(f"{where}: wall {p.wall!r} is not one of {', '.join(SIDES)}")
        pw, ph = p.size
        if pw <= 0 or ph <= 0:
            raise WorldError(f"{where}: size must be positive")
        frame = world.side_frame(p.room, p.wall)
        s0, s1 = p.along - pw / 2, p.along + pw / 2
        if s0 < world.wall_thickness / 2 or s1 > frame.length - world.wall_thickness / 2:
            raise WorldError(f"{where}: spans {s0:g}..{s1:g} m along a {frame.length:g} m wall")
        if p.z - ph / 2 < 0.0 or p.z + ph / 2 > world.wall_height:
            raise WorldError(f"{where}: spans z {p.z - ph / 2:g}..{p.z + ph / 2:g} m outside the wall")
        for g0, g1, door in world.door_gaps(p.room, p.wall):
            if s0 < g1 and s1 > g0 and p.z - ph / 2 < world.door_height:
                raise WorldError(f"{where}: covers door '{door}'")
        for q in world.posters:
            if q is p:
                break
            same_wall = q.room == p.room and q.wall == p.wall
            apart_s, apart_z = abs(q.along - p.along), abs(q.z - p.z)
            if same_wall and apart_s < (q.size[0] + pw) / 2 and apart_z < (q.size[1] + ph) / 2:
                raise WorldError(f"{where}: overlaps poster '{q.name}'")


def _prop_shapes(world: World) -> list[tuple[str, Shape]]:
    out: list[tuple[str, Shape]] = [(f"shelf '{s.name}'", shelf_rect(s)) for s in world.shelves]
    out += [(f"pillar '{p.name}'", Circle(p.at[0], p.at[1], p.radius)) for p in world.pillars]
    out += [(f"box '{b.name}'", box_rect(b)) for b in world.boxes]
    return out


def _check_props(world: World, w: str) -> None:
    for s in world.shelves:
        if min(s.size) <= 0 or s.levels < 1:
            raise WorldError(f"{w}: shelf '{s.name}': size must be positive and levels >= 1")
        if s.size[2] > world.wall_height:
            raise WorldError(f"{w}: shelf '{s.name}': taller than the walls")
    for b in world.boxes:
        if min(b.size) <= 0:
            raise WorldError(f"{w}: box '{b.name}': size must be positive")
    for p in world.pillars:
        if p.radius <= 0:
            raise WorldError(f"{w}: pillar '{p.name}': radius must be positive")
    props = _prop_shapes(world)
    for i, (name, shape) in enumerate(props):
        cx, cy = (shape.cx, shape.cy)
        if world.room_at(cx, cy) is None or not world.inside_rooms(shape):
            raise WorldError(f"{w}: {name}: at ({cx:g}, {cy:g}) is outside every room")
        hit = world.collision(shape, kinds=("wall", "poster"))
        if hit is not None:
            raise WorldError(f"{w}: {name}: at ({cx:g}, {cy:g}) intersects {hit.name}")
        for other, oshape in props[:i]:
            if overlaps(shape, oshape):
                raise WorldError(f"{w}: {name}: overlaps {other}")


def _check_start(world: World, s: StartPose, w: str) -> None:
    where = f"{w}: start '{s.name}'"
    if world.room_at(*s.at) is None:
        raise WorldError(f"{where}: at ({s.at[0]:g}, {s.at[1]:g}) is outside every room")
    hit = world.collision(footprint(s.pose))
    if hit is not None:
        raise WorldError(f"{where}: the robot's footprint at ({s.at[0]:g}, {s.at[1]:g}) is inside {hit.name}")


TOUR_CLEARANCE_M = PASSAGE_RADIUS_M  # along segments: the robot drives aligned with them
TURN_CLEARANCE_M = 0.4  # at waypoints the robot may turn in place: its circumscribed radius


def _check_tour(world: World, t: Tour, w: str) -> None:
    where = f"{w}: tour '{t.name}'"
    try:
        start = world.start(t.start)
    except WorldError:
        raise WorldError(f"{where}: no start pose {t.start!r}") from None
    pts = [(start.x, start.y), *t.points]
    for i, (x, y) in enumerate(pts):
        if i > 0 and not world.is_free(x, y, TURN_CLEARANCE_M):
            hit = world.collision(Circle(x, y, TURN_CLEARANCE_M))
            what = hit.name if hit is not None else "the room's edge"
            raise WorldError(f"{where}: waypoint {i} ({x:g}, {y:g}) has no room to turn in place: {what}")
    for i in range(len(pts) - 1):
        (x0, y0), (x1, y1) = pts[i], pts[i + 1]
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / 0.05))
        for k in range(n + 1):
            x, y = x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n
            if not world.is_free(x, y, TOUR_CLEARANCE_M):
                hit = world.collision(Circle(x, y, TOUR_CLEARANCE_M))
                what = hit.name if hit is not None else "outside the rooms"
                at = f"({x:.2f}, {y:.2f})"
                raise WorldError(f"{where}: segment {i}->{i + 1} passes {at} too close to {what}")


# ---------------------------------------------------------------------------------- loading

_TABLES: dict[str, type] = {
    "rooms": Room, "doors": Door, "posters": Poster, "shelves": Shelf, "pillars": Pillar,
    "boxes": Box, "markings": Marking, "starts": StartPose, "tours": Tour,
}
_KINDS: dict[type, str] = {
    Room: "room", Door: "door", Poster: "poster", Shelf: "shelf", Pillar: "pillar", Box: "box",
    Marking: "marking", StartPose: "start", Move: "move", Tour: "tour",
}
_WORLD_KEYS = ("name", "description", "wall_height", "wall_thickness", "door_height", "variant")


class _Parser:
    """Turns the decoded TOML/JSON document into dataclasses, naming the element on any error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, msg: str) -> WorldError:
        return WorldError(f"{self.source}: {where}: {msg}")

    def value(self, where: str, key: str, raw: Any, ftype: Any) -> Any:
        t = str(ftype)
        try:
            if t in ("float", "float | None"):
                if raw is None and "None" in t:
                    return None
                if isinstance(raw, bool) or not isinstance(raw, int | float):
                    raise TypeError
                return float(raw)
            if t == "int":
                if isinstance(raw, bool) or not isinstance(raw, int):
                    raise TypeError
                return raw
            if t == "str":
                if not isinstance(raw, str):
                    raise TypeError
                return raw
            if t == "bool":
                if not isinstance(raw, bool):
                    raise TypeError
                return raw
            if t.startswith("tuple[float") or t.startswith("tuple[int"):
                n = t.count(",") + 1
                if not isinstance(raw, list | tuple) or len(raw) != n:
                    raise TypeError
                conv = float if "float" in t else int
                if any(isinstance(v, bool) or not isinstance(v, int | float) for v in raw):
                    raise TypeError
                if conv is int and any(not isinstance(v, int) for v in raw):
                    raise TypeError
                return tuple(conv(v) for v in raw)
            if t == "tuple[tuple[float, float], ...]":
                if not isinstance(raw, list | tuple) or not raw:
                    raise TypeError
                pts = [self.value(where, key, p, "tuple[float, float]") for p in raw]
                return tuple(pts)
            if t == "tuple[str, ...]":
                if not isinstance(raw, list | tuple) or not all(isinstance(v, str) for v in raw):
                    raise TypeError
                return tuple(raw)
        except TypeError:
            raise self.fail(where, f"key '{key}' has a bad value {raw!r} (expected {t})") from None
        raise AssertionError(f"unhandled field type {t}")

    def record(
        self, cls: type, raw: Any, where: str, nested: Mapping[str, Any] | None = None, kind: str = ""
    ) -> Any:
        if not isinstance(raw, dict):
            raise self.fail(where, f"expected a table, got {type(raw).__name__}")
        if kind and isinstance(raw.get("name"), str):
            where = f"{kind} '{raw['name']}'"
        fields = {f.name: f for f in dataclasses.fields(cls)}
        nested = nested or {}
        for key in raw:
            if key not in fields:
                raise self.fail(where, f"unknown key '{key}' (valid: {', '.join(fields)})")
        kwargs: dict[str, Any] = {}
        for name, f in fields.items():
            if name not in raw:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise self.fail(where, f"missing key '{name}'")
                continue
            if name in nested:
                kwargs[name] = nested[name](raw[name], f"{where}: {name}")
            else:
                kwargs[name] = self.value(where, name, raw[name], f.type)
        return cls(**kwargs)

    def records(self, cls: type, raw: Any, where: str) -> tuple[Any, ...]:
        if not isinstance(raw, list):
            raise self.fail(where, "expected an array of tables ([[...]])")
        kind = _KINDS.get(cls, "")
        return tuple(self.record(cls, item, f"{where}[{i}]", kind=kind) for i, item in enumerate(raw))

    def lighting(self, raw: Any, where: str) -> Lighting:
        return self.record(Lighting, raw, where, {"lights": lambda r, wh: self.records(Light, r, wh)})

    def variant(self, name: str, raw: Any) -> Variant:
        where = f"variant '{name}'"
        if not isinstance(raw, dict):
            raise self.fail(where, "expected a table")
        nested = {
            "move": lambda r, wh: self.records(Move, r, wh),
            "add_boxes": lambda r, wh: self.records(Box, r, wh),
            "add_pillars": lambda r, wh: self.records(Pillar, r, wh),
            "lighting": self.lighting,
        }
        return self.record(Variant, {"name": name, **raw}, where, nested)

    def world(self, doc: Mapping[str, Any]) -> World:
        allowed = {"world", "lighting", "variants", *_TABLES}
        for key in doc:
            if key not in allowed:
                raise self.fail("file", f"unknown table '{key}' (valid: {', '.join(sorted(allowed))})")
        head = doc.get("world")
        if not isinstance(head, dict):
            raise self.fail("file", "missing [world] table")
        for key in head:
            if key not in _WORLD_KEYS:
                raise self.fail("world", f"unknown key '{key}' (valid: {', '.join(_WORLD_KEYS)})")
        wfields = {f.name: f for f in dataclasses.fields(World)}
        kwargs: dict[str, Any] = {}
        if "name" not in head:
            raise self.fail("world", "missing key 'name'")
        for key in _WORLD_KEYS:
            if key in head:
                kwargs[key] = self.value("world", key, head[key], wfields[key].type)
        for key, cls in _TABLES.items():
            if key in doc:
                kwargs[key] = self.records(cls, doc[key], key)
        if "lighting" in doc:
            kwargs["lighting"] = self.lighting(doc["lighting"], "lighting")
        variants = doc.get("variants", {})
        if not isinstance(variants, dict):
            raise self.fail("variants", "expected [variants.<name>] tables")
        kwargs["variants"] = tuple(self.variant(n, v) for n, v in variants.items())
        if "rooms" not in kwargs:
            raise self.fail("file", "no [[rooms]]")
        return World(**kwargs)


def world_path(name_or_path: str | Path) -> Path:
    """A shipped world by name ("warehouse-4") or a path to a world file."""
    p = Path(name_or_path)
    if p.suffix in (".toml", ".json") or p.exists():
        return p
    shipped = WORLDS_DIR / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    valid = ", ".join(shipped_worlds())
    raise WorldError(f"{name_or_path}: no such world file or shipped world (shipped: {valid})")


def shipped_worlds() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in WORLDS_DIR.glob("*.toml")))


def parse_world(doc: Mapping[str, Any], source: str = "<world>") -> World:
    """Build and validate a World from a decoded document; errors start with ``source``."""
    world = _Parser(source).world(doc)
    validate_world(world, source)
    return world


def load_world(name_or_path: str | Path, variant: str | None = None) -> World:
    """Load, validate and (optionally) apply a variant. Raises WorldError naming the element."""
    path = world_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise WorldError(f"{path}: cannot read: {exc.strerror}") from exc
    try:
        doc = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise WorldError(f"{path.name}: not valid {path.suffix[1:].upper()}: {exc}") from exc
    return parse_world(doc, path.name).with_variant(variant)


# ----------------------------------------------------------------------------------- saving


def world_to_dict(world: World) -> dict[str, Any]:
    """The document ``parse_world`` reads back to an equal World (every field written)."""

    def plain(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            values = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
            return {k: plain(v) for k, v in values.items() if v is not None}
        if isinstance(obj, tuple | list):
            return [plain(v) for v in obj]
        return obj

    doc: dict[str, Any] = {"world": {k: getattr(world, k) for k in _WORLD_KEYS}}
    doc["lighting"] = plain(world.lighting)
    for key in _TABLES:
        items = getattr(world, key)
        if items:
            doc[key] = plain(items)
    doc["variants"] = {v.name: {k: x for k, x in plain(v).items() if k != "name"} for v in world.variants}
    return doc


def save_world(world: World, path: str | Path) -> None:
    """Write ``world`` as TOML (or JSON when the path ends in .json)."""
    p = Path(path)
    doc = world_to_dict(world)
    text = json.dumps(doc, indent=1) if p.suffix == ".json" else dumps_toml(doc)
    p.write_text(text, encoding="utf-8")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _toml_table(lines: list[str], path: str, table: Mapping[str, Any], array: bool) -> None:
    lines.append(f"[[{path}]]" if array else f"[{path}]")
    subs = []
    for k, v in table.items():
        if isinstance(v, dict) or _is_table_list(v):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in subs:
        if isinstance(v, dict):
            _toml_table(lines, f"{path}.{k}", v, False)
        else:
            for item in v:
                _toml_table(lines, f"{path}.{k}", item, True)


def dumps_toml(doc: Mapping[str, Any]) -> str:
    """A small TOML writer for world documents (tables, arrays of tables, scalars, arrays)."""
    lines: list[str] = []
    for key, value in doc.items():
        if key == "variants":
            for vname, vdoc in value.items():
                lines.append("")
                _toml_table(lines, f"variants.{json.dumps(vname)}", vdoc, False)
        elif isinstance(value, dict):
            lines.append("")
            _toml_table(lines, key, value, False)
        else:
            for item in value:
                lines.append("")
                _toml_table(lines, key, item, True)
    return "\n".join(lines).lstrip() + "\n"
