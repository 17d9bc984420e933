"""Every door of the shipped worlds, in the scenes the robot is evaluated in, can be driven through
forward from either side by the robot's own door plan (app/door_plan.py) on the scene's outlines:
footprint and protective field kept clear with the field guard's margin and look-ahead, turns in
place only where the interlock allows them. The world check's passage rule (``blocked_doors``) asks
only for a corridor as wide as the footprint; a half-blocked doorway can pass that and still leave
no way for the robot and its 0.8 m protective field."""

from __future__ import annotations

import dataclasses
import math

import pytest

from app.bench.control import scene_echoes
from app.config import AvoidanceConfig, FootprintConfig, SafetyConfig
from app.door_plan import DoorPlanConfig, Echoes, Passage, plan_through
from app.safety import turning_radius
from hal.sim.world import World, apply_variant, load_world

SCENES = [(w, v) for w in ("warehouse-4", "warehouse-8") for v in (None, "moved", "obstacles")]
FP, AV = FootprintConfig(), AvoidanceConfig()
TURN = turning_radius(SafetyConfig())


def drive_through(world: World, door: str, from_room: str, cfg: DoorPlanConfig | None = None) -> bool:
    """A door plan through ``door`` from a free pose about 2 m before it in ``from_room``."""
    d = world.doorway(door)
    sign = 1.0 if from_room == d.rooms[0] else -1.0
    nx, ny = sign * d.normal[0], sign * d.normal[1]
    cx, cy = d.center
    pts = scene_echoes(world, (cx, cy), radius=6.0)
    echoes = Echoes(pts, FP, AV, cfg or DoorPlanConfig(), TURN)
    x0, y0 = cx - 2.0 * nx, cy - 2.0 * ny
    for radius in (0.0, 0.25, 0.5, 0.75, 1.0):  # a box may stand where the robot would come from
        for k in range(1 if radius == 0.0 else 12):
            x, y = x0 + radius * math.cos(k * math.pi / 6), y0 + radius * math.sin(k * math.pi / 6)
            yaw = math.atan2(cy - y, cx - x)
            if world.room_at(x, y) == from_room and echoes.free(x, y, yaw):
                door_ = Passage(cx, cy, nx, ny, d.width, 1.0)
                return plan_through(pts, (x, y, yaw), door_, FP, AV, TURN, cfg) is not None
    return False


@pytest.mark.parametrize(("world_name", "variant"), SCENES)
def test_every_door_can_be_driven_through_from_both_sides(world_name: str, variant: str | None) -> None:
    world = load_world(world_name).with_variant(variant)
    sides = [(d.name, room) for d in world.doorways for room in d.rooms]
    blocked = [(door, room) for door, room in sides if not drive_through(world, door, room)]
    assert not blocked, blocked


def _with_cone_at(x: float, y: float) -> World:
    base = load_world("warehouse-4")
    v = next(v for v in base.variants if v.name == "obstacles")
    pillars = tuple(dataclasses.replace(p, at=(x, y)) if p.name == "obs-cone" else p for p in v.add_pillars)
    moved = dataclasses.replace(v, add_pillars=pillars)
    return apply_variant(base, moved, "warehouse-4: obstacles, cone moved")


@pytest.mark.slow
def test_the_old_cone_left_the_footprint_a_way_but_not_the_robot_and_its_field() -> None:
    """warehouse-4 obstacles until 2026-12-22: the cone on the dock-storage doorway's axis, 1.2 m
    before the box that half blocks it. The world check's corridor for the footprint was there,
    a forward drive keeping the field clear with the guard's margin and look-ahead was not."""
    old = _with_cone_at(7.8, 3.0)
    assert "dock-storage" not in old.blocked_doors()
    cfg = dataclasses.replace(DoorPlanConfig(), max_expansions=20_000)
    assert not drive_through(old, "dock-storage", "dock", cfg)
    assert drive_through(old, "dock-storage", "storage", cfg)
    # with no margin and no look-ahead there is a way: the rules, not the search, rule it out
    loose = dataclasses.replace(cfg, margin_m=0.0, speed_m_s=0.0, turn_rad_s=0.0, reverse_m_s=0.0)
    assert drive_through(old, "dock-storage", "dock", loose)
