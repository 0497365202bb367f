"""The decision engine: pure, transport-free, clock handed in (MODEL.md; h11-style).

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
7. the controller monitor, Feas and Go at the sensed speed, on the box of the relative
   waypoint (frame rounding and sensing error included, and widened for the motion the
   plant allows since the state was measured: ``aged_box``), is not certainly true
   -> ``monitor``
8. else: accepted, forwarded unchanged.

A rejected setpoint is replaced by the fallback (policy ``brake``: MODEL.md "Fallback",
a = max(-B, -v/T), steering k* = 2y/(x^2+y^2) toward the waypoint when k* keeps Ann on
the whole box, else the last accepted k; policy ``project``, for a setpoint that passed
rules 1-6 and failed only the monitor: the admissible a nearest the proposal, with the
proposed k, if Feas holds for it and the full monitor then accepts -- else ``brake``).
Every command is valid for T from its decision.

State samples run the plant monitor against the decision in force and advance the plan
when the target is certainly within eps (sensing error and rounding included; at a
branch: the successor the controller named last, else the first). The watchdog (tick) issues a fallback when no decision was made for
T minus ``watchdog_guard_s``: the model assumes a decision at least every T.
"""

from __future__ import annotations

import hashlib
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, Protocol

import msgspec
from roverguard.gateway.admissible import (
    Budget,
    BudgetExhausted,
    admissible_accelerations,
    intersect,
    nearest_in,
)
from roverguard.gateway.arith import up
from roverguard.gateway.frames import relative_waypoint
from roverguard.gateway.model import fallback_acceleration, steering_curvature
from roverguard.gateway.monitor import (
    Box,
    BoxCheck,
    check_annulus_box,
    check_ctrl_box,
    check_feasible,
    check_plant_box,
    ctrl_box_check,
)
from roverguard.gateway.plan import Plan
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.schemas.model import ModelParams, RelativeWaypoint, Verdict
from roverguard.schemas.records import DecisionKind, DecisionRecord, RelativeBox, StateRecord

# Relative error bound of the frame transform (two subtractions, one rotation with
# correctly rounded products and sums, sin/cos within 1 ulp): well under 8 ulps of
# |dx| + |dy|; 2^-48 (16x that) is used, plus the smallest normal for underflow.
FRAME_REL_ERROR = 2.0**-48
FRAME_ABS_ERROR = 2.2250738585072014e-308
# Policy "project" aims this far (relative) inside the boundary; see _projected.
PROJECTION_MARGIN = 1e-9
PROJECTION_TRIES = 8
"""Box checks a projected acceleration gets, each halfway closer to the middle of the
admitted interval, before the policy brakes instead."""
PROJECTION_EVALUATIONS = 160
"""Monitor evaluations the search for a projected acceleration may make (both speeds
together; gateway/admissible.py, Budget) before the policy brakes instead: it decides
under the gateway's lock, and the box it checks is aged only to the decision's start."""


class SensedPose(Protocol):
    """What the frame transform needs of a state sample (a StateSample, or the audit's
    lighter decoding of one)."""

    @property
    def east(self) -> float: ...
    @property
    def north(self) -> float: ...
    @property
    def psi(self) -> float: ...
    @property
    def v(self) -> float: ...
    @property
    def pos_err(self) -> float: ...
    @property
    def v_err(self) -> float: ...


def relative_box(plan: Plan, sample: SensedPose, waypoint_id: str) -> RelativeBox:
    """The waypoint in the robot frame (MODEL.md), with the half-widths that make the
    monitor's verdict sound: the frame transform's rounding and the sensing error."""
    wp = plan.waypoint(waypoint_id)
    x, y = relative_waypoint(sample.east, sample.north, sample.psi, wp.east, wp.north)
    spread = abs(wp.east - sample.east) + abs(wp.north - sample.north)
    dxy = spread * FRAME_REL_ERROR + FRAME_ABS_ERROR + sample.pos_err
    return RelativeBox(x=x, y=y, vl=wp.vl, vh=wp.vh, v=sample.v, dxy=dxy, dv=sample.v_err)


