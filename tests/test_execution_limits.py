"""The vehicle's execution limits (gateway/execution_limits.py) and rule 7a in the engine."""

from __future__ import annotations

import math

import pytest
from roverguard.gateway.engine import DecisionOutcome
from roverguard.gateway.execution_limits import (
    GRAVITY_MSS,
    ardupilot_limits,
    cycle_top_speed,
    execution_violation,
    tightest,
    unrealisable,
)
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.model import ModelParams
from test_engine import Rig

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
T = 0.1
ARDUPILOT_DEFAULTS = {
    "WP_SPEED": 2.0,
    "ATC_STR_RAT_MAX": 120.0,  # deg/s
    "ATC_STR_ACC_MAX": 120.0,  # deg/s/s
    "ATC_TURN_MAX_G": 0.6,  # g
    "ATC_ACCEL_MAX": 1.0,  # m/s/s
    "ATC_DECEL_MAX": 0.0,  # 0: ATC_ACCEL_MAX
}


def test_ardupilot_units_degrees_gravities_and_the_decel_default() -> None:
    limits = ardupilot_limits(ARDUPILOT_DEFAULTS)
    assert limits.turn_rate_max_rad_s == math.radians(120.0)
    assert limits.turn_accel_max_rad_s2 == math.radians(120.0)
    assert limits.lateral_accel_max_mps2 == 0.6 * 9.80665
    assert limits.lateral_speed_floor_mps == 1.0  # AR_ATTCONTROL_STEER_SPEED_MIN
    assert limits.turn_rate_floor_rad_s == math.radians(1.0)
    assert limits.decel_max_mps2 == 1.0  # ATC_DECEL_MAX 0 -> ATC_ACCEL_MAX
    # get_turn_lat_accel_max: at least 0.1 g; a negative limit is "disabled".
    low = ardupilot_limits({**ARDUPILOT_DEFAULTS, "ATC_TURN_MAX_G": 0.01, "ATC_STR_RAT_MAX": -5})
    assert low.lateral_accel_max_mps2 == 0.1 * GRAVITY_MSS
    assert low.turn_rate_max_rad_s == 0.0
    with pytest.raises(ValueError, match="ATC_TURN_MAX_G"):
        ardupilot_limits({k: v for k, v in ARDUPILOT_DEFAULTS.items() if k != "ATC_TURN_MAX_G"})


def test_turn_rate_cap_boundary_in_rad_per_s() -> None:
    limits = ExecutionLimits(turn_rate_max_rad_s=1.0)
    # At v = 2 (a = 0: the top speed is the box's), |k| = 0.5 is exactly the cap.
    assert execution_violation(limits, 0.5, 0.0, 2.0, 0.5, T) is not None  # rounded up: rejected
    assert execution_violation(limits, 0.4999, 0.0, 2.0, 0.4999, T) is None
    assert execution_violation(limits, -0.4999, 0.0, 2.0, -0.4999, T) is None  # |k|: either side
    why = execution_violation(limits, -0.6, 0.0, 2.0, -0.6, T)
    assert why is not None and why.startswith("execution-limit turn-rate")
    # The speed the profile reaches over the cycle counts: 1.9 + 1 * 0.1 = 2.0.
    assert cycle_top_speed(1.9, 1.0, T) >= 2.0
    assert execution_violation(limits, 0.4999, 0.0, 1.9, 0.4999, T) is None
    assert execution_violation(limits, 0.4999, 1.0, 1.95, 0.4999, T) is not None
    # 0 is no limit.
    assert execution_violation(ExecutionLimits(), 100.0, 0.0, 10.0, 0.0, T) is None
    assert execution_violation(None, 100.0, 0.0, 10.0, 0.0, T) is None


