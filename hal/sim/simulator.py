"""The simulator facade: world + MuJoCo scene + renderer + ray caster + robot + clock.

    with Simulator("warehouse-8", variant="obstacles", start="dock-a") as sim:
        sim.step(5.0, 5.0)              # wheel speeds, rad/s: one dt forward
        frame = sim.render((320, 240))  # hal.types.Frame from the robot's camera
        ranges = sim.scan()             # 541 ranges, metres, index 0 = -135 deg (right)
        sim.pose, sim.room()

No CAN, no serial here: the "sim" HAL backends put the CiA-402 drive emulator in front of
``step`` and the S300 telegram emulator behind ``scan``. The renderer is created on the first
``render``, so a simulator that only drives (route tests) never opens a GL context.
"""

from __future__ import annotations

import ctypes.util
import os
from dataclasses import dataclass

if "MUJOCO_GL" not in os.environ:  # before mujoco picks its GL backend: Mesa EGL, else OSMesa
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"

from pathlib import Path
from types import TracebackType

import mujoco
import numpy as np

from hal.sim.clock import Clock, LockStepClock
from hal.sim.geometry import Pose2D
from hal.sim.render import LidarCaster, RenderedImage, SceneRenderer, intrinsics_for
from hal.sim.robot import RobotParams, SimRobot, WheelOdometry
from hal.sim.scene import CameraSpec, LidarSpec, SimScene, build_scene
from hal.sim.world import World, load_world
from hal.types import Frame, HalOpenError, Intrinsics

DEFAULT_DT = 0.02  # 50 Hz: finer than the 10 Hz control loop, the 25 Hz scanner, the 30 Hz camera


@dataclass(frozen=True)
class Exposure:
    """What one camera frame shows and when: see ``Simulator.exposure``."""

    pose: Pose2D
    timestamp: float
    sim_time: float
    frame_number: int


