"""The path follower: pure pursuit to a carrot on the global path, then the goal rule.

``PathFollower.twist(pose)`` is a pure function of the estimated map pose and the follower's
progress along the path (Coulter 1992; Nav2's Regulated Pure Pursuit, without its costmap terms):

1. **Progress**: the path point nearest the pose, searched a little ahead of the last one only
   (a path that doubles back past a wall must not be short-cut).
2. **Carrot**: the first path point ``lookahead_m`` of arc length beyond it (the goal near the end).
3. **Twist**: the heading error ``alpha`` to the carrot; beyond ``turn_in_place_rad`` the robot
   turns on the spot (a differential drive can); else the pure-pursuit arc, curvature
   ``kappa = 2 sin(alpha) / L``, at a speed regulated down by the curvature and near the goal.
4. **Goal rule**: once the *estimated* position is within ``xy_tolerance_m`` of the goal
   (latched, as Nav2's stateful goal checker), it turns in place to the goal's yaw; within
   ``yaw_tolerance_rad`` the stop is declared. A robot held short of the goal (the protective
   field guard will not let it nearer a wall beside the goal) within ``held_short_m`` is taken to
   be there (``accept_position``), as a goal checker with that tolerance would.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.odometry import wrap
from hal.sim.geometry import Pose2D
from hal.types import Twist

__all__ = ["FollowPhase", "FollowerConfig", "PathFollower"]


@dataclass(frozen=True, slots=True)
class FollowerConfig:
    lookahead_m: float = 0.6  # L, carrot distance along the path
    max_speed_m_s: float = 0.4  # the image policy's top speed too (policy.max_speed_m_s)
    min_speed_m_s: float = 0.08  # slowest approach speed near the goal
    approach_gain: float = 0.5  # near the goal v <= this * distance (1/s)
    curvature_slowdown: float = 0.6  # v / (1 + this * |kappa|): slower in bends
    max_turn_rad_s: float = 0.6
    turn_gain: float = 1.5  # w = this * heading error when turning on the spot / aligning
    min_turn_rad_s: float = 0.15  # a turn slower than this barely moves the wheels
    turn_in_place_rad: float = 0.8  # heading error beyond which it turns on the spot
    progress_window_m: float = 1.5  # the nearest path point is looked for this far ahead only
    xy_tolerance_m: float = 0.1  # goal rule, on the estimated pose
    held_short_m: float = 0.3  # stuck this close (a wall beside the goal in the protective field): taken
    yaw_tolerance_rad: float = math.radians(8.0)
    off_path_m: float = 0.8  # farther than this from the path: replan


class FollowPhase(enum.Enum):
    FOLLOW = "follow_path"
    ALIGN = "align_goal"
    DONE = "goal_reached"


class PathFollower:
    """Pure pursuit along ``path`` (map frame) to ``goal``; see the module docstring."""

    def __init__(
        self, path: list[tuple[float, float]], goal: Pose2D, cfg: FollowerConfig | None = None
    ) -> None:
        if len(path) < 2:
            path = [path[0], (goal.x, goal.y)] if path else [(goal.x, goal.y), (goal.x, goal.y)]
        self.cfg = cfg or FollowerConfig()
        self.goal = goal
        self.points: npt.NDArray[np.float64] = np.asarray(path, dtype=np.float64)
        seg = np.hypot(*np.diff(self.points, axis=0).T)
        self.arc: npt.NDArray[np.float64] = np.concatenate(([0.0], np.cumsum(seg)))
        self.index = 0
        self.phase = FollowPhase.FOLLOW
        self.off_path = 0.0  # distance from the path at the last call
        self.held_short: float | None = None  # the estimate's distance when accept_position was called

    def accept_position(self, pose: Pose2D) -> bool:
        """Stuck near the goal: within ``held_short_m`` the position is taken as reached (the turn
        to the goal's yaw follows). False when farther."""
        d = self.distance_to_goal(pose)
        if self.phase is not FollowPhase.FOLLOW or d > self.cfg.held_short_m:
            return False
        self.phase, self.held_short = FollowPhase.ALIGN, d
        return True

    def declare(self) -> None:
        """At the goal position but the turn to its yaw is blocked (a box beside the goal swept by
        the protective field): the stop is declared where it stands."""
        self.phase = FollowPhase.DONE

    def distance_to_goal(self, pose: Pose2D) -> float:
        return math.hypot(self.goal.x - pose.x, self.goal.y - pose.y)

    def _progress(self, pose: Pose2D) -> int:
        s0 = self.arc[self.index]
        end = int(np.searchsorted(self.arc, s0 + self.cfg.progress_window_m, side="right"))
        window = self.points[self.index : max(end, self.index + 1)]
        d = np.hypot(window[:, 0] - pose.x, window[:, 1] - pose.y)
        k = int(np.argmin(d))
        self.off_path = float(d[k])
        self.index += k
        return self.index

    def ahead(self, length_m: float) -> npt.NDArray[np.float64]:
        """The path points from the current progress on, over ``length_m`` of arc."""
        end = int(np.searchsorted(self.arc, self.arc[self.index] + length_m, side="right"))
        return self.points[self.index : max(end, self.index + 1)]

    def line_up(self, pose: Pose2D, tolerance_rad: float = 0.1) -> Twist | None:
        """A turn on the spot to the path's direction just ahead (the segment over the next
        ``lookahead_m``), or None when already lined up."""
        ahead = self.ahead(self.cfg.lookahead_m)
        if ahead.shape[0] < 2:
            return None
        dx, dy = ahead[-1, 0] - ahead[0, 0], ahead[-1, 1] - ahead[0, 1]
        error = wrap(math.atan2(dy, dx) - pose.yaw)
        return self._turn(error) if abs(error) > tolerance_rad else None

    def carrot(self, pose: Pose2D) -> tuple[float, float]:
        k = self._progress(pose)
        target = self.arc[k] + self.cfg.lookahead_m
        j = int(np.searchsorted(self.arc, target, side="left"))
        if j >= len(self.points):
            return float(self.points[-1, 0]), float(self.points[-1, 1])
        return float(self.points[j, 0]), float(self.points[j, 1])

    def _turn(self, error: float) -> Twist:
        c = self.cfg
        w = float(np.clip(c.turn_gain * error, -c.max_turn_rad_s, c.max_turn_rad_s))
        if abs(w) < c.min_turn_rad_s:
            w = math.copysign(c.min_turn_rad_s, error)
        return Twist(0.0, w)

    def twist(self, pose: Pose2D) -> Twist:
        """The command for the estimated ``pose``; updates ``phase``."""
        c = self.cfg
        if self.phase is FollowPhase.DONE:
            return Twist()
        to_goal = self.distance_to_goal(pose)
        if self.phase is FollowPhase.FOLLOW and to_goal <= c.xy_tolerance_m:
            self.phase = FollowPhase.ALIGN
        if self.phase is FollowPhase.ALIGN:
            error = wrap(self.goal.yaw - pose.yaw)
            if abs(error) <= c.yaw_tolerance_rad:
                self.phase = FollowPhase.DONE
                return Twist()
            return self._turn(error)
        cx, cy = self.carrot(pose)
        dx, dy = cx - pose.x, cy - pose.y
        dist = math.hypot(dx, dy)
        alpha = wrap(math.atan2(dy, dx) - pose.yaw)
        if abs(alpha) > c.turn_in_place_rad:
            return self._turn(alpha)
        kappa = 2.0 * math.sin(alpha) / max(dist, 1e-3)
        v = c.max_speed_m_s / (1.0 + c.curvature_slowdown * abs(kappa))
        v = min(v, max(c.min_speed_m_s, c.approach_gain * to_goal))
        w = v * kappa
        if abs(w) > c.max_turn_rad_s:  # keep the arc, go slower along it
            v *= c.max_turn_rad_s / abs(w)
            w = math.copysign(c.max_turn_rad_s, w)
        return Twist(v, w)
