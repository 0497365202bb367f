"""MAVLink <-> model mapping: pure functions, no I/O (the bridge and the emulator use them).

Frames and signs (monitor/frames.py): MAVLink's local frame is NED, its yaw is clockwise
from north and its yaw rates are clockwise-positive (z down); the model's heading psi is
counter-clockwise from east and k > 0 turns left, psi_dot = k v (docs/model.md "Plant"). So
psi_dot = -r for a MAVLink yaw rate r, and a clockwise (right) turn is k < 0.

Setpoints (controller -> gateway), each mapped to the model's (k, a)
----------------------------------------------------------------------
With ``yaw`` the sensed NED heading, ``v`` the gateway's latest sensed forward speed,
``A``, ``B``, ``T`` the model's constants:

| message / type_mask                | v_cmd (m/s)                     | psi_dot (rad/s, ccw)     |
|------------------------------------|---------------------------------|--------------------------|
| SET_POSITION_TARGET_LOCAL_NED,     | forward component of (vx, vy):  | -yaw_rate                |
| velocity + yaw rate (1511; 1479    | local frames (1, 7): vx cos yaw |                          |
| with vz used, MAVSDK body)         | + vy sin yaw; body frames (8,   |                          |
|                                    | 9): vx                          |                          |
| ... velocity only (3559, 4039)     | \\|(vx, vy)\\|                    | -heading_gain * e, e =   |
|                                    |                                 | wrap(bearing(vx,vy)-yaw) |
|                                    |                                 | (body frames: bearing is |
|                                    |                                 | relative to the heading),|
|                                    |                                 | at most v_cmd / eps      |
| ... velocity + yaw (2535)          | forward component, as 1511      | -heading_gain * e, e =   |
|                                    |                                 | wrap(yaw_target - yaw)   |
| SET_ATTITUDE_TARGET, yaw rate +    | wp_speed * clamp(thrust, -1, 1) | -body_yaw_rate           |
| thrust (163; ArduPilot Rover)      |                                 |                          |
| ... attitude + thrust (yaw rate    | wp_speed * clamp(thrust, -1, 1) | -heading_gain * e, e =   |
| ignored)                           |                                 | wrap(yaw(q) - yaw)       |

then ``k = psi_dot / v_cmd`` (k = 0 when v_cmd = 0 and psi_dot = 0) and
``a = clamp((v_cmd - v) / T, -B, A)``: the model's robot holds the curvature k through
the cycle while its speed ramps from v towards v_cmd, reaching it after T unless clamped.
(A vehicle that holds the yaw rate instead turns tighter than k while it accelerates;
that mismatch is the plant monitor's to catch.) e is wrapped to (-pi, pi].

Rejected (reported to the gateway as malformed, which answers with the fallback):
- v_cmd < 0 (reverse: thrust < 0, a negative forward component, a bearing more than
  90 degrees off the heading): the model's v is never negative;
- psi_dot != 0 at v_cmd = 0 (turning in place: not an arc);
- position targets (x or y used: ArduPilot never times them out), acceleration or
  force targets (ax or ay used; z, vz, az and the force flag alone mean nothing to a
  ground vehicle and are ignored, as ArduPilot Rover does), yaw and yaw rate both used, vx / vy partly ignored, no velocity at all
  (heading-only or yaw-rate-only: turning in place), frames other than LOCAL_NED (1),
  LOCAL_OFFSET_NED (7), BODY_NED (8), BODY_OFFSET_NED (9), non-finite fields, a
  SET_ATTITUDE_TARGET with the throttle ignored;
- SET_POSITION_TARGET_GLOBAL_INT: always (position or global-frame targets);
- no sensed state yet (heading and speed are needed to map).
vz is ignored (a ground vehicle has no vertical control), as ArduPilot does.

Commands (gateway -> vehicle)
-----------------------------
Every command (accepted or fallback) goes out as SET_POSITION_TARGET_LOCAL_NED in
MAV_FRAME_BODY_NED with type mask 1479 (velocity with vz = 0, and yaw rate), re-sent
while it is in force (``actuation_setpoint``): speed = the command's profile
v(t) = max(0, v_basis + a (t - decided)) a short lead ahead, at most ``wp_speed``, and
yaw rate ``r = -k v_sensed`` (clockwise-positive, v_sensed the speed just read), so the
curvature driven is the checked k at whatever speed the vehicle has. Why these choices: ArduPilot Rover caps the speed at its WP_SPEED but keeps the yaw rate
(a faster command would be driven at a tighter curvature), and takes the direction of
travel from the sign of vx in every frame (a velocity "along the heading" in LOCAL_NED
reads as reverse when heading south); PX4 drops a BODY_NED velocity if any of the vx /
vy / vz ignore bits is set (1511 sets vz's), so vz is sent, as 0, as MAVSDK does. Mapping
that message back gives exactly the checked (k, a) whenever a was not clamped and the
speed not capped: what reaches the vehicle is what was checked, so accepted setpoints are
always re-encoded, never forwarded as received. PX4's differential-rover offboard
velocity mode steers by the velocity's bearing and does not read the yaw rate: on PX4 the
checked curvature is not what the vehicle drives (see the README).

State (vehicle -> gateway)
--------------------------
LOCAL_POSITION_NED (x north, y east, vx, vy) with ATTITUDE.yaw, or ODOMETRY (position in
LOCAL_NED, quaternion, velocity in the body frame or in LOCAL_NED): pose in local ENU via
``ned_to_enu_pose``; v = the velocity projected on the heading, clamped to >= 0.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Collection, Sequence
from typing import NamedTuple, Protocol

from roverguard.monitor.frames import (
    Pose,
    ned_to_enu_pose,
    wrap_pi,
    yaw_rate_ccw_to_ned,
    yaw_rate_from_curvature,
    yaw_rate_ned_to_ccw,
)
from roverguard.schemas.messages import Command
from roverguard.schemas.model import ModelParams


class MavlinkError(Exception):
    """The MAVLink bridge's one error: an unmappable message or a bad configuration.
    The message says what was expected, what was got and where."""


# -- MAVLink constants (common.xml), named as there ----------------------------------
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
LOCAL_FRAMES = frozenset({MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED})
BODY_FRAMES = frozenset({MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED})
MAV_FRAME_BODY_FRD = 12

# POSITION_TARGET_TYPEMASK: a set bit means "ignore this field".
PT_X, PT_Y, PT_Z = 1, 2, 4
PT_VX, PT_VY, PT_VZ = 8, 16, 32
PT_AX, PT_AY, PT_AZ = 64, 128, 256
PT_FORCE_SET = 512
PT_YAW, PT_YAW_RATE = 1024, 2048
PT_POSITION = PT_X | PT_Y | PT_Z
PT_ACCELERATION = PT_AX | PT_AY | PT_AZ
# What a ground vehicle reads of a mask (ArduPilot Rover, Rover/defines.h): x|y, vx|vy,
# ax|ay. z, vz, az and the force flag (which only changes what the acceleration fields
# mean) are ignored, whatever their bits: MAVProxy's `velocity` sends 4039 (force set),
# MAVSDK 1479 (vz used), ArduPilot's own examples 3559.
PT_HORIZONTAL_POSITION = PT_X | PT_Y
PT_HORIZONTAL_ACCELERATION = PT_AX | PT_AY
MASK_VELOCITY = 3559  # ArduPilot Rover "Use Velocity"
MASK_VELOCITY_YAW = 2535  # "Use Vel+Yaw"
MASK_VELOCITY_YAW_RATE = 1511  # "Use Vel+Yaw Rate" (vz ignored)
MASK_COMMAND = MASK_VELOCITY_YAW_RATE & ~PT_VZ  # 1479: what the gateway sends (vz = 0)

# ATTITUDE_TARGET_TYPEMASK
AT_ROLL_RATE, AT_PITCH_RATE, AT_YAW_RATE = 1, 2, 4
AT_THRUST_BODY = 32
AT_THROTTLE = 64
AT_ATTITUDE = 128
MASK_ATTITUDE_YAW_RATE_THRUST = 163  # ArduPilot Rover: yaw rate + thrust


class Sensed(NamedTuple):
    """What the mapping needs of the vehicle: NED heading (rad, clockwise from north)
    and forward speed (m/s, >= 0)."""

    yaw: float
    v: float


class Intent(NamedTuple):
    """A setpoint in the model's terms: the commanded forward speed (m/s), turn rate
    psi_dot (rad/s, ccw), curvature k (1/m, > 0 left) and acceleration a (m/s^2)."""

    kind: str
    v_cmd: float
    yaw_rate_ccw: float
    k: float
    a: float


class VelocitySetpoint(NamedTuple):
    """The fields of the SET_POSITION_TARGET_LOCAL_NED the gateway sends."""

    coordinate_frame: int
    type_mask: int
    vx: float
    vy: float
    yaw_rate: float  # MAVLink, clockwise-positive, rad/s


class PositionTargetLocalNed(Protocol):
    """The fields of SET_POSITION_TARGET_LOCAL_NED the mapping reads (pymavlink's
    message objects have them)."""

    coordinate_frame: int
    type_mask: int
    vx: float
    vy: float
    yaw: float
    yaw_rate: float


class AttitudeTarget(Protocol):
    """The fields of SET_ATTITUDE_TARGET the mapping reads."""

    type_mask: int
    q: Sequence[float]
    body_yaw_rate: float
    thrust: float


def _finite(where: str, **values: float) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise MavlinkError(f"{where}: `{name}` must be finite, got {value!r}")


def acceleration_toward(v_cmd: float, v: float, params: ModelParams) -> float:
    """a = clamp((v_cmd - v) / T, -B, A): the model's acceleration that reaches the
    commanded speed at the end of the cycle, within the vehicle's limits."""
    return min(params.A, max(-params.B, (v_cmd - v) / params.T))


