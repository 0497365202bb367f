"""PX4 over its own Zenoh link: the gateway as the rover's offboard commander.

PX4 v1.17's ``zenoh`` module (PX4-Autopilot ``src/modules/zenoh``) bridges uORB topics
to rmw_zenoh keys: ``<ZENOH_DOMAIN_ID><topic>/px4_msgs::msg::dds_::<Type>_/RIHS01_<hash>``
(``zenoh.cpp`` ``generate_rmw_zenoh_topic_keyexpr``), payloads the CDR header
``00 01 00 00`` then little-endian XCDR1 (``uorb_subscriber.hpp`` reads from byte 4,
drops payloads under 4 bytes or over the message size + 4 + a safety margin, ignores
the attachment and overwrites the timestamp with its own clock). The generic pieces
(keys, hashes, CDR, attachment) are adapters/ros_wire.py's; the message definitions
are the .msg files in ``schemas/px4/px4_msgs/msg/`` (PX4_MSGS below names their
upstream commits), so every key's type hash is computed from what is shipped.

Out (the command in force, docs/model.md "The command as executed"): at ``stream_hz``
(>= 30 Hz) and at once on every new command, four samples on ``input_prefix`` --
OffboardControlMode {velocity}, SurfaceVehicleSpeedSetpoint {speed_body_x = v(t +
lead), speed_body_y = NaN}, SurfaceVehicleRateSetpoint {yaw_rate_setpoint = -k
v_sensed} (NED: clockwise-positive; v_sensed the speed last read, carried from its
measurement to now at the command's a, so the curvature driven is k whatever the
speed) and SurfaceVehicleAttitudeSetpoint {yaw NaN}. PX4 holds each yaw rate until the
next (one stream period plus its 10 ms rover loop): the engine checks it as a
yaw-rate actuator (``steering = "yaw-rate"``, set by gateway/service.py, which refuses
a ``yaw_rate_hold_s`` shorter than that hold). The speed
follows the command's profile v(t) = max(0, v_basis + a (t - decided)), capped at the
engine's ``speed_cap_mps`` when it has one (adapters/mavlink_mapping.py
``actuation_setpoint``, shared with the MAVLink bridge). Once the command in force has
expired with no new one (or before the first): speed 0 and yaw rate 0 -- PX4's speed
controller brakes -- counted ``expired_stops``. If the gateway stops sending, PX4's
offboard-loss failsafe takes over after COM_OF_LOSS_T (set COM_OBL_RC_ACT = Hold).

In (the state): VehicleOdometry from ``output_prefix`` as a StateSample. Pose in NED
(or FRD) with the FRD body quaternion -> ENU as monitor/frames.py does for MAVLink;
forward speed from the body-frame velocity, or the world velocity projected on the
heading. Its stamp is ``timestamp_sample`` (the estimate's measurement time, PX4 boot
time) on the gateway's clock by ``OneWayClock``.

Vehicle time without a round trip. PX4's Zenoh link answers no time-sync request, so
the mapping from PX4's boot clock to the gateway's monotonic clock comes from one-way
samples: each odometry's ``timestamp`` (its uORB publication, before the Zenoh send)
and its receipt. The true offset (gateway - PX4) is at most receipt - timestamp for
every sample, so the least of them (aged by the clock drift) is a sound upper bound;
it exceeds the true offset by that sample's delivery delay, which no one-way message
can bound, so the configuration states the assumption: ``link_latency_bound_s``, the
delay of the quickest sample. The stamp is put in the middle of [upper - bound -
drift, upper + drift] and the half-width goes into ``stamp_err_ns`` (the engine adds it
to the state's age). A PX4 clock that runs backwards (a reboot) resets the mapping; a
stamp later than its receipt by more than its error proves it wrong (reset too).
"""

from __future__ import annotations

