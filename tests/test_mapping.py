"""Labelled recordings -> room graph: runs and flicker, crossings, distinctive transit sets in
approach order, near-duplicates and blur rejected, merging across recordings, costs, the build.

The test site: four rooms with strongly different walls (three procedural textures and the real
TUM office), driven through twice. Approaching a door, the next room shows through a doorway that
grows as the robot comes closer, so the frames along an approach differ and have an order.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import pytest
from _images import read_rgb
from _synthetic import wall_texture

from app.labels import LabelSpan
from app.mapping import (
    Candidate,
    FrameScore,
    MappingConfig,
    MappingError,
    build_graph,
    build_map,
    find_crossings,
    merge_selected,
    room_runs,
    select_frames,
)
from app.recording import RecordingWriter
from app.topomap import MapError, MapImage, TopoMap, load_map
from hal.types import Frame, Intrinsics, UInt8Image

W, H = 320, 240
FPS = 5.0
T0 = 100.0  # recordings start at this HAL time: labels count from the first message
SPEED = 0.5  # m/s along the drive (odometry)
INTR = Intrinsics(W, H, 267.7, 269.6, 160.0, 123.8, "brown_conrady", (0.1, -0.2, 0.0, 0.0, 0.0))

KINDS = {"dock": "stripes", "aisle": "checker", "office": "tum", "storage": "bricks"}


# ------------------------------------------------------------------------------- the test world


def _wall(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A long wall of one style with unique decals (so no two views are alike)."""
    return wall_texture(kind, rng, width=2400, decals=120)


class World:
    """Views of each room: a panned wall, or the TUM office frames with camera shake."""

    def __init__(self, tum: list[np.ndarray], seed: int = 7) -> None:
        self.rng = np.random.default_rng(seed)
        self.tum = tum
        self.walls = {room: _wall(kind, self.rng) for room, kind in KINDS.items() if kind != "tum"}

    def view(self, room: str, s: float) -> np.ndarray:
        """What the camera sees ``s`` seconds into its stay in ``room``."""
        if KINDS[room] == "tum":
            src = self.tum[int(s) % len(self.tum)]  # the TUM frames are ~1 s apart
            dx, dy = 3.0 * np.sin(7.0 * s), 3.0 * np.cos(5.0 * s)
            return cv2.warpAffine(
                src, np.array([[1, 0, dx], [0, 1, dy]], np.float32), (W, H), borderMode=cv2.BORDER_REFLECT
            )
        wall = self.walls[room]
        x = int(40 + 30.0 * s) % (wall.shape[1] - 400)  # the robot drives along the wall
        return cv2.resize(wall[20:280, x : x + 350], (W, H), interpolation=cv2.INTER_AREA)

    def approaching(self, room: str, s: float, nxt: str, d: float) -> np.ndarray:
        """The view in ``room`` with the door to ``nxt`` ahead, ``d`` seconds before crossing:
        the doorway (and the next room through it) grows as the robot comes closer."""
        img = self.view(room, s).copy()
        f = float(np.clip(0.25 + 0.75 * (1.0 - d / 3.0), 0.25, 1.0))
        dw, dh = int(W * f * 0.8), int(H * f * 0.95)
        x0, y0 = (W - dw) // 2, H - dh
        inside = cv2.resize(self.view(nxt, 0.0), (dw, dh), interpolation=cv2.INTER_AREA)
        img[y0:H, x0 : x0 + dw] = inside
        cv2.rectangle(img, (x0, y0), (x0 + dw - 1, H - 1), (60, 40, 20), max(2, int(8 * f)))
        return img


@dataclass
class Drive:
    """What a test recording holds, for the assertions."""

    path: Path
    changes: list[tuple[float, str, str]]  # (time, from, to) of every true crossing
    blurred: list[float] = field(default_factory=list)
    burst: tuple[float, float] | None = None


