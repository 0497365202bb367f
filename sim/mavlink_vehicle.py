"""A test vehicle that speaks MAVLink like a rover's flight controller and drives as
ArduPilot Rover's GUIDED mode executes a speed + turn-rate target.

Protocol: HEARTBEAT at 1 Hz (MAV_TYPE_GROUND_ROVER; autopilot ArduPilot or PX4, in GUIDED
or OFFBOARD unless started in another ``mode``), SYS_STATUS and EXTENDED_SYS_STATE at
1 Hz, ATTITUDE and LOCAL_POSITION_NED at SCHED_LOOP_RATE (50 Hz), both stamped with the
vehicle's own ``time_boot_ms`` of the loop that measured them (optionally sent
``telemetry_delay_s`` later: a late link). It answers as an autopilot does enough for
MAVSDK and MAVProxy: COMMAND_ACK for every COMMAND_LONG / COMMAND_INT (arm/disarm,
DO_SET_MODE -- PX4's main / sub mode in param2 / param3, ArduPilot's mode in param2 --,
REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, REQUEST_AUTOPILOT_CAPABILITIES accepted, others
UNSUPPORTED), AUTOPILOT_VERSION and HOME_POSITION on request, SET_MODE, PARAM_VALUE for
PARAM_REQUEST_LIST / _READ (by name or index) and PARAM_SET (``set_param``: the new
value, broadcast), PING, and TIMESYNC as ArduPilot's
``GCS_MAVLINK::handle_timesync`` does: a request (tc1 = 0) is answered with tc1 = its
boot time in microseconds x 1000 at the request's receipt and ts1 echoed; answers
(tc1 != 0) are not answered.

Execution (ArduPilot Rover 4.x, GCS_MAVLink_Rover.cpp / mode_guided.cpp /
AR_AttitudeControl.cpp; ``RoverParams`` holds the parameters by ArduPilot's names and
defaults). It drives only armed and in its offboard mode (GUIDED; PX4 OFFBOARD); else it
stops. SET_POSITION_TARGET_LOCAL_NED with a velocity sets the guided target: speed
|(vx, vy)| (negative forward component: 0 here, the emulator does not reverse) clamped
to WP_SPEED, and the yaw rate as sent (velocity + yaw rate, "TurnRateAndSpeed"), or a
turn rate toward the velocity's bearing / the yaw target, ``heading_gain`` x the heading
error (ATC_STR_ANG_P). As PX4 (``autopilot="px4"``) it always steers to the velocity's
bearing and never reads the yaw rate (PX4's rover offboard velocity mode,
adapters/px4_mavlink.py). Each loop (1/SCHED_LOOP_RATE):

- speed: the desired speed moves toward the target by at most ATC_ACCEL_MAX x dt (or
  ATC_DECEL_MAX x dt when slowing, if set), from the previous desired speed; the vehicle
  follows the desired speed exactly (an ideal speed PID);
- turn rate: the target is slewed by ATC_STR_ACC_MAX x dt from the previous desired turn
  rate, capped at ATC_STR_RAT_MAX, then at the lateral-acceleration limit
  max(ATC_TURN_MAX_G g / max(|v|, 1 m/s), 1 deg/s), and applied at once (an ideal rate
  PID) -- whatever the speed: at v = 0 a skid-steer turns in place;
- the last target is held GUID_TIMEOUT (3 s, ArduPilot's hard-coded guided timeout;
  PX4: COM_OF_LOSS_T, 1 s) after it arrived; then it stops (stop_vehicle: speed to 0 at
  the deceleration limit, steering 0).

Between loops the pose is integrated with the speed ramping linearly and the turn rate
constant (1 ms midpoint steps). ``snapshot()`` is the true state, ``trace`` its history
(monotonic ns, pose, speed, yaw rate ccw) for tests; ``received_setpoints`` every
setpoint-like message that reached it (whatever its type).

With ``signing_key`` it signs what it sends (pymavlink's ``setup_signing``) and drops
every incoming frame that is not signed with that key (counted in ``signing_rejects``).

Ground truth for judges (sim/ground_truth.py): ``truth_sink`` is called after every
control loop with an ``EmulatorTruth`` (the true pose, speed and turn rate, whether a
guided target is being held and when the last one arrived, and how often a turn-rate
limit bound: ``cap_binds``). ``telemetry_gap`` (start, duration), seconds after the first
guided target: no ATTITUDE / LOCAL_POSITION_NED in that window (sensing lost; the
vehicle keeps executing what it was last told).

Runnable in a thread (``start()`` / ``close()``) or as its own process:
``python -m roverguard.sim.mavlink_vehicle --port N`` (listens on udpin:127.0.0.1:N; see
``--help``: start pose from a plan, the model's constants, ArduPilot parameters by name,
ground truth as msgpack datagrams to ``--truth-udp``, a telemetry gap). SIGTERM / SIGINT
stop it (exit 0).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Self

os.environ.setdefault("MAVLINK20", "1")

import msgspec
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import bound_port, open_link
from roverguard.adapters.mavlink_mapping import (
    BODY_FRAMES,
    PT_ACCELERATION,
    PT_POSITION,
    PT_VX,
    PT_VY,
    PT_YAW,
    PT_YAW_RATE,
    MavlinkError,
    body_velocity,
)
from roverguard.gateway.plan import load_plan
from roverguard.monitor.frames import Pose, enu_to_ned_pose, wrap_pi
from roverguard.schemas.model import ModelParams
from roverguard.sim.lifecycle import add_gap_option, stop_on_signals

MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_GET_HOME_POSITION = 410
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_UNSUPPORTED = 3
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 8192
MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED = 128
MAV_PROTOCOL_CAPABILITY_COMMAND_INT = 8
MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT = 2
MAV_LANDED_STATE_ON_GROUND = 1
MAV_PARAM_TYPE_REAL32 = 9
MSG_ID_AUTOPILOT_VERSION = 148
MSG_ID_HOME_POSITION = 242
ARDUPILOT_ROVER_GUIDED = 15
ARDUPILOT_ROVER_HOLD = 4
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)  # AUTO_LOITER
GRAVITY_MSS = 9.80665  # ArduPilot's GRAVITY_MSS
STEER_SPEED_MIN = 1.0  # AR_ATTCONTROL_STEER_SPEED_MIN, m/s
PX4_OFFBOARD_LOSS_S = 1.0  # COM_OF_LOSS_T's default
INTEGRATION_STEP_S = 0.001
TRACE_LENGTH = 20_000  # 400 s at 50 Hz

SETPOINT_TYPES = frozenset(
    {
        "SET_POSITION_TARGET_LOCAL_NED",
        "SET_POSITION_TARGET_GLOBAL_INT",
        "SET_ATTITUDE_TARGET",
        "MANUAL_CONTROL",
        "RC_CHANNELS_OVERRIDE",
        "SET_ACTUATOR_CONTROL_TARGET",
    }
)

NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Positive = Annotated[float, msgspec.Meta(gt=0.0)]


class RoverParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """ArduPilot Rover's parameters that shape how a guided target is executed, by
    their names, with ArduPilot's defaults (AR_AttitudeControl.cpp, Parameters.cpp)."""

    WP_SPEED: Positive = 2.0  # m/s: the guided speed is clamped to it
    ATC_ACCEL_MAX: NonNegative = 1.0  # m/s^2 (0: no limit)
    ATC_DECEL_MAX: NonNegative = 0.0  # m/s^2 (0: ATC_ACCEL_MAX)
    ATC_STR_RAT_MAX: NonNegative = 120.0  # deg/s (0: no limit)
    ATC_STR_ACC_MAX: NonNegative = 120.0  # deg/s^2 (0: no limit)
    ATC_TURN_MAX_G: NonNegative = 0.6  # g: lateral acceleration limit
    ATC_STR_ANG_P: Positive = 2.0  # 1/s: heading error to turn rate
    GUID_TIMEOUT: Positive = 3.0  # s: a guided target is held this long (PR #34085)
    SCHED_LOOP_RATE: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 50  # Hz
    SYSID_THISMAV: Annotated[int, msgspec.Meta(ge=1, le=255)] = 1

    def decel_max(self) -> float:
        return self.ATC_DECEL_MAX if self.ATC_DECEL_MAX > 0.0 else self.ATC_ACCEL_MAX


