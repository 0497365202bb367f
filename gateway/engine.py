"""The decision engine: pure, transport-free, clock handed in (docs/model.md; h11-style).

Inputs are events -- a state sample, a proposed setpoint, a clock tick, a malformed
payload, shutdown -- each with the ``Clock`` reading at which it happened. Outputs are
records and commands. The engine never reads a clock, opens a socket or starts a
thread, so tests drive it with a fake clock and the simulator drives the same engine.

Rules, in the order they are applied to a setpoint (any failure rejects it):

1. the engine is stopped (after shutdown)                        -> ``stopped``
2. it names another vehicle                                      -> ``vehicle``
3. its own stamp is older than ``max_setpoint_age_s``            -> ``stale``
4. its stamp is ahead of our wall clock by > ``max_clock_skew_s`` -> ``future``
4a. its stamp is not newer than the newest setpoint already screened (a duplicate, a
   replay or a reordered packet)                                -> ``out-of-order``
5. no state sample, or the newest was received more than ``max_state_age_s`` ago or
   measured (its own stamp) more than that plus the skew bound ago -> ``no-state`` /
   ``state-stale``
6. the waypoint it names is neither the current target nor a successor in the plan -> ``out-of-plan``
7. the controller monitor, Feas and Go at the sensed speed, is not certainly true for
   the command as the actuator executes it (``_as_executed``: the speed cap), on the box
   of every state the rover may be in when the command takes effect, toward the plan's
   CURRENT waypoint (a named successor is only a branch hint): the sample's frame box,
   aged by its worst-case age (receipt, or stamp + skew bound + stamp error; plus the
   actuation bound) along the decisions in force (``_predicted``, monitor/predict.py),
   split into parts where inconclusive; or, with no decision certainly in force at the
   measurement or a sample that failed the plant monitor, ``aged_box``  -> ``monitor``
7a. the vehicle's execution limits would change it (turn-rate cap and slew, lateral
   acceleration, speed ramp: ``execution_violation``, gateway/execution_limits.py, at the
   box's highest speed over the cycle)                          -> ``execution-limit``
8. else: accepted, forwarded as executed (``accepted``, or ``accepted-capped``).

A rejected setpoint is replaced by the fallback (policy ``brake``: docs/model.md
"Fallback", a = max(-B, -v_hi/T) for the box's highest speed, its speed profile from the
box's lowest speed, steering k* = 2y/(x^2+y^2) toward the waypoint when k* keeps Ann on
the whole box, else the last accepted k; with a stale state a = -B from the speed bound
carried from the decision in force; policy ``project``, for a setpoint that passed
rules 1-6 and failed only the monitor: the admissible a nearest the proposal, with the
proposed k, if Feas holds for it and the full monitor then accepts -- else ``brake``).
Every command is valid for T from its decision and carries its speed profile
(``v_basis``); an actuator applies only newer commands.

State samples run the plant monitor at their measurement time against the decision in
force then (a braked rover at rest with the acceleration it executes, 0); a failure
against an accepted decision issues the fallback at once (``on_plant_failure``). They
advance the plan when the target is certainly within eps, or its ball was certainly
crossed since the previous sample (at a branch: the successor the controller named
last, else the first). The watchdog (tick) issues a fallback when no decision was made
for T minus ``watchdog_guard_s``: the model assumes a decision at least every T.
"""

from __future__ import annotations

import bisect
import hashlib
import itertools
import math
import operator
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Literal, NamedTuple

import msgspec
from roverguard.gateway.execution_limits import execution_violation, tightest
from roverguard.gateway.plan import Plan
from roverguard.monitor.admissible import (
    Budget,
    BudgetExhausted,
    admissible_accelerations,
    intersect,
    nearest_in,
)
from roverguard.monitor.arith import up
from roverguard.monitor.checks import (
    Box,
    BoxCheck,
    check_annulus_box,
    check_annulus_drift_box,
    check_ctrl,
    check_ctrl_box,
    check_feasible,
    check_plant_box,
    ctrl_box_check,
    ctrl_point_box_check,
)
from roverguard.monitor.frames import relative_waypoint
from roverguard.monitor.model import fallback_acceleration, steering_curvature
from roverguard.monitor.predict import (
    Enclosure,
    Piece,
    advance_all,
    drive,
    merge_stretches,
    widen,
)
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.schemas.model import ModelParams, RelativeWaypoint, Verdict
from roverguard.schemas.plan import Waypoint
from roverguard.schemas.records import DecisionKind, DecisionRecord, RelativeBox, StateRecord

# Relative error bound of the frame transform (two subtractions, one rotation with
# correctly rounded products and sums, sin/cos within 1 ulp): well under 8 ulps of
# |dx| + |dy|; 2^-48 (16x that) is used, plus the smallest normal for underflow.
FRAME_REL_ERROR = 2.0**-48
FRAME_ABS_ERROR = 2.2250738585072014e-308
# Policy "project" aims this far (relative) inside the boundary; see _projected.
PROJECTION_MARGIN = 1e-9
_NOT_PREDICTED = object()
"""``Engine._predicted``'s memo: no entry (None is an answer: not available)."""
SPLIT_DEPTH = 3
"""When the predicted box is inconclusive, the uncertain actuation time is halved up to
this many times (at most 2^3 boxes, 15 checks in all) before the setpoint is rejected."""
MONITOR_REASONS = frozenset({"monitor", "annulus-drift", "execution-limit"})
"""The first reasons of a setpoint the controller monitor rejected: the model's formula,
Ann narrowed by a yaw-rate actuator's drift, or the vehicle's execution limits (rule 7a)
(what counts as a ctrl-monitor failure)."""
PROJECTION_TRIES = 8
"""Box checks a projected acceleration gets, each halfway closer to the middle of the
admitted interval, before the policy brakes instead."""
PROJECTION_EVALUATIONS = 160
"""Monitor evaluations the search for a projected acceleration may make (both speeds
together; monitor/admissible.py, Budget) before the policy brakes instead: it decides
under the gateway's lock, and the box it checks is aged only to the decision's start."""


def relative_box(plan: Plan, sample: StateSample, waypoint_id: str) -> RelativeBox:
    """The waypoint in the robot frame (docs/model.md), with the half-widths that make the
    monitor's verdict sound: the frame transform's rounding and the sensing error."""
    wp = plan.waypoint(waypoint_id)
    x, y = relative_waypoint(sample.east, sample.north, sample.psi, wp.east, wp.north)
    spread = abs(wp.east - sample.east) + abs(wp.north - sample.north)
    dxy = spread * FRAME_REL_ERROR + FRAME_ABS_ERROR + sample.pos_err
    return RelativeBox(x=x, y=y, vl=wp.vl, vh=wp.vh, v=sample.v, dxy=dxy, dv=sample.v_err)


def aged_box(
    relative: RelativeBox, params: ModelParams, age_s: float, kappa: float, turn_slack: float = 0.0
) -> RelativeBox:
    """``relative`` (measured ``age_s`` ago) widened to hold the state now (docs/model.md,
    Plant: the robot drives at most S = v_hi age + A age^2/2 along arcs of curvature at
    most ``kappa``): the waypoint moves by at most S (the robot's displacement) plus
    r kappa S (the heading's turn, r = its distance), and the speed by at most max(A, B)
    age. A yaw-rate actuator may turn ``turn_slack`` (rad) more than kappa S: the
    waypoint then turns by that much more about the robot, and the robot's path bends
    by at most turn_slack S. Every step rounds up, so the box holds the real-valued bound."""
    if age_s <= 0.0:
        return msgspec.structs.replace(relative, age_s=0.0, kappa=kappa)
    nx, inf = math.nextafter, math.inf  # up(x) = nextafter(x, inf), without the call
    v_high = nx(relative.v + relative.dv, inf)
    driven = nx(nx(v_high * age_s, inf) + nx(nx(0.5 * params.A * age_s, inf) * age_s, inf), inf)
    distance = nx(nx(abs(relative.x) + abs(relative.y), inf) + nx(2.0 * relative.dxy, inf), inf)
    moved = nx(driven + nx(nx(distance * kappa, inf) * driven, inf), inf)
    if turn_slack > 0.0:
        moved = nx(moved + nx(nx(distance + driven, inf) * turn_slack, inf), inf)
    return msgspec.structs.replace(
        relative,
        dxy=nx(relative.dxy + moved, inf),
        dv=nx(relative.dv + nx(max(params.A, params.B) * age_s, inf), inf),
        age_s=age_s,
        kappa=kappa,
    )


class YawRateInputs(NamedTuple):
    """What bounds a yaw-rate actuator's speed estimate for a decision (docs/model.md "The
    command as executed"): the reading's speed error (m/s), the largest change of
    acceleration since the decision's sample was measured (|a_i - a| over the decisions
    in force since; m/s^2), that sample's worst-case age at actuation and its stamp's
    error (s), and how long one yaw rate is held (s)."""

    v_err: float
    a_change: float
    age_s: float
    stamp_err_s: float
    hold_s: float


def yaw_rate_speed_errors(a: float, inputs: YawRateInputs) -> tuple[float, float]:
    """How far the speed a yaw-rate actuator's yaw rate stands for, v_est = v_sensed + a
    (t - t_measured) (adapters/mavlink_mapping.py ``actuation_setpoint``: the newest
    reading carried along the command in force), is from the true speed while the
    decision (a) is in force: the reading's error; since the reading (at least as new as
    the decision's sample), the accelerations in force before this decision's actuation
    that differ from a; the reading's stamp error times |a|; and the speed change over a
    held yaw rate, |a| hold. (The largest, the mean over the hold: with |a| hold / 2.)
    Rounded up."""
    nx, inf = math.nextafter, math.inf  # up(x) = nextafter(x, inf), without the call
    held = nx(abs(a) * inputs.hold_s, inf)
    stale = nx(inputs.a_change * inputs.age_s, inf)
    stamp = nx(abs(a) * inputs.stamp_err_s, inf)
    before_hold = nx(nx(inputs.v_err + stale, inf) + stamp, inf)
    return nx(before_hold + held, inf), nx(before_hold + nx(0.5 * held, inf), inf)


def yaw_rate_turn_error_rate(k: float, speed_error: float) -> float:
    """The largest |omega - k v| (rad/s) while a decision (k, a) is in force, for a
    yaw-rate actuator (EngineConfig.steering): omega = k v_est, ``speed_error`` the
    largest of ``yaw_rate_speed_errors``. Rounded up."""
    return up(abs(k) * speed_error)


