"""MAVLink <-> model mapping: pure functions driven directly (no sockets)."""

from __future__ import annotations

import math
import os
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import msgspec
import pytest
from commands import make_command
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_mapping import (
    MASK_ATTITUDE_YAW_RATE_THRUST,
    MASK_VELOCITY,
    MASK_VELOCITY_YAW,
    MASK_VELOCITY_YAW_RATE,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    Intent,
    MavlinkError,
    MessageFacts,
    RoutePolicy,
    Sensed,
    Verdict,
    acceleration_toward,
    map_attitude_target,
    map_position_target_local_ned,
    quaternion_yaw,
    route_controller_message,
    state_from_local_position,
    state_from_odometry,
    velocity_setpoint,
)
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import Command
from roverguard.schemas.model import ModelParams

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
NORTH, EAST, SOUTH = 0.0, math.pi / 2.0, math.pi  # NED yaw, clockwise from north
GAIN = 2.0


def target(
    mask: int,
    vx: float = 0.0,
    vy: float = 0.0,
    *,
    frame: int = MAV_FRAME_LOCAL_NED,
    yaw: float = 0.0,
    yaw_rate: float = 0.0,
    x: float = 0.0,
) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, x, 0.0, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, yaw, yaw_rate
    )


def attitude(mask: int, thrust: float, body_yaw_rate: float = 0.0, yaw: float = 0.0) -> Any:
    q = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
    return mavlink2.MAVLink_set_attitude_target_message(
        0, 1, 1, mask, q, 0.0, 0.0, body_yaw_rate, thrust
    )


def local(msg: Any, yaw: float = EAST, v: float = 1.0) -> Intent:
    return map_position_target_local_ned(msg, Sensed(yaw, v), PARAMS, GAIN)


# -- SET_POSITION_TARGET_LOCAL_NED ---------------------------------------------------------
def test_velocity_yaw_rate_local_ned_right_turn_is_negative_k() -> None:
    # heading east, 2 m/s east, MAVLink yaw rate +0.2 rad/s = clockwise = a right turn
    out = local(target(MASK_VELOCITY_YAW_RATE, 0.0, 2.0, yaw_rate=0.2), yaw=EAST, v=1.9)
    assert out.kind == "velocity+yaw_rate"
    assert out.v_cmd == pytest.approx(2.0)
    assert out.yaw_rate_ccw == -0.2
    assert out.k == pytest.approx(-0.1)
    assert out.a == pytest.approx(1.0)  # (2.0 - 1.9) / 0.1


def test_velocity_yaw_rate_left_turn_is_positive_k() -> None:
    out = local(target(MASK_VELOCITY_YAW_RATE, 2.0, 0.0, yaw_rate=-0.5), yaw=NORTH, v=2.0)
    assert out.k == pytest.approx(0.25)
    assert out.a == 0.0


def test_velocity_yaw_rate_body_frame_uses_vx_whatever_the_heading() -> None:
    for frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
        out = local(target(MASK_VELOCITY_YAW_RATE, 1.5, 0.0, frame=frame), yaw=SOUTH, v=1.5)
        assert (out.v_cmd, out.k, out.a) == (1.5, 0.0, 0.0)


def test_mavsdk_body_mask_with_vz_used_is_accepted() -> None:
    out = local(target(1479, 1.0, 0.0, frame=MAV_FRAME_BODY_NED, yaw_rate=0.1), v=1.0)
    assert out.k == pytest.approx(-0.1)


def test_local_frame_speed_is_the_forward_component() -> None:
    # heading north, velocity 2 m/s at 60 degrees to the right: forward 1 m/s
    vn, ve = 2.0 * math.cos(math.pi / 3.0), 2.0 * math.sin(math.pi / 3.0)
    out = local(target(MASK_VELOCITY_YAW_RATE, vn, ve), yaw=NORTH, v=1.0)
    assert out.v_cmd == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("msg", "yaw"),
    [
        (target(MASK_VELOCITY_YAW_RATE, -1.0, 0.0, frame=MAV_FRAME_BODY_NED), NORTH),
        (target(MASK_VELOCITY_YAW_RATE, -1.0, 0.0), NORTH),  # heading north, going south
        (target(MASK_VELOCITY_YAW_RATE, 0.0, -1.0), EAST),
    ],
)
def test_reverse_is_rejected(msg: Any, yaw: float) -> None:
    with pytest.raises(MavlinkError, match="reverse"):
        local(msg, yaw=yaw)


