"""Wheel odometry from the drives' feedback: the robot's pose in its own start frame.

roomnav has no metric map and no localisation; odometry is only the short-range memory of local
behaviours (where the doorway seen a few seconds ago is, where the goal view's estimated pose
lies, how far init_rotate has turned). It drifts, so nothing keeps an odometry position for long:
openings are forgotten when the robot leaves a room, and goal estimates are refreshed while the
goal view is in sight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.diffdrive import DiffDrive
from hal.types import WheelState


@dataclass(frozen=True, slots=True)
class OdomPose:
    """Axle centre in the odometry frame; ``yaw`` is unwrapped (it counts whole turns)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def to_robot(self, x: float, y: float) -> tuple[float, float]:
        """An odometry-frame point in the robot frame (x ahead, y left)."""
        dx, dy = x - self.x, y - self.y
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * dx + s * dy, -s * dx + c * dy

    def to_odom(self, x: float, y: float) -> tuple[float, float]:
        """A robot-frame point in the odometry frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.x + c * x - s * y, self.y + s * x + c * y


def wrap(angle: float) -> float:
    """``angle`` in (-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


class WheelOdometry:
    """Integrates the wheel positions the drives report (midpoint rule, per update)."""

    def __init__(self, kinematics: DiffDrive) -> None:
        self.kin = kinematics
        self.pose = OdomPose()
        self._last: tuple[float, float] | None = None

    def update(self, wheels: WheelState) -> OdomPose:
        left, right = wheels.left.position, wheels.right.position
        if not (math.isfinite(left) and math.isfinite(right)):
            return self.pose  # a drive that reports nothing usable moves nothing
        if self._last is None:
            self._last = (left, right)
            return self.pose
        d = self.kin.to_twist(left - self._last[0], right - self._last[1])  # metres, radians
        self._last = (left, right)
        p = self.pose
        mid = p.yaw + 0.5 * d.angular
        x, y = p.x + d.linear * math.cos(mid), p.y + d.linear * math.sin(mid)
        self.pose = OdomPose(x, y, p.yaw + d.angular)
        return self.pose


__all__ = ["OdomPose", "WheelOdometry", "wrap"]