import contextlib
import importlib.resources
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from roverguard.adapters.base import GatewayPort
from roverguard.adapters.mavlink_mapping import (
    MavlinkError,
    actuation_setpoint,
    forward_speed,
    quaternion_yaw,
)
from roverguard.adapters.ros_wire import Attachment, RosTypes, RosWireError, gid_of, topic_key
from roverguard.adapters.zenoh_bridge import AdapterSession
from roverguard.monitor.frames import Pose, ned_to_enu_pose
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, StateSample
from roverguard.schemas.px4_zenoh import Px4ZenohConfig
from roverguard.schemas.records import DecisionRecord

PX4_MSGS = {
    "OffboardControlMode": "msg/OffboardControlMode.msg@88be86749c",
    "SurfaceVehicleSpeedSetpoint": "msg/SurfaceVehicleSpeedSetpoint.msg@76709897694e",
    "SurfaceVehicleRateSetpoint": "msg/SurfaceVehicleRateSetpoint.msg@4fcd3bccd474",
    "SurfaceVehicleAttitudeSetpoint": "msg/SurfaceVehicleAttitudeSetpoint.msg@76709897694e",
    "VehicleOdometry": "msg/versioned/VehicleOdometry.msg@3affad86eb48",
}
"""Where each shipped definition comes from in PX4-Autopilot (file@commit); the
surface-vehicle setpoints are PX4 v1.17's (v1.16 had RoverSpeedSetpoint etc.)."""

OFFBOARD_CONTROL_MODE = "px4_msgs/msg/OffboardControlMode"
SPEED_SETPOINT = "px4_msgs/msg/SurfaceVehicleSpeedSetpoint"
RATE_SETPOINT = "px4_msgs/msg/SurfaceVehicleRateSetpoint"
ATTITUDE_SETPOINT = "px4_msgs/msg/SurfaceVehicleAttitudeSetpoint"
VEHICLE_ODOMETRY = "px4_msgs/msg/VehicleOdometry"

TOPICS = {
    OFFBOARD_CONTROL_MODE: "offboard_control_mode",
    SPEED_SETPOINT: "surface_vehicle_speed_setpoint",
    RATE_SETPOINT: "surface_vehicle_rate_setpoint",
    ATTITUDE_SETPOINT: "surface_vehicle_attitude_setpoint",
    VEHICLE_ODOMETRY: "vehicle_odometry",
}
"""uORB topic names (PX4's ``dds_topics.yaml``), under the input or output prefix."""
INPUTS = (OFFBOARD_CONTROL_MODE, SPEED_SETPOINT, RATE_SETPOINT, ATTITUDE_SETPOINT)

POSE_FRAME_NED, POSE_FRAME_FRD = 1, 2
VELOCITY_FRAME_NED, VELOCITY_FRAME_FRD, VELOCITY_FRAME_BODY_FRD = 1, 2, 3
TIMESTAMP_RESOLUTION_NS = 1_000  # PX4 stamps in whole microseconds
MAX_PAYLOAD_BYTES = 4096
"""Largest VehicleOdometry payload read (it is 118 bytes; PX4 may pad)."""
MAX_STAMP_ERR_NS = 10**12  # StateSample.stamp_err_ns's bound
PX4_ROVER_LOOP_S = 0.01
"""PX4's rover module runs every 10 ms (RoverDifferential::init, ScheduleOnInterval):
a rate setpoint may wait that long before it is driven."""


def yaw_rate_hold_error(config: Px4ZenohConfig, engine: EngineConfig) -> str | None:
    """Why the engine cannot check this link as a yaw-rate actuator (None: it can): PX4
    drives one yaw rate for up to the stream period plus its rover loop, which the
    engine's ``yaw_rate_hold_s`` must cover (docs/model.md "The command as executed")."""
    hold = 1.0 / config.stream_hz + PX4_ROVER_LOOP_S
    if engine.yaw_rate_hold_s < hold:
        return (
            f"PX4 holds a yaw rate up to 1/stream_hz + {PX4_ROVER_LOOP_S} s = {hold:.4f} s, "
            f"more than [engine] yaw_rate_hold_s = {engine.yaw_rate_hold_s}: raise stream_hz "
            "or yaw_rate_hold_s"
        )
    return None


