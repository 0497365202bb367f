"""Frames and sign conventions (roverguard.monitor.frames)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from roverguard.gateway.plan import pose_along
from roverguard.monitor.frames import (
    Pose,
    curvature_from_yaw_rate,
    enu_to_ned_pose,
    heading_difference,
    ned_to_enu_pose,
    relative_waypoint,
    wrap_pi,
    wrap_two_pi,
    yaw_rate_ccw_to_ned,
    yaw_rate_from_curvature,
    yaw_rate_ned_to_ccw,
)

coordinates = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False)
angles = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)


def test_relative_waypoint_facing_east_is_the_enu_offset() -> None:
    assert relative_waypoint(0.0, 0.0, 0.0, 3.0, 4.0) == pytest.approx((3.0, 4.0))


def test_relative_waypoint_facing_north_puts_west_on_the_left() -> None:
    assert relative_waypoint(0.0, 0.0, math.pi / 2, 0.0, 5.0) == pytest.approx((5.0, 0.0))
    assert relative_waypoint(0.0, 0.0, math.pi / 2, -2.0, 0.0) == pytest.approx((0.0, 2.0))
    assert relative_waypoint(0.0, 0.0, math.pi / 2, 2.0, 0.0) == pytest.approx((0.0, -2.0))


def test_relative_waypoint_offset_robot_facing_west() -> None:
    # Robot at (1, 1) facing west: (0, 1) is 1 m ahead, (1, 0) is 1 m to its left (south).
    assert relative_waypoint(1.0, 1.0, math.pi, 0.0, 1.0) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert relative_waypoint(1.0, 1.0, math.pi, 1.0, 0.0) == pytest.approx((0.0, 1.0), abs=1e-12)


def test_relative_waypoint_diagonal() -> None:
    # Facing north-east, a point 1 m north-east is straight ahead, one north-west to the left.
    s = math.sqrt(0.5)
    assert relative_waypoint(0.0, 0.0, math.pi / 4, s, s) == pytest.approx((1.0, 0.0))
    assert relative_waypoint(0.0, 0.0, math.pi / 4, -s, s) == pytest.approx((0.0, 1.0))


@given(coordinates, coordinates, angles, coordinates, coordinates)
def test_relative_waypoint_keeps_distance(
    east: float, north: float, psi: float, wp_east: float, wp_north: float
) -> None:
    x, y = relative_waypoint(east, north, psi, wp_east, wp_north)
    assert math.hypot(x, y) == pytest.approx(
        math.hypot(wp_east - east, wp_north - north), rel=1e-9, abs=1e-9
    )


def test_ned_to_enu_by_hand() -> None:
    # Facing north in NED (yaw 0) is psi = pi/2; facing east (yaw pi/2) is psi = 0.
    assert ned_to_enu_pose(10.0, 20.0, 0.0) == pytest.approx(Pose(20.0, 10.0, math.pi / 2))
    assert ned_to_enu_pose(10.0, 20.0, math.pi / 2) == pytest.approx(Pose(20.0, 10.0, 0.0))
    # Facing west: yaw -pi/2 (or 3 pi/2) clockwise from north, psi = pi.
    assert ned_to_enu_pose(0.0, 0.0, -math.pi / 2).psi == pytest.approx(math.pi)
    assert ned_to_enu_pose(0.0, 0.0, 3 * math.pi / 2).psi == pytest.approx(math.pi)
    assert enu_to_ned_pose(20.0, 10.0, 0.0) == pytest.approx((10.0, 20.0, math.pi / 2))


@given(coordinates, coordinates, angles)
def test_ned_enu_round_trip(north: float, east: float, yaw: float) -> None:
    pose = ned_to_enu_pose(north, east, yaw)
    back = enu_to_ned_pose(*pose)
    assert (back.north, back.east) == (north, east)
    assert heading_difference(back.yaw, yaw) == pytest.approx(0.0, abs=1e-9)
    assert -math.pi < back.yaw <= math.pi
    assert -math.pi < pose.psi <= math.pi


def test_left_turn_has_positive_curvature() -> None:
    # Heading east and turning left, psi grows: positive yaw rate, positive k, and the
    # plant's closed form carries the robot to its left (y > 0).
    k = curvature_from_yaw_rate(0.5, 5.0)
    assert k == pytest.approx(0.1)
    end = pose_along(Pose(0.0, 0.0, 0.0), k, 5.0)
    assert end.north > 0.0
    assert end.psi == pytest.approx(0.5)
    assert yaw_rate_from_curvature(k, 5.0) == pytest.approx(0.5)


def test_mavlink_clockwise_yaw_rate_is_negative_curvature() -> None:
    # MAVLink r > 0 is a clockwise (right) turn seen from above.
    psi_dot = yaw_rate_ned_to_ccw(0.4)
    assert psi_dot == -0.4
    assert curvature_from_yaw_rate(psi_dot, 2.0) == pytest.approx(-0.2)
    assert yaw_rate_ccw_to_ned(psi_dot) == 0.4


def test_mavlink_yaw_rate_agrees_with_yaw_angles() -> None:
    # A clockwise yaw step of dt * r in NED is a step of -dt * r in psi.
    r, dt = 0.3, 0.1
    before = ned_to_enu_pose(0.0, 0.0, 1.0).psi
    after = ned_to_enu_pose(0.0, 0.0, 1.0 + r * dt).psi
    assert heading_difference(after, before) == pytest.approx(yaw_rate_ned_to_ccw(r) * dt)


@pytest.mark.parametrize("speed", [0.0, -1.0, math.nan, math.inf])
def test_curvature_undefined_without_forward_speed(speed: float) -> None:
    with pytest.raises(ValueError, match="needs speed > 0"):
        curvature_from_yaw_rate(0.1, speed)


def test_wrap_helpers() -> None:
    assert wrap_pi(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_pi(-math.pi) == math.pi
    assert wrap_pi(math.pi) == math.pi
    assert wrap_pi(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_two_pi(-0.1) == pytest.approx(2 * math.pi - 0.1)
    assert wrap_two_pi(2 * math.pi) == pytest.approx(0.0, abs=1e-15)
    assert wrap_two_pi(-1e-18) < 2 * math.pi
    assert heading_difference(-3.0, 3.0) == pytest.approx(2 * math.pi - 6.0)  # left, across pi
    assert heading_difference(0.1, 0.3) == pytest.approx(-0.2)


@given(angles)
def test_wrap_ranges(angle: float) -> None:
    assert -math.pi < wrap_pi(angle) <= math.pi
    assert 0.0 <= wrap_two_pi(angle) < 2 * math.pi
    assert math.cos(wrap_pi(angle)) == pytest.approx(math.cos(angle), abs=1e-9)
    assert math.sin(wrap_two_pi(angle)) == pytest.approx(math.sin(angle), abs=1e-9)