def test_lateral_limit_with_arduPilots_speed_floor_and_rate_floor() -> None:
    limits = ardupilot_limits({**ARDUPILOT_DEFAULTS, "ATC_STR_RAT_MAX": 0, "ATC_STR_ACC_MAX": 0})
    g = 0.6 * GRAVITY_MSS  # 5.88 m/s^2
    # At 3 m/s: |k| v^2 <= g.
    k_edge = g / 9.0
    assert execution_violation(limits, k_edge * 0.999, 0.0, 3.0, 0.0, T) is None
    why = execution_violation(limits, k_edge * 1.001, 0.0, 3.0, 0.0, T)
    assert why is not None and why.startswith("execution-limit lateral")
    # Below 1 m/s ArduPilot divides by 1 m/s, not by v: |k| v <= g (tighter than k v^2 <= g).
    v = 0.5
    assert execution_violation(limits, 0.999 * g / v, 0.0, v, 0.0, T) is None
    assert execution_violation(limits, 1.001 * g / v, 0.0, v, 0.0, T) is not None
    assert (1.001 * g / v) * v * v < g  # the naive k v^2 <= g would have passed it
    # Never below 1 deg/s: at a huge speed a rate of 0.9 deg/s passes.
    fast = 1.0e4
    assert execution_violation(limits, math.radians(0.9) / fast, 0.0, fast, 0.0, T) is None


def test_slew_at_the_switch_and_within_the_cycle() -> None:
    limits = ExecutionLimits(turn_accel_max_rad_s2=2.0)  # 0.2 rad/s per 0.1 s cycle
    # From k = 0.1 to 0.2 at 2 m/s: the yaw rate steps by 0.2 rad/s: on the boundary.
    assert execution_violation(limits, 0.2, 0.0, 2.0, 0.1, T) is not None
    assert execution_violation(limits, 0.199, 0.0, 2.0, 0.1, T) is None
    why = execution_violation(limits, 0.4, 0.0, 2.0, 0.1, T)
    assert why is not None and why.startswith("execution-limit slew")
    # Holding k while speeding up changes the yaw rate k v(t) at |k a|.
    assert execution_violation(limits, 0.5, 3.9, 0.1, 0.5, T) is None
    assert execution_violation(limits, 0.5, 4.1, 0.1, 0.5, T) is not None


def test_speed_ramp_and_unrealisable_braking() -> None:
    limits = ExecutionLimits(accel_max_mps2=1.0, decel_max_mps2=1.5)
    assert execution_violation(limits, 0.0, 1.0, 1.0, 0.0, T) is None
    assert execution_violation(limits, 0.0, 1.01, 1.0, 0.0, T) is not None
    assert execution_violation(limits, 0.0, -1.5, 1.0, 0.0, T) is None
    assert execution_violation(limits, 0.0, -1.51, 1.0, 0.0, T) is not None
    assert unrealisable(limits, PARAMS) is None  # decel 1.5 = B
    weak = ardupilot_limits({**ARDUPILOT_DEFAULTS, "ATC_DECEL_MAX": 1.0})
    why = unrealisable(weak, PARAMS)
    assert why is not None and "ATC_DECEL_MAX" in why and "B = 1.5" in why
    # ATC_DECEL_MAX = ATC_ACCEL_MAX = 0: no ramp at all, braking is not limited.
    free = ardupilot_limits({**ARDUPILOT_DEFAULTS, "ATC_ACCEL_MAX": 0, "ATC_DECEL_MAX": 0})
    assert unrealisable(free, PARAMS) is None


def test_tightest_never_loosens() -> None:
    a = ExecutionLimits(turn_rate_max_rad_s=1.0, accel_max_mps2=0.0, lateral_speed_floor_mps=1.0)
    b = ExecutionLimits(turn_rate_max_rad_s=2.0, accel_max_mps2=3.0, lateral_speed_floor_mps=0.5)
    both = tightest(a, None, b)
    assert both is not None
    assert both.turn_rate_max_rad_s == 1.0 and both.accel_max_mps2 == 3.0
    assert both.lateral_speed_floor_mps == 1.0
    assert tightest(None, None) is None