def write_drive(
    path: Path,
    world: World,
    segments: list[tuple[str, float]],
    *,
    label_overrides: Sequence[tuple[float, float, str]] = (),
    blur_at: tuple[float, float] | None = None,
    burst_at: tuple[float, float] | None = None,
    odometry: bool = True,
    seed: int = 1,
) -> Drive:
    """A drive through ``segments`` (room, seconds). ``label_overrides`` (start, end, room) put
    other labels over the truth (flicker; "" = unlabelled); ``blur_at`` blurs the frames in that
    time range, ``burst_at`` freezes the camera there (identical frames)."""
    rng = np.random.default_rng(seed)
    starts = np.cumsum([0.0] + [d for _, d in segments])
    n = int(starts[-1] * FPS)
    drive = Drive(
        path, [(T0 + starts[i], segments[i - 1][0], segments[i][0]) for i in range(1, len(segments))]
    )
    frozen: np.ndarray | None = None
    with RecordingWriter(path, metadata={"clock": "sim"}, wall_clock=None) as w:
        for i in range(n):
            s = i / FPS
            k = int(np.searchsorted(starts, s, side="right") - 1)
            room, into = segments[k][0], s - starts[k]
            to_door = starts[k + 1] - s
            if k + 1 < len(segments) and to_door <= 3.0:
                img = world.approaching(room, into, segments[k + 1][0], to_door)
            else:
                img = world.view(room, into)
            t = T0 + s
            if burst_at is not None and burst_at[0] <= s < burst_at[1]:
                frozen = img if frozen is None else frozen
                img = frozen  # the robot stopped: the same picture, bit for bit
                drive.burst = (T0 + burst_at[0], T0 + burst_at[1])
            else:
                img = np.clip(img.astype(np.int16) + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
            if blur_at is not None and blur_at[0] <= s < blur_at[1]:
                img = cast(UInt8Image, cv2.GaussianBlur(img, (0, 0), 4.0))  # cv2 types it MatLike
                drive.blurred.append(t)
            w.write_frame(Frame(t, i, img, INTR), jpeg_quality=90)
            if odometry:
                w.write_odometry(t, SPEED * s, 0.0, 0.0, SPEED, 0.0)
        for t, room in _label_events(segments, starts, label_overrides):
            w.write_label(T0 + t, room, "sim")
    return drive


def _label_events(
    segments: list[tuple[str, float]], starts: np.ndarray, overrides: Sequence[tuple[float, float, str]]
) -> list[tuple[float, str]]:
    def truth(s: float) -> str:
        return segments[min(int(np.searchsorted(starts, s, side="right") - 1), len(segments) - 1)][0]

    events = {float(starts[k]): room for k, (room, _) in enumerate(segments)}
    for a, b, room in overrides:
        for t in [t for t in events if a <= t < b]:
            del events[t]
        events[a] = room
        events[b] = truth(b)
    return sorted(events.items())


@pytest.fixture(scope="module")
def tum(shared_data: Path) -> list[np.ndarray]:
    files = sorted((shared_data / "tum-fr3-long-office").glob("*.png"))
    assert len(files) == 17
    return [cv2.resize(read_rgb(f), (W, H)) for f in files]


@pytest.fixture(scope="module")
def world(tum: list[np.ndarray]) -> World:
    return World(tum)


# Drive 1: dock -> aisle -> office -> aisle -> dock -> storage. Labels: dithering on the
# aisle/office door line, a flicker to "storage" inside the office (a wrong label, not a door),
# an unlabelled half second at the aisle->dock door; the camera stops (identical frames) while
# approaching storage, and blurs (a bump) while approaching the office.
DRIVE1 = [("dock", 8.0), ("aisle", 6.0), ("office", 10.0), ("aisle", 6.0), ("dock", 6.0), ("storage", 6.0)]
OVERRIDES1 = [
    (13.6, 13.8, "office"),  # dithering: aisle office aisle | office aisle office
    (13.8, 14.0, "aisle"),
    (14.0, 14.2, "office"),
    (14.2, 14.4, "aisle"),
    (19.0, 19.4, "storage"),  # a wrong label for 0.4 s in the office
    (29.8, 30.3, ""),  # nobody labelled the doorway
]
# Drive 2: storage -> dock -> aisle -> dock: new direction storage->dock, second crossings of
# dock->aisle and aisle->dock (merged with drive 1's).
DRIVE2 = [("storage", 6.0), ("dock", 6.0), ("aisle", 6.0), ("dock", 5.0)]
TRUE_EDGES = {
    ("dock", "aisle"),
    ("aisle", "office"),
    ("office", "aisle"),
    ("aisle", "dock"),
    ("dock", "storage"),
    ("storage", "dock"),
}


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory, world: World) -> tuple[Drive, Drive]:
    folder = tmp_path_factory.mktemp("drives")
    d1 = write_drive(
        folder / "drive1.mcap",
        world,
        DRIVE1,
        label_overrides=OVERRIDES1,
        blur_at=(12.2, 13.0),
        burst_at=(33.0, 35.0),
        seed=1,
    )
    d2 = write_drive(folder / "drive2.mcap", world, DRIVE2, seed=2)
    return d1, d2


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, drives: tuple[Drive, Drive]) -> TopoMap:
    out = tmp_path_factory.mktemp("maps") / "site"
    return build_map([d.path for d in drives], out)


