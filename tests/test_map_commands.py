"""`roomnav map build|check|show|edit`: exit codes, PASS/FAIL lines, one-line errors, the PNG."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from app import cli
from app.log import setup_logging
from app.recording import RecordingWriter
from app.topomap import (
    MAP_FILE,
    CameraModel,
    MapImage,
    Room,
    RoomGraph,
    TopoMap,
    TransitEdge,
    load_map,
    save_map,
)
from hal.types import Frame, Intrinsics

W, H = 160, 120


@pytest.fixture(autouse=True)
def cli_logs() -> Iterator[None]:
    yield
    setup_logging("warning", stream=sys.__stderr__)  # the CLI bound logging to the captured stderr


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _texture(seed: int) -> np.ndarray:
    """A busy, seed-specific picture: blobs and lines (plenty of ORB keypoints)."""
    rng = np.random.default_rng(seed)
    img = np.full((H, W, 3), rng.integers(60, 200, 3), np.uint8)
    for _ in range(40):
        colour = tuple(int(v) for v in rng.integers(0, 255, 3))
        p = tuple(int(v) for v in rng.integers(0, (W, H)))
        q = tuple(int(v) for v in rng.integers(0, (W, H)))
        if rng.random() < 0.5:
            cv2.circle(img, p, int(rng.integers(3, 14)), colour, -1)
        else:
            cv2.line(img, p, q, colour, 2)
    return img


def small_map() -> TopoMap:
    """A hand-made three-room map: a <-> b <-> c (random-texture images)."""
    images: dict[str, MapImage] = {}
    pixels: dict[str, np.ndarray] = {}

    def image(room: str, t: float, approach: float | None = None) -> str:
        image_id = f"img-{len(images) + 1:04d}"
        pixels[image_id] = _texture(len(images))
        images[image_id] = MapImage(image_id, "", "", room, t, "r.mcap", W, H, 100, 900.0, approach, None)
        return image_id

    rooms = [Room(r, (image(r, 10.0 * i), image(r, 10.0 * i + 1))) for i, r in enumerate("abc")]
    edges = []
    for k, (src, dst) in enumerate([("a", "b"), ("b", "a"), ("b", "c"), ("c", "b")]):
        ids = (image(src, 50.0 + k, -1.0), image(src, 50.5 + k, -0.5), image(dst, 51.0 + k, 0.5))
        edges.append(TransitEdge(src, dst, ids, 6.0 + k, None, 1, ("r.mcap",), (6.0 + k,), ()))
    camera = CameraModel(W, H, 130.0, 130.0, 80.0, 60.0)
    return TopoMap(RoomGraph(camera, tuple(rooms), tuple(edges), images, created="test"), None, pixels)


@pytest.fixture
def site(tmp_path: Path) -> Path:
    save_map(small_map(), tmp_path / "site")
    return tmp_path / "site"


def _two_room_drive(path: Path, labels: bool = True) -> None:
    """red room 6 s -> blue room 6 s -> red room 4 s, 5 fps, labelled per change."""
    intr = Intrinsics(W, H, 130.0, 130.0, 80.0, 60.0)
    walls = {"red": _texture(101), "blue": _texture(202)}
    plan = [("red", 0.0, 6.0), ("blue", 6.0, 12.0), ("red", 12.0, 16.0)]
    rng = np.random.default_rng(0)
    with RecordingWriter(path, metadata={"clock": "sim"}, wall_clock=None) as w:
        for i in range(16 * 5):
            t = i / 5
            room = next(r for r, a, b in plan if a <= t < b)
            shift = np.array([[1, 0, (i % 20) - 10], [0, 1, 0]], np.float32)
            img = cv2.warpAffine(walls[room], shift, (W, H), borderMode=cv2.BORDER_REFLECT)
            img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
            w.write_frame(Frame(10.0 + t, i, img, intr))
        if labels:
            for room, a, _ in plan:
                w.write_label(10.0 + a, room, "manual")


# ------------------------------------------------------------------------------------------ build


def test_build_writes_a_map_and_refuses_to_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    drive = tmp_path / "drive.mcap"
    _two_room_drive(drive)
    code, out, _ = run(["map", "build", str(drive), "--out", str(tmp_path / "m")], capsys)
    assert code == 0
    assert "2 rooms, 2 edges" in out and "edge red->blue" in out and "edge blue->red" in out
    assert "roomnav map show" in out
    m = load_map(tmp_path / "m")
    assert m.rooms == ["red", "blue"] and {e.key for e in m.edges} == {("red", "blue"), ("blue", "red")}
    code, _, err = run(["map", "build", str(drive), "--out", str(tmp_path / "m")], capsys)
    assert code == 2 and "already exists (use --force" in err and err.count("\n") == 1
    code, _, _ = run(
        ["map", "build", str(drive), "--out", str(tmp_path / "m"), "--force", "--exemplars", "2"], capsys
    )
    assert code == 0 and all(len(r.exemplars) <= 2 for r in load_map(tmp_path / "m").graph.rooms)


def test_build_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bare = tmp_path / "bare.mcap"
    _two_room_drive(bare, labels=False)
    code, _, err = run(["map", "build", str(bare), "--out", str(tmp_path / "m")], capsys)
    assert code == 2 and "bare.mcap: no room labels" in err and err.count("\n") == 1
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    code, _, err = run(["map", "build", str(junk), "--out", str(tmp_path / "m")], capsys)
    assert code == 2 and "junk.mcap" in err and err.count("\n") == 1
    assert not (tmp_path / "m").exists()


# ------------------------------------------------------------------------------------------ check


def test_check_passes_a_good_map(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert code == 0
    lines = out.splitlines()
    for name in ("map.json", "structure", "images", "hashes", "connectivity", "camera"):
        assert any(line.startswith(f"PASS  {name}:") for line in lines), name
    assert any(line.startswith("WARN  roomnet: roomnet/ absent") for line in lines)
    assert lines[-1] == "result: PASS"


def test_check_names_broken_files_and_exits_1(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (site / "images" / "img-0002.png").unlink()
    corrupt = site / "images" / "img-0005.png"
    corrupt.write_bytes(corrupt.read_bytes()[:100])
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert code == 1
    assert "FAIL  images: 2 of 18 missing or unreadable" in out
    assert "img-0002.png: missing (image img-0002, exemplar of a)" in out
    assert "img-0005.png: unreadable PNG" in out
    assert "PASS  hashes" in out and out.rstrip().endswith("result: FAIL (1 checks failed)")


def test_check_hash_mismatch(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cv2.imwrite(str(site / "images" / "img-0003.png"), np.zeros((H, W, 3), np.uint8))
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert (
        code == 1 and "FAIL  hashes: 1 of 18 do not match map.json" in out and "img-0003.png: sha256" in out
    )


def test_check_without_map_json_skips_the_rest(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (site / MAP_FILE).write_text('{"format": "roomnav-map", "schema_version": 7}')
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert code == 1
    assert "FAIL  map.json:" in out and "schema_version 7 is not supported" in out
    assert out.count("SKIP") == 5


def test_check_lists_unreachable_rooms(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["map", "edit", str(site), "remove-edge", "c", "b"], capsys)
    assert code == 0 and "WARNING: c: can be entered but no edge leads back to a" in out
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert code == 1
    assert "FAIL  connectivity: not strongly connected; unreachable rooms: c" in out
    assert "c: can be entered but no edge leads back to a" in out


def test_check_roomnet_class_list(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rn = site / "roomnet"
    rn.mkdir()
    for f in ("backbone.onnx", "head.onnx"):
        (rn / f).write_bytes(b"onnx")
    (rn / "meta.json").write_text(json.dumps({"classes": ["a", "b", "c", "transit"]}))
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert code == 0 and "PASS  roomnet:" in out
    (rn / "meta.json").write_text(json.dumps({"classes": ["a", "b", "transit"]}))
    code, out, _ = run(["map", "check", str(site), "--json"], capsys)
    report = json.loads(out)
    assert code == 1 and not report["ok"]
    roomnet = next(c for c in report["checks"] if c["name"] == "roomnet")
    assert roomnet["status"] == "FAIL" and "rooms RoomNet does not know: c" in roomnet["problems"][0]
    assert {c["name"]: c["status"] for c in report["checks"]}["images"] == "PASS"


# ------------------------------------------------------------------------------------------- show


def test_show_writes_a_png_of_sane_size(
    site: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "out" / "site.png"
    code, out, _ = run(["map", "show", str(site), "--out", str(png)], capsys)
    assert code == 0 and "3 rooms, 4 edges drawn" in out
    img = cv2.imread(str(png))
    assert img is not None
    h, w = img.shape[:2]
    assert w == 1600 and 700 < h < 2500
    assert img.std() > 20  # not a blank page


def test_show_an_invalid_map_is_one_line(
    site: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (site / "images" / "img-0001.png").unlink()
    code, _, err = run(["map", "show", str(site), "--out", str(tmp_path / "x.png")], capsys)
    assert code == 2 and "img-0001.png: missing" in err and err.count("\n") == 1


# ------------------------------------------------------------------------------------------- edit


def test_edit_rename_merge_remove(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(["map", "edit", str(site), "rename", "a", "dock"], capsys)
    assert code == 0 and "renamed room a to dock" in out
    assert load_map(site).rooms == ["dock", "b", "c"]
    code, out, _ = run(["map", "edit", str(site), "remove-image", "img-0001"], capsys)
    assert code == 0 and "img-0001" not in load_map(site).graph.images
    assert not (site / "images" / "img-0001.png").exists()
    code, out, _ = run(["map", "edit", str(site), "merge", "b", "c", "--into", "back"], capsys)
    assert code == 0 and "now 2 rooms, 2 edges" in out
    m = load_map(site)
    assert m.rooms == ["dock", "back"] and {e.key for e in m.edges} == {("dock", "back"), ("back", "dock")}
    assert len(m.graph.history) == 3
    code, out, _ = run(["map", "check", str(site)], capsys)
    assert code == 0


def test_edit_split(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Room b's images in time order: exemplars img-0003 (10 s), img-0004 (11 s), then transit images.
    code, out, _ = run(
        ["map", "edit", str(site), "split", "b", "--at-image", "img-0003", "--name", "b2"], capsys
    )
    assert code == 0 and "images now in b2" in out
    m = load_map(site)
    assert m.rooms == ["a", "b", "b2", "c"] and ("b", "b2") in {e.key for e in m.edges}


def test_refused_edits_are_one_line_and_leave_the_map(site: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = (site / MAP_FILE).read_bytes()
    for argv, message in [
        (["rename", "a", "b"], "a room 'b' already exists"),
        (["rename", "a", "bad name"], "bad room name"),
        (["remove-edge", "a", "c"], "no edge a->c"),
        (["split", "a", "--at-image", "img-0003"], "was seen in 'b', not in 'a'"),
    ]:
        code, _, err = run(["map", "edit", str(site), *argv], capsys)
        assert code == 2 and message in err and err.count("\n") == 1, argv
    assert (site / MAP_FILE).read_bytes() == before
    assert run(["map", "edit", str(site), "remove-image", "img-0001"], capsys)[0] == 0
    code, _, err = run(["map", "edit", str(site), "remove-image", "img-0002"], capsys)
    assert code == 2 and "last exemplar of room a" in err
    missing = site.parent / "nope"
    code, _, err = run(["map", "edit", str(missing), "rename", "a", "z"], capsys)
    assert code == 2 and f"{missing}: no such map directory" in err