def yaw_rate_turn_error(k: float, mean_speed_error: float, T: float) -> float:
    """How far the heading a yaw-rate actuator drives may differ from the plant's k s over
    one decision's life (rad): the integral over [0, T] of |omega - k v| <= T |k| times
    the mean speed error (``yaw_rate_speed_errors``). Rounded up."""
    return up(up(abs(k) * T) * mean_speed_error)


def annulus_drift(relative: RelativeBox, a: float, T: float, turn_error: float) -> float:
    """The band value's drift over a decision's life (model.py ANNULUS_DRIFT, m): g' = x
    (omega - k v), so |delta g| <= max|x| integral |omega - k v| <= (|x| + r + S)
    ``turn_error``, with S = v_hi T + max(a, 0) T^2 / 2 the farthest the robot drives
    (|x| changes at most at the speed). Rounded up."""
    v_high = up(relative.v + relative.dv)
    driven = up(up(v_high * T) + up(up(0.5 * max(a, 0.0) * T) * T))
    x_far = up(up(abs(relative.x) + relative.dxy) + driven)
    return up(x_far * turn_error)


def state_age_ns(
    decided_mono_ns: int,
    decided_wall_ns: int,
    received_mono_ns: int,
    stamp_ns: int,
    skew_ns: int = 0,
    stamp_err_ns: int = 0,
    actuation_ns: int = 0,
) -> int:
    """How old a state is when a decision on it is executed (its worst case): since its
    receipt, or since its measurement by its own stamp (the trusted sensing's clock,
    which may run ahead of ours by up to the skew bound, plus the stamp's own error),
    whichever is longer; then the check-to-actuation bound on top."""
    measured = decided_wall_ns - stamp_ns + skew_ns + stamp_err_ns
    return max(0, decided_mono_ns - received_mono_ns, measured) + actuation_ns


def curvature_bound(history: Sequence[tuple[int, float]], since_ns: int, eps: float) -> float:
    """The largest |k| in force at any time from ``since_ns`` on: the decision in force
    then and every later one (``history``: (decided_mono_ns, |k|), in time order). With
    no decision in force then, 1/eps: the largest curvature Ann admits."""
    bound = 0.0
    in_force_then = False
    for decided_ns, magnitude in reversed(history):
        if magnitude > bound:
            bound = magnitude
        if decided_ns <= since_ns:
            in_force_then = True
            break
    if not in_force_then:
        bound = max(bound, 1.0 / eps)
    return bound


def xy_boxes(relative: RelativeBox) -> tuple[Box, Box]:
    """The x and y boxes of a relative waypoint, one more ulp outward."""
    d = relative.dxy
    x_box = (math.nextafter(relative.x - d, -math.inf), math.nextafter(relative.x + d, math.inf))
    y_box = (math.nextafter(relative.y - d, -math.inf), math.nextafter(relative.y + d, math.inf))
    return x_box, y_box


def v_box(relative: RelativeBox) -> Box:
    """The speed box: the point when sensing is exact, never below 0."""
    if relative.dv == 0.0:
        return (relative.v, relative.v)
    return (
        max(0.0, math.nextafter(relative.v - relative.dv, -math.inf)),
        math.nextafter(relative.v + relative.dv, math.inf),
    )


class Clock(NamedTuple):
    """A clock reading handed to the engine: monotonic and wall time, integer ns."""

    mono_ns: int
    wall_ns: int


class EngineError(Exception):
    """An impossible step (a programming error in the shell, never bad input)."""


class DecisionOutcome:
    """A decision: the command, and the record of it. The controller monitor's margins
    (for the record only) are added when ``record`` is first read: the gateway sends the
    command before it reads the record (gateway/runtime.py), so they are not on the
    command's path. An accepted setpoint's record is built then too (``build``, from
    values captured at decision time), so it is the same whenever it is read."""

    __slots__ = ("_build", "_pending", "_record", "command")

    def __init__(
        self,
        record: DecisionRecord | None,
        command: Command | None,
        pending: BoxCheck | None = None,
        build: Callable[[Verdict], DecisionRecord] | None = None,
    ) -> None:
        if (record is None) != (build is not None and pending is not None):
            raise ValueError("a decision outcome needs its record, or a builder and its check")
        self._record = record
        self.command = command
        self._pending = pending
        self._build = build

    @property
    def record(self) -> DecisionRecord:
        record = self._record
        if record is not None and self._pending is None:
            return record
        pending = self._pending
        assert pending is not None
        verdict = pending.with_margins()
        build = self._build
        if build is not None:
            record = build(verdict)
        else:
            assert record is not None
            record = msgspec.structs.replace(record, verdict=verdict)
        self._record, self._pending, self._build = record, None, None
        return record


@dataclass(frozen=True)
class StateOutcome:
    record: StateRecord
    advanced: bool
    # The fallback a plant-monitor failure issued at once (on_plant_failure = "fallback").
    decision: DecisionOutcome | None = None


@dataclass(slots=True)
class _InForce:
    """The decision in force, which the plant monitor checks states against."""

    seq: int
    waypoint: str
    k: float
    a: float
    decided_mono_ns: int
    accepted: bool = False  # a checked setpoint (the model's ctrl), not a fallback
    # The highest speed the rover may have had when it took effect (inf: unknown).
    v_high: float = math.inf
    # A yaw-rate actuator's largest |omega - k v| under it, rad/s (0: it drives k).
    turn_rate_error: float = 0.0
    # The run of one motion it belongs to (Engine._runs), numbered as made; 0: not known.
    run: int = 0


@dataclass
class _Sensed:
    sample: StateSample
    received: Clock
    # The plant monitor rejected this sample against the decision in force: the model
    # no longer explains the motion, so decisions on it use the conservative box.
    departed: bool = False


@dataclass
class Counters:
    decisions: int = 0
    accepted: int = 0
    fallbacks: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    malformed: int = 0
    states: int = 0
    plant_failures: int = 0
    waypoints_reached: int = 0
    watchdog: int = 0


EngineState = Literal["waiting", "running", "fallback", "stopped"]


def config_hash(config: EngineConfig) -> str:
    """A short, stable hash of the configuration, for status and log metadata."""
    return hashlib.sha256(msgspec.json.encode(config)).hexdigest()[:16]