def intent(
    kind: str, v_cmd: float, yaw_rate_ccw: float, sensed: Sensed, params: ModelParams
) -> Intent:
    """(v_cmd, psi_dot) as the model's (k, a); rejects reverse and turning in place."""
    if v_cmd < 0.0:
        raise MavlinkError(
            f"{kind}: reverse (commanded forward speed {v_cmd:.3g} m/s) is not "
            "representable: the model's v is never negative"
        )
    if v_cmd == 0.0:
        if yaw_rate_ccw != 0.0:
            raise MavlinkError(
                f"{kind}: turning in place (yaw rate {yaw_rate_ccw:.3g} rad/s at speed 0) "
                "is not representable: not an arc"
            )
        k = 0.0
    else:
        k = yaw_rate_ccw / v_cmd
    a = acceleration_toward(v_cmd, sensed.v, params)
    if not (math.isfinite(k) and math.isfinite(a)):
        raise MavlinkError(f"{kind}: (k, a) = ({k!r}, {a!r}) is not finite")
    return Intent(kind, v_cmd, yaw_rate_ccw, k, a)


def body_velocity(frame: int, vx: float, vy: float, yaw: float) -> tuple[float, float]:
    """The horizontal velocity (forward, right) in m/s of a setpoint in ``frame``:
    local frames are rotated by the NED heading yaw, body frames are already so."""
    if frame in BODY_FRAMES:
        return (vx, vy)
    if frame in LOCAL_FRAMES:
        c, s = math.cos(yaw), math.sin(yaw)
        return (vx * c + vy * s, -vx * s + vy * c)
    raise MavlinkError(
        f"SET_POSITION_TARGET_LOCAL_NED: coordinate_frame must be one of 1, 7, 8, 9 "
        f"(LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED), got {frame}"
    )


