"""A test vehicle that speaks MAVLink like a rover's flight controller.

It sends HEARTBEAT at 1 Hz (MAV_TYPE_GROUND_ROVER; autopilot ArduPilot or PX4, in GUIDED
or OFFBOARD unless started in another ``mode``), SYS_STATUS and EXTENDED_SYS_STATE at
1 Hz, LOCAL_POSITION_NED and ATTITUDE at 50 Hz, and answers as an autopilot does enough
for MAVSDK and MAVProxy: COMMAND_ACK for every COMMAND_LONG / COMMAND_INT (arm/disarm,
DO_SET_MODE -- PX4's main / sub mode in param2 / param3, ArduPilot's mode in param2 --,
REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, REQUEST_AUTOPILOT_CAPABILITIES accepted, others
UNSUPPORTED), AUTOPILOT_VERSION and HOME_POSITION on request, SET_MODE, PARAM_VALUE for
PARAM_REQUEST_LIST / _READ (a few parameters), PING and TIMESYNC. It drives only in its
offboard mode (PX4 OFFBOARD, ArduPilot GUIDED; elsewhere it brakes) and accepts
SET_POSITION_TARGET_LOCAL_NED velocity (+ yaw rate / yaw)
setpoints, read by the same mapping as the gateway's (adapters/mavlink_mapping.py): a
setpoint (v_cmd, psi_dot) becomes curvature k = psi_dot / v_cmd and acceleration
a = clamp((v_cmd - v) / T, -B, A), held until the speed reaches v_cmd. The vehicle moves
by the model's closed form (``roverguard.gateway.plan.pose_along``): an ideal Dubins car.
A setpoint is used for ``timeout_s`` (default T, as the model assumes; ArduPilot uses
3 s); after that the vehicle brakes at B, keeping its curvature, to a stop.

Every setpoint-like message it receives (whatever its type) is recorded in
``received_setpoints`` for tests to assert what reached the actuator side.

With ``signing_key`` it signs what it sends (pymavlink's ``setup_signing``) and drops
every incoming frame that is not signed with that key (counted in ``signing_rejects``).

Runnable in a thread (``start()`` / ``close()``) or as
``python -m roverguard.sim.mavlink_vehicle --port N`` (listens on udpin:127.0.0.1:N).
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import bound_port, open_link
from roverguard.adapters.mavlink_mapping import (
    MavlinkError,
    Sensed,
    map_position_target_local_ned,
)
from roverguard.gateway.frames import Pose, enu_to_ned_pose
from roverguard.gateway.plan import pose_along
from roverguard.schemas.model import ModelParams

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
# A few parameters, so a parameter request gets an answer (values are the model's).
PARAMETERS = ("WP_SPEED", "ATC_ACCEL_MAX", "ATC_DECEL_MAX", "SYSID_THISMAV")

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


class MavlinkVehicle:
    """The emulated flight controller (see the module docstring)."""

    def __init__(
        self,
        connection: str = "udpin:127.0.0.1:0",
        *,
        params: ModelParams | None = None,
        autopilot: Literal["ardupilot", "px4"] = "ardupilot",
        system_id: int = 1,
        component_id: int = 1,
        start: Pose | None = None,
        v: float = 0.0,
        armed: bool = False,
        timeout_s: float | None = None,
        rate_hz: float = 50.0,
        heartbeat_hz: float = 1.0,
        heading_gain: float = 2.0,
        mode: int | None = None,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
    ) -> None:
        self.params = params or ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
        self.autopilot = autopilot
        self.timeout_s = self.params.T if timeout_s is None else timeout_s
        self.rate_hz = rate_hz
        self.heartbeat_hz = heartbeat_hz
        self.heading_gain = heading_gain
        self.system_id = system_id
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
        self.armed = armed
        self.received_setpoints: list[ReceivedSetpoint] = []
        self.received_types: list[str] = []
        self._k = 0.0
        self._a = 0.0
        self._v_goal = v
        self._command_until_ns: int | None = None
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic_ns()
        self._last_ns = self._t0

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> MavlinkVehicle:
        self._thread = threading.Thread(target=self.run, name="mavlink-vehicle", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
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
                    self._advance(now)
                self._telemetry(now)
                next_tick += period_ns
                if next_tick < now:
                    next_tick = now + period_ns
            wait = max(0.0, (min(next_tick, next_heartbeat) - time.monotonic_ns()) / 1e9)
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
        with self._lock:
            return (self.pose, self.v)

    # -- physics ---------------------------------------------------------------------------
    def _advance(self, now: int) -> None:
        """Integrate the closed form from the last update to ``now`` (piecewise constant
        k and a; the speed stops at its goal or at zero; brakes after the timeout)."""
        t, end = self._last_ns / 1e9, now / 1e9
        self._last_ns = now
        if not self.armed:
            self.v = 0.0
            return
        if self.mode != self.offboard_mode and self._command_until_ns is not None:
            self._command_until_ns = None  # left offboard: hold (brake to a stop)
            self._a, self._v_goal = -self.params.B, 0.0
        while t < end:
            until = None if self._command_until_ns is None else self._command_until_ns / 1e9
            if until is not None and t >= until:  # stale command: brake, keep k
                self._command_until_ns, until = None, None
                self._a, self._v_goal = -self.params.B, 0.0
            step = (end if until is None else min(end, until)) - t
            if step <= 0.0:
                break
            a, reached = self._a, False
            if a != 0.0:
                reach = (self._v_goal - self.v) / a
                if reach <= 0.0:
                    a = self._a = 0.0
                elif reach <= step:
                    step, reached = reach, True
            s = self.v * step + a * step * step / 2.0
            self.pose = pose_along(self.pose, self._k, max(0.0, s))
            self.v = max(0.0, self.v + a * step)
            if reached:
                self.v, self._a = self._v_goal, 0.0
            t += step

    def _telemetry(self, now: int) -> None:
        with self._lock:
            pose, v, k = self.pose, self.v, self._k
        ned = enu_to_ned_pose(pose.east, pose.north, pose.psi)
        boot_ms = ((now - self._t0) // 1_000_000) % 2**32
        vn, ve = v * math.cos(ned.yaw), v * math.sin(ned.yaw)
        self._send(
            mavlink2.MAVLink_local_position_ned_message(
                boot_ms, ned.north, ned.east, 0.0, vn, ve, 0.0
            )
        )
        self._send(mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, ned.yaw, 0.0, 0.0, -k * v))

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
        value = {
            "WP_SPEED": 2.0,
            "ATC_ACCEL_MAX": self.params.A,
            "ATC_DECEL_MAX": self.params.B,
            "SYSID_THISMAV": float(self.system_id),
        }[name]
        self._send(
            mavlink2.MAVLink_param_value_message(
                name.encode(), value, MAV_PARAM_TYPE_REAL32, len(PARAMETERS), index
            )
        )

    def _set_mode(self, custom_mode: int) -> None:
        with self._lock:
            self._advance(time.monotonic_ns())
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

    def _service(self, msg: Any, name: str) -> bool:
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
        elif name == "PING":
            if msg.target_system == 0:  # a request: answer it
                self._send(
                    mavlink2.MAVLink_ping_message(
                        msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                )
        elif name == "TIMESYNC":
            if msg.tc1 == 0:
                self._send(mavlink2.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))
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
        if name == "BAD_DATA" or self._service(msg, name):
            return
        if name not in SETPOINT_TYPES:
            return
        used = False
        with self._lock:
            self._advance(now)
            if name == "SET_POSITION_TARGET_LOCAL_NED" and self.mode == self.offboard_mode:
                ned = enu_to_ned_pose(self.pose.east, self.pose.north, self.pose.psi)
                try:
                    intent = map_position_target_local_ned(
                        msg, Sensed(ned.yaw, self.v), self.params, self.heading_gain
                    )
                except MavlinkError:
                    intent = None  # the vehicle ignores what it cannot follow
                if intent is not None:
                    used = True
                    self._k = intent.k
                    self._a = intent.a
                    self._v_goal = intent.v_cmd
                    self._command_until_ns = now + round(self.timeout_s * 1e9)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="An emulated MAVLink rover flight controller.")
    parser.add_argument("--port", type=int, default=14551, help="UDP port to listen on")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--armed", action="store_true", help="start armed")
    parser.add_argument("--timeout", type=float, default=None, help="setpoint timeout, s")
    args = parser.parse_args(argv)
    vehicle = MavlinkVehicle(
        f"udpin:{args.host}:{args.port}",
        autopilot=args.autopilot,
        armed=args.armed,
        timeout_s=args.timeout,
    )
    print(f"mavlink vehicle on udp {args.host}:{vehicle.port} ({args.autopilot})", flush=True)
    try:
        vehicle.run()
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.link.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
