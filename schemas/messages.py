"""Messages between the controller, the vehicle, the gateway and the actuators.

Every payload on every transport is one of these frozen msgspec Structs: msgpack by
default, JSON selectable; ``msgspec.json.schema`` gives each its JSON Schema.

Frames and units (docs/model.md, "Frame and variables"): positions in a local ENU frame in
metres (east, north), heading ``psi`` counter-clockwise from +east in radians, speed in
m/s (>= 0), curvature ``k`` in 1/m (> 0 turns left), acceleration ``a`` in m/s^2, times
in integer nanoseconds. Wall-clock stamps are Unix-epoch nanoseconds.

Schema evolution: fields are only added, always with a default, never renamed, retyped
or removed; tags never change. Inputs forbid unknown fields, so a peer on a newer
schema is rejected loudly instead of half-understood.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec

# (?!\n): in Python's re, $ also matches before a final newline.
VehicleId = Annotated[
    str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+(?!\n)$")
]
# Bounds far beyond any rover, so that the frame transform cannot overflow.
Position = Annotated[float, msgspec.Meta(ge=-1.0e7, le=1.0e7, description="m, local ENU")]
Nanoseconds = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1, description="integer nanoseconds")]
SeqNo = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
WaypointRef = Annotated[str, msgspec.Meta(min_length=1, max_length=200)]


def _finite(struct: msgspec.Struct, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(struct, name)
        if not math.isfinite(value):
            raise ValueError(f"`{name}` must be a finite number, got {value!r}")


class StateSample(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """The sensed vehicle state (trusted sensing): pose in local ENU and forward speed.

    Encoded without its default-valued fields, so a sensor on this schema still talks
    to a gateway that predates a field it leaves at its default (inputs forbid unknown
    fields)."""

    vehicle: VehicleId
    seq: SeqNo
    stamp_ns: Annotated[Nanoseconds, msgspec.Meta(description="wall-clock time of the measurement")]
    east: Position
    north: Position
    psi: Annotated[
        float,
        msgspec.Meta(ge=-1.0e6, le=1.0e6, description="heading, rad, counter-clockwise from east"),
    ]
    v: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e4, description="forward speed, m/s")]
    # Optional error bounds of the sensing (half-widths); 0 = exact sensing as in the paper.
    pos_err: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)] = 0.0
    v_err: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e4)] = 0.0
    # How far ``stamp_ns`` may be from the true measurement time on the gateway's wall
    # clock beyond the configured skew bound (e.g. a TIMESYNC round trip's half); the
    # engine adds it to the state's worst-case age.
    stamp_err_ns: Annotated[int, msgspec.Meta(ge=0, le=10**12)] = 0

    def __post_init__(self) -> None:
        _finite(self, ("east", "north", "psi", "v", "pos_err", "v_err"))


class Setpoint(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A decision proposed by the untrusted controller, in the model's terms (k, a),
    naming the plan waypoint it heads for."""

    vehicle: VehicleId
    seq: SeqNo
    stamp_ns: Annotated[
        Nanoseconds, msgspec.Meta(description="controller wall-clock time at sending")
    ]
    waypoint: Annotated[WaypointRef, msgspec.Meta(description="id of a plan waypoint")]
    k: Annotated[float, msgspec.Meta(description="curvature, 1/m, > 0 turns left")]
    a: Annotated[float, msgspec.Meta(description="acceleration, m/s^2")]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k) and math.isfinite(self.a)):  # the error names which
            _finite(self, ("k", "a"))


CommandSource = Literal["accepted", "fallback"]


class Command(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What goes to the actuators: a checked setpoint or the trusted fallback.

    The actuator side must stop using it after ``valid_until_ns`` (monotonic clock of the
    gateway host, and ``valid_until_wall_ns`` on the wall clock): the model assumes a
    new decision at least every T. It must apply a command only if its ``seq`` is
    newer than the one it holds: the gateway's box for the next decision assumes the
    decisions take effect in the order they were made (monitor/predict.py).
    """

    vehicle: VehicleId
    seq: SeqNo
    decision_seq: SeqNo
    source: CommandSource
    reason: str
    waypoint: str
    k: float
    a: float
    v_target: Annotated[
        float, msgspec.Meta(ge=0.0, description="speed at the end of the cycle, m/s")
    ]
    decided_ns: Nanoseconds
    valid_until_ns: Nanoseconds
    valid_until_wall_ns: Nanoseconds
    # The controller's seq of the setpoint this decision answers (None: watchdog etc.).
    setpoint_seq: int | None = None
    # The speed profile the command stands for (the execution contract): from
    # ``v_basis`` at ``decided_ns``, the speed changes at ``a`` and stops at 0:
    # v(t) = max(0, v_basis + a (t - decided_ns)). ``v_target`` is v(decided + T). A
    # speed-target actuator is sent v(t) again every cycle, so a fallback's target falls
    # at the braking rate instead of holding.
    v_basis: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0


class Status(msgspec.Struct, frozen=True):
    """The gateway's health, for the ``status`` queryable and the console line."""

    vehicle: str
    healthy: bool
    state: Annotated[
        str, msgspec.Meta(description="the engine's: waiting, running, fallback, stopped")
    ]
    decisions: int
    accepted: int
    fallbacks: int
    rejected_setpoints: int
    malformed: int
    plant_failures: int
    current_waypoint: Annotated[str, msgspec.Meta(description="the plan waypoint being headed for")]
    waypoints_reached: int
    config_hash: Annotated[
        str, msgspec.Meta(description="SHA-256 of the engine config's JSON, first 16 hex digits")
    ]
    # The decision log since the writer started: records written (gap records included)
    # and records refused (the queue was full or the writer failed).
    log_records: int = 0
    log_dropped: int = 0
    log_bytes: Annotated[
        int, msgspec.Meta(description="bytes in this run's log files, as of the last flush")
    ] = 0
    # Commands or decisions a transport failed to send (the other transports still got
    # them), and inputs dropped before the engine (undecodable state, filtered frames).
    sink_errors: int = 0
    rejected_inputs: int = 0
    # Inputs that arrived after shutdown began: not decided, nothing sent for them.
    after_shutdown: int = 0
    # Check-to-send time (the clock read for a decision to the return of the last
    # transport's send), measured on every command: the longest, and how many took
    # longer than the engine's actuation_bound_s (the box was aged by that bound).
    send_max_us: Annotated[float, msgspec.Meta(description="microseconds")] = 0.0
    send_overruns: int = 0
    # Records the live view (gateway/live_view.py) dropped rather than let a decision
    # wait for it; 0 without a live view.
    live_dropped: int = 0