# ------------------------------------------------------------------------------ runs, crossings

CFG = MappingConfig()


def test_runs_absorb_flicker_and_keep_real_stays() -> None:
    spans = [
        LabelSpan(0.0, 5.0, "a"),
        LabelSpan(5.0, 5.3, "b"),  # dithering a b a b
        LabelSpan(5.3, 5.5, "a"),
        LabelSpan(5.5, 9.0, "b"),
        LabelSpan(9.0, 9.4, "c"),  # a short stay between two different rooms is real
        LabelSpan(9.4, 15.0, "d"),
        LabelSpan(15.5, 18.0, "d"),  # a short unlabelled gap inside one room
        LabelSpan(30.0, 35.0, "a"),  # after a long gap: no crossing d->a
        LabelSpan(35.0, 36.0, "transit"),  # the RoomNet class is not a room
        LabelSpan(36.0, 40.0, "b"),
    ]
    runs = room_runs(spans, 100.0, CFG)
    assert [(r.room, r.start, r.end) for r in runs] == [
        ("a", 100.0, 105.5),
        ("b", 105.5, 109.0),
        ("c", 109.0, 109.4),
        ("d", 109.4, 118.0),
        ("a", 130.0, 135.0),
        ("b", 136.0, 140.0),
    ]
    assert runs[3].seconds == pytest.approx(8.1)
    assert runs[4].after_gap and not runs[5].after_gap
    crossings = find_crossings(runs, "r", CFG)
    assert [(c.src, c.dst) for c in crossings] == [("a", "b"), ("b", "c"), ("c", "d"), ("a", "b")]
    first = crossings[0]
    assert (first.t_exit, first.t_enter, first.t_src_entry) == (105.5, 105.5, 100.0)
    assert first.window == (102.5, 106.5)  # approach_s before leaving, after_s into b
    assert crossings[1].window == (106.0, 109.4)  # clipped to the stay in c
    assert crossings[3].t_exit == 135.0 and crossings[3].t_enter == 136.0


def test_dithering_that_ends_in_the_other_room_is_one_crossing() -> None:
    spans = [LabelSpan(0, 4, "a"), LabelSpan(4, 4.2, "b"), LabelSpan(4.2, 4.5, "a"), LabelSpan(4.5, 9, "b")]
    runs = room_runs(spans, 0.0, CFG)
    assert [r.room for r in runs] == ["a", "b"]
    assert runs[0].end == 4.5  # the crossing is where the robot last was in a


# ---------------------------------------------------------------------------------- selection


def _cand(
    key: float, keypoints: int = 300, sharpness: float = 500.0, thumb_seed: int | None = None
) -> Candidate:
    rng = np.random.default_rng(int((key + 100.0) * 1000) if thumb_seed is None else thumb_seed)
    v = rng.normal(size=32 * 24).astype(np.float32)
    v /= np.linalg.norm(v)
    return Candidate("r", int(key * 1e9) + 10**12, "a", FrameScore(keypoints, sharpness, v), key, key, None)


def test_selection_spreads_over_the_approach_in_order() -> None:
    cands = [_cand(-3.0 + 0.1 * i, keypoints=200 + (i * 37) % 100) for i in range(41)]
    chosen = select_frames(cands, 8, 3, CFG)
    keys = [c.key for c in chosen]
    assert len(chosen) == 8 and keys == sorted(keys)
    assert keys[0] < -2.5 and keys[-1] >= 0.5  # from the far end of the approach into the room
    # Within each bin the frame with the most keypoints wins.
    first_bin = [c for c in cands if c.key < -3.0 + 4.0 / 8]
    assert chosen[0] is max(first_bin, key=lambda c: c.score.keypoints)


def test_selection_rejects_blur_few_keypoints_and_duplicates() -> None:
    cands = [_cand(0.1 * i) for i in range(20)]
    blurred = [_cand(0.05 + 0.1 * i, keypoints=400, sharpness=20.0) for i in range(20)]
    flat = [_cand(0.07 + 0.1 * i, keypoints=5) for i in range(20)]
    twins = [_cand(0.03 + 0.1 * i, keypoints=480, thumb_seed=99) for i in range(20)]  # one view, 20 times
    chosen = select_frames(cands + blurred + flat + twins, 8, 3, CFG)
    assert not any(c in blurred or c in flat for c in chosen)
    assert sum(c in twins for c in chosen) == 1  # the best of the burst, once


