"""The shell around the engine (gateway/runtime.py): nothing is decided or sent after
shutdown, a dead log makes the status unhealthy, and inputs racing close() never raise
(all found in review)."""

from __future__ import annotations

import threading
from pathlib import Path

from roverguard.decisionlog.writer import DecisionLogWriter
from roverguard.gateway.engine import Clock, Engine
from roverguard.gateway.runtime import Gateway, register_log_topics
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.records import DecisionRecord
from test_engine import PARAMS
from test_plan import branching_plan


class Sink:
    name = "test"

    def __init__(self) -> None:
        self.commands: list[Command] = []

    def send_command(self, command: Command) -> None:
        self.commands.append(command)

    def send_decision(self, record: DecisionRecord) -> None:
        pass


def rig(tmp_path: Path) -> tuple[Gateway, Sink, list[int]]:
    now = [1_000_000_000]
    log = DecisionLogWriter(tmp_path, stem="r1")
    register_log_topics(log)
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS), branching_plan())
    gateway = Gateway(engine, log=log, clock=lambda: Clock(now[0], now[0]))
    sink = Sink()
    gateway.attach(sink)
    return gateway, sink, now


def state(seq: int, stamp: int) -> StateSample:
    return StateSample(vehicle="r1", seq=seq, stamp_ns=stamp, east=0.0, north=0.0, psi=0.0, v=1.0)


def test_nothing_is_decided_or_sent_after_shutdown(tmp_path: Path) -> None:
    gateway, sink, now = rig(tmp_path)
    gateway.on_state(state(1, now[0]), transport="t")
    gateway.shutdown()
    sent = len(sink.commands)
    assert sink.commands[-1].reason != "accepted"  # the shutdown fallback, last
    now[0] += 1_000_000
    setpoint = Setpoint(vehicle="r1", seq=2, stamp_ns=now[0], waypoint="b", k=0.0, a=0.1)
    gateway.on_setpoint(setpoint, transport="t")
    gateway.on_malformed_setpoint("garbage", transport="t")
    gateway.on_state(state(3, now[0]), transport="t")
    gateway.on_rejected_input("state", "bad", transport="t")  # the log is closed: no raise
    assert len(sink.commands) == sent  # nothing went out that the log does not hold
    status = gateway.status()
    assert status.after_shutdown == 3 and status.rejected_inputs == 1


def test_inputs_racing_close_never_raise(tmp_path: Path) -> None:
    gateway, _sink, _now = rig(tmp_path)
    errors: list[BaseException] = []

    def flood() -> None:
        try:
            for _ in range(2000):
                gateway.on_rejected_input("state", "bad", transport="t")
        except BaseException as error:  # the test reports any
            errors.append(error)

    thread = threading.Thread(target=flood)
    thread.start()
    gateway.shutdown()
    thread.join()
    assert errors == []


class DeadLog:
    """A decision log whose writer failed (counters().failed set)."""

    def __init__(self) -> None:
        self.paths: list[Path] = []

    def register(self, topic: str, struct_type: object) -> None:
        pass

    def write(self, topic: str, record: object, log_time_ns: int) -> int:
        return 0

    def counters(self):  # type: ignore[no-untyped-def]
        from roverguard.schemas.log import LogCounters

        return LogCounters(
            written=3, dropped=9, gaps=0, queued=0, bytes=100, files=1, failed="disk full"
        )

    def close(self) -> None:
        pass


def test_a_dead_log_makes_the_status_unhealthy() -> None:
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS), branching_plan())
    gateway = Gateway(engine, log=DeadLog(), clock=lambda: Clock(1, 1))  # type: ignore[arg-type]
    assert engine.status().healthy is True
    status = gateway.status()
    assert status.healthy is False and status.log_dropped == 9
