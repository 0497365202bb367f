"""Configuration and status of the MAVLink bridge (adapters/mavlink_bridge.py).

Schema evolution: fields are only added, always with a default, never renamed, retyped
or removed. The config forbids unknown fields, so a typo is an error naming the field.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Literal

import msgspec

SystemId = Annotated[int, msgspec.Meta(ge=1, le=255, description="MAVLink system id")]
ComponentId = Annotated[int, msgspec.Meta(ge=0, le=255, description="MAVLink component id")]
SigningLinkId = Annotated[int, msgspec.Meta(ge=0, le=255, description="MAVLink 2 signing link id")]
PositiveSeconds = Annotated[float, msgspec.Meta(gt=0.0, le=60.0, description="seconds")]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]

# pymavlink connection strings the bridge accepts: UDP/TCP on host:port, or a serial
# device's absolute path (its baud rate in ``baud``): /dev/ttyACM0, a udev link such as
# /dev/serial/by-id/usb-ArduPilot_..., a pseudo-terminal.
_CONNECTION = re.compile(
    r"(?:(?:udpin|udpout|udp|tcp|tcpin):[^:\s]+:(?P<port>\d{1,5})|/\S+|COM\d+)"
)
# PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31.
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)  # AUTO_LOITER: a rover holds (MAVSDK's offboard stop)
# ArduPilot Rover HOLD (4) and GUIDED (15); PX4 OFFBOARD and HOLD.
DEFAULT_ALLOWED_MODES = (4, 15, PX4_OFFBOARD, PX4_HOLD)
AutopilotProfile = Literal["ardupilot-rover", "px4-rover", "generic"]


class MavlinkConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Two links: ``controller`` (the untrusted offboard program connects here as if to
    the vehicle) and ``vehicle`` (the flight controller). pymavlink connection strings,
    e.g. ``udpin:127.0.0.1:14540`` or ``udpout:127.0.0.1:14557`` or ``/dev/ttyACM0``."""

    controller: str
    vehicle: str
    enabled: bool = True
    # The autopilot the vehicle link must lead to (adapters/autopilot_profile.py), checked
    # against its HEARTBEAT; a mismatch refuses to guard (every setpoint is replaced by
    # the fallback, which brakes, and the reason is logged). "ardupilot-rover": ArduPilot
    # Rover; the parameters that bound execution (WP_SPEED, ATC_STR_RAT_MAX,
    # ATC_STR_ACC_MAX, ATC_TURN_MAX_G, ATC_ACCEL_MAX, ATC_DECEL_MAX; GUID_TIMEOUT where
    # present) are read at start and on change, and guarding waits for them and
    # refuses while the vehicle cannot realise the model. "px4-rover": a PX4 rover, not
    # guarded over MAVLink (adapters/px4_mavlink.py: it steers to the velocity's bearing
    # and never reads the yaw rate): OFFBOARD is blocked, setpoints fail closed, the
    # rover is held -- under any profile once the HEARTBEAT names a PX4 rover.
    # "generic": no check -- outside the verified reading (the vehicle may not execute
    # what was checked).
    autopilot: AutopilotProfile = "ardupilot-rover"
    # Parameters not yet known are asked for again this often (PARAM_REQUEST_READ), s.
    param_retry_s: PositiveSeconds = 0.5
    # Speed that SET_ATTITUDE_TARGET thrust +-1 stands for (ArduPilot Rover WP_SPEED), m/s.
    wp_speed: Annotated[float, msgspec.Meta(gt=0.0)] = 2.0
    # Baud rate of a serial link (either side).
    baud: Annotated[int, msgspec.Meta(gt=0, le=10_000_000)] = 115200
    # Controller system ids whose messages are accepted; empty = any. Others: filtered.
    controller_system_ids: list[SystemId] = msgspec.field(default_factory=list)
    # Controller component ids whose messages are accepted; empty = any. Others: filtered.
    controller_component_ids: list[ComponentId] = msgspec.field(default_factory=list)
    # The flight controller's system and component id; None = learned from the first
    # autopilot HEARTBEAT on the vehicle link (setpoints are rejected until then).
    vehicle_system_id: SystemId | None = None
    vehicle_component_id: ComponentId = 1
    # The gateway's own ids, for the messages it originates (setpoints it sends, its
    # HEARTBEAT on the vehicle link). 191 = MAV_COMP_ID_ONBOARD_COMPUTER.
    gateway_system_id: SystemId = 240
    gateway_component_id: ComponentId = 191
    # Velocity-only and heading targets: the turn rate the vehicle would use to reach
    # the target heading, psi_dot = heading_gain * heading error (ArduPilot's steering
    # angle P gain), 1/s.
    heading_gain: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 2.0
    # Frame of the velocity setpoints the gateway sends: body_ned only (vx = forward
    # speed). local_ned is not offered: ArduPilot Rover reads a negative vx as reverse
    # (heading south), and PX4 steers by the velocity's bearing (adapters/mavlink_mapping.py).
    command_frame: Literal["body_ned"] = "body_ned"
    # Custom modes a controller may switch to (SET_MODE, MAV_CMD_DO_SET_MODE).
    allowed_custom_modes: list[int] = msgspec.field(
        default_factory=lambda: list(DEFAULT_ALLOWED_MODES)
    )
    # Further controller -> vehicle message names to relay (default-deny otherwise).
    relay_extra: list[str] = msgspec.field(default_factory=list)
    # Where the state comes from: LOCAL_POSITION_NED + ATTITUDE, or ODOMETRY.
    state_source: Literal["local_position_ned", "odometry"] = "local_position_ned"
    # LOCAL_POSITION_NED is paired with the ATTITUDE of the same time_boot_ms (the
    # vehicle's clock), else with the nearest one at most this far from it in vehicle
    # time; the gap is added to the state's stamp uncertainty (stamp_err_ns).
    max_attitude_age_s: PositiveSeconds = 0.1
    # Position and speed sensing error bounds written into each StateSample.
    pos_err_m: Annotated[NonNegative, msgspec.Meta(description="half-width, m")] = 0.0
    v_err_mps: Annotated[NonNegative, msgspec.Meta(description="half-width, m/s")] = 0.0
    # The gateway's HEARTBEAT period on the vehicle link, s.
    heartbeat_period_s: PositiveSeconds = 1.0
    # Receive threads wake at least this often to notice close(), s.
    recv_timeout_s: PositiveSeconds = 0.05
    # MAVLink 2 signing, per link: the path of a file holding the link's 32-byte secret
    # key (32 raw bytes, or 64 hex digits and optional whitespace), never the key itself;
    # relative paths are against the config file's folder. A file that group or others
    # may access is refused (as ssh refuses a private key). With a key, every frame the
    # gateway writes on that link is signed (relayed ones re-signed), and every frame it
    # reads there must carry a valid signature with a newer timestamp than the last of
    # its stream (link id, system, component): unsigned, wrongly signed and replayed
    # frames are dropped and counted (setpoints and motion messages reported to the
    # gateway as malformed, others as rejected inputs).
    controller_signing_key_file: str | None = None
    # Vehicle time: the bridge sends TIMESYNC requests this often (and every
    # timesync_initial_period_s until the vehicle first answers; no state is passed to
    # the gateway before that), s.
    timesync_period_s: PositiveSeconds = 1.0
    timesync_initial_period_s: PositiveSeconds = 0.1
    # How far the vehicle's clock may drift from the gateway host's, in parts per
    # million (both crystals): the TIMESYNC error bound grows by this after each answer.
    clock_drift_ppm: Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)] = 200.0
    # How long before its stamp the vehicle may have measured a state (ArduPilot stamps
    # LOCAL_POSITION_NED / ATTITUDE with their send time, up to one main loop,
    # 1/SCHED_LOOP_RATE, after the estimate; PX4's ODOMETRY time_usec is the
    # estimator's sample time: 0). The stamp is moved back by half of it and the other
    # half added to stamp_err_ns, s.
    vehicle_stamp_lag_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    # The command in force is re-sent at every state read (and at least every T/2) as
    # its speed profile evaluated this far ahead: between re-sends gap apart, the speed
    # target errs from the profile by at most |a| max(lead, gap - lead); half the
    # vehicle's state period (50 Hz: 0.01 s) makes that |a| gap / 2, s.
    command_lead_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.01
    # The vehicle link's key file, as controller_signing_key_file above.
    vehicle_signing_key_file: str | None = None
    # The link id the gateway signs with on the controller link (MAVLink signing's
    # link_id, 0-255).
    controller_signing_link_id: SigningLinkId = 0
    # The link id the gateway signs with on the vehicle link.
    vehicle_signing_link_id: SigningLinkId = 1
    # Vehicle link supervision (the autopilot reboots, the cable is replugged): no valid
    # frame from the vehicle for this long, or a read / write error on a serial or TCP
    # link, and the link is lost: a serial or TCP link is closed and reopened every
    # reconnect_period_s; meanwhile the engine's state goes stale and it brakes. When
    # the link is back the bridge commands a stop until a decision made on a state
    # read on the new link (the status and the log say which phase it is in), s.
    vehicle_silence_s: PositiveSeconds = 3.0
    reconnect_period_s: PositiveSeconds = 0.5
    # STATUSTEXT to the ground station (guarding starts / stops, a fallback begins /
    # ends, something is blocked): at most one per kind this often, s.
    statustext_interval_s: PositiveSeconds = 1.0

    def __post_init__(self) -> None:
        for name in ("controller", "vehicle"):
            value = getattr(self, name)
            # fullmatch: "$" would also match before a trailing newline.
            match = _CONNECTION.fullmatch(value)
            if (
                match is not None
                and match.group("port") is not None
                and int(match.group("port")) > 65535
            ):
                match = None
            if match is None:
                raise ValueError(
                    f"mavlink: `{name}` must be a pymavlink connection string such as "
                    f"udpin:127.0.0.1:14540 (port 0 to 65535) or /dev/ttyACM0, got {value!r}"
                )
        for name in ("wp_speed", "pos_err_m", "v_err_mps"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"mavlink: `{name}` must be a finite number, got {value!r}")
        for mode in self.allowed_custom_modes:
            if not 0 <= mode < 2**32:
                raise ValueError(
                    f"mavlink: `allowed_custom_modes` entries must be uint32, got {mode!r}"
                )
        for name in ("controller_signing_key_file", "vehicle_signing_key_file"):
            value = getattr(self, name)
            if value is not None and not value.strip():
                raise ValueError(
                    f"mavlink: `{name}` must be the path of a key file (or left out), got {value!r}"
                )