def heading_turn_rate(error_cw: float, gain: float, kind: str) -> float:
    """psi_dot (ccw) that steers toward a heading ``error_cw`` (rad, clockwise-positive)
    away: -gain * error. More than 90 degrees away is a U-turn or reverse: rejected."""
    error = wrap_pi(error_cw)
    if abs(error) > math.pi / 2.0:
        raise MavlinkError(
            f"{kind}: target heading {math.degrees(error):.1f} deg off the vehicle's "
            "heading (more than 90): reverse or a U-turn is not representable"
        )
    return yaw_rate_ned_to_ccw(gain * error)


def map_position_target_local_ned(
    msg: PositionTargetLocalNed, sensed: Sensed, params: ModelParams, heading_gain: float
) -> Intent:
    """SET_POSITION_TARGET_LOCAL_NED as (k, a) (module docstring table); MavlinkError
    for anything the model cannot represent."""
    mask = int(msg.type_mask)
    where = f"SET_POSITION_TARGET_LOCAL_NED type_mask {mask}"
    # (1) position targets win on ArduPilot and never time out there: never ours.
    # A ground vehicle reads x and y only (z, vz, az and the force flag: ignored).
    if mask & PT_HORIZONTAL_POSITION != PT_HORIZONTAL_POSITION:
        raise MavlinkError(f"{where}: position targets are not accepted (x or y used)")
    # (2) acceleration and force targets: ArduPilot ignores the message, we reject it.
    if mask & PT_HORIZONTAL_ACCELERATION != PT_HORIZONTAL_ACCELERATION:
        raise MavlinkError(f"{where}: acceleration/force targets are not accepted")
    # (3) a velocity, whole: heading-only and yaw-rate-only targets turn in place.
    ignored_velocity = mask & (PT_VX | PT_VY)
    if ignored_velocity == PT_VX | PT_VY:
        raise MavlinkError(f"{where}: no velocity (turning in place is not an arc)")
    if ignored_velocity:
        raise MavlinkError(f"{where}: vx and vy must both be used")
    # (4) a heading target and a turn rate at once: ArduPilot ignores the message.
    yaw_used = not mask & PT_YAW
    rate_used = not mask & PT_YAW_RATE
    if yaw_used and rate_used:
        raise MavlinkError(f"{where}: yaw and yaw rate both used (ambiguous)")
    # (5) the frame decides how (vx, vy) meets the heading.
    frame = int(msg.coordinate_frame)
    vx, vy = float(msg.vx), float(msg.vy)
    if not (math.isfinite(vx) and math.isfinite(vy)):  # the message (and its error) only
        _finite(where, vx=vx, vy=vy)
    forward, right = body_velocity(frame, vx, vy, sensed.yaw)
    if rate_used:
        yaw_rate = float(msg.yaw_rate)
        if not math.isfinite(yaw_rate):
            _finite(where, yaw_rate=yaw_rate)
        return intent("velocity+yaw_rate", forward, yaw_rate_ned_to_ccw(yaw_rate), sensed, params)
    if yaw_used:
        target = float(msg.yaw)
        _finite(where, yaw=target)
        error = target if frame in BODY_FRAMES else target - sensed.yaw
        return intent(
            "velocity+yaw", forward, heading_turn_rate(error, heading_gain, where), sensed, params
        )
    speed = math.hypot(forward, right)
    if speed == 0.0:
        return intent("velocity", 0.0, 0.0, sensed, params)
    bearing = math.atan2(right, forward)  # clockwise from the heading
    rate = heading_turn_rate(bearing, heading_gain, where)
    return intent("velocity", speed, within_model_turn(rate, speed, params), sensed, params)


def within_model_turn(yaw_rate_ccw: float, speed: float, params: ModelParams) -> float:
    """A velocity-only target's turn toward its bearing, as a speed target within the
    model: the turn rate ``heading_gain`` x error would give, capped so that the
    curvature is at most the model's 1 / eps (docs/model.md, Ann: |k| eps <= 1). A
    ground station's "go that way at this speed" is then the tightest arc the model
    admits toward that way (which the monitor then checks like any other), not a
    curvature no check would accept (a 90 degree error at 1 m/s would ask k = pi)."""
    cap = speed / params.eps
    return max(-cap, min(cap, yaw_rate_ccw))


def quaternion_yaw(q: Sequence[float]) -> float:
    """The yaw (rad, clockwise from north, in (-pi, pi]) of a MAVLink quaternion
    (w, x, y, z) from LOCAL_NED to the body frame."""
    w, x, y, z = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def map_attitude_target(
    msg: AttitudeTarget,
    sensed: Sensed,
    params: ModelParams,
    wp_speed: float,
    heading_gain: float,
) -> Intent:
    """SET_ATTITUDE_TARGET as ArduPilot Rover reads it: thrust +-1 is +-wp_speed (m/s),
    body yaw rate (or the quaternion's heading when the yaw rate is ignored)."""
    mask = int(msg.type_mask)
    where = f"SET_ATTITUDE_TARGET type_mask {mask}"
    if mask & AT_THROTTLE:
        raise MavlinkError(f"{where}: throttle ignored (ArduPilot Rover needs thrust)")
    thrust = float(msg.thrust)
    _finite(where, thrust=thrust)
    v_cmd = wp_speed * min(1.0, max(-1.0, thrust))
    if not mask & AT_YAW_RATE:
        rate = float(msg.body_yaw_rate)
        _finite(where, body_yaw_rate=rate)
        return intent("attitude:yaw_rate+thrust", v_cmd, yaw_rate_ned_to_ccw(rate), sensed, params)
    if mask & AT_ATTITUDE:
        raise MavlinkError(f"{where}: neither yaw rate nor attitude used")
    q = [float(c) for c in msg.q]
    _finite(where, **{f"q[{i}]": c for i, c in enumerate(q)})
    error = quaternion_yaw(q) - sensed.yaw
    return intent(
        "attitude:heading+thrust",
        v_cmd,
        heading_turn_rate(error, heading_gain, where),
        sensed,
        params,
    )


