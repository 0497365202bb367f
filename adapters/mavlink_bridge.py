"""The MAVLink bridge: the gateway sits between an offboard controller and the vehicle.

Two links (pymavlink connections): ``controller`` -- the untrusted offboard program
(MAVSDK, MAVROS, a script) connects here as if to the vehicle -- and ``vehicle`` -- the
flight controller (ArduPilot Rover or a PX4 rover, UDP or serial). One receive thread
serves both links (mavlink-router's event loop): it waits on both, reads everything the
controller has sent first, then one read from the vehicle, and again -- so a setpoint
never waits for the vehicle's state to be processed by another thread holding the
interpreter lock, and a flooding controller cannot starve the vehicle's state (at most
``CONTROLLER_BURST`` controller reads per vehicle read). ``close()`` stops and joins it.
The bridge decides nothing about safety: it maps, routes and counts (adapters/base.py).

Vehicle -> controller: every valid frame is relayed unchanged (but the answers to the
bridge's own TIMESYNC requests). The vehicle's system id is configured or learned from
its first autopilot HEARTBEAT.

Vehicle time (issue 12, B.5; docs/model.md "Plant monitor": t is the time since the decision
at which the state was measured): a state is stamped with the time the vehicle measured
it, not with its receipt. The bridge sends TIMESYNC requests (at once when the vehicle
is known, then every ``timesync_period_s``) and maps the vehicle's clock to its own from
the round trips (``VehicleClock`` in adapters/mavlink_mapping.py): the error bound is
half the round trip plus tc1's resolution, growing by ``clock_drift_ppm``. Until the
vehicle has answered, no state is passed on (counted ``untimed``; the status says so).
LOCAL_POSITION_NED is paired with the ATTITUDE of the same ``time_boot_ms`` (or the
nearest within ``max_attitude_age_s``, the gap added to the error: ``AttitudePairer``);
ODOMETRY carries its own ``time_usec``. The StateSample's ``stamp_ns`` is that time on
the wall clock, ``stamp_err_ns`` its error bound (StateSample; the engine adds it to the
state's age). A stamp later than its receipt by more than the bound proves the mapping
wrong (a vehicle reboot): the state is rejected and the estimate dropped.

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
  DO_MOTOR_TEST, ...; the full lists are in the mapping module): dropped, counted as
  blocked and reported as a rejected input -- it never reaches the vehicle, so it cannot
  move it and the gateway does not brake for it (a setpoint it cannot map does make it
  brake) -- and answered where the sender waits: COMMAND_LONG / COMMAND_INT and SET_MODE
  with COMMAND_ACK DENIED, PARAM_SET with the parameter's current value (a
  PARAM_REQUEST_READ to the vehicle, whose PARAM_VALUE is relayed back), PARAM_EXT_SET
  with PARAM_EXT_ACK FAILED, FTP with a NAK;
- filter: not ours (a controller system or component id off its allowlist, motion
  addressed to another system) or unknown / undecodable: dropped and counted.

Ground station notices: STATUSTEXT on the controller link (as from the vehicle's
autopilot, "roverguard: ..."), at most one per kind every ``statustext_interval_s``, when
guarding starts (the first state passed on) or stops (shutdown, the vehicle link lost),
a fallback begins or ends, or something is blocked (``announce``).

Vehicle link supervision: a read or write error on a serial or TCP vehicle link, or no
valid frame for ``vehicle_silence_s``, loses the link: it is said (log warning, status
``vehicle_link`` and notes, STATUSTEXT), the vehicle's clock mapping is dropped, and a
serial or TCP link is closed and reopened every ``reconnect_period_s``. The engine gets
no state meanwhile, so it brakes. When the link is back, the bridge commands a stop
until a command decided after the first state read on the new link (``_held_back``):
a fallback decided on the old state would ask for the speed the vehicle had then.

Mode changes: SET_MODE's custom_mode, and MAV_CMD_DO_SET_MODE's param2 on ArduPilot or
(main << 16 | sub << 24) from param2 / param3 on PX4 (the vehicle's HEARTBEAT says
which), must be on ``allowed_custom_modes`` (default: Rover HOLD and GUIDED, PX4 OFFBOARD
and HOLD -- what MAVSDK's offboard start / stop ask for).

Gateway -> vehicle: the command in force (issue 12, A.1 / A.2 / A.4; the execution
contract of schemas/messages.py Command). ``send_command`` makes a command (accepted or
fallback) the one in force and sends it at once; the bridge then re-sends it at each
vehicle state it reads (LOCAL_POSITION_NED / ODOMETRY) and, when states are late, from
its receive loop at least every T/2, as the speed-target actuator (ArduPilot GUIDED)
must execute it at that moment: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED,
velocity (vz = 0) + yaw rate (mask 1479), target = the vehicle's system id, forward
speed = the profile v(t) = max(0, v_basis + a (t - decided_ns)) at t = now +
``command_lead_s`` (never above ``wp_speed``), yaw rate = -k v_sensed (clockwise; the
speed just read), so the curvature driven is the checked k whatever the speed, a
fallback's target falls at its braking rate instead of holding, and near v = 0 the
turn rate is near 0 (``actuation_setpoint`` says how far the lead lets the target
err). Once the command in force has expired (``valid_until_ns``) with no new one, the
bridge commands a stop (speed 0, yaw rate 0) every cycle until a new command arrives,
counted (``expired_stops``), with the status saying so: ArduPilot would hold a guided
target for 3 s. Accepted setpoints are re-encoded this way too, never forwarded as
received. A command's first frame echoes the time_boot_ms of the setpoint it answers
(so the vehicle side can correlate); every other frame carries the bridge's clock.

Autopilot profiles (issue 14; adapters/autopilot_profile.py, ``[mavlink] autopilot``):
the autopilot's HEARTBEAT must be the configured autopilot's (default ``ardupilot-rover``:
ArduPilot, a ground rover); for ArduPilot the bridge reads the parameters that bound
execution (PARAM_REQUEST_READ by name, again every ``param_retry_s`` while any is
missing; every PARAM_VALUE the autopilot sends later, as after a ground station's
PARAM_SET, is read too) and hands their limits to the gateway (``on_vehicle_limits``,
optional on the port: engine rule 7a). While the profile refuses -- no HEARTBEAT, the
wrong autopilot, parameters unknown, ATC_DECEL_MAX below B, WP_SPEED below
``wp_speed`` -- every setpoint goes to the gateway as malformed, "not guarding: <why>"
(the fallback brakes; the log keeps why), and a refusal that ends guarding is said at
once, without waiting for a setpoint. ``generic`` checks nothing.

Speed cap (issue 12, A.3): the bridge caps at ``wp_speed`` (ArduPilot's WP_SPEED), so
the engine must check commands with the same cap: ``check_speed_cap`` says why not;
the bridge refuses to be built when the engine has a cap that differs, and reports
``speed_cap_checked = False`` when the engine has none.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import math
import os
import select
import stat
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

os.environ.setdefault("MAVLINK20", "1")  # pymavlink reads it at import and at set_dialect

import msgspec
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters import px4_mavlink
from roverguard.adapters.autopilot_profile import ProfileGate
from roverguard.adapters.base import GatewayPort, resend_interval_ns
from roverguard.adapters.mavlink_mapping import (
    MASK_COMMAND,
    MAV_FRAME_BODY_NED,
    MOTION_MESSAGES,
    SETPOINT_MESSAGES,
    AttitudePairer,
    MavlinkError,
    MessageFacts,
    Pairing,
    PositionReading,
    RoutePolicy,
    Sensed,
    VehicleClock,
    Verdict,
    actuation_target,
    map_attitude_target,
    map_position_target_local_ned,
    route_controller_message,
    state_from_local_position,
    state_from_odometry,
)
from roverguard.adapters.mavlink_parse import frame_crc, parse_datagram
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import LinkCounters, MavlinkConfig, MavlinkStatus
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord

__all__ = [
    "MavlinkBridge",
    "MavlinkError",
    "Signer",
    "bound_port",
    "check_speed_cap",
    "encode_frame",
    "load_signing_key",
    "open_link",
    "reframe",
    "require_signatures",
    "signature_failure",
    "signing_timestamp_now",
]

logger = logging.getLogger("roverguard.mavlink")

DIALECT = "ardupilotmega"
logger = logging.getLogger("roverguard")
CONTROLLER_BURST = 64
"""Controller reads per vehicle read: a flood from the controller delays the vehicle's
state by at most this many messages (then the state goes stale and the gateway brakes)."""
POLL_WITHOUT_FD_S = 0.001
"""Poll period for a link without a file descriptor to wait on."""
_SPTL = mavlink2.MAVLink_set_position_target_local_ned_message
FLOAT32_MAX = 3.4028234663852886e38  # the largest value a MAVLink float field carries
MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_STATE_ACTIVE = 4
MAV_RESULT_DENIED = 2
MAV_SEVERITY_NOTICE = 5
MSG_ID_SET_MODE = 11  # ArduPilot acks SET_MODE with COMMAND_ACK(command = 11)
PARAM_ACK_FAILED = 2
FTP_OPCODE_NAK = 129
FTP_ERROR_FAIL = 1
MAV_AUTOPILOT_PX4 = 12
BOOT_MS_RESOLUTION_NS = 1_000_000  # time_boot_ms: whole ms (truncated)
TIME_USEC_RESOLUTION_NS = 1_000  # ODOMETRY time_usec: whole us
MAX_STAMP_ERR_NS = 10**12  # StateSample.stamp_err_ns's bound


def check_speed_cap(engine_cap: float, wp_speed: float) -> str | None:
    """Why the bridge's speed cap and the engine's disagree (None: they agree).

    The bridge never sends a speed above ``wp_speed`` (and ArduPilot Rover clamps its
    guided speed to its WP_SPEED, which ``wp_speed`` must equal): a command whose
    profile passes it is executed slower than it was checked -- a different (k, a),
    and a waypoint's vl may be missed. The engine checks and sends commands as an
    actuator with a cap of ``speed_cap_mps`` executes them; the two must be the same
    number (issue 12, A.3). ``engine_cap`` 0 means the engine assumes no cap."""
    if engine_cap == wp_speed:
        return None
    engine = "no cap (0)" if engine_cap == 0.0 else f"{engine_cap} m/s"
    return (
        f"mavlink: `wp_speed` ({wp_speed} m/s) caps every speed the bridge sends, but "
        f"the engine checks commands with `engine.speed_cap_mps` = {engine}: set "
        f"`engine.speed_cap_mps = {wp_speed}` (and the vehicle's WP_SPEED to the same)"
    )


# -- MAVLink 2 signing -------------------------------------------------------------------
MAVLINK_STX_V1 = 0xFE
MAVLINK_STX_V2 = 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13  # link id (1), timestamp (6), signature (6)
SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00:00 UTC; timestamps count 10 us from it
NEW_STREAM_LAG = 6_000_000  # a new stream may be one minute behind (pymavlink, the spec)
KEY_BYTES = 32


def signing_timestamp_now() -> int:
    """Now, in MAVLink signing's units (10 microseconds since 2015-01-01 UTC)."""
    return max(0, (time.time_ns() // 10_000) - SIGNING_EPOCH_S * 100_000)


def load_signing_key(path: Path | str, what: str = "signing key file") -> bytes:
    """A 32-byte MAVLink 2 signing key from ``path``: 32 raw bytes, or 64 hex digits
    (whitespace around them ignored). Refused, as ssh refuses a private key: a file that
    is not regular, or that group or others may read, write or execute; an all-zero key
    (MAVLink's "signing off")."""
    resolved = Path(path)
    try:
        info = resolved.stat()
        if not stat.S_ISREG(info.st_mode):
            raise MavlinkError(f"mavlink: {what} {resolved}: not a regular file")
        if info.st_mode & 0o077:
            raise MavlinkError(
                f"mavlink: {what} {resolved}: permissions {stat.S_IMODE(info.st_mode):04o} "
                "are too open (group or others may access it); run chmod 600 on it"
            )
        data = resolved.read_bytes()
    except OSError as error:
        raise MavlinkError(f"mavlink: {what} {resolved}: cannot read: {error.strerror}") from None
    key: bytes | None = None
    if len(data) == KEY_BYTES:
        key = data
    else:
        text = data.strip()
        if len(text) == 2 * KEY_BYTES:
            with contextlib.suppress(ValueError):
                key = bytes.fromhex(text.decode("ascii"))
    if key is None:
        raise MavlinkError(
            f"mavlink: {what} {resolved}: must hold a 32-byte key (32 raw bytes or 64 hex "
            f"digits), got {len(data)} bytes"
        )
    if not any(key):
        raise MavlinkError(f"mavlink: {what} {resolved}: an all-zero key turns signing off")
    return key


class Signer:
    """One link's outgoing signing state: key, link id and the last timestamp used
    (wall clock in 10 us units, strictly increasing). Not thread-safe: the link's lock."""

    def __init__(self, key: bytes, link_id: int) -> None:
        self.key = key
        self.link_id = link_id
        self.timestamp = 0
        self.signed = 0

    def signature(self, frame: bytes) -> bytes:
        """The 13-byte signature block for an unsigned-length frame with the signed flag."""
        self.timestamp = max(self.timestamp + 1, signing_timestamp_now())
        block = struct.pack("<BQ", self.link_id, self.timestamp)[:7]
        self.signed += 1
        return block + hashlib.sha256(self.key + frame + block).digest()[:6]


_CRC = struct.Struct("<H")


def reframe(buf: bytes | bytearray, signer: Signer | None) -> bytes:
    """A received frame as it goes out on another link: header (sequence, system,
    component, message id) and payload unchanged; signed with ``signer`` (a MAVLink 1
    frame becomes MAVLink 2 to carry the signature), or without: a signature from the
    other link stripped, anything else byte for byte as received."""
    data = bytes(buf)
    if len(data) < 8:
        raise MavlinkError("mavlink: frame too short to relay")
    if data[0] == MAVLINK_STX_V1:
        if signer is None:
            return data
        length, seq, sysid, compid, msgid = data[1], data[2], data[3], data[4], data[5]
        payload = data[6 : 6 + length]
        compat = 0
    elif data[0] == MAVLINK_STX_V2:
        length, incompat, compat = data[1], data[2], data[3]
        if signer is None and not incompat & IFLAG_SIGNED:
            return data
        seq, sysid, compid = data[4], data[5], data[6]
        msgid = data[7] | (data[8] << 8) | (data[9] << 16)
        payload = data[10 : 10 + length]
    else:
        raise MavlinkError(f"mavlink: not a MAVLink frame (start byte 0x{data[0]:02x})")
    msg_type = mavlink2.mavlink_map.get(msgid)
    if msg_type is None:
        raise MavlinkError(f"mavlink: unknown message id {msgid}, not relayed")
    return encode_frame(msg_type, seq, sysid, compid, payload, signer, compat=compat, trim=False)


_HEADER_V2 = struct.Struct("<BBBBBBBHB")  # stx, len, incompat, compat, seq, sys, comp, id


def encode_frame(
    msg_type: Any,
    seq: int,
    src_system: int,
    src_component: int,
    payload: bytes,
    signer: Signer | None,
    *,
    compat: int = 0,
    trim: bool = True,
) -> bytes:
    """A MAVLink 2 frame of ``msg_type`` (a pymavlink message class: its id and CRC
    extra) around ``payload`` (wire order, e.g. packed with ``msg_type.unpacker``),
    signed with ``signer`` if given. ``trim``: drop trailing zero bytes of the payload,
    as MAVLink 2 senders do (pymavlink's ``_pack``); a relayed payload is kept as is."""
    length = len(payload)
    if trim:
        while length > 1 and payload[length - 1] == 0:
            length -= 1
        payload = payload[:length]
    msgid = msg_type.id
    flags = IFLAG_SIGNED if signer is not None else 0
    header = _HEADER_V2.pack(
        MAVLINK_STX_V2,
        length,
        flags,
        compat,
        seq,
        src_system,
        src_component,
        msgid & 0xFFFF,
        msgid >> 16,
    )
    frame = header + payload
    frame += _CRC.pack(frame_crc(frame, msg_type.crc_extra))
    if signer is not None:
        frame += signer.signature(frame)
    return frame


_SPTL_FRAME = struct.Struct(_HEADER_V2.format + _SPTL.unpacker.format.lstrip("<"))
"""A SET_POSITION_TARGET_LOCAL_NED frame up to its checksum: the MAVLink 2 header
(``_HEADER_V2``) and the payload (pymavlink's format for the message), in one pack."""
_SPTL_LEN = _SPTL_FRAME.size - _HEADER_V2.size
_SPTL_ID_LOW, _SPTL_ID_HIGH = _SPTL.id & 0xFFFF, _SPTL.id >> 16


def encode_velocity_frame(
    seq: int,
    src_system: int,
    src_component: int,
    time_boot_ms: int,
    vx: float,
    vy: float,
    yaw_rate: float,
    type_mask: int,
    target_system: int,
    target_component: int,
    coordinate_frame: int,
    signer: Signer | None,
) -> bytes:
    """The SET_POSITION_TARGET_LOCAL_NED frame the gateway sends (position, vz,
    accelerations and yaw 0): ``encode_frame(_SPTL, ...)`` of the payload packed with
    ``_SPTL.unpacker``, byte for byte (tests/test_mavlink_fast_path.py), in one pack --
    it goes out for every command. Its last payload byte is ``coordinate_frame``: when
    that is 0 the payload is trimmed, and ``encode_frame`` does it."""
    if coordinate_frame == 0:
        payload = _SPTL.unpacker.pack(
            time_boot_ms, 0.0, 0.0, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate,
            type_mask, target_system, target_component, coordinate_frame,
        )  # fmt: skip
        return encode_frame(_SPTL, seq, src_system, src_component, payload, signer)
    frame = _SPTL_FRAME.pack(
        MAVLINK_STX_V2, _SPTL_LEN, IFLAG_SIGNED if signer is not None else 0, 0,
        seq, src_system, src_component, _SPTL_ID_LOW, _SPTL_ID_HIGH,
        time_boot_ms, 0.0, 0.0, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate,
        type_mask, target_system, target_component, coordinate_frame,
    )  # fmt: skip
    frame += _CRC.pack(frame_crc(frame, _SPTL.crc_extra))
    if signer is not None:
        frame += signer.signature(frame)
    return frame


def require_signatures(link: Any, key: bytes) -> None:
    """Verify MAVLink 2 signatures on ``link``'s incoming frames (pymavlink's
    ``setup_signing``; outgoing frames are signed by ``reframe``, not by pymavlink).
    Every frame is still decoded -- the bridge drops those whose ``get_signed()`` is
    false, knowing their type -- and the signature is checked before the stream's
    timestamp moves (see the module docstring)."""
    link.setup_signing(
        key,
        sign_outgoing=False,
        allow_unsigned_callback=lambda _mav, _msg_id: True,
        initial_timestamp=signing_timestamp_now(),
        link_id=0,
    )
    mav = link.mav

    def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        signing = mav.signing
        block = bytes(msgbuf[-SIGNATURE_LEN:])
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, block[7:]):
            return False
        link_id = block[0]
        timestamp = int.from_bytes(block[1:7], "little")
        stream = (link_id, src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return False
        elif timestamp + NEW_STREAM_LAG < max(signing.timestamp, signing_timestamp_now()):
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    mav.check_signature = check_signature


def signature_failure(msg: Any, key: bytes) -> str | None:
    """Why a frame read on a signing link is not accepted (None: validly signed):
    "unsigned", "bad_signature" (wrong key, corrupted) or "replayed" (a valid signature
    whose timestamp is not newer than its stream's last)."""
    if msg.get_signed():
        return None
    buf = bytes(msg.get_msgbuf())
    if buf[0] != MAVLINK_STX_V2 or not buf[2] & IFLAG_SIGNED or len(buf) < SIGNATURE_LEN + 12:
        return "unsigned"
    expected = hashlib.sha256(key + buf[:-6]).digest()[:6]
    return "replayed" if hmac.compare_digest(expected, buf[-6:]) else "bad_signature"


_SIGNATURE_REASONS = {
    "unsigned": "unsigned frame (the link requires MAVLink 2 signing)",
    "bad_signature": "bad signature (wrong key or corrupted frame)",
    "replayed": "replayed frame (signature valid, timestamp not newer than the stream's last)",
}


def open_link(
    connection: str,
    *,
    baud: int = 115200,
    source_system: int = 255,
    source_component: int = 0,
    retries: int = 3,
) -> Any:
    """A pymavlink connection on the ``ardupilotmega`` dialect, MAVLink 2. ``retries``:
    TCP connection attempts, a second apart (pymavlink's; 0 = one attempt, no sleep)."""
    try:
        return mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            dialect=DIALECT,
            autoreconnect=False,
            retries=retries,
        )
    except (OSError, ValueError) as error:
        raise MavlinkError(f"mavlink: cannot open {connection!r}: {error}") from error


def reopenable(connection: str) -> bool:
    """Whether a lost link of this kind is closed and opened again: a serial device or
    a TCP connection (a UDP socket stays open; the peer's datagrams simply resume)."""
    return not connection.startswith(("udpin:", "udpout:", "udp:"))


def _raise_on_tcp_eof(link: Any) -> None:
    """pymavlink's TCP link reports a peer that closed (EOF, reset) by printing and
    returning no data when it may not reconnect: make both an OSError, so that the
    bridge sees the link lost (``MavlinkBridge._vehicle_lost``)."""
    if not isinstance(link, mavutil.mavtcp):
        return

    def eof() -> None:
        raise ConnectionResetError("TCP peer closed the connection")

    link.handle_eof = eof
    link.handle_disconnect = eof


SERIAL_WRITE_TIMEOUT_S = 0.02
"""A serial write waits at most this long for room in the line's buffer, then the frame
is dropped (pymavlink counts the port dead): a flight controller that stops reading
must not block the thread that sends the gateway's commands."""


def _bound_serial_writes(link: Any) -> None:
    """pyserial blocks a write until it is done, for ever by default: bound it."""
    if isinstance(link, mavutil.mavserial):
        link.port.write_timeout = SERIAL_WRITE_TIMEOUT_S


class _LinkDown:
    """The vehicle link while it is lost and not yet reopened: nothing to read or wait
    on; ``MavlinkBridge._vehicle_write`` drops (and counts) what would go to it."""

    fd = None
    first_byte = False

    def recv(self) -> bytes:
        return b""

    def write(self, buf: bytes) -> None:
        raise OSError("the vehicle link is down")

    def close(self) -> None:
        return None


LINK_DOWN = _LinkDown()


class _VehicleOutput:
    """The vehicle link as pymavlink's encoder writes to it: through the bridge, so a
    frame written while the link is down or failing is counted and the loss noticed."""

    def __init__(self, bridge: MavlinkBridge) -> None:
        self.bridge = bridge

    def write(self, buf: bytes) -> None:
        self.bridge._vehicle_write(bytes(buf))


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
    """A file-like ``write`` for pymavlink's encoder, serialised by the link's lock;
    signs each frame when the link has a key."""

    def __init__(self, link: Any, signer: Signer | None = None) -> None:
        self.link = link
        self.signer = signer

    def write(self, buf: bytes) -> None:
        self.link.write(buf if self.signer is None else reframe(buf, self.signer))


class _Counters:
    """A link's running counts; the field names are LinkCounters' (schemas/mavlink.py)."""

    def __init__(self) -> None:
        self.values: dict[str, int] = dict.fromkeys(LinkCounters.__struct_fields__, 0)

    def snapshot(self) -> LinkCounters:
        return LinkCounters(**self.values)


def _facts(msg: Any, name: str) -> MessageFacts:
    """What routing needs of a pymavlink message (``name``: its ``get_type()``)."""
    target = getattr(msg, "target_system", None)
    command = getattr(msg, "command", None) if name in ("COMMAND_LONG", "COMMAND_INT") else None
    params: tuple[float, ...] = ()
    if command is not None:
        params = tuple(float(getattr(msg, f"param{i}", math.nan)) for i in range(1, 5))
    custom_mode = int(msg.custom_mode) if name == "SET_MODE" else None
    return MessageFacts(  # positional, in the field order (cheaper than keywords)
        name,
        int(msg.get_srcSystem()),
        None if target is None else int(target),
        None if command is None else int(command),
        params,
        custom_mode,
        int(msg.get_srcComponent()),
    )


class MavlinkBridge:
    """The MAVLink adapter (adapters.base.Adapter): see the module docstring."""

    name = "mavlink"

    def __init__(
        self,
        config: MavlinkConfig,
        engine: EngineConfig,
        *,
        transport: str = "mavlink",
        base_dir: Path | str | None = None,
    ) -> None:
        """``engine`` gives the vehicle id the Setpoints and StateSamples carry and the
        model's A, B, T for the mapping. Signing key files are read here (before any
        link opens), relative paths against ``base_dir`` (the config file's folder;
        default the working directory); a bad key file raises MavlinkError."""
        self.config = config
        self._controller_key = self._key(config.controller_signing_key_file, "controller", base_dir)
        self._vehicle_key = self._key(config.vehicle_signing_key_file, "vehicle", base_dir)
        self._controller_signer = (
            None
            if self._controller_key is None
            else Signer(self._controller_key, config.controller_signing_link_id)
        )
        self._vehicle_signer = (
            None
            if self._vehicle_key is None
            else Signer(self._vehicle_key, config.vehicle_signing_link_id)
        )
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
        self._vehicle_custom_mode: int | None = None
        self._vehicle_type: int | None = None
        # A PX4 rover is not guarded over MAVLink (adapters/px4_mavlink.py): the reason,
        # from the profile at once or from the vehicle's HEARTBEAT.
        self._px4_refusal = px4_mavlink.px4_rover_refusal(config.autopilot, None, None)
        self._px4_refusal_logged = False
        self.hold_requests = 0
        # Vehicle time: TIMESYNC mapping, position/attitude pairing by time_boot_ms.
        self._clock = VehicleClock(drift_ppm=config.clock_drift_ppm)
        self._pairer = AttitudePairer(round(config.max_attitude_age_s * 1000))
        self._next_timesync_ns = 0
        # The command in force (the last one given to send_command), re-sent as the
        # actuator must execute it now; the actuation lock orders every write of it.
        self._actuation_lock = threading.Lock()
        self._in_force: Command | None = None
        self._expired = False
        self._last_actuation_ns = 0
        self._v_sensed: float | None = None  # the speed last read from the vehicle
        self._v_sensed_ns: int | None = None  # when it was measured (our mono clock)
        self._period_s = engine.params.T
        self._resend_ns = resend_interval_ns(engine)
        self._lead_ns = round(config.command_lead_s * 1e9)
        self._wp_speed = config.wp_speed
        self._stamp_lag_ns = round(config.vehicle_stamp_lag_s * 1e9)
        self._vehicle_component_id = config.vehicle_component_id
        self._speed_cap_error = check_speed_cap(engine.speed_cap_mps, config.wp_speed)
        if engine.speed_cap_mps > 0.0 and self._speed_cap_error is not None:
            raise MavlinkError(self._speed_cap_error)
        # The autopilot profile (adapters/autopilot_profile.py): HEARTBEAT and parameter
        # checks; while it refuses, setpoints go to the gateway as malformed (brake).
        self._profile = ProfileGate(config.autopilot, engine.params, config.wp_speed)
        self._guarding = False  # the profile last allowed guarding (a refusal is announced)
        self._next_param_request_ns = 0
        self._param_retry_ns = round(config.param_retry_s * 1e9)
        self._setpoint_seq = 0
        # (seq of the Setpoint being decided, its message's time_boot_ms) while
        # port.on_setpoint runs: the command answering it echoes that time_boot_ms.
        self._answering: tuple[int, int] | None = None
        self._state_seq = 0
        # The clocks (monotonic: commands, TIMESYNC, validity; wall: state stamps), as
        # attributes so that tests can drive the bridge on a fake clock.
        self._mono: Callable[[], int] = time.monotonic_ns
        self._wall: Callable[[], int] = time.time_ns
        self._started_ns = self._mono()
        self._next_heartbeat_ns = 0
        self._gateway_mav: Any = None  # encoder for our own frames on the vehicle link
        self._policy_cache: (
            tuple[tuple[int | None, bool, bool, int | None, bool], RoutePolicy] | None
        ) = None
        self.decisions = 0
        # Setpoints whose speed or yaw rate a float32 cannot carry: a stop went instead.
        self.unpackable_setpoints = 0
        # Vehicle link supervision (``_vehicle_lost``, ``_reconnect``, ``_resumed``).
        self._link_phase: Literal["up", "lost", "resuming"] = "up"
        self._link_phase_ns = 0
        self._last_vehicle_frame_ns: int | None = None  # None: nothing heard yet
        self._next_reconnect_ns = 0
        self._write_failed: str | None = None  # a write error, noticed by the receive thread
        # After a loss: the time of the first state read on the new link; commands
        # decided before it are not executed (a stop goes instead).
        self._resumed_ns: int | None = None
        self._reopenable = reopenable(config.vehicle)
        # STATUSTEXT for the ground station (``announce``): queued texts, and per key
        # when one was last sent and how many repeats it has held back since.
        self._announce_lock = threading.Lock()
        self._announcements: list[tuple[str, str]] = []
        self._announced: dict[str, tuple[int | None, int]] = {}
        self._in_fallback = False
        self._guarding = False

    # -- Adapter ---------------------------------------------------------------------------
    def start(self, port: GatewayPort) -> None:
        """Open both links and start the receive thread."""
        if self._threads:
            raise MavlinkError("mavlink: bridge already started")
        self._port = port
        cfg = self.config
        self._vehicle = self._open_vehicle()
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
        _bound_serial_writes(self._controller)
        if self._controller_key is not None:
            require_signatures(self._controller, self._controller_key)
        self._gateway_mav = mavlink2.MAVLink(
            _Writer(_VehicleOutput(self), self._vehicle_signer),
            srcSystem=cfg.gateway_system_id,
            srcComponent=cfg.gateway_component_id,
        )
        self._send_heartbeat()
        thread = threading.Thread(target=self._run, name="roverguard-mavlink", daemon=True)
        self._threads.append(thread)
        thread.start()

    def _open_vehicle(self, retries: int = 3) -> Any:
        """The vehicle link, opened, with signature checks when it has a key."""
        cfg = self.config
        link = open_link(
            cfg.vehicle,
            baud=cfg.baud,
            source_system=cfg.gateway_system_id,
            source_component=cfg.gateway_component_id,
            retries=retries,
        )
        _raise_on_tcp_eof(link)
        _bound_serial_writes(link)
        if self._vehicle_key is not None:
            require_signatures(link, self._vehicle_key)
        return link

    # -- vehicle link supervision ----------------------------------------------------------
    def _vehicle_write(self, frame: bytes) -> None:
        """``frame`` to the vehicle link; the caller holds ``_vehicle_lock``. Down: the
        frame is dropped and counted; a write error marks the link lost (the receive
        thread reopens it, ``_supervise_link``)."""
        link = self._vehicle
        if link is LINK_DOWN:
            self._count(self._vehicle_counters, "link_down_drops")
            return
        try:
            link.write(frame)
        except OSError as error:
            self._count(self._vehicle_counters, "link_down_drops")
            if self._reopenable and self._write_failed is None:
                self._write_failed = f"write failed: {error}"

    def _set_link_phase(self, phase: Literal["up", "lost", "resuming"], now: int) -> None:
        self._link_phase = phase
        self._link_phase_ns = now

    def _vehicle_lost(self, why: str) -> None:
        """The vehicle link is lost (receive thread): say so, forget the vehicle's clock
        and state pairing (a reboot restarts its clock), and close a serial or TCP link
        to reopen it. The engine gets no state meanwhile: its state goes stale and it
        brakes; what the bridge sends until guarding resumes is a stop (``_resumed``)."""
        if self._link_phase == "lost":
            return
        now = self._mono()
        self._set_link_phase("lost", now)
        self._resumed_ns = None
        self._count(self._vehicle_counters, "link_losses")
        self._clock.reset()
        self._pairer = AttitudePairer(round(self.config.max_attitude_age_s * 1000))
        self._v_sensed = None
        if self._reopenable:
            with self._vehicle_lock:
                old, self._vehicle = self._vehicle, LINK_DOWN
            with contextlib.suppress(Exception):
                old.close()
            self._next_reconnect_ns = now
        message = f"vehicle link {self.config.vehicle} lost ({why}): braking, reconnecting"
        logger.warning(message, extra={"fields": {"link": self.config.vehicle, "why": why}})
        self._link_event("vehicle link lost: braking, reconnecting")

    def _reconnect(self, now: int) -> None:
        """Try to reopen a lost serial or TCP link (one attempt, no sleep)."""
        self._next_reconnect_ns = now + round(self.config.reconnect_period_s * 1e9)
        try:
            link = self._open_vehicle(retries=0)
        except MavlinkError:
            return
        with self._vehicle_lock:
            self._vehicle = link
        self._write_failed = None
        self._last_vehicle_frame_ns = self._mono()
        self._count(self._vehicle_counters, "reconnects")
        self._set_link_phase("resuming", self._mono())
        self._next_timesync_ns = 0
        self._next_heartbeat_ns = 0
        message = (
            f"vehicle link {self.config.vehicle} reopened: stopping until a decision on a new state"
        )
        logger.warning(message, extra={"fields": {"link": self.config.vehicle}})
        self._link_event("vehicle link back: stop until a new decision")

    def _heard_vehicle(self, now: int) -> None:
        """A valid frame from the vehicle link: a UDP link that had gone silent resumes."""
        self._last_vehicle_frame_ns = now
        if self._link_phase == "lost" and not self._reopenable:
            self._set_link_phase("resuming", now)
            self._next_timesync_ns = 0
            message = (
                f"vehicle link {self.config.vehicle} heard again: stopping until a decision "
                "on a new state"
            )
            logger.warning(message, extra={"fields": {"link": self.config.vehicle}})
            self._link_event("vehicle heard again: stop until a new decision")

    def _resumed(self, now: int) -> None:
        """The first state read on the link since it came back went to the gateway:
        commands decided from now on are executed again."""
        self._resumed_ns = now
        self._set_link_phase("up", now)
        message = f"vehicle link {self.config.vehicle}: state flowing again, guarding resumes"
        logger.warning(message, extra={"fields": {"link": self.config.vehicle}})
        self._link_event("guarding resumes: state flowing again")

    def _held_back(self, command: Command) -> bool:
        """Whether ``command`` is held back (a stop goes instead) after a vehicle link
        loss: while the link is lost or resuming, and for commands decided before the
        first state read on the new link (a fallback decided on the old state would
        command the speed the vehicle had then, not the standstill it may be in now)."""
        if self._link_phase != "up":
            return True
        return self._resumed_ns is not None and command.decided_ns < self._resumed_ns

    def _supervise_link(self, now: int) -> int:
        """Receive thread: a write error or silence loses the link; a lost serial or
        TCP link is reopened when due. Returns when to look again."""
        failed = self._write_failed
        if failed is not None and self._link_phase != "lost":
            self._write_failed = None
            self._vehicle_lost(failed)
        silence_ns = round(self.config.vehicle_silence_s * 1e9)
        last = self._last_vehicle_frame_ns
        if self._link_phase != "lost" and last is not None and now - last > silence_ns:
            self._vehicle_lost(f"no frame for {(now - last) / 1e9:.1f} s")
        if self._link_phase == "lost" and self._reopenable:
            if now >= self._next_reconnect_ns:
                self._reconnect(now)
            return self._next_reconnect_ns
        return (last or now) + silence_ns + 1

    def _link_event(self, text: str) -> None:
        """A link event for the ground station: guarding stops (lost) or resumes."""
        self._guarding = self._link_phase == "up"
        self.announce(text, key="link")

    def close(self) -> None:
        """Stop and join the receive threads, then close both links (the ground
        station is told that guarding stops)."""
        if self._threads and self._guarding:
            with contextlib.suppress(Exception):
                self._statustext("roverguard: guarding stopped (gateway shutting down)")
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for link in (self._controller, self._vehicle):
            if link is not None:
                with contextlib.suppress(OSError):
                    link.close()

    def send_command(self, command: Command) -> None:
        """The checked command (or fallback) to the vehicle as a velocity setpoint, and
        from now on the command in force, re-sent at each state read and at least every
        T/2 as its profile then (``_actuate``). Called under the gateway's lock."""
        self._announce_command(command)
        with self._actuation_lock:
            self._in_force = command
            self._expired = False
            target = self._vehicle_system_id
            if target is None or self._gateway_mav is None:
                self._count(self._vehicle_counters, "unsent")
                return
            now = self._mono()
            if now >= command.valid_until_ns:  # arrived expired: the stop, as _actuate
                self._expired = True
                speed = yaw_rate = 0.0  # STOP_SETPOINT
            elif self._held_back(command):
                speed = yaw_rate = 0.0
                self._count(self._vehicle_counters, "resume_stops")
            else:
                speed, yaw_rate = actuation_target(
                    command, now, self._lead_ns, self._period_s, self._v_sensed,
                    self._wp_speed, self._v_sensed_ns,
                )  # fmt: skip
            # The command echoes the setpoint's time_boot_ms so the vehicle side can correlate.
            answering = self._answering
            if answering is not None and command.setpoint_seq == answering[0]:
                boot_ms = answering[1]
            else:
                boot_ms = self._boot_ms()
            self._write_setpoint(speed, yaw_rate, boot_ms, target)
            self._last_actuation_ns = now
        self._count(self._vehicle_counters, "sent")

    def _actuate(self) -> None:
        """Re-send the command in force as the actuator must execute it now: its
        profile v(now + lead) and yaw rate -k v_sensed while it is valid; once it has
        expired with no new one, a stop (speed 0, yaw rate 0), counted, every cycle
        until a new command arrives (issue 12, A.1 / A.2 / A.4). Receive thread."""
        with self._actuation_lock:
            command = self._in_force
            target = self._vehicle_system_id
            if command is None or target is None or self._gateway_mav is None:
                return
            now = self._mono()
            if now < command.valid_until_ns and self._held_back(command):
                speed, yaw_rate, counter = 0.0, 0.0, "resume_stops"
            elif now < command.valid_until_ns:
                speed, yaw_rate = actuation_target(
                    command, now, self._lead_ns, self._period_s, self._v_sensed,
                    self._wp_speed, self._v_sensed_ns,
                )  # fmt: skip
                counter = "resent"
            else:
                self._expired = True
                speed, yaw_rate, counter = 0.0, 0.0, "expired_stops"
            self._write_setpoint(speed, yaw_rate, self._boot_ms(), target)
            self._last_actuation_ns = now
        self._count(self._vehicle_counters, counter)

    def _write_setpoint(self, speed: float, yaw_rate: float, boot_ms: int, target: int) -> None:
        """``actuation_setpoint``'s frame (BODY_NED, mask 1479, vy = 0) with this forward
        speed and clockwise yaw rate (0, 0: ``STOP_SETPOINT``) to the vehicle."""
        if not (abs(speed) <= FLOAT32_MAX and abs(yaw_rate) <= FLOAT32_MAX):
            # A value MAVLink's float32 cannot carry (an absurd sensed speed times k):
            # the frame could not be packed and the vehicle would hold its last target;
            # stop instead.
            self.unpackable_setpoints += 1
            speed = yaw_rate = 0.0
        # Our own frame, not a pymavlink message object: a third of the send's cost.
        mav = self._gateway_mav
        with self._vehicle_lock:
            frame = encode_velocity_frame(
                mav.seq, mav.srcSystem, mav.srcComponent, boot_ms,
                speed, 0.0, yaw_rate, MASK_COMMAND,  # vz = 0, used (PX4 drops a partial one)
                target, self._vehicle_component_id, MAV_FRAME_BODY_NED, self._vehicle_signer,
            )  # fmt: skip
            mav.seq = (mav.seq + 1) % 256
            self._vehicle_write(frame)

    def send_decision(self, record: DecisionRecord) -> None:
        """Decisions are not sent over MAVLink (the decision log has them); counted."""
        self.decisions += 1

    @staticmethod
    def _key(name: str | None, link: str, base_dir: Path | str | None) -> bytes | None:
        if name is None:
            return None
        path = Path(name).expanduser()
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return load_signing_key(path, f"{link}_signing_key_file")

    # -- status ----------------------------------------------------------------------------
    def status(self) -> MavlinkStatus:
        now = self._mono()
        estimate = self._clock.estimate
        error = None if estimate is None else self._clock.error_ns(estimate, now)
        command_state: Literal["none", "in_force", "expired"] = "none"
        if self._in_force is not None:
            expired = self._expired or now >= self._in_force.valid_until_ns
            command_state = "expired" if expired else "in_force"
        notes: list[str] = []
        if estimate is None:
            notes.append("no TIMESYNC answer from the vehicle yet: its states are not passed on")
        if command_state == "expired":
            notes.append("the command in force expired with no new one: the bridge commands a stop")
        if self._speed_cap_error is not None:
            notes.append(self._speed_cap_error)
        phase = self._link_phase
        phase_s = (now - self._link_phase_ns) / 1e9 if self._link_phase_ns else None
        if phase == "lost":
            notes.append(
                f"vehicle link {self.config.vehicle} lost {phase_s:.1f} s ago: the gateway "
                "brakes (stale state); "
                + ("reconnecting" if self._reopenable else "waiting for the vehicle's frames")
            )
        elif phase == "resuming":
            notes.append(
                f"vehicle link {self.config.vehicle} back: commanding a stop until a "
                "decision on a state read on the new link"
            )
        if self._px4_refusal is not None:
            notes.append(self._px4_refusal)
        refusal = self._profile.refusal
        if refusal is not None:
            notes.append(f"not guarding: {refusal}")
        with self._counters_lock:
            return MavlinkStatus(
                controller=self._controller_counters.snapshot(),
                vehicle=self._vehicle_counters.snapshot(),
                vehicle_system_id=self._vehicle_system_id,
                vehicle_autopilot=self._vehicle_autopilot,
                running=bool(self._threads) and not self._stop.is_set(),
                command=command_state,
                clock_offset_ns=None if estimate is None else estimate.offset_ns,
                clock_error_ns=error,
                speed_cap_checked=self._speed_cap_error is None,
                notes=notes,
                vehicle_link=phase,
                vehicle_link_phase_s=phase_s,
                autopilot_profile=self.config.autopilot,
                refusal=refusal,
                vehicle_params=dict(self._profile.values),
            )

    def report(self) -> dict[str, object]:
        report: dict[str, object] = msgspec.to_builtins(self.status())
        return report

    @property
    def controller_port(self) -> int | None:
        """The local port of the controller link (for ``udpin:127.0.0.1:0``)."""
        return None if self._controller is None else bound_port(self._controller)

    @property
    def vehicle_system_id(self) -> int | None:
        return self._vehicle_system_id

    # -- receive loops ---------------------------------------------------------------------
    def _read(self, link: Any, counters: _Counters) -> list[Any] | None:
        """The messages of one read on ``link`` (None: nothing was waiting).

        pymavlink's own read (``link.recv``: the datagram, and for ``udpin`` the
        sender's address that replies go to) and parser (``link.mav.parse_buffer``:
        CRC, signatures; ``parse_datagram`` for one plain frame, the same result,
        adapters/mavlink_parse.py), without ``recv_match``: its per-message bookkeeping
        (``post_message``: per-system message tables, loss statistics, flight-mode
        decoding) is not used here and cost the setpoint path a fifth of its time."""
        try:
            data = link.recv()
            if not data:
                return None
            if link.first_byte:
                link.auto_mavlink_version(data)
            messages = parse_datagram(link.mav, data)
        except (OSError, ValueError) as error:  # a closed socket at shutdown, a lost link
            if self._stop.is_set():
                return []
            if link is self._vehicle and self._reopenable:
                self._vehicle_lost(f"read failed: {error}")
                return []
            self._count(counters, "filtered")
            time.sleep(self.config.recv_timeout_s)
            return []
        if not messages:
            return []
        self._count(counters, "received", len(messages))
        return list(messages)

    def _wait(self, timeout: float) -> list[int] | None:
        """Until either link has data (or ``timeout``): the descriptors that have data
        (select's answer), or None when it cannot say (a link without a file, polled;
        select failing) -- then both links are read."""
        fds = [fd for fd in (self._controller.fd, self._vehicle.fd) if fd is not None]
        if self._vehicle is LINK_DOWN and len(fds) == 1:
            fds = [self._controller.fd]  # the vehicle link is being reopened
        elif len(fds) < 2:
            time.sleep(min(timeout, POLL_WITHOUT_FD_S))
            return None
        try:
            readable: list[int] = select.select(fds, [], [], timeout)[0]
        except (OSError, ValueError):  # a link closed under us at shutdown
            time.sleep(min(timeout, POLL_WITHOUT_FD_S))
            return None
        return readable

    def _run(self) -> None:
        """The receive loop: wait for either link (or the next timer), then read
        what select says has data -- everything the controller has sent first, then
        one read from the vehicle -- and again. A link select does not name is not
        read: a read that finds nothing (EAGAIN, raised and caught in pymavlink) cost
        each setpoint four extra system calls when every round read both links and
        looked again before waiting; data that arrives meanwhile makes the next
        select return at once. pymavlink keeps no bytes above the descriptor (its
        UDP, TCP and serial reads take from the kernel's buffer only what they
        return), so select sees all that is waiting."""
        timeout_ns = round(self.config.recv_timeout_s * 1e9)
        while not self._stop.is_set():
            wake = self._timers(timeout_ns)
            readable = self._wait(max(0, wake - self._mono()) / 1e9)
            if readable is None or self._controller.fd in readable:
                self._controller_burst()
            vehicle = self._vehicle
            if vehicle is LINK_DOWN or (readable is not None and vehicle.fd not in readable):
                continue
            messages = self._read(vehicle, self._vehicle_counters)
            if messages is not None:
                for msg in messages:
                    try:
                        self._on_vehicle_message(msg)
                    except Exception:  # one bad frame must not stop the link
                        self._count(self._vehicle_counters, "filtered")

    def _timers(self, timeout_ns: int) -> int:
        """What is due now: the HEARTBEAT, a TIMESYNC request, and -- when no state
        came to re-send it -- the command in force, at least every T/2. Returns when
        the next is due (at most ``timeout_ns`` from now). Receive thread."""
        now = self._mono()
        link_wake = self._supervise_link(now)
        if self._announcements:
            self._flush_announcements(now)
        if now >= self._next_heartbeat_ns:
            self._send_heartbeat()
        if now >= self._next_timesync_ns:
            self._send_timesync(now)
        if now >= self._next_param_request_ns:
            self._request_parameters(now)
        wake = min(
            self._next_heartbeat_ns,
            self._next_timesync_ns,
            self._next_param_request_ns,
            now + timeout_ns,
            link_wake,
        )
        if self._in_force is not None:
            resend_at = self._last_actuation_ns + self._resend_ns
            if now >= resend_at:
                self._actuate()
                resend_at = self._last_actuation_ns + self._resend_ns
            wake = min(wake, resend_at)
        return wake

    def _controller_burst(self) -> bool:
        """Read and handle what the controller has sent, at most ``CONTROLLER_BURST``
        reads; True if anything was read. Receive thread only."""
        busy = False
        for _ in range(CONTROLLER_BURST):
            messages = self._read(self._controller, self._controller_counters)
            if messages is None:
                break
            busy = True
            for msg in messages:
                self._controller_message(msg)
        return busy

    def _controller_message(self, msg: Any) -> None:
        try:
            self._on_controller_message(msg)
        except Exception as error:  # fail closed: an unexpected error is malformed
            self._count(self._controller_counters, "rejected")
            self._malformed(f"internal error handling {msg.get_type()}: {error!r}", msg)

    # -- vehicle side ----------------------------------------------------------------------
    def _authenticated(
        self,
        msg: Any,
        key: bytes | None,
        counters: _Counters,
        report: Callable[[str, Any], None],
    ) -> bool:
        """On a link with a key: False (counted, reported) unless validly signed."""
        if key is None:
            return True
        failure = signature_failure(msg, key)
        if failure is None:
            return True
        self._count(counters, failure)
        report(f"{_SIGNATURE_REASONS[failure]}: {msg.get_type()}", msg)
        return False

    def _on_vehicle_message(self, msg: Any) -> None:
        name = msg.get_type()
        if name == "BAD_DATA" or name.startswith("UNKNOWN"):
            self._count(self._vehicle_counters, "filtered")
            return
        key = self._vehicle_key
        if key is not None and not self._authenticated(
            msg,
            key,
            self._vehicle_counters,
            lambda error, m: self._rejected_input("vehicle", error, m),
        ):
            self._count(self._vehicle_counters, "filtered")
            return
        self._heard_vehicle(self._mono())
        src = int(msg.get_srcSystem())
        from_autopilot = (
            src == self._vehicle_system_id
            and msg.get_srcComponent() == self.config.vehicle_component_id
        )
        if name == "TIMESYNC" and msg.tc1 != 0 and self._clock.is_ours(int(msg.ts1)):
            # The answer to our own request: used here, not relayed (the controller
            # did not ask). Only the autopilot's answer sets the vehicle's clock.
            if from_autopilot and self._clock.answer(int(msg.tc1), int(msg.ts1), self._mono()):
                self._count(self._vehicle_counters, "timesync_answers")
            return
        with self._controller_lock:
            self._controller.write(reframe(msg.get_msgbuf(), self._controller_signer))
        self._count(self._vehicle_counters, "relayed")
        if name == "HEARTBEAT" and self._vehicle_system_id is None:
            is_autopilot = msg.autopilot != MAV_AUTOPILOT_INVALID and msg.type != MAV_TYPE_GCS
            if is_autopilot and msg.get_srcComponent() == self.config.vehicle_component_id:
                self._vehicle_system_id = src
                self._next_timesync_ns = 0  # ask for its clock at once
                from_autopilot = True
        if not from_autopilot:
            return
        if name == "HEARTBEAT":
            self._vehicle_autopilot = int(msg.autopilot)
            self._vehicle_custom_mode = int(msg.custom_mode)
            self._vehicle_type = int(msg.type)
            self._check_px4_refusal()
            if self._profile.on_heartbeat(int(msg.autopilot), int(msg.type)):
                self._next_param_request_ns = 0  # ask for the parameters at once
                self._profile_changed(msg)
        elif name == "PARAM_VALUE":
            if self._profile.on_param_value(str(msg.param_id), float(msg.param_value)):
                self._profile_changed(msg)
        elif name == "ATTITUDE":
            if self.config.state_source == "local_position_ned":
                for pairing in self._pairer.on_attitude(int(msg.time_boot_ms), float(msg.yaw)):
                    self._position_state(pairing, msg)
        elif name == "LOCAL_POSITION_NED" and self.config.state_source == "local_position_ned":
            vn, ve = float(msg.vx), float(msg.vy)
            if math.isfinite(vn) and math.isfinite(ve):
                # The speed just read (ground speed: no heading needed) for the yaw rate,
                # with its measurement time (TIMESYNC; else its receipt).
                self._v_sensed = math.hypot(vn, ve)
                self._v_sensed_ns = self._measured_mono(int(msg.time_boot_ms))
                self._actuate()
            reading = PositionReading(int(msg.time_boot_ms), float(msg.x), float(msg.y), vn, ve)
            for pairing in self._pairer.on_position(reading):
                self._position_state(pairing, msg)
        elif name == "ODOMETRY" and self.config.state_source == "odometry":
            self._odometry_state(msg)

    def _position_state(self, pairing: Pairing, msg: Any) -> None:
        """A paired LOCAL_POSITION_NED + ATTITUDE as a state, stamped with the vehicle's
        time_boot_ms on the gateway's clock (``_state``); the pairing gap widens it."""
        position = pairing.position
        if pairing.yaw is None:
            self._count(self._vehicle_counters, "unpaired")
            self._rejected_input(
                "state",
                f"LOCAL_POSITION_NED at time_boot_ms {position.boot_ms}: no ATTITUDE within "
                f"{self._pairer.tolerance_ms} ms of it",
                msg,
            )
            return
        now = self._mono()
        vehicle_ns = self._clock.boot_ms_to_vehicle_ns(position.boot_ms, now)
        if vehicle_ns is None:
            self._count(self._vehicle_counters, "untimed")
            return
        try:
            pose, v = state_from_local_position(
                position.north, position.east, position.vn, position.ve, pairing.yaw
            )
        except MavlinkError as error:
            self._rejected_input("state", str(error), msg)
            return
        self._state(
            pose.east,
            pose.north,
            pose.psi,
            v,
            vehicle_ns=vehicle_ns,
            resolution_ns=BOOT_MS_RESOLUTION_NS,
            extra_err_ns=pairing.gap_ms * 1_000_000,
            msg=msg,
        )

    def _odometry_state(self, msg: Any) -> None:
        try:
            pose, v = state_from_odometry(
                msg.frame_id, msg.child_frame_id, msg.x, msg.y, msg.q, msg.vx, msg.vy
            )
        except MavlinkError as error:
            self._rejected_input("state", str(error), msg)
            return
        self._v_sensed = v
        self._v_sensed_ns = self._measured_mono_us(int(msg.time_usec))
        self._actuate()
        if self._clock.estimate is None:
            self._count(self._vehicle_counters, "untimed")
            return
        # time_usec: the estimator's sample time, us since the vehicle's boot (PX4).
        self._state(
            pose.east,
            pose.north,
            pose.psi,
            v,
            vehicle_ns=int(msg.time_usec) * 1_000,
            resolution_ns=TIME_USEC_RESOLUTION_NS,
            extra_err_ns=0,
            msg=msg,
        )

    def _measured_mono(self, boot_ms: int) -> int:
        """A reading's measurement time on our monotonic clock (TIMESYNC), else now."""
        now = self._mono()
        vehicle_ns = self._clock.boot_ms_to_vehicle_ns(boot_ms, now)
        mapped = None if vehicle_ns is None else self._clock.to_mono(vehicle_ns, now)
        return now if mapped is None else min(now, mapped[0])

    def _measured_mono_us(self, time_usec: int) -> int:
        now = self._mono()
        mapped = self._clock.to_mono(time_usec * 1_000, now)
        return now if mapped is None else min(now, mapped[0])

    def _state(
        self,
        east: float,
        north: float,
        psi: float,
        v: float,
        *,
        vehicle_ns: int,
        resolution_ns: int,
        extra_err_ns: int,
        msg: Any,
    ) -> None:
        """A state measured at ``vehicle_ns`` (the vehicle's clock), to the gateway.

        Its stamp is that time on the gateway's wall clock (TIMESYNC), and its
        ``stamp_err_ns`` how far the true measurement time may be from the stamp: the
        mapping's error (half the round trip, tc1's resolution, drift since), half the
        stamp field's resolution (a truncated ms or us: the time lies in the unit
        after it; the stamp takes its middle), half the configured stamp lag (the
        stamp is moved back by the other half) and ``extra_err_ns`` (the pairing gap)."""
        assert self._port is not None
        now = self._mono()
        mapped = self._clock.to_mono(vehicle_ns, now)
        if mapped is None:
            self._count(self._vehicle_counters, "untimed")
            return
        mono, error = mapped
        lag_ns = self._stamp_lag_ns
        stamp_mono = mono + resolution_ns // 2 - lag_ns // 2
        error += (resolution_ns + 1) // 2 + (lag_ns + 1) // 2 + extra_err_ns
        if stamp_mono - error > now:
            # Measured after it was received, beyond every error bound: the mapping is
            # wrong (the vehicle rebooted, its clock jumped). Forget it; the next
            # TIMESYNC answer sets a new one.
            self._count(self._vehicle_counters, "bad_stamp")
            self._clock.reset()
            self._next_timesync_ns = 0
            self._rejected_input(
                "state",
                f"{msg.get_type()} stamped {(stamp_mono - now) / 1e6:.1f} ms in the future "
                "by the TIMESYNC estimate (vehicle clock jumped?): estimate dropped",
                msg,
            )
            return
        # A setpoint that arrived meanwhile goes first (it is checked against the state
        # before this one, which the engine's age rules still cover): the state's work
        # (plant monitor, record) never delays a command.
        self._controller_burst()
        self._state_seq += 1
        wall_minus_mono = self._wall() - self._mono()
        sample = StateSample(
            vehicle=self._vehicle_id,
            seq=self._state_seq,
            stamp_ns=max(0, stamp_mono + wall_minus_mono),
            east=east,
            north=north,
            psi=psi,
            v=v,
            pos_err=self.config.pos_err_m,
            v_err=self.config.v_err_mps,
            stamp_err_ns=min(MAX_STAMP_ERR_NS, max(0, error)),
        )
        self._count(self._vehicle_counters, "states")
        self._port.on_state(sample, transport=self.transport)
        if not self._guarding and self._link_phase == "up":
            self._guarding = True
            self.announce("guarding: state flowing, setpoints checked", key="guarding")
        if self._link_phase == "resuming":
            self._resumed(self._mono())

    def _send_timesync(self, now: int) -> None:
        """A TIMESYNC request to the vehicle (tc1 = 0, ts1 = our clock); the answer
        maps its clock to ours (``VehicleClock``)."""
        cfg = self.config
        period = cfg.timesync_period_s if self._clock.estimate else cfg.timesync_initial_period_s
        self._next_timesync_ns = now + round(period * 1e9)
        if self._gateway_mav is None or self._vehicle_system_id is None:
            return
        msg = mavlink2.MAVLink_timesync_message(0, self._clock.request(now))
        with self._vehicle_lock:
            self._gateway_mav.send(msg)
        self._count(self._vehicle_counters, "timesync_sent")

    def _check_px4_refusal(self) -> None:
        """After a HEARTBEAT from the autopilot: whether this is a PX4 rover the bridge
        must not guard (adapters/px4_mavlink.py). Refused: said once (log, rejected
        input in the decision log), and a vehicle in OFFBOARD is commanded to Hold at
        every HEARTBEAT that still shows OFFBOARD. Receive thread."""
        refusal = px4_mavlink.px4_rover_refusal(
            self.config.autopilot, self._vehicle_autopilot, self._vehicle_type
        )
        if refusal is None:
            # A vehicle once refused stays refused (a PX4 HEARTBEAT is not taken back).
            return
        self._px4_refusal = refusal
        if not self._px4_refusal_logged:
            self._px4_refusal_logged = True
            logger.warning(refusal, extra={"fields": {"transport": self.transport}})
            hook = getattr(self._port, "on_rejected_input", None)
            if hook is not None:
                hook("vehicle", refusal, transport=self.transport, raw=None)
        if px4_mavlink.in_px4_offboard(self._vehicle_custom_mode):
            self._send_hold()

    def _send_hold(self) -> None:
        """COMMAND_LONG DO_SET_MODE Hold to the vehicle (a refused PX4 rover in OFFBOARD)."""
        target = self._vehicle_system_id
        if target is None or self._gateway_mav is None:
            return
        command, params = px4_mavlink.hold_command()
        msg = mavlink2.MAVLink_command_long_message(
            target, self.config.vehicle_component_id, command, 0, *params
        )
        with self._vehicle_lock:
            self._gateway_mav.send(msg)
        self.hold_requests += 1
        self._count(self._vehicle_counters, "hold_requests")

    def _request_parameters(self, now: int) -> None:
        """PARAM_REQUEST_READ (by name) for each parameter the profile still needs, then
        again every ``param_retry_s`` while any is missing. Receive thread."""
        self._next_param_request_ns = now + self._param_retry_ns
        target = self._vehicle_system_id
        if target is None or self._gateway_mav is None:
            return
        for name in self._profile.parameters_to_request():
            msg = mavlink2.MAVLink_param_request_read_message(
                target, self.config.vehicle_component_id, name.encode(), -1
            )
            with self._vehicle_lock:
                self._gateway_mav.send(msg)
            self._count(self._vehicle_counters, "param_requests")

    def _profile_changed(self, msg: Any) -> None:
        """The profile's verdict changed (a HEARTBEAT or a parameter): the engine gets
        the vehicle's execution limits (None while refused), and a refusal that ends
        guarding is said at once as a malformed setpoint -- the fallback brakes now, and
        the log keeps why. Receive thread."""
        hook = getattr(self._port, "on_vehicle_limits", None)
        if hook is not None and self._profile.reads_parameters:
            hook(self._profile.limits)
        refusal = self._profile.refusal
        if refusal is not None and self._guarding:
            self._malformed(f"not guarding: {refusal}", msg)
        self._guarding = refusal is None

    def _send_heartbeat(self) -> None:
        self._next_heartbeat_ns = self._mono() + round(self.config.heartbeat_period_s * 1e9)
        msg = mavlink2.MAVLink_heartbeat_message(
            MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3
        )
        with self._vehicle_lock:
            self._gateway_mav.send(msg)

    # -- controller side -------------------------------------------------------------------
    def _policy(self) -> RoutePolicy:
        """The routing policy, rebuilt only when what it depends on changes (the
        vehicle's system id and autopilot are learned from its HEARTBEAT)."""
        key = (
            self._vehicle_system_id,
            self._vehicle_autopilot == MAV_AUTOPILOT_PX4,
            self._vehicle_autopilot is not None,
            self._vehicle_custom_mode,
            self._px4_refusal is not None,
        )
        cached = self._policy_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        cfg = self.config
        policy = RoutePolicy(
            controller_system_ids=frozenset(cfg.controller_system_ids),
            vehicle_system_id=key[0],
            allowed_custom_modes=px4_mavlink.allowed_modes(cfg.allowed_custom_modes, key[4]),
            relay_extra=frozenset(cfg.relay_extra),
            controller_component_ids=frozenset(cfg.controller_component_ids),
            px4_modes=key[1],
            autopilot_known=key[2],
            vehicle_custom_mode=key[3],
        )
        self._policy_cache = (key, policy)
        return policy

    def _reject_unauthenticated(self, error: str, msg: Any) -> None:
        """A controller frame that failed signing: a setpoint, motion message or command
        is a malformed setpoint (fail closed); anything else a rejected input."""
        name = msg.get_type()
        if name in SETPOINT_MESSAGES or name in MOTION_MESSAGES or name.startswith("COMMAND_"):
            self._count(self._controller_counters, "rejected")
            self._malformed(error, msg)
        else:
            self._count(self._controller_counters, "filtered")
            self._rejected_input("controller", error, msg)

    def _on_controller_message(self, msg: Any) -> None:
        received_ns = time.time_ns()
        counters = self._controller_counters
        name = msg.get_type()
        if name == "BAD_DATA" or name.startswith("UNKNOWN"):
            self._count(counters, "filtered")
            self._rejected_input("controller", "filtered: undecodable", msg)
            return
        key = self._controller_key
        if key is not None and not self._authenticated(
            msg, key, counters, self._reject_unauthenticated
        ):
            return
        route = route_controller_message(_facts(msg, name), self._policy())
        verdict = route.verdict
        if verdict is Verdict.SETPOINT:
            self._on_setpoint(msg, received_ns)
        elif verdict is Verdict.RELAY:
            with self._vehicle_lock:
                self._vehicle_write(reframe(msg.get_msgbuf(), self._vehicle_signer))
            self._count(counters, "relayed")
        elif verdict is Verdict.FILTER:
            self._count(counters, "filtered")
            self._rejected_input("controller", f"filtered: {route.reason}", msg)
        else:
            assert verdict is Verdict.BLOCK
            self._blocked(route.reason, msg)

    def _on_setpoint(self, msg: Any, received_ns: int) -> None:
        """A setpoint to the gateway; counted (``setpoints``, and ``mapped`` or
        ``rejected``) after its decision, off the command's path."""
        port = self._port
        assert port is not None
        counters = self._controller_counters
        refusal = self._profile.refusal
        # A PX4 rover's own refusal (adapters/px4_mavlink.py, in _map) says more.
        if refusal is not None and self._px4_refusal is None:
            self._count_each(counters, "setpoints", "rejected")
            self._malformed(f"not guarding: {refusal}", msg)
            return
        try:
            setpoint = self._map(msg, port, received_ns)
        except MavlinkError as error:
            self._count_each(counters, "setpoints", "rejected")
            self._malformed(str(error), msg)
            return
        except Exception as error:  # fail closed, and counted as a setpoint like the rest
            self._count_each(counters, "setpoints", "rejected")
            self._malformed(f"internal error mapping {msg.get_type()}: {error!r}", msg)
            return
        self._answering = (setpoint.seq, int(msg.time_boot_ms) % 2**32)
        try:
            port.on_setpoint(setpoint, transport=self.transport, raw=bytes(msg.get_msgbuf()))
        finally:
            self._answering = None
            self._count_each(counters, "setpoints", "mapped")

    def _map(self, msg: Any, port: GatewayPort, received_ns: int) -> Setpoint:
        name = msg.get_type()
        if self._px4_refusal is not None:
            raise MavlinkError(f"{name}: {self._px4_refusal}")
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

    # -- ground stations: blocked traffic answered, events announced ------------------------
    def _blocked(self, reason: str, msg: Any) -> None:
        """A blocked message (it never reaches the vehicle, so it cannot move it): counted
        as blocked and reported as a rejected input -- not as a malformed setpoint, so
        the gateway does not brake for it -- answered where the sender waits for an
        answer (``_answer_blocked``) and announced to the ground station (STATUSTEXT,
        rate-limited)."""
        self._count(self._controller_counters, "blocked")
        self._rejected_input("controller", f"blocked: {reason}", msg)
        self._answer_blocked(msg)
        self.announce(f"blocked {reason}"[:38], key=f"blocked:{msg.get_type()}")

    def _answer_blocked(self, msg: Any) -> None:
        """What a sender waits for: COMMAND_LONG / COMMAND_INT a COMMAND_ACK DENIED,
        SET_MODE a COMMAND_ACK DENIED for SET_MODE (as ArduPilot acks it), PARAM_SET the
        parameter's current value (a PARAM_REQUEST_READ for it to the vehicle: its
        PARAM_VALUE is relayed back as always), PARAM_EXT_SET a PARAM_EXT_ACK FAILED,
        FTP a NAK. Other blocked messages (RC override, manual control) get none."""
        name = msg.get_type()
        if name in ("COMMAND_LONG", "COMMAND_INT"):
            self._deny(msg, int(msg.command))
        elif name == "SET_MODE":
            self._deny(msg, MSG_ID_SET_MODE)
        elif name == "PARAM_SET":
            self._request_param(msg)
        elif name == "PARAM_EXT_SET":
            self._to_controller(
                mavlink2.MAVLink_param_ext_ack_message(
                    msg.param_id.encode() if isinstance(msg.param_id, str) else msg.param_id,
                    b"",
                    int(msg.param_type),
                    PARAM_ACK_FAILED,
                )
            )
        elif name == "FILE_TRANSFER_PROTOCOL":
            self._ftp_nak(msg)

    def _request_param(self, msg: Any) -> None:
        """PARAM_SET blocked: ask the vehicle for the parameter's value, which it
        broadcasts (PARAM_VALUE) and the bridge relays: the sender sees it unchanged."""
        vehicle = self._vehicle_system_id
        if vehicle is None or self._gateway_mav is None:
            return
        param_id = msg.param_id.encode() if isinstance(msg.param_id, str) else msg.param_id
        request = mavlink2.MAVLink_param_request_read_message(
            vehicle, int(msg.target_component), param_id, -1
        )
        with self._vehicle_lock:
            self._gateway_mav.send(request)

    def _ftp_nak(self, msg: Any) -> None:
        """MAVLink FTP: a NAK (opcode 129, error Fail) to the request, so a ground
        station falls back or gives up at once instead of timing out."""
        payload = bytes(msg.payload)
        if len(payload) < 12:
            return
        seq = (payload[0] | (payload[1] << 8)) + 1
        header = struct.pack(
            "<HBBBBBBI", seq % 65536, payload[2], FTP_OPCODE_NAK, 1, payload[3], 0, 0, 0
        )
        reply = (header + bytes((FTP_ERROR_FAIL,))).ljust(251, b"\0")
        self._to_controller(
            mavlink2.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), reply
            )
        )

    def _to_controller(self, message: Any, *, component: int | None = None) -> None:
        """A message to the controller link as from the vehicle's system (the answers
        an autopilot would give; component: the autopilot's unless given)."""
        vehicle = self._vehicle_system_id
        if vehicle is None:
            return
        mav = mavlink2.MAVLink(
            _Writer(self._controller, self._controller_signer),
            srcSystem=vehicle,
            srcComponent=self.config.vehicle_component_id if component is None else component,
        )
        with self._controller_lock:
            mav.send(message)

    def _deny(self, msg: Any, command: int) -> None:
        """COMMAND_ACK DENIED to the controller, as if from the vehicle."""
        ack = mavlink2.MAVLink_command_ack_message(
            command, MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self._to_controller(ack)

    def announce(self, text: str, *, key: str | None = None) -> None:
        """A STATUSTEXT for the ground station: queued (any thread; cheap on the
        command path) and sent by the receive thread, at most one per ``key`` (default:
        the text) every ``statustext_interval_s``; the repeats meanwhile are counted
        into the next one ("(x12)")."""
        with self._announce_lock:
            self._announcements.append((key or text, text))

    def _flush_announcements(self, now: int) -> None:
        """Receive thread: send what ``announce`` queued, rate-limited per key."""
        interval_ns = round(self.config.statustext_interval_s * 1e9)
        with self._announce_lock:
            queued, self._announcements = self._announcements, []
        for key, text in queued:
            last, repeats = self._announced.get(key, (None, 0))
            if last is not None and now - last < interval_ns:
                self._announced[key] = (last, repeats + 1)
                continue
            suffix = f" (x{repeats + 1})" if repeats else ""
            self._announced[key] = (now, 0)
            self._statustext(f"roverguard: {text}{suffix}")

    def _statustext(self, text: str) -> None:
        """One STATUSTEXT (severity NOTICE) to the controller link, cut to MAVLink's 50
        characters, from the vehicle's system and autopilot component, as the gateway's
        other answers (COMMAND_ACK): ground stations show the texts of the vehicle they
        follow only (MAVProxy drops other components'); the "roverguard:" prefix says
        whose it is."""
        if self._vehicle_system_id is None or self._controller is None:
            return
        message = mavlink2.MAVLink_statustext_message(
            MAV_SEVERITY_NOTICE, text.encode("utf-8", "replace")[:50]
        )
        with contextlib.suppress(OSError):
            self._to_controller(message)
        self._count(self._controller_counters, "statustexts")

    def _announce_command(self, command: Command) -> None:
        """Fallbacks beginning and ending, for the ground station (from send_command:
        only a comparison and, on a change, a queued text)."""
        fallback = command.source == "fallback"
        if fallback == self._in_fallback:
            return
        self._in_fallback = fallback
        if fallback:
            self.announce(f"fallback: {command.reason}"[:40], key="fallback")
        else:
            self.announce("fallback ended: setpoint accepted", key="fallback-end")

    # -- helpers ---------------------------------------------------------------------------
    def _count(self, counters: _Counters, name: str, n: int = 1) -> None:
        with self._counters_lock:
            counters.values[name] += n

    def _count_each(self, counters: _Counters, *names: str) -> None:
        with self._counters_lock:
            values = counters.values
            for name in names:
                values[name] += 1

    def _boot_ms(self) -> int:
        return ((self._mono() - self._started_ns) // 1_000_000) % 2**32