class LinkCounters(msgspec.Struct, frozen=True):
    """Per-link counters (aggregated, never logged per message)."""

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
    # MAVLink 2 signing (a link with a key): frames dropped for no signature, a wrong
    # signature (wrong key or corrupted), or a valid signature with an old timestamp.
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    # Vehicle link: the command in force re-sent (its profile now), the stop the bridge
    # sent because the command in force had expired, TIMESYNC requests sent and answers
    # used, states not passed on for want of a TIMESYNC estimate, positions with no
    # ATTITUDE within the pairing tolerance, stamps inconsistent with the estimate.
    resent: int = 0
    expired_stops: int = 0
    timesync_sent: int = 0
    timesync_answers: int = 0
    untimed: int = 0
    unpaired: int = 0
    bad_stamp: int = 0
    # Vehicle link supervision: times the link was lost (read / write error, silence),
    # reopened, frames not written because it was down, and stops the bridge sent
    # after it came back, before a decision on a state read on the new link.
    link_losses: int = 0
    reconnects: int = 0
    link_down_drops: int = 0
    resume_stops: int = 0
    # Controller link: STATUSTEXT sent to the ground station.
    statustexts: int = 0
    # Vehicle link: DO_SET_MODE Hold sent to a PX4 rover in OFFBOARD that the bridge
    # does not guard (adapters/px4_mavlink.py).
    hold_requests: int = 0
    # Vehicle link: PARAM_REQUEST_READs the autopilot profile sent.
    param_requests: int = 0