def rejected_for_its_turn_rate(rig: Rig) -> DecisionOutcome:
    """10 ms and 2 cm on at 2 m/s, k = 0.004 (0.008 rad/s), a monitor-safe turn: the
    engine's decision, after checking that rule 7a's turn-rate limit rejected it."""
    rig.advance(10)
    rig.state(0.02, 0.0, v=2.0)
    out = rig.setpoint(k=0.004, a=0.0)
    assert out.record.outcome == "rejected"
    assert out.record.reasons[0] == "execution-limit"
    assert out.record.reasons[1].startswith("execution-limit turn-rate")
    return out


def test_engine_rejects_what_the_vehicle_would_not_turn_and_logs_why() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    assert rig.setpoint(k=0.004, a=0.0).record.outcome == "accepted"
    # The vehicle now reports a turn-rate cap of 0.005 rad/s: k = 0.004 at 2 m/s is 0.008.
    rig.engine.set_vehicle_limits(ExecutionLimits(turn_rate_max_rad_s=0.005))
    out = rejected_for_its_turn_rate(rig)
    assert rig.engine.counters.rejected["execution-limit"] == 1
    cmd = out.command
    assert cmd is not None and cmd.source == "fallback"
    # k* toward b (20 m ahead, 0.0 left) is 0: executable, so the fallback steers.
    assert cmd.reason == "brake-steer"
    rig.advance(10)
    rig.state(0.04, 0.0, v=2.0)
    assert rig.setpoint(k=0.002, a=0.0).record.outcome == "accepted"
    # The configured limits stay: a vehicle's looser ones never loosen them.
    rig2 = Rig(execution_limits=ExecutionLimits(turn_rate_max_rad_s=0.005))
    rig2.engine.set_vehicle_limits(ExecutionLimits(turn_rate_max_rad_s=10.0))
    rig2.state(0.0, 0.0, v=2.0)
    assert rig2.setpoint(k=0.004, a=0.0).record.reasons[0] == "execution-limit"


def test_fallback_holds_the_last_k_when_the_arc_to_the_waypoint_is_not_executable() -> None:
    rig = Rig()
    rig.state(18.0, 0.5, v=4.9)  # b is 2 m ahead, 0.5 m right: k* = -0.235
    rig.engine.set_vehicle_limits(ExecutionLimits(turn_rate_max_rad_s=0.5))  # k* v = 1.15
    out = rig.setpoint(k=0.0, a=3.5)  # fails the monitor (Go.upper)
    assert out.record.reasons[0] == "monitor"
    assert out.command is not None and out.command.reason == "brake-hold"
    assert out.command.k == 0.0


def test_slew_is_checked_from_rest_once_the_decision_in_force_expires() -> None:
    """After the decision in force expires the actuator stops (yaw rate 0): the next
    command's yaw-rate step is checked from 0, not from the expired k."""
    rig = Rig(on_plant_failure="count")  # no fallback at once for the late state
    # 0.05 rad/s^2 over T = 0.1 s: a yaw-rate step of at most 0.005 rad/s.
    rig.engine.set_vehicle_limits(ExecutionLimits(turn_accel_max_rad_s2=0.05))
    rig.state(0.0, 0.0, v=2.0)
    assert rig.setpoint(k=0.002, a=0.0).record.outcome == "accepted"  # 0 -> 0.004 rad/s
    rig.advance(10)
    rig.state(0.02, 0.0, v=2.0)
    assert rig.setpoint(k=0.004, a=0.0).record.outcome == "accepted"  # 0.004 -> 0.008
    rig.advance(150)  # past T: the actuator has stopped
    rig.state(0.32, 0.0, v=2.0)
    assert rig.engine._in_force is not None and rig.engine._in_force.k == 0.004
    out = rig.setpoint(k=0.004, a=0.0)  # 0 -> 0.008 rad/s: more than 0.005
    assert out.record.reasons[0] == "execution-limit"
    assert out.record.reasons[1].startswith("execution-limit slew")
