"""The gateway's configuration: one TOML file, validated before any transport opens.

Every field is documented here; ``roverguard gateway --help`` and the examples in
``deploy/`` repeat them. Schema evolution: new fields always get defaults.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import VehicleId
from roverguard.schemas.model import ModelParams
from roverguard.schemas.px4_zenoh import Px4ZenohConfig
from roverguard.schemas.ros2 import Ros2Config
from roverguard.schemas.zenoh import ZenohConfig

Seconds = Annotated[float, msgspec.Meta(ge=0.0, le=3600.0, description="seconds")]
FallbackPolicy = Literal["brake", "project"]
PlantFailurePolicy = Literal["fallback", "widen", "count"]


class EngineConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The decision engine's rules (docs/model.md; gateway/engine.py lists them in order)."""

    vehicle: VehicleId
    params: ModelParams
    # A setpoint whose own stamp is older than this at receipt is stale.
    max_setpoint_age_s: Seconds = 0.05
    # A setpoint stamped more than this in the future is rejected (clock skew bound).
    max_clock_skew_s: Seconds = 0.02
    # A setpoint checked against a state sample older than this is rejected.
    max_state_age_s: Seconds = 0.05
    # The watchdog issues a fallback when no decision was made for T minus this guard.
    watchdog_guard_s: Seconds = 0.01
    # What replaces a rejected setpoint: "brake" (docs/model.md Fallback) or "project"
    # (the admissible acceleration nearest the proposal, re-checked; else brake).
    fallback_policy: FallbackPolicy = "brake"
    # The longest time from the check of a decision to its execution by the actuators
    # (the send, the link, the actuator's own cycle): the state is aged to the decision
    # plus this, so what is checked is the state at actuation.
    actuation_bound_s: Seconds = 0.005
    # The actuator's own cap on the commanded speed (ArduPilot's WP_SPEED; 0 = none):
    # a setpoint whose speed would pass it is checked, sent and logged as the vehicle
    # executes it (its acceleration reduced to reach the cap at T); a plan with a
    # waypoint whose vl is above the cap is refused.
    speed_cap_mps: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e4)] = 0.0
    # What a plant-monitor failure (the sensed motion left the model) does: "fallback"
    # (the decision in force is replaced by the fallback at once, and the next
    # decision is checked on the conservative box), "widen" (only the conservative
    # box), "count" (only counted, as the paper's simulation did).
    on_plant_failure: PlantFailurePolicy = "fallback"
    # Motion beyond the model that the prediction along the decisions in force allows
    # for (monitor/predict.py): the position may drift this many m per second of
    # prediction, the speed this many m/s per second. The plant monitor watches the
    # model itself; this covers the small lag and slip it would not flag.
    model_deviation_mps: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e3)] = 0.5
    model_deviation_mps2: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e3)] = 1.0
    # The vehicle's own limits on what it executes (turn-rate cap and slew, lateral
    # acceleration, speed ramp; schemas/execution.py): a command they would change is
    # rejected (rule 7a, gateway/execution_limits.py). None: none configured. The MAVLink
    # bridge's ArduPilot profile adds the limits it reads from the vehicle (the tighter
    # of the two is checked).
    execution_limits: ExecutionLimits | None = None
    # How the actuator executes a command's curvature k (docs/model.md "The command as
    # executed"): "curvature" (it drives k itself: the Zenoh command contract) or
    # "yaw-rate" (it holds a yaw rate k v_sensed, from the newest speed reading, between
    # re-sends: MAVLink, ArduPilot GUIDED). With "yaw-rate" the executed turn differs
    # from k s while the speed changes, so the monitor checks Ann with the band
    # narrowed by the drift this allows and predicts the state with the extra turn.
    steering: Literal["curvature", "yaw-rate"] = "curvature"
    # With "yaw-rate": the longest the actuator drives one yaw rate (its re-send period
    # plus the autopilot's own loop: ArduPilot reads targets at 50 Hz). The MAVLink
    # bridge re-sends the command in force at least every half of it.
    yaw_rate_hold_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.04

    def __post_init__(self) -> None:
        if self.actuation_bound_s > self.watchdog_guard_s:
            # A decision may take effect this late, and the next one the guard earlier
            # than T: the time between two executed decisions stays within T.
            raise ValueError(
                f"`actuation_bound_s` ({self.actuation_bound_s}) must not exceed"
                f" `watchdog_guard_s` ({self.watchdog_guard_s})"
            )
        if self.yaw_rate_hold_s > self.params.T:
            raise ValueError(
                f"`yaw_rate_hold_s` ({self.yaw_rate_hold_s}) must not exceed T ({self.params.T})"
            )
        if self.watchdog_guard_s >= self.params.T:
            raise ValueError(
                f"`watchdog_guard_s` ({self.watchdog_guard_s}) must be less than T ({self.params.T})"
            )


class LogConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The MCAP decision log: one file per run, rotated by size or time."""

    # Directory for the log files (relative paths are relative to the config file).
    directory: str = "logs"
    enabled: bool = True
    # File name stem: <stem>-<UTC start>-<index>.mcap (a plain file name: letters,
    # digits, '.', '_', '-'; no path).
    stem: Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_][A-Za-z0-9._-]{0,99}$")] = "roverguard"
    # Start a new file after this many MiB (0 = never).
    rotate_mib: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)] = 256.0
    # Start a new file after this many seconds (0 = never).
    rotate_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e7)] = 3600.0
    # A file holding the key of the hash chain (HMAC-style BLAKE2b); empty = unkeyed.
    # Keys come from files only, never from this configuration's text.
    hmac_key_file: str = ""
    # Records that may wait for the writer before new ones are dropped (and reported
    # in a gap record).
    queue_limit: Annotated[int, msgspec.Meta(ge=16, le=10_000_000)] = 65536
    # Write the log from a separate process (true) or a thread of the gateway (false).
    # The process keeps the hash chain, MCAP framing and compression off the GIL that
    # the decision path needs (decisionlog/process.py).
    process: bool = True
    # The Foxglove scene written beside the records (derived channels, views of them):
    # at most this many drawings a second each of the decisions and of the states, and
    # always a decision whose outcome differs from the last drawn (at 1 kHz, drawing
    # every decision's annulus was most of the log's cost). 0: no scene in the log.
    scene_hz: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e4)] = 20.0


class FoxgloveConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``[foxglove]``: the live view, a Foxglove WebSocket server (foxglove-sdk, the
    ``foxglove`` extra) showing the plan, the decisions and the rover as a 3D scene
    (gateway/live_view.py). Off unless the section is present. Never on the decision
    path: the gateway hands records to a bounded queue that drops (and counts) rather
    than waits; the server runs in its own thread."""

    # The WebSocket port (0: pick a free one, reported in the start-up log line).
    port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 8765
    # The address to listen on: loopback by default (the view carries the whole run).
    host: str = "127.0.0.1"
    # Records that may wait for the view before new ones are dropped.
    queue_limit: Annotated[int, msgspec.Meta(ge=16, le=1_000_000)] = 4096


class GatewayConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``roverguard gateway --config FILE``: everything the sidecar needs.

    ``plan`` is the trusted plan file (TOML or JSON; relative to the config file).
    ``[engine]`` the decision rules with ``[engine.params]`` the model's A, B, T, eps;
    ``[log]`` the decision log; ``[zenoh]``, ``[mavlink]`` and ``[ros2]`` the transports
    (any of them; ``[ros2]``: a ROS 2 robot over rmw_zenoh, schemas/ros2.py);
    ``[px4_zenoh]`` a PX4 rover over its own Zenoh link (with ``[zenoh]``);
    ``[foxglove]`` the live view (off unless present). ``status_interval_s``: how often
    the console status line and the structured summary log line are refreshed.
    """

    plan: str
    engine: EngineConfig
    log: LogConfig = msgspec.field(default_factory=LogConfig)
    zenoh: ZenohConfig | None = None
    mavlink: MavlinkConfig | None = None
    ros2: Ros2Config | None = None
    # PX4 over its own Zenoh link (adapters/px4_zenoh.py): the vehicle side, streaming
    # the command in force as PX4 rover setpoints and reading its odometry as the state.
    px4_zenoh: Px4ZenohConfig | None = None
    foxglove: FoxgloveConfig | None = None
    status_interval_s: Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)] = 1.0
    # Watchdog resolution: the fallback goes out within T plus one tick of silence.
    tick_s: Annotated[float, msgspec.Meta(gt=0.0, le=0.05)] = 0.002
    # Python's GIL switch interval in the gateway process: how long a receive thread
    # holding a fresh setpoint may wait for the interpreter before the running thread
    # must yield. CPython's default is 5 ms; in one interleaved benchmark run 0.2 ms cut
    # the MAVLink p99 at 1 kHz by a fifth (bench/gateway.py, gw-5ms against gateway).
    gil_switch_interval_ms: Annotated[float, msgspec.Meta(ge=0.05, le=100.0)] = 0.2
    # SIGTERM / SIGINT: how long shutdown (the fallback, the log closed, the transports
    # closed) may take before the process exits anyway, with code 3 (gateway/service.py):
    # a transport or a log process that hangs must not keep the sidecar alive.
    shutdown_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=600.0)] = 5.0

    def __post_init__(self) -> None:
        zenoh_on = self.zenoh is not None and self.zenoh.enabled
        mavlink_on = self.mavlink is not None and self.mavlink.enabled
        ros2_on = self.ros2 is not None and self.ros2.enabled
        px4_on = self.px4_zenoh is not None and self.px4_zenoh.enabled
        if px4_on and not zenoh_on:
            # PX4's link carries the vehicle side only: the controller needs its own.
            raise ValueError(
                "`[px4_zenoh]` is the vehicle side only: enable `[zenoh]` for the "
                "controller's setpoints"
            )
        if not (zenoh_on or mavlink_on or ros2_on):
            # A gateway with no transport guards nothing; say so rather than run idle.
            raise ValueError(
                "no transport: enable `[zenoh]` or `[mavlink]` or `[ros2]` (a gateway "
                "with none guards nothing)"
            )