class Engine:
    """The gateway's decision engine (see the module docstring for its rules)."""

    def __init__(self, config: EngineConfig, plan: Plan) -> None:
        self.config = config
        self.plan = plan
        self.params = config.params
        _check_plan_against_cap(plan, config.speed_cap_mps)
        successors = plan.successors(plan.start_id)
        if not successors:
            raise EngineError(f"plan {plan.name!r}: the start waypoint has no successor")
        self._current = successors[0]
        self._sensed: _Sensed | None = None
        self._in_force: _InForce | None = None
        self._last_decision_mono: int | None = None
        self._last_accepted_k = 0.0
        self._named_successor: str | None = None
        self._newest_setpoint_ns: int | None = None
        self._seq = 0
        self._state_seq = 0
        self._command_seq = 0
        self._state: EngineState = "waiting"
        # Recent decisions: which one was in force when a state was measured (the plant
        # monitor), the speed they allow (_speed_high), the curvatures the robot may have
        # driven since (curvature_bound). Kept for as long as a state can be fresh, plus
        # the decision in force before that.
        self._decisions: deque[_InForce] = deque()
        # Their decision times, for bisection while they are in order (a clock that went
        # back makes ``_window`` walk them instead, until those decisions are dropped),
        # and their |k|, a and turn-rate error (the extremes over the newest few are
        # read from the right, without a step per older decision: _extremes_since).
        self._decision_times: deque[int] = deque()
        self._k_abs: deque[float] = deque()
        self._accels: deque[float] = deque()
        self._turn_rate_errors: deque[float] = deque()
        self._dropped = 0  # decisions dropped from the left so far: index + this = ordinal
        # The last _extremes_since: (since_ns, first ordinal, end ordinal, its answer).
        # The same time asked again with no decision made since (a decision's box, then
        # its yaw-rate inputs) is answered from it; the next decision on the same sample
        # asks from the same first decision, and only the ones made since are read.
        self._extremes_memo: tuple[int, int, int, tuple[int, float, float, float, float]] | None = (
            None
        )
        self._decisions_out_of_order = 0
        self._k_horizon_ns = round(
            (config.max_state_age_s + config.max_clock_skew_s + self.params.T) * 1e9
        )
        # The screening thresholds in ns, as floats (the comparisons are unchanged).
        self._max_setpoint_age_ns = config.max_setpoint_age_s * 1e9
        self._max_skew_ns = config.max_clock_skew_s * 1e9
        self._max_state_age_ns = config.max_state_age_s * 1e9
        self._max_measured_age_ns = (config.max_state_age_s + config.max_clock_skew_s) * 1e9
        self._skew_ns = round(config.max_clock_skew_s * 1e9)
        self._actuation_ns = round(config.actuation_bound_s * 1e9)
        self._speed_cap = config.speed_cap_mps
        self._execution_limits = config.execution_limits
        self._yaw_rate = config.steering == "yaw-rate"
        # The last relative box (sample, waypoint, plan -> box): at 1000 Hz about ten
        # setpoints are checked on each 100 Hz sample, each with its own aged_box.
        self._relative_memo: tuple[StateSample, str, Plan, RelativeBox] | None = None
        # _predicted's memo: (what it holds for, {split: boxes}); the version moves with
        # every change to the decisions in force and to the sensed state.
        self._predicted_version = 0
        self._window_memo: tuple[int, int, list[_InForce], list[int]] | None = None
        self._may_be_memo: (
            tuple[tuple[int, _Sensed, str, Clock], tuple[float, float, float] | None] | None
        ) = None
        self._runs_memo: (
            tuple[list[_InForce], tuple[list[int], list[int], list[_InForce], list[int]]] | None
        ) = None
        self._yaw_rate_memo: (
            tuple[int, _Sensed | None, Clock, float, tuple[float, float]] | None
        ) = None
        self._predicted_memo: tuple[
            tuple[_Sensed, RelativeBox, Clock, bool, int] | None,
            dict[tuple[int, int], list[RelativeBox] | None],
        ] = (None, {})
        self.counters = Counters()
        self._T_ns = round(self.params.T * 1e9)
        self._watchdog_ns = round((self.params.T - config.watchdog_guard_s) * 1e9)
        self._hash = config_hash(config)

    # -- queries ---------------------------------------------------------------------
    @property
    def current_waypoint(self) -> str:
        return self._current

    @property
    def state(self) -> EngineState:
        return self._state

    def status(self) -> Status:
        c = self.counters
        return Status(
            vehicle=self.config.vehicle,
            healthy=self._state in ("running", "waiting"),
            state=self._state,
            decisions=c.decisions,
            accepted=c.accepted,
            fallbacks=c.fallbacks,
            rejected_setpoints=sum(c.rejected.values()),
            malformed=c.malformed,
            plant_failures=c.plant_failures,
            current_waypoint=self._current,
            waypoints_reached=c.waypoints_reached,
            config_hash=self._hash,
        )

    def next_deadline_ns(self) -> int | None:
        """Monotonic time by which the watchdog must run (for the shell's timer)."""
        if self._state == "stopped" or self._last_decision_mono is None:
            return None
        return self._last_decision_mono + self._watchdog_ns

    # -- events ----------------------------------------------------------------------
    def replace_plan(self, plan: Plan) -> None:
        """A new trusted plan: progress restarts at its start's first successor. The
        decision in force names a waypoint of the old plan, so the plant monitor waits
        for the next decision."""
        _check_plan_against_cap(plan, self.config.speed_cap_mps)
        successors = plan.successors(plan.start_id)
        if not successors:
            raise EngineError(f"plan {plan.name!r}: the start waypoint has no successor")
        self.plan = plan
        self._current = successors[0]
        self._named_successor = None
        self._in_force = None

    def on_state(self, sample: StateSample, now: Clock) -> StateOutcome:
        """A sensed state: plant monitor against the decision in force; plan progress."""
        self.counters.states += 1
        self._state_seq += 1
        reason = self._screen_state(sample, now)
        if reason is not None:
            return StateOutcome(self._state_record(sample, now, rejected=reason), advanced=False)
        previous = self._sensed
        self._sensed = _Sensed(sample, now)
        if self._state == "waiting":
            self._state = "running"

        plant: Verdict | None = None
        relative: RelativeBox | None = None
        t: float | None = None
        # The plant monitor runs at the sample's measurement time (its stamp, mapped to
        # our monotonic clock), against the decision in force then, not at its receipt.
        measured_mono = now.mono_ns - max(0, now.wall_ns - sample.stamp_ns)
        in_force = self._in_force_at(measured_mono)
        decision: DecisionOutcome | None = None
        if in_force is not None:
            relative = self._relative(sample, in_force.waypoint)
            t = (measured_mono - in_force.decided_mono_ns) / 1e9
            boxes = self._plant_boxes(relative, in_force, t)
            plant = check_plant_box(self.params, boxes)
            if not plant.ok:
                # Margins say by how much, where it failed; a passing sample's would
                # cost every state (100 Hz and more) its encoding and the GIL's time.
                plant = check_plant_box(self.params, boxes, margins=True)
                self.counters.plant_failures += 1
                # Only a checked decision's failure means the motion left the model: the
                # fallback is trusted, not Go-checked (it need not keep Ann).
                reaction = self.config.on_plant_failure if in_force.accepted else "count"
                if reaction != "count":
                    self._sensed.departed = True

        advanced_to = self._advance(sample, previous, now)
        if (
            plant is not None
            and not plant.ok
            and in_force is not None
            and in_force.accepted
            and self.config.on_plant_failure == "fallback"
            and self._state != "stopped"
        ):
            # After the plan's progress: the fallback heads for the waypoint now current.
            decision = self._reject(now, kind="plant", reasons=("plant",))
        record = self._state_record(
            sample,
            now,
            decision_seq=None if in_force is None else in_force.seq,
            t=t,
            relative=relative,
            k=None if in_force is None else in_force.k,
            a=None if in_force is None else in_force.a,
            plant=plant,
            advanced_to=advanced_to,
        )
        return StateOutcome(record, advanced=advanced_to is not None, decision=decision)

    def _state_record(self, sample: StateSample, now: Clock, **checked: Any) -> StateRecord:
        """The record of a state received now, toward the waypoint now current."""
        return StateRecord(
            seq=self._state_seq,
            vehicle=self.config.vehicle,
            received_mono_ns=now.mono_ns,
            received_wall_ns=now.wall_ns,
            sample=sample,
            current_waypoint=self._current,
            **checked,
        )

    def set_vehicle_limits(self, limits: ExecutionLimits | None) -> None:
        """The execution limits the vehicle reports (rule 7a): from now on the tighter of
        these and the configured ones are checked; None: the configured ones only."""
        self._execution_limits = tightest(self.config.execution_limits, limits)

    @property
    def execution_limits(self) -> ExecutionLimits | None:
        """The limits rule 7a checks now (configured, tightened by the vehicle's)."""
        return self._execution_limits

    def _execution_violation(
        self, k: float, a: float, relative: RelativeBox, now: Clock
    ) -> str | None:
        """Rule 7a for (k, a) on ``relative`` after the decision in force. The vehicle
        may be driving the yaw rate of the decision in force, or -- none yet, or it may
        have expired by the time this one takes effect (the actuator then stops: yaw
        rate 0) -- none: the slew is checked from each."""
        limits = self._execution_limits
        if limits is None:
            return None
        v_high = up(relative.v + relative.dv)
        T = self.params.T
        in_force = self._in_force
        if in_force is not None:
            why = execution_violation(limits, k, a, v_high, in_force.k, T)
            live = now.mono_ns + self._actuation_ns < in_force.decided_mono_ns + self._T_ns
            if why is not None or live:
                return why
        return execution_violation(limits, k, a, v_high, 0.0, T)

    def _in_force_at(self, mono_ns: int) -> _InForce | None:
        """The decision in force at ``mono_ns``: the newest made by then."""
        for decision in reversed(self._decisions):
            if decision.decided_mono_ns <= mono_ns:
                return decision
        return None

    def on_setpoint(self, setpoint: Setpoint, now: Clock) -> DecisionOutcome:
        """A proposed decision: accept it unchanged, or replace it by the fallback."""
        reason = self._screen(setpoint, now)
        if reason is not None:
            return self._reject(now, kind="setpoint", reasons=(reason,), setpoint=setpoint)
        sensed = self._sensed
        assert sensed is not None  # _screen guarantees a fresh state
        # Always the plan's current waypoint: naming a successor is only a hint for the
        # branch to take once the current goal ball is certainly reached (_advance).
        target = self._current
        # The cheap sound box first (a young state at a moderate speed passes on it);
        # then the prediction along the decisions in force, then its parts.
        relative = self._aged_relative(sensed, target, now)
        a, capped = self._as_executed(relative, setpoint.a)
        check = self._ctrl_check(relative, setpoint.k, a)
        if not check.ok:
            predicted = self._decision_relative(sensed, target, now)
            if predicted.rule == "predicted":
                relative = predicted
                a, capped = self._as_executed(relative, setpoint.a)
                check = self._ctrl_check(relative, setpoint.k, a)
        parts: tuple[RelativeBox, ...] = ()
        if (
            not check.ok
            and relative.rule == "predicted"
            and not self._fails_where_it_may_be(sensed, target, now, setpoint.k, a)
        ):
            split = self._split_check(sensed, target, now, setpoint.k, a)
            if split is not None:
                parts, check = tuple(split[0]), split[1]
        verdict = check.verdict
        failed = None
        if not verdict.ok:
            failed = "monitor"
        elif self._yaw_rate and not self._drift_keeps_ann(parts or (relative,), setpoint.k, a, now):
            # The model accepts it, but the yaw rate the actuator holds would not drive
            # it: its drift leaves Ann's band within the cycle.
            failed = "annulus-drift"
        if failed is not None:
            return self._reject(
                now,
                kind="setpoint",
                reasons=(failed,),
                setpoint=setpoint,
                relative=relative,
                verdict=check,
            )
        violation = (
            None
            if self._execution_limits is None
            else self._execution_violation(setpoint.k, a, relative, now)
        )
        if violation is not None:
            return self._reject(
                now, kind="setpoint", reasons=("execution-limit", violation), setpoint=setpoint
            )
        if setpoint.waypoint != self._current:
            self._named_successor = setpoint.waypoint
        command = self._command(
            now,
            "accepted",
            "accepted-capped" if capped else "accepted",
            target,
            setpoint.k,
            a,
            relative.v,
            setpoint,
            up(relative.v + relative.dv),
        )
        self._last_accepted_k = setpoint.k
        self.counters.accepted += 1
        if self._state == "fallback":
            self._state = "running"
        # The record is built after the command is out (DecisionOutcome), from what the
        # engine holds now.
        seq, sensed_now, current = self._seq, self._sensed, self._current

        def build(with_margins: Verdict) -> DecisionRecord:
            return self._record(
                now,
                kind="setpoint",
                outcome="accepted",
                setpoint=setpoint,
                relative=relative,
                relative_parts=parts,
                verdict=with_margins,
                command=command,
                at=(seq, sensed_now, current),
            )

        return DecisionOutcome(None, command, check, build)

    def on_malformed(self, error: str, now: Clock) -> DecisionOutcome:
        """A payload on the setpoint channel that did not decode: rejected, fail closed."""
        self.counters.malformed += 1
        return self._reject(now, kind="malformed", reasons=("malformed",), setpoint_error=error)

    def on_tick(self, now: Clock) -> DecisionOutcome | None:
        """The watchdog: a fallback if no decision was made for T minus the guard."""
        deadline = self.next_deadline_ns()
        if deadline is None or now.mono_ns < deadline:
            return None
        self.counters.watchdog += 1
        return self._reject(now, kind="watchdog", reasons=("watchdog",))

    def on_shutdown(self, now: Clock) -> DecisionOutcome:
        """Stop accepting; issue the fallback one last time."""
        outcome = self._reject(now, kind="shutdown", reasons=("shutdown",))
        self._state = "stopped"
        return outcome

    # -- rules -----------------------------------------------------------------------
    def _screen(self, setpoint: Setpoint, now: Clock) -> str | None:
        """Rules 1-6 of the module docstring; None if the setpoint may be checked."""
        config = self.config
        if self._state == "stopped":
            return "stopped"
        if setpoint.vehicle != config.vehicle:
            return "vehicle"
        age_ns = now.wall_ns - setpoint.stamp_ns
        if age_ns > self._max_setpoint_age_ns:
            return "stale"
        if -age_ns > self._max_skew_ns:
            return "future"
        if self._newest_setpoint_ns is not None and setpoint.stamp_ns <= self._newest_setpoint_ns:
            return "out-of-order"
        self._newest_setpoint_ns = setpoint.stamp_ns
        sensed = self._sensed
        if sensed is None:
            return "no-state"
        if not self._state_fresh(sensed, now):
            return "state-stale"
        if setpoint.waypoint != self._current and setpoint.waypoint not in self.plan.successors(
            self._current
        ):
            return "out-of-plan"
        return None

    def _state_fresh(self, sensed: _Sensed, now: Clock) -> bool:
        """The newest state is young enough to decide on: received within
        ``max_state_age_s``, and measured (by its own stamp) within that plus the clock
        skew bound -- a sensor repeating an old sample, or a backlog drained after a
        stall, does not make an old state look fresh."""
        received_age = now.mono_ns - sensed.received.mono_ns
        measured_age = now.wall_ns - sensed.sample.stamp_ns
        return received_age <= self._max_state_age_ns and measured_age <= self._max_measured_age_ns

    def _screen_state(self, sample: StateSample, now: Clock) -> str | None:
        """Why a state sample cannot be used, or None: another vehicle's, from the future
        beyond the skew bound, older than the newest (an older measurement never
        replaces a newer one) or the newest again."""
        if sample.vehicle != self.config.vehicle:
            return "vehicle"
        if sample.stamp_ns - now.wall_ns > self._max_skew_ns:
            return "future"
        previous = self._sensed
        if previous is not None and sample.stamp_ns < previous.sample.stamp_ns:
            return "out-of-order"
        if previous is not None and sample.stamp_ns == previous.sample.stamp_ns:
            return "repeat"  # the same measurement again: it must not look fresh again
        return None

    def _relative(self, sample: StateSample, waypoint_id: str) -> RelativeBox:
        """``relative_box`` (a pure function of its arguments: samples are frozen),
        remembered for the last sample and waypoint."""
        memo = self._relative_memo
        plan = self.plan
        if memo is not None and memo[0] is sample and memo[1] == waypoint_id and memo[2] is plan:
            return memo[3]
        box = relative_box(plan, sample, waypoint_id)
        self._relative_memo = (sample, waypoint_id, plan, box)
        return box

    def _decision_relative(self, sensed: _Sensed, waypoint_id: str, now: Clock) -> RelativeBox:
        """The relative box a decision at ``now`` is checked on: the sample's, carried to
        the decision's actuation along the decisions in force (``_predicted``), or,
        where that is not available, widened for any motion the plant allows since the
        measurement (``aged_box``)."""
        base = self._relative(sensed.sample, waypoint_id)
        predicted = self._predicted(sensed, base, now)
        if predicted is not None:
            return predicted[0]
        return self._aged_relative(sensed, waypoint_id, now)

    def _aged_relative(self, sensed: _Sensed, waypoint_id: str, now: Clock) -> RelativeBox:
        """The sample's box widened for any motion the plant allows since the measurement
        (``aged_box``: any a in [-B, A], any curvature up to the largest in force):
        sound, cheaper than the prediction, and enough whenever the state is young."""
        sample = sensed.sample
        base = self._relative(sample, waypoint_id)
        age_ns = state_age_ns(
            now.mono_ns,
            now.wall_ns,
            sensed.received.mono_ns,
            sample.stamp_ns,
            self._skew_ns,
            sample.stamp_err_ns,
            self._actuation_ns,
        )
        # The measurement less the actuation bound: the newest decision made by then was
        # in force when the sample was measured.
        kappa, rate = self._in_force_since(now.mono_ns - age_ns)
        slack = up(rate * (age_ns / 1e9)) if rate > 0.0 else 0.0
        return aged_box(base, self.params, age_ns / 1e9, kappa, slack)

    @property
    def _k_history(self) -> list[tuple[int, float]]:
        """(decided_mono_ns, |k|) of the decisions kept, oldest first: curvature_bound's
        input."""
        return list(zip(self._decision_times, self._k_abs, strict=True))

    def _curvature_since(self, since_ns: int) -> float:
        """``curvature_bound(self._k_history, since_ns, eps)``."""
        return self._in_force_since(since_ns)[0]

    def _in_force_since(self, since_ns: int) -> tuple[float, float]:
        """Over the decisions in force at ``since_ns`` or later (the newest made by then
        and every later one): the largest |k| (``curvature_bound``: at least 1/eps, the
        largest Ann admits, when none was made by then) and, for a yaw-rate actuator,
        the largest turn-rate error (else 0). While the decisions are in order the first
        is found by bisection and the rest read from the right of the deques, without a
        step per older decision; otherwise the walk."""
        yaw_rate = self._yaw_rate
        if self._decisions_out_of_order:
            kappa = curvature_bound(self._k_history, since_ns, self.params.eps)
            if not yaw_rate:
                return kappa, 0.0
            # _window(t) starts at the newest made by t less the actuation bound.
            window, _ = self._window(since_ns + self._actuation_ns)
            return kappa, max(map(_TURN_RATE_ERROR, window), default=0.0)
        start, kappa, rate, _, _ = self._extremes_since(since_ns)
        if start < 0:  # none in force then: the largest Ann admits
            kappa = max(kappa, 1.0 / self.params.eps)
        return kappa, rate if yaw_rate else 0.0

    def _extremes_since(self, since_ns: int) -> tuple[int, float, float, float, float]:
        """While the decisions are in order: (start, the largest |k|, the largest
        turn-rate error, the largest and the smallest a) over the newest made by
        ``since_ns`` and every later one -- ``start`` its index, -1 when none was made by
        then (over all kept; with none kept 0, 0, -inf, inf). For a curvature actuator
        only |k| is read (the rest stays 0, -inf, inf: nothing asks). Remembered for the first
        decision's ordinal: asked again from there (the next decision on the same
        sample), only the decisions made since are read."""
        times = self._decision_times
        end = self._dropped + len(times)
        memo = self._extremes_memo
        if memo is not None and memo[0] == since_ns and memo[2] == end:
            return memo[3]
        start = bisect.bisect_right(times, since_ns) - 1
        first = self._dropped + max(0, start)
        if memo is not None and memo[1] == first and memo[2] <= end:
            _, k_max, rate_max, a_max, a_min = memo[3]
            new = end - memo[2]  # the decisions made since: the newest ``new``
        else:
            k_max, rate_max, a_max, a_min = 0.0, 0.0, -math.inf, math.inf
            new = end - first
        yaw_rate = self._yaw_rate  # (else only |k| is asked for: the rest stays as it is)
        if new == 1:  # the usual case: the previous decision
            k_max = max(k_max, self._k_abs[-1])
            if yaw_rate:
                rate_max = max(rate_max, self._turn_rate_errors[-1])
                a_new = self._accels[-1]
                a_max, a_min = max(a_max, a_new), min(a_min, a_new)
        elif new:
            k_max = max(k_max, *itertools.islice(reversed(self._k_abs), new))
            if yaw_rate:
                rate_max = max(rate_max, *itertools.islice(reversed(self._turn_rate_errors), new))
                accels = list(itertools.islice(reversed(self._accels), new))
                a_max = max(a_max, *accels)
                a_min = min(a_min, *accels)
        found = (start, k_max, rate_max, a_max, a_min)
        self._extremes_memo = (since_ns, first, end, found)
        return found

    # -- a yaw-rate actuator's turn (EngineConfig.steering) -----------------------------
    def _yaw_rate_errors(self, a: float, now: Clock) -> tuple[float, float]:
        """``yaw_rate_speed_errors`` of a decision with acceleration ``a`` made now, on
        its ``_yaw_rate_inputs_now``. Remembered for the decision being made (its Ann
        check and its command ask with the same a)."""
        sensed = self._sensed
        memo = self._yaw_rate_memo
        if (
            memo is not None
            and memo[0] == self._predicted_version
            and memo[1] is sensed
            and memo[2] == now
            and memo[3] == a
        ):
            return memo[4]
        errors = yaw_rate_speed_errors(a, self._yaw_rate_inputs_now(a, now))
        self._yaw_rate_memo = (self._predicted_version, sensed, now, a, errors)
        return errors

    def _yaw_rate_inputs_now(self, a: float, now: Clock) -> YawRateInputs:
        """``YawRateInputs`` for a decision with acceleration ``a`` made now: the largest
        |a_i - a| over the decisions in force since its sample's measurement (A + B
        where the history does not reach back)."""
        sensed = self._sensed
        params = self.params
        hold = self.config.yaw_rate_hold_s
        if sensed is None:
            return YawRateInputs(0.0, params.A + params.B, 0.0, 0.0, hold)
        oldest = self._ages(sensed, now)[1]
        since = now.mono_ns - oldest
        # Over _window(since): from the newest made by since less the actuation bound,
        # which must exist (the history reaches back to the measurement).
        if self._decisions_out_of_order:
            window, _ = self._window(since)
            reaches = bool(window) and window[0].decided_mono_ns + self._actuation_ns <= since
            accels = list(map(_ACCEL, window))
            a_max, a_min = max(accels, default=0.0), min(accels, default=0.0)
        else:
            start, _, _, a_max, a_min = self._extremes_since(since - self._actuation_ns)
            reaches = start >= 0
        # |a_i - a| is largest at the extreme a_i (rounding is monotone); A + B where the
        # history does not reach back.
        a_change = max(abs(a_max - a), abs(a_min - a)) if reaches else params.A + params.B
        sample = sensed.sample
        return YawRateInputs(
            sample.v_err,
            a_change,
            (oldest + self._actuation_ns) / 1e9,
            sample.stamp_err_ns / 1e9,
            hold,
        )

    def _drift_keeps_ann(
        self, boxes: Sequence[RelativeBox], k: float, a: float, now: Clock
    ) -> bool:
        """For a yaw-rate actuator: Ann with the band narrowed by the drift its turn may
        add over the decision's life (model.py ANNULUS_DRIFT) on every box; always true
        for an actuator that drives the curvature itself."""
        if not self._yaw_rate:
            return True
        T, eps = self.params.T, self.params.eps
        turn = yaw_rate_turn_error(k, self._yaw_rate_errors(a, now)[1], T)
        for box in boxes:
            drift = annulus_drift(box, a, T, turn)
            if not check_annulus_drift_box(eps, box.x, box.y, box.dxy, k, drift).ok:
                return False
        return True

    def _as_executed(self, relative: RelativeBox, a: float) -> tuple[float, bool]:
        """The acceleration an actuator with a speed cap executes for ``a`` (docs/model.md,
        Plant: constant a over the cycle): the command's profile from the sensed speed
        may not pass the cap, so a is reduced to reach it at T (rounded down, so the
        profile stays at or below the cap). (a, whether it was reduced)."""
        cap = self._speed_cap
        T = self.params.T
        if cap <= 0.0 or relative.v + a * T <= cap:
            return a, False
        reduced = (cap - relative.v) / T
        while relative.v + reduced * T > cap:
            reduced = math.nextafter(reduced, -math.inf)
        return min(a, reduced), True

    # -- prediction along the decisions in force (monitor/predict.py) -------------------
    def _ages(self, sensed: _Sensed, now: Clock) -> tuple[int, int]:
        """(youngest, oldest) age the sample can have now, ns: measured before its
        receipt, and at its stamp within the skew bound and the stamp's own error."""
        sample = sensed.sample
        received_age = now.mono_ns - sensed.received.mono_ns
        stamp_age = now.wall_ns - sample.stamp_ns
        slack = self._skew_ns + sample.stamp_err_ns
        return max(0, received_age, stamp_age - slack), max(0, received_age, stamp_age + slack)

    def _window(self, since_ns: int) -> tuple[list[_InForce], list[int]]:
        """The decisions that may be in force from ``since_ns`` on (the newest made by
        then, within the actuation bound, and every later one), oldest first, with
        their decision times (for bisection). Remembered for the last ``since_ns`` until
        the decisions change (``_predicted_version``): a decision asks for the same
        window several times (its yaw-rate inputs, its command, its prediction); the
        lists are never modified."""
        memo = self._window_memo
        if memo is not None and memo[0] == self._predicted_version and memo[1] == since_ns:
            return memo[2], memo[3]
        act = self._actuation_ns
        decisions = self._decisions
        if not self._decisions_out_of_order:
            # In order, the newest made by ``since_ns`` less the bound is the oldest kept.
            start = max(0, bisect.bisect_right(self._decision_times, since_ns - act) - 1)
            count = len(decisions) - start  # the newest few: read from the right
            window = list(itertools.islice(reversed(decisions), count))
            window.reverse()
            times = list(itertools.islice(reversed(self._decision_times), count))
            times.reverse()
        else:
            window = []
            for decision in reversed(decisions):
                window.append(decision)
                if decision.decided_mono_ns + act <= since_ns:
                    break
            window.reverse()
            times = [d.decided_mono_ns for d in window]
        self._window_memo = (self._predicted_version, since_ns, window, times)
        return window, times

    def _hull(
        self, window: list[_InForce], times: list[int], t0: float, t1: float
    ) -> tuple[float, float, float, float, float] | None:
        """(k_lo, k_hi, a_lo, a_hi, turn_rate_error) of the decisions possibly in force at some time in
        [t0, t1] (mono ns): a decision takes effect up to the actuation bound after it
        is made. None when the history does not reach back to a decision certainly in
        force at t0, or one of them may have expired (its valid_until passed: the
        actuator then brakes on its own, which is not a decision)."""
        newest = bisect.bisect_right(times, t1) - 1  # the newest made by t1
        act, T_ns = self._actuation_ns, self._T_ns
        oldest = bisect.bisect_right(times, t0 - act) - 1
        if newest - oldest < 16 or not all(
            itertools.starmap(operator.le, itertools.pairwise(times))
        ):  # a short walk, or times out of order (where bisection means nothing)
            return _hull_walk(times, times, window, newest, t0, t1, act, T_ns)
        # The same walk's answer by slices (times in order): the oldest it reaches is the
        # newest made by t0 less the bound; none of the decisions from there on may have
        # expired before the next took effect (or t1); the hull keeps, among equal
        # values, the newest's, as the walk does.
        if oldest < 0:
            return None
        if t1 > times[newest] + T_ns:  # the next one takes effect after t1
            return None
        span = times[oldest : newest + 1]
        # With no gap above T less the bound, none can have expired (the usual case,
        # found without a step per decision); else each pair decides.
        widest = max(map(operator.sub, span[1:], span[:-1]), default=0)
        if widest > T_ns - act and any(
            min(t1, later + act) > earlier + T_ns for earlier, later in itertools.pairwise(span)
        ):
            return None
        motions = window[newest : oldest - 1 if oldest > 0 else None : -1]
        ks = list(map(_K, motions))
        accels = list(map(_ACCEL, motions))
        turn = max(0.0, *map(_TURN_RATE_ERROR, motions))
        return min(ks), max(ks), min(accels), max(accels), turn

    def _runs(
        self, window: list[_InForce], times: list[int]
    ) -> tuple[list[int], list[int], list[_InForce], list[int]]:
        """The window (in decision-time order) as runs of consecutive decisions with the
        same motion (k, a and turn-rate error, signs included), each made within T less
        the actuation bound of the one before: (first decision times, last decision
        times, one decision of each run). Within such a run no decision can expire
        before the next takes effect, and which of them is in force changes no hull, so
        ``_pieces`` walks runs instead of decisions (a stale fallback re-sends the same
        brake every setpoint: at 1 kHz ~100 decisions are one run). A stretch that ends
        at a decision time counts that decision as possibly in force, so the switch time
        before each run's first decision stays a point (``edges``: the latest decision
        time, or one plus the actuation bound, before it). Remembered for the window
        (``_window`` never modifies its lists)."""
        memo = self._runs_memo
        if memo is not None and memo[0] is window:
            return memo[1]
        reach = self._T_ns - self._actuation_ns
        firsts: list[int] = []
        lasts: list[int] = []
        motions: list[_InForce] = []
        previous: _InForce | None = None
        numbers = list(map(_RUN, window))
        unnumbered = window
        if 0 not in numbers:  # all numbered by ``_command``: one step a run
            unnumbered = []
            index = 0
            for _, members in itertools.groupby(numbers):
                count = len(list(members))
                firsts.append(times[index])
                lasts.append(times[index + count - 1])
                motions.append(window[index])
                index += count
        for decision, decided in zip(unnumbered, times[: len(unnumbered)], strict=True):
            # ``_command``'s numbering rule, applied here to a window it did not number.
            if (
                previous is not None
                and decided <= lasts[-1] + reach
                and _same_motion(previous, decision)
            ):
                lasts[-1] = decided
            else:
                firsts.append(decided)
                lasts.append(decided)
                motions.append(decision)
            previous = decision
        act = self._actuation_ns
        edges: list[int] = []
        for first in firsts[1:]:
            before = bisect.bisect_left(times, first) - 1
            settled = bisect.bisect_left(times, first - act) - 1
            if before >= 0:
                edges.append(times[before])
            if settled >= 0:
                edges.append(times[settled] + act)
        runs = (firsts, lasts, motions, edges)
        self._runs_memo = (window, runs)
        return runs

    def _pieces(
        self, window: list[_InForce], times: list[int], t0: float, t1: float
    ) -> list[Piece] | None:
        """The plant's stretch over [t0, t1] (mono ns), of known duration: one piece
        between consecutive switch times (a decision, its actuation bound later), and
        consecutive pieces with the same curvatures and accelerations as one (the same
        motions: a controller that holds its decision adds no pieces)."""
        act = self._actuation_ns
        T_ns = self._T_ns
        if all(itertools.starmap(operator.le, itertools.pairwise(times))):
            # Runs of one motion switch nothing inside them (``_runs``): only a run's
            # first decision is a switch time, and a run expires with its last.
            firsts, lasts, motions, edges = self._runs(window, times)
            in_order = True
        else:  # unordered decision times: every decision on its own, by bisection
            firsts, lasts, motions, edges = times, times, window, []
            in_order = False
        points = [t0, t1]
        for decided in firsts:
            if t0 < decided < t1:
                points.append(decided)
            if t0 < decided + act < t1:
                points.append(decided + act)
        for edge in edges:
            if t0 < edge < t1:
                points.append(edge)
        points.sort()
        n = len(firsts)
        newest = bisect.bisect_right(firsts, points[0]) - 1

        def stretches() -> Iterator[tuple[float, tuple[float, float, float, float, float] | None]]:
            # ``_hull_walk`` of each stretch from the newest run begun by its end, found
            # by a pointer that only moves on (the ends increase; bisection where the
            # times are not in order).
            nonlocal newest
            for begin, end in itertools.pairwise(points):
                if end <= begin:
                    continue
                if in_order:
                    while newest + 1 < n and firsts[newest + 1] <= end:
                        newest += 1
                else:
                    newest = bisect.bisect_right(firsts, end) - 1
                yield end - begin, _hull_walk(firsts, lasts, motions, newest, begin, end, act, T_ns)

        merged = merge_stretches(stretches())
        if merged is None:
            return None
        return [Piece(ns / 1e9, ns / 1e9, *hull) for ns, hull in merged]

    def _stretch(
        self, window: list[_InForce], times: list[int], t0: float, t1: float, coarse: bool
    ) -> list[Piece] | None:
        """``_pieces`` over [t0, t1], or (``coarse``) one piece of the hull of every
        decision possibly in force in it, for the whole known duration: any motion under
        them has its k and a in that hull at every moment (monitor/predict.py)."""
        if not coarse:
            return self._pieces(window, times, t0, t1)
        if t1 <= t0:
            return []
        hull = self._hull(window, times, t0, t1)
        if hull is None:
            return None
        duration = (t1 - t0) / 1e9
        return [Piece(duration, duration, *hull)]

    def _optional_piece(
        self, window: list[_InForce], times: list[int], t0: float, t1: float
    ) -> Piece | None:
        """A stretch over [t0, t1] that may last anywhere from 0 to all of it."""
        hull = self._hull(window, times, t0, t1)
        if hull is None:
            return None
        return Piece(0.0, (t1 - t0) / 1e9, *hull)

    def _predicted(
        self, sensed: _Sensed, base: RelativeBox, now: Clock, split: tuple[int, int] = (1, 1)
    ) -> list[RelativeBox] | None:
        """``_predict``, remembered for the decision being made: its check, its split
        parts and its fallback (the box, the speed bounds, the steering's parts) ask for
        the same predictions. A pure function of the sample (and whether it departed),
        the base box, the clock reading and the decisions in force, which ``_command``
        and ``on_state`` change (``_predicted_version``); the lists are never modified."""
        at = (sensed, base, now, sensed.departed, self._predicted_version)
        memo = self._predicted_memo
        if not (
            memo[0] is not None
            and memo[0][0] is sensed
            and memo[0][1] is base
            and memo[0][2] == now
            and memo[0][3] == at[3]
            and memo[0][4] == at[4]
        ):
            memo = self._predicted_memo = (at, {})
        found = memo[1].get(split, _NOT_PREDICTED)
        if found is not _NOT_PREDICTED:
            return found  # type: ignore[return-value]
        boxes = self._predict(sensed, base, now, split)
        memo[1][split] = boxes
        return boxes

    def _predict(
        self, sensed: _Sensed, base: RelativeBox, now: Clock, split: tuple[int, int] = (1, 1)
    ) -> list[RelativeBox] | None:
        """The boxes holding the state at actuation, predicted along the decisions in
        force (monitor/predict.py). Two times are uncertain: the measurement (within
        [now - oldest, now - youngest] age) and the actuation (within [now, now +
        bound]); ``split`` cuts each into that many parts, one box per pair. None when
        the prediction is not available (no decision certainly in force at the
        measurement, an expired one since, or the sample departed from the model)."""
        if sensed.departed and self.config.on_plant_failure != "count":
            return None
        youngest, oldest = self._ages(sensed, now)
        measured_lo = now.mono_ns - oldest
        measured_hi = now.mono_ns - youngest
        act = self._actuation_ns
        n_measured, n_actuated = split
        window, times = self._window(measured_lo)
        # Many motions since the measurement (a fast controller on an old state, a
        # backlog after a stall): each stretch is one piece of their hull, sound and
        # wider, at a cost that no longer grows with the number of decisions.
        coarse = len(set(map(_RUN, window))) > MAX_EXACT_RUNS
        v_low, v_high = v_box(base)
        start = Enclosure(base.x, base.y, base.dxy, v_low, v_high)
        kappa = 0.0
        at_decision: list[Enclosure] = []
        for i in range(n_measured):
            lo = measured_lo + (measured_hi - measured_lo) * i // n_measured
            hi = measured_lo + (measured_hi - measured_lo) * (i + 1) // n_measured
            pieces = [] if hi <= lo else [self._optional_piece(window, times, lo, hi)]
            exact = self._stretch(window, times, hi, now.mono_ns, coarse)
            if exact is None or None in pieces:
                return None
            pieces.extend(exact)
            for p in pieces:
                if p is not None:
                    kappa = max(kappa, abs(p.k_lo), abs(p.k_hi))
            at_decision.append(advance_all(start, [p for p in pieces if p is not None]))
        horizon_s = (oldest + act) / 1e9
        config = self.config
        drift = up(config.model_deviation_mps * horizon_s)
        speed_drift = up(config.model_deviation_mps2 * horizon_s)
        boxes: list[RelativeBox] = []
        for j in range(n_actuated):
            lo = now.mono_ns + act * j // n_actuated
            hi = now.mono_ns + act * (j + 1) // n_actuated
            tail = self._stretch(window, times, now.mono_ns, lo, coarse) if lo > now.mono_ns else []
            if tail is None:
                return None
            if hi > lo:
                optional = self._optional_piece(window, times, lo, hi)
                if optional is None:
                    return None
                tail.append(optional)
            for index, enclosure in enumerate(at_decision):
                part = widen(advance_all(enclosure, tail), drift, speed_drift)
                boxes.append(
                    RelativeBox(
                        x=part.x,
                        y=part.y,
                        vl=base.vl,
                        vh=base.vh,
                        v=0.5 * part.v_lo + 0.5 * part.v_hi,
                        dxy=part.r,
                        dv=up(0.5 * part.v_hi - 0.5 * part.v_lo) if part.v_hi > part.v_lo else 0.0,
                        age_s=horizon_s,
                        kappa=kappa,
                        rule="predicted",
                        split=(index, n_measured, j, n_actuated),
                    )
                )
        return boxes

    def _splits(self, sensed: _Sensed, waypoint_id: str, now: Clock) -> Iterator[list[RelativeBox]]:
        """The predicted box in ever finer parts: each round doubles the parts of the
        uncertain time (measurement or actuation) whose parts are longer, up to
        2^SPLIT_DEPTH boxes; stops where the prediction is not available."""
        base = self._relative(sensed.sample, waypoint_id)
        youngest, oldest = self._ages(sensed, now)
        measured_span, actuated_span = oldest - youngest, self._actuation_ns
        n_measured = n_actuated = 1
        for _ in range(SPLIT_DEPTH):
            if measured_span / n_measured >= actuated_span / n_actuated:
                n_measured *= 2
            else:
                n_actuated *= 2
            parts = self._predicted(sensed, base, now, (n_measured, n_actuated))
            if parts is None:
                return
            yield parts

    def _may_be(
        self, sensed: _Sensed, waypoint_id: str, now: Clock
    ) -> tuple[float, float, float] | None:
        """A state the rover may really be in now (docs/model.md, Plant), as (x, y, v)
        of the waypoint: the sample as sensed, measured at its youngest age, driven along
        the decisions in force each taking effect as it was made, at its own k and a (no
        turn error, no deviation: all within what the prediction allows), in floats.
        None where a decision may have expired on the way (the actuator braked)."""
        memo = self._may_be_memo
        key = (self._predicted_version, sensed, waypoint_id, now)
        if memo is not None and memo[0] == key:
            return memo[1]
        base = self._relative(sensed.sample, waypoint_id)
        measured = now.mono_ns - self._ages(sensed, now)[0]
        window, times = self._window(measured)
        first = bisect.bisect_right(times, measured) - 1
        point: tuple[float, float, float] | None = None
        if first >= 0 and not self._decisions_out_of_order:
            x, y, v = base.x, base.y, base.v
            since, current = measured, window[first]
            expired = False
            for decision, decided in zip(window[first + 1 :], times[first + 1 :], strict=True):
                if decided > now.mono_ns:
                    break
                expired |= decided > current.decided_mono_ns + self._T_ns
                x, y, v = drive(x, y, v, current.k, current.a, (decided - since) / 1e9)
                since, current = decided, decision
            expired |= now.mono_ns > current.decided_mono_ns + self._T_ns
            x, y, v = drive(x, y, v, current.k, current.a, (now.mono_ns - since) / 1e9)
            if not expired:  # an expired one: the actuator braked on its own, not modelled
                point = (x, y, v)
        self._may_be_memo = (key, point)
        return point

    def _fails_where_it_may_be(
        self, sensed: _Sensed, waypoint_id: str, now: Clock, k: float, a: float
    ) -> bool:
        """Whether the controller monitor, on the real numbers, rejects (k, a) at a state
        the rover may be in (``_may_be``; its float arcs err by far less than the
        prediction's margins): then a part of any split of the predicted box holds that
        state and fails, so splitting (milliseconds) cannot accept."""
        point = self._may_be(sensed, waypoint_id, now)
        if point is None:
            return False
        x, y, v = point
        wp = self.plan.waypoint(waypoint_id)
        try:
            waypoint = RelativeWaypoint(x=x, y=y, vl=wp.vl, vh=wp.vh)
        except (ValueError, msgspec.ValidationError):
            return False
        return not check_ctrl(self.params, v, waypoint, k, a).ok

    def _split_check(
        self, sensed: _Sensed, waypoint_id: str, now: Clock, k: float, a: float
    ) -> tuple[list[RelativeBox], BoxCheck] | None:
        """The monitor on the predicted box split by the uncertain times: each round
        doubles the parts of the one whose parts are longer, up to 2^SPLIT_DEPTH boxes.
        The parts and one part's check when every part passes, else None."""
        for parts in self._splits(sensed, waypoint_id, now):
            first: BoxCheck | None = None
            for part in parts:
                check = ctrl_box_check(self.params, self._ctrl_boxes(part, k, a))
                if not check.ok:
                    break
                first = first or check
            else:
                assert first is not None
                return parts, first
        return None

    def _ctrl_check(self, relative: RelativeBox, k: float, a: float) -> BoxCheck:
        """``ctrl_box_check`` on ``_ctrl_boxes(relative, k, a)``, without the mapping."""
        x_box, y_box = xy_boxes(relative)
        return ctrl_point_box_check(
            self.params, x_box, y_box, v_box(relative), k, a, relative.vl, relative.vh
        )

    def _ctrl_boxes(self, relative: RelativeBox, k: float, a: float) -> dict[str, Box]:
        x_box, y_box = xy_boxes(relative)
        return {
            "x": x_box,
            "y": y_box,
            "v": v_box(relative),
            "k": (k, k),
            "a": (a, a),
            "vl": (relative.vl, relative.vl),
            "vh": (relative.vh, relative.vh),
        }

    def _plant_boxes(self, relative: RelativeBox, in_force: _InForce, t: float) -> dict[str, Box]:
        """PM's inputs. A braking decision whose speed profile reached 0 stops there (the
        plant's domain v >= 0: the actuators never reverse), so a rover braked to a
        standstill is checked with the acceleration it executes, not one that would
        take it below 0 (which failed PM.brake on every sample while parked)."""
        a = in_force.a
        tau = self.params.T - t
        v_low = v_box(relative)[0]
        if a < 0.0 and tau > 0.0 and v_low + a * tau < 0.0:
            a = 0.0 if v_low == 0.0 else max(a, math.nextafter(-v_low / tau, 0.0))
            while a < 0.0 and v_low + a * tau < 0.0:
                a = math.nextafter(a, 0.0)
        boxes = self._ctrl_boxes(relative, in_force.k, a)
        boxes["t"] = (t, t)
        return boxes

    def _advance(self, sample: StateSample, previous: _Sensed | None, now: Clock) -> str | None:
        """Plan progress: the target is reached when the robot is certainly within eps
        of it (docs/model.md, goal ball): for every position the sensing error allows, with
        the distance rounded up -- advancing early would drop the target's speed limit
        before the robot is in its ball -- or when the path since the previous sample
        certainly passed through the ball (``_passed_through``)."""
        eps = self.params.eps
        eps_squared = math.nextafter(eps * eps, -math.inf)
        err = sample.pos_err
        for target in (self._current,):
            wp = self.plan.waypoint(target)
            de = up(up(abs(wp.east - sample.east)) + err)
            dn = up(up(abs(wp.north - sample.north)) + err)
            inside = up(up(de * de) + up(dn * dn)) <= eps_squared
            if inside or (previous is not None and self._passed_through(wp, previous, sample, now)):
                successors = self.plan.successors(target)
                if not successors:
                    return None
                named = self._named_successor
                chosen = named if named in successors else successors[0]
                assert chosen is not None
                self._current = chosen
                self._named_successor = None
                self.counters.waypoints_reached += 1
                return chosen
        return None

    def _passed_through(
        self, wp: Waypoint, previous: _Sensed, sample: StateSample, now: Clock
    ) -> bool:
        """The path between two consecutive samples certainly came within eps of the
        waypoint: a fast rover can cross the goal ball between two samples. The path is
        a curve of length at most L (from the first sample's upper speed at A over the
        time between the stamps) and curvature at most kappa (the largest in force
        since); every point of the chord then lies within kappa L^2 / 2 of the path
        (the path's projection onto the chord covers it, and a curve whose heading
        turns at most kappa per metre strays from its chord by at most that). So the
        path came within d + err + kappa L^2 / 2 of the waypoint, d its distance to the
        chord between the sensed positions and err the larger sensing error; checked in
        exact rational arithmetic."""
        before = previous.sample
        dt_ns = sample.stamp_ns - before.stamp_ns + before.stamp_err_ns + sample.stamp_err_ns
        if dt_ns <= 0:
            return False
        eps = self.params.eps
        # The same test first on a float bound at least as large as ``near`` below
        # (relative slack far above the few roundings, absolute slack above any
        # subnormal's): far from the ball by it is far by ``near`` too, without the
        # rationals. A non-finite bound compares False and goes on to the exact test.
        dt_f = dt_ns / 1e9
        length_f = (before.v + before.v_err) * dt_f + self.params.A * dt_f * dt_f / 2
        if _both_far(wp, before, sample, length_f * (1.0 + 1e-9) + 1e-12 + eps):
            return False
        dt = Fraction(dt_ns, 10**9)
        length = (Fraction(before.v) + Fraction(before.v_err)) * dt + Fraction(
            self.params.A
        ) * dt * dt / 2
        # Far from the ball on both sides: nothing to check (the common case).
        if _both_far(wp, before, sample, float(length) + eps):
            return False
        since = now.mono_ns - self._ages(previous, now)[1]
        kappa = Fraction(self._curvature_since(since))
        margin = (
            Fraction(eps)
            - max(Fraction(before.pos_err), Fraction(sample.pos_err))
            - kappa * length * length / 2
        )
        if margin < 0:
            return False
        x0, y0 = Fraction(before.east), Fraction(before.north)
        ex, ey = Fraction(sample.east) - x0, Fraction(sample.north) - y0
        wx, wy = Fraction(wp.east) - x0, Fraction(wp.north) - y0
        chord2 = ex * ex + ey * ey
        # The sensed positions farther apart than the rover can have driven (plus both
        # sensing errors): the samples are not a motion of the model (a glitch, a jump),
        # and a chord through the ball says nothing about the path.
        reach = length + Fraction(before.pos_err) + Fraction(sample.pos_err)
        if chord2 > reach * reach:
            return False
        # The waypoint's squared distance to the chord: to its nearer end where its
        # projection falls outside, else |w|^2 less the projection's square (exact).
        along = wx * ex + wy * ey
        if along <= 0 or along >= chord2:
            end_x, end_y = (wx, wy) if along <= 0 else (wx - ex, wy - ey)
            distance2 = end_x * end_x + end_y * end_y
        else:
            distance2 = wx * wx + wy * wy - along * along / chord2
        return distance2 <= margin * margin

    # -- decisions -------------------------------------------------------------------
    def _reject(
        self,
        now: Clock,
        *,
        kind: DecisionKind,
        reasons: tuple[str, ...],
        setpoint: Setpoint | None = None,
        setpoint_error: str | None = None,
        relative: RelativeBox | None = None,
        verdict: BoxCheck | None = None,
    ) -> DecisionOutcome:
        if setpoint is not None:
            self.counters.rejected[reasons[0]] = self.counters.rejected.get(reasons[0], 0) + 1
        command, fallback_verdict, why, used, parts = self._fallback(now, setpoint, relative)
        if self._state != "stopped":
            self._state = "fallback"
        self.counters.fallbacks += 1
        record = self._record(
            now,
            kind=kind,
            outcome="rejected",
            setpoint=setpoint,
            setpoint_error=setpoint_error,
            # The box the fallback was computed on (the monitored one, else the state's
            # at this decision): the audit recomputes the fallback from it.
            relative=relative if relative is not None else used,
            # A steering fallback checked part by part (``_steering_keeps_ann``).
            relative_parts=parts,
            verdict=None if verdict is None else verdict.verdict,
            reasons=(*reasons, why),
            command=command,
            fallback_verdict=fallback_verdict,
        )
        return DecisionOutcome(record, command, verdict)

    def _fallback(
        self, now: Clock, setpoint: Setpoint | None, relative: RelativeBox | None
    ) -> tuple[Command, Verdict | None, str, RelativeBox | None, tuple[RelativeBox, ...]]:
        """The trusted fallback (docs/model.md, "Fallback"), by the configured policy; with
        the box it was computed on, and the parts its steering was checked on when the
        whole box was too wide (``_steering_keeps_ann``)."""
        params = self.params
        sensed = self._sensed
        state_fresh = sensed is not None and self._state_fresh(sensed, now)
        target = self._current
        # Only a setpoint that passed the screening rules and failed the monitor (it
        # comes with the box it was checked on) may be projected: a stale, replayed,
        # out-of-plan or another vehicle's setpoint must not steer the fallback.
        monitored = setpoint is not None and relative is not None
        if sensed is not None and relative is None:
            relative = self._decision_relative(sensed, target, now)

        if (
            self.config.fallback_policy == "project"
            and monitored
            and setpoint is not None
            and relative is not None
            and state_fresh
            and self._state != "stopped"
        ):
            projected = self._projected(relative, setpoint)
            if projected is not None and not self._drift_keeps_ann(
                (relative,), setpoint.k, projected[0], now
            ):
                projected = None
            if projected is not None and (
                self._execution_violation(setpoint.k, projected[0], relative, now) is not None
            ):
                projected = None  # the vehicle would not execute it as checked: brake
            if projected is not None:
                a, verdict = projected
                command = self._command(
                    now,
                    "fallback",
                    "projected",
                    target,
                    setpoint.k,
                    a,
                    relative.v,
                    setpoint,
                    up(relative.v + relative.dv),
                )
                return command, verdict, "projected", relative, ()

        if sensed is None or relative is None:
            # No state ever sensed: brake at B, wheels straight.
            command = self._command(
                now, "fallback", "brake-blind", target, 0.0, -params.B, 0.0, setpoint
            )
            return command, None, "brake-blind", relative, ()
        # A brake's speed profile starts from the lowest speed the rover may have, so a
        # speed-target actuator is never sent a target above its speed while braking
        # (from the highest, the first brake frame asked 1.012 m/s of a rover at 1.000
        # m/s: it would have sped up); re-sent every cycle, the profile falls at B.
        if not state_fresh:
            # The speed may have grown since the last sample: brake at the full rate B
            # (the actuators never reverse) and hold the last accepted curvature.
            k = self._last_accepted_k
            v_low, v_high = self._speed_bounds(sensed, now)
            command = self._command(
                now, "fallback", "brake-stale", target, k, -params.B, v_low, setpoint, v_high
            )
            return command, None, "brake-stale", relative, ()
        v_high = up(relative.v + relative.dv)  # brake for the fastest speed the box allows
        v_low = v_box(relative)[0]
        a = fallback_acceleration(v_high, params.B, params.T)
        k_star = steering_curvature(relative.x, relative.y)
        # Steer toward the waypoint only on an arc the vehicle executes (rule 7a); else
        # hold the last accepted k, which was checked against the same limits.
        steer_parts = (
            self._steering_keeps_ann(relative, k_star, sensed, target, now, a)
            if self._execution_violation(k_star, a, relative, now) is None
            else None
        )
        if steer_parts is not None:
            k, why = k_star, "brake-steer"
        else:
            k, why = self._last_accepted_k, "brake-hold"
        command = self._command(now, "fallback", why, target, k, a, v_low, setpoint, v_high)
        return command, None, why, relative, steer_parts or ()

    def _steering_keeps_ann(
        self,
        relative: RelativeBox,
        k: float,
        sensed: _Sensed,
        waypoint_id: str,
        now: Clock,
        a: float,
    ) -> tuple[RelativeBox, ...] | None:
        """Whether steering at ``k`` keeps Ann (docs/model.md "Fallback") on every state
        the rover may be in: on the whole box, else on each part of the predicted box
        split by its uncertain times (as ``_split_check``: at speed, far from the
        waypoint, the whole box is too wide and the fallback would hold the last
        curvature -- a sharp turn, whose predicted boxes then fail every next setpoint).
        () for the whole box, the parts when split, None if it does not keep Ann."""
        eps = self.params.eps
        x_box, y_box = xy_boxes(relative)
        if (
            relative.x > 0
            and check_annulus_box(eps, x_box, y_box, k).ok
            and self._drift_keeps_ann((relative,), k, a, now)
        ):
            return ()
        if relative.rule != "predicted" or relative.x <= 0:
            return None
        point = self._may_be(sensed, waypoint_id, now)
        if (
            point is not None
            and not check_annulus_box(eps, (point[0], point[0]), (point[1], point[1]), k).ok
        ):
            return None  # off Ann where the rover may be: a part of every split is too
        for parts in self._splits(sensed, waypoint_id, now):
            if all(
                part.x > 0 and check_annulus_box(eps, *xy_boxes(part), k).ok for part in parts
            ) and self._drift_keeps_ann(parts, k, a, now):
                return tuple(parts)
        return None

    def _speed_bounds(self, sensed: _Sensed, now: Clock) -> tuple[float, float]:
        """The lowest and highest speed the rover may have at the actuation of a
        decision made now (docs/model.md, Plant: v' = a of the decision in force, v >= 0):
        the predicted box's (``_predicted``), else 0 and the sample's upper speed grown
        at A for its age."""
        base = self._relative(sensed.sample, self._current)
        predicted = self._predicted(sensed, base, now)
        if predicted is not None:
            low = v_box(predicted[0])[0]
            bound = up(predicted[0].v + predicted[0].dv)
        else:
            sample = sensed.sample
            age_s = (self._ages(sensed, now)[1] + self._actuation_ns) / 1e9
            low = 0.0
            bound = up(up(sample.v + sample.v_err) + up(self.params.A * age_s))
        # Carried from the decision in force: its own bound at its actuation, changed
        # at its a since (it is still in force until this decision's actuation; past
        # its valid_until the actuator brakes on its own, which does not speed it up).
        # Without it, a state that stays away would make the bound grow at A forever.
        last = self._in_force
        if last is not None and last.v_high < math.inf:
            elapsed = min(now.mono_ns - last.decided_mono_ns, self._T_ns) / 1e9
            change = last.a * elapsed
            bound = min(bound, max(0.0, up(last.v_high + up(change))))
        return min(low, bound), bound

    def _projected(self, relative: RelativeBox, setpoint: Setpoint) -> tuple[float, Verdict] | None:
        """Policy project (docs/model.md, Go): the admissible a nearest the proposal, with the
        proposed k, on the whole box the setpoint was checked on (sensing error and the
        state's age included). Go depends on the position only through d = |(x, y)|inf,
        so the admitted accelerations are found at the box's nearest corner, at its
        lowest and its highest speed (monitor/admissible.py); the nearest a both admit
        is then checked on the whole box by the sound monitor, and moved toward the
        middle of its interval while the box check is inconclusive. None: brake."""
        k = setpoint.k
        centre = RelativeWaypoint(x=relative.x, y=relative.y, vl=relative.vl, vh=relative.vh)
        if not check_feasible(self.params, centre, k).ok:
            return None
        # The nearest corner, pulled in by a further 1e-9 relative, so that an answer
        # exactly on the boundary there still holds on the box with a margin that the
        # interval filter can certify.
        nearest = RelativeWaypoint(
            x=_toward_zero(
                relative.x, relative.dxy + PROJECTION_MARGIN * max(1.0, abs(relative.x))
            ),
            y=_toward_zero(
                relative.y, relative.dxy + PROJECTION_MARGIN * max(1.0, abs(relative.y))
            ),
            vl=relative.vl,
            vh=relative.vh,
        )
        v_low, v_high = v_box(relative)
        budget = Budget(PROJECTION_EVALUATIONS)
        try:
            admitted = admissible_accelerations(self.params, v_low, nearest, k, budget)
            if v_high != v_low:
                admitted = intersect(
                    admitted, admissible_accelerations(self.params, v_high, nearest, k, budget)
                )
        except BudgetExhausted:
            return None
        found = nearest_in(admitted, setpoint.a)
        if found is None:
            return None
        a, (lo, hi) = found
        middle = lo + (hi - lo) / 2.0
        for _ in range(PROJECTION_TRIES):
            verdict = check_ctrl_box(self.params, self._ctrl_boxes(relative, k, a), margins=True)
            if verdict.ok:
                return a, verdict
            a += (middle - a) / 2.0
        return None

    def _command(
        self,
        now: Clock,
        source: Literal["accepted", "fallback"],
        reason: str,
        waypoint: str,
        k: float,
        a: float,
        v: float,
        setpoint: Setpoint | None = None,
        v_high: float = math.inf,
    ) -> Command:
        self._command_seq += 1
        self._seq += 1
        self._last_decision_mono = now.mono_ns
        horizon = now.mono_ns - self._k_horizon_ns
        turn_rate_error = 0.0
        if self._yaw_rate and k != 0.0:
            turn_rate_error = yaw_rate_turn_error_rate(k, self._yaw_rate_errors(a, now)[0])
        in_force = _InForce(
            self._seq, waypoint, k, a, now.mono_ns, source == "accepted", v_high, turn_rate_error
        )
        decisions = self._decisions
        decision_times = self._decision_times
        previous = decisions[-1] if decisions else None
        if (
            previous is not None
            and previous.run != 0
            and now.mono_ns <= previous.decided_mono_ns + self._T_ns - self._actuation_ns
            and _same_motion(previous, in_force)
        ):
            in_force.run = previous.run  # one run of one motion (_runs)
        else:
            in_force.run = self._seq
        self._in_force = in_force
        self._predicted_version += 1
        if previous is not None and now.mono_ns < previous.decided_mono_ns:
            # Out of order until ``previous`` is dropped (the len(decisions)th popleft).
            self._decisions_out_of_order = max(self._decisions_out_of_order, len(decisions))
        decisions.append(in_force)
        decision_times.append(now.mono_ns)
        self._k_abs.append(abs(k))
        self._accels.append(a)
        self._turn_rate_errors.append(turn_rate_error)
        while len(decisions) > 1 and decisions[1].decided_mono_ns <= horizon:
            decisions.popleft()  # the next one was already in force at the horizon
            decision_times.popleft()
            self._k_abs.popleft()
            self._accels.popleft()
            self._turn_rate_errors.popleft()
            self._dropped += 1
            if self._decisions_out_of_order:
                self._decisions_out_of_order -= 1
        self.counters.decisions += 1
        # Who decided and why; for how long; then the motion (docs/model.md "The command
        # as executed": the speed profile from v_basis at a over T).
        return Command(
            vehicle=self.config.vehicle,
            seq=self._command_seq,
            decision_seq=self._seq,
            setpoint_seq=None if setpoint is None else setpoint.seq,
            source=source,
            reason=reason,
            decided_ns=now.mono_ns,
            valid_until_ns=now.mono_ns + self._T_ns,
            valid_until_wall_ns=now.wall_ns + self._T_ns,
            waypoint=waypoint,
            k=k,
            a=a,
            v_basis=max(0.0, v),
            v_target=max(0.0, v + a * self.params.T),
        )

    def _record(
        self,
        now: Clock,
        *,
        kind: DecisionKind,
        outcome: Literal["accepted", "rejected"],
        setpoint: Setpoint | None = None,
        setpoint_error: str | None = None,
        relative: RelativeBox | None = None,
        relative_parts: tuple[RelativeBox, ...] = (),
        verdict: Verdict | None = None,
        reasons: tuple[str, ...] = (),
        command: Command | None = None,
        fallback_verdict: Verdict | None = None,
        at: tuple[int, _Sensed | None, str] | None = None,
    ) -> DecisionRecord:
        """The record of the decision just made; ``at``: the engine's (seq, sensed,
        current waypoint) when it was made, for a record built later."""
        seq, sensed, current = (self._seq, self._sensed, self._current) if at is None else at
        received = kind in ("setpoint", "malformed")  # what the controller sent, now
        # What was decided and why; when; on what (the proposal, the state, the box the
        # monitor was checked on); what went out.
        return DecisionRecord(
            seq=seq,
            vehicle=self.config.vehicle,
            kind=kind,
            outcome=outcome,
            reasons=reasons,
            decided_mono_ns=now.mono_ns,
            decided_wall_ns=now.wall_ns,
            received_mono_ns=now.mono_ns if received else None,
            received_wall_ns=now.wall_ns if received else None,
            setpoint=setpoint,
            setpoint_error=setpoint_error,
            waypoint=None if setpoint is None else setpoint.waypoint,
            current_waypoint=current,
            state=None if sensed is None else sensed.sample,
            state_received_mono_ns=None if sensed is None else sensed.received.mono_ns,
            relative=relative,
            relative_parts=relative_parts,
            params=self.params,
            verdict=verdict,
            fallback_verdict=fallback_verdict,
            command=command,
        )