def aged_box(relative: RelativeBox, params: ModelParams, age_s: float, kappa: float) -> RelativeBox:
    """``relative`` (measured ``age_s`` ago) widened to hold the state now (MODEL.md,
    Plant: the robot drives at most S = v_hi age + A age^2/2 along arcs of curvature at
    most ``kappa``): the waypoint moves by at most S (the robot's displacement) plus
    r kappa S (the heading's turn, r = its distance), and the speed by at most max(A, B)
    age. Every step rounds up, so the box holds the real-valued bound."""
    if age_s <= 0.0:
        return msgspec.structs.replace(relative, age_s=0.0, kappa=kappa)
    v_high = up(relative.v + relative.dv)
    driven = up(up(v_high * age_s) + up(up(0.5 * params.A * age_s) * age_s))
    distance = up(up(abs(relative.x) + abs(relative.y)) + up(2.0 * relative.dxy))
    moved = up(driven + up(up(distance * kappa) * driven))
    return msgspec.structs.replace(
        relative,
        dxy=up(relative.dxy + moved),
        dv=up(relative.dv + up(max(params.A, params.B) * age_s)),
        age_s=age_s,
        kappa=kappa,
    )


def state_age_ns(
    decided_mono_ns: int, decided_wall_ns: int, received_mono_ns: int, stamp_ns: int
) -> int:
    """How old a state is at a decision: since its receipt, or since its measurement by
    its own stamp (the trusted sensing's clock), whichever is longer."""
    return max(0, decided_mono_ns - received_mono_ns, decided_wall_ns - stamp_ns)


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


@dataclass
class _InForce:
    """The decision in force, which the plant monitor checks states against."""

    seq: int
    waypoint: str
    k: float
    a: float
    decided_mono_ns: int