def test_turning_in_place_is_rejected_but_a_stop_is_not() -> None:
    with pytest.raises(MavlinkError, match="turning in place"):
        local(target(MASK_VELOCITY_YAW_RATE, 0.0, 0.0, yaw_rate=0.5))
    stop = local(target(MASK_VELOCITY_YAW_RATE, 0.0, 0.0), v=0.1)
    assert (stop.k, stop.a) == (0.0, -1.0)


def test_velocity_only_steers_toward_the_velocity_bearing() -> None:
    # heading north, velocity north-east: bearing 45 deg clockwise, a right turn
    out = local(target(MASK_VELOCITY, 1.0, 1.0), yaw=NORTH, v=math.sqrt(2.0))
    assert out.kind == "velocity"
    assert out.v_cmd == pytest.approx(math.sqrt(2.0))
    # GAIN x 45 degrees would be k = -1.11 1/m: capped at the model's 1 / eps.
    assert -GAIN * math.pi / 4.0 / math.sqrt(2.0) < -1.0 / PARAMS.eps
    assert out.k == pytest.approx(-1.0 / PARAMS.eps)
    gentle = local(target(MASK_VELOCITY, 1.0, 0.1), yaw=NORTH, v=1.0)
    assert gentle.yaw_rate_ccw == pytest.approx(-GAIN * math.atan2(0.1, 1.0))
    straight = local(target(MASK_VELOCITY, 0.0, 3.0), yaw=EAST, v=3.0)
    assert straight.k == pytest.approx(0.0, abs=1e-12)


def test_velocity_only_body_frame_bearing_is_relative() -> None:
    out = local(target(MASK_VELOCITY, 1.0, -0.1, frame=MAV_FRAME_BODY_NED), yaw=SOUTH)
    assert out.yaw_rate_ccw == pytest.approx(GAIN * math.atan2(0.1, 1.0))  # left of the heading


@pytest.mark.parametrize("mask", [3559, 4039, 3527, 3559 & ~4, 3559 & ~256, 4039 & ~32])
def test_velocity_only_whatever_the_bits_a_rover_ignores(mask: int) -> None:
    """MAVProxy's `velocity 1 0 0` (BODY_NED, 4039: the force flag set), 3559, vz used,
    z used, az used: x|y, vx|vy, ax|ay and yaw / yaw rate say velocity only."""
    out = local(target(mask, 1.0, 0.0, frame=MAV_FRAME_BODY_NED), yaw=EAST, v=0.5)
    assert out.kind == "velocity" and out.v_cmd == 1.0 and out.k == 0.0
    assert out.a == pytest.approx(min(PARAMS.A, 0.5 / PARAMS.T))


def test_velocity_only_behind_the_vehicle_is_rejected() -> None:
    with pytest.raises(MavlinkError, match="more than 90"):
        local(target(MASK_VELOCITY, -1.0, 0.2), yaw=NORTH)


def test_velocity_and_yaw_steers_toward_the_yaw() -> None:
    out = local(target(MASK_VELOCITY_YAW, 0.0, 2.0, yaw=EAST - 0.1), yaw=EAST, v=2.0)
    assert out.kind == "velocity+yaw"
    assert out.yaw_rate_ccw == pytest.approx(GAIN * 0.1)  # target left of the heading
    assert out.k == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("mask", "match"),
    [
        (3580, "position targets"),  # ArduPilot "Use Position"
        (0b110111000000, "position targets"),  # position + velocity
        (0b110000000111, "acceleration"),
        (1535, "no velocity"),  # yaw rate only: turning in place
        (2559, "no velocity"),  # yaw only
        (MASK_VELOCITY_YAW_RATE | 8, "vx and vy"),
        (MASK_VELOCITY_YAW_RATE & ~1024, "yaw and yaw rate both"),
    ],
)
def test_unmappable_masks_are_rejected(mask: int, match: str) -> None:
    with pytest.raises(MavlinkError, match=match):
        local(target(mask, 1.0, 0.0, x=10.0))


def test_other_frames_and_non_finite_fields_are_rejected() -> None:
    with pytest.raises(MavlinkError, match="coordinate_frame"):
        local(target(MASK_VELOCITY_YAW_RATE, 1.0, 0.0, frame=6))
    with pytest.raises(MavlinkError, match="finite"):
        local(target(MASK_VELOCITY_YAW_RATE, math.nan, 0.0))
    with pytest.raises(MavlinkError, match="finite"):
        local(target(MASK_VELOCITY_YAW_RATE, 1.0, 0.0, yaw_rate=math.inf))