def _both_far(wp: Waypoint, before: StateSample, after: StateSample, distance: float) -> bool:
    """Whether both sensed positions are farther than ``distance`` from the waypoint."""
    return (
        math.hypot(wp.east - before.east, wp.north - before.north) > distance
        and math.hypot(wp.east - after.east, wp.north - after.north) > distance
    )


def _hull_walk(
    firsts: Sequence[int],
    lasts: Sequence[int],
    motions: Sequence[_InForce],
    newest: int,
    begin: float,
    end: float,
    act: int,
    T_ns: int,
) -> tuple[float, float, float, float, float] | None:
    """``Engine._hull`` over [begin, end] on runs of one motion (``Engine._runs``; a
    decision on its own is a run whose first and last times are its own): from the
    newest run begun by ``end`` back to one certainly in force at ``begin``, in that
    order. None when none is, or one may have expired before the next took effect."""
    index = newest
    later_ns = firsts[index + 1] + act if index + 1 < len(firsts) else None
    k_lo = a_lo = math.inf
    k_hi = a_hi = -math.inf
    turn = 0.0
    while index >= 0:
        until = end if later_ns is None or later_ns > end else later_ns
        if until > lasts[index] + T_ns:
            return None
        decision = motions[index]
        k, a = decision.k, decision.a
        if k < k_lo:
            k_lo = k
        if k > k_hi:
            k_hi = k
        if a < a_lo:
            a_lo = a
        if a > a_hi:
            a_hi = a
        if decision.turn_rate_error > turn:
            turn = decision.turn_rate_error
        decided = firsts[index]
        if decided + act <= begin:
            return k_lo, k_hi, a_lo, a_hi, turn  # certainly in force at begin: none older is
        later_ns = decided + act
        index -= 1
    return None


