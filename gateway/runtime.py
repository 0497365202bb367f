"""The imperative shell around the engine: clocks, a lock, the watchdog thread, the log.

Adapters call the ``on_*`` methods from their own threads. Each call stamps its receipt
with the real clocks, runs the pure engine under one lock (decisions are serialised, as
the model's controller is), hands the command to every sink and enqueues the records
for the decision log (whose writer thread does the encoding and I/O, off this path).
"""

from __future__ import annotations

import base64
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

import msgspec
from roverguard.adapters.base import CommandSink
from roverguard.decisionlog.chain import DecisionLog, DecisionLogError
from roverguard.gateway.engine import Clock, DecisionOutcome, Engine
from roverguard.gateway.plan import Plan
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.log import vehicle_topic
from roverguard.schemas.messages import Setpoint, StateSample, Status
from roverguard.schemas.records import (
    DecisionRecord,
    ExecutionLimitsRecord,
    PlanRecord,
    RejectedInputRecord,
    SetpointRecord,
    StateRecord,
)

# The record kinds, by their old (un-namespaced) topic names: what ``record_kind``
# maps every record topic to. The gateway writes ``/<vehicle>/<kind>`` (``LogTopics``).
if TYPE_CHECKING:
    from roverguard.gateway.live_view import LiveFeed

DECISION_TOPIC = "/decision"
STATE_TOPIC = "/state"
SETPOINT_TOPIC = "/setpoint"
PLAN_TOPIC = "/plan"
REJECTED_TOPIC = "/rejected"
EXECUTION_LIMITS_TOPIC = "/execution_limits"
"""Registered on its first record (only a vehicle that reports limits writes one)."""

LOG_TOPICS: dict[str, type[msgspec.Struct]] = {
    DECISION_TOPIC: DecisionRecord,
    STATE_TOPIC: StateRecord,
    SETPOINT_TOPIC: SetpointRecord,
    PLAN_TOPIC: PlanRecord,
    REJECTED_TOPIC: RejectedInputRecord,
}


class LogTopics:
    """One vehicle's record topics, ``/<vehicle>/decision`` and so on (schemas/log.py
    ``RECORD_KINDS``): a fleet's logs merged into one directory or file do not collide."""

    def __init__(self, vehicle: str) -> None:
        self.vehicle = vehicle
        topic = self.topic
        self.decision = topic(DECISION_TOPIC)
        self.state = topic(STATE_TOPIC)
        self.setpoint = topic(SETPOINT_TOPIC)
        self.plan = topic(PLAN_TOPIC)
        self.rejected = topic(REJECTED_TOPIC)
        self.execution_limits = topic(EXECUTION_LIMITS_TOPIC)

    def topic(self, kind_topic: str) -> str:
        """``/<vehicle>/decision`` for ``/decision`` (a ``LOG_TOPICS`` key)."""
        return vehicle_topic(self.vehicle, kind_topic.lstrip("/"))

    def types(self) -> dict[str, type[msgspec.Struct]]:
        """Topic -> record type, for ``open_log`` and ``register``."""
        return {self.topic(kind): struct_type for kind, struct_type in LOG_TOPICS.items()}


def _never_utf8(first: int) -> bool:
    """Whether a byte starts no UTF-8 sequence: a continuation byte (0x80-0xBF), an
    overlong lead (0xC0, 0xC1) or above 0xF4 (MAVLink's start bytes 0xFD and 0xFE)."""
    return 0x80 <= first < 0xC2 or first >= 0xF5


_NEVER_UTF8_FIRST = tuple(_never_utf8(first) for first in range(256))


def raw_text(raw: bytes | None) -> str | None:
    """Raw input for the log: UTF-8 text as is, anything else as ``base64:...``. A
    MAVLink frame, whose first byte starts no UTF-8 sequence, is base64 at once: the
    decode would fail on that byte (and raise, the dearer path, per setpoint)."""
    if raw is None:
        return None
    if raw and _NEVER_UTF8_FIRST[raw[0]]:
        return "base64:" + base64.b64encode(raw).decode("ascii")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return "base64:" + base64.b64encode(raw).decode("ascii")


_Input = TypeVar("_Input", Setpoint, str)
"""What a decision is made on: a setpoint, or a malformed one's description."""


def system_clock() -> Clock:
    """The host's monotonic and wall clocks, read together."""
    return Clock(time.monotonic_ns(), time.time_ns())


def register_log_topics(log: DecisionLog, vehicle: str | None = None) -> None:
    """Register the record topics of ``vehicle`` (``/<vehicle>/decision`` ...; the
    gateway does so itself); without a vehicle the old names (``/decision`` ...), for
    tools and tests that write records themselves as logs before issue 15 did."""
    types = LOG_TOPICS if vehicle is None else LogTopics(vehicle).types()
    for topic, struct_type in types.items():
        log.register(topic, struct_type)