def test_acceleration_is_clamped_to_the_model_limits() -> None:
    assert acceleration_toward(2.0, 0.0, PARAMS) == 3.5
    assert acceleration_toward(0.0, 2.0, PARAMS) == -1.5
    assert acceleration_toward(1.1, 1.0, PARAMS) == pytest.approx(1.0)


# -- SET_ATTITUDE_TARGET -----------------------------------------------------------------
def attitude_map(msg: Any, yaw: float = NORTH, v: float = 1.0, wp_speed: float = 2.0) -> Intent:
    return map_attitude_target(msg, Sensed(yaw, v), PARAMS, wp_speed, GAIN)


def test_attitude_target_thrust_scales_to_wp_speed() -> None:
    out = attitude_map(attitude(MASK_ATTITUDE_YAW_RATE_THRUST, 0.5, 0.3), wp_speed=2.0)
    assert out.v_cmd == pytest.approx(1.0)
    assert out.k == pytest.approx(-0.3)  # body yaw rate is clockwise-positive too
    full = attitude_map(attitude(MASK_ATTITUDE_YAW_RATE_THRUST, 1.7), wp_speed=3.0)
    assert full.v_cmd == 3.0  # thrust clamped to 1, as ArduPilot does


def test_attitude_target_reverse_and_throttle_ignored_are_rejected() -> None:
    with pytest.raises(MavlinkError, match="reverse"):
        attitude_map(attitude(MASK_ATTITUDE_YAW_RATE_THRUST, -0.5))
    with pytest.raises(MavlinkError, match="throttle ignored"):
        attitude_map(attitude(MASK_ATTITUDE_YAW_RATE_THRUST | 64, 0.5))
    with pytest.raises(MavlinkError, match="neither"):
        attitude_map(attitude(0b10000111, 0.5))


def test_attitude_target_heading_mode_uses_the_quaternion() -> None:
    out = attitude_map(attitude(0b00000111, 0.5, yaw=0.2), yaw=0.0, v=1.0)
    assert out.kind == "attitude:heading+thrust"
    assert out.yaw_rate_ccw == pytest.approx(-GAIN * 0.2)
    assert quaternion_yaw([math.cos(0.6), 0.0, 0.0, math.sin(0.6)]) == pytest.approx(1.2)


# -- commands out ------------------------------------------------------------------------
def command(k: float, a: float, v_target: float) -> Command:
    return make_command(reason="accepted", k=k, a=a, v_target=v_target)


def test_command_goes_out_as_body_velocity_with_clockwise_yaw_rate() -> None:
    sp = velocity_setpoint(command(0.25, 0.5, 2.0), wp_speed=3.0)
    # 1479: vz used (sent as 0): PX4 drops a BODY_NED velocity with any of vx/vy/vz ignored
    assert sp.coordinate_frame == MAV_FRAME_BODY_NED and sp.type_mask == 1479
    assert (sp.vx, sp.vy) == (2.0, 0.0)
    assert sp.yaw_rate == -0.5  # left turn, ccw 0.5 rad/s = MAVLink -0.5


def test_command_speed_is_capped_at_wp_speed_with_the_checked_curvature() -> None:
    """ArduPilot Rover caps the speed at WP_SPEED but keeps the yaw rate: the gateway
    sends the capped speed and the yaw rate for the checked k at that speed."""
    sp = velocity_setpoint(command(0.25, 0.5, 2.95), wp_speed=2.0)
    assert sp.vx == 2.0 and sp.yaw_rate == -0.5  # k = 0.5 / 2.0 = 0.25


@pytest.mark.parametrize(("k", "a", "v"), [(0.3, 1.0, 1.0), (-0.2, -1.5, 2.0), (0.0, 0.0, 0.5)])
def test_command_round_trips_through_the_mapping(k: float, a: float, v: float) -> None:
    yaw = 2.5  # heading south-east of south
    v_target = v + a * PARAMS.T
    sp = velocity_setpoint(command(k, a, v_target), wp_speed=10.0)
    back = local(
        target(sp.type_mask, sp.vx, sp.vy, frame=sp.coordinate_frame, yaw_rate=sp.yaw_rate),
        yaw=yaw,
        v=v,
    )
    assert back.k == pytest.approx(k, abs=1e-12)
    assert back.a == pytest.approx(a, abs=1e-9)


def test_local_ned_command_frame_is_refused() -> None:
    with pytest.raises(msgspec.ValidationError, match=r"command_frame"):
        msgspec.convert(
            {"controller": "udpin:127.0.0.1:1", "vehicle": "udpout:127.0.0.1:2",
             "command_frame": "local_ned"},
            MavlinkConfig,
        )  # fmt: skip


