"""World files: shipped worlds, round trips, validation errors that name the element, queries."""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import networkx as nx
import pytest

from hal.sim.geometry import Pose2D
from hal.sim.world import (
    WorldError,
    load_world,
    parse_world,
    save_world,
    shipped_worlds,
    world_path,
    world_to_dict,
)
from hal.types import HalConfigError

W4_ADJ = {
    "dock": {"storage", "office"},
    "storage": {"dock", "packing"},
    "office": {"dock", "packing"},
    "packing": {"storage", "office"},
}
W8_EDGES = {
    ("aisle", "dock-a"), ("aisle", "dock-b"), ("aisle", "wash"), ("aisle", "office"), ("aisle", "storage"),
    ("aisle", "yard"), ("wash", "yard"), ("storage", "yard"), ("archive", "storage"), ("dock-a", "dock-b"),
}

# A small valid world: two rooms side by side, one door, a box, a start pose.
BASE: dict[str, Any] = {
    "world": {"name": "tiny"},
    "rooms": [
        {"name": "left", "rect": [0.0, 0.0, 5.0, 4.0], "style": "brick", "seed": 1},
        {"name": "right", "rect": [5.0, 0.0, 10.0, 4.0], "style": "panels", "seed": 2},
    ],
    "doors": [{"name": "left-right", "at": [5.0, 2.0], "width": 1.2}],
    "posters": [{"name": "p1", "room": "left", "wall": "north", "along": 2.0, "seed": 7}],
    "boxes": [{"name": "crate", "at": [8.0, 1.0], "size": [0.8, 0.8, 0.8]}],
    "starts": [{"name": "home", "at": [2.0, 2.0], "yaw_deg": 0.0}],
    "variants": {"blocked": {"add_boxes": []}},
}


def _doc(**changes: Any) -> dict[str, Any]:
    doc = copy.deepcopy(BASE)
    doc.update(changes)
    return doc


def _reject(doc: dict[str, Any], *needles: str) -> str:
    with pytest.raises(WorldError) as exc:
        parse_world(doc, "bad.toml")
    msg = str(exc.value)
    assert msg.startswith("bad.toml: "), msg
    for needle in needles:
        assert needle in msg, msg
    return msg


# ------------------------------------------------------------------------------ shipped worlds


def test_shipped_worlds_are_listed_and_load() -> None:
    assert {"warehouse-4", "warehouse-8"} <= set(shipped_worlds())
    w4, w8 = load_world("warehouse-4"), load_world("warehouse-8")
    assert len(w4.rooms) == 4 and len(w8.rooms) == 8
    for w in (w4, w8):
        assert {"moved", "obstacles", "covered", "dim"} <= set(w.variant_names())


def test_warehouse_4_is_a_four_room_loop() -> None:
    w = load_world("warehouse-4")
    assert w.adjacency() == W4_ADJ
    assert len(nx.cycle_basis(w.graph())) == 1


def test_warehouse_8_branches_loops_and_has_look_alike_rooms() -> None:
    w = load_world("warehouse-8")
    edges = {tuple(sorted(d.rooms)) for d in w.doorways}
    assert edges == {tuple(sorted(e)) for e in W8_EDGES}
    g = w.graph()
    assert len(nx.cycle_basis(g)) >= 2  # loops
    assert max(dict(g.degree()).values()) >= 3  # branching
    assert g.degree("archive") == 1  # a dead end
    aisle = w.room("aisle")
    assert aisle.rect[2] - aisle.rect[0] >= 20  # the long aisle
    styles = [r.style for r in w.rooms]
    twins = [s for s in set(styles) if styles.count(s) == 2]
    assert twins == ["brick"]
    seeds: dict[str, set[int]] = {p.room: set() for p in w.posters}
    for p in w.posters:
        seeds[p.room].add(p.seed)
    assert seeds["dock-a"].isdisjoint(seeds["dock-b"])  # same style, different posters


