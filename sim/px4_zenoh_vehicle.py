"""A test vehicle that speaks PX4's Zenoh link and drives as a PX4 differential rover
executes offboard speed + yaw-rate setpoints.

Protocol (PX4 v1.17 ``src/modules/zenoh``; keys and payloads from
adapters/px4_zenoh.py ``Px4Wire``, CDR after the ``00 01 00 00`` header): it subscribes
to OffboardControlMode, SurfaceVehicleSpeedSetpoint, SurfaceVehicleRateSetpoint and
SurfaceVehicleAttitudeSetpoint under ``input_prefix`` (PX4's ``zenoh/sub.csv`` remapped
to the gateway's private prefix) and publishes VehicleOdometry under ``output_prefix``
at ``odometry_hz`` (pose and velocity in NED, ``timestamp_sample`` the boot time of the
state, ``timestamp`` its publication; the attachment PX4 sends: int64 sequence, int64
time in us since boot, u8 16, 16-byte GID). As PX4's subscriber does, a payload under 4
bytes or over the message size + 4 + 24 is dropped, the attachment is not read, and a
message's timestamp is its receipt on PX4's clock. PX4 is a Zenoh client of a router;
here the emulator's own session is the router (``mode="router"``, listening on
loopback; scouting off) that the gateway connects to.

Execution (PX4-Autopilot ``src/modules/rover_differential``: ``RoverDifferential``
runs every 10 ms; ``DifferentialRateControl::updateRateControl``@011a4138,
``DifferentialSpeedControl``@0471c22e, ``src/lib/rover_control/RoverControl.cpp``
``rateControl`` / ``speedControl``@09e70b00; gateway/execution_limits.py cites them
line by line; ``Px4RoverParams`` holds the parameters by PX4's names, ``stated()`` the
ones the gateway is told in ``[px4_zenoh.params]``):

- offboard: entered when the first OffboardControlMode with ``velocity`` arrives (as if
  the operator switched to OFFBOARD once the signal was there); left for good when the
  last one is older than COM_OF_LOSS_T -- then COM_OBL_RC_ACT's action, Hold (speed and
  yaw rate 0; PX4 does not return to OFFBOARD by itself);
- speed: the last speed setpoint (x only: a differential rover), clamped to
  [0, RO_SPEED_LIM] (no reverse here), approached at most RO_ACCEL_LIM dt (RO_DECEL_LIM
  dt when slowing; <= 0: no limit); the vehicle follows it exactly (ideal speed loop);
- yaw rate: the rate setpoint (NED, clockwise-positive) -- or, when the latest attitude
  setpoint is newer and finite, RO_YAW_P x the heading error -- set to 0 below
  RO_YAW_RATE_TH, clipped to RO_YAW_RATE_LIM, slewed by RO_YAW_ACCEL_LIM /
  RO_YAW_DECEL_LIM (<= 0: none) and applied at once (ideal rate loop). A setpoint
  holds until the next one: PX4 has no timeout besides offboard loss.

``trace`` / ``snapshot()`` give the true state; ``truth_sink`` (sim/mavlink_vehicle.py's
``EmulatorTruth`` after every loop, ``rate_binds`` counting RO_YAW_RATE_LIM cuts,
``slew_binds`` the yaw slew, ``lateral_binds`` RO_YAW_RATE_TH zeroings) is what the demo
judges; ``sensed_key`` (optional) gets a StateSample per odometry for a simulated
controller (the demo's PD reads it; the gateway reads only VehicleOdometry).

``python -m roverguard.sim.px4_zenoh_vehicle --listen tcp/127.0.0.1:N`` runs it as its
own process (see ``--help``); SIGTERM / SIGINT stop it (exit 0).
"""

from __future__ import annotations