# -- state in ------------------------------------------------------------------------------
def test_state_from_local_position_is_enu_with_forward_speed() -> None:
    pose, v = state_from_local_position(10.0, 5.0, 0.0, 2.0, EAST)
    assert (pose.east, pose.north) == (5.0, 10.0)
    assert pose.psi == pytest.approx(0.0)  # facing east
    assert v == pytest.approx(2.0)
    _, backwards = state_from_local_position(0.0, 0.0, 0.0, -1.0, EAST)
    assert backwards == 0.0  # clamped


def test_state_from_odometry() -> None:
    q = [math.cos(EAST / 2.0), 0.0, 0.0, math.sin(EAST / 2.0)]
    pose, v = state_from_odometry(1, 12, 1.0, 2.0, q, 1.5, 0.1)
    assert (pose.east, pose.north) == (2.0, 1.0) and pose.psi == pytest.approx(0.0, abs=1e-12)
    assert v == 1.5
    _, v_local = state_from_odometry(1, 1, 0.0, 0.0, q, 0.0, 1.0)
    assert v_local == pytest.approx(1.0)
    with pytest.raises(MavlinkError, match="LOCAL_NED"):
        state_from_odometry(20, 12, 0.0, 0.0, q, 0.0, 0.0)


# -- routing -------------------------------------------------------------------------------
POLICY = RoutePolicy(
    controller_system_ids=(),
    vehicle_system_id=1,
    allowed_custom_modes=(4, 15, 6 << 16),
    vehicle_custom_mode=15,  # the vehicle's HEARTBEAT says GUIDED
)


@pytest.mark.parametrize(
    ("facts", "verdict"),
    [
        (MessageFacts("HEARTBEAT", 245), Verdict.RELAY),
        (MessageFacts("COMMAND_LONG", 245, 1, 400, (1.0, 0.0)), Verdict.RELAY),  # arm
        (MessageFacts("COMMAND_LONG", 245, 1, 176, (1.0, 15.0)), Verdict.RELAY),  # GUIDED
        (MessageFacts("COMMAND_LONG", 245, 1, 176, (1.0, 10.0)), Verdict.BLOCK),  # AUTO
        (MessageFacts("COMMAND_LONG", 245, 1, 183, (1.0, 1900.0)), Verdict.BLOCK),  # SET_SERVO
        (MessageFacts("COMMAND_LONG", 245, 1, 187, (0.5,)), Verdict.BLOCK),  # SET_ACTUATOR
        (MessageFacts("COMMAND_INT", 245, 1, 192), Verdict.BLOCK),  # DO_REPOSITION
        (MessageFacts("COMMAND_LONG", 245, 1, 20), Verdict.BLOCK),  # RTL
        (MessageFacts("COMMAND_LONG", 245, 1, 31000), Verdict.BLOCK),  # unknown command
        (MessageFacts("SET_MODE", 245, 1, custom_mode=15), Verdict.RELAY),
        (MessageFacts("SET_MODE", 245, 1, custom_mode=0), Verdict.BLOCK),  # MANUAL
        (MessageFacts("MANUAL_CONTROL", 245, 1), Verdict.BLOCK),
        (MessageFacts("RC_CHANNELS_OVERRIDE", 245, 1), Verdict.BLOCK),
        (MessageFacts("SET_ACTUATOR_CONTROL_TARGET", 245, 1), Verdict.BLOCK),
        (MessageFacts("PARAM_SET", 245, 1), Verdict.BLOCK),
        (MessageFacts("MISSION_ITEM_INT", 245, 1), Verdict.BLOCK),
        (MessageFacts("GPS_INPUT", 245, 0), Verdict.BLOCK),
        (MessageFacts("SET_POSITION_TARGET_LOCAL_NED", 245, 1), Verdict.SETPOINT),
        (MessageFacts("SET_POSITION_TARGET_LOCAL_NED", 245, 0), Verdict.SETPOINT),
        (MessageFacts("SET_POSITION_TARGET_GLOBAL_INT", 245, 1), Verdict.SETPOINT),
        (MessageFacts("SET_ATTITUDE_TARGET", 245, 1), Verdict.SETPOINT),
        (MessageFacts("SET_POSITION_TARGET_LOCAL_NED", 245, 2), Verdict.FILTER),  # not ours
        (MessageFacts("MANUAL_CONTROL", 245, 2), Verdict.FILTER),
        (MessageFacts("PARAM_REQUEST_LIST", 245, 2), Verdict.RELAY),
        (MessageFacts("BAD_DATA", 245), Verdict.FILTER),
        (MessageFacts("GIMBAL_DEVICE_SET_ATTITUDE", 245, 1), Verdict.FILTER),  # unknown
    ],
)
def test_routing_verdicts(facts: MessageFacts, verdict: Verdict) -> None:
    assert route_controller_message(facts, POLICY).verdict is verdict