class Gateway:
    """Thread-safe port between adapters and the engine (adapters.base.GatewayPort)."""

    def __init__(
        self,
        engine: Engine,
        *,
        log: DecisionLog | None = None,
        clock: Callable[[], Clock] = system_clock,
        tick_s: float = 0.002,
    ) -> None:
        self.engine = engine
        self.log = log
        self.topics = LogTopics(engine.config.vehicle)
        self._limits_topic = False  # /<vehicle>/execution_limits registered
        if log is not None:
            register_log_topics(log, engine.config.vehicle)
        self.live: LiveFeed | None = None
        self._clock = clock
        self._lock = threading.Lock()
        self._sinks: list[CommandSink] = []
        self._latest_state: StateSample | None = None
        self._tick_s = tick_s
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._closed = False
        self._log_closed = False
        self.sink_errors = 0
        self.rejected_inputs = 0
        # Inputs that arrived after shutdown (the adapters close after it): not decided,
        # so no command goes out that the log would not hold.
        self.after_shutdown = 0
        self.log_error: str | None = None
        self.send_max_ns = 0
        self.send_overruns = 0
        self._actuation_bound_ns = round(engine.config.actuation_bound_s * 1e9)

    def attach(self, sink: CommandSink) -> None:
        with self._lock:
            self._sinks.append(sink)

    # -- GatewayPort -------------------------------------------------------------------
    def on_setpoint(self, setpoint: Setpoint, *, transport: str, raw: bytes | None = None) -> None:
        self._decide(self.engine.on_setpoint, setpoint, transport, raw, setpoint, None)

    def on_malformed_setpoint(
        self, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        described = f"{transport}: {error}"
        self._decide(self.engine.on_malformed, described, transport, raw, None, error)

    def _decide(
        self,
        decide: Callable[[_Input, Clock], DecisionOutcome],
        what: _Input,
        transport: str,
        raw: bytes | None,
        setpoint: Setpoint | None,
        error: str | None,
    ) -> None:
        """One decision on what the controller sent (``decide(what, now)``: the
        engine's on_setpoint or on_malformed): made, sent, then logged."""
        with self._lock:
            # The clock is read inside the lock: a decision that waited for it (behind
            # another's send) is aged to when it is made, not to when it arrived.
            now = self._clock()
            if self._closed:
                self.after_shutdown += 1
                return
            outcome = decide(what, now)
            self._emit(outcome, now)
            self._log_setpoint(now, transport, raw, setpoint, error, outcome.record.seq)

    def on_state(self, sample: StateSample, *, transport: str) -> None:
        with self._lock:
            now = self._clock()
            if self._closed:
                self.after_shutdown += 1
                return
            outcome = self.engine.on_state(sample, now)
            if outcome.record.rejected is None:
                self._latest_state = sample
            log = self._open_log()
            if log is not None:
                log.write(self.topics.state, outcome.record, now.wall_ns)
            if self.live is not None:  # never waits: a full feed drops and counts
                self.live.offer(outcome.record, now.wall_ns)
            if outcome.decision is not None:  # a plant-monitor failure's fallback
                self._emit(outcome.decision, now)

    def on_rejected_input(
        self, channel: str, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        """An input dropped before the engine (undecodable state, filtered frame): logged."""
        now = self._clock()
        record = RejectedInputRecord(
            received_mono_ns=now.mono_ns,
            received_wall_ns=now.wall_ns,
            transport=transport,
            channel=channel,
            error=error,
            raw=raw_text(raw),
        )
        with self._lock:  # shutdown closes the log under this lock: no write after it
            self.rejected_inputs += 1
            log = self._open_log()
            if log is not None:
                log.write(self.topics.rejected, record, now.wall_ns)

    def on_vehicle_limits(self, limits: ExecutionLimits | None) -> None:
        """The execution limits a transport read from the vehicle (the MAVLink bridge's
        ArduPilot profile, at start and on every change): the engine checks the tighter
        of them and the configured ones from the next decision on (rule 7a)."""
        with self._lock:
            self.engine.set_vehicle_limits(limits)
            # Logged under the same lock as the decisions: every decision after this
            # record in the log was checked against ``in_force`` (the audit re-checks).
            log = self._open_log()
            if log is not None:
                now = self._clock()
                if not self._limits_topic:
                    log.register(self.topics.execution_limits, ExecutionLimitsRecord)
                    self._limits_topic = True
                record = ExecutionLimitsRecord(
                    changed_mono_ns=now.mono_ns,
                    changed_wall_ns=now.wall_ns,
                    reported=limits,
                    in_force=self.engine.execution_limits,
                )
                log.write(self.topics.execution_limits, record, now.wall_ns)

    def latest_state(self) -> StateSample | None:
        return self._latest_state

    def current_waypoint(self) -> str:
        return self.engine.current_waypoint

    def status(self) -> Status:
        with self._lock:
            status = self.engine.status()
        status = msgspec.structs.replace(
            status,
            sink_errors=self.sink_errors,
            rejected_inputs=self.rejected_inputs,
            after_shutdown=self.after_shutdown,
            send_max_us=self.send_max_ns / 1e3,
            send_overruns=self.send_overruns,
        )
        if self.live is not None:
            status = msgspec.structs.replace(status, live_dropped=self.live.dropped)
        if self.log is not None:
            counters = self.log.counters()
            status = msgspec.structs.replace(
                status,
                # A gateway whose decisions are no longer recorded is not healthy (it
                # still decides: the commands stay checked, and the drops are counted).
                healthy=status.healthy and not counters.failed,
                log_records=counters.written,
                log_dropped=counters.dropped,
                log_bytes=counters.bytes,
            )
        return status

    # -- life cycle ----------------------------------------------------------------------
    def log_plan(self, record: PlanRecord) -> None:
        log = self._open_log()
        if log is not None:
            log.write(self.topics.plan, record, self._clock().wall_ns)
        if self.live is not None:
            self.live.offer_plan(self.engine.plan)

    def replace_plan(self, plan: Plan, record: PlanRecord) -> None:
        """Swap in a new trusted plan (from the plan channel) and log it: under the lock,
        so no decision made under the new plan precedes its /plan record in the log."""
        with self._lock:
            self.engine.replace_plan(plan)
            self.log_plan(record)

    def tick(self) -> DecisionOutcome | None:
        """Run the watchdog once (the watchdog thread calls this every tick)."""
        with self._lock:
            now = self._clock()
            outcome = self.engine.on_tick(now)
            if outcome is not None:
                self._emit(outcome, now)
        return outcome

    def start_watchdog(self) -> None:
        """A thread that wakes at the engine's deadline (or every tick until there is
        one) and runs the watchdog."""
        if self._watchdog is not None:
            return
        self._watchdog = threading.Thread(
            target=self._watch, name="roverguard-watchdog", daemon=True
        )
        self._watchdog.start()

    def _watch(self) -> None:
        while not self._stop.is_set():
            # Sleep until the engine's deadline (it only ever moves later, when a new
            # decision is made), or one tick while there is none: one wake-up per T
            # instead of one per tick, and the fallback still on time.
            deadline = self.engine.next_deadline_ns()
            wait = self._tick_s
            if deadline is not None:
                wait = max(0.0, (deadline - time.monotonic_ns()) / 1e9)
            if wait > 0:
                self._stop.wait(wait)
            if self._stop.is_set():
                break
            self.tick()

    def shutdown(self) -> DecisionOutcome | None:
        """Stop accepting, send the fallback, stop the watchdog, flush and close the log."""
        with self._lock:
            if self._closed:
                return None
            self._closed = True  # from here inputs are counted, not decided (after_shutdown)
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=2.0)
        with self._lock:
            now = self._clock()
            outcome = self.engine.on_shutdown(now)
            self._emit(outcome, now)
            self._log_closed = True
        if self.log is not None:
            try:
                self.log.close()
            except DecisionLogError as error:  # e.g. the disk filled up: say so, go on
                self.log_error = str(error)
        return outcome

    # -- internals -----------------------------------------------------------------------
    def _open_log(self) -> DecisionLog | None:
        """The log while it takes records: not after shutdown has closed it (inputs may
        still arrive while the adapters close)."""
        return None if self._log_closed else self.log

    def _emit(self, outcome: DecisionOutcome, now: Clock) -> None:
        # Every command goes out before the record is read (its margins are computed
        # on first read) and before any sink's decision work.
        command = outcome.command
        if command is not None:
            for sink in self._sinks:
                try:
                    sink.send_command(command)
                except Exception:  # a broken transport must not stop the others or the log
                    self.sink_errors += 1
            # The check-to-send time, against the bound the decision's box was aged by.
            # (The host's monotonic clock alone, without building a Clock; an injected
            # clock, also one set after construction, is asked.)
            clock = self._clock
            sent_ns = (
                time.monotonic_ns() if clock is system_clock else clock().mono_ns
            ) - now.mono_ns
            if sent_ns > self.send_max_ns:
                self.send_max_ns = sent_ns
            if sent_ns > self._actuation_bound_ns:
                self.send_overruns += 1
        record = outcome.record
        for sink in self._sinks:
            try:
                sink.send_decision(record)
            except Exception:
                self.sink_errors += 1
        log = self._open_log()
        if log is not None:
            log.write(self.topics.decision, record, now.wall_ns)
        if self.live is not None:  # never waits: a full feed drops and counts
            self.live.offer(record, now.wall_ns)

    def _log_setpoint(
        self,
        now: Clock,
        transport: str,
        raw: bytes | None,
        setpoint: Setpoint | None,
        error: str | None,
        decision_seq: int,
    ) -> None:
        log = self._open_log()
        if log is None:
            return
        text = raw_text(raw)
        log.write(
            self.topics.setpoint,
            SetpointRecord(
                transport=transport,
                raw=text,
                received_mono_ns=now.mono_ns,
                received_wall_ns=now.wall_ns,
                setpoint=setpoint,
                error=error,
                decision_seq=decision_seq,
            ),
            now.wall_ns,
        )
