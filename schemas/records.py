"""The decision log's records (MCAP channels /decision, /state, /setpoint, /plan).

Each is a frozen msgspec Struct written as JSON with its JSON Schema, so Foxglove opens
the log and the audit can recompute every decision from what is recorded here.

Schema evolution: fields are only added, with defaults; never renamed, retyped or
removed, so old logs still decode.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams, Verdict

# "plant": the fallback a plant-monitor failure issued at once (on_plant_failure).
DecisionKind = Literal["setpoint", "watchdog", "malformed", "shutdown", "plant"]
Outcome = Literal["accepted", "rejected"]
# The gateway host's two clocks (gateway/engine.py Clock), as every record's times are.
MonoNs = Annotated[int, msgspec.Meta(description="the gateway host's monotonic clock, ns")]
WallNs = Annotated[int, msgspec.Meta(description="the gateway host's wall clock, Unix-epoch ns")]


class RelativeBox(msgspec.Struct, frozen=True):
    """The waypoint in the robot frame (docs/model.md) with the half-widths of its box.

    The box covers the rounding of the frame transform and the sensing error bounds:
    the monitor accepts only if the formula holds on the whole box. For a decision it
    also covers how far the robot may have moved since the state was measured
    (``age_s``, at curvatures up to ``kappa``; gateway/engine.py ``aged_box``): the
    monitor is evaluated at the current state (docs/model.md), and the sample is older.
    """

    x: Annotated[float, msgspec.Meta(description="waypoint ahead of the robot (box centre), m")]
    y: Annotated[float, msgspec.Meta(description="waypoint left of the robot (box centre), m")]
    vl: Annotated[float, msgspec.Meta(description="lowest arrival speed at the waypoint, m/s")]
    vh: Annotated[float, msgspec.Meta(description="highest arrival speed at the waypoint, m/s")]
    v: Annotated[float, msgspec.Meta(description="forward speed at the box centre, m/s")]
    dxy: Annotated[float, msgspec.Meta(description="half-width of x and y (max norm), m")] = 0.0
    dv: Annotated[float, msgspec.Meta(description="half-width of v, m/s")] = 0.0
    age_s: Annotated[float, msgspec.Meta(description="how long the box was aged for, s")] = 0.0
    kappa: Annotated[
        float, msgspec.Meta(description="largest |curvature| the box was aged with, 1/m")
    ] = 0.0
    # How the box was aged: "aged" (any motion the plant allows, docs/model.md Plant with
    # any k up to kappa and any a in [-B, A]) or "predicted" (along the decisions in
    # force since the measurement, monitor/predict.py).
    rule: str = "aged"
    # Which part of the uncertain times a predicted box covers: (i, of n) of the
    # measurement time and (j, of m) of the actuation time; (0, 1, 0, 1) is all of it.
    split: tuple[int, int, int, int] = (0, 1, 0, 1)


class DecisionRecord(msgspec.Struct, frozen=True, kw_only=True):
    """One decision: what was proposed, what the state was, what the monitor said,
    and what was sent (docs/model.md, "Controller monitor", "Fallback")."""

    seq: Annotated[int, msgspec.Meta(description="the decision's number (Command.decision_seq)")]
    vehicle: str
    kind: Annotated[
        DecisionKind,
        msgspec.Meta(
            description="what was decided on: a setpoint, the watchdog's silence, a malformed"
            " setpoint, shutdown, a plant-monitor failure (plant)"
        ),
    ]
    decided_mono_ns: MonoNs
    decided_wall_ns: WallNs
    # The setpoint's receipt (kinds "setpoint" and "malformed"): the decision's clock reading.
    received_mono_ns: MonoNs | None = None
    received_wall_ns: WallNs | None = None
    setpoint: Annotated[Setpoint | None, msgspec.Meta(description="the setpoint decided on")] = None
    setpoint_error: Annotated[
        str | None, msgspec.Meta(description="why the setpoint did not decode (malformed)")
    ] = None
    state: Annotated[
        StateSample | None, msgspec.Meta(description="the sensed state the decision used")
    ] = None
    # When ``state`` was received.
    state_received_mono_ns: MonoNs | None = None
    current_waypoint: Annotated[
        str, msgspec.Meta(description="the plan's current waypoint (a fallback heads for it)")
    ]
    waypoint: Annotated[str | None, msgspec.Meta(description="the setpoint's waypoint")] = None
    params: ModelParams
    relative: RelativeBox | None = None
    # When the whole box was inconclusive: the boxes, each for a part of the uncertain
    # actuation time, on which the monitor was checked (all must pass to accept).
    relative_parts: tuple[RelativeBox, ...] = ()
    verdict: Verdict | None = None
    outcome: Outcome
    reasons: tuple[str, ...] = ()
    command: Command | None = None
    fallback_verdict: Verdict | None = None


class StateRecord(msgspec.Struct, frozen=True, kw_only=True):
    """A state sample with its plant-monitor verdict against the decision in force."""

    seq: Annotated[int, msgspec.Meta(description="the state's number, counted by the engine")]
    vehicle: str
    received_mono_ns: MonoNs
    received_wall_ns: WallNs
    sample: StateSample
    # The decision in force at the sample's measurement (None: none was): its seq, the
    # time since it t (docs/model.md "Plant monitor"), its waypoint in the robot frame,
    # its curvature k and acceleration a, and the plant monitor's verdict on the sample.
    decision_seq: int | None = None
    t: Annotated[float | None, msgspec.Meta(description="time since the decision, s")] = None
    relative: RelativeBox | None = None
    k: Annotated[float | None, msgspec.Meta(description="1/m")] = None
    a: Annotated[float | None, msgspec.Meta(description="m/s^2")] = None
    plant: Verdict | None = None
    rejected: Annotated[
        str | None, msgspec.Meta(description="why the state was screened out before any check")
    ] = None
    current_waypoint: str
    advanced_to: Annotated[
        str | None, msgspec.Meta(description="the waypoint plan progress moved on to")
    ] = None


class SetpointRecord(msgspec.Struct, frozen=True, kw_only=True):
    """A setpoint as it arrived, including malformed input and its error."""

    received_mono_ns: MonoNs
    received_wall_ns: WallNs
    transport: str
    raw: Annotated[
        str | None, msgspec.Meta(description="the payload: UTF-8 text as is, else base64:...")
    ] = None
    setpoint: Setpoint | None = None
    error: str | None = None
    decision_seq: Annotated[int | None, msgspec.Meta(description="the decision it led to")] = None


class PlanRecord(msgspec.Struct, frozen=True, kw_only=True):
    """The trusted plan in force. The plan the gateway starts with is attached to the log
    file; a plan swapped in at run time (Zenoh ``plan``) is carried here, in ``content``
    (its JSON text), so the audit can recompute the fallbacks decided under it."""

    name: str
    source: Annotated[str, msgspec.Meta(description="the plan file's path")]
    sha256: Annotated[str, msgspec.Meta(description="of the plan file's bytes, hex")]
    start: Annotated[str, msgspec.Meta(description="the start waypoint's id")]
    waypoints: int
    segments: int
    content: str | None = None


class RejectedInputRecord(msgspec.Struct, frozen=True, kw_only=True):
    """An input that never reached the engine (undecodable state or plan, a filtered
    MAVLink frame): what, where, and why."""

    received_mono_ns: MonoNs
    received_wall_ns: WallNs
    transport: str
    channel: Annotated[
        str, msgspec.Meta(description="state, plan, or the MAVLink link: controller, vehicle")
    ]
    error: str
    raw: Annotated[
        str | None, msgspec.Meta(description="the payload: UTF-8 text as is, else base64:...")
    ] = None


class ExecutionLimitsRecord(msgspec.Struct, frozen=True, kw_only=True):
    """The execution limits rule 7a checks from this record on (``/<vehicle>/
    execution_limits``; gateway/execution_limits.py): written when they change at run
    time (an ArduPilot Rover's parameters read or changed, ``set_vehicle_limits``). The
    limits at the start are the chained config's ``engine.execution_limits`` (a PX4
    rover's ``[px4_zenoh.params]`` folded in). The audit re-checks every accepted
    command against the limits in force at its decision: the latest of these records
    before it in the log, else the config's."""

    changed_mono_ns: MonoNs
    changed_wall_ns: WallNs
    # What changed them: "vehicle" (the limits a transport read from the vehicle).
    source: Literal["vehicle"] = "vehicle"
    # What the vehicle reported (None: nothing, or the report was withdrawn).
    reported: ExecutionLimits | None = None
    # What the engine checks from now on: the tighter of the configured and the reported.
    in_force: ExecutionLimits | None = None
