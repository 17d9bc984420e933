"""Rendering and ray casting: frames, intrinsics, determinism, camera pose, LiDAR geometry."""

from __future__ import annotations

import ctypes.util
import math
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from hal.sim.clock import LockStepClock, RealTimeClock
from hal.sim.geometry import Pose2D, ray_exit_rect
from hal.sim.render import intrinsics_for
from hal.sim.robot import RobotParams
from hal.sim.scene import GROUP_ROBOT, LidarSpec
from hal.sim.simulator import Simulator
from hal.sim.world import World, parse_world
from hal.types import Frame, HalOpenError

ROOM = (0.0, 0.0, 8.0, 5.0)
INNER = (0.1, 0.1, 7.9, 4.9)  # inner wall faces: walls are 0.2 m thick, centred on the room edge


def _room_world(**extra: Any) -> World:
    doc: dict[str, Any] = {
        "world": {"name": "test-room"},
        "rooms": [{"name": "room", "rect": list(ROOM), "style": "panels", "seed": 5}],
        "starts": [{"name": "home", "at": [3.0, 2.5]}],
    }
    doc.update(extra)
    return parse_world(doc, "test-room.toml")


@pytest.fixture(scope="module")
def w4() -> Iterator[Simulator]:
    with Simulator("warehouse-4", start="dock") as sim:
        yield sim


# ------------------------------------------------------------------------------------- frames


@pytest.mark.parametrize("size", [(320, 240), (640, 480)])
def test_frame_sizes_types_and_intrinsics(w4: Simulator, size: tuple[int, int]) -> None:
    frame = w4.render(size, depth=True)
    assert isinstance(frame, Frame)
    w, h = size
    assert frame.color.shape == (h, w, 3) and frame.color.dtype == np.uint8
    assert frame.depth is not None and frame.depth.shape == (h, w) and frame.depth.dtype == np.float32
    k = frame.intrinsics
    assert (k.width, k.height) == size
    assert k.fx == pytest.approx((h / 2) / math.tan(math.radians(21.0)))
    assert k.fx == k.fy and k.ppx == (w - 1) / 2 and k.ppy == (h - 1) / 2
    assert k.vfov_deg == pytest.approx(42.0)
    assert k.hfov_deg == pytest.approx(54.2, abs=0.1)  # 4:3 at fovy 42
    assert frame.color.std() > 20  # a textured view, not a blank image


def test_frame_numbers_and_timestamps_follow_the_clock(w4: Simulator) -> None:
    a = w4.render()
    w4.step(0.0, 0.0)
    b = w4.render()
    assert b.frame_number == a.frame_number + 1
    assert b.timestamp == pytest.approx(a.timestamp + w4.dt)


def test_two_renders_are_bit_identical(w4: Simulator) -> None:
    a, b = w4.render((640, 480), depth=True), w4.render((640, 480), depth=True)
    assert np.array_equal(a.color, b.color)
    assert a.depth is not None and b.depth is not None and np.array_equal(a.depth, b.depth)


def _drive(sim: Simulator, steps: int) -> list[Frame]:
    frames = []
    for i in range(steps):
        sim.step(4.0 + math.sin(i / 5), 4.5)
        if i % 10 == 0:
            frames.append(sim.render((320, 240), depth=True))
    return frames


def test_two_fresh_simulators_are_bit_identical() -> None:
    params = RobotParams(slip=0.03, slip_std=0.02, encoder_noise_rad=0.002, seed=11)
    runs = []
    for _ in range(2):
        with Simulator("warehouse-4", start="dock", robot=params) as sim:
            frames = _drive(sim, 40)
            runs.append((sim.pose, sim.odometry, frames))
    (pose_a, odo_a, fa), (pose_b, odo_b, fb) = runs
    assert pose_a == pose_b and odo_a == odo_b
    for a, b in zip(fa, fb, strict=True):
        assert np.array_equal(a.color, b.color)
        assert a.depth is not None and b.depth is not None and np.array_equal(a.depth, b.depth)


