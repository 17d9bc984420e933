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

An echo that was never kept is not there for ``motion_clear``: floor behind the robot that no kept
scan saw (farther than REACH_M, or never in the field of view) looked free to it. In warehouse-8
base seed 1 episode 7 the goal search turned round in storage and backed 3 m straight, blind,
into a rack whose end it had seen only from 3 m away: the rear corner touched it. So a reverse is
let through only onto floor a kept scan saw free (``RearMemory.reverse_ok``): floor a scan saw an
echo in front of is not free, and floor never in view (the rear at a start) only for BLIND_BACK_M.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt

from app.avoidance import rect_distance, rollout_poses, scan_points, thinned_beams
from app.config import FootprintConfig
from app.odometry import OdomPose
from hal.types import Scan

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

KEEP = 40  # scans remembered ...
STEP_M = 0.1  # ... one each time the robot has moved this far ...
TURN_RAD = 0.2  # ... or turned this much since the last one kept
REACH_M = 2.0  # echoes this close to the scanner (the rest cannot be reached in a recovery)
THIN_BEAMS = 2  # the nearest of each 2 neighbouring beams (about 1 degree)
MARGIN_M = 0.03  # a recovery move may not bring the footprint closer than this to an echo
SEEN_M = 4.0  # a kept scan vouches for free floor this far from the scanner ...
SEEN_SHORT_M = 0.1  # ... and this far short of the echo on the beam (the echo's own extent, its angle)
OUTLINE_STEP_M = 0.05  # the grown footprint's outline is tested for seen floor at this spacing
BLIND_BACK_M = 0.3  # a reverse onto floor never in view goes at most this far from where that began


@dataclass(frozen=True, slots=True)
class _Kept:
    pose: OdomPose  # where it was seen from
    xy: FloatArray  # (n, 2) echoes in the odometry frame
    angles: FloatArray  # the thinned beams' bearings from the scanner (0 ahead, counter-clockwise) ...
    ranges: FloatArray  # ... and their ranges (inf: no echo), for the floor the scan saw free


