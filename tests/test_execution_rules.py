"""The guarantee end to end, rule by rule (issue: checked is executed): the plan's
current waypoint always, the state's worst-case age, braking that brakes on a
speed-target actuator, the command as the actuator executes it, the plant monitor at
the measurement time and what its failure does. Each test fails on the engine before
these rules (the comment says how)."""

from __future__ import annotations

import itertools
import threading
import time

import pytest
from plans import line_ab, plan_data
from roverguard.gateway.engine import Clock, Engine, EngineError
from roverguard.gateway.plan import plan_from_dict
from roverguard.gateway.runtime import Gateway
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MS = 1_000_000


def plan_scd(vh_c: float = 3.0) -> object:
    """S -> C (vh 3) -> D (vh 18) on one line (issue item 8's plan)."""
    return plan_from_dict(plan_scd_data(vh_c))


def plan_scd_data(vh_c: float = 3.0) -> dict[str, object]:
    return plan_data(
        "scd",
        [("S", 0.0, 0.0, 0.0, 18.0), ("C", 60.0, 0.0, 0.0, vh_c), ("D", 200.0, 0.0, 0.0, 18.0)],
        [("S", "C"), ("C", "D")],
    )


class Rig:
    def __init__(self, plan: object | None = None, **config: object) -> None:
        config = {"max_clock_skew_s": 0.001, "actuation_bound_s": 0.001, **config}
        self.config = EngineConfig(vehicle="r1", params=PARAMS, **config)  # type: ignore[arg-type]
        self.engine = Engine(self.config, plan or plan_scd())  # type: ignore[arg-type]
        self.mono = 5_000 * MS
        self.wall = 1_800_000_000 * 10**9
        self.seq = 0

    def now(self) -> Clock:
        return Clock(self.mono, self.wall)

    def advance(self, ms: float) -> None:
        self.mono += round(ms * MS)
        self.wall += round(ms * MS)

    def state(self, east: float, v: float, *, stamp_offset_ms: float = 0.0, **kw: object):  # type: ignore[no-untyped-def]
        self.seq += 1
        sample = StateSample(
            vehicle="r1",
            seq=self.seq,
            stamp_ns=self.wall + round(stamp_offset_ms * MS) + self.seq,
            east=east,
            north=0.0,
            psi=0.0,
            v=v,
            **kw,  # type: ignore[arg-type]
        )
        return self.engine.on_state(sample, self.now())

    def bootstrap(self, east: float, v: float) -> None:
        """A first decision (whatever its outcome), then a sample measured under it:
        decisions from then on are checked on boxes predicted along the decision in
        force (before the first one, the rover's motion is unknown)."""
        self.state(east, v)
        self.setpoint(self.engine.current_waypoint)
        self.advance(5)
        self.state(east + v * 0.005, v)

    def setpoint(self, waypoint: str, k: float = 0.0, a: float = 0.0):  # type: ignore[no-untyped-def]
        self.seq += 1
        sp = Setpoint(
            vehicle="r1",
            seq=self.seq,
            stamp_ns=self.wall - MS + self.seq,
            waypoint=waypoint,
            k=k,
            a=a,
        )
        return self.engine.on_setpoint(sp, self.now())


def test_a_setpoint_naming_a_successor_is_checked_against_the_current_waypoint() -> None:
    """Issue item 8: the controller names D (vh 18) at 15 m/s, 20 m before C (vh 3).
    Checked against D it passed (the old engine), and the rover entered C's ball at
    15 m/s; the current waypoint C's limit rejects it."""
    rig = Rig()
    rig.state(40.0, 15.0)
    out = rig.setpoint("D", a=0.0)
    assert out.record.outcome == "rejected" and out.record.reasons[0] == "monitor"
    assert out.command is not None and out.command.waypoint == "C"
    relative = out.record.relative
    assert relative is not None and relative.vh == 3.0 and relative.x == pytest.approx(20.0)
    assert out.record.waypoint == "D"  # what the controller named, as it named it
    # Far from C at a speed C allows, naming the successor is accepted (a hint only):
    # the monitored waypoint is still C, and D becomes current only at C's ball.
    slow = Rig()
    slow.state(0.0, 2.0)
    accepted = slow.setpoint("D", a=0.0)
    assert accepted.record.outcome == "accepted"
    assert accepted.command is not None and accepted.command.waypoint == "C"
    assert slow.engine.current_waypoint == "C"


def test_naming_a_waypoint_beyond_the_successors_is_out_of_plan() -> None:
    rig = Rig()
    rig.state(0.0, 2.0)
    assert rig.setpoint("S").record.reasons[0] == "out-of-plan"