PARAMETERS = tuple(RoverParams.__struct_fields__)


def rover_params_for(params: ModelParams, **overrides: Any) -> RoverParams:
    """A rover whose acceleration limits are the model's A and B (the vehicle the model
    describes), ArduPilot's defaults otherwise."""
    fields: dict[str, Any] = {"ATC_ACCEL_MAX": params.A, "ATC_DECEL_MAX": params.B}
    fields.update(overrides)
    return RoverParams(**fields)


class EmulatorTruth(msgspec.Struct, frozen=True, array_like=True):
    """The emulator's true state after one control loop (not its telemetry: for
    ground-truth judges). Times are the host's monotonic clock, ns."""

    mono_ns: int  # the loop's time
    east: float  # m, local ENU
    north: float
    psi: float  # rad, ccw from east
    v: float  # m/s, >= 0
    yaw_rate: float  # rad/s, ccw, the turn rate driven now
    guided: bool  # a guided target is being held (armed, GUIDED, within GUID_TIMEOUT)
    target_speed: float  # m/s, the held target's speed (0 when not guided)
    last_target_ns: int  # arrival of the last guided target (0: none yet)
    rate_binds: int  # loops where ATC_STR_RAT_MAX cut the turn rate (cumulative)
    slew_binds: int  # ... where ATC_STR_ACC_MAX slowed its change
    lateral_binds: int  # ... where ATC_TURN_MAX_G cut it
    telemetry_dropped: int  # state messages withheld by the telemetry gap


