"""Every door of the shipped worlds, in the scenes the robot is evaluated in, can be driven
through forward from either side with the protective field kept clear (hal.sim.passage)."""

from __future__ import annotations

import dataclasses

import pytest

from hal.sim.passage import PassageRules, drive_through
from hal.sim.world import World, apply_variant, load_world

SCENES = [(w, v) for w in ("warehouse-4", "warehouse-8") for v in (None, "moved", "obstacles")]


@pytest.mark.slow
@pytest.mark.parametrize(("world_name", "variant"), SCENES)
def test_every_door_can_be_driven_through_from_both_sides(world_name: str, variant: str | None) -> None:
    world = load_world(world_name).with_variant(variant)
    blocked = [(d.name, room) for d in world.doorways for room in d.rooms
               if drive_through(world, d.name, room) is None]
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
    rules = PassageRules(max_expansions=20_000)
    assert drive_through(old, "dock-storage", "dock", rules) is None
    assert drive_through(old, "dock-storage", "storage", rules) is not None
    # with no margin and no look-ahead there is a way: the rules, not the search, rule it out
    loose = dataclasses.replace(rules, margin_m=0.0, look_ahead_m=0.0)
    assert drive_through(old, "dock-storage", "dock", loose) is not None


def test_a_drive_through_is_forward_and_ends_past_the_doorway() -> None:
    world = load_world("warehouse-4")
    path = drive_through(world, "dock-storage", "dock")
    assert path is not None
    d = world.doorway("dock-storage")  # normal from dock toward storage (rooms sorted by name)
    past = (path[-1].x - d.center[0]) * d.normal[0] + (path[-1].y - d.center[1]) * d.normal[1]
    assert past >= PassageRules().past_m
    with pytest.raises(ValueError, match="joins"):
        drive_through(world, "dock-storage", "office")