def px4_msg_root() -> Path:
    """The shipped PX4 message definitions (``px4_msgs/msg/<Type>.msg`` under it)."""
    return Path(str(importlib.resources.files("roverguard.schemas") / "px4"))


class Px4Wire:
    """PX4's keys and payloads for one configuration: pure, no sockets (tests use it
    to check bytes against upstream layouts)."""

    def __init__(self, config: Px4ZenohConfig) -> None:
        self.types = RosTypes(px4_msg_root(), include_bundled=False)
        self.config = config
        self.keys: dict[str, str] = {}
        for typename, topic in TOPICS.items():
            prefix = config.output_prefix if typename == VEHICLE_ODOMETRY else config.input_prefix
            digest = self.types.type_hash(typename) if config.type_hash else None
            self.keys[typename] = topic_key(config.domain_id, f"{prefix}/{topic}", typename, digest)

    def offboard_control_mode(self, timestamp_us: int = 0) -> bytes:
        """Velocity control only (the rover's speed + rate setpoints follow)."""
        message = self.types.new(
            OFFBOARD_CONTROL_MODE,
            timestamp=timestamp_us,
            position=False,
            velocity=True,
            acceleration=False,
            attitude=False,
            body_rate=False,
            thrust_and_torque=False,
            direct_actuator=False,
        )
        return self.types.encode(message, OFFBOARD_CONTROL_MODE)

    def speed_setpoint(self, speed: float, timestamp_us: int = 0) -> bytes:
        message = self.types.new(
            SPEED_SETPOINT, timestamp=timestamp_us, speed_body_x=speed, speed_body_y=math.nan
        )
        return self.types.encode(message, SPEED_SETPOINT)

    def rate_setpoint(self, yaw_rate_cw: float, timestamp_us: int = 0) -> bytes:
        message = self.types.new(
            RATE_SETPOINT, timestamp=timestamp_us, yaw_rate_setpoint=yaw_rate_cw
        )
        return self.types.encode(message, RATE_SETPOINT)

    def attitude_setpoint(self, timestamp_us: int = 0) -> bytes:
        message = self.types.new(ATTITUDE_SETPOINT, timestamp=timestamp_us, yaw_setpoint=math.nan)
        return self.types.encode(message, ATTITUDE_SETPOINT)

    def decode_odometry(self, payload: bytes) -> Any:
        return self.types.decode(payload, VEHICLE_ODOMETRY)


def _finite(where: str, **values: float) -> None:
    bad = [name for name, value in values.items() if not math.isfinite(value)]
    if bad:
        raise MavlinkError(f"{where}: not finite: {', '.join(bad)}")


def state_from_vehicle_odometry(odometry: Any) -> tuple[Pose, float]:
    """VehicleOdometry as (ENU pose, forward speed >= 0).

    The pose frame must be NED or FRD (world-fixed, z down; the plan is in that frame);
    the velocity in the body FRD frame (v = its x) or in the pose's own world frame
    (projected on the heading). Anything else, or a NaN field, raises MavlinkError."""
    pose_frame, velocity_frame = int(odometry.pose_frame), int(odometry.velocity_frame)
    where = f"VehicleOdometry pose_frame {pose_frame} velocity_frame {velocity_frame}"
    if pose_frame not in (POSE_FRAME_NED, POSE_FRAME_FRD):
        raise MavlinkError(f"{where}: the pose must be in NED (1) or FRD (2)")
    north, east = float(odometry.position[0]), float(odometry.position[1])
    q = [float(c) for c in odometry.q]
    velocity = [float(c) for c in odometry.velocity]
    _finite(
        where,
        **{"position[0]": north, "position[1]": east, "velocity[0]": velocity[0]},
        **{f"q[{i}]": c for i, c in enumerate(q)},
    )
    yaw = quaternion_yaw(q)
    if velocity_frame == VELOCITY_FRAME_BODY_FRD:
        v = max(0.0, velocity[0])
    elif velocity_frame == pose_frame:  # NED with NED, FRD with FRD
        _finite(where, **{"velocity[1]": velocity[1]})
        v = forward_speed(velocity[0], velocity[1], yaw)
    else:
        raise MavlinkError(
            f"{where}: the velocity must be in the body FRD frame (3) or the pose's frame"
        )
    return ned_to_enu_pose(north, east, yaw), v


