"""The real-images test: do the rendered rooms give a feature matcher what the paper needs?

For every room of both shipped worlds, from the room's probe point in four headings: frames
0.3 m apart facing the same way must share hundreds of ORB inliers (RANSAC homography), and
frames of different rooms must share very few. Pairs that see into each other's room through a
doorway (by the segmentation render) are not "different rooms" and are skipped.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import pytest

from hal.sim.geometry import Pose2D
from hal.sim.simulator import Simulator
from hal.types import UInt8Image

SIZE = (640, 480)
MIN_SAME = 100  # inliers between frames 0.3 m apart facing the same wall
MAX_CROSS = 15  # inliers between frames of different rooms
SEE_THROUGH = 0.03  # a view showing more than 3 % of another room "sees into" it
HEADINGS = (0.0, 90.0, 180.0, 270.0)

_orb = cv2.ORB.create(1000)
_bf = cv2.BFMatcher(cv2.NORM_HAMMING)


Features = tuple[list[cv2.KeyPoint], np.ndarray | None]


@dataclass
class View:
    room: int
    heading: float
    features: Features
    room_share: np.ndarray  # fraction of pixels showing each room's surfaces


def _features(image: UInt8Image) -> Features:
    kps, desc = _orb.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    return list(kps), desc


def inliers(a: Features, b: Features) -> int:
    """ORB + Hamming brute force, Lowe ratio 0.75, one-to-one (best match per train keypoint),
    RANSAC homography 3 px: the number of inliers."""
    (ka, da), (kb, db) = a, b
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return 0
    best: dict[int, cv2.DMatch] = {}
    for m in _bf.knnMatch(da, db, k=2):
        if len(m) == 2 and m[0].distance < 0.75 * m[1].distance:
            seen = best.get(m[0].trainIdx)
            if seen is None or m[0].distance < seen.distance:  # no many-to-one collapse
                best[m[0].trainIdx] = m[0]
    if len(best) < 8:
        return 0
    pa = np.array([ka[m.queryIdx].pt for m in best.values()], np.float32)
    pb = np.array([kb[m.trainIdx].pt for m in best.values()], np.float32)
    _, mask = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
    return int(mask.sum()) if mask is not None else 0


@dataclass
class WorldViews:
    names: list[str]
    views: list[View]
    same: dict[tuple[str, float, str], int]  # (room, heading, "ahead"/"aside") -> inliers
    _cross: list[tuple[int, str, float, str, float]] | None = None

    @property
    def cross(self) -> list[tuple[int, str, float, str, float]]:
        """(inliers, room a, heading a, room b, heading b) for every pair of different rooms."""
        if self._cross is None:
            self._cross = _cross(self)
        return self._cross


def _collect(world: str, variant: str | None = None) -> WorldViews:
    views: list[View] = []
    same: dict[tuple[str, float, str], int] = {}
    with Simulator(world, variant=variant) as sim:
        names = [r.name for r in sim.world.rooms]
        for i, name in enumerate(names):
            x, y = sim.world.probe_point(name)
            for heading in HEADINGS:
                yaw = math.radians(heading)
                c, s = math.cos(yaw), math.sin(yaw)
                here = Pose2D(x, y, yaw)
                f0 = _features(sim.render_at(here, SIZE).color)
                ahead = _features(sim.render_at(Pose2D(x + 0.3 * c, y + 0.3 * s, yaw), SIZE).color)
                aside = _features(sim.render_at(Pose2D(x - 0.3 * s, y + 0.3 * c, yaw), SIZE).color)
                same[(name, heading, "ahead")] = inliers(f0, ahead)
                same[(name, heading, "aside")] = inliers(f0, aside)
                seg = sim.segmentation((320, 240), here)
                share = np.bincount(seg[seg >= 0].ravel(), minlength=len(names)) / seg.size
                views.append(View(i, heading, f0, share))
    return WorldViews(names, views, same)


def _cross(wv: WorldViews) -> list[tuple[int, str, float, str, float]]:
    out = []
    for a, b in itertools.combinations(wv.views, 2):
        if a.room == b.room or a.room_share[b.room] > SEE_THROUGH or b.room_share[a.room] > SEE_THROUGH:
            continue
        n = inliers(a.features, b.features)
        out.append((n, wv.names[a.room], a.heading, wv.names[b.room], b.heading))
    return out


@pytest.fixture(scope="module")
def w4_views() -> Iterator[WorldViews]:
    yield _collect("warehouse-4")


@pytest.fixture(scope="module")
def w8_views() -> Iterator[WorldViews]:
    yield _collect("warehouse-8")


def _check_same(wv: WorldViews) -> None:
    weak = {k: v for k, v in wv.same.items() if v < MIN_SAME}
    assert not weak, f"frames 0.3 m apart with < {MIN_SAME} inliers: {weak}"


def _check_cross(wv: WorldViews) -> None:
    cross = wv.cross
    compared = {r for _, ra, _, rb, _ in cross for r in (ra, rb)}
    assert compared == set(wv.names)  # every room took part
    worst = max(cross)
    assert worst[0] <= MAX_CROSS, f"different rooms share {worst[0]} inliers: {worst[1:]}"


def test_warehouse_4_same_wall_frames_match(w4_views: WorldViews) -> None:
    _check_same(w4_views)


def test_warehouse_4_different_rooms_do_not_match(w4_views: WorldViews) -> None:
    _check_cross(w4_views)


def test_warehouse_8_same_wall_frames_match(w8_views: WorldViews) -> None:
    _check_same(w8_views)


def test_warehouse_8_different_rooms_do_not_match(w8_views: WorldViews) -> None:
    _check_cross(w8_views)
    # the look-alike docks: same wall style, still told apart
    docks = [c for c in w8_views.cross if {c[1], c[3]} == {"dock-a", "dock-b"}]
    assert docks and max(docks)[0] <= MAX_CROSS


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["covered", "dim"])
def test_changed_scenes_still_give_features(variant: str) -> None:
    wv = _collect("warehouse-4", variant)
    _check_same(wv)
    _check_cross(wv)


def test_matcher_rejects_a_many_to_one_collapse() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    img = cast(UInt8Image, cv2.GaussianBlur(img, (5, 5), 0))  # cv2 types it MatLike
    f = _features(img)
    assert inliers(f, f) > 200
    blank = _features(np.full((480, 640, 3), 128, np.uint8))
    assert inliers(f, blank) == 0