def test_real_time_clock_gives_the_same_trajectory_and_frames() -> None:
    fake = [0.0]

    def sleep(s: float) -> None:
        fake[0] += s

    world = _room_world()
    with Simulator(world, clock=LockStepClock(0.02)) as lock, Simulator(
        world, clock=RealTimeClock(0.02, time_fn=lambda: fake[0], sleep_fn=sleep)
    ) as real:
        fa, fb = _drive(lock, 30), _drive(real, 30)
        assert lock.pose == real.pose
        assert all(np.array_equal(a.color, b.color) for a, b in zip(fa, fb, strict=True))
        assert fake[0] == pytest.approx(30 * 0.02)  # it paced itself to wall time


def test_closed_simulator_refuses_to_render() -> None:
    sim = Simulator(_room_world())
    sim.render()
    sim.close()
    sim.close()  # idempotent
    with pytest.raises(HalOpenError):
        sim.render()


# -------------------------------------------------------------------------------- camera pose


def _project(pose: Pose2D, point: tuple[float, float, float], size: tuple[int, int]) -> tuple[float, float]:
    """Pinhole projection of a world point into the robot camera (0.25 m ahead, 0.5 m up)."""
    k = intrinsics_for(size[0], size[1], 42.0)
    dx, dy = point[0] - pose.x, point[1] - pose.y
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    fwd, left = c * dx + s * dy - 0.25, -s * dx + c * dy
    return k.ppx + k.fx * (-left / fwd), k.ppy + k.fy * (-(point[2] - 0.5) / fwd)


@pytest.mark.parametrize(
    "pose", [Pose2D(2.0, 2.5, 0.0), Pose2D(3.5, 2.0, 0.15), Pose2D(1.0, 3.2, -0.2), Pose2D(4.0, 2.5, 0.05)]
)
def test_a_poster_lands_where_the_pinhole_model_says(pose: Pose2D) -> None:
    # a 1.0 x 0.6 m poster centred at camera height on the east wall (face x = 7.9), at y = 2.5
    poster = {"name": "target", "room": "room", "wall": "east", "along": 2.4, "z": 0.5, "size": [1.0, 0.6],
              "seed": 3}
    size = (640, 480)
    with Simulator(_room_world(posters=[poster])) as sim:
        seg = sim.scene.geom_id("poster:target")
        sim.teleport(pose)
        ids = sim._get_renderer().render_segmentation(sim._data, size)
        vs, us = np.nonzero(ids == seg)
    front = 7.9 - 0.02
    corners = [_project(pose, (front, y, z), size) for y in (2.0, 3.0) for z in (0.2, 0.8)]
    u = [p[0] for p in corners]
    v = [p[1] for p in corners]
    # pixel centres inside the projected outline: first = ceil(edge), last = floor(edge)
    assert abs(us.min() - math.ceil(min(u))) <= 1 and abs(us.max() - math.floor(max(u))) <= 1
    assert abs(vs.min() - math.ceil(min(v))) <= 1 and abs(vs.max() - math.floor(max(v))) <= 1


def test_depth_is_z_depth_in_metres_and_zero_where_nothing_is_hit() -> None:
    with Simulator(_room_world()) as sim:
        sim.teleport(Pose2D(3.0, 2.5, 0.0))
        frame = sim.render((640, 480), depth=True)
        assert frame.depth is not None
        d = 7.9 - 3.25  # east wall face minus the camera's x
        # a flat wall square to the optical axis has the same z-depth everywhere, not the ray length
        assert np.allclose(frame.depth[180:230, 160:480], d, atol=0.01)
    hall = {"name": "hall", "rect": [0.0, 0.0, 30.0, 3.0], "style": "stripes", "seed": 2}
    with Simulator(_room_world(rooms=[hall], starts=[{"name": "home", "at": [1.0, 1.5]}])) as sim:
        far = sim.render((320, 240), depth=True)  # down a 30 m hall: nothing above the far walls
        assert far.depth is not None
        assert (far.depth[0, 130:190] == 0).all() and (far.color[0, 130:190] == 0).all()
        assert far.depth.max() > 20.0


def test_the_robot_never_sees_itself(w4: Simulator) -> None:
    robot_geom = w4.scene.geom_id("robot:body")
    assert w4.scene.model.geom_group[robot_geom] == GROUP_ROBOT
    for yaw in (0.0, 1.5, 3.0, -1.5):
        w4.teleport(Pose2D(4.5, 3.5, yaw))
        ids = w4._get_renderer().render_segmentation(w4._data, (320, 240))
        assert not (ids == robot_geom).any()
        assert w4.scan().min() > 0.5  # the scanner sits inside the body: its rays skip it