import argparse
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import zenoh
from roverguard.adapters.px4_zenoh import (
    ATTITUDE_SETPOINT,
    OFFBOARD_CONTROL_MODE,
    RATE_SETPOINT,
    SPEED_SETPOINT,
    VEHICLE_ODOMETRY,
    Px4Wire,
)
from roverguard.adapters.ros_wire import RosWireError, gid_of
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.gateway.plan import load_plan
from roverguard.monitor.frames import Pose, enu_to_ned_pose, wrap_pi
from roverguard.schemas.px4_zenoh import Px4RoverLimitParams, Px4ZenohConfig
from roverguard.sim.lifecycle import sensed_state
from roverguard.sim.mavlink_vehicle import (
    EmulatorLoop,
    EmulatorTruth,
    _udp_sink,
    drive,
    emulator_truth,
)

CDR_SAFETY_MARGIN = 24  # uorb_subscriber.hpp: the size bound's slack
TRACE_LENGTH = 200_000
BIND_TOLERANCE = 1e-9
# uORB message sizes (o_size, the C structs with their padding) the subscriber's bound
# is computed from.
UORB_SIZES = {
    OFFBOARD_CONTROL_MODE: 16,
    SPEED_SETPOINT: 16,
    RATE_SETPOINT: 16,
    ATTITUDE_SETPOINT: 16,
}