def test_every_room_has_posters_and_every_variant_leaves_doors_passable() -> None:
    for name in ("warehouse-4", "warehouse-8"):
        w = load_world(name)
        assert {p.room for p in w.posters} == {r.name for r in w.rooms}
        for v in (None, *w.variant_names()):
            assert w.with_variant(v).blocked_doors() == []


# ---------------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("name", ["warehouse-4", "warehouse-8"])
@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_round_trip_through_the_file(tmp_path: Path, name: str, suffix: str) -> None:
    world = load_world(name)
    path = tmp_path / f"{name}{suffix}"
    save_world(world, path)
    again = load_world(path)
    assert again == world
    save_world(again, path)
    assert load_world(path) == world


def test_round_trip_of_an_applied_variant(tmp_path: Path) -> None:
    world = load_world("warehouse-4", variant="covered")
    save_world(world, tmp_path / "w.toml")
    assert load_world(tmp_path / "w.toml") == world


def test_saved_toml_is_plain_toml() -> None:
    doc = world_to_dict(load_world("warehouse-8"))
    assert parse_world(doc, "x") == load_world("warehouse-8")
    from hal.sim.world import dumps_toml

    assert tomllib.loads(dumps_toml(doc)) == tomllib.loads(dumps_toml(tomllib.loads(dumps_toml(doc))))


# --------------------------------------------------------------------------------- bad worlds


def test_world_error_is_a_hal_config_error() -> None:
    assert issubclass(WorldError, HalConfigError)


def test_base_test_world_is_valid() -> None:
    w = parse_world(_doc(), "ok.toml")
    assert w.adjacency() == {"left": {"right"}, "right": {"left"}}


def test_door_not_on_any_wall() -> None:
    doors = [{"name": "nowhere", "at": [2.5, 2.0], "width": 1.0}]
    _reject(_doc(doors=doors), "door 'nowhere'", "not on any room wall")


def test_door_on_an_outer_wall() -> None:
    doors = [{"name": "outside", "at": [2.0, 4.0], "width": 1.0}]
    _reject(_doc(doors=doors), "door 'outside'", "outer north wall")


def test_door_running_past_the_shared_wall() -> None:
    _reject(_doc(doors=[{"name": "wide", "at": [5.0, 2.0], "width": 3.9}]), "door 'wide'", "runs past")


def test_door_too_narrow_for_the_robot() -> None:
    _reject(_doc(doors=[{"name": "slot", "at": [5.0, 2.0], "width": 0.5}]), "door 'slot'", "narrower")


def test_overlapping_rooms() -> None:
    rooms = [*BASE["rooms"], {"name": "extra", "rect": [4.0, 1.0, 6.0, 3.0], "style": "tiles", "seed": 3}]
    _reject(_doc(rooms=rooms), "room 'extra'", "overlaps room 'left'")


def test_unknown_texture_style() -> None:
    rooms = copy.deepcopy(BASE["rooms"])
    rooms[1]["style"] = "marble"
    _reject(_doc(rooms=rooms), "room 'right'", "unknown texture style 'marble'", "brick")


def test_prop_outside_every_room() -> None:
    boxes = [{"name": "lost", "at": [20.0, 1.0], "size": [0.5, 0.5, 0.5]}]
    _reject(_doc(boxes=boxes), "box 'lost'", "outside every room")


def test_prop_through_a_wall() -> None:
    pillars = [{"name": "pole", "at": [9.8, 2.0], "radius": 0.15}]
    _reject(_doc(pillars=pillars), "pillar 'pole'", "intersects wall")


def test_props_overlapping_each_other() -> None:
    boxes = [*BASE["boxes"], {"name": "crate2", "at": [8.3, 1.2], "size": [0.8, 0.8, 0.8]}]
    _reject(_doc(boxes=boxes), "box 'crate2'", "overlaps box 'crate'")


def test_start_pose_inside_a_prop() -> None:
    starts = [{"name": "in-crate", "at": [8.0, 1.2], "yaw_deg": 90.0}]
    _reject(_doc(starts=starts), "start 'in-crate'", "box 'crate'")