class OneWayClock:
    """PX4's boot clock on the gateway's monotonic clock from one-way samples (the
    module docstring): offsets in ns, gateway minus PX4."""

    def __init__(self, *, drift_ppm: float, latency_bound_ns: int) -> None:
        self.drift = drift_ppm * 1e-6
        self.latency_bound_ns = latency_bound_ns
        self._best: tuple[int, int] | None = None  # (receipt - sent, receipt)
        self._last_sent_ns = -1
        self.resets = 0

    def reset(self) -> None:
        self._best = None
        self._last_sent_ns = -1
        self.resets += 1

    def observe(self, sent_boot_ns: int, received_mono_ns: int) -> None:
        """A sample sent (no later than) ``sent_boot_ns`` on PX4's clock, received at
        ``received_mono_ns``. PX4's clock going backwards is a reboot: start over."""
        if sent_boot_ns < self._last_sent_ns:
            self.reset()
        self._last_sent_ns = sent_boot_ns
        candidate = received_mono_ns - sent_boot_ns
        best = self._best
        if best is None or candidate <= best[0] + self.drift * (received_mono_ns - best[1]):
            self._best = (candidate, received_mono_ns)

    def to_mono(self, boot_ns: int, now_mono_ns: int) -> tuple[int, int] | None:
        """(gateway monotonic time, error bound) of PX4 time ``boot_ns``; None before
        the first sample."""
        best = self._best
        if best is None:
            return None
        drift_ns = math.ceil(self.drift * max(0, now_mono_ns - best[1]))
        upper = best[0]
        # True offset in [upper - bound - drift, upper + drift]: its middle, half-width.
        mid = upper - self.latency_bound_ns // 2
        error = (self.latency_bound_ns + 1) // 2 + drift_ns
        return boot_ns + mid, error


@dataclass
class _Counters:
    odometry: int = 0
    states: int = 0
    rejected: int = 0
    untimed: int = 0
    bad_stamp: int = 0
    streamed: int = 0
    sent: int = 0
    expired_stops: int = 0
    send_errors: int = 0