class Px4RoverParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The PX4 parameters the emulator executes by (PX4's names; angles in degrees)."""

    RO_SPEED_LIM: float = 2.0  # m/s
    RO_ACCEL_LIM: float = -1.0  # m/s^2, <= 0: none
    RO_DECEL_LIM: float = -1.0  # m/s^2, <= 0: none
    RO_YAW_RATE_LIM: float = 90.0  # deg/s
    RO_YAW_RATE_TH: float = 0.0  # deg/s: rate setpoints below it are 0
    RO_YAW_ACCEL_LIM: float = -1.0  # deg/s^2, <= 0: none
    RO_YAW_DECEL_LIM: float = -1.0  # deg/s^2, <= 0: none
    RO_YAW_P: float = 5.0  # 1/s, heading error to yaw rate
    COM_OF_LOSS_T: float = 1.0  # s: offboard signal older than this is lost
    COM_OBL_RC_ACT: int = 5  # 5 = Hold (the only action emulated)

    def stated(self) -> Px4RoverLimitParams:
        """The limit parameters as the operator states them to the gateway
        (``[px4_zenoh.params]``): the emulator's own values."""
        fields = Px4RoverLimitParams.__struct_fields__
        return Px4RoverLimitParams(**{name: getattr(self, name) for name in fields})


def params_section(params: Px4RoverLimitParams) -> str:
    """``params`` as the gateway config's ``[px4_zenoh.params]`` table (TOML)."""
    lines = [f"{name} = {float(getattr(params, name))!r}\n" for name in params.__struct_fields__]
    return "[px4_zenoh.params]\n" + "".join(lines)


class Px4ZenohVehicle(EmulatorLoop):
    """The emulated PX4 rover (see the module docstring)."""

    def __init__(
        self,
        *,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        mode: str = "router",
        link: Px4ZenohConfig | None = None,
        rover: Px4RoverParams | None = None,
        start: Pose | None = None,
        loop_hz: float = 100.0,
        odometry_hz: float = 50.0,
        truth_sink: Callable[[EmulatorTruth], None] | None = None,
        sensed_key: str | None = None,
        vehicle_id: str = "rover1",
    ) -> None:
        self.link = link or Px4ZenohConfig()
        self.wire = Px4Wire(self.link)
        self.rover = rover or Px4RoverParams()
        self.loop_hz = loop_hz
        self.odometry_hz = odometry_hz
        self.truth_sink = truth_sink
        self.sensed_key = sensed_key
        self.vehicle_id = vehicle_id
        self.session = zenoh.open(session_config(mode=mode, listen=listen, connect=connect))
        self.pose = start or Pose(0.0, 0.0, 0.0)
        self.v = 0.0
        self.yaw_rate_cw = 0.0  # driven now, NED
        self.mode = "standby"  # -> "offboard" -> "hold"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic_ns()
        self._last_ns = self._t0
        # Latest inputs with their receipt (monotonic ns): PX4 overwrites the stamps.
        self._offboard_ns: int | None = None
        self._velocity_flag = False
        self._speed_sp = 0.0
        self._speed_ns = 0
        self._rate_sp = math.nan
        self._rate_ns = 0
        self._yaw_sp = math.nan
        self._yaw_ns = 0
        self._desired_speed = 0.0
        self._desired_rate = 0.0
        self.received: dict[str, int] = dict.fromkeys(
            (OFFBOARD_CONTROL_MODE, SPEED_SETPOINT, RATE_SETPOINT, ATTITUDE_SETPOINT), 0
        )
        self.dropped = 0  # payloads outside the subscriber's size bounds or undecodable
        self.speed_setpoint_times: deque[int] = deque(maxlen=10_000)
        self.trace: deque[tuple[int, Pose, float, float]] = deque(maxlen=TRACE_LENGTH)
        self.binds = {"rate": 0, "slew": 0, "threshold": 0}
        self.offboard_losses = 0
        self._sequence = 0
        self._gid = gid_of(self.wire.keys[VEHICLE_ODOMETRY])
        self._subscribers = [
            self.session.declare_subscriber(self.wire.keys[t], self._handler(t))
            for t in self.received
        ]
        self._odometry_pub = self.session.declare_publisher(
            self.wire.keys[VEHICLE_ODOMETRY], express=True
        )
        self._sensed_pub = (
            None if sensed_key is None else self.session.declare_publisher(sensed_key, express=True)
        )
        self._sensed_encoder = msgspec.msgpack.Encoder()
        self._state_seq = 0

    # -- life cycle ------------------------------------------------------------------------
    thread_name = "px4-zenoh-vehicle"

    def close(self) -> None:
        self._join()
        for entity in [*self._subscribers, self._odometry_pub, self._sensed_pub]:
            if entity is not None:
                entity.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]

    def run(self) -> None:
        loop_ns = round(1e9 / self.loop_hz)
        odometry_ns = round(1e9 / self.odometry_hz)
        next_loop = next_odometry = time.monotonic_ns()
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now >= next_loop:
                with self._lock:
                    self._loop(now)
                    truth = self._truth(now)
                next_loop = max(next_loop + loop_ns, now)
                if self.truth_sink is not None:
                    self.truth_sink(truth)
            if now >= next_odometry:
                self._publish_odometry(now)
                next_odometry = max(next_odometry + odometry_ns, now)
            self._stop.wait(max(0.0, (min(next_loop, next_odometry) - time.monotonic_ns()) / 1e9))

    def boot_us(self, mono_ns: int) -> int:
        """PX4's clock (hrt_absolute_time, us since boot) at the host's ``mono_ns``."""
        return (mono_ns - self._t0) // 1000 + 1

    def snapshot(self) -> tuple[Pose, float]:
        with self._lock:
            return self.pose, self.v

    # -- in --------------------------------------------------------------------------------
    def _handler(self, typename: str) -> Callable[[zenoh.Sample], None]:
        def handle(sample: zenoh.Sample) -> None:
            now = time.monotonic_ns()
            raw = sample.payload.to_bytes()
            if len(raw) < 4 or len(raw) > UORB_SIZES[typename] + 4 + CDR_SAFETY_MARGIN:
                self.dropped += 1
                return
            try:
                message = self.wire.types.decode(raw, typename)
            except RosWireError:
                self.dropped += 1
                return
            with self._lock:
                self.received[typename] += 1
                if typename == OFFBOARD_CONTROL_MODE:
                    self._offboard_ns = now
                    self._velocity_flag = bool(message.velocity)
                    if self.mode == "standby" and self._velocity_flag:
                        self.mode = "offboard"
                elif typename == SPEED_SETPOINT:
                    self._speed_sp, self._speed_ns = float(message.speed_body_x), now
                    self.speed_setpoint_times.append(now)
                elif typename == RATE_SETPOINT:
                    self._rate_sp, self._rate_ns = float(message.yaw_rate_setpoint), now
                else:
                    self._yaw_sp, self._yaw_ns = float(message.yaw_setpoint), now

        return handle

    # -- execution -------------------------------------------------------------------------
    def _loop(self, now: int) -> None:
        """One 10 ms cycle of the rover module (the module docstring). Under the lock."""
        dt = min(0.1, max(0.0, (now - self._last_ns) / 1e9))
        self._last_ns = now
        rover = self.rover
        if self.mode == "offboard" and (
            self._offboard_ns is None or now - self._offboard_ns > rover.COM_OF_LOSS_T * 1e9
        ):
            self.mode = "hold"  # COM_OBL_RC_ACT = Hold
            self.offboard_losses += 1
        if self.mode == "offboard" and self._velocity_flag:
            speed_target = self._speed_sp if math.isfinite(self._speed_sp) else 0.0
            rate_target = self._rate_sp if math.isfinite(self._rate_sp) else 0.0
            if math.isfinite(self._yaw_sp) and self._yaw_ns > self._rate_ns:
                yaw = enu_to_ned_pose(*self.pose).yaw
                rate_target = rover.RO_YAW_P * wrap_pi(self._yaw_sp - yaw)
        else:
            speed_target, rate_target = 0.0, 0.0
        speed_target = min(max(0.0, speed_target), rover.RO_SPEED_LIM)
        self._desired_speed = self._slew(
            self._desired_speed, speed_target, rover.RO_ACCEL_LIM, rover.RO_DECEL_LIM, dt
        )
        self._desired_rate = self._rate_toward(rate_target, dt)
        self._integrate(dt)
        self.trace.append((now, self.pose, self.v, -self.yaw_rate_cw))

    @staticmethod
    def _slew(previous: float, target: float, up: float, down: float, dt: float) -> float:
        limit = down if abs(target) < abs(previous) else up
        if limit <= 0.0:
            return target
        return min(previous + limit * dt, max(previous - limit * dt, target))

    def _rate_toward(self, target_cw: float, dt: float) -> float:
        rover = self.rover
        rate = target_cw
        # DifferentialRateControl.cpp@011a4138: |setpoint| > RO_YAW_RATE_TH is kept.
        if abs(rate) <= math.radians(rover.RO_YAW_RATE_TH):
            if rate != 0.0:
                self.binds["threshold"] += 1
            rate = 0.0
        cap = math.radians(rover.RO_YAW_RATE_LIM)
        clipped = min(cap, max(-cap, rate))
        if abs(clipped - rate) > BIND_TOLERANCE:
            self.binds["rate"] += 1
        slewed = self._slew(
            self._desired_rate,
            clipped,
            math.radians(rover.RO_YAW_ACCEL_LIM),
            math.radians(rover.RO_YAW_DECEL_LIM),
            dt,
        )
        if abs(slewed - clipped) > BIND_TOLERANCE:
            self.binds["slew"] += 1
        return slewed

    def _integrate(self, dt: float) -> None:
        """The speed ramps linearly to this loop's desired speed, the yaw rate is the
        desired one; midpoint steps of 1 ms."""
        if dt <= 0.0:
            return
        self.pose = drive(self.pose, self.v, self._desired_speed, -self._desired_rate, dt)
        self.v = self._desired_speed
        self.yaw_rate_cw = self._desired_rate

    def _truth(self, now: int) -> EmulatorTruth:
        return emulator_truth(
            now,
            self.pose,
            self.v,
            yaw_rate=-self.yaw_rate_cw,
            guided=self.mode == "offboard",
            target_speed=self._speed_sp if self.mode == "offboard" else 0.0,
            last_target_ns=self._speed_ns,
            rate_binds=self.binds["rate"],
            slew_binds=self.binds["slew"],
            lateral_binds=self.binds["threshold"],
            telemetry_dropped=0,
        )

    # -- out -------------------------------------------------------------------------------
    def _publish_odometry(self, now: int) -> None:
        with self._lock:
            pose, v, rate_cw = self.pose, self.v, self.yaw_rate_cw
        ned = enu_to_ned_pose(pose.east, pose.north, pose.psi)
        sample_us = self.boot_us(now)
        half = ned.yaw / 2.0
        odometry = self.wire.types.new(
            VEHICLE_ODOMETRY,
            timestamp=self.boot_us(time.monotonic_ns()),
            timestamp_sample=sample_us,
            pose_frame=1,
            position=_f32([ned.north, ned.east, 0.0]),
            q=_f32([math.cos(half), 0.0, 0.0, math.sin(half)]),
            velocity_frame=1,
            velocity=_f32([v * math.cos(ned.yaw), v * math.sin(ned.yaw), 0.0]),
            angular_velocity=_f32([0.0, 0.0, rate_cw]),
            position_variance=_f32([0.0, 0.0, 0.0]),
            orientation_variance=_f32([0.0, 0.0, 0.0]),
            velocity_variance=_f32([0.0, 0.0, 0.0]),
            reset_counter=0,
            quality=0,
        )
        payload = self.wire.types.encode(odometry, VEHICLE_ODOMETRY)
        self._sequence += 1
        attachment = _PX4_ATTACHMENT.pack(self._sequence, sample_us, 16, self._gid)
        self._odometry_pub.put(payload, attachment=attachment)
        if self._sensed_pub is not None:
            self._state_seq += 1
            state = sensed_state(self.vehicle_id, self._state_seq, pose, v)
            self._sensed_pub.put(self._sensed_encoder.encode(state))