def velocity_setpoint(command: Command, wp_speed: float) -> VelocitySetpoint:
    """The SET_POSITION_TARGET_LOCAL_NED (BODY_NED, mask 1479) of ``command`` at the end
    of its cycle: forward speed min(v_target, wp_speed), yaw rate -k times that speed.
    What the bridge sends is ``actuation_setpoint`` (the profile now, the yaw rate at
    the sensed speed); this one is the command's end point, for reference."""
    speed = min(command.v_target, wp_speed)
    rate_cw = yaw_rate_ccw_to_ned(yaw_rate_from_curvature(command.k, speed))
    return VelocitySetpoint(MAV_FRAME_BODY_NED, MASK_COMMAND, speed, 0.0, rate_cw)


# -- the command in force, as the actuator executes it now ----------------------------
STOP_SETPOINT = VelocitySetpoint(MAV_FRAME_BODY_NED, MASK_COMMAND, 0.0, 0.0, 0.0)
"""What the bridge sends once the command in force has expired: speed 0, yaw rate 0."""
PROFILE_TOLERANCE = 1e-9
"""Relative slack when telling a command that carries its profile from one that does
not (v_target = max(0, v_basis + a T) up to rounding)."""


def profile_basis(command: Command, period_s: float) -> float:
    """The speed the command's profile starts from at ``decided_ns`` (the execution
    contract, Command.v_basis). A command whose ``v_target`` lies above its profile's
    end, max(0, v_basis + a T), comes from an engine that predates the contract
    (v_basis left at 0): its profile is the one through v_target at decided + T,
    v_target - a T, which is the sample speed that engine started from."""
    end = max(0.0, command.v_basis + command.a * period_s)
    if command.v_target > end + PROFILE_TOLERANCE * max(1.0, command.v_target):
        return max(0.0, command.v_target - command.a * period_s)
    return command.v_basis


def profile_speed(command: Command, t_ns: int, period_s: float) -> float:
    """The command's speed profile at monotonic time ``t_ns``: v(t) = max(0, v_basis +
    a (t - decided_ns)) (Command's execution contract; docs/model.md "Plant": v' = a,
    v >= 0). Before ``decided_ns`` it is v_basis."""
    elapsed = max(0, t_ns - command.decided_ns) / 1e9
    return max(0.0, profile_basis(command, period_s) + command.a * elapsed)


def actuation_setpoint(
    command: Command,
    now_ns: int,
    *,
    lead_ns: int,
    period_s: float,
    v_sensed: float | None,
    wp_speed: float,
    v_sensed_at_ns: int | None = None,
) -> VelocitySetpoint:
    """The velocity setpoint that makes a speed-target actuator (ArduPilot GUIDED)
    execute ``command`` from ``now_ns`` on: forward speed = the profile v(now + lead),
    never above ``wp_speed``; yaw rate -k v_sensed (clockwise-positive; with
    ``v_sensed_at_ns``, the reading's measurement time, v_sensed carried to now at the
    command's a), so that the
    curvature driven is k at whatever speed the vehicle has (docs/model.md "Plant": yaw rate
    = k v; near v = 0 the turn rate is near 0, no turning in place). ``v_sensed`` is
    the speed just read from the vehicle; None (nothing read yet): the profile speed.

    The lead: the setpoint holds until the next one (the next state read, at most T/2
    later), while the profile keeps changing at a; sending v(now + lead) with lead =
    half that gap centres the error: the speed target differs from v(t) by at most
    |a| max(lead, gap - lead), which is |a| gap / 2 (3.5 m/s^2 x 10 ms = 3.5 cm/s at
    50 Hz states, about 3.5 mm of distance over a 0.1 s cycle)."""
    speed, rate_cw = actuation_target(
        command, now_ns, lead_ns, period_s, v_sensed, wp_speed, v_sensed_at_ns
    )
    return VelocitySetpoint(MAV_FRAME_BODY_NED, MASK_COMMAND, speed, 0.0, rate_cw)


def actuation_target(
    command: Command,
    now_ns: int,
    lead_ns: int,
    period_s: float,
    v_sensed: float | None,
    wp_speed: float,
    v_sensed_at_ns: int | None,
) -> tuple[float, float]:
    """``actuation_setpoint``'s (forward speed, clockwise yaw rate), the rest of it
    being constant (BODY_NED, mask 1479, vy = 0): what the bridge sends in every frame,
    without building the setpoint. The profile and the frame conversion are the named
    functions' (``profile_speed``, ``yaw_rate_from_curvature``, ``yaw_rate_ccw_to_ned``)."""
    speed = profile_speed(command, now_ns + lead_ns, period_s)
    if wp_speed < speed:
        speed = wp_speed
    if v_sensed is None:
        turn_speed = speed
    elif v_sensed_at_ns is None:
        turn_speed = v_sensed if v_sensed > 0.0 else 0.0
    else:
        # The reading carried to now along the command in force (docs/model.md, Plant:
        # v' = a, v >= 0, never above the cap): its yaw rate then lags the speed only by
        # what the engine's drift bound allows for (engine.yaw_rate_speed_errors), not by
        # the acceleration times the reading's age.
        age = now_ns - v_sensed_at_ns
        turn_speed = v_sensed + command.a * ((age if age > 0 else 0) / 1e9)
        turn_speed = turn_speed if turn_speed > 0.0 else 0.0
        ceiling = wp_speed if wp_speed > v_sensed else v_sensed
        if ceiling < turn_speed:
            turn_speed = ceiling
    rate_cw = yaw_rate_ccw_to_ned(yaw_rate_from_curvature(command.k, turn_speed))
    return speed, (rate_cw if rate_cw != 0.0 else 0.0)  # never -0.0 on the wire