def drive(pose: Pose, v0: float, v1: float, rate_ccw: float, dt: float) -> Pose:
    """The pose after ``dt`` seconds from ``pose``: the speed ramps linearly from ``v0``
    to ``v1``, the turn rate is ``rate_ccw`` (rad/s); midpoint steps of 1 ms."""
    steps = max(1, math.ceil(dt / INTEGRATION_STEP_S))
    h = dt / steps
    east, north, psi = pose
    for i in range(steps):
        v_mid = v0 + (v1 - v0) * (i + 0.5) / steps
        psi_mid = psi + rate_ccw * h / 2.0
        east += v_mid * math.cos(psi_mid) * h
        north += v_mid * math.sin(psi_mid) * h
        psi += rate_ccw * h
    return Pose(east, north, wrap_pi(psi))


def emulator_truth(now: int, pose: Pose, v: float, **rest: Any) -> EmulatorTruth:
    """The truth at ``now`` of a vehicle at ``pose`` driving ``v`` (``rest``: the
    other EmulatorTruth fields)."""
    return EmulatorTruth(mono_ns=now, east=pose.east, north=pose.north, psi=pose.psi, v=v, **rest)


class EmulatorLoop:
    """An emulator's control loop (``run``, until ``_stop`` is set) on a thread of its
    own (``start``, ``_join``), or in the foreground until SIGTERM / SIGINT (``serve``)."""

    thread_name = "emulator"
    _stop: threading.Event
    _thread: threading.Thread | None

    def run(self) -> None:
        raise NotImplementedError

    def start(self) -> Self:
        self._thread = threading.Thread(target=self.run, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def _join(self) -> None:
        """Stop the loop and wait for its thread (if it was started)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def serve(self, banner: str, release: Callable[[], None]) -> int:
        """Run the loop in the foreground until SIGTERM / SIGINT, then ``release``."""
        stop_on_signals(self._stop)
        print(banner, flush=True)
        try:
            self.run()
        finally:
            release()
        return 0


BIND_TOLERANCE = 1e-9
"""rad/s: a limit that changes the turn rate by less than this did not bind."""


@dataclass(frozen=True)
class ReceivedSetpoint:
    """One setpoint-like message as it reached the vehicle."""

    received_mono_ns: int
    name: str
    src_system: int
    src_component: int
    fields: dict[str, Any]
    used: bool  # the vehicle drives by it (a mappable velocity setpoint)
    signed: bool = False  # carried a valid MAVLink 2 signature (a vehicle with a key)


class MavlinkVehicle(EmulatorLoop):
    """The emulated flight controller (see the module docstring)."""

    def __init__(
        self,
        connection: str = "udpin:127.0.0.1:0",
        *,
        params: ModelParams | None = None,
        rover: RoverParams | None = None,
        autopilot: Literal["ardupilot", "px4"] = "ardupilot",
        system_id: int = 1,
        component_id: int = 1,
        start: Pose | None = None,
        v: float = 0.0,
        armed: bool = False,
        timeout_s: float | None = None,
        rate_hz: float | None = None,
        heartbeat_hz: float = 1.0,
        heading_gain: float | None = None,
        mode: int | None = None,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        telemetry_delay_s: float = 0.0,
        truth_sink: Callable[[EmulatorTruth], None] | None = None,
        telemetry_gap: tuple[float, float] | None = None,
    ) -> None:
        """``rover``: the vehicle's parameters (default: ArduPilot's, with the model's
        A and B as ATC_ACCEL_MAX / ATC_DECEL_MAX). ``timeout_s`` overrides GUID_TIMEOUT
        (PX4: 1 s), ``rate_hz`` SCHED_LOOP_RATE, ``heading_gain`` ATC_STR_ANG_P.
        ``telemetry_delay_s``: each ATTITUDE / LOCAL_POSITION_NED leaves that long
        after the loop that measured (and stamped) it. ``truth_sink`` and
        ``telemetry_gap``: the module docstring."""
        self.params = params or ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
        rover = rover or rover_params_for(self.params)
        overrides: dict[str, Any] = {"SYSID_THISMAV": system_id}
        if timeout_s is not None:
            overrides["GUID_TIMEOUT"] = timeout_s
        elif autopilot == "px4":
            overrides["GUID_TIMEOUT"] = PX4_OFFBOARD_LOSS_S
        if rate_hz is not None:
            overrides["SCHED_LOOP_RATE"] = round(rate_hz)
        if heading_gain is not None:
            overrides["ATC_STR_ANG_P"] = heading_gain
        self.rover = msgspec.structs.replace(rover, **overrides)
        self.autopilot = autopilot
        self.timeout_s = self.rover.GUID_TIMEOUT
        self.rate_hz = float(self.rover.SCHED_LOOP_RATE)
        self.heartbeat_hz = heartbeat_hz
        self.heading_gain = self.rover.ATC_STR_ANG_P
        self.system_id = system_id
        self.telemetry_delay_ns = round(telemetry_delay_s * 1e9)
        self.link = open_link(connection, source_system=system_id, source_component=component_id)
        self.port = bound_port(self.link)
        self.offboard_mode = ARDUPILOT_ROVER_GUIDED if autopilot == "ardupilot" else PX4_OFFBOARD
        self.mode = self.offboard_mode if mode is None else mode
        self.signing_key = signing_key
        if signing_key is not None:
            self.link.setup_signing(
                signing_key,
                sign_outgoing=True,
                allow_unsigned_callback=lambda _mav, _msg_id: False,  # counts rejects
                link_id=signing_link_id,
            )
        self.pose = start or Pose(0.0, 0.0, 0.0)
        self.v = v
        self.yaw_rate_ccw = 0.0  # the turn rate being driven, rad/s, ccw
        self.armed = armed
        self.received_setpoints: list[ReceivedSetpoint] = []
        self.received_types: list[str] = []
        self.trace: deque[tuple[int, Pose, float, float]] = deque(maxlen=TRACE_LENGTH)
        self.timesync_answers = 0
        # The guided target: (speed m/s, turn rate rad/s clockwise) or a heading
        # target (speed, NED yaw); its arrival (monotonic ns).
        self._target_speed = 0.0
        self._target_rate_cw = 0.0
        self._target_heading: float | None = None
        self._target_ns: int | None = None
        self._desired_speed = v
        self._desired_rate_cw = 0.0
        self._outbox: deque[tuple[int, Any]] = deque()  # (send at mono ns, message)
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic_ns()
        self._last_ns = self._t0
        self.truth_sink = truth_sink
        self.telemetry_gap_ns = (
            None
            if telemetry_gap is None
            else (round(telemetry_gap[0] * 1e9), round(telemetry_gap[1] * 1e9))
        )
        self.first_target_ns: int | None = None
        self.last_target_ns = 0
        self.cap_binds = {"rate": 0, "slew": 0, "lateral": 0}
        self.telemetry_dropped = 0

    # -- life cycle ------------------------------------------------------------------------
    thread_name = "mavlink-vehicle"

    def close(self) -> None:
        self._join()
        self.link.close()

    def run(self) -> None:
        period_ns = round(1e9 / self.rate_hz)
        heartbeat_ns = round(1e9 / self.heartbeat_hz)
        next_tick = time.monotonic_ns()
        next_heartbeat = next_tick
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now >= next_heartbeat:
                self._heartbeat()
                next_heartbeat += heartbeat_ns
            if now >= next_tick:
                with self._lock:
                    self._loop(now)
                    truth = self._truth(now) if self.truth_sink is not None else None
                if truth is not None and self.truth_sink is not None:
                    self.truth_sink(truth)
                if self._in_telemetry_gap(now):
                    self.telemetry_dropped += 2
                else:
                    self._telemetry(now)
                next_tick += period_ns
                if next_tick < now:
                    next_tick = now + period_ns
            self._flush_outbox(time.monotonic_ns())
            wake = min(next_tick, next_heartbeat)
            if self._outbox:
                wake = min(wake, self._outbox[0][0])
            wait = max(0.0, (wake - time.monotonic_ns()) / 1e9)
            try:
                msg = self.link.recv_match(blocking=True, timeout=max(wait, 0.001))
            except (OSError, ValueError):
                if self._stop.is_set():
                    break
                continue
            while msg is not None:
                self._on_message(msg)
                msg = self.link.recv_match(blocking=False)

    # -- queries ---------------------------------------------------------------------------
    @property
    def signing_rejects(self) -> int:
        """Incoming frames dropped for a missing, wrong or replayed signature."""
        return int(self.link.mav.signing.reject_count)

    def setpoints(self, name: str | None = None) -> list[ReceivedSetpoint]:
        with self._lock:
            return [s for s in self.received_setpoints if name is None or s.name == name]

    def snapshot(self) -> tuple[Pose, float]:
        """The true pose and speed (as of the last control loop)."""
        with self._lock:
            return (self.pose, self.v)

    def history(self) -> list[tuple[int, Pose, float, float]]:
        """The true state at each control loop: (monotonic ns, pose, speed, yaw rate ccw)."""
        with self._lock:
            return list(self.trace)

    def _truth(self, now: int) -> EmulatorTruth:
        """The true state after the loop at ``now``. Under the lock."""
        guided = self._target_ns is not None and self._guided_active(now)
        return emulator_truth(
            now,
            self.pose,
            self.v,
            yaw_rate=self.yaw_rate_ccw,
            guided=guided,
            target_speed=self._target_speed if guided else 0.0,
            last_target_ns=self.last_target_ns,
            rate_binds=self.cap_binds["rate"],
            slew_binds=self.cap_binds["slew"],
            lateral_binds=self.cap_binds["lateral"],
            telemetry_dropped=self.telemetry_dropped,
        )

    def _in_telemetry_gap(self, now: int) -> bool:
        gap, first = self.telemetry_gap_ns, self.first_target_ns
        if gap is None or first is None:
            return False
        return gap[0] <= now - first < gap[0] + gap[1]

    def boot_ns(self, mono_ns: int) -> int:
        """The vehicle's clock (ns since its boot) at the host's monotonic ``mono_ns``."""
        return mono_ns - self._t0

    # -- execution -------------------------------------------------------------------------
    def _guided_active(self, now: int) -> bool:
        if not self.armed or self.mode != self.offboard_mode or self._target_ns is None:
            return False
        return now - self._target_ns <= round(self.rover.GUID_TIMEOUT * 1e9)

    def _loop(self, now: int) -> None:
        """One control loop at ``now`` (the module docstring): this loop's desired speed
        and turn rate from the time since the last loop, and the drive over that time
        toward them (so the speed changes at most at the limits over any interval).
        Under the lock."""
        dt = min(0.1, max(0.0, (now - self._last_ns) / 1e9))
        self._last_ns = now
        if not self.armed:
            self.v = self._desired_speed = 0.0
            self.yaw_rate_ccw = self._desired_rate_cw = 0.0
            self.trace.append((now, self.pose, self.v, self.yaw_rate_ccw))
            return
        if self._guided_active(now):
            target_speed = self._target_speed
            if self._target_heading is not None:
                ned = enu_to_ned_pose(self.pose.east, self.pose.north, self.pose.psi)
                error = wrap_pi(self._target_heading - ned.yaw)
                target_rate = self.rover.ATC_STR_ANG_P * error
            else:
                target_rate = self._target_rate_cw
            self._desired_speed = self._speed_toward(target_speed, dt)
            self._desired_rate_cw = self._turn_rate_toward(target_rate, dt)
        else:
            # stop_vehicle(): the speed to 0 at the deceleration limit, steering 0.
            self._target_ns = None
            self._desired_speed = self._speed_toward(0.0, dt)
            self._desired_rate_cw = 0.0
        self._integrate(dt)
        self.trace.append((now, self.pose, self.v, self.yaw_rate_ccw))

    def _speed_toward(self, target: float, dt: float) -> float:
        """AR_AttitudeControl::get_desired_speed_accel_limited: from the previous desired
        speed, at most ATC_ACCEL_MAX dt (ATC_DECEL_MAX dt when slowing)."""
        previous = self._desired_speed
        rover = self.rover
        limit = rover.decel_max() if abs(target) < abs(previous) else rover.ATC_ACCEL_MAX
        if limit <= 0.0:
            return target
        return min(previous + limit * dt, max(previous - limit * dt, target))

    def _turn_rate_toward(self, target_cw: float, dt: float) -> float:
        """AR_AttitudeControl::get_steering_out_rate's desired turn rate: slewed by
        ATC_STR_ACC_MAX, capped at ATC_STR_RAT_MAX and by the lateral-g limit."""
        rover = self.rover
        rate = target_cw
        if rover.ATC_STR_ACC_MAX > 0.0:
            change = math.radians(rover.ATC_STR_ACC_MAX) * dt
            previous = self._desired_rate_cw
            rate = self._bound(rate, previous - change, previous + change, "slew")
        if rover.ATC_STR_RAT_MAX > 0.0:
            cap = math.radians(rover.ATC_STR_RAT_MAX)
            rate = self._bound(rate, -cap, cap, "rate")
        # get_turn_lat_accel_max: MAX(ATC_TURN_MAX_G, 0.1) g; get_turn_rate_from_lat_accel.
        lateral = max(rover.ATC_TURN_MAX_G, 0.1) * GRAVITY_MSS / max(abs(self.v), STEER_SPEED_MIN)
        cap = max(lateral, math.radians(1.0))
        return self._bound(rate, -cap, cap, "lateral")

    def _bound(self, rate: float, low: float, high: float, limit: str) -> float:
        """``rate`` clamped to [low, high]; counted in ``cap_binds`` when that changed it."""
        bounded = min(high, max(low, rate))
        if abs(bounded - rate) > BIND_TOLERANCE:
            self.cap_binds[limit] += 1
        return bounded

    def _integrate(self, dt: float) -> None:
        """Drive ``dt`` seconds: the speed ramps linearly to this loop's desired speed
        (the ideal speed controller), the turn rate is the desired one (ideal rate
        controller); midpoint steps of 1 ms."""
        if dt <= 0.0:
            return
        v1 = max(0.0, self._desired_speed)
        rate = -self._desired_rate_cw
        self.pose = drive(self.pose, self.v, v1, rate, dt)
        self.v = v1
        self.yaw_rate_ccw = rate

    def _telemetry(self, now: int) -> None:
        with self._lock:
            pose, v, rate = self.pose, self.v, self.yaw_rate_ccw
        ned = enu_to_ned_pose(pose.east, pose.north, pose.psi)
        boot_ms = (self.boot_ns(now) // 1_000_000) % 2**32
        vn, ve = v * math.cos(ned.yaw), v * math.sin(ned.yaw)
        send_at = now + self.telemetry_delay_ns
        # ATTITUDE first, then the position of the same loop (equal time_boot_ms).
        self._outbox.append(
            (
                send_at,
                mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, ned.yaw, 0.0, 0.0, -rate),
            )
        )
        self._outbox.append(
            (
                send_at,
                mavlink2.MAVLink_local_position_ned_message(
                    boot_ms, ned.north, ned.east, 0.0, vn, ve, 0.0
                ),
            )
        )
        self._flush_outbox(time.monotonic_ns())

    def _flush_outbox(self, now: int) -> None:
        while self._outbox and self._outbox[0][0] <= now:
            self._send(self._outbox.popleft()[1])

    def _send(self, msg: Any) -> None:
        with self._send_lock:
            self.link.mav.send(msg)

    def _heartbeat(self) -> None:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        ardupilot = self.autopilot == "ardupilot"
        self._send(
            mavlink2.MAVLink_heartbeat_message(
                MAV_TYPE_GROUND_ROVER,
                MAV_AUTOPILOT_ARDUPILOTMEGA if ardupilot else MAV_AUTOPILOT_PX4,
                base,
                self.mode,
                MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY,
                3,
            )
        )
        # onboard sensors present / enabled / healthy: gyro, accel, mag, GPS (MAVSDK health)
        sensors = 0x1 | 0x2 | 0x4 | 0x20
        self._send(
            mavlink2.MAVLink_sys_status_message(
                sensors, sensors, sensors, 100, 12000, -1, -1, 0, 0, 0, 0, 0, 0
            )
        )
        self._send(mavlink2.MAVLink_extended_sys_state_message(0, MAV_LANDED_STATE_ON_GROUND))

    def _ack(self, msg: Any, result: int) -> None:
        self._send(
            mavlink2.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _autopilot_version(self) -> None:
        capabilities = (
            MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        )
        self._send(
            mavlink2.MAVLink_autopilot_version_message(
                capabilities,
                (1 << 24) | (15 << 16),  # flight_sw_version 1.15.0
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                0x524F5652,  # uid "ROVR"
            )
        )

    def _home_position(self) -> None:
        self._send(
            mavlink2.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, 0.0, [1, 0, 0, 0], 0, 0, 0)
        )

    def _param_value(self, index: int) -> None:
        name = PARAMETERS[index]
        value = float(getattr(self.rover, name))
        self._send(
            mavlink2.MAVLink_param_value_message(
                name.encode(), value, MAV_PARAM_TYPE_REAL32, len(PARAMETERS), index
            )
        )

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter as a ground station's PARAM_SET does (GCS_Param.cpp,
        ``handle_param_set``: the value is stored and a PARAM_VALUE with it goes out on
        every link, so a companion computer sees the change unasked). The control loop
        reads ``rover`` each cycle: the change takes effect at the next loop."""
        if name not in PARAMETERS:
            raise ValueError(f"emulator: no parameter {name!r} (known: {', '.join(PARAMETERS)})")
        field_type = type(getattr(self.rover, name))
        with self._lock:
            self.rover = msgspec.structs.replace(self.rover, **{name: field_type(value)})
        self._param_value(PARAMETERS.index(name))

    def _set_mode(self, custom_mode: int) -> None:
        with self._lock:
            self.mode = custom_mode
        self._heartbeat()  # the new mode at once (MAVSDK watches the heartbeat)

    def _command(self, msg: Any) -> None:
        command = int(msg.command)
        if command == MAV_CMD_COMPONENT_ARM_DISARM:
            with self._lock:
                self.armed = msg.param1 > 0.5
            self._ack(msg, MAV_RESULT_ACCEPTED)
            return
        if command == MAV_CMD_DO_SET_MODE:
            if self.autopilot == "px4":
                sub = msg.param3 if math.isfinite(msg.param3) else 0.0
                mode = (int(msg.param2) << 16) | (int(sub) << 24)
            else:
                mode = int(msg.param2)
            self._ack(msg, MAV_RESULT_ACCEPTED)
            self._set_mode(mode)
            return
        if command == MAV_CMD_REQUEST_MESSAGE:
            wanted = int(msg.param1) if math.isfinite(msg.param1) else -1
            reply = {
                MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
                MSG_ID_HOME_POSITION: self._home_position,
            }.get(wanted)
            self._ack(msg, MAV_RESULT_UNSUPPORTED if reply is None else MAV_RESULT_ACCEPTED)
            if reply is not None:
                reply()
            return
        if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, MAV_RESULT_ACCEPTED)
            self._autopilot_version()
            return
        if command == MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, MAV_RESULT_ACCEPTED)
            self._home_position()
            return
        if command == MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(msg, MAV_RESULT_ACCEPTED)  # the rates here are fixed
            return
        self._ack(msg, MAV_RESULT_UNSUPPORTED)

    def _service(self, msg: Any, name: str, received_ns: int) -> bool:
        """Answer the protocol messages a ground station or SDK sends; True if handled."""
        if name in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif name == "SET_MODE":
            self._set_mode(int(msg.custom_mode))
        elif name == "PARAM_REQUEST_LIST":
            for index in range(len(PARAMETERS)):
                self._param_value(index)
        elif name == "PARAM_REQUEST_READ":
            param_id = msg.param_id if isinstance(msg.param_id, str) else ""
            if param_id in PARAMETERS:
                self._param_value(PARAMETERS.index(param_id))
            elif 0 <= msg.param_index < len(PARAMETERS):
                self._param_value(int(msg.param_index))
        elif name == "PARAM_SET":
            param_id = msg.param_id if isinstance(msg.param_id, str) else ""
            value = float(msg.param_value)
            if param_id in PARAMETERS and math.isfinite(value):
                try:
                    self.set_param(param_id, value)
                except (ValueError, msgspec.ValidationError):
                    self._param_value(PARAMETERS.index(param_id))  # refused: the old value
        elif name == "PING":
            if msg.target_system == 0:  # a request: answer it
                self._send(
                    mavlink2.MAVLink_ping_message(
                        msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                )
        elif name == "TIMESYNC":
            # GCS_MAVLINK::handle_timesync: answer a request (tc1 = 0) with our boot time
            # at its receipt, in us x 1000 (ArduPilot's resolution), and its ts1.
            if msg.tc1 == 0:
                received_us = self.boot_ns(received_ns) // 1_000
                self._send(mavlink2.MAVLink_timesync_message(received_us * 1_000, msg.ts1))
                self.timesync_answers += 1
        else:
            return False
        return True

    # -- input -----------------------------------------------------------------------------
    def _on_message(self, msg: Any) -> None:
        name = msg.get_type()
        now = time.monotonic_ns()
        with self._lock:
            first = not self.received_types
            self.received_types.append(name)
        if first:  # listening on udpin: announce ourselves as soon as we have a peer
            self._heartbeat()
        if name == "BAD_DATA" or self._service(msg, name, now):
            return
        if name not in SETPOINT_TYPES:
            return
        with self._lock:
            used = False
            if name == "SET_POSITION_TARGET_LOCAL_NED" and self.mode == self.offboard_mode:
                used = self._guided_target(msg, now)
            self.received_setpoints.append(
                ReceivedSetpoint(
                    now,
                    name,
                    msg.get_srcSystem(),
                    msg.get_srcComponent(),
                    msg.to_dict(),
                    used,
                    bool(msg.get_signed()),
                )
            )

    def _guided_target(self, msg: Any, now: int) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED as Rover's GCS handler reads it (the velocity
        cases; position and acceleration targets are ignored here): True if it set the
        guided target. Under the lock."""
        mask = int(msg.type_mask)
        if mask & PT_POSITION != PT_POSITION or mask & PT_ACCELERATION != PT_ACCELERATION:
            return False
        if mask & (PT_VX | PT_VY):
            return False  # no (whole) velocity
        yaw_used, rate_used = not mask & PT_YAW, not mask & PT_YAW_RATE
        if self.autopilot == "px4":
            # PX4's rover offboard velocity mode (DifferentialOffboardMode.cpp): speed
            # |v| and a yaw setpoint at the velocity's bearing; yaw and yaw rate unread.
            yaw_used = rate_used = False
        if yaw_used and rate_used:
            return False  # ArduPilot ignores the message
        frame = int(msg.coordinate_frame)
        values = (float(msg.vx), float(msg.vy), float(msg.yaw), float(msg.yaw_rate))
        if not all(math.isfinite(x) for x in values):
            return False
        ned = enu_to_ned_pose(self.pose.east, self.pose.north, self.pose.psi)
        try:
            forward, right = body_velocity(frame, values[0], values[1], ned.yaw)
        except MavlinkError:
            return False
        speed = math.hypot(forward, right) if forward >= 0.0 else 0.0  # no reverse here
        self._target_speed = min(speed, self.rover.WP_SPEED)
        if rate_used:
            self._target_rate_cw, self._target_heading = values[3], None
        elif yaw_used:
            offset = ned.yaw if frame in BODY_FRAMES else 0.0
            self._target_heading = wrap_pi(values[2] + offset)
        elif speed > 0.0:
            self._target_heading = wrap_pi(ned.yaw + math.atan2(right, forward))
        else:
            self._target_rate_cw, self._target_heading = 0.0, None
        self._target_ns = now
        self.last_target_ns = now
        if self.first_target_ns is None:
            self.first_target_ns = now
        return True


def _rover_overrides(items: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` pairs as RoverParams fields (ints where the field is an int)."""
    fields: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in PARAMETERS:
            raise SystemExit(
                f"--param {item!r}: expected NAME=VALUE with NAME one of {', '.join(PARAMETERS)}"
            )
        fields[name] = int(value) if name in ("SCHED_LOOP_RATE", "SYSID_THISMAV") else float(value)
    return fields