MAX_EXACT_RUNS = 16
"""Runs of one motion since a measurement beyond which the prediction walks their hull
as one piece per stretch (``Engine._stretch``)."""

_K = operator.attrgetter("k")
_ACCEL = operator.attrgetter("a")
_TURN_RATE_ERROR = operator.attrgetter("turn_rate_error")
_RUN = operator.attrgetter("run")


def _same_motion(one: _InForce, other: _InForce) -> bool:
    """Whether two decisions drive the same motion: k, a (signs of zero included: the
    hull keeps the one it meets first) and the turn-rate error."""
    return (
        one.k == other.k
        and one.a == other.a
        and one.turn_rate_error == other.turn_rate_error
        and math.copysign(1.0, one.k) == math.copysign(1.0, other.k)
        and math.copysign(1.0, one.a) == math.copysign(1.0, other.a)
    )


def _check_plan_against_cap(plan: Plan, cap: float) -> None:
    """A plan the capped actuator cannot drive: a waypoint's lower speed limit above the
    actuator's speed cap can never be met on arrival."""
    if cap <= 0.0:
        return
    for wp in plan.waypoints.values():
        if wp.vl > cap:
            raise EngineError(
                f"plan {plan.name!r}: waypoint {wp.id!r} needs vl = {wp.vl} m/s, above the"
                f" actuator's speed cap speed_cap_mps = {cap} m/s"
            )


def _toward_zero(value: float, by: float) -> float:
    """|value| shrunk by ``by`` (and one more ulp), keeping the sign; never past zero."""
    magnitude = max(0.0, math.nextafter(abs(value) - by, -math.inf))
    return math.copysign(magnitude, value)