def test_a_plain_room_is_not_mistaken_for_blur() -> None:
    # Busy stripes before the door, a much smoother wall after it: sharpness is judged locally.
    busy = [_cand(-3.0 + 0.2 * i, sharpness=2500.0) for i in range(15)]
    plain = [replace(_cand(0.2 * i, sharpness=500.0), room="b") for i in range(6)]
    chosen = select_frames(busy + plain, 8, 3, CFG)
    assert any(c.room == "b" for c in chosen) and chosen[-1].key > 0.0


def test_selection_fills_up_to_the_minimum_and_never_returns_nothing() -> None:
    poor = [_cand(0.1 * i, keypoints=10) for i in range(5)]  # all below min_keypoints
    assert len(select_frames(poor, 8, 3, CFG)) == 3
    one = [_cand(0.0, keypoints=1, sharpness=0.0)]
    assert len(select_frames(one, 8, 3, CFG)) == 1
    assert select_frames([], 8, 3, CFG) == []


def test_merging_pools_dedupes_and_rekeys_on_distance() -> None:
    # Two crossings of one door; the second robot drove faster, so times differ but distances agree.
    a = [replace(_cand(-2.0 + 0.5 * i), approach_m=-1.0 + 0.25 * i) for i in range(6)]
    b = [replace(_cand(-1.15 + 0.3 * i), approach_m=-0.9 + 0.25 * i) for i in range(6)]
    # The same view as a[2] seen again in the second drive, with fewer keypoints: a near-duplicate.
    twin = replace(b[0], ns=b[0].ns + 1, score=FrameScore(100, 500.0, a[2].score.thumb), approach_m=-0.5)
    pooled = merge_selected([a, [*b, twin]], 20, CFG)
    kept = {m.ns for m in pooled}
    assert twin.ns not in kept and a[2].ns in kept and len(pooled) == 12
    merged = merge_selected([a, [*b, twin]], 8, CFG)  # too many: re-spread over the approach
    assert len(merged) == 8
    assert [m.key for m in merged] == sorted(m.key for m in merged)
    assert all(m.key == m.approach_m for m in merged)
    assert merge_selected([a], 8, CFG) == a  # one crossing: its own selection stands


def test_config_rejects_nonsense() -> None:
    with pytest.raises(MappingError, match="min_transit_images"):
        MappingConfig(min_transit_images=9, max_transit_images=8)
    with pytest.raises(MappingError, match="approach_s"):
        MappingConfig(approach_s=0.0)
    with pytest.raises(TypeError):
        MappingConfig(aproach_s=2.0)  # type: ignore[call-arg]


# --------------------------------------------------------------------------------- the build


def test_rooms_and_exactly_the_true_adjacencies(built: TopoMap) -> None:
    assert built.rooms == ["dock", "aisle", "office", "storage"]
    assert {e.key for e in built.edges} == TRUE_EDGES
    assert built.unreachable_rooms() == []


def test_crossings_merge_across_recordings_with_median_cost(built: TopoMap) -> None:
    crossings = {e.key: (e.crossings, e.recordings) for e in built.edges}
    assert crossings[("dock", "aisle")] == (2, ("drive1.mcap", "drive2.mcap"))
    assert crossings[("aisle", "dock")] == (2, ("drive1.mcap", "drive2.mcap"))
    assert crossings[("aisle", "office")] == (1, ("drive1.mcap",))  # dithering: one crossing
    assert crossings[("storage", "dock")] == (1, ("drive2.mcap",))
    e = built.edge("dock", "aisle")
    # Time from entering the dock to entering the aisle: 8 s (drive 1, from its start), 6 s (drive 2).
    assert sorted(e.crossing_costs_s) == pytest.approx([6.0, 8.0], abs=0.01)
    assert e.cost_s == pytest.approx(7.0, abs=0.01)
    assert e.cost_m == pytest.approx(SPEED * 7.0, abs=0.05)
    # Across the unlabelled doorway: from entering the aisle (24 s) to the first dock label (30.3 s).
    assert built.edge("aisle", "dock").crossing_costs_s[0] == pytest.approx(30.3 - 24.0, abs=0.01)


def _approach_m(img: MapImage) -> float:
    """A transit image's ``approach_m``, which the build sets."""
    assert img.approach_m is not None, img.id
    return img.approach_m


