"""Goal homing: where the goal picture was taken, from the current colour + depth frame.

The goal is a picture. Matching says whether it is in view (m_s) and roughly where (bearing,
scale ratio), which is enough to head for it but not to stop *at* it: a robot that only keeps
the goal view centred arrives at the right distance on the wrong side. With the D435i's depth,
the current frame's matched keypoints are 3-D points; the goal picture holds the same points in
2-D; a PnP solve (RANSAC) gives the goal camera's pose relative to the current camera, in metres.
Estimates are kept in the odometry frame for a few seconds and fused by a median, so the robot
can drive the last metre while the view turns away, and the final stop is checked on a fresh
estimate from the goal view itself.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

from app.odometry import OdomPose, wrap
from hal.types import Intrinsics

__all__ = ["GoalEstimate", "GoalHoming", "HomingConfig", "RelativeGoal", "relative_goal_pose"]

FloatArray = npt.NDArray[np.float64]
SAME_M, SAME_RAD = 0.005, 0.002  # two estimates, or two robot poses, this close are the same one


@dataclass(frozen=True, slots=True)
class HomingConfig:
    min_inliers: int = 20  # fewer PnP inliers give metre-scale errors (measured in the simulator)
    max_scale_error: float = 0.35  # the solved distances must agree with the keypoints' spread ratio
    agree_m: float = 0.4  # fused: the largest group of estimates within this of one another ...
    min_agreeing: int = 3  # ... with at least this many members is the goal (the rest are outliers)
    max_range_m: float = 6.0  # estimates of a goal farther than this are dropped
    min_inlier_ratio: float = 0.3  # inliers / matched pairs with depth
    reprojection_px: float = 3.0  # PnP RANSAC threshold at the matcher's working size
    min_depth_m: float = 0.2
    max_depth_m: float = 8.0
    camera_x_m: float = 0.25  # the camera sits this far ahead of the axle, on the centre line
    keep_s: float = 60.0  # estimates older than this are dropped (odometry drifts, slowly, in one room)
    keep: int = 10  # at most this many recent estimates are kept: the nearest, most accurate vote
    refute_m: float = 0.3  # estimates this close to a place the goal view refuted are dropped
    hold_m: float = 1.0  # the goal once fused: only estimates this close to it refine it
    planar_ratio: float = 0.1  # inliers this flat (off-plane / in-plane spread) have two PnP solutions
    flip_rms_ratio: float = 1.5  # ... the better kept if it fits this much better than its flip


@dataclass(frozen=True, slots=True)
class GoalEstimate:
    """The goal pose (the goal picture's axle pose) in the odometry frame."""

    t: float
    x: float
    y: float
    yaw: float
    inliers: int
    range_m: float  # how far the goal was from the robot when estimated


class RelativeGoal(NamedTuple):
    """The goal axle pose in the robot frame (x ahead, y left) from one frame."""

    dx: float
    dy: float
    dyaw: float
    inliers: int


def _k(intr: Intrinsics, size: tuple[int, int]) -> FloatArray:
    sx, sy = size[0] / intr.width, size[1] / intr.height
    return np.array([[intr.fx * sx, 0, intr.ppx * sx], [0, intr.fy * sy, intr.ppy * sy], [0, 0, 1.0]])


def _is_planar(pts: FloatArray, cfg: HomingConfig) -> bool:
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return bool(sv[2] < cfg.planar_ratio * sv[1])


def _planar_pose(
    pts: FloatArray, goal_px: FloatArray, k: FloatArray, cfg: HomingConfig
) -> tuple[FloatArray, FloatArray] | None:
    """The goal camera's (R, t) from inliers on one plane (a wall, a poster), or None where its
    mirror fits about as well.

    Points on a plane seen in one picture fit two camera poses, mirrored about the plane's normal
    (the view from 15 degrees left of square looks almost like the one from 15 degrees right).
    EPnP returns either: warehouse-8 covered episode 6 got the true goal and its mirror 1.7 m away
    in turns, frame by frame from one pose, and stopped at the mirror. IPPE gives both solutions
    with their fit; the better is kept where it fits clearly better. A far wall's flips fit alike
    (warehouse-4's packing room: EPnP's picks strewn over 5 m); refusing those frames left the
    robot no estimate to approach a far goal view by, so there EPnP's pick stands, as before.
    """
    centre = pts.mean(axis=0)
    _, _, axes = np.linalg.svd(pts - centre)
    if np.linalg.det(axes) < 0:
        axes[2] *= -1  # a rotation, not a reflection
    on_plane = (pts - centre) @ axes.T
    on_plane[:, 2] = 0.0
    n, rvecs, tvecs, rms = cv2.solvePnPGeneric(on_plane, goal_px.astype(np.float64), k, None,
                                               flags=cv2.SOLVEPNP_IPPE)
    if n < 1:
        return None
    err = np.asarray(rms, dtype=np.float64).ravel()
    order = np.argsort(err)
    if n >= 2 and err[order[1]] < cfg.flip_rms_ratio * max(err[order[0]], 1e-9):
        return None
    best = int(order[0])
    rot_plane, _ = cv2.Rodrigues(rvecs[best])
    # goal <- plane <- query: p_plane = axes @ (p - centre)
    rot = rot_plane @ axes
    return rot, rot_plane @ (-axes @ centre) + np.asarray(tvecs[best], dtype=np.float64).ravel()


def _support(
    pts: FloatArray, goal_px: FloatArray, rot: FloatArray, t: FloatArray, k: FloatArray, px: float
) -> npt.NDArray[np.intp]:
    """Indices of the points that ``(rot, t)`` projects within ``px`` of their goal pixels."""
    cam = pts @ rot.T + t
    front = cam[:, 2] > 1e-6
    proj = cam @ k.T
    uv = proj[:, :2] / np.where(front, proj[:, 2], 1.0)[:, None]
    return np.flatnonzero(front & (np.linalg.norm(uv - goal_px, axis=1) < px)).astype(np.intp)


def relative_goal_pose(
    query_px: FloatArray,
    goal_px: FloatArray,
    depth: npt.NDArray[np.float32],
    query_intr: Intrinsics,
    goal_intr: Intrinsics,
    size: tuple[int, int],
    cfg: HomingConfig,
) -> RelativeGoal | None:
    """Where the goal picture was taken, relative to the robot, or None.

    ``query_px`` / ``goal_px`` are matched pixels at the matcher's working ``size``; ``depth`` is
    the query frame's aligned depth (metres, 0 = none) at its own resolution.
    """
    if query_px.shape[0] < cfg.min_inliers:
        return None
    h, w = depth.shape
    u = np.clip((query_px[:, 0] * w / size[0]).astype(np.intp), 0, w - 1)
    v = np.clip((query_px[:, 1] * h / size[1]).astype(np.intp), 0, h - 1)
    z = depth[v, u].astype(np.float64)
    ok = (z >= cfg.min_depth_m) & (z <= cfg.max_depth_m)
    if int(ok.sum()) < cfg.min_inliers:
        return None
    kq, kg = _k(query_intr, size), _k(goal_intr, size)
    zs = z[ok]
    xs = (query_px[ok, 0] - kq[0, 2]) / kq[0, 0] * zs
    ys = (query_px[ok, 1] - kq[1, 2]) / kq[1, 1] * zs
    x3 = np.stack([xs, ys, zs], axis=1)
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        x3,
        goal_px[ok].astype(np.float64),
        kg,
        None,
        iterationsCount=200,
        reprojectionError=cfg.reprojection_px,
        confidence=0.99,
        flags=cv2.SOLVEPNP_EPNP,
    )
    n = 0 if inliers is None else len(inliers)
    if not found or n < cfg.min_inliers or n < cfg.min_inlier_ratio * int(ok.sum()):
        return None
    rot, _ = cv2.Rodrigues(rvec)
    t = np.asarray(tvec, dtype=np.float64).ravel()
    idx = np.asarray(inliers, dtype=np.intp).ravel()
    # On one plane, IPPE's better solution where it fits clearly better; else EPnP's pick stands
    flat = None
    if _is_planar(x3[idx], cfg):
        flat = _planar_pose(x3[idx], goal_px[ok][idx], kg, cfg)
    if flat is not None:
        rot, t = flat
        idx = _support(x3, goal_px[ok], rot, t, kg, cfg.reprojection_px)
        if len(idx) < cfg.min_inliers:
            return None
    pts = x3[idx]
    in_goal = pts @ rot.T + t  # the inlier points in the goal camera's frame
    if (in_goal[:, 2] <= cfg.min_depth_m).any():
        return None  # points behind the goal camera: a mirrored solution
    # Distances from the goal camera vs from this one must match how much larger the same
    # keypoints spread in this image than in the goal picture (a far-off PnP minimum does not).
    d_query = float(np.median(np.linalg.norm(pts, axis=1)))
    d_goal = float(np.median(np.linalg.norm(in_goal, axis=1)))
    q_in, g_in = query_px[ok][idx], goal_px[ok][idx]
    spread_q = float(np.median(np.linalg.norm(q_in - q_in.mean(axis=0), axis=1)))
    spread_g = float(np.median(np.linalg.norm(g_in - g_in.mean(axis=0), axis=1)))
    if spread_q <= 0 or spread_g <= 0:
        return None
    if abs((d_goal / d_query) / (spread_q / spread_g) - 1.0) > cfg.max_scale_error:
        return None
    centre = -rot.T @ t  # goal camera in the query camera frame
    axis = rot.T @ np.array([0.0, 0.0, 1.0])  # goal optical axis in the query camera frame
    # camera frame: x right, y down, z ahead -> robot frame: x ahead, y left
    dyaw = math.atan2(-axis[0], axis[2])
    cam_x, cam_y = cfg.camera_x_m + centre[2], -centre[0]
    dx, dy = cam_x - cfg.camera_x_m * math.cos(dyaw), cam_y - cfg.camera_x_m * math.sin(dyaw)
    return RelativeGoal(dx, dy, dyaw, len(idx))


