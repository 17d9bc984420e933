"""What the scanner saw on the way in: echoes kept in the odometry frame for the blind rear.

The S300 sits at the front and sweeps 270 degrees, so the floor behind the robot is never in a
scan. The interlock lets the robot reverse there only slowly ("reversing blind"), which stops
nothing: in warehouse-8 the stuck recovery backed the rear corner into a doorway jamb it had
driven past seconds earlier (sessions 5-6). Everything behind the robot now was in front of or
beside it on the way in, so a few seconds of past scans, carried along by the wheel odometry, show
it. Odometry drifts, but over the few metres kept here by far less than the margins used.

``RearMemory`` keeps a thinned scan each time the robot has moved ``step_m`` or turned ``turn_rad``
since the last one kept, the last ``keep`` of them (by place, not by time: a robot standing stuck
for a minute must still remember the doorway it came through); ``motion_clear`` rolls a
twist out for a short horizon and refuses it when the footprint would come closer than
``margin_m`` to a remembered echo that it is not already moving away from. It is a check the
control loop makes before its own reversing and in-place turns (the stuck recovery), not part of
the interlock: the interlock stays on the live scan alone, independent of everything else.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.avoidance import rect_distance, rollout_poses, scan_points
from app.config import FootprintConfig
from app.odometry import OdomPose
from hal.types import Scan

FloatArray = npt.NDArray[np.float64]

KEEP = 40  # scans remembered ...
STEP_M = 0.1  # ... one each time the robot has moved this far ...
TURN_RAD = 0.2  # ... or turned this much since the last one kept
REACH_M = 2.0  # echoes this close to the scanner (the rest cannot be reached in a recovery)
THIN_BEAMS = 2  # the nearest of each 2 neighbouring beams (about 1 degree)
MARGIN_M = 0.03  # a recovery move may not bring the footprint closer than this to an echo


@dataclass(frozen=True, slots=True)
class _Kept:
    pose: OdomPose  # where it was seen from
    xy: FloatArray  # (n, 2) echoes in the odometry frame


class RearMemory:
    """Recent echoes in the odometry frame, for the directions the scanner cannot see now."""

    def __init__(
        self, footprint: FootprintConfig, keep: int = KEEP, step_m: float = STEP_M, turn_rad: float = TURN_RAD
    ) -> None:
        self.footprint = footprint
        self.step_m, self.turn_rad = step_m, turn_rad
        self._kept: deque[_Kept] = deque(maxlen=keep)

    def add(self, scan: Scan, pose: OdomPose) -> None:
        if self._kept:
            last = self._kept[-1].pose
            moved = math.hypot(pose.x - last.x, pose.y - last.y)
            if moved < self.step_m and abs(pose.yaw - last.yaw) < self.turn_rad:
                return
        pts = scan_points(scan, self.footprint, REACH_M, thin=THIN_BEAMS)
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        xy = np.column_stack((pose.x + c * pts[:, 0] - s * pts[:, 1], pose.y + s * pts[:, 0] + c * pts[:, 1]))
        self._kept.append(_Kept(pose, xy))

    def clear(self) -> None:
        """Forget everything (the robot was moved without its wheels: kidnapped, or a new start)."""
        self._kept.clear()

    def points(self, pose: OdomPose) -> FloatArray:
        """Every remembered echo in the axle frame of ``pose``, (n, 2)."""
        if not self._kept:
            return np.empty((0, 2))
        xy = np.concatenate([k.xy for k in self._kept])
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        dx, dy = xy[:, 0] - pose.x, xy[:, 1] - pose.y
        return np.column_stack((c * dx + s * dy, -s * dx + c * dy))


def motion_clear(
    points: FloatArray, linear: float, angular: float, horizon_s: float, footprint: FootprintConfig,
    margin_m: float = MARGIN_M, step_s: float = 0.1,
) -> bool:
    """True when ``horizon_s`` of the twist (linear, angular) keeps the footprint at least
    ``margin_m`` from every point (axle frame), or at least no closer than it already is: a point
    the robot is already near does not forbid moving away from it."""
    if points.shape[0] == 0 or (linear == 0.0 and angular == 0.0):
        return True
    reach = math.hypot(max(footprint.front_m, footprint.rear_m), footprint.half_width_m)
    reach += abs(linear) * horizon_s + margin_m
    near = points[np.hypot(points[:, 0], points[:, 1]) <= reach]
    if near.shape[0] == 0:
        return True
    d0 = rect_distance(near[:, 0], near[:, 1], footprint)
    watch = d0 < margin_m + abs(linear) * horizon_s + reach * abs(angular) * horizon_s
    near, d0 = near[watch], d0[watch]
    if near.shape[0] == 0:
        return True
    times = np.arange(step_s, horizon_s + 1e-9, step_s)
    xs, ys, yaws = rollout_poses(np.array([linear]), np.array([angular]), times)
    for x, y, yaw in zip(xs[0], ys[0], yaws[0], strict=True):
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = near[:, 0] - x, near[:, 1] - y
        d = rect_distance(c * dx + s * dy, -s * dx + c * dy, footprint)
        if np.any((d < margin_m) & (d < d0 - 1e-3)):
            return False
    return True