@dataclass
class _Sensed:
    sample: StateSample
    received: Clock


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
        # (decided_mono_ns, |k|) of recent decisions: the curvatures the robot may have
        # driven since a state was measured (curvature_bound). Kept for as long as a state
        # can be fresh, plus the decision in force before that.
        self._k_history: deque[tuple[int, float]] = deque()
        self._k_horizon_ns = round(
            (config.max_state_age_s + config.max_clock_skew_s + self.params.T) * 1e9
        )
        # The screening thresholds in ns, as floats (the comparisons are unchanged).
        self._max_setpoint_age_ns = config.max_setpoint_age_s * 1e9
        self._max_skew_ns = config.max_clock_skew_s * 1e9
        self._max_state_age_ns = config.max_state_age_s * 1e9
        self._max_measured_age_ns = (config.max_state_age_s + config.max_clock_skew_s) * 1e9
        # The last relative box (sample, waypoint, plan -> box): at 1000 Hz about ten
        # setpoints are checked on each 100 Hz sample, each with its own aged_box.
        self._relative_memo: tuple[StateSample, str, Plan, RelativeBox] | None = None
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
            record = StateRecord(
                seq=self._state_seq,
                vehicle=self.config.vehicle,
                received_mono_ns=now.mono_ns,
                received_wall_ns=now.wall_ns,
                sample=sample,
                rejected=reason,
                current_waypoint=self._current,
            )
            return StateOutcome(record, advanced=False)
        self._sensed = _Sensed(sample, now)
        if self._state == "waiting":
            self._state = "running"

        plant: Verdict | None = None
        relative: RelativeBox | None = None
        t: float | None = None
        in_force = self._in_force
        if in_force is not None:
            relative = self._relative(sample, in_force.waypoint)
            t = (now.mono_ns - in_force.decided_mono_ns) / 1e9
            boxes = self._plant_boxes(relative, in_force, t)
            plant = check_plant_box(self.params, boxes)
            if not plant.ok:
                # Margins say by how much, where it failed; a passing sample's would
                # cost every state (100 Hz and more) its encoding and the GIL's time.
                plant = check_plant_box(self.params, boxes, margins=True)
                self.counters.plant_failures += 1

        advanced_to = self._advance(sample, in_force)
        record = StateRecord(
            seq=self._state_seq,
            vehicle=self.config.vehicle,
            received_mono_ns=now.mono_ns,
            received_wall_ns=now.wall_ns,
            sample=sample,
            decision_seq=None if in_force is None else in_force.seq,
            t=t,
            relative=relative,
            k=None if in_force is None else in_force.k,
            a=None if in_force is None else in_force.a,
            plant=plant,
            current_waypoint=self._current,
            advanced_to=advanced_to,
        )
        return StateOutcome(record, advanced=advanced_to is not None)

    def on_setpoint(self, setpoint: Setpoint, now: Clock) -> DecisionOutcome:
        """A proposed decision: accept it unchanged, or replace it by the fallback."""
        reason = self._screen(setpoint, now)
        if reason is not None:
            return self._reject(now, kind="setpoint", reasons=(reason,), setpoint=setpoint)
        sensed = self._sensed
        assert sensed is not None  # _screen guarantees a fresh state
        relative = self._decision_relative(sensed, setpoint.waypoint, now)
        check = ctrl_box_check(self.params, self._ctrl_boxes(relative, setpoint.k, setpoint.a))
        verdict = check.verdict
        if not verdict.ok:
            return self._reject(
                now,
                kind="setpoint",
                reasons=("monitor",),
                setpoint=setpoint,
                relative=relative,
                verdict=check,
            )
        if setpoint.waypoint != self._current:
            self._named_successor = setpoint.waypoint
        command = self._command(
            now,
            "accepted",
            "accepted",
            setpoint.waypoint,
            setpoint.k,
            setpoint.a,
            relative.v,
            setpoint,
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
        """The relative box a decision at ``now`` is checked on: the sample's, widened for
        the motion since it was measured (aged_box)."""
        sample = sensed.sample
        age_ns = state_age_ns(now.mono_ns, now.wall_ns, sensed.received.mono_ns, sample.stamp_ns)
        kappa = curvature_bound(self._k_history, now.mono_ns - age_ns, self.params.eps)
        return aged_box(self._relative(sample, waypoint_id), self.params, age_ns / 1e9, kappa)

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
        boxes = self._ctrl_boxes(relative, in_force.k, in_force.a)
        boxes["t"] = (t, t)
        return boxes

    def _advance(self, sample: StateSample, in_force: _InForce | None) -> str | None:
        """Plan progress: the target is reached when the robot is certainly within eps
        of it (MODEL.md, goal ball): for every position the sensing error allows, with
        the distance rounded up -- advancing early would drop the target's speed limit
        before the robot is in its ball."""
        eps = self.params.eps
        eps_squared = math.nextafter(eps * eps, -math.inf)
        err = sample.pos_err
        targets = [self._current]
        if in_force is not None and in_force.waypoint != self._current:
            targets.append(in_force.waypoint)  # a successor the controller already heads for
        for target in targets:
            wp = self.plan.waypoint(target)
            de = up(up(abs(wp.east - sample.east)) + err)
            dn = up(up(abs(wp.north - sample.north)) + err)
            if up(up(de * de) + up(dn * dn)) <= eps_squared:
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
        command, fallback_verdict, why = self._fallback(now, setpoint, relative)
        if self._state != "stopped":
            self._state = "fallback"
        self.counters.fallbacks += 1
        record = self._record(
            now,
            kind=kind,
            outcome="rejected",
            setpoint=setpoint,
            setpoint_error=setpoint_error,
            relative=relative,
            verdict=None if verdict is None else verdict.verdict,
            reasons=(*reasons, why),
            command=command,
            fallback_verdict=fallback_verdict,
        )
        return DecisionOutcome(record, command, verdict)

    def _fallback(
        self, now: Clock, setpoint: Setpoint | None, relative: RelativeBox | None
    ) -> tuple[Command, Verdict | None, str]:
        """The trusted fallback (MODEL.md, "Fallback"), by the configured policy."""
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
        elif relative is not None and setpoint is not None:
            target = setpoint.waypoint

        if (
            self.config.fallback_policy == "project"
            and monitored
            and setpoint is not None
            and relative is not None
            and state_fresh
            and self._state != "stopped"
        ):
            projected = self._projected(relative, setpoint)
            if projected is not None:
                a, verdict = projected
                command = self._command(
                    now, "fallback", "projected", target, setpoint.k, a, relative.v, setpoint
                )
                return command, verdict, "projected"

        if sensed is None or relative is None:
            # No state ever sensed: brake at B, wheels straight.
            command = self._command(
                now, "fallback", "brake-blind", target, 0.0, -params.B, 0.0, setpoint
            )
            return command, None, "brake-blind"
        if not state_fresh:
            # The speed may have grown since the last sample: brake at the full rate B
            # (the actuators never reverse) and hold the last accepted curvature.
            k = self._last_accepted_k
            command = self._command(
                now, "fallback", "brake-stale", target, k, -params.B, relative.v, setpoint
            )
            return command, None, "brake-stale"
        v_high = relative.v + relative.dv  # brake for the fastest speed the box allows
        a = fallback_acceleration(v_high, params.B, params.T)
        k_star = steering_curvature(relative.x, relative.y)
        x_box, y_box = xy_boxes(relative)
        if relative.x > 0 and check_annulus_box(params.eps, x_box, y_box, k_star).ok:
            k, why = k_star, "brake-steer"
        else:
            k, why = self._last_accepted_k, "brake-hold"
        command = self._command(now, "fallback", why, target, k, a, relative.v, setpoint)
        return command, None, why

    def _projected(self, relative: RelativeBox, setpoint: Setpoint) -> tuple[float, Verdict] | None:
        """Policy project (MODEL.md, Go): the admissible a nearest the proposal, with the
        proposed k, on the whole box the setpoint was checked on (sensing error and the
        state's age included). Go depends on the position only through d = |(x, y)|inf,
        so the admitted accelerations are found at the box's nearest corner, at its
        lowest and its highest speed (gateway/admissible.py); the nearest a both admit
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
    ) -> Command:
        self._command_seq += 1
        self._seq += 1
        self._last_decision_mono = now.mono_ns
        history = self._k_history
        history.append((now.mono_ns, abs(k)))
        horizon = now.mono_ns - self._k_horizon_ns
        while len(history) > 1 and history[1][0] <= horizon:
            history.popleft()  # the next one was already in force at the horizon
        self._in_force = _InForce(self._seq, waypoint, k, a, now.mono_ns)
        self.counters.decisions += 1
        return Command(
            vehicle=self.config.vehicle,
            seq=self._command_seq,
            decision_seq=self._seq,
            source=source,
            reason=reason,
            waypoint=waypoint,
            k=k,
            a=a,
            v_target=max(0.0, v + a * self.params.T),
            decided_ns=now.mono_ns,
            valid_until_ns=now.mono_ns + self._T_ns,
            valid_until_wall_ns=now.wall_ns + self._T_ns,
            setpoint_seq=None if setpoint is None else setpoint.seq,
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
        verdict: Verdict | None = None,
        reasons: tuple[str, ...] = (),
        command: Command | None = None,
        fallback_verdict: Verdict | None = None,
        at: tuple[int, _Sensed | None, str] | None = None,
    ) -> DecisionRecord:
        """The record of the decision just made; ``at``: the engine's (seq, sensed,
        current waypoint) when it was made, for a record built later."""
        seq, sensed, current = (self._seq, self._sensed, self._current) if at is None else at
        return DecisionRecord(
            seq=seq,
            vehicle=self.config.vehicle,
            kind=kind,
            decided_mono_ns=now.mono_ns,
            decided_wall_ns=now.wall_ns,
            received_mono_ns=now.mono_ns if kind in ("setpoint", "malformed") else None,
            received_wall_ns=now.wall_ns if kind in ("setpoint", "malformed") else None,
            setpoint=setpoint,
            setpoint_error=setpoint_error,
            state=None if sensed is None else sensed.sample,
            state_received_mono_ns=None if sensed is None else sensed.received.mono_ns,
            current_waypoint=current,
            waypoint=None if setpoint is None else setpoint.waypoint,
            params=self.params,
            relative=relative,
            verdict=verdict,
            outcome=outcome,
            reasons=reasons,
            command=command,
            fallback_verdict=fallback_verdict,
        )


def _toward_zero(value: float, by: float) -> float:
    """|value| shrunk by ``by`` (and one more ulp), keeping the sign; never past zero."""
    magnitude = max(0.0, math.nextafter(abs(value) - by, -math.inf))
    return math.copysign(magnitude, value)