def test_transit_sets_are_distinctive_and_in_approach_order(
    built: TopoMap, drives: tuple[Drive, Drive]
) -> None:
    for e in built.edges:
        images = built.transit_set(e.src, e.dst)
        assert 3 <= len(images) <= 8, e
        assert {img.room for img in images} <= {e.src, e.dst}
        approach = [_approach_m(img) for img in images]
        assert approach == sorted(approach), e  # merged sets: by distance to the door
        if e.crossings == 1:
            times = [img.timestamp for img in images]
            assert times == sorted(times), e
        assert images[0].approach_s is not None and images[0].approach_s < 0.0  # seen before the door
        assert any(img.room == e.dst for img in images), e  # ... and through it
        assert all(
            img.room == e.src for img in images if img.approach_s is not None and img.approach_s < -0.5
        )
        assert all(img.keypoints >= 30 for img in images)
    # Each crossing's frames came from its own window: before the door in src, after it in dst.
    for e in built.edges:
        for img in built.transit_set(e.src, e.dst):
            assert img.approach_s is not None and -3.2 <= img.approach_s <= 1.2


def test_blurred_and_duplicate_frames_are_rejected(built: TopoMap, drives: tuple[Drive, Drive]) -> None:
    d1 = drives[0]
    every = [
        img for e in built.edges for img in built.transit_set(e.src, e.dst) if img.recording == d1.path.name
    ]
    blurred = {round(t, 3) for t in d1.blurred}
    assert blurred and not [img.id for img in every if round(img.timestamp, 3) in blurred]
    assert d1.burst is not None
    in_burst = [
        img for img in built.transit_set("dock", "storage") if d1.burst[0] <= img.timestamp < d1.burst[1]
    ]
    assert len(in_burst) <= 1


def test_exemplars_are_spread_over_every_stay_and_away_from_doors(built: TopoMap) -> None:
    dock = built.exemplars("dock")
    assert 3 <= len(dock) <= 5
    assert {img.recording for img in dock} == {"drive1.mcap", "drive2.mcap"}
    for room in built.rooms:
        images = built.exemplars(room)
        assert images and all(img.room == room and img.approach_s is None for img in images)
        for a in images:
            for b in images:
                if a.id < b.id:
                    assert not np.array_equal(built.image(a.id), built.image(b.id))


def test_images_keep_the_recorded_size_and_the_camera_model(built: TopoMap) -> None:
    cam = built.graph.camera
    assert (cam.width, cam.height, cam.fx, cam.model) == (W, H, INTR.fx, "brown_conrady")
    assert cam.coeffs == INTR.coeffs
    img = next(iter(built.graph.images.values()))
    assert built.image(img.id).shape == (H, W, 3)
    assert built.root is not None
    doc = json.loads((built.root / "map.json").read_text())
    assert doc["schema_version"] == 1 and doc["mapping"]["approach_s"] == CFG.approach_s


def test_max_image_width_shrinks_images_and_intrinsics(drives: tuple[Drive, Drive]) -> None:
    topo = build_graph([drives[1].path], MappingConfig(max_image_width=160, exemplars_per_room=2))
    cam = topo.graph.camera
    assert (cam.width, cam.height) == (160, 120) and cam.fx == pytest.approx(INTR.fx / 2)
    assert all(topo.image(i).shape == (120, 160, 3) for i in topo.graph.images)


def test_build_is_deterministic(drives: tuple[Drive, Drive], built: TopoMap) -> None:
    again = build_graph([d.path for d in drives])
    assert [e.transit for e in again.edges] == [e.transit for e in built.edges]
    first = next(iter(built.graph.images))
    assert again.png_bytes(first) == built.png_bytes(first)


def test_unlabelled_recording_and_bad_inputs(tmp_path: Path, world: World) -> None:
    path = tmp_path / "bare.mcap"
    with RecordingWriter(path, wall_clock=None) as w:
        w.write_frame(Frame(1.0, 0, world.view("dock", 0.0), INTR))
    with pytest.raises(MappingError, match=r"bare\.mcap: no room labels"):
        build_graph([path])
    with pytest.raises(MappingError, match="no recordings"):
        build_graph([])
    with pytest.raises(MappingError, match="different file names"):
        build_graph([path, path])
    with pytest.raises(MappingError, match=r"nothing\.mcap"):
        build_graph([tmp_path / "nothing.mcap"])


def test_one_room_drive_gives_one_room_and_no_edges(tmp_path: Path, world: World) -> None:
    drive = write_drive(tmp_path / "one.mcap", world, [("office", 6.0)], odometry=False)
    topo = build_map([drive.path], tmp_path / "one-map")
    assert topo.rooms == ["office"] and topo.edges == ()
    assert load_map(tmp_path / "one-map").unreachable_rooms() == []
    with pytest.raises(MapError, match="one-map: already exists"):
        build_map([drive.path], tmp_path / "one-map")  # refused before any work
