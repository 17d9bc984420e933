"""The simulated robot: a differential-drive footprint moved kinematically from wheel speeds.

In the finished simulator the wheel speeds come from the CiA-402 drive emulator, so the API is
``step(dt, left_wheel_rad_s, right_wheel_rad_s)``. Two motions are kept apart on purpose:

- the *true* motion, what the body does: wheel speeds reduced by a seeded random slip, then
  stopped by collisions;
- the *measured* wheel motion, what encoders report: the commanded wheel rotation plus seeded
  noise. Odometry integrated from it drifts from the truth, and keeps counting when the robot is
  pushed against a wall with its wheels spinning, as a real robot's does.

Collisions are exact 2D geometry (oriented footprint rectangle against wall strips, boxes,
racks, pillars; see hal.sim.geometry). A step is cut into sub-steps of at most 2 cm and 2 deg,
so nothing is ever tunnelled through; at the first sub-step that would overlap an obstacle the
robot stays at the last free pose and the contact is counted (once per contact, not per step).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.config import DriveConfig
from hal.sim.geometry import ROBOT_LENGTH_M, ROBOT_WIDTH_M, Pose2D, footprint, wrap_angle
from hal.sim.world import Obstacle, World, WorldError


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Body, wheel and error model. Defaults match hal.config.DriveConfig and a perfect robot."""

    wheel_radius_m: float = 0.1
    track_width_m: float = 0.45
    length_m: float = ROBOT_LENGTH_M
    width_m: float = ROBOT_WIDTH_M
    slip: float = 0.0  # mean fraction of each wheel's rotation lost to slip (0.02 = 2 %)
    slip_std: float = 0.0  # per-step random variation of that fraction, per wheel
    encoder_noise_rad: float = 0.0  # std of the per-step error of each encoder's increment
    seed: int = 0  # seeds the slip and encoder noise (numpy Generator)
    max_substep_m: float = 0.02
    max_substep_rad: float = math.radians(2.0)

    @staticmethod
    def from_drive_config(cfg: DriveConfig, **overrides: Any) -> RobotParams:
        """Wheel geometry from the drive configuration, error model from ``overrides``."""
        params = RobotParams(wheel_radius_m=cfg.wheel_radius_m, track_width_m=cfg.track_width_m)
        return dataclasses.replace(params, **overrides)


@dataclass(frozen=True, slots=True)
class WheelOdometry:
    """What the encoders say: cumulative wheel angles, last wheel speeds, dead-reckoned pose."""

    left_rad: float
    right_rad: float
    left_rad_s: float
    right_rad_s: float
    pose: Pose2D


def _integrate(pose: Pose2D, ds: float, dth: float) -> Pose2D:
    """Exact arc of a differential drive: ``ds`` along the path, ``dth`` of turn."""
    if abs(dth) < 1e-12:
        return Pose2D(pose.x + ds * math.cos(pose.yaw), pose.y + ds * math.sin(pose.yaw), pose.yaw)
    r = ds / dth
    yaw = pose.yaw + dth
    return Pose2D(
        pose.x + r * (math.sin(yaw) - math.sin(pose.yaw)),
        pose.y - r * (math.cos(yaw) - math.cos(pose.yaw)),
        wrap_angle(yaw),
    )


