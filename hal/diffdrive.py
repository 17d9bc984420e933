"""Differential drive kinematics: body twist <-> wheel speeds, pure functions.

Wheel speeds are rad/s of the wheel, positive when the wheel drives the robot forward (mounting
inversions are the drive layer's business). ``track_width`` is the distance between the two
wheels' contact points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.config import DriveConfig
from hal.types import Twist


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{name} = {value!r} is not a finite number")
    return value


def _positive(name: str, value: float) -> float:
    if not value > 0:
        raise ValueError(f"{name} = {value!r} must be greater than 0")
    return value


def wheel_speeds(twist: Twist, wheel_radius: float, track_width: float) -> tuple[float, float]:
    """(left, right) wheel rad/s that produce ``twist`` (no clamping)."""
    _positive("wheel_radius", wheel_radius)
    _positive("track_width", track_width)
    v = _finite("twist.linear", twist.linear)
    w = _finite("twist.angular", twist.angular)
    half = 0.5 * track_width * w
    return (v - half) / wheel_radius, (v + half) / wheel_radius


def body_twist(left: float, right: float, wheel_radius: float, track_width: float) -> Twist:
    """The body twist that wheel speeds ``left``, ``right`` (rad/s) produce."""
    _positive("wheel_radius", wheel_radius)
    _positive("track_width", track_width)
    vl = _finite("left", left) * wheel_radius
    vr = _finite("right", right) * wheel_radius
    return Twist(linear=0.5 * (vl + vr), angular=(vr - vl) / track_width)


def clamp_wheel_speeds(left: float, right: float, max_speed: float) -> tuple[float, float]:
    """Scale both wheels by one factor so neither exceeds ``max_speed``.

    One common factor keeps the ratio of the wheel speeds, so the path's curvature (v / w) is
    unchanged and the robot only goes slower along the same arc; clamping each wheel on its own
    would turn a curve into a different one.
    """
    _positive("max_speed", max_speed)
    _finite("left", left)
    _finite("right", right)
    peak = max(abs(left), abs(right))
    if peak <= max_speed:
        return left, right
    scale = max_speed / peak
    return left * scale, right * scale


@dataclass(frozen=True, slots=True)
class DiffDrive:
    """The kinematics of one robot: wheel radius, track width, wheel speed limit."""

    wheel_radius: float
    track_width: float
    max_wheel_speed: float

    def __post_init__(self) -> None:
        _positive("wheel_radius", self.wheel_radius)
        _positive("track_width", self.track_width)
        _positive("max_wheel_speed", self.max_wheel_speed)

    @classmethod
    def from_config(cls, cfg: DriveConfig) -> DiffDrive:
        return cls(cfg.wheel_radius_m, cfg.track_width_m, cfg.max_wheel_speed)

    def to_wheels(self, twist: Twist) -> tuple[float, float]:
        """Clamped (left, right) wheel rad/s for ``twist``, same curvature."""
        left, right = wheel_speeds(twist, self.wheel_radius, self.track_width)
        return clamp_wheel_speeds(left, right, self.max_wheel_speed)

    def to_twist(self, left: float, right: float) -> Twist:
        return body_twist(left, right, self.wheel_radius, self.track_width)
