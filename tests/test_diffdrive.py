"""Differential-drive kinematics: round trips, curvature-preserving clamping, bad inputs."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.config import DriveConfig
from hal.diffdrive import DiffDrive, body_twist, clamp_wheel_speeds, wheel_speeds
from hal.types import Twist

R, W = 0.1, 0.45
speeds = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)


def test_straight_and_turning_in_place() -> None:
    assert wheel_speeds(Twist(1.0, 0.0), R, W) == pytest.approx((10.0, 10.0))
    left, right = wheel_speeds(Twist(0.0, 1.0), R, W)
    assert left == pytest.approx(-2.25) and right == pytest.approx(2.25)  # CCW: right wheel forward


@given(v=speeds, w=speeds)
def test_twist_round_trip(v: float, w: float) -> None:
    left, right = wheel_speeds(Twist(v, w), R, W)
    back = body_twist(left, right, R, W)
    assert back.linear == pytest.approx(v, abs=1e-9)
    assert back.angular == pytest.approx(w, abs=1e-9)


@given(left=speeds, right=speeds, limit=st.floats(min_value=0.1, max_value=30.0))
def test_clamp_keeps_curvature_and_the_limit(left: float, right: float, limit: float) -> None:
    cl, cr = clamp_wheel_speeds(left, right, limit)
    assert max(abs(cl), abs(cr)) <= limit + 1e-9
    if max(abs(left), abs(right)) <= limit:
        assert (cl, cr) == (left, right)
    else:
        # One common factor: the ratio, so v / w (the curvature of the path), is unchanged.
        assert cl * right == pytest.approx(cr * left, rel=1e-9, abs=1e-9)
        assert max(abs(cl), abs(cr)) == pytest.approx(limit)


def test_clamped_twist_follows_the_same_arc() -> None:
    kin = DiffDrive(R, W, max_wheel_speed=10.0)
    wanted = Twist(2.0, 1.0)  # 20 - 2.25, 20 + 2.25 rad/s: over the limit
    got = kin.to_twist(*kin.to_wheels(wanted))
    assert got.linear / got.angular == pytest.approx(wanted.linear / wanted.angular)
    assert got.linear < wanted.linear
    assert max(abs(s) for s in kin.to_wheels(wanted)) == pytest.approx(10.0)


def test_from_config() -> None:
    kin = DiffDrive.from_config(DriveConfig(wheel_radius_m=0.2, track_width_m=0.5, max_wheel_speed=8.0))
    assert (kin.wheel_radius, kin.track_width, kin.max_wheel_speed) == (0.2, 0.5, 8.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_are_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        wheel_speeds(Twist(bad, 0.0), R, W)
    with pytest.raises(ValueError, match="finite"):
        clamp_wheel_speeds(bad, 0.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        body_twist(0.0, bad, R, W)


@pytest.mark.parametrize(("radius", "track", "limit"), [(0.0, W, 1.0), (R, -1.0, 1.0), (R, W, 0.0)])
def test_non_positive_geometry_is_refused(radius: float, track: float, limit: float) -> None:
    with pytest.raises(ValueError, match="greater than 0"):
        DiffDrive(radius, track, limit)
