"""Goal by image: a picture -> its room and goal view, or a clear refusal before the robot moves.

The map is built by app.mapping from a synthetic labelled drive dock -> office -> storage
(tests/test_mapping.py's world: striped dock, brick storage, and the real TUM office frames as
the office). The drive shows only every other TUM frame, so the odd ones are pictures of the
office the map has never seen. Look-alike rooms (where RoomNet's ranking decides) use a small
in-memory map.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import numpy.typing as npt
import pytest
import structlog
from _images import read_rgb
from test_mapping import H, W, World, write_drive

from app.config import NavigatorConfig
from app.goal import Goal, GoalError, goal_from_map_image, resolve_goal
from app.mapping import build_map
from app.matching import FeatureMatcher
from app.navigator import Navigator, Observation
from app.perception import RoomEstimate
from app.topomap import CameraModel, MapImage, Room, RoomGraph, TopoMap

DRIVE = [("dock", 6.0), ("office", 9.0), ("storage", 6.0)]  # 9 s of office: 9 TUM frames, 1 s each
HELD_OUT = (1, 3, 5)  # TUM frames between two the drive showed


@pytest.fixture(scope="module")
def tum(shared_data: Path) -> list[np.ndarray]:
    files = sorted((shared_data / "tum-fr3-long-office").glob("*.png"))
    assert len(files) == 17
    return [cv2.resize(read_rgb(f), (W, H)) for f in files]


@pytest.fixture(scope="module")
def world(tum: list[np.ndarray]) -> World:
    return World(tum[::2])  # the office shows the even TUM frames only


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory, world: World) -> TopoMap:
    folder = tmp_path_factory.mktemp("goal")
    drive = write_drive(folder / "drive.mcap", world, DRIVE, seed=3)
    return build_map([drive.path], folder / "site")


@pytest.fixture(scope="module")
def matcher() -> FeatureMatcher:
    return FeatureMatcher()


class FakeRoomNet:
    """classify_image with fixed probabilities (rooms in map order, then transit)."""

    def __init__(self, rooms: Sequence[str], probs: Sequence[float]) -> None:
        self.rooms = tuple(rooms)
        self._p = np.asarray([*probs, 0.0], dtype=np.float32)
        self.calls = 0

    def classify_image(self, rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
        assert rgb.ndim == 3 and rgb.dtype == np.uint8
        self.calls += 1
        return self._p


def test_the_site_has_the_three_rooms(site: TopoMap) -> None:
    assert site.rooms == ["dock", "office", "storage"]
    assert all(site.room_images(r) for r in site.rooms)


@pytest.mark.parametrize("frame", HELD_OUT)
def test_an_unseen_tum_frame_resolves_to_the_office(
    frame: int, tum: list[np.ndarray], site: TopoMap, matcher: FeatureMatcher
) -> None:
    goal = resolve_goal(tum[frame], site, None, matcher)
    assert goal.room == "office" and goal.source == "image"
    assert site.graph.images[goal.view].room == "office"
    assert goal.score >= NavigatorConfig().goal_m_s_min
    assert goal.image is not None and goal.image.shape == (H, W, 3)
    others = [c for c in goal.candidates if c.room != "office"]
    assert [c.room for c in goal.candidates] == site.rooms  # every room examined, map order
    assert all(c.m_s < goal.score for c in others)


def test_a_dock_view_resolves_to_the_dock(world: World, site: TopoMap, matcher: FeatureMatcher) -> None:
    goal = resolve_goal(world.view("dock", 2.3), site, None, matcher)
    assert goal.room == "dock"


def test_random_noise_is_refused_naming_the_best_candidate(site: TopoMap, matcher: FeatureMatcher) -> None:
    noise = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    with structlog.testing.capture_logs() as logs, pytest.raises(GoalError) as err:
        resolve_goal(noise, site, None, matcher)
    msg = str(err.value)
    assert msg.startswith("the goal image matches no room of the map: best candidate ")
    assert any(f"best candidate {r} (view " in msg for r in site.rooms)
    assert "with m_s 0.0" in msg and "< 0.1 (navigator.goal_m_s_min)" in msg
    assert [e["event"] for e in logs] == ["goal_rejected"]


def test_a_featureless_picture_is_refused(site: TopoMap, matcher: FeatureMatcher) -> None:
    with pytest.raises(GoalError, match="no features to match"):
        resolve_goal(np.full((H, W, 3), 128, np.uint8), site, None, matcher)


@pytest.mark.parametrize(
    "image",
    [np.zeros((H, W), np.uint8), np.zeros((H, W, 3), np.float32), np.zeros((8, 8, 3), np.uint8)],
    ids=["grey", "float", "tiny"],
)
def test_a_picture_that_is_not_rgb_is_refused(
    image: np.ndarray, site: TopoMap, matcher: FeatureMatcher
) -> None:
    with pytest.raises(GoalError, match="HxWx3 uint8 RGB"):
        resolve_goal(image, site, None, matcher)


def test_roomnet_agreeing_with_matching(
    tum: list[np.ndarray], site: TopoMap, matcher: FeatureMatcher
) -> None:
    net = FakeRoomNet(site.rooms, [0.1, 0.8, 0.1])
    goal = resolve_goal(tum[3], site, net, matcher)
    assert net.calls == 1
    assert goal.room == "office" and goal.roomnet_p == pytest.approx(0.8)
    assert [c.room for c in goal.candidates] == ["office", "dock", "storage"]  # RoomNet's ranking


def test_matching_overrules_a_wrong_roomnet(
    tum: list[np.ndarray], site: TopoMap, matcher: FeatureMatcher
) -> None:
    # TUM frame 0 is also what the dock's door shows on the way in: the dock matches it too
    # (confirmed, above m_s_min), but far worse than the office does.
    net = FakeRoomNet(site.rooms, [0.7, 0.2, 0.1])
    with structlog.testing.capture_logs() as logs:
        goal = resolve_goal(tum[0], site, net, matcher)
    dock = next(c for c in goal.candidates if c.room == "dock")
    assert goal.room == "office" and dock.m_s >= 0.1 and dock.m_s < 0.8 * goal.score
    assert any(e["event"] == "goal_roomnet_overruled" and e["roomnet_room"] == "dock" for e in logs)


def test_roomnet_for_another_map_is_refused(
    tum: list[np.ndarray], site: TopoMap, matcher: FeatureMatcher
) -> None:
    with pytest.raises(GoalError, match="not the map's rooms"):
        resolve_goal(tum[1], site, FakeRoomNet(["dock", "kitchen", "storage"], [0.3, 0.3, 0.4]), matcher)


def test_a_map_image_id_is_a_goal(site: TopoMap) -> None:
    view = site.exemplars("storage")[0].id
    goal = goal_from_map_image(site, view)
    assert (goal.room, goal.view, goal.score, goal.source) == ("storage", view, 1.0, "map image")
    assert goal.image is not None and np.array_equal(goal.image, site.image(view))
    with pytest.raises(GoalError, match=r"unknown map image 'nope' \(the map has \d+ images, e\.g\. img-"):
        goal_from_map_image(site, "nope")


# ---------------------------------------------------------------------- look-alike rooms (twins)


def _checker(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.uint8)
    yy, xx = np.mgrid[0:H, 0:W]
    img[((xx // 32 + yy // 32) % 2).astype(bool)] = (40, 150, 60)
    for _ in range(60):
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        cv2.circle(img, (x, y), int(rng.integers(3, 10)), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
    return img


def _twins() -> TopoMap:
    """Aisles a and b look the same (one picture each); the dock looks different."""
    same, other = _checker(1), _checker(2)
    pixels = {"a0": same, "b0": same.copy(), "d0": other}
    rooms = {"a0": "aisle_a", "b0": "aisle_b", "d0": "dock"}
    images = {
        i: MapImage(i, f"images/{i}.png", "", rooms[i], 0.0, "r.mcap", W, H, 400, 100.0) for i in pixels
    }
    graph = RoomGraph(
        CameraModel(W, H, 267.7, 269.6, 160.0, 120.0),
        tuple(Room(rooms[i], (i,)) for i in pixels),
        (),
        images,
    )
    return TopoMap(graph, pixels=pixels)


def test_roomnet_picks_between_rooms_that_match_alike(matcher: FeatureMatcher) -> None:
    twins = _twins()
    shift = np.array([[1, 0, 4], [0, 1, 2]], np.float32)
    picture = cast(npt.NDArray[np.uint8], cv2.warpAffine(twins.image("a0"), shift, (W, H)))  # cv2: MatLike
    assert resolve_goal(picture, twins, None, matcher).room == "aisle_a"  # a tie: map order
    net = FakeRoomNet(twins.rooms, [0.2, 0.7, 0.1])
    goal = resolve_goal(picture, twins, net, matcher)
    assert goal.room == "aisle_b" and goal.view == "b0"


# ------------------------------------------------------------------------------ into the navigator


def test_a_resolved_goal_drives_the_plan(
    tum: list[np.ndarray], site: TopoMap, matcher: FeatureMatcher
) -> None:
    goal = resolve_goal(tum[5], site, None, matcher)
    cfg = NavigatorConfig(init_rotate_s=1.0, classify_cycles=2)
    nav = Navigator(site, cfg)
    t = 0.0
    nav.tick(Observation(goal=goal), t)
    dock = np.array([0.96, 0.02, 0.02])
    est = RoomEstimate(0.0, np.append(dock, 0.0).astype(np.float32), dock, 0, "dock", 8.0, 0.0, {})
    for _ in range(12):
        t += 0.1
        cmd = nav.tick(Observation(estimate=est), t)
    assert nav.state == "seek_transit"
    assert [str(e) for e in cmd.status.plan] == ["dock->office"]
    assert cmd.target is not None and cmd.target.images == site.edge("dock", "office").transit
    assert isinstance(cmd.status.goal, Goal) and cmd.status.goal.view == goal.view