class RearMemory:
    """Recent echoes in the odometry frame, for the directions the scanner cannot see now."""

    def __init__(
        self, footprint: FootprintConfig, keep: int = KEEP, step_m: float = STEP_M, turn_rad: float = TURN_RAD
    ) -> None:
        self.footprint = footprint
        self.step_m, self.turn_rad = step_m, turn_rad
        self._kept: deque[_Kept] = deque(maxlen=keep)
        self._blind_from: tuple[float, float] | None = None  # where reversing onto unseen floor began

    def add(self, scan: Scan, pose: OdomPose) -> None:
        if self._kept:
            last = self._kept[-1].pose
            moved = math.hypot(pose.x - last.x, pose.y - last.y)
            if moved < self.step_m and abs(pose.yaw - last.yaw) < self.turn_rad:
                return
            ahead = (pose.x - last.x) * math.cos(pose.yaw) + (pose.y - last.y) * math.sin(pose.yaw)
            if moved >= self.step_m and ahead > 0.5 * moved:
                self._blind_from = None  # driven on forward: a reverse blind begins afresh
        pts = scan_points(scan, self.footprint, REACH_M, thin=THIN_BEAMS)
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        xy = np.column_stack((pose.x + c * pts[:, 0] - s * pts[:, 1], pose.y + s * pts[:, 0] + c * pts[:, 1]))
        self._kept.append(_Kept(pose, xy, *thinned_beams(scan, THIN_BEAMS)))

    def clear(self) -> None:
        """Forget everything (the robot was moved without its wheels: kidnapped, or a new start)."""
        self._kept.clear()
        self._blind_from = None

    def points(self, pose: OdomPose) -> FloatArray:
        """Every remembered echo in the axle frame of ``pose``, (n, 2)."""
        if not self._kept:
            return np.empty((0, 2))
        xy = np.concatenate([k.xy for k in self._kept])
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        dx, dy = xy[:, 0] - pose.x, xy[:, 1] - pose.y
        return np.column_stack((c * dx + s * dy, -s * dx + c * dy))


    def floor(self, pose: OdomPose, pts: FloatArray, live: Scan | None = None) -> tuple[BoolArray, BoolArray]:
        """(free, hidden) for ``pts`` (axle frame of ``pose``). Free: a kept scan, or ``live``,
        a scan taken at ``pose``, saw the floor there (within SEEN_M of its scanner, inside its
        field of view and SEEN_SHORT_M short of the beam's echo), or the robot stood there (under
        the footprint at a kept pose). Hidden: not free, and some scan looked there and saw an echo
        on the way (at or behind a rack's face). Neither: never in view (the rear at a start)."""
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        xy = np.column_stack((pose.x + c * pts[:, 0] - s * pts[:, 1], pose.y + s * pts[:, 0] + c * pts[:, 1]))
        kept = list(self._kept)
        if live is not None:
            kept.append(_Kept(pose, np.empty((0, 2)), *thinned_beams(live, THIN_BEAMS)))
        free = np.zeros(xy.shape[0], dtype=bool)
        hidden = np.zeros(xy.shape[0], dtype=bool)
        for k in kept:
            if free.all():
                break
            f, h = self._seen_by(k, xy)
            free |= f
            hidden |= h
        return free, hidden & ~free

    def reverse_ok(
        self, pose: OdomPose, linear: float, angular: float, horizon_s: float, live: Scan | None = None
    ) -> bool:
        """A reverse (``linear`` < 0) may go where ``reverse_floor`` finds the floor seen free; onto
        floor never in view only while within BLIND_BACK_M of where that began (a robot set down
        in a tight spot must be able to back out of it: warehouse-8 obstacles seed 1 episode 14
        stood 600 s at its start, every turn cut and its first back-off refused); never onto
        hidden floor. Other twists pass."""
        if linear >= 0.0:
            return True
        floor = reverse_floor(self, pose, linear, angular, horizon_s, live)
        if floor is Floor.SEEN:
            self._blind_from = None
            return True
        if floor is Floor.HIDDEN:
            return False
        if self._blind_from is None:
            self._blind_from = (pose.x, pose.y)
        return math.dist(self._blind_from, (pose.x, pose.y)) < BLIND_BACK_M

    def _seen_by(self, k: _Kept, xy: FloatArray) -> tuple[BoolArray, BoolArray]:
        c, s = math.cos(k.pose.yaw), math.sin(k.pose.yaw)
        dx, dy = xy[:, 0] - k.pose.x, xy[:, 1] - k.pose.y
        ax, ay = c * dx + s * dy, -s * dx + c * dy  # the kept pose's axle frame
        under = rect_distance(ax, ay, self.footprint) == 0.0
        if k.angles.shape[0] < 2:
            return under, np.zeros_like(under)
        sx = ax - self.footprint.scanner_x_m
        r, b = np.hypot(sx, ay), np.arctan2(ay, sx)
        i = np.clip(np.searchsorted(k.angles, b), 1, k.angles.shape[0] - 1)
        beam = np.minimum(k.ranges[i - 1], k.ranges[i])  # the nearer of the two beams either side
        looked = (b >= k.angles[0]) & (b <= k.angles[-1]) & (r <= SEEN_M)
        short = r + SEEN_SHORT_M < beam
        return under | (looked & short), looked & ~short


class Floor(Enum):
    """What the kept scans say of the floor a reverse would go onto."""

    SEEN = "seen free"
    UNSEEN = "never in view"
    HIDDEN = "at or behind an echo"


def reverse_floor(
    memory: RearMemory, pose: OdomPose, linear: float, angular: float, horizon_s: float,
    live: Scan | None = None, margin_m: float = MARGIN_M,
) -> Floor:
    """The floor a twist goes onto: the outline of the footprint grown by ``margin_m``, at the
    end of ``horizon_s`` of the twist, sampled, each sample outside the footprint now judged by
    ``memory.floor`` (``live``: the scan now): HIDDEN if any is, else UNSEEN if any is, else SEEN."""
    footprint = memory.footprint
    xs, ys, yaws = rollout_poses(np.array([linear]), np.array([angular]), np.array([horizon_s]))
    x, y, yaw = float(xs[0, -1]), float(ys[0, -1]), float(yaws[0, -1])
    front, rear = footprint.front_m + margin_m, footprint.rear_m + margin_m
    half = footprint.half_width_m + margin_m
    along = np.linspace(-rear, front, max(2, math.ceil((front + rear) / OUTLINE_STEP_M) + 1))
    across = np.linspace(-half, half, max(2, math.ceil(2 * half / OUTLINE_STEP_M) + 1))
    ox = np.concatenate((along, along, np.full_like(across, -rear), np.full_like(across, front)))
    oy = np.concatenate((np.full_like(along, half), np.full_like(along, -half), across, across))
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.column_stack((x + c * ox - s * oy, y + s * ox + c * oy))
    pts = pts[rect_distance(pts[:, 0], pts[:, 1], footprint) > 0.0]
    if pts.shape[0] == 0:
        return Floor.SEEN
    free, hidden = memory.floor(pose, pts, live)
    if hidden.any():
        return Floor.HIDDEN
    return Floor.SEEN if free.all() else Floor.UNSEEN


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