def test_segmentation_tells_rooms_apart(w4: Simulator) -> None:
    w4.teleport(Pose2D(4.5, 3.5, 0.0))  # dock, facing the door into storage
    rooms = w4.segmentation((320, 240))
    names = w4.world.rooms
    seen = {names[i].name for i in np.unique(rooms) if i >= 0}
    assert {"dock", "storage"} <= seen


# ------------------------------------------------------------------------------------- LiDAR


@pytest.mark.parametrize("pose", [Pose2D(3.0, 1.0, 0.0), Pose2D(5.0, 3.0, 0.7), Pose2D(1.5, 2.0, -2.5)])
def test_lidar_matches_the_room_geometry_to_a_centimetre(pose: Pose2D) -> None:
    with Simulator(_room_world()) as sim:
        sim.teleport(pose)
        ranges = sim.scan()
        angles = sim.scan_angles
    assert ranges.shape == (541,) and ranges.dtype == np.float64
    ox, oy = pose.transform(0.25, 0.0)
    expected = np.array([ray_exit_rect(ox, oy, pose.yaw + a, *INNER) for a in angles])
    assert np.abs(ranges - expected).max() < 0.01


def test_lidar_beam_order_is_right_to_left() -> None:
    with Simulator(_room_world()) as sim:
        sim.teleport(Pose2D(3.0, 1.0, 0.0))  # facing +x: right wall (south) 0.9 m, left (north) 3.9 m
        r, a = sim.scan(), sim.scan_angles
    assert a[0] == pytest.approx(-math.radians(135)) and a[540] == pytest.approx(math.radians(135))
    assert a[270] == pytest.approx(0.0) and np.diff(a) == pytest.approx(math.radians(0.5))
    assert r[90] == pytest.approx(0.9, abs=0.01)  # -90 deg: right
    assert r[450] == pytest.approx(3.9, abs=0.01)  # +90 deg: left
    assert r[270] == pytest.approx(7.9 - 3.25, abs=0.01)


def test_lidar_sees_pillars_and_boxes_and_reports_max_range_for_no_return() -> None:
    pillar = {"name": "pole", "at": [6.0, 2.5], "radius": 0.3}
    low = {"name": "low", "at": [3.0, 4.0], "size": [0.5, 0.5, 0.15]}  # under the 0.2 m scan plane
    with Simulator(_room_world(pillars=[pillar], boxes=[low])) as sim:
        sim.teleport(Pose2D(3.0, 2.5, 0.0))
        r = sim.scan()
        assert r[270] == pytest.approx(6.0 - 0.3 - 3.25, abs=0.01)
        assert r[450] == pytest.approx(4.9 - 2.5, abs=0.01)  # over the low box to the north wall
    with Simulator(_room_world(), lidar=LidarSpec(max_range_m=3.0)) as sim:
        sim.teleport(Pose2D(3.0, 2.5, 0.0))
        r = sim.scan()
        assert r[270] == 3.0 and r[450] == pytest.approx(2.4, abs=0.01)  # 4.65 m ahead: no return


def test_any_thread_may_render() -> None:
    with Simulator(_room_world()) as sim:
        first = sim.render().color
        frames: list[np.ndarray] = []
        threads = [threading.Thread(target=lambda: frames.append(sim.render().color)) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(frames) == 3 and all(np.array_equal(first, f) for f in frames)


_PRINT_HASH = (
    "import hashlib, sys; from hal.sim.simulator import Simulator\n"
    "with Simulator('warehouse-4') as s:\n"
    "    f = s.render((320, 240), depth=True)\n"
    "    print(hashlib.sha1(f.color.tobytes() + f.depth.tobytes()).hexdigest())\n"
)


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="libOSMesa not installed")
def test_egl_and_osmesa_render_the_same_bits() -> None:
    hashes = []
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend}
        env.pop("PYOPENGL_PLATFORM", None)
        out = subprocess.run([sys.executable, "-c", _PRINT_HASH], env=env, capture_output=True, text=True,
                             timeout=120, check=True)
        hashes.append(out.stdout.strip())
    assert hashes[0] == hashes[1] and len(hashes[0]) == 40