class MavlinkStatus(msgspec.Struct, frozen=True):
    """The bridge's status: both links' counters and what it learned of the vehicle."""

    controller: LinkCounters
    vehicle: LinkCounters
    vehicle_system_id: int | None
    vehicle_autopilot: int | None
    running: bool
    # The command the bridge executes: "none" (nothing decided yet), "in_force" (re-sent
    # as its profile), "expired" (its validity passed with no new one: the bridge
    # commands a stop every cycle until a new command arrives).
    command: Literal["none", "in_force", "expired"] = "none"
    # The vehicle clock on the gateway's: None until the vehicle answers TIMESYNC (no
    # state is passed on until then); the offset (vehicle - gateway monotonic) and its
    # error bound now, ns.
    clock_offset_ns: int | None = None
    clock_error_ns: int | None = None
    # Whether the engine checks commands against the speed cap the bridge applies
    # (EngineConfig.speed_cap_mps == wp_speed); False: the bridge caps unchecked.
    speed_cap_checked: bool = True
    # What is wrong, in words (empty: nothing).
    notes: list[str] = msgspec.field(default_factory=list)
    # The vehicle link: "up", "lost" (no frame for vehicle_silence_s, or an error:
    # being reopened), "resuming" (back, the bridge commands a stop until a decision
    # on a state read on the new link); how long it has been in that phase, s.
    vehicle_link: Literal["up", "lost", "resuming"] = "up"
    vehicle_link_phase_s: float | None = None
    # The autopilot profile ([mavlink] autopilot) and why it refuses to guard now (None:
    # it guards); the vehicle's parameters it has read, by ArduPilot's names.
    autopilot_profile: str = "generic"
    refusal: str | None = None
    vehicle_params: dict[str, float] = msgspec.field(default_factory=dict)