def test_start_pose_outside_the_rooms() -> None:
    _reject(_doc(starts=[{"name": "away", "at": [-3.0, 1.0]}]), "start 'away'", "outside every room")


def test_poster_over_a_doorway() -> None:
    posters = [{"name": "p-door", "room": "right", "wall": "west", "along": 1.9, "seed": 1}]
    _reject(_doc(posters=posters), "poster 'p-door'", "covers door 'left-right'")


def test_poster_on_an_unknown_wall() -> None:
    posters = [{"name": "p", "room": "left", "wall": "up", "along": 1.0, "seed": 1}]
    _reject(_doc(posters=posters), "poster 'p'", "wall 'up'")


def test_variant_must_not_block_a_doorway() -> None:
    variants = {"wall-of-boxes": {"add_boxes": [{"name": "plug", "at": [5.0, 2.0], "size": [0.5, 1.2, 1.0]}]}}
    _reject(_doc(variants=variants), "variant 'wall-of-boxes'", "door 'left-right'", "blocked")


def test_variant_may_half_block_a_doorway() -> None:
    variants = {"half": {"add_boxes": [{"name": "half", "at": [5.0, 2.45], "size": [0.4, 0.3, 1.0]}]}}
    w = parse_world(_doc(variants=variants), "ok.toml")
    assert w.with_variant("half").blocked_doors() == []


def test_variant_refers_to_unknown_things() -> None:
    _reject(_doc(variants={"v": {"cover": ["nope"]}}), "variant 'v'", "cover 'nope'")
    ghost = {"v": {"move": [{"name": "ghost", "at": [1.0, 1.0]}]}}
    _reject(_doc(variants=ghost), "variant 'v'", "move 'ghost'")
    _reject(_doc(variants={"v": {"remove": ["p2"]}}), "variant 'v'", "remove 'p2'")


def test_variant_moves_a_box_into_a_start_pose() -> None:
    variants = {"v": {"move": [{"name": "crate", "at": [2.0, 2.0]}]}}
    _reject(_doc(variants=variants), "variant 'v'", "start 'home'", "box 'crate'")


def test_unknown_and_missing_keys_and_bad_values() -> None:
    rooms = copy.deepcopy(BASE["rooms"])
    rooms[0]["colour"] = "red"
    _reject(_doc(rooms=rooms), "room 'left'", "unknown key 'colour'")
    rooms = copy.deepcopy(BASE["rooms"])
    del rooms[0]["seed"]
    _reject(_doc(rooms=rooms), "room 'left'", "missing key 'seed'")
    doors = [{"name": "d", "at": [5.0], "width": 1.0}]
    _reject(_doc(doors=doors), "door 'd'", "key 'at'")
    _reject(_doc(shelves="x"), "shelves", "array of tables")
    _reject(_doc(elevators=[]), "unknown table 'elevators'")


def test_duplicate_names() -> None:
    boxes = [*BASE["boxes"], {"name": "p1", "at": [7.0, 3.0], "size": [0.4, 0.4, 0.4]}]
    _reject(_doc(boxes=boxes), "box 'p1'", "already used by a poster")


def test_tour_through_a_prop_is_rejected() -> None:
    tours = [{"name": "bump", "start": "home", "points": [[5.0, 2.0], [7.0, 1.0], [9.3, 1.0]]}]
    _reject(_doc(tours=tours), "tour 'bump'", "box 'crate'")


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.toml"
    bad.write_text("[world\nname = 1\n")
    with pytest.raises(WorldError, match=r"broken\.toml: not valid TOML"):
        load_world(bad)
    with pytest.raises(WorldError, match="no such world file or shipped world"):
        world_path("warehouse-99")
    with pytest.raises(WorldError, match=r"no variant 'flooded' \(valid: moved"):
        load_world("warehouse-4", variant="flooded")