# -- vehicle time -------------------------------------------------------------------
BOOT_MS_WRAP = 2**32
"""time_boot_ms is a uint32 of milliseconds: it wraps after 49.7 days."""


def boot_ms_difference(later: int, earlier: int) -> int:
    """``later - earlier`` in ms for two time_boot_ms values, across the uint32 wrap
    (the signed difference of smallest magnitude)."""
    return (later - earlier + BOOT_MS_WRAP // 2) % BOOT_MS_WRAP - BOOT_MS_WRAP // 2


class ClockEstimate(NamedTuple):
    """The vehicle's clock on the gateway's monotonic clock, from one TIMESYNC round
    trip: vehicle_ns = gateway_mono_ns + offset_ns, within +-half_width_ns at
    ``measured_mono_ns`` (growing by the drift bound after it)."""

    offset_ns: int
    half_width_ns: int
    measured_mono_ns: int
    round_trip_ns: int


class VehicleClock:
    """Maps the vehicle's time (time_boot_ms, time_usec; ns since its boot) to the
    gateway's monotonic clock with TIMESYNC (MAVLink common.xml TIMESYNC: a request
    has tc1 = 0 and ts1 = the sender's time; the answer echoes ts1 and puts the
    answerer's time in tc1; ArduPilot's tc1 is its boot time in us x 1000 when the
    request arrived, PX4's likewise). Pure: every time is passed in.

    The vehicle read its clock somewhere between our send (t0) and our receipt (t1):
    offset = tc1 - (t0 + t1) / 2, with an error of at most (t1 - t0) / 2 plus tc1's
    resolution. The kept estimate is the one whose error bound is smallest now, its
    bound growing by ``drift_ppm`` of the time since it was measured (the two crystals
    drift apart). An answer inconsistent with the kept estimate beyond both bounds means
    the vehicle's clock jumped (a reboot): the new answer replaces it."""

    def __init__(
        self,
        *,
        tc1_resolution_ns: int = 1_000,
        drift_ppm: float = 200.0,
        request_timeout_ns: int = 1_000_000_000,
        max_outstanding: int = 16,
    ) -> None:
        self.tc1_resolution_ns = tc1_resolution_ns
        self.drift_ppm = drift_ppm
        self.request_timeout_ns = request_timeout_ns
        self.max_outstanding = max_outstanding
        self.estimate: ClockEstimate | None = None
        self.answers = 0
        self.jumps = 0
        self._outstanding: dict[int, int] = {}  # ts1 -> our send time (mono ns)

    def request(self, now_mono_ns: int) -> int:
        """The ts1 of a new request sent at ``now_mono_ns`` (unique, remembered)."""
        ts1 = now_mono_ns
        while ts1 in self._outstanding or ts1 <= 0:
            ts1 += 1
        stale = [
            k for k, t0 in self._outstanding.items() if now_mono_ns - t0 > self.request_timeout_ns
        ]
        for key in stale:
            del self._outstanding[key]
        while len(self._outstanding) >= self.max_outstanding:
            del self._outstanding[min(self._outstanding)]
        self._outstanding[ts1] = now_mono_ns
        return ts1

    def is_ours(self, ts1: int) -> bool:
        """Whether ``ts1`` answers one of our outstanding requests."""
        return ts1 in self._outstanding

    def error_ns(self, estimate: ClockEstimate, now_mono_ns: int) -> int:
        """The estimate's error bound at ``now_mono_ns`` (its half width plus drift)."""
        since = max(0, now_mono_ns - estimate.measured_mono_ns)
        return estimate.half_width_ns + math.ceil(since * self.drift_ppm * 1e-6)

    def answer(self, tc1: int, ts1: int, now_mono_ns: int) -> bool:
        """An answer (tc1 != 0) received at ``now_mono_ns``; False if not ours."""
        t0 = self._outstanding.pop(ts1, None)
        if t0 is None or tc1 <= 0 or now_mono_ns < t0:
            return False
        self.answers += 1
        round_trip = now_mono_ns - t0
        new = ClockEstimate(
            offset_ns=tc1 - (t0 + round_trip // 2),
            half_width_ns=(round_trip + 1) // 2 + self.tc1_resolution_ns,
            measured_mono_ns=now_mono_ns,
            round_trip_ns=round_trip,
        )
        kept = self.estimate
        if kept is None:
            self.estimate = new
            return True
        kept_error = self.error_ns(kept, now_mono_ns)
        if abs(new.offset_ns - kept.offset_ns) > kept_error + new.half_width_ns:
            self.jumps += 1  # the clocks cannot both be right: the vehicle's jumped
            self.estimate = new
        elif new.half_width_ns <= kept_error:
            self.estimate = new
        return True

    def reset(self) -> None:
        """Forget the estimate (a stamp proved it wrong); the next answer sets it."""
        self.estimate = None

    def to_mono(self, vehicle_ns: int, now_mono_ns: int) -> tuple[int, int] | None:
        """(gateway monotonic ns, error bound ns) of the vehicle time ``vehicle_ns``, or
        None without an estimate."""
        estimate = self.estimate
        if estimate is None:
            return None
        return (vehicle_ns - estimate.offset_ns, self.error_ns(estimate, now_mono_ns))

    def vehicle_now_ns(self, now_mono_ns: int) -> int | None:
        """The vehicle's clock now, by the estimate (None without one)."""
        estimate = self.estimate
        return None if estimate is None else now_mono_ns + estimate.offset_ns

    def boot_ms_to_vehicle_ns(self, boot_ms: int, now_mono_ns: int) -> int | None:
        """A time_boot_ms as vehicle ns, unwrapped to the value nearest the vehicle's
        clock now (so the uint32 wrap does not matter); None without an estimate."""
        vehicle_now = self.vehicle_now_ns(now_mono_ns)
        if vehicle_now is None:
            return None
        now_ms = vehicle_now // 1_000_000
        unwrapped = now_ms + boot_ms_difference(boot_ms % BOOT_MS_WRAP, now_ms % BOOT_MS_WRAP)
        return unwrapped * 1_000_000


# -- pairing LOCAL_POSITION_NED with ATTITUDE by their time ---------------------------
class PositionReading(NamedTuple):
    """A LOCAL_POSITION_NED as read: its time_boot_ms, NED position and velocity."""

    boot_ms: int
    north: float
    east: float
    vn: float
    ve: float


class Pairing(NamedTuple):
    """A position with the heading paired to it (``yaw`` None: no ATTITUDE within the
    tolerance, the position is dropped) and the time between them (ms, >= 0)."""

    position: PositionReading
    yaw: float | None
    gap_ms: int


class AttitudePairer:
    """Pairs each LOCAL_POSITION_NED with the ATTITUDE of the same time_boot_ms
    (ArduPilot stamps both with their send time; sent in the same loop they are equal),
    else with the nearest one within ``tolerance_ms`` (the gap is then added to the
    state's stamp uncertainty). Either may arrive first: a position waits until its
    ATTITUDE arrives or a later one shows none of its time will come (ATTITUDEs come in
    time order). At most one position waits; a newer position settles it first."""

    def __init__(self, tolerance_ms: int, keep: int = 16) -> None:
        self.tolerance_ms = tolerance_ms
        self._attitudes: deque[tuple[int, float]] = deque(maxlen=keep)
        self._pending: PositionReading | None = None

    def _nearest(self, position: PositionReading) -> Pairing:
        best: tuple[int, float] | None = None
        for boot_ms, yaw in self._attitudes:
            gap = abs(boot_ms_difference(boot_ms, position.boot_ms))
            if gap <= self.tolerance_ms and (best is None or gap < best[0]):
                best = (gap, yaw)
        if best is None:
            return Pairing(position, None, 0)
        return Pairing(position, best[1], best[0])

    def _exact(self, position: PositionReading) -> float | None:
        for boot_ms, yaw in reversed(self._attitudes):
            if boot_ms == position.boot_ms:
                return yaw
        return None

    def _later_attitude(self, position: PositionReading) -> bool:
        return any(boot_ms_difference(b, position.boot_ms) > 0 for b, _ in self._attitudes)

    def on_attitude(self, boot_ms: int, yaw: float) -> list[Pairing]:
        """An ATTITUDE; the pairing it completes, if any."""
        self._attitudes.append((boot_ms, yaw))
        pending = self._pending
        if pending is None:
            return []
        if boot_ms == pending.boot_ms:
            self._pending = None
            return [Pairing(pending, yaw, 0)]
        if boot_ms_difference(boot_ms, pending.boot_ms) > 0:
            self._pending = None
            return [self._nearest(pending)]
        return []

    def on_position(self, position: PositionReading) -> list[Pairing]:
        """A LOCAL_POSITION_NED; the pairings settled by it (the one waiting, then it)."""
        out: list[Pairing] = []
        if self._pending is not None:
            out.append(self._nearest(self._pending))
            self._pending = None
        yaw = self._exact(position)
        if yaw is not None:
            out.append(Pairing(position, yaw, 0))
        elif self._later_attitude(position):
            out.append(self._nearest(position))
        else:
            self._pending = position
        return out


# -- state --------------------------------------------------------------------------
def forward_speed(vn: float, ve: float, yaw: float) -> float:
    """The NED velocity (vn, ve) projected on the heading yaw, clamped to >= 0 (m/s)."""
    return max(0.0, vn * math.cos(yaw) + ve * math.sin(yaw))


def state_from_local_position(
    north: float, east: float, vn: float, ve: float, yaw: float
) -> tuple[Pose, float]:
    """LOCAL_POSITION_NED (x, y, vx, vy) with ATTITUDE.yaw as (ENU pose, forward speed)."""
    _finite("LOCAL_POSITION_NED/ATTITUDE", x=north, y=east, vx=vn, vy=ve, yaw=yaw)
    return (ned_to_enu_pose(north, east, yaw), forward_speed(vn, ve, yaw))


def state_from_odometry(
    frame_id: int,
    child_frame_id: int,
    north: float,
    east: float,
    q: Sequence[float],
    vx: float,
    vy: float,
) -> tuple[Pose, float]:
    """ODOMETRY as (ENU pose, forward speed). The pose must be in LOCAL_NED; the velocity
    in the body frame (BODY_FRD / BODY_NED: v = vx) or in LOCAL_NED (projected)."""
    where = f"ODOMETRY frame_id {frame_id} child_frame_id {child_frame_id}"
    if frame_id != MAV_FRAME_LOCAL_NED:
        raise MavlinkError(f"{where}: the pose must be in LOCAL_NED (1)")
    _finite(where, x=north, y=east, vx=vx, vy=vy, **{f"q[{i}]": float(c) for i, c in enumerate(q)})
    yaw = quaternion_yaw(q)
    if child_frame_id in (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_NED):
        v = max(0.0, vx)
    elif child_frame_id == MAV_FRAME_LOCAL_NED:
        v = forward_speed(vx, vy, yaw)
    else:
        raise MavlinkError(f"{where}: velocity frame must be BODY_FRD, BODY_NED or LOCAL_NED")
    return (ned_to_enu_pose(north, east, yaw), v)


# -- routing (controller -> vehicle), mavlink-router style ---------------------------
class Verdict(enum.Enum):
    """What happens to a message from the controller."""

    RELAY = "relay"  # harmless: forwarded to the vehicle unchanged
    SETPOINT = "setpoint"  # a setpoint: mapped and checked by the gateway, never forwarded
    BLOCK = "block"  # could move the vehicle unchecked: dropped, reported as malformed
    FILTER = "filter"  # not ours or unknown: dropped and counted


class Route(NamedTuple):
    verdict: Verdict
    reason: str


class MessageFacts(NamedTuple):
    """What routing reads of a message (the bridge extracts it from pymavlink's)."""

    name: str
    src_system: int
    target_system: int | None = None
    command: int | None = None  # COMMAND_LONG / COMMAND_INT
    params: tuple[float, ...] = ()  # param1.. of COMMAND_LONG / COMMAND_INT
    custom_mode: int | None = None  # SET_MODE
    src_component: int | None = None


class RoutePolicy(NamedTuple):
    controller_system_ids: Collection[int]  # empty: any
    vehicle_system_id: int | None
    allowed_custom_modes: Collection[int]
    relay_extra: Collection[str] = ()
    controller_component_ids: Collection[int] = ()  # empty: any
    # The vehicle is PX4: DO_SET_MODE's param2 / param3 are its main / sub mode (custom
    # mode = main << 16 | sub << 24); else (ArduPilot) param2 is the custom mode.
    px4_modes: bool = False
    # Whether the vehicle's HEARTBEAT has said which autopilot it is: until then a mode
    # change cannot be read (PX4 and ArduPilot number their modes differently).
    autopilot_known: bool = True
    # The custom mode the vehicle's latest HEARTBEAT reports (None: not heard yet):
    # arming is relayed only in an allowed mode.
    vehicle_custom_mode: int | None = None


SETPOINT_MESSAGES = frozenset(
    {"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"}
)

# Everything else that can make the vehicle move (or change what moving means) without
# the gateway's check: blocked and reported, so the gateway answers with the fallback.
MOTION_MESSAGES = frozenset(
    {
        # actuators and sticks, directly
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "MANUAL_SETPOINT",
        "SET_ACTUATOR_CONTROL_TARGET",
        "HIL_ACTUATOR_CONTROLS",
        "HIL_CONTROLS",
        "HIL_RC_INPUTS_RAW",
        # modes and missions: AUTO / RTL / guided waypoints drive without setpoints
        "SET_MODE",
        "MISSION_ITEM",
        "MISSION_ITEM_INT",
        "MISSION_COUNT",
        "MISSION_SET_CURRENT",
        "MISSION_CLEAR_ALL",
        "MISSION_WRITE_PARTIAL_LIST",
        "FENCE_POINT",
        "RALLY_POINT",
        "SET_HOME_POSITION",
        "SET_GPS_GLOBAL_ORIGIN",
        "FOLLOW_TARGET",
        "LANDING_TARGET",
        # parameters (WP_SPEED, failsafes, servo functions, gains), files, shells
        "PARAM_SET",
        "PARAM_EXT_SET",
        "PARAM_MAP_RC",
        "FILE_TRANSFER_PROTOCOL",
        "SERIAL_CONTROL",
        "DEVICE_OP_WRITE",
        "SECURE_COMMAND",
        "SETUP_SIGNING",
        # sensor injection: a spoofed estimate moves the vehicle as surely as a setpoint
        "HIL_STATE",
        "HIL_STATE_QUATERNION",
        "HIL_SENSOR",
        "HIL_GPS",
        "HIL_OPTICAL_FLOW",
        "GPS_INPUT",
        "GPS_INJECT_DATA",
        "GPS_RTCM_DATA",
        "VISION_POSITION_ESTIMATE",
        "VISION_SPEED_ESTIMATE",
        "GLOBAL_VISION_POSITION_ESTIMATE",
        "VICON_POSITION_ESTIMATE",
        "ATT_POS_MOCAP",
        "ODOMETRY",
        "DISTANCE_SENSOR",
        "OBSTACLE_DISTANCE",
    }
)

# Harmless controller -> vehicle messages (requests, time, liveness): relayed.
RELAY_MESSAGES = frozenset(
    {
        "HEARTBEAT",
        "PING",
        "TIMESYNC",
        "PARAM_REQUEST_READ",
        "PARAM_REQUEST_LIST",
        "PARAM_EXT_REQUEST_READ",
        "PARAM_EXT_REQUEST_LIST",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST",
        "MISSION_REQUEST_INT",
        "MISSION_ACK",
        "LOG_REQUEST_LIST",
        "LOG_REQUEST_DATA",
        "LOG_REQUEST_END",
        "AUTOPILOT_VERSION_REQUEST",
        "COMMAND_ACK",
        "COMMAND_CANCEL",
        "STATUSTEXT",
        "RADIO_STATUS",
    }
)

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_FLIGHTTERMINATION = 185
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
# The messages the gateway's state is made of (and the vehicle's liveness): a controller
# that slowed or stopped them would leave the gateway braking on a stale state.
STATE_STREAM_IDS = frozenset({0, 30, 32, 331})  # HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED, ODOMETRY
# COMMAND_LONG / COMMAND_INT commands known not to move the vehicle. Every other command
# is blocked: NAV_* (waypoint, RTL, loiter), DO_REPOSITION, DO_SET_SERVO / REPEAT_SERVO,
# DO_SET_ACTUATOR, DO_SET_RELAY / REPEAT_RELAY, DO_MOTOR_TEST, DO_CHANGE_SPEED (changes
# what thrust means), DO_SET_REVERSE, NAV_SET_YAW_SPEED, CONDITION_YAW, DO_FOLLOW,
# MISSION_START, DO_SET_MISSION_CURRENT, DO_JUMP, DO_AUX_FUNCTION, DO_SEND_SCRIPT_MESSAGE,
# DO_SET_HOME, DO_FENCE_ENABLE, DO_GUIDED_LIMITS, PREFLIGHT_* and anything unknown.
ALLOWED_COMMANDS = frozenset(
    {
        MAV_CMD_COMPONENT_ARM_DISARM,  # arming only in an allowed mode (checked below)
        MAV_CMD_DO_SET_MODE,  # only to an allowed custom mode (checked below)
        MAV_CMD_DO_FLIGHTTERMINATION,  # only to terminate (checked below)
        410,  # GET_HOME_POSITION
        510,  # GET_MESSAGE_INTERVAL
        MAV_CMD_SET_MESSAGE_INTERVAL,  # not for the state streams (checked below)
        512,  # REQUEST_MESSAGE
        519,  # REQUEST_PROTOCOL_VERSION
        520,  # REQUEST_AUTOPILOT_CAPABILITIES
        528,  # REQUEST_FLIGHT_INFORMATION
    }
)
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


def _integral(value: float, low: int, high: int) -> bool:
    return math.isfinite(value) and value == int(value) and low <= int(value) <= high


def set_mode_custom_mode(params: Sequence[float], px4: bool) -> int | None:
    """The custom mode MAV_CMD_DO_SET_MODE asks for, or None when the command does not
    name one (custom mode flag clear, non-integral or out-of-range params). PX4 reads
    param2 as its main mode and param3 as its sub mode (NaN: 0); ArduPilot param2."""
    if len(params) < 2 or not math.isfinite(params[0]):
        return None
    if not int(params[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    if not px4:
        return int(params[1]) if _integral(params[1], 0, 2**32 - 1) else None
    sub = params[2] if len(params) > 2 and math.isfinite(params[2]) else 0.0
    if not (_integral(params[1], 0, 255) and _integral(sub, 0, 255)):
        return None
    return (int(params[1]) << 16) | (int(sub) << 24)


def route_controller_message(facts: MessageFacts, policy: RoutePolicy) -> Route:
    """The routing verdict for one message from the controller. Checks in order; the
    last line rejects everything not known to be harmless."""
    name = facts.name
    # (1) undecodable frames (bad CRC, unknown id): dropped, never guessed at.
    if name == "BAD_DATA" or name.startswith("UNKNOWN"):
        return Route(Verdict.FILTER, "undecodable")
    # (2) only allowlisted controllers may speak through the gateway.
    if policy.controller_system_ids and facts.src_system not in policy.controller_system_ids:
        return Route(Verdict.FILTER, f"system id {facts.src_system} not allowed")
    if policy.controller_component_ids and (
        facts.src_component not in policy.controller_component_ids
    ):
        return Route(Verdict.FILTER, f"component id {facts.src_component} not allowed")
    motion = name in SETPOINT_MESSAGES or name in MOTION_MESSAGES
    motion = motion or name in ("COMMAND_LONG", "COMMAND_INT")
    # (3) motion addressed to another system is not ours: dropped, not forwarded.
    target = facts.target_system
    if (
        motion
        and target not in (None, 0)
        and policy.vehicle_system_id is not None
        and target != policy.vehicle_system_id
    ):
        return Route(Verdict.FILTER, f"targets system {target}, not ours")
    # (4) setpoints: to the gateway.
    if name in SETPOINT_MESSAGES:
        return Route(Verdict.SETPOINT, name)
    # (5) mode changes only to an allowed mode, once the autopilot is known.
    if name == "SET_MODE" and not policy.autopilot_known:
        return Route(Verdict.BLOCK, "SET_MODE before the vehicle's HEARTBEAT names its autopilot")
    if name == "SET_MODE":
        if facts.custom_mode is not None and facts.custom_mode in policy.allowed_custom_modes:
            return Route(Verdict.RELAY, f"SET_MODE to allowed mode {facts.custom_mode}")
        return Route(Verdict.BLOCK, f"SET_MODE to mode {facts.custom_mode} is not allowed")
    # (6) anything else that moves the vehicle directly.
    if name in MOTION_MESSAGES:
        return Route(Verdict.BLOCK, f"{name} could move the vehicle unchecked")
    # (7) commands: an allowlist, and mode changes only to allowed modes.
    if name in ("COMMAND_LONG", "COMMAND_INT"):
        command = facts.command
        p = facts.params
        if command == MAV_CMD_DO_SET_MODE and not policy.autopilot_known:
            return Route(
                Verdict.BLOCK,
                f"{name} DO_SET_MODE before the vehicle's HEARTBEAT names its autopilot",
            )
        if command == MAV_CMD_COMPONENT_ARM_DISARM and not (p and p[0] == 0.0):
            # Arming (any param1 but 0): a vehicle armed in AUTO or RTL drives off by itself.
            mode = policy.vehicle_custom_mode
            if mode is None or mode not in policy.allowed_custom_modes:
                return Route(Verdict.BLOCK, f"{name} arming while the vehicle is in mode {mode}")
            return Route(Verdict.RELAY, f"{name} arming in allowed mode {mode}")
        if command == MAV_CMD_DO_FLIGHTTERMINATION and not (p and p[0] > 0.5):
            return Route(
                Verdict.BLOCK, f"{name} DO_FLIGHTTERMINATION {p[:1]} would lift a termination"
            )
        if command == MAV_CMD_SET_MESSAGE_INTERVAL and (
            not p or not math.isfinite(p[0]) or int(p[0]) in STATE_STREAM_IDS
        ):
            return Route(Verdict.FILTER, f"{name} SET_MESSAGE_INTERVAL {p[:2]} of a state stream")
        if command == MAV_CMD_DO_SET_MODE:
            mode = set_mode_custom_mode(facts.params, policy.px4_modes)
            if mode is not None and mode in policy.allowed_custom_modes:
                return Route(Verdict.RELAY, f"DO_SET_MODE to allowed mode {mode}")
            return Route(Verdict.BLOCK, f"{name} DO_SET_MODE {p[:3]} to a mode not allowed")
        if command in ALLOWED_COMMANDS:
            return Route(Verdict.RELAY, f"{name} {command}")
        return Route(Verdict.BLOCK, f"{name} command {command} is not on the allowlist")
    # (8) known harmless messages.
    if name in RELAY_MESSAGES or name in policy.relay_extra:
        return Route(Verdict.RELAY, name)
    # (9) reject everything else.
    return Route(Verdict.FILTER, f"{name} is not on the relay allowlist")