class Px4ZenohAdapter:
    """The PX4 Zenoh adapter (adapters.base.Adapter): see the module docstring."""

    name = "px4_zenoh"

    def __init__(
        self,
        config: Px4ZenohConfig,
        engine: EngineConfig,
        *,
        session: zenoh.Session | None = None,
        base_dir: Path | None = None,
    ) -> None:
        self.config = config
        self.wire = Px4Wire(config)
        self.keys = self.wire.keys
        self._vehicle_id = engine.vehicle
        self._period_s = engine.params.T
        self._speed_cap = engine.speed_cap_mps if engine.speed_cap_mps > 0.0 else math.inf
        self._lead_ns = round(config.command_lead_s * 1e9)
        self._stream_ns = max(1, round(1e9 / config.stream_hz))
        self._clock = OneWayClock(
            drift_ppm=config.clock_drift_ppm,
            latency_bound_ns=round(config.link_latency_bound_s * 1e9),
        )
        self._session = AdapterSession(config.session, session, base_dir)
        self._port: GatewayPort | None = None
        self._publishers: dict[str, Any] = {}
        self._subscriber: Any = None
        self._lock = threading.Lock()  # the command in force, the sensed speed, sequence
        self._send_lock = threading.Lock()  # orders the samples of each send
        self._in_force: Command | None = None
        self._v_sensed: float | None = None
        self._v_sensed_ns: int | None = None  # its measurement, gateway monotonic
        self._state_seq = 0
        self._sequence = 0
        self._gids = {typename: gid_of(key) for typename, key in self.keys.items()}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = _Counters()
        self._mono: Callable[[], int] = time.monotonic_ns
        self._wall: Callable[[], int] = time.time_ns

    # -- Adapter ---------------------------------------------------------------------------
    def start(self, port: GatewayPort) -> None:
        self._port = port
        session = self._session.open()
        for typename in INPUTS:
            self._publishers[typename] = session.declare_publisher(
                self.keys[typename],
                express=True,
                priority=zenoh.Priority.REAL_TIME,
                # DROP: a stalled link never stalls the decision path; PX4 gets the
                # next stream sample 1/stream_hz later, or brakes on offboard loss.
                congestion_control=zenoh.CongestionControl.DROP,
            )
        self._subscriber = session.declare_subscriber(
            self.keys[VEHICLE_ODOMETRY], self._on_odometry
        )
        self._thread = threading.Thread(target=self._run, name="roverguard-px4-zenoh", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for entity in [self._subscriber, *self._publishers.values()]:
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self._publishers.clear()
        self._subscriber = None
        self._session.close()

    def send_command(self, command: Command) -> None:
        """The command is in force from now on: sent at once, then streamed."""
        with self._lock:
            self._in_force = command
        self._send(self._mono())
        self.counters.sent += 1

    def send_decision(self, record: DecisionRecord) -> None:
        """Decisions are not sent to PX4 (the decision log and [zenoh] have them)."""

    def report(self) -> dict[str, object]:
        report: dict[str, object] = dict(vars(self.counters))
        report["clock_resets"] = self._clock.resets
        report["command"] = self.command_state()
        return report

    def command_state(self) -> str:
        with self._lock:
            command = self._in_force
        if command is None:
            return "none"
        return "expired" if self._mono() >= command.valid_until_ns else "in_force"

    # -- out -------------------------------------------------------------------------------
    def setpoint_now(self, now_ns: int) -> tuple[float, float, bool]:
        """(speed m/s, yaw rate rad/s clockwise, expired) the command in force stands
        for at ``now_ns``: its profile ``lead`` ahead and -k v_sensed; speed 0 and yaw
        rate 0 once it has expired or before the first."""
        with self._lock:
            command, v_sensed, v_sensed_ns = self._in_force, self._v_sensed, self._v_sensed_ns
        if command is None or now_ns >= command.valid_until_ns:
            return 0.0, 0.0, True
        sp = actuation_setpoint(
            command,
            now_ns,
            lead_ns=self._lead_ns,
            period_s=self._period_s,
            v_sensed=v_sensed,
            wp_speed=self._speed_cap,
            v_sensed_at_ns=v_sensed_ns,
        )
        return sp.vx, sp.yaw_rate, False

    def _send(self, now_ns: int) -> bool:
        """The four input samples for ``now_ns``; False when one could not be put."""
        speed, rate_cw, expired = self.setpoint_now(now_ns)
        if not (math.isfinite(speed) and math.isfinite(rate_cw)) or abs(rate_cw) > 3.4e38:
            speed, rate_cw = 0.0, 0.0  # float32 cannot carry it: stop instead
        wire = self.wire
        payloads = (
            (OFFBOARD_CONTROL_MODE, wire.offboard_control_mode()),
            (SPEED_SETPOINT, wire.speed_setpoint(speed)),
            (RATE_SETPOINT, wire.rate_setpoint(rate_cw)),
            (ATTITUDE_SETPOINT, wire.attitude_setpoint()),
        )
        ok = True
        with self._send_lock:
            wall = self._wall()
            for typename, payload in payloads:
                publisher = self._publishers.get(typename)
                if publisher is None:
                    return False
                self._sequence += 1
                attachment = Attachment(self._sequence, wall, self._gids[typename]).encode()
                try:
                    publisher.put(payload, attachment=attachment)
                except Exception:  # a closed session: counted, the stream goes on
                    self.counters.send_errors += 1
                    ok = False
        if expired:
            self.counters.expired_stops += 1
        return ok

    def _run(self) -> None:
        """The stream: the command in force every 1/stream_hz (PX4's offboard signal)."""
        next_ns = self._mono()
        while not self._stop.is_set():
            next_ns += self._stream_ns
            now = self._mono()
            if next_ns < now:  # a stall: do not burst to catch up
                next_ns = now
            self._stop.wait(max(0.0, (next_ns - now) / 1e9))
            if self._stop.is_set():
                return
            self._send(self._mono())
            self.counters.streamed += 1

    # -- in --------------------------------------------------------------------------------
    def _reject(self, error: str, raw: bytes | None) -> None:
        self.counters.rejected += 1
        port = self._port
        if port is not None:
            port.on_rejected_input("state", error, transport=self.name, raw=raw)

    def _on_odometry(self, sample: zenoh.Sample) -> None:
        port = self._port
        if port is None:
            return
        received = self._mono()
        self.counters.odometry += 1
        payload = sample.payload
        if len(payload) > MAX_PAYLOAD_BYTES:
            self._reject(f"at {sample.key_expr}: payload of {len(payload)} bytes", None)
            return
        raw = payload.to_bytes()
        try:
            odometry = self.wire.decode_odometry(raw)
            pose, v = state_from_vehicle_odometry(odometry)
        except (RosWireError, MavlinkError) as bad:
            self._reject(f"at {sample.key_expr}: {bad}", raw)
            return
        with self._lock:
            self._v_sensed, self._v_sensed_ns = v, None
        sent_ns = int(odometry.timestamp) * 1_000
        measured_ns = int(odometry.timestamp_sample) * 1_000
        if measured_ns > sent_ns or measured_ns <= 0:
            self._reject(
                f"VehicleOdometry timestamp_sample {odometry.timestamp_sample} us is after "
                f"its timestamp {odometry.timestamp} us (or zero)",
                raw,
            )
            return
        self._clock.observe(sent_ns, received)
        mapped = self._clock.to_mono(measured_ns, received)
        if mapped is None:  # cannot happen after observe; kept for the type
            self.counters.untimed += 1
            return
        mono, error = mapped
        # Whole microseconds: the true time is in the microsecond after the stamp.
        mono += TIMESTAMP_RESOLUTION_NS // 2
        error += TIMESTAMP_RESOLUTION_NS // 2
        if mono - error > received:
            self.counters.bad_stamp += 1
            self._clock.reset()
            self._reject(
                f"VehicleOdometry stamped {(mono - received) / 1e6:.1f} ms after its receipt "
                "by the clock mapping (PX4 rebooted?): mapping dropped",
                raw,
            )
            return
        with self._lock:
            self._v_sensed_ns = mono  # the reading is carried to each send from here
        self._state_seq += 1
        wall_minus_mono = self._wall() - self._mono()
        try:
            state = StateSample(
                vehicle=self._vehicle_id,
                seq=self._state_seq,
                stamp_ns=max(0, mono + wall_minus_mono),
                east=pose.east,
                north=pose.north,
                psi=pose.psi,
                v=v,
                pos_err=self.config.pos_err_m,
                v_err=self.config.v_err_mps,
                stamp_err_ns=min(MAX_STAMP_ERR_NS, max(0, error)),
            )
        except (msgspec.ValidationError, ValueError) as invalid:  # e.g. a position out of range
            self._reject(f"VehicleOdometry: {invalid}", raw)
            return
        self.counters.states += 1
        port.on_state(state, transport=self.name)
