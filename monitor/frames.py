"""Frames and sign conventions, as pure float functions.

Three frames meet in the gateway:

- ENU (the plan's frame): ``east``, ``north`` in metres; heading ``psi`` in radians,
  counter-clockwise from +east seen from above (psi = 0 faces east, pi/2 faces north).
- NED (MAVLink's local frame): ``north``, ``east`` (and down); ``yaw`` in radians,
  clockwise from +north seen from above (yaw = 0 faces north, pi/2 faces east). MAVLink
  yaw rates are clockwise-positive as well.
- The robot frame of docs/model.md "Frame and variables": the robot at the origin heading
  along +x, +y to its left. The monitor sees the waypoint only as (x, y) in this frame,
  and ``k > 0`` means turning left: yaw rate ``k v`` counter-clockwise.
"""

from __future__ import annotations

import math
from typing import NamedTuple

TWO_PI = 2.0 * math.pi


class Pose(NamedTuple):
    """A pose in the plan's ENU frame: position in m, heading psi in radians
    counter-clockwise from +east."""

    east: float
    north: float
    psi: float


class NedPose(NamedTuple):
    """A pose in MAVLink's local NED frame: position in m, yaw in radians clockwise
    from +north."""

    north: float
    east: float
    yaw: float


def wrap_pi(angle: float) -> float:
    """The angle in radians mapped to (-pi, pi]."""
    wrapped = math.remainder(angle, TWO_PI)  # in [-pi, pi]
    return math.pi if wrapped <= -math.pi else wrapped


def wrap_two_pi(angle: float) -> float:
    """The angle in radians mapped to [0, 2 pi)."""
    wrapped = math.fmod(angle, TWO_PI)
    if wrapped < 0.0:
        wrapped += TWO_PI
    return 0.0 if wrapped >= TWO_PI else wrapped  # -tiny + 2 pi can round up to 2 pi


def heading_difference(to_psi: float, from_psi: float) -> float:
    """The signed turn from ``from_psi`` to ``to_psi`` in (-pi, pi]; > 0 is a left
    (counter-clockwise) turn."""
    return wrap_pi(to_psi - from_psi)


def relative_waypoint(
    east: float, north: float, psi: float, wp_east: float, wp_north: float
) -> tuple[float, float]:
    """The waypoint (wp_east, wp_north) in the robot frame of a robot at (east, north)
    heading psi (ccw from +east): (x, y) with x ahead and y to the left (docs/model.md "Frame
    and variables"). It is the ENU offset rotated by -psi."""
    d_east = wp_east - east
    d_north = wp_north - north
    cos_psi = math.cos(psi)
    sin_psi = math.sin(psi)
    x = cos_psi * d_east + sin_psi * d_north
    y = -sin_psi * d_east + cos_psi * d_north
    return (x, y)


def ned_to_enu_pose(north: float, east: float, yaw_cw_from_north: float) -> Pose:
    """A NED pose as an ENU pose. The axes swap, and a clockwise angle from north is a
    counter-clockwise angle from east via psi = pi/2 - yaw; psi is wrapped to (-pi, pi]."""
    return Pose(east, north, wrap_pi(math.pi / 2.0 - yaw_cw_from_north))


def enu_to_ned_pose(east: float, north: float, psi: float) -> NedPose:
    """An ENU pose as a NED pose (the inverse of ``ned_to_enu_pose``): yaw = pi/2 - psi,
    clockwise from north, wrapped to (-pi, pi] as MAVLink's ATTITUDE.yaw is."""
    return NedPose(north, east, wrap_pi(math.pi / 2.0 - psi))


def yaw_rate_ned_to_ccw(yaw_rate_cw: float) -> float:
    """A MAVLink yaw rate (rad/s, clockwise-positive seen from above, NED's z points
    down) as psi_dot (rad/s, counter-clockwise-positive): psi_dot = -r."""
    return -yaw_rate_cw


def yaw_rate_ccw_to_ned(yaw_rate_ccw: float) -> float:
    """psi_dot (rad/s, counter-clockwise-positive) as a MAVLink yaw rate
    (clockwise-positive): r = -psi_dot."""
    return -yaw_rate_ccw


def curvature_from_yaw_rate(yaw_rate_ccw: float, speed: float) -> float:
    """The curvature k = psi_dot / v in 1/m of a robot turning at yaw_rate_ccw (rad/s,
    counter-clockwise-positive) at forward speed v > 0 (m/s); k > 0 turns left as in
    docs/model.md "Plant" (yaw rate = k v). At v <= 0 the curvature is undefined: the robot
    does not move along any arc, so this raises ValueError rather than invent one."""
    if not (speed > 0.0 and math.isfinite(speed)):
        raise ValueError(f"curvature is undefined at speed {speed} m/s; needs speed > 0")
    return yaw_rate_ccw / speed


def yaw_rate_from_curvature(curvature: float, speed: float) -> float:
    """The counter-clockwise yaw rate k v in rad/s of a robot driving curvature k (1/m)
    at forward speed v (m/s), docs/model.md "Plant"."""
    return curvature * speed
