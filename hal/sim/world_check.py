"""World validation: everything impossible in a world is a WorldError naming the element.

Rooms must not overlap; a door must sit on a wall two rooms share, with wall left at both ends;
posters must fit their wall and not cover a door; props must be inside the rooms, clear of walls
and of each other; start poses must leave the robot's footprint free; tours must keep the robot
clear; and in the base scene and every variant each door must stay passable for the robot.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from hal.sim.geometry import PASSAGE_RADIUS_M, Circle, Shape, footprint, overlaps
from hal.sim.textures import STYLES
from hal.sim.world import (
    MIN_DOOR_WIDTH_M,
    SIDES,
    StartPose,
    Tour,
    World,
    WorldError,
    apply_variant,
    box_rect,
    rooms_on_line,
    shelf_rect,
)

_TOL = 1e-6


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
        validate_world(apply_variant(world, v, vw), vw)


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
        if d.width < MIN_DOOR_WIDTH_M:
            raise WorldError(f"{where}: width {d.width:g} m is narrower than {MIN_DOOR_WIDTH_M} m")
        hits = rooms_on_line(world, d.at)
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
