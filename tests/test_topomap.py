"""The room graph and its map directory: save/load round trip, every corruption named, plans,
neighbours, adjacency in class order, strong connectivity, edits that keep the map valid."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.topomap import (
    MAP_FILE,
    CameraModel,
    MapEditError,
    MapError,
    MapImage,
    NoPath,
    Room,
    RoomGraph,
    RoomStats,
    TopoMap,
    TransitEdge,
    check_roomnet,
    load_map,
    merge_rooms,
    remove_edge,
    remove_image,
    rename_room,
    save_map,
    split_room,
)
from hal.types import Intrinsics

W, H = 64, 48
CAMERA = CameraModel(W, H, 53.5, 53.9, 32.0, 24.7, "brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0))


class Builder:
    """A room graph made by hand, with random pixels per image (no recordings needed)."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)
        self.images: dict[str, MapImage] = {}
        self.pixels: dict[str, np.ndarray] = {}
        self.rooms: list[Room] = []
        self.edges: list[TransitEdge] = []

    def image(self, room: str, t: float, approach: float | None = None, rec: str = "r1.mcap") -> str:
        image_id = f"img-{len(self.images) + 1:04d}"
        self.pixels[image_id] = self.rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        self.images[image_id] = MapImage(
            image_id, f"images/{image_id}.png", "", room, t, rec, W, H, 120, 800.0, approach, None
        )
        return image_id

    def room(self, name: str, times: list[float], rec: str = "r1.mcap") -> None:
        ids = tuple(self.image(name, t, rec=rec) for t in times)
        self.rooms.append(Room(name, ids, RoomStats(seconds=float(len(times)), visits=1, recordings=(rec,))))

    def edge(self, src: str, dst: str, t: float, cost_s: float, cost_m: float | None = None) -> None:
        ids = (self.image(src, t - 2.0, -2.0), self.image(src, t - 1.0, -1.0), self.image(dst, t + 0.5, 0.5))
        m = (cost_m,) if cost_m is not None else ()
        self.edges.append(TransitEdge(src, dst, ids, cost_s, cost_m, 1, ("r1.mcap",), (cost_s,), m))

    def map(self) -> TopoMap:
        graph = RoomGraph(CAMERA, tuple(self.rooms), tuple(self.edges), dict(self.images), created="test")
        return TopoMap(graph, None, self.pixels)


def ring() -> TopoMap:
    """dock <-> storage <-> packing <-> office <-> dock, plus a long one-way dock->packing."""
    b = Builder()
    for i, name in enumerate(["dock", "storage", "packing", "office"]):
        b.room(name, [100.0 * i + 10.0, 100.0 * i + 11.0])
    b.edge("dock", "storage", 20.0, 10.0, 5.0)
    b.edge("storage", "dock", 120.0, 11.0, 5.5)
    b.edge("storage", "packing", 130.0, 12.0, 6.0)
    b.edge("packing", "storage", 220.0, 12.0, 6.0)
    b.edge("packing", "office", 230.0, 9.0, 4.0)
    b.edge("office", "packing", 320.0, 9.0, 4.0)
    b.edge("office", "dock", 330.0, 8.0, 4.0)
    b.edge("dock", "office", 30.0, 8.0, 4.0)
    b.edge("dock", "packing", 40.0, 40.0, 3.0)  # long in time, short in distance (a ramp)
    return b.map()


@pytest.fixture
def saved(tmp_path: Path) -> TopoMap:
    return save_map(ring(), tmp_path / "site")


# ---------------------------------------------------------------------------------- save / load


def test_save_and_load_round_trip(saved: TopoMap, tmp_path: Path) -> None:
    original = ring()
    loaded = load_map(tmp_path / "site")
    assert loaded.rooms == original.rooms == ["dock", "storage", "packing", "office"]
    assert loaded.edges == saved.edges == original.edges
    assert loaded.graph.camera == CAMERA and loaded.graph.camera.to_intrinsics() == Intrinsics(
        W, H, 53.5, 53.9, 32.0, 24.7, "brown_conrady", (0.1, 0.0, 0.0, 0.0, 0.0)
    )
    for image_id, img in original.graph.images.items():
        got = loaded.graph.images[image_id]
        assert len(got.sha256) == 64 and got == MapImage(**{**_fields(img), "sha256": got.sha256})
        assert np.array_equal(loaded.image(image_id), original.image(image_id))
    assert loaded.image("img-0001") is loaded.image("img-0001")  # decoded once
    doc = json.loads((tmp_path / "site" / MAP_FILE).read_text())
    assert doc["format"] == "roomnav-map" and doc["schema_version"] == 1
    assert sorted(p.name for p in (tmp_path / "site" / "images").iterdir()) == sorted(
        f"{i}.png" for i in original.graph.images
    )
    assert [p.name for p in tmp_path.iterdir()] == ["site"]  # no temporary folders left