def _f32(values: list[float]) -> Any:
    return np.array(values, dtype=np.float32)


_PX4_ATTACHMENT = struct.Struct("<qqB16s")


def _params(items: list[str]) -> Px4RoverParams:
    fields: dict[str, Any] = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in Px4RoverParams.__struct_fields__:
            raise SystemExit(
                f"--param {item}: unknown parameter (one of {Px4RoverParams.__struct_fields__})"
            )
        fields[name] = int(value) if name == "COM_OBL_RC_ACT" else float(value)
    return Px4RoverParams(**fields)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="An emulated PX4 rover on PX4's Zenoh link.")
    parser.add_argument("--listen", required=True, help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--plan", default=None, help="start at this plan's start pose")
    parser.add_argument("--input-prefix", default="/rg/fmu/in")
    parser.add_argument("--output-prefix", default="/fmu/out")
    parser.add_argument("--domain-id", type=int, default=0)
    parser.add_argument("--odometry-hz", type=float, default=50.0)
    parser.add_argument("--loop-hz", type=float, default=100.0)
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--truth-udp", default=None, metavar="HOST:PORT")
    parser.add_argument("--sensed-key", default=None, help="also publish StateSamples here")
    parser.add_argument("--vehicle", default="rover1", help="vehicle id of those StateSamples")
    args = parser.parse_args(argv)
    link = Px4ZenohConfig(
        domain_id=args.domain_id, input_prefix=args.input_prefix, output_prefix=args.output_prefix
    )
    start = load_plan(args.plan).start_pose if args.plan else None
    vehicle = Px4ZenohVehicle(
        listen=[args.listen],
        link=link,
        rover=_params(args.param),
        start=start,
        loop_hz=args.loop_hz,
        odometry_hz=args.odometry_hz,
        truth_sink=None if args.truth_udp is None else _udp_sink(args.truth_udp),
        sensed_key=args.sensed_key,
        vehicle_id=args.vehicle,
    )
    return vehicle.serve(f"px4 zenoh vehicle on {args.listen}", vehicle.session.close)


if __name__ == "__main__":
    raise SystemExit(main())