class SimRobot:
    """A differential-drive robot in a world. Not thread-safe; the simulator steps it."""

    def __init__(self, world: World, pose: Pose2D, params: RobotParams | None = None) -> None:
        self.world = world
        self.params = params or RobotParams()
        self._rng = np.random.default_rng(self.params.seed)
        self._check_free(pose, "start pose")
        self._pose = Pose2D(pose.x, pose.y, wrap_angle(pose.yaw))
        self._odom_pose = self._pose
        self._enc = [0.0, 0.0]
        self._enc_rate = [0.0, 0.0]
        self.collisions = 0  # contacts begun (a push held against a wall counts once)
        self.blocked_steps = 0  # steps cut short by a contact
        self.in_contact = False
        self.last_contact: Obstacle | None = None
        self.distance_m = 0.0  # true path length travelled

    # ------------------------------------------------------------------------------ state

    @property
    def pose(self) -> Pose2D:
        """The true pose (ground truth: tests and plots only, never the navigation stack)."""
        return self._pose

    @property
    def odometry(self) -> WheelOdometry:
        (left, right), (left_rate, right_rate) = self._enc, self._enc_rate
        return WheelOdometry(left, right, left_rate, right_rate, self._odom_pose)

    def collides(self, pose: Pose2D) -> Obstacle | None:
        return self.world.collision(footprint(pose, self.params.length_m, self.params.width_m))

    def _check_free(self, pose: Pose2D, what: str) -> None:
        hit = self.collides(pose)
        if hit is not None or self.world.room_at(pose.x, pose.y) is None:
            where = hit.name if hit is not None else "outside every room"
            raise WorldError(f"{self.world.name}: {what} ({pose.x:.2f}, {pose.y:.2f}) is not free: {where}")

    def teleport(self, pose: Pose2D) -> None:
        """Move the body without driving (kidnapping); the odometry does not notice."""
        self._check_free(pose, "teleport target")
        self._pose = Pose2D(pose.x, pose.y, wrap_angle(pose.yaw))
        self.in_contact = False

    # ------------------------------------------------------------------------------- step

    def step(self, dt: float, left_wheel_rad_s: float, right_wheel_rad_s: float) -> bool:
        """Advance ``dt`` seconds with the wheels turning at these speeds (rad/s, forward > 0).

        Returns True when the body moved freely, False when a contact stopped it.
        """
        p = self.params
        # encoders: the wheels turn as commanded whatever the floor does
        for i, w in enumerate((left_wheel_rad_s, right_wheel_rad_s)):
            noise = float(self._rng.normal(0.0, p.encoder_noise_rad)) if p.encoder_noise_rad > 0 else 0.0
            inc = w * dt + noise
            self._enc[i] += inc
            self._enc_rate[i] = inc / dt if dt > 0 else 0.0
        dl, dr = self._enc_rate[0] * dt * p.wheel_radius_m, self._enc_rate[1] * dt * p.wheel_radius_m
        self._odom_pose = _integrate(self._odom_pose, (dl + dr) / 2, (dr - dl) / p.track_width_m)

        # ground truth: slip eats part of each wheel's rotation
        slips = [p.slip, p.slip]
        if p.slip_std > 0:
            slips = [float(np.clip(p.slip + self._rng.normal(0.0, p.slip_std), 0.0, 0.95)) for _ in range(2)]
        sl = left_wheel_rad_s * dt * p.wheel_radius_m * (1.0 - slips[0])
        sr = right_wheel_rad_s * dt * p.wheel_radius_m * (1.0 - slips[1])
        ds, dth = (sl + sr) / 2, (sr - sl) / p.track_width_m
        n = max(1, math.ceil(max(abs(ds) / p.max_substep_m, abs(dth) / p.max_substep_rad)))
        pose = self._pose
        for _ in range(n):
            nxt = _integrate(pose, ds / n, dth / n)
            hit = self.collides(nxt)
            if hit is not None:
                self._pose = pose
                self.blocked_steps += 1
                if not self.in_contact:
                    self.collisions += 1
                self.in_contact = True
                self.last_contact = hit
                return False
            self.distance_m += abs(ds / n)
            pose = nxt
        self._pose = pose
        self.in_contact = False
        return True


class WaypointFollower:
    """Turn toward the next waypoint, then drive at it: a scripted driver on the true pose.

    For tours (mapping drives, route tests), not for navigation: it turns in place when the
    heading error is large, so the robot stays on the straight segments a Tour was checked on.
    """

    def __init__(
        self,
        points: list[tuple[float, float]] | tuple[tuple[float, float], ...],
        params: RobotParams | None = None,
        speed_m_s: float = 0.5,
        turn_rad_s: float = 1.0,
        reach_m: float = 0.12,
    ) -> None:
        self.points = list(points)
        self.params = params or RobotParams()
        self.speed = speed_m_s
        self.turn = turn_rad_s
        self.reach = reach_m
        self.index = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.points)

    def twist(self, pose: Pose2D) -> tuple[float, float]:
        """(forward m/s, ccw rad/s) toward the current waypoint; (0, 0) once all are reached."""
        while not self.done:
            tx, ty = self.points[self.index]
            dist = math.hypot(tx - pose.x, ty - pose.y)
            if dist > self.reach:
                break
            self.index += 1
        if self.done:
            return 0.0, 0.0
        err = wrap_angle(math.atan2(ty - pose.y, tx - pose.x) - pose.yaw)
        if abs(err) > 0.3:
            return 0.0, math.copysign(min(self.turn, 2.0 * abs(err)), err)
        return min(self.speed, 0.8 * dist + 0.08), 2.0 * err

    def wheels(self, pose: Pose2D) -> tuple[float, float]:
        """Left and right wheel speeds (rad/s) for the twist."""
        v, w = self.twist(pose)
        half = self.params.track_width_m / 2
        r = self.params.wheel_radius_m
        return (v - w * half) / r, (v + w * half) / r
