"""What the vehicle's own controllers let it execute (issue 14, Deliver 1).

An autopilot does not turn every curvature it is sent: ArduPilot Rover's steering
controller (libraries/APM_Control/AR_AttitudeControl.cpp, ``get_steering_out_rate``)
slews the desired turn rate by ATC_STR_ACC_MAX, caps it at ATC_STR_RAT_MAX and at the
lateral-acceleration limit max(ATC_TURN_MAX_G g / max(|v|, 1 m/s), 1 deg/s); its speed
controller (``get_desired_speed_accel_limited``) ramps the speed by ATC_ACCEL_MAX /
ATC_DECEL_MAX. A command outside these limits is executed as another command than the
one checked. ``ExecutionLimits`` holds them in SI units; gateway/execution_limits.py
decides whether a command stays inside them.

Schema evolution: fields are only added, with defaults, never renamed or retyped.
"""

from __future__ import annotations

from typing import Annotated

import msgspec
from roverguard.schemas.model import FiniteInput

Limit = Annotated[float, msgspec.Meta(ge=0.0, description="0 = no limit")]
Floor = Annotated[float, msgspec.Meta(ge=0.0, description="0 = none")]


class ExecutionLimits(FiniteInput, frozen=True):
    """The vehicle's execution limits; 0 in a field means the vehicle has no such limit.

    ``turn_rate_max_rad_s``: |yaw rate| cap (ArduPilot ATC_STR_RAT_MAX, deg/s there).
    ``turn_accel_max_rad_s2``: how fast the yaw-rate target may change (ATC_STR_ACC_MAX,
    deg/s^2 there). ``lateral_accel_max_mps2``: |yaw rate| <= this / max(v,
    ``lateral_speed_floor_mps``) (ATC_TURN_MAX_G, in g there, at least 0.1 g; the floor is
    AR_ATTCONTROL_STEER_SPEED_MIN = 1 m/s), but never below ``turn_rate_floor_rad_s``
    (ArduPilot: 1 deg/s). ``accel_max_mps2`` / ``decel_max_mps2``: the speed ramp
    (ATC_ACCEL_MAX / ATC_DECEL_MAX)."""

    finite_context = "execution limits: "

    # |yaw rate| cap, rad/s (ArduPilot: radians(ATC_STR_RAT_MAX)).
    turn_rate_max_rad_s: Limit = 0.0
    # How fast the yaw-rate target may change, rad/s^2 (radians(ATC_STR_ACC_MAX)).
    turn_accel_max_rad_s2: Limit = 0.0
    # Lateral acceleration cap, m/s^2 (max(ATC_TURN_MAX_G, 0.1) x 9.80665).
    lateral_accel_max_mps2: Limit = 0.0
    # The lateral cap divides by max(v, this), m/s (AR_ATTCONTROL_STEER_SPEED_MIN, 1).
    lateral_speed_floor_mps: Floor = 0.0
    # The lateral cap never goes below this yaw rate, rad/s (ArduPilot: 1 deg/s).
    turn_rate_floor_rad_s: Floor = 0.0
    # Speed ramp up, m/s^2 (ATC_ACCEL_MAX).
    accel_max_mps2: Limit = 0.0
    # Speed ramp down, m/s^2 (ATC_DECEL_MAX; 0 there = ATC_ACCEL_MAX).
    decel_max_mps2: Limit = 0.0