def _fields(img: MapImage) -> dict[str, Any]:
    return {f: getattr(img, f) for f in img.__slots__}


def test_save_refuses_to_overwrite_unless_asked(saved: TopoMap, tmp_path: Path) -> None:
    with pytest.raises(MapError, match="already exists"):
        save_map(ring(), tmp_path / "site")
    again = save_map(saved, tmp_path / "site", overwrite=True)  # from its own directory
    assert again.edges == saved.edges
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    with pytest.raises(MapError, match="not a map directory; not replacing"):
        save_map(ring(), tmp_path / "notes", overwrite=True)
    assert (tmp_path / "notes" / "todo.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes", "site"]


def test_save_carries_roomnet_and_the_loader_ignores_it(saved: TopoMap, tmp_path: Path) -> None:
    rn = tmp_path / "site" / "roomnet"
    rn.mkdir()
    (rn / "backbone.onnx").write_bytes(b"\x08\x01garbage")
    (rn / "meta.json").write_text(
        json.dumps({"classes": ["dock", "storage", "packing", "office", "transit"]})
    )
    loaded = load_map(tmp_path / "site")
    assert loaded.roomnet_dir == rn
    check = check_roomnet(tmp_path / "site", loaded.rooms)
    assert check.present and check.missing_files == ["roomnet/head.onnx"] and not check.problems
    copy = save_map(loaded, tmp_path / "copy")
    assert (tmp_path / "copy" / "roomnet" / "backbone.onnx").read_bytes() == b"\x08\x01garbage"
    assert copy.roomnet_dir is not None


def test_roomnet_class_list_and_hashes_are_checked(saved: TopoMap, tmp_path: Path) -> None:
    root = tmp_path / "site"
    rn = root / "roomnet"
    rn.mkdir()
    for f in ("backbone.onnx", "head.onnx"):
        (rn / f).write_bytes(f.encode())
    (rn / "meta.json").write_text(
        json.dumps(
            {"classes": ["dock", "aisle", "transit"], "hashes": {"head.onnx": "0" * 64, "int8.onnx": ""}}
        )
    )
    check = check_roomnet(root, saved.rooms)
    assert not check.ok
    assert "not in the map: aisle" in check.problems[0]
    assert "rooms RoomNet does not know: storage, packing, office" in check.problems[0]
    assert "head.onnx: sha256 does not match" in check.problems[1]
    assert "int8.onnx: listed in meta.json hashes but missing" in check.problems[2]
    (rn / "meta.json").write_text("{not json")
    assert "unreadable JSON" in check_roomnet(root, saved.rooms).problems[0]


# --------------------------------------------------------------------------------- corruption


JsonEdit = Callable[[dict[str, Any]], object]  # an in-place change to map.json's document


def _corrupt_json(root: Path, change: JsonEdit) -> None:
    doc = json.loads((root / MAP_FILE).read_text())
    change(doc)
    (root / MAP_FILE).write_text(json.dumps(doc))