@pytest.mark.parametrize(
    ("facts", "policy_changes", "verdict"),
    [
        # Arming in AUTO starts the mission (Rover mode_auto): only in an allowed mode.
        (
            MessageFacts("COMMAND_LONG", 245, 1, 400, (1.0, 0.0)),
            {"vehicle_custom_mode": 10},
            Verdict.BLOCK,
        ),
        (
            MessageFacts("COMMAND_LONG", 245, 1, 400, (1.0, 21196.0)),
            {"vehicle_custom_mode": 10},
            Verdict.BLOCK,
        ),
        (
            MessageFacts("COMMAND_LONG", 245, 1, 400, (1.0, 0.0)),
            {"vehicle_custom_mode": None},
            Verdict.BLOCK,
        ),
        (
            MessageFacts("COMMAND_LONG", 245, 1, 400, (0.0, 0.0)),
            {"vehicle_custom_mode": 10},
            Verdict.RELAY,
        ),
        # A mode change before the HEARTBEAT says ArduPilot or PX4: (1, 4, 4) is HOLD on
        # ArduPilot but AUTO.MISSION on PX4.
        (
            MessageFacts("COMMAND_LONG", 245, 1, 176, (1.0, 4.0, 4.0)),
            {"autopilot_known": False},
            Verdict.BLOCK,
        ),
        (
            MessageFacts("SET_MODE", 245, 1, custom_mode=4),
            {"autopilot_known": False},
            Verdict.BLOCK,
        ),
        # Flight termination: to terminate only, never to lift one.
        (MessageFacts("COMMAND_LONG", 245, 1, 185, (1.0,)), {}, Verdict.RELAY),
        (MessageFacts("COMMAND_LONG", 245, 1, 185, (0.0,)), {}, Verdict.BLOCK),
        # The state streams' rates are not the controller's to change; the clock neither.
        (MessageFacts("COMMAND_LONG", 245, 1, 511, (32.0, -1.0)), {}, Verdict.FILTER),
        (MessageFacts("COMMAND_LONG", 245, 1, 511, (30.0, 1e6)), {}, Verdict.FILTER),
        (MessageFacts("COMMAND_LONG", 245, 1, 511, (74.0, 1e5)), {}, Verdict.RELAY),  # VFR_HUD
        (MessageFacts("REQUEST_DATA_STREAM", 245, 1), {}, Verdict.FILTER),
        (MessageFacts("SYSTEM_TIME", 245), {}, Verdict.FILTER),
    ],
)
def test_routing_found_in_review(
    facts: MessageFacts, policy_changes: dict[str, object], verdict: Verdict
) -> None:
    policy = POLICY._replace(**policy_changes)  # type: ignore[arg-type]
    assert route_controller_message(facts, policy).verdict is verdict


def test_routing_allowlist_of_controllers_and_relay_extra() -> None:
    policy = POLICY._replace(controller_system_ids=(245,), relay_extra=("NAMED_VALUE_FLOAT",))
    route = route_controller_message(MessageFacts("SET_ATTITUDE_TARGET", 77, 1), policy)
    assert route == (Verdict.FILTER, "system id 77 not allowed")
    relayed = route_controller_message(MessageFacts("NAMED_VALUE_FLOAT", 245), policy)
    assert relayed.verdict is Verdict.RELAY


# -- config ----------------------------------------------------------------------------------
def test_config_errors_name_the_field_and_value() -> None:
    with pytest.raises(
        ValueError, match=r"`vehicle` must be a pymavlink connection string.*'bogus'"
    ):
        MavlinkConfig(controller="udpin:127.0.0.1:14540", vehicle="bogus")
    # Signing keys are named by file; the files themselves are read by the bridge.
    keyed = MavlinkConfig(
        controller="udpin:127.0.0.1:1", vehicle="/dev/ttyACM0", vehicle_signing_key_file="/etc/key"
    )
    assert keyed.vehicle_signing_key_file == "/etc/key"
    config = MavlinkConfig(controller="udpin:127.0.0.1:14540", vehicle="udpout:127.0.0.1:14557")
    assert config.wp_speed == 2.0 and config.command_frame == "body_ned"