def test_a_ball_crossed_between_two_samples_advances_the_plan() -> None:
    """At 40 m/s and 25 ms between samples the rover moves 1 m a sample: it can cross
    C's ball (radius 1 m) with no sample inside it."""

    def crossing(north: float) -> tuple[Rig, object]:
        rig = Rig(plan_scd(vh_c=45.0))
        rig.engine.on_state(
            StateSample(
                vehicle="r1", seq=1, stamp_ns=rig.wall, east=57.0, north=north, psi=0.0, v=40.0
            ),
            rig.now(),
        )
        rig.seq = 1
        assert rig.setpoint("C", k=0.0, a=0.0).command is not None  # k = 0 in force
        rig.advance(47.5)
        before = rig.engine.on_state(
            StateSample(
                vehicle="r1", seq=3, stamp_ns=rig.wall, east=58.9, north=north, psi=0.0, v=40.0
            ),
            rig.now(),
        )
        assert before.record.advanced_to is None  # 1.1 m before C: outside its ball
        rig.advance(55)
        after = rig.engine.on_state(
            StateSample(
                vehicle="r1", seq=4, stamp_ns=rig.wall, east=61.1, north=north, psi=0.0, v=40.0
            ),
            rig.now(),
        )
        return rig, after

    _, through = crossing(0.0)
    assert through.record.advanced_to == "D"  # type: ignore[attr-defined]
    # The same chord sensed as a jump (2.2 m in 55 ms is 40 m/s; at 10 m/s the rover can
    # drive 0.6 m): not a motion the sensing explains, no advance.
    jump = Rig(plan_scd(vh_c=45.0))
    for seq, east, v, wait in ((1, 57.0, 10.0, 0.0), (3, 58.9, 10.0, 47.5), (4, 61.1, 10.0, 55.0)):
        jump.advance(wait)
        outcome = jump.engine.on_state(
            StateSample(
                vehicle="r1", seq=seq, stamp_ns=jump.wall, east=east, north=0.0, psi=0.0, v=v
            ),
            jump.now(),
        )
        if seq == 1:
            jump.seq = 1
            assert jump.setpoint("C", k=0.0, a=0.0).command is not None
    assert outcome.record.advanced_to is None and jump.engine.current_waypoint == "C"
    # Passing 1.1 m to the side is not a visit: no advance.
    side, passed = crossing(1.1)
    assert passed.record.advanced_to is None  # type: ignore[attr-defined]
    assert side.engine.current_waypoint == "C"


def test_the_age_is_the_worst_case_the_skew_bound_allows() -> None:
    """Issue item 6: a sensor clock 19 ms ahead (within the 20 ms bound) and 19 ms of
    transport: by the stamp the state looks 0 ms old; it is 19 + 19 ms old at worst.
    The old engine aged it by 0 ms; the age now covers the skew bound."""
    rig = Rig(max_clock_skew_s=0.02)
    rig.state(0.0, 5.0, stamp_offset_ms=19.0 - 19.0)  # measured 19 ms ago, stamp 19 ahead
    out = rig.setpoint("C", a=0.0)
    relative = out.record.relative
    assert relative is not None and relative.age_s >= 0.020  # stamp age 0 + skew 20 ms


def _brake_stale_commands(rig: Rig, cycles: int) -> list[Command]:
    commands: list[Command] = []
    for _ in range(cycles):
        rig.advance(91)  # the watchdog's period: T minus its 10 ms guard
        out = rig.engine.on_tick(rig.now())
        assert out is not None and out.command is not None
        commands.append(out.command)
    return commands


def test_braking_without_states_falls_to_a_stop() -> None:
    """Issue item 1: with no new state the old fallback commanded the same speed every
    cycle (9.85 m/s for 3 s on a speed-target actuator, which then held 9.85). The
    profile each fallback starts must fall at B, to 0."""
    rig = Rig()
    rig.bootstrap(0.0, 10.0)
    assert rig.setpoint("C", a=0.0).record.outcome == "accepted"
    commands = _brake_stale_commands(rig, 12)
    stale = [c for c in commands if c.reason == "brake-stale"]
    assert len(stale) >= 10
    targets = [c.v_target for c in stale]
    assert all(later < earlier or later == 0.0 for earlier, later in itertools.pairwise(targets))
    assert all(c.a == -PARAMS.B for c in stale)
    assert targets[-1] < 10.0 - PARAMS.B * 0.091 * 8  # fell by B for every cycle since
    # Speed profiles never start above the speed the rover may have.
    assert all(c.v_basis <= 10.0 + 1e-9 for c in stale)


def test_a_setpoint_past_the_actuators_speed_cap_is_checked_and_sent_as_capped() -> None:
    """Issue item 3: the bridge clamped the speed target to wp_speed after the check;
    the engine now checks and sends the command the capped actuator executes."""
    rig = Rig(plan_scd(vh_c=18.0), speed_cap_mps=5.0)
    rig.state(0.0, 4.9)
    out = rig.setpoint("C", a=3.5)
    assert out.record.outcome == "accepted"
    assert out.command is not None and out.command.reason == "accepted-capped"
    assert out.command.a < 3.5 and out.command.v_target <= 5.0
    assert out.record.setpoint is not None and out.record.setpoint.a == 3.5  # as proposed
    with pytest.raises(EngineError, match=r"vl = 8\.0 m/s, above the actuator's speed cap"):
        Engine(
            EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=5.0),
            line_ab("fast", 90.0, 18.0, b_vl=8.0),
        )