def _same(a: GoalEstimate | OdomPose, b: GoalEstimate | OdomPose) -> bool:
    """Two estimates, or two robot poses, that are one and the same."""
    return math.hypot(a.x - b.x, a.y - b.y) < SAME_M and abs(wrap(a.yaw - b.yaw)) < SAME_RAD


class GoalHoming:
    """Recent goal-pose estimates in the odometry frame, fused by a median; the goal once fused is
    held until the robot refutes it (stands there and the goal view does not confirm it)."""

    def __init__(self, cfg: HomingConfig | None = None) -> None:
        self.cfg = cfg or HomingConfig()
        self._est: deque[GoalEstimate] = deque(maxlen=self.cfg.keep)
        self._held: GoalEstimate | None = None  # the goal being driven to (see fused)
        self._refuted: list[tuple[float, float]] = []  # odometry-frame places the goal is not
        self._from: OdomPose | None = None  # where the robot stood for the last estimate

    def reset(self) -> None:
        """A new goal: everything forgotten, the refuted places too."""
        self.drop()
        self._refuted.clear()

    def drop(self) -> None:
        """The estimates and the held goal are forgotten (not the refuted places)."""
        self._est.clear()
        self._held = None

    def refute(self, x: float, y: float) -> None:
        """The robot stood at (x, y), facing the held goal's heading, and the goal view did not
        confirm it: the goal is not there. Estimates landing near it are dropped from now on."""
        self._refuted.append((x, y))
        self.drop()

    def add(self, now: float, pose: OdomPose, rel: RelativeGoal) -> GoalEstimate | None:
        dx, dy, dyaw, n = rel
        if math.hypot(dx, dy) > self.cfg.max_range_m:
            return None  # the visual approach closes in first
        x, y = pose.to_odom(dx, dy)
        if any(math.hypot(x - rx, y - ry) <= self.cfg.refute_m for rx, ry in self._refuted):
            return None  # the same wrong solve again (see fused)
        est = GoalEstimate(now, x, y, pose.yaw + dyaw, n, math.hypot(dx, dy))
        last = self._est[-1] if self._est else None
        if last is not None and _same(last, est) and self._from is not None and _same(self._from, pose):
            # The same view from the same place: one observation, not another vote. (Standing at
            # warehouse-8 base episode 5's goal, one wrong solve came three times, a tick apart, and
            # outvoted the five right ones before it.) It stays fresh.
            self._est[-1] = est
        else:
            self._est.append(est)
        self._from = pose
        return est

    def latest(self, now: float, max_age_s: float) -> GoalEstimate | None:
        if self._est and now - self._est[-1].t <= max_age_s:
            return self._est[-1]
        return None

    def latest_agreeing(self, now: float, max_age_s: float) -> GoalEstimate | None:
        """``latest``, unless the held goal's group outvotes it (farther than agree_m from it): an
        outlier is not the goal's word. (At warehouse-8 base episode 5's goal one wrong solve, 0.76 m
        off, came again every tick while the robot stood, and the right place was refuted.)"""
        fresh = self.latest(now, max_age_s)
        held = self._held
        if fresh is None or held is None:
            return fresh
        return fresh if math.hypot(fresh.x - held.x, fresh.y - held.y) <= self.cfg.agree_m else None

    def fused(self, now: float) -> GoalEstimate | None:
        """The goal: the median of the largest group of agreeing estimates, then held.

        A wrong solve (a repeated texture, few inliers) lands anywhere; right ones land together.
        But on a repeated texture (warehouse-8's yard, warehouse-4's packing room, both checkered)
        each view direction can give its own consistent wrong group: the robot turned toward one,
        saw another, turned toward that, for 460 s on the spot (warehouse-8 base episode 12: three
        groups 2-5 m apart took turns, each filling the last ten estimates in one turn). So the goal
        once fused is held: only estimates within ``hold_m`` of it vote (the largest group among
        them refines it, as before), others wait, and only ``refute`` (the robot at the goal, the
        view not confirming it) or ``drop`` lets a group elsewhere be chosen. (A first version
        held to the estimates within agree_m of the held goal only: in warehouse-8 base episode 5
        the robot then dithered at its goal for 60 s, each refinement moving the held goal 0.1-0.2
        m, past the arrival radius, and the episode took 380 s against 142 s.)"""
        while self._est and now - self._est[0].t > self.cfg.keep_s:
            self._est.popleft()
        if not self._est:
            self._held = None
            return None
        est = list(self._est)
        xs = np.array([e.x for e in est])
        ys = np.array([e.y for e in est])
        last = self._est[-1]
        held = self._held
        # held: only the estimates near it vote (the refinements of the last metre go on as before)
        near = np.ones(len(est), bool)
        if held is not None:
            near = np.hypot(xs - held.x, ys - held.y) <= self.cfg.hold_m
        close = np.hypot(xs[:, None] - xs[None, :], ys[:, None] - ys[None, :]) <= self.cfg.agree_m
        close &= near[None, :] & near[:, None]
        counts = close.sum(axis=1)
        best = int(np.flatnonzero(counts == counts.max())[-1])  # the most recent of the largest groups
        agree = close[best]
        if int(agree.sum()) >= self.cfg.min_agreeing:
            ref = est[best].yaw
            yaws = np.array([ref + wrap(e.yaw - ref) for e in est])
            held = GoalEstimate(last.t, float(np.median(xs[agree])), float(np.median(ys[agree])),
                                float(np.median(yaws[agree])), last.inliers, last.range_m)
            self._held = held
        if held is None:
            return None  # too few estimates agree yet: keep looking
        return GoalEstimate(last.t, held.x, held.y, held.yaw, last.inliers, last.range_m)