def _udp_sink(target: str) -> Callable[[EmulatorTruth], None]:
    """Send each truth as a msgpack datagram to ``host:port`` (loopback in tests); a
    full socket buffer drops it rather than stalling the control loop."""
    host, _, port = target.rpartition(":")
    address = (host or "127.0.0.1", int(port))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    encoder = msgspec.msgpack.Encoder()

    def send(truth: EmulatorTruth) -> None:
        # Nobody listening yet, or the buffer full: truth is best effort.
        with contextlib.suppress(OSError):
            sock.sendto(encoder.encode(truth), address)

    return send


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="An emulated MAVLink rover flight controller.")
    parser.add_argument("--port", type=int, default=14551, help="UDP port to listen on")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--armed", action="store_true", help="start armed")
    parser.add_argument(
        "--timeout", type=float, default=None, help="guided timeout (GUID_TIMEOUT), s"
    )
    parser.add_argument("--plan", default=None, help="start at this plan's start pose")
    parser.add_argument("--A", type=float, default=3.5, help="the model's A (ATC_ACCEL_MAX)")
    parser.add_argument("--B", type=float, default=1.5, help="the model's B (ATC_DECEL_MAX)")
    parser.add_argument("--T", type=float, default=0.1)
    parser.add_argument("--eps", type=float, default=1.0)
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an ArduPilot parameter (RoverParams field), e.g. WP_SPEED=20; repeatable",
    )
    parser.add_argument(
        "--truth-udp", default=None, metavar="HOST:PORT", help="send ground truth there"
    )
    add_gap_option(
        parser,
        "--telemetry-gap",
        "no ATTITUDE / LOCAL_POSITION_NED for DURATION s from START s after the "
        "first guided target",
    )
    args = parser.parse_args(argv)
    params = ModelParams(A=args.A, B=args.B, T=args.T, eps=args.eps)
    rover = rover_params_for(params, **_rover_overrides(args.param))
    start = load_plan(args.plan).start_pose if args.plan else None
    gap = None if args.telemetry_gap is None else (args.telemetry_gap[0], args.telemetry_gap[1])
    vehicle = MavlinkVehicle(
        f"udpin:{args.host}:{args.port}",
        params=params,
        rover=rover,
        autopilot=args.autopilot,
        armed=args.armed,
        timeout_s=args.timeout,
        system_id=rover.SYSID_THISMAV,
        start=start,
        truth_sink=None if args.truth_udp is None else _udp_sink(args.truth_udp),
        telemetry_gap=gap,
    )
    banner = f"mavlink vehicle on udp {args.host}:{vehicle.port} ({args.autopilot})"
    return vehicle.serve(banner, vehicle.link.close)


if __name__ == "__main__":
    raise SystemExit(main())