def test_a_parked_rover_does_not_fail_the_plant_monitor() -> None:
    """Issue item 11: at v = 0 with a braking fallback in force, every sample failed
    PM.brake (1634 of 1634 in a MAVProxy session with no setpoint)."""
    rig = Rig()
    rig.state(0.0, 0.0, v_err=0.05)
    rig.setpoint("C")  # a first decision: the watchdog runs from it
    for _ in range(10):
        rig.advance(91)
        assert rig.engine.on_tick(rig.now()) is not None
        rig.advance(5)
        out = rig.state(0.0, 0.0, v_err=0.05)
        assert out.record.plant is not None
        assert out.record.plant.ok, out.record.plant
    assert rig.engine.counters.plant_failures == 0


def test_the_plant_monitor_checks_a_sample_against_the_decision_in_force_when_measured() -> None:
    """A sample measured before a decision but received after it is checked against
    the decision that was in force at its measurement (the old engine took the newest)."""
    rig = Rig(max_state_age_s=0.08)
    rig.bootstrap(0.0, 5.0)
    first = rig.setpoint("C", a=0.0)
    assert first.record.outcome == "accepted"
    rig.advance(40)
    second = rig.setpoint("C", a=1.0)
    assert second.command is not None
    rig.advance(10)
    late = rig.state(0.125, 5.0, stamp_offset_ms=-30.0)  # measured 20 ms after the first
    assert late.record.decision_seq == first.record.seq


def test_a_plant_monitor_failure_issues_the_fallback_at_once() -> None:
    """Issue item 11: a failure of the plant monitor against an accepted decision means
    the motion left the model; by default the fallback goes out at once."""
    rig = Rig()
    rig.bootstrap(0.0, 5.0)
    assert rig.setpoint("C", a=0.0).record.outcome == "accepted"
    rig.advance(20)
    on_track = rig.state(0.025 + 5.0 * 0.02, 5.0)
    assert on_track.record.plant is not None and on_track.record.plant.ok
    assert on_track.decision is None
    rig.advance(20)
    outcome = rig.engine.on_state(
        StateSample(vehicle="r1", seq=99, stamp_ns=rig.wall, east=0.4, north=3.0, psi=0.0, v=5.0),
        rig.now(),
    )
    assert outcome.record.plant is not None and not outcome.record.plant.ok
    assert outcome.decision is not None
    assert outcome.decision.record.kind == "plant" and outcome.decision.command is not None
    assert outcome.decision.command.source == "fallback"
    counted = Rig(on_plant_failure="count")
    counted.bootstrap(0.0, 5.0)
    assert counted.setpoint("C", a=0.0).record.outcome == "accepted"
    counted.advance(20)
    quiet = counted.engine.on_state(
        StateSample(
            vehicle="r1", seq=99, stamp_ns=counted.wall, east=0.1, north=3.0, psi=0.0, v=5.0
        ),
        counted.now(),
    )
    assert quiet.record.plant is not None and not quiet.record.plant.ok
    assert quiet.decision is None


class _SlowSink:
    """A transport whose send blocks (a full queue, a slow link)."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.commands: list[Command] = []

    def send_command(self, command: Command) -> None:
        time.sleep(self.seconds)
        self.commands.append(command)

    def send_decision(self, record: DecisionRecord) -> None:
        pass


def test_a_decision_that_waited_for_the_lock_is_aged_to_when_it_is_made() -> None:
    """Issue item 7: the clock was read before the decision lock, so a decision that
    waited behind a blocking send was checked on a box aged only to its arrival."""
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS), plan_scd())  # type: ignore[arg-type]
    gateway = Gateway(engine)
    sink = _SlowSink(0.03)
    gateway.attach(sink)
    wall = time.time_ns()
    gateway.on_state(
        StateSample(vehicle="r1", seq=1, stamp_ns=wall, east=0.0, north=0.0, psi=0.0, v=1.0),
        transport="test",
    )
    records: list[DecisionRecord] = []
    lock = threading.Lock()

    def propose(seq: int) -> None:
        sp = Setpoint(vehicle="r1", seq=seq, stamp_ns=time.time_ns(), waypoint="C", k=0.0, a=0.0)
        gateway.on_setpoint(sp, transport="test")

    original = gateway._emit

    def capture(outcome, now):  # type: ignore[no-untyped-def]
        with lock:
            records.append(outcome.record)
        original(outcome, now)

    gateway._emit = capture  # type: ignore[method-assign]
    first = threading.Thread(target=propose, args=(1,))
    first.start()
    time.sleep(0.005)  # the second arrives while the first's send blocks
    second = threading.Thread(target=propose, args=(2,))
    second.start()
    first.join()
    second.join()
    assert len(records) == 2
    earlier, later = sorted(records, key=lambda r: r.seq)
    # The later decision was made after the earlier one's 30 ms send returned.
    assert later.decided_mono_ns - earlier.decided_mono_ns >= 30 * MS
    assert gateway.status().send_max_us >= 30_000
