"""The MAVLink bridge: the gateway sits between an offboard controller and the vehicle.

Two links (pymavlink connections): ``controller`` -- the untrusted offboard program
(MAVSDK, MAVROS, a script) connects here as if to the vehicle -- and ``vehicle`` -- the
flight controller (ArduPilot Rover or a PX4 rover, UDP or serial). One receive thread per
link; ``close()`` stops and joins both. The bridge decides nothing about safety: it maps,
routes and counts (adapters/base.py).

Vehicle -> controller: every valid frame is relayed unchanged. LOCAL_POSITION_NED with
the latest ATTITUDE (or ODOMETRY) from the vehicle's autopilot component also becomes a
StateSample for ``port.on_state`` (mapping in adapters/mavlink_mapping.py). The vehicle's
system id is configured or learned from its first autopilot HEARTBEAT.

Controller -> vehicle: ``route_controller_message`` (adapters/mavlink_mapping.py) gives
each message one verdict:

- relay: harmless (HEARTBEAT, requests, time sync, arming, a mode change to GUIDED /
  HOLD / OFFBOARD, ...): forwarded unchanged;
- setpoint: SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET mapped to a Setpoint
  (k, a) naming ``port.current_waypoint()``, stamped with the receipt wall time, and
  handed to ``port.on_setpoint``; anything unmappable (position targets, GLOBAL_INT,
  reverse, turning in place, ...) goes to ``port.on_malformed_setpoint``. A setpoint is
  never forwarded: the vehicle gets only what the gateway sends back (below);
- block: anything else that can move the vehicle unchecked -- MANUAL_CONTROL,
  RC_CHANNELS_OVERRIDE, SET_ACTUATOR_CONTROL_TARGET, HIL_* controls, mode changes to
  other modes, missions and guided waypoints, PARAM_SET, FTP / SERIAL_CONTROL, sensor
  injection (GPS_INPUT, VISION_*, ODOMETRY, ...), every COMMAND_LONG / COMMAND_INT not on
  a short allowlist (DO_SET_SERVO, DO_SET_ACTUATOR, DO_REPOSITION, NAV_*, DO_CHANGE_SPEED,
  DO_MOTOR_TEST, ...; the full lists are in the mapping module): dropped, counted,
  reported as a malformed setpoint (so the gateway brakes), and a command is answered
  with COMMAND_ACK DENIED;
- filter: not ours (a controller system id off the allowlist, motion addressed to
  another system) or unknown / undecodable: dropped and counted.

Gateway -> vehicle: ``send_command`` turns every command (accepted or fallback) into
SET_POSITION_TARGET_LOCAL_NED, velocity + yaw rate (mask 1511), target = the vehicle's
system id: forward speed ``command.v_target``, yaw rate ``-k v_target`` (clockwise). In
MAV_FRAME_BODY_NED by default, since ArduPilot Rover reads a negative vx as reverse in
every frame; ``command_frame = "local_ned"`` sends the velocity along the sensed heading.
Accepted setpoints are re-encoded this way too, never forwarded as received, so what
reaches the vehicle is exactly the checked (k, a).
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from dataclasses import dataclass, fields
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # pymavlink reads it at import and at set_dialect

import msgspec
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.base import GatewayPort
from roverguard.adapters.mavlink_mapping import (
    MavlinkError,
    MessageFacts,
    RoutePolicy,
    Sensed,
    Verdict,
    map_attitude_target,
    map_position_target_local_ned,
    route_controller_message,
    state_from_local_position,
    state_from_odometry,
    velocity_setpoint,
)
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import LinkCounters, MavlinkConfig, MavlinkStatus
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord

__all__ = ["MavlinkBridge", "MavlinkError", "bound_port", "open_link"]

DIALECT = "ardupilotmega"
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_STATE_ACTIVE = 4
MAV_RESULT_DENIED = 2


def open_link(
    connection: str, *, baud: int = 115200, source_system: int = 255, source_component: int = 0
) -> Any:
    """A pymavlink connection on the ``ardupilotmega`` dialect, MAVLink 2."""
    try:
        return mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            dialect=DIALECT,
            autoreconnect=False,
        )
    except (OSError, ValueError) as error:
        raise MavlinkError(f"mavlink: cannot open {connection!r}: {error}") from error


def bound_port(link: Any) -> int | None:
    """The local UDP/TCP port a connection is bound to (udpin:...:0 picks a free one)."""
    sock = getattr(link, "port", None)
    if sock is None or not hasattr(sock, "getsockname"):
        return None
    try:
        return int(sock.getsockname()[1])
    except OSError:
        return None


class _Writer:
    """A file-like ``write`` for pymavlink's encoder, serialised by the link's lock."""

    def __init__(self, link: Any) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link.write(buf)


@dataclass
class _Counters:
    received: int = 0
    relayed: int = 0
    setpoints: int = 0
    mapped: int = 0
    rejected: int = 0
    blocked: int = 0
    filtered: int = 0
    states: int = 0
    sent: int = 0
    unsent: int = 0

    def snapshot(self) -> LinkCounters:
        return LinkCounters(**{f.name: getattr(self, f.name) for f in fields(self)})


def _facts(msg: Any) -> MessageFacts:
    """What routing needs of a pymavlink message."""
    name = str(msg.get_type())
    target = getattr(msg, "target_system", None)
    command = getattr(msg, "command", None) if name in ("COMMAND_LONG", "COMMAND_INT") else None
    params: tuple[float, ...] = ()
    if command is not None:
        params = tuple(float(getattr(msg, f"param{i}", math.nan)) for i in range(1, 5))
    custom_mode = int(msg.custom_mode) if name == "SET_MODE" else None
    return MessageFacts(
        name=name,
        src_system=int(msg.get_srcSystem()),
        target_system=None if target is None else int(target),
        command=None if command is None else int(command),
        params=params,
        custom_mode=custom_mode,
    )


class MavlinkBridge:
    """The MAVLink adapter (adapters.base.Adapter): see the module docstring."""

    name = "mavlink"

    def __init__(
        self, config: MavlinkConfig, engine: EngineConfig, *, transport: str = "mavlink"
    ) -> None:
        """``engine`` gives the vehicle id the Setpoints and StateSamples carry and the
        model's A, B, T for the mapping."""
        self.config = config
        self.params: ModelParams = engine.params
        self.transport = transport
        self._vehicle_id: str = engine.vehicle
        self._port: GatewayPort | None = None
        self._controller: Any = None
        self._vehicle: Any = None
        self._controller_lock = threading.Lock()
        self._vehicle_lock = threading.Lock()
        self._counters_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._controller_counters = _Counters()
        self._vehicle_counters = _Counters()
        self._vehicle_system_id: int | None = config.vehicle_system_id
        self._vehicle_autopilot: int | None = None
        self._attitude: tuple[float, int] | None = None  # (yaw, receipt monotonic ns)
        self._setpoint_seq = 0
        self._state_seq = 0
        self._started_ns = time.monotonic_ns()
        self._next_heartbeat_ns = 0
        self._gateway_mav: Any = None  # encoder for our own frames on the vehicle link
        self.decisions = 0

    # -- Adapter ---------------------------------------------------------------------------
    def start(self, port: GatewayPort) -> None:
        """Open both links and start one receive thread each."""
        if self._threads:
            raise MavlinkError("mavlink: bridge already started")
        self._port = port
        cfg = self.config
        self._vehicle = open_link(
            cfg.vehicle,
            baud=cfg.baud,
            source_system=cfg.gateway_system_id,
            source_component=cfg.gateway_component_id,
        )
        try:
            self._controller = open_link(
                cfg.controller,
                baud=cfg.baud,
                source_system=cfg.gateway_system_id,
                source_component=cfg.gateway_component_id,
            )
        except MavlinkError:
            self._vehicle.close()
            raise
        self._gateway_mav = mavlink2.MAVLink(
            _Writer(self._vehicle),
            srcSystem=cfg.gateway_system_id,
            srcComponent=cfg.gateway_component_id,
        )
        self._send_heartbeat()
        for name, target in (("vehicle", self._run_vehicle), ("controller", self._run_controller)):
            thread = threading.Thread(target=target, name=f"roverguard-mavlink-{name}", daemon=True)
            self._threads.append(thread)
            thread.start()

    def close(self) -> None:
        """Stop and join the receive threads, then close both links."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for link in (self._controller, self._vehicle):
            if link is not None:
                with contextlib.suppress(OSError):
                    link.close()

    def send_command(self, command: Command, record: DecisionRecord) -> None:
        """The checked command (or fallback) to the vehicle as a velocity setpoint.
        Called under the gateway's lock: reads ``latest_state`` only (lock-free)."""
        target = self._vehicle_system_id
        if target is None or self._gateway_mav is None:
            self._count(self._vehicle_counters, "unsent")
            return
        yaw: float | None = None
        if self.config.command_frame == "local_ned" and self._port is not None:
            state = self._port.latest_state()
            if state is not None:
                yaw = math.pi / 2.0 - state.psi
        sp = velocity_setpoint(command, self.config.command_frame, yaw)
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            self._boot_ms(),
            target,
            self.config.vehicle_component_id,
            sp.coordinate_frame,
            sp.type_mask,
            0.0,
            0.0,
            0.0,
            sp.vx,
            sp.vy,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            sp.yaw_rate,
        )
        with self._vehicle_lock:
            self._gateway_mav.send(msg)
        self._count(self._vehicle_counters, "sent")

    def send_decision(self, record: DecisionRecord) -> None:
        """Decisions are not sent over MAVLink (the decision log has them); counted."""
        self.decisions += 1

    # -- status ----------------------------------------------------------------------------
    def status(self) -> MavlinkStatus:
        with self._counters_lock:
            return MavlinkStatus(
                controller=self._controller_counters.snapshot(),
                vehicle=self._vehicle_counters.snapshot(),
                vehicle_system_id=self._vehicle_system_id,
                vehicle_autopilot=self._vehicle_autopilot,
                running=bool(self._threads) and not self._stop.is_set(),
            )

    @property
    def controller_port(self) -> int | None:
        """The local port of the controller link (for ``udpin:127.0.0.1:0``)."""
        return None if self._controller is None else bound_port(self._controller)

    @property
    def vehicle_system_id(self) -> int | None:
        return self._vehicle_system_id

    # -- receive loops ---------------------------------------------------------------------
    def _receive(self, link: Any, counters: _Counters) -> Any:
        try:
            msg = link.recv_match(blocking=True, timeout=self.config.recv_timeout_s)
        except (OSError, ValueError):  # a closed socket at shutdown, a serial hiccup
            if not self._stop.is_set():
                self._count(counters, "filtered")
                time.sleep(self.config.recv_timeout_s)
            return None
        if msg is not None:
            self._count(counters, "received")
        return msg

    def _run_vehicle(self) -> None:
        while not self._stop.is_set():
            msg = self._receive(self._vehicle, self._vehicle_counters)
            if time.monotonic_ns() >= self._next_heartbeat_ns:
                self._send_heartbeat()
            if msg is None:
                continue
            try:
                self._on_vehicle_message(msg)
            except Exception:  # one bad frame must not stop the link
                self._count(self._vehicle_counters, "filtered")

    def _run_controller(self) -> None:
        while not self._stop.is_set():
            msg = self._receive(self._controller, self._controller_counters)
            if msg is None:
                continue
            try:
                self._on_controller_message(msg)
            except Exception as error:  # fail closed: an unexpected error is malformed
                self._count(self._controller_counters, "rejected")
                self._malformed(f"internal error handling {msg.get_type()}: {error!r}", msg)

    # -- vehicle side ----------------------------------------------------------------------
    def _on_vehicle_message(self, msg: Any) -> None:
        name = msg.get_type()
        if name == "BAD_DATA" or name.startswith("UNKNOWN"):
            self._count(self._vehicle_counters, "filtered")
            return
        with self._controller_lock:
            self._controller.write(bytes(msg.get_msgbuf()))
        self._count(self._vehicle_counters, "relayed")
        src = int(msg.get_srcSystem())
        if name == "HEARTBEAT" and self._vehicle_system_id is None:
            is_autopilot = msg.autopilot != MAV_AUTOPILOT_INVALID and msg.type != MAV_TYPE_GCS
            if is_autopilot and msg.get_srcComponent() == self.config.vehicle_component_id:
                self._vehicle_system_id = src
        if src != self._vehicle_system_id:
            return
        if msg.get_srcComponent() != self.config.vehicle_component_id:
            return
        if name == "HEARTBEAT":
            self._vehicle_autopilot = int(msg.autopilot)
        elif name == "ATTITUDE":
            self._attitude = (float(msg.yaw), time.monotonic_ns())
        elif name == "LOCAL_POSITION_NED" and self.config.state_source == "local_position_ned":
            attitude = self._attitude
            max_age_ns = self.config.max_attitude_age_s * 1e9
            if attitude is None or time.monotonic_ns() - attitude[1] > max_age_ns:
                self._rejected_input("state", "LOCAL_POSITION_NED without a fresh ATTITUDE", msg)
                return
            try:
                pose, v = state_from_local_position(msg.x, msg.y, msg.vx, msg.vy, attitude[0])
            except MavlinkError as error:
                self._rejected_input("state", str(error), msg)
                return
            self._state(pose.east, pose.north, pose.psi, v)
        elif name == "ODOMETRY" and self.config.state_source == "odometry":
            try:
                pose, v = state_from_odometry(
                    msg.frame_id, msg.child_frame_id, msg.x, msg.y, msg.q, msg.vx, msg.vy
                )
            except MavlinkError as error:
                self._rejected_input("state", str(error), msg)
                return
            self._state(pose.east, pose.north, pose.psi, v)

    def _state(self, east: float, north: float, psi: float, v: float) -> None:
        assert self._port is not None
        self._state_seq += 1
        sample = StateSample(
            vehicle=self._vehicle_id,
            seq=self._state_seq,
            stamp_ns=time.time_ns(),
            east=east,
            north=north,
            psi=psi,
            v=v,
            pos_err=self.config.pos_err_m,
            v_err=self.config.v_err_mps,
        )
        self._count(self._vehicle_counters, "states")
        self._port.on_state(sample, transport=self.transport)

    def _send_heartbeat(self) -> None:
        self._next_heartbeat_ns = time.monotonic_ns() + round(self.config.heartbeat_period_s * 1e9)
        msg = mavlink2.MAVLink_heartbeat_message(
            MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3
        )
        with self._vehicle_lock:
            self._gateway_mav.send(msg)

    # -- controller side -------------------------------------------------------------------
    def _policy(self) -> RoutePolicy:
        cfg = self.config
        return RoutePolicy(
            controller_system_ids=frozenset(cfg.controller_system_ids),
            vehicle_system_id=self._vehicle_system_id,
            allowed_custom_modes=frozenset(cfg.allowed_custom_modes),
            relay_extra=frozenset(cfg.relay_extra),
        )

    def _on_controller_message(self, msg: Any) -> None:
        received_ns = time.time_ns()
        counters = self._controller_counters
        route = route_controller_message(_facts(msg), self._policy())
        if route.verdict is Verdict.RELAY:
            with self._vehicle_lock:
                self._vehicle.write(bytes(msg.get_msgbuf()))
            self._count(counters, "relayed")
        elif route.verdict is Verdict.FILTER:
            self._count(counters, "filtered")
            self._rejected_input("controller", f"filtered: {route.reason}", msg)
        elif route.verdict is Verdict.BLOCK:
            self._count(counters, "blocked")
            self._malformed(f"blocked: {route.reason}", msg)
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                self._deny(msg)
        else:
            self._count(counters, "setpoints")
            self._on_setpoint(msg, received_ns)

    def _on_setpoint(self, msg: Any, received_ns: int) -> None:
        port = self._port
        assert port is not None
        try:
            setpoint = self._map(msg, port, received_ns)
        except MavlinkError as error:
            self._count(self._controller_counters, "rejected")
            self._malformed(str(error), msg)
            return
        self._count(self._controller_counters, "mapped")
        port.on_setpoint(setpoint, transport=self.transport, raw=bytes(msg.get_msgbuf()))

    def _map(self, msg: Any, port: GatewayPort, received_ns: int) -> Setpoint:
        name = msg.get_type()
        if name == "SET_POSITION_TARGET_GLOBAL_INT":
            raise MavlinkError(f"{name}: global targets are not accepted (position or frame)")
        if self._vehicle_system_id is None:
            raise MavlinkError(f"{name}: the vehicle's system id is not known yet (no HEARTBEAT)")
        state = port.latest_state()
        if state is None:
            raise MavlinkError(f"{name}: no sensed state yet (heading and speed are needed)")
        sensed = Sensed(yaw=math.pi / 2.0 - state.psi, v=state.v)
        cfg = self.config
        if name == "SET_POSITION_TARGET_LOCAL_NED":
            intent = map_position_target_local_ned(msg, sensed, self.params, cfg.heading_gain)
        else:
            intent = map_attitude_target(msg, sensed, self.params, cfg.wp_speed, cfg.heading_gain)
        self._setpoint_seq += 1
        try:
            return Setpoint(
                vehicle=self._vehicle_id,
                seq=self._setpoint_seq,
                stamp_ns=received_ns,
                waypoint=port.current_waypoint(),
                k=intent.k,
                a=intent.a,
            )
        except (msgspec.ValidationError, ValueError) as error:
            raise MavlinkError(f"{name}: {error}") from error

    def _malformed(self, error: str, msg: Any) -> None:
        if self._port is not None:
            self._port.on_malformed_setpoint(
                error, transport=self.transport, raw=bytes(msg.get_msgbuf())
            )

    def _rejected_input(self, channel: str, error: str, msg: Any) -> None:
        hook = getattr(self._port, "on_rejected_input", None)
        if hook is not None:
            hook(channel, error, transport=self.transport, raw=bytes(msg.get_msgbuf()))

    def _deny(self, msg: Any) -> None:
        """COMMAND_ACK DENIED to the controller, as if from the vehicle."""
        vehicle = self._vehicle_system_id
        if vehicle is None:
            return
        mav = mavlink2.MAVLink(
            _Writer(self._controller),
            srcSystem=vehicle,
            srcComponent=self.config.vehicle_component_id,
        )
        ack = mavlink2.MAVLink_command_ack_message(
            int(msg.command), MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        with self._controller_lock:
            mav.send(ack)

    # -- helpers ---------------------------------------------------------------------------
    def _count(self, counters: _Counters, name: str) -> None:
        with self._counters_lock:
            setattr(counters, name, getattr(counters, name) + 1)

    def _boot_ms(self) -> int:
        return ((time.monotonic_ns() - self._started_ns) // 1_000_000) % 2**32