def test_shipped_file_error_names_the_file_and_door(tmp_path: Path) -> None:
    text = world_path("warehouse-4").read_text().replace("at = [9.0, 3.5]", "at = [9.0, 30.0]", 1)
    path = tmp_path / "warehouse-4.toml"
    path.write_text(text)
    with pytest.raises(WorldError, match=r"^warehouse-4\.toml: door 'dock-storage': at \(9, 30\) is not on"):
        load_world(path)


# ------------------------------------------------------------------------------------ queries


def test_room_at() -> None:
    w = load_world("warehouse-4")
    assert w.room_at(1.0, 1.0) == "dock"
    assert w.room_at(15.0, 1.0) == "storage"
    assert w.room_at(1.0, 12.0) == "office"
    assert w.room_at(10.0, 12.0) == "packing"
    assert w.room_at(9.0, 3.5) == "storage"  # half-open: a shared edge belongs to one room
    assert w.room_at(-1.0, 1.0) is None
    assert w.room_at(8.0, 14.0) is None


def test_doorways_have_centres_normals_and_approach_points() -> None:
    w = load_world("warehouse-4")
    d = w.doorway("dock-storage")
    assert d.center == (9.0, 3.5) and d.rooms == ("dock", "storage")
    assert d.normal == pytest.approx((1.0, 0.0))
    assert w.room_at(*d.approach_point("dock")) == "dock"
    assert w.room_at(*d.approach_point("storage")) == "storage"
    assert {x.name for x in w.doors_of("office")} == {"dock-office", "office-packing"}


def test_free_space() -> None:
    w = load_world("warehouse-4")
    assert w.is_free(4.5, 3.5, 0.3)
    assert not w.is_free(6.2, 4.8)  # the dock pillar
    assert not w.is_free(0.05, 3.0)  # inside the west wall
    assert not w.is_free(-2.0, 3.0)
    assert w.is_free(9.0, 3.5, 0.3)  # in the doorway
    assert not w.footprint_free(Pose2D(7.6, 1.1, 0.0))  # on a pallet
    assert w.footprint_free(w.start("dock"))
    grid = w.free_grid(0.1)
    assert grid.is_free(4.5, 3.5) and not grid.is_free(6.2, 4.8)
    for r in w.rooms:
        assert w.room_at(*w.probe_point(r.name)) == r.name


def test_variants_change_the_scene() -> None:
    base = load_world("warehouse-4")
    moved = base.with_variant("moved")
    pallet = {b.name: b for b in moved.boxes}["dock-pallet-a"]
    assert pallet.at == (7.4, 5.9) and pallet.yaw_deg == 20.0
    obstacles = base.with_variant("obstacles")
    assert len(obstacles.boxes) > len(base.boxes) and len(obstacles.pillars) > len(base.pillars)
    covered = base.with_variant("covered")
    assert sum(p.covered for p in covered.posters) == 6
    assert len(covered.posters) == len(base.posters) - 2
    dim = base.with_variant("dim")
    assert dim.lighting.ambient == pytest.approx(0.45 * base.lighting.ambient)
    assert dataclasses.replace(dim, lighting=base.lighting, variant="") == base
    with pytest.raises(WorldError, match="already applied"):
        dim.with_variant("moved")


def test_tours_start_at_a_start_pose_and_stay_free() -> None:
    for name in ("warehouse-4", "warehouse-8"):
        w = load_world(name)
        assert w.tours
        for t in w.tours:
            start = w.start(t.start)
            assert math.isfinite(start.x)
            assert all(w.is_free(x, y, 0.3) for x, y in t.points)


def test_a_world_says_how_long_an_evaluation_episode_gets() -> None:
    assert parse_world(_doc(), "w.toml").mission_time_s == 400.0  # the default
    longer = parse_world(_doc(world={"name": "tiny", "mission_time_s": 900.0}), "w.toml")
    assert longer.mission_time_s == 900.0
    assert load_world("warehouse-8").mission_time_s == 600.0  # 3-4 doorways and a 24 m aisle
    _reject(_doc(world={"name": "tiny", "mission_time_s": "long"}), "world", "mission_time_s")
