"""Exact 2D geometry for the simulated world: poses, oriented rectangles, circles.

Collisions are decided here, not by MuJoCo contacts: the robot moves kinematically and every
obstacle is a vertical prism (wall strip, box, shelf, pillar), so a footprint test in the floor
plane is exact, cheap, and the same code validates world files and checks free space.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The robot's footprint (Addverb Dynamo-class AMR): length along the heading, width across it.
ROBOT_LENGTH_M = 0.6
ROBOT_WIDTH_M = 0.5
# Clearance radius for "can the robot pass here": half its width plus a 5 cm margin.
PASSAGE_RADIUS_M = ROBOT_WIDTH_M / 2 + 0.05

_EPS = 1e-9


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose: metres and radians, yaw counter-clockwise from +x."""

    x: float
    y: float
    yaw: float

    def transform(self, lx: float, ly: float) -> tuple[float, float]:
        """A point given in this pose's frame, in the world frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.x + c * lx - s * ly, self.y + s * lx + c * ly

    def distance_to(self, other: Pose2D) -> float:
        return math.hypot(self.x - other.x, self.y - other.y)


@dataclass(frozen=True, slots=True)
class Rect:
    """An oriented rectangle: centre, half extents along its own axes, yaw (0 = axis-aligned)."""

    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float = 0.0

    @staticmethod
    def from_bounds(x0: float, y0: float, x1: float, y1: float) -> Rect:
        return Rect((x0 + x1) / 2, (y0 + y1) / 2, abs(x1 - x0) / 2, abs(y1 - y0) / 2)

    def axes(self) -> tuple[tuple[float, float], tuple[float, float]]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return (c, s), (-s, c)

    def corners(self) -> list[tuple[float, float]]:
        (ux, uy), (vx, vy) = self.axes()
        return [
            (self.cx + sx * self.hx * ux + sy * self.hy * vx, self.cy + sx * self.hx * uy + sy * self.hy * vy)
            for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]

    def bounds(self) -> tuple[float, float, float, float]:
        """Axis-aligned bounding box (x0, y0, x1, y1)."""
        xs, ys = zip(*self.corners(), strict=True)
        return min(xs), min(ys), max(xs), max(ys)

    def local(self, x: float, y: float) -> tuple[float, float]:
        (ux, uy), (vx, vy) = self.axes()
        dx, dy = x - self.cx, y - self.cy
        return dx * ux + dy * uy, dx * vx + dy * vy

    def distance(self, x: float, y: float) -> float:
        """Distance from a point to the rectangle (0 inside)."""
        u, v = self.local(x, y)
        return math.hypot(max(abs(u) - self.hx, 0.0), max(abs(v) - self.hy, 0.0))

    def contains(self, x: float, y: float) -> bool:
        u, v = self.local(x, y)
        return abs(u) <= self.hx + _EPS and abs(v) <= self.hy + _EPS


@dataclass(frozen=True, slots=True)
class Circle:
    cx: float
    cy: float
    r: float

    def bounds(self) -> tuple[float, float, float, float]:
        return self.cx - self.r, self.cy - self.r, self.cx + self.r, self.cy + self.r

    def distance(self, x: float, y: float) -> float:
        return max(math.hypot(x - self.cx, y - self.cy) - self.r, 0.0)

    def contains(self, x: float, y: float) -> bool:
        return math.hypot(x - self.cx, y - self.cy) <= self.r + _EPS


Shape = Rect | Circle


def _project(rect: Rect, ax: float, ay: float) -> tuple[float, float]:
    c = rect.cx * ax + rect.cy * ay
    (ux, uy), (vx, vy) = rect.axes()
    r = rect.hx * abs(ux * ax + uy * ay) + rect.hy * abs(vx * ax + vy * ay)
    return c - r, c + r


def _rect_rect(a: Rect, b: Rect) -> bool:
    # separating axis theorem: two rectangles are disjoint iff some edge normal separates them
    for axis in (*a.axes(), *b.axes()):
        a0, a1 = _project(a, *axis)
        b0, b1 = _project(b, *axis)
        if a1 <= b0 + _EPS or b1 <= a0 + _EPS:
            return False
    return True


def overlaps(a: Shape, b: Shape) -> bool:
    """True when two shapes share interior area (touching edges do not count)."""
    if isinstance(a, Rect) and isinstance(b, Rect):
        return _rect_rect(a, b)
    if isinstance(a, Circle) and isinstance(b, Circle):
        return math.hypot(a.cx - b.cx, a.cy - b.cy) < a.r + b.r - _EPS
    rect, circle = (a, b) if isinstance(a, Rect) else (b, a)
    assert isinstance(rect, Rect) and isinstance(circle, Circle)
    return rect.distance(circle.cx, circle.cy) < circle.r - _EPS


def footprint(pose: Pose2D, length: float = ROBOT_LENGTH_M, width: float = ROBOT_WIDTH_M) -> Rect:
    """The robot's footprint rectangle at ``pose`` (pose = footprint centre, on the wheel axle)."""
    return Rect(pose.x, pose.y, length / 2, width / 2, pose.yaw)


def distance_grid(shape: Shape, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Distance from each grid point (xs[i], ys[j]) to ``shape``, shape (len(ys), len(xs))."""
    gx, gy = np.meshgrid(xs, ys)
    if isinstance(shape, Circle):
        return np.maximum(np.hypot(gx - shape.cx, gy - shape.cy) - shape.r, 0.0)
    (ux, uy), (vx, vy) = shape.axes()
    dx, dy = gx - shape.cx, gy - shape.cy
    u = np.abs(dx * ux + dy * uy) - shape.hx
    v = np.abs(dx * vx + dy * vy) - shape.hy
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))


def ray_exit_rect(x: float, y: float, angle: float, x0: float, y0: float, x1: float, y1: float) -> float:
    """Distance from a point inside an axis-aligned rectangle to its boundary along ``angle``."""
    dx, dy = math.cos(angle), math.sin(angle)
    ts = []
    if dx > _EPS:
        ts.append((x1 - x) / dx)
    elif dx < -_EPS:
        ts.append((x0 - x) / dx)
    if dy > _EPS:
        ts.append((y1 - y) / dy)
    elif dy < -_EPS:
        ts.append((y0 - y) / dy)
    return min(ts)