def test_missing_map_json_and_not_a_directory(saved: TopoMap, tmp_path: Path) -> None:
    root = tmp_path / "site"
    (root / MAP_FILE).unlink()
    with pytest.raises(MapError, match=r"site/map\.json: missing"):
        load_map(root)
    with pytest.raises(MapError, match="no such map directory"):
        load_map(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(MapError, match="not a map directory"):
        load_map(tmp_path / "file")


def test_bad_json_names_line_and_column(saved: TopoMap, tmp_path: Path) -> None:
    path = tmp_path / "site" / MAP_FILE
    path.write_text('{\n  "format": "roomnav-map",\n  "rooms": [,]\n}')
    with pytest.raises(MapError, match=r"map\.json: bad JSON at line 3 column 13"):
        load_map(tmp_path / "site")
    path.write_bytes(b"\xff\xfe")
    with pytest.raises(MapError, match=r"map\.json: not UTF-8"):
        load_map(tmp_path / "site")
    path.write_text("[]")
    with pytest.raises(MapError, match=r"map\.json: expected a JSON object"):
        load_map(tmp_path / "site")


def test_wrong_schema_version_or_format(saved: TopoMap, tmp_path: Path) -> None:
    root = tmp_path / "site"
    _corrupt_json(root, lambda d: d.update(schema_version=2))
    with pytest.raises(
        MapError, match=r"map\.json: schema_version 2 is not supported \(this roomnav reads 1\)"
    ):
        load_map(root)
    _corrupt_json(root, lambda d: d.update(schema_version=1, format="something-else"))
    with pytest.raises(MapError, match="format is 'something-else'"):
        load_map(root)


def test_missing_image_names_the_file_and_its_use(saved: TopoMap, tmp_path: Path) -> None:
    (tmp_path / "site" / "images" / "img-0003.png").unlink()
    with pytest.raises(
        MapError, match=r"images/img-0003\.png: missing \(image img-0003, exemplar of storage\)"
    ):
        load_map(tmp_path / "site")


def test_corrupt_png_is_named(saved: TopoMap, tmp_path: Path) -> None:
    path = tmp_path / "site" / "images" / "img-0009.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # cut short
    with pytest.raises(MapError, match=r"images/img-0009\.png: unreadable PNG .*transit dock->storage"):
        load_map(tmp_path / "site")
    path.write_bytes(b"GIF89a....")
    with pytest.raises(MapError, match=r"images/img-0009\.png: not a PNG file"):
        load_map(tmp_path / "site")


def test_hash_mismatch_is_named(saved: TopoMap, tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "site" / "images" / "img-0002.png"
    bgr = cv2.imread(str(path))
    assert bgr is not None
    bgr[0, 0] = 255 - bgr[0, 0]  # one pixel changed: still a fine PNG, not the stored one
    cv2.imwrite(str(path), bgr)
    with pytest.raises(MapError, match=r"images/img-0002\.png: sha256 .* does not match map\.json"):
        load_map(tmp_path / "site")


def test_image_of_another_size_is_named(saved: TopoMap, tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "site" / "images" / "img-0002.png"
    cv2.imwrite(str(path), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(MapError, match=r"img-0002\.png: 10x10 pixels, map\.json says 64x48"):
        load_map(tmp_path / "site")


def test_unknown_room_in_an_edge_is_named(saved: TopoMap, tmp_path: Path) -> None:
    _corrupt_json(tmp_path / "site", lambda d: d["edges"][2].update(dst="aisle"))
    with pytest.raises(MapError, match=r"map\.json: edges\[2\] \(storage->aisle\): unknown room 'aisle'"):
        load_map(tmp_path / "site")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["rooms"][0].pop("name"), r"rooms\[0\]: missing key 'name'"),
        (lambda d: d["edges"][0].update(cost_s="fast"), r"edges\[0\]\.cost_s: expected a finite number"),
        (lambda d: d["edges"][0].update(transit=[]), r"edges\[0\] \(dock->storage\): empty transit set"),
        (lambda d: d["edges"][0].update(transit=["img-9999"]), r"transit image 'img-9999' is not in images"),
        (lambda d: d["edges"][0].update(dst="dock"), "an edge must join two different rooms"),
        (lambda d: d["edges"].append(d["edges"][0]), "duplicate edge"),
        (lambda d: d["rooms"][1].update(exemplars=[]), "room storage: no exemplar images"),
        (lambda d: d["rooms"][1].update(name="transit"), "reserved for RoomNet's transit class"),
        (lambda d: d["images"][0].update(file="../../etc/passwd"), "file must be images/img-0001.png"),
        (lambda d: d["images"][0].update(room="attic"), "image img-0001: unknown room 'attic'"),
        (lambda d: d["images"].append(d["images"][0]), r"images\[\d+\]: duplicate image id 'img-0001'"),
        (lambda d: d.pop("camera"), "map: missing key 'camera'"),
        (lambda d: d["camera"].update(width=2.5), r"camera\.width: expected an integer"),
    ],
)
def test_every_inconsistency_is_named(saved: TopoMap, tmp_path: Path, change: JsonEdit, message: str) -> None:
    _corrupt_json(tmp_path / "site", change)
    with pytest.raises(MapError, match=message) as err:
        load_map(tmp_path / "site")
    assert str(tmp_path / "site" / MAP_FILE) in str(err.value)


def test_several_problems_are_counted(saved: TopoMap, tmp_path: Path) -> None:
    for name in ("img-0001.png", "img-0002.png"):
        (tmp_path / "site" / "images" / name).unlink()
    with pytest.raises(MapError, match=r"\(and 1 more; see roomnav map check"):
        load_map(tmp_path / "site")


# ------------------------------------------------------------------------------------- plans


def test_plan_is_dijkstra_on_distance_when_every_edge_has_it() -> None:
    m = ring()
    plan = m.plan("dock", "packing")
    assert [str(e) for e in plan] == ["dock->packing"]  # 3 m beats 5 + 6 m
    assert m.plan_cost(plan) == pytest.approx(3.0)
    by_time = m.plan("dock", "packing", weight="time")
    assert [str(e) for e in by_time] == ["dock->office", "office->packing"]  # 17 s beats 40 s and 22 s
    assert m.plan_cost(by_time, weight="time") == pytest.approx(17.0)
    assert m.plan("office", "office") == []
    assert [str(e) for e in m.plan("packing", "dock")] == ["packing->office", "office->dock"]
    transit = m.transit_set("dock", "packing")
    assert [img.approach_s for img in transit] == [-2.0, -1.0, 0.5]


def test_plan_uses_time_when_some_edge_has_no_distance() -> None:
    b = Builder()
    for name in ("a", "b", "c"):
        b.room(name, [1.0])
    b.edge("a", "b", 10.0, 5.0, None)
    b.edge("b", "c", 20.0, 5.0, 100.0)
    b.edge("a", "c", 30.0, 20.0, 1.0)
    m = b.map()
    assert [str(e) for e in m.plan("a", "c")] == ["a->b", "b->c"]
    with pytest.raises(MapError, match="some edges have no odometry cost"):
        m.plan("a", "c", weight="distance")


def test_no_path_lists_the_reachable_rooms() -> None:
    b = Builder()
    for name in ("a", "b", "c", "d"):
        b.room(name, [1.0])
    b.edge("a", "b", 10.0, 1.0)
    b.edge("b", "c", 20.0, 1.0)
    b.edge("d", "a", 30.0, 1.0)
    m = b.map()
    with pytest.raises(
        NoPath, match=r"no path from room 'a' to room 'd': from 'a' the map reaches only b, c"
    ) as err:
        m.plan("a", "d")
    assert err.value.reachable == ["b", "c"] and isinstance(err.value, MapError)
    with pytest.raises(NoPath, match="reaches only itself"):
        m.plan("c", "a")
    with pytest.raises(MapError, match="unknown room 'attic'; the map has a, b, c, d"):
        m.plan("a", "attic")


def test_neighbours_and_adjacency_in_class_order() -> None:
    m = ring()
    assert m.neighbours("dock") == ["storage", "packing", "office"]
    assert m.neighbours("storage") == ["dock", "packing"]
    classes = ["office", "dock", "transit", "storage", "packing"]
    a = m.adjacency(classes)
    want = np.array(
        [
            [1, 1, 1, 0, 1],  # office -> dock, packing
            [1, 1, 1, 1, 1],  # dock -> office, storage, packing
            [1, 1, 1, 1, 1],  # transit: between any two rooms
            [0, 1, 1, 1, 1],  # storage -> dock, packing
            [1, 0, 1, 1, 1],  # packing -> office, storage (no packing->dock)
        ],
        dtype=np.float64,
    )
    assert np.array_equal(a, want)
    sym = m.adjacency(classes, undirected=True)
    assert np.array_equal(sym, sym.T) and sym[4, 1] == 1.0
    assert np.array_equal(m.adjacency(), m.adjacency(m.rooms))
    with pytest.raises(MapError, match=r"classes \['aisle'\] are not rooms"):
        m.adjacency(["dock", "aisle"])


def test_strong_connectivity_report() -> None:
    assert ring().unreachable_rooms() == [] and ring().connectivity() == []
    b = Builder()
    for name in ("a", "b", "c", "d", "e"):
        b.room(name, [1.0])
    b.edge("a", "b", 10.0, 1.0)
    b.edge("b", "a", 11.0, 1.0)
    b.edge("b", "c", 20.0, 1.0)  # c: a way in, none out
    b.edge("d", "a", 30.0, 1.0)  # d: a way out, none in; e: nothing at all
    m = b.map()
    assert m.unreachable_rooms() == ["c", "d", "e"]
    assert m.connectivity() == [
        "c: can be entered but no edge leads back to a",
        "d: can be left but no edge leads into it from a",
        "e: not connected to a in either direction",
    ]
    assert m.reachable_from("d") == ["a", "b", "c"]


# ------------------------------------------------------------------------------------- edits


def _saved_edit(graph: RoomGraph, m: TopoMap, root: Path) -> TopoMap:
    return save_map(TopoMap(graph, m.root, m._pixels), root, overwrite=True)


def test_rename_room(saved: TopoMap, tmp_path: Path) -> None:
    g = rename_room(saved.graph, "dock", "loading-dock")
    assert [r.name for r in g.rooms] == ["loading-dock", "storage", "packing", "office"]
    assert {e.src for e in g.edges} >= {"loading-dock"} and "dock" not in {e.dst for e in g.edges}
    assert all(img.room != "dock" for img in g.images.values())
    assert g.history[-1].endswith("rename dock loading-dock")
    m = _saved_edit(g, saved, tmp_path / "site")
    assert load_map(tmp_path / "site").plan("loading-dock", "packing")[0].src == "loading-dock"
    assert m.graph.history == g.history
    with pytest.raises(MapEditError, match="a room 'office' already exists"):
        rename_room(g, "storage", "office")
    with pytest.raises(MapError, match="bad room name 'two words'"):
        rename_room(g, "storage", "two words")
    with pytest.raises(MapError, match="unknown room 'attic'"):
        rename_room(g, "attic", "x")


def _approach_s(img: MapImage) -> float:
    """A transit image's ``approach_s``, which merged edges keep."""
    assert img.approach_s is not None, img.id
    return img.approach_s


def test_merge_rooms_joins_edges_and_drops_the_inner_ones(saved: TopoMap, tmp_path: Path) -> None:
    g = merge_rooms(saved.graph, "storage", "office", into="back")
    assert [r.name for r in g.rooms] == ["dock", "back", "packing"]
    edges = {e.key: e for e in g.edges}
    # dock->storage (10 s) and dock->office (8 s) become one edge with both crossings.
    joined = edges[("dock", "back")]
    assert joined.crossings == 2 and sorted(joined.crossing_costs_s) == [8.0, 10.0]
    assert joined.cost_s == pytest.approx(9.0) and joined.cost_m == pytest.approx(4.5)
    assert len(joined.transit) == 6
    approach = [_approach_s(g.images[i]) for i in joined.transit]
    assert approach == sorted(approach)  # pooled in approach order
    assert set(edges) == {
        ("dock", "back"),
        ("back", "dock"),
        ("back", "packing"),
        ("packing", "back"),
        ("dock", "packing"),
    }
    assert set(g.room("back").exemplars) == set(
        saved.room("storage").exemplars + saved.room("office").exemplars
    )
    assert {img.room for img in g.images.values()} == {"dock", "back", "packing"}
    _saved_edit(g, saved, tmp_path / "site")
    assert load_map(tmp_path / "site").unreachable_rooms() == []
    with pytest.raises(MapEditError, match="same room"):
        merge_rooms(saved.graph, "dock", "dock")
    with pytest.raises(MapEditError, match="a room 'packing' already exists"):
        merge_rooms(saved.graph, "dock", "office", into="packing")


def _hall() -> TopoMap:
    """A long hall entered from the dock and left to the office; split it in the middle."""
    b = Builder()
    b.room("dock", [1.0, 2.0])
    b.room("hall", [10.0, 11.0, 12.0, 13.0])
    b.room("office", [25.0, 26.0])
    b.edge("dock", "hall", 9.0, 8.0)  # hall-side image at 9.5 s
    b.edge("hall", "office", 20.0, 11.0)  # hall-side images at 18 and 19 s
    b.edge("office", "dock", 30.0, 5.0)
    return b.map()


def test_split_room_moves_later_images_and_reattaches_edges(tmp_path: Path) -> None:
    m = save_map(_hall(), tmp_path / "hall")
    g = split_room(m.graph, "hall", "img-0004", "hall-far")
    assert [r.name for r in g.rooms] == ["dock", "hall", "hall-far", "office"]
    assert g.room("hall").exemplars == ("img-0003", "img-0004")
    assert g.room("hall-far").exemplars == ("img-0005", "img-0006")
    keys = [e.key for e in g.edges]
    assert keys == [("dock", "hall"), ("hall-far", "office"), ("office", "dock"), ("hall", "hall-far")]
    inner = g.edge("hall", "hall-far")
    assert inner.transit == ("img-0003", "img-0004", "img-0005", "img-0006")
    assert [g.images[i].approach_s for i in inner.transit] == [-1.5, -0.5, 0.5, 1.5]  # door at 11.5 s
    assert {g.images[i].room for i in g.edge("hall-far", "office").transit} == {"hall-far", "office"}
    saved = _saved_edit(g, m, tmp_path / "hall")
    assert [str(e) for e in saved.plan("dock", "office")] == [
        "dock->hall",
        "hall->hall-far",
        "hall-far->office",
    ]
    assert saved.unreachable_rooms() == []


def test_split_refusals(tmp_path: Path) -> None:
    g = _hall().graph
    with pytest.raises(MapEditError, match="hall-far would have no exemplar image"):
        split_room(g, "hall", "img-0006", "hall-far")  # the last exemplar: nothing after it
    with pytest.raises(MapEditError, match="was seen in 'dock', not in 'hall'"):
        split_room(g, "hall", "img-0001", "x")
    with pytest.raises(MapEditError, match="unknown image 'img-9999'"):
        split_room(g, "hall", "img-9999", "x")
    with pytest.raises(MapEditError, match="a room 'office' already exists"):
        split_room(g, "hall", "img-0004", "office")


def test_remove_image_keeps_every_set_non_empty(saved: TopoMap, tmp_path: Path) -> None:
    g = remove_image(saved.graph, "img-0009")  # a transit image of dock->storage
    assert "img-0009" not in g.images and len(g.edge("dock", "storage").transit) == 2
    g = remove_image(g, "img-0001")
    assert g.room("dock").exemplars == ("img-0002",)
    with pytest.raises(MapEditError, match="img-0002 is the last exemplar of room dock"):
        remove_image(g, "img-0002")
    saved_map = _saved_edit(g, saved, tmp_path / "site")
    assert not (tmp_path / "site" / "images" / "img-0009.png").exists()
    assert saved_map.graph.images.keys() == g.images.keys()


def test_removing_the_last_transit_image_is_refused() -> None:
    g = ring().graph
    g = remove_image(remove_image(g, "img-0009"), "img-0010")
    with pytest.raises(
        MapEditError, match=r"last transit image of edge dock->storage; remove the edge instead"
    ):
        remove_image(g, "img-0011")
    with pytest.raises(MapEditError, match="unknown image"):
        remove_image(g, "img-0009")


def test_remove_edge_drops_its_images(saved: TopoMap, tmp_path: Path) -> None:
    g = remove_edge(saved.graph, "dock", "packing")
    assert ("dock", "packing") not in {e.key for e in g.edges}
    gone = set(saved.edge("dock", "packing").transit)
    assert gone and not gone & set(g.images)
    m = _saved_edit(g, saved, tmp_path / "site")
    assert [str(e) for e in m.plan("dock", "packing")] == ["dock->office", "office->packing"]
    with pytest.raises(MapError, match="no edge dock->packing"):
        remove_edge(g, "dock", "packing")
    # Removing both ways out of a room leaves a valid map that says what is unreachable.
    cut = remove_edge(remove_edge(g, "office", "dock"), "office", "packing")
    assert TopoMap(cut).unreachable_rooms() == ["office"]


def test_a_refused_edit_leaves_the_directory_alone(saved: TopoMap, tmp_path: Path) -> None:
    before = (tmp_path / "site" / MAP_FILE).read_bytes()
    with pytest.raises(MapEditError):
        rename_room(saved.graph, "dock", "office")
    assert (tmp_path / "site" / MAP_FILE).read_bytes() == before


def test_copy_of_a_map_directory_loads_anywhere(saved: TopoMap, tmp_path: Path) -> None:
    shutil.copytree(tmp_path / "site", tmp_path / "elsewhere")
    assert load_map(tmp_path / "elsewhere").edges == saved.edges  # paths are relative