class Simulator:
    def __init__(
        self,
        world: World | str | Path = "warehouse-4",
        *,
        variant: str | None = None,
        start: str | Pose2D | None = None,
        dt: float = DEFAULT_DT,
        robot: RobotParams | None = None,
        camera: CameraSpec | None = None,
        lidar: LidarSpec | None = None,
        clock: Clock | None = None,
    ) -> None:
        base = world if isinstance(world, World) else load_world(world)
        self.world = base.with_variant(variant) if variant else base
        self.clock: Clock = clock or LockStepClock(dt)
        self.dt = self.clock.dt  # a given clock's dt wins over ``dt``
        self.scene: SimScene = build_scene(self.world, camera, lidar)
        self._data = mujoco.MjData(self.scene.model)
        pose = start if isinstance(start, Pose2D) else self.world.start(start)
        self.robot = SimRobot(self.world, pose, robot)
        self._lidar = LidarCaster(self.scene)
        self._renderer: SceneRenderer | None = None
        self._closed = False
        self.frame_number = 0
        self.scan_number = 0
        self._sync()

    # ------------------------------------------------------------------------- lifecycle

    def __enter__(self) -> Simulator:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Release the renderer's GL context (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._closed = True

    # ----------------------------------------------------------------------------- state

    @property
    def pose(self) -> Pose2D:
        """True pose (ground truth)."""
        return self.robot.pose

    @property
    def odometry(self) -> WheelOdometry:
        return self.robot.odometry

    @property
    def collisions(self) -> int:
        return self.robot.collisions

    @property
    def scan_angles(self) -> np.ndarray:
        return self._lidar.angles.copy()

    def room(self) -> str | None:
        """The room the robot is in (by its true pose)."""
        return self.world.room_at(self.pose.x, self.pose.y)

    def intrinsics(self, size: tuple[int, int] = (320, 240)) -> Intrinsics:
        return intrinsics_for(size[0], size[1], self.scene.camera.fovy_deg)

    def now(self) -> float:
        return self.clock.now()

    # -------------------------------------------------------------------------- commands

    def step(self, left_wheel_rad_s: float, right_wheel_rad_s: float) -> float:
        """Drive one ``dt`` with these wheel speeds; returns the clock's time after the step."""
        self.robot.step(self.dt, left_wheel_rad_s, right_wheel_rad_s)
        self._sync()
        return self.clock.tick()

    def teleport(self, pose: Pose2D) -> None:
        """Put the robot somewhere else without driving (kidnapping); raises if not free."""
        self.robot.teleport(pose)
        self._sync()

    def _sync(self) -> None:
        self.scene.set_robot_pose(self._data, self.robot.pose)

    # ---------------------------------------------------------------------------- sensors

    def _get_renderer(self) -> SceneRenderer:
        if self._closed:
            raise HalOpenError("simulator is closed")
        if self._renderer is None:
            self._renderer = SceneRenderer(self.scene)
        return self._renderer

    def render(self, size: tuple[int, int] = (320, 240), depth: bool = False) -> Frame:
        """The robot camera's view now, as a Frame (colour RGB, optional z-depth in metres)."""
        image = self._get_renderer().render(self._data, size, depth)
        return self._frame(self.exposure(), image, size)

    def exposure(self) -> Exposure:
        """The moment a frame shows (pose, stamps, number), taken in microseconds: a real-time rig
        takes it under its lock and renders it with ``render_exposure`` outside, so that a render
        (10-30 ms, more on a loaded machine) never holds the physics and the scanner back."""
        shot = Exposure(self.robot.pose, self.clock.now(), self.clock.sim_time, self.frame_number)
        self.frame_number += 1
        return shot

    def new_view_data(self) -> mujoco.MjData:
        """Scene state of one's own for ``render_exposure`` (the model is shared, read-only)."""
        return mujoco.MjData(self.scene.model)

    def render_exposure(
        self, shot: Exposure, data: mujoco.MjData, size: tuple[int, int] = (320, 240), depth: bool = False
    ) -> Frame:
        """Render ``shot`` into ``data`` (from ``new_view_data``); safe beside ``step`` and ``scan``
        on another thread, since neither touches ``data``."""
        self.scene.set_robot_pose(data, shot.pose)
        return self._frame(shot, self._get_renderer().render(data, size, depth), size)

    def _frame(self, shot: Exposure, image: RenderedImage, size: tuple[int, int]) -> Frame:
        return Frame(
            timestamp=shot.timestamp,
            frame_number=shot.frame_number,
            color=image.color,
            intrinsics=self.intrinsics(size),
            depth=image.depth,
            device_timestamp_ms=shot.sim_time * 1000.0,
        )

    def render_at(self, pose: Pose2D, size: tuple[int, int] = (320, 240), depth: bool = False) -> Frame:
        """The camera view from another pose (contact sheets, datasets); the robot stays put."""
        data = mujoco.MjData(self.scene.model)
        self.scene.set_robot_pose(data, pose)
        image = self._get_renderer().render(data, size, depth)
        return Frame(self.clock.now(), -1, image.color, self.intrinsics(size), image.depth)

    def segmentation(self, size: tuple[int, int] = (320, 240), pose: Pose2D | None = None) -> np.ndarray:
        """Room index (into world.rooms) seen at every pixel, -1 for nothing / no room."""
        data = self._data
        if pose is not None:
            data = mujoco.MjData(self.scene.model)
            self.scene.set_robot_pose(data, pose)
        geoms = self._get_renderer().render_segmentation(data, size)
        rooms = self.scene.geom_room[np.maximum(geoms, 0)]
        return np.where(geoms >= 0, rooms, -1).astype(np.int32)

    def scan(self) -> np.ndarray:
        """541 ranges in metres (float64) from the scanner at its mounting pose."""
        self.scan_number += 1
        return self._lidar.scan(self._data, self.robot.pose)
