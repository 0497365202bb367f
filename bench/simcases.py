"""Realistic inputs for the benchmarks: what the engine saw and decided in sim runs.

Each scenario is one in-process run of a shipped world (``roverguard.sim.runner
.run_world``) whose ``on_state`` / ``on_decision`` callbacks record every state record
and decision record as the engine made them, in the order of the engine's calls. The
decision records carry the relative boxes the engine checked (``relative``: aged or
predicted along the decisions in force, docs/model.md "Plant"; ``relative_parts``: the parts
of a split box), so a benchmark can time the engine's own check on the boxes it really
checks, replay the whole run into a fresh Engine (``replay``: the same calls at the same
clock readings, so each ``on_setpoint`` is timed on the states it had), or write the run
as a gateway's decision log (``write_log``) for the audit.

Scenarios: the paper's rates (states at T/4, setpoints at T/2: aligned, so a decision
sees a state of age 0) and unaligned ones (states at 50 Hz, setpoints every 45 ms: ages
up to 20 ms, as on a real link), with controllers that are mostly accepted (PD1, BB)
and ones that are often rejected (PD3, overspeed).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec
from roverguard.gateway.engine import Clock, DecisionOutcome, Engine
from roverguard.gateway.plan import Plan, load_plan
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.schemas.records import DecisionRecord, StateRecord
from roverguard.sim.runner import PAPER_PARAMS, RunSettings, run_world
from roverguard.sim.worlds import world_path

VEHICLE_ID = "rover1"  # run_world's
SETTINGS = {
    "paper": RunSettings(max_sim_time_s=120.0),
    "unaligned": RunSettings(sensor_period_s=0.02, control_period_s=0.045, max_sim_time_s=120.0),
}
SCENARIOS: tuple[tuple[str, str, str], ...] = (
    ("rect", "PD1", "paper"),
    ("rect", "BB", "unaligned"),
    ("turns", "overspeed", "unaligned"),
    ("clover", "PD3", "unaligned"),
)
"""(world, controller, settings) of the default scenarios."""


@dataclass(frozen=True)
class Event:
    """One engine call of a run: a state, a setpoint or a watchdog tick, at ``clock``."""

    kind: Literal["state", "setpoint", "tick"]
    clock: Clock
    state: StateSample | None = None
    setpoint: Setpoint | None = None
    decision: DecisionRecord | None = None  # what the engine decided for it in the run


@dataclass
class SimRun:
    """One sim scenario (world, controller, settings) as the engine saw it: its calls in
    order, and every decision it recorded."""

    world: str
    controller: str
    settings: str
    events: list[Event]
    decisions: list[DecisionRecord]

    @property
    def label(self) -> str:
        return f"{self.world}/{self.controller}/{self.settings}"

    def plan_path(self) -> Path:
        return Path(world_path(self.world))

    def plan(self) -> Plan:
        return load_plan(self.plan_path())

    def engine_config(self) -> EngineConfig:
        """run_world's engine config (one simulated clock: a 1 ms skew bound)."""
        return EngineConfig(vehicle=VEHICLE_ID, params=PAPER_PARAMS, max_clock_skew_s=0.001)


def collect(world: str, controller: str, settings: str, *, seed: int = 0) -> SimRun:
    """One run of the scenario, its engine calls and decisions recorded."""
    run = SimRun(world, controller, settings, events=[], decisions=[])

    def on_state(record: StateRecord) -> None:
        clock = Clock(record.received_mono_ns, record.received_wall_ns)
        run.events.append(Event("state", clock, state=record.sample))

    def on_decision(record: DecisionRecord) -> None:
        run.decisions.append(record)
        clock = Clock(record.decided_mono_ns, record.decided_wall_ns)
        if record.kind == "setpoint" and record.setpoint is not None:
            run.events.append(Event("setpoint", clock, setpoint=record.setpoint, decision=record))
        elif record.kind == "watchdog":
            run.events.append(Event("tick", clock, decision=record))
        # "plant": decided inside on_state, replayed with it.

    run_world(
        world,
        controller,
        seed=seed,
        settings=SETTINGS[settings],
        on_decision=on_decision,
        on_state=on_state,
    )
    return run


def collect_all(
    scenarios: tuple[tuple[str, str, str], ...] = SCENARIOS, *, seed: int = 0
) -> list[SimRun]:
    return [collect(w, c, s, seed=seed) for w, c, s in scenarios]


def collect_all_timed() -> list[SimRun]:
    """:func:`collect_all`, printing how long the sim runs took."""
    start = time.perf_counter()
    runs = collect_all()
    print(f"sim runs collected in {time.perf_counter() - start:.1f} s")
    return runs


def checked_boxes(runs: list[SimRun]) -> Iterator[tuple[DecisionRecord, float]]:
    """(record, a as checked) of every monitored setpoint decision (with its box). The
    sim's engine has no speed cap, so the acceleration checked is the setpoint's."""
    for run in runs:
        for record in run.decisions:
            if record.kind == "setpoint" and record.relative is not None:
                assert record.setpoint is not None
                yield record, record.setpoint.a


def same_decision(replayed: DecisionRecord, original: DecisionRecord) -> bool:
    """Whether a replayed decision is the run's (outcome, box, parts, command's k, a)."""
    a, b = replayed.command, original.command
    return (
        replayed.outcome == original.outcome
        and replayed.relative == original.relative
        and replayed.relative_parts == original.relative_parts
        and (a is None) == (b is None)
        and (a is None or b is None or (a.k, a.a, a.v_basis) == (b.k, b.a, b.v_basis))
    )


def replay(
    run: SimRun,
    engine: Engine,
    on_setpoint: Callable[[Engine, Setpoint, Clock], DecisionOutcome] | None = None,
) -> tuple[int, int]:
    """The run's engine calls into ``engine``, in order; ``on_setpoint`` makes each
    setpoint call (e.g. timed). Returns (decisions compared, identical to the run's)."""
    compared = identical = 0
    for event in run.events:
        if event.kind == "state":
            assert event.state is not None
            engine.on_state(event.state, event.clock)
            continue
        if event.kind == "tick":
            outcome = engine.on_tick(event.clock)
        else:
            assert event.setpoint is not None
            if on_setpoint is None:
                outcome = engine.on_setpoint(event.setpoint, event.clock)
            else:
                outcome = on_setpoint(engine, event.setpoint, event.clock)
        if event.decision is not None and outcome is not None:
            compared += 1
            identical += same_decision(outcome.record, event.decision)
    return compared, identical


class _SetClock:
    def __init__(self) -> None:
        self.now = Clock(0, 0)

    def __call__(self) -> Clock:
        return self.now


def write_log(run: SimRun, directory: Path) -> tuple[list[Path], int, int]:
    """The run replayed through a Gateway (gateway/runtime.py) with its decision log
    (the in-process MCAP writer, the config and plan attached and logged as the
    service does): the log the gateway would have written. (paths, setpoints accepted
    in the replay, accepted in the run): equal when the replay is faithful."""
    from roverguard.decisionlog.writer import DecisionLogWriter
    from roverguard.gateway.runtime import Gateway, register_log_topics
    from roverguard.gateway.service import plan_record

    plan_path = run.plan_path()
    plan = run.plan()
    config = run.engine_config()
    engine = Engine(config, plan)
    directory.mkdir(parents=True, exist_ok=True)
    writer = DecisionLogWriter(
        directory,
        stem=VEHICLE_ID,
        metadata={"config": json.dumps({"engine": msgspec.to_builtins(config)})},
        attachments=[(plan_path.name, plan_path.read_bytes())],
    )
    register_log_topics(writer)
    clock = _SetClock()
    gateway = Gateway(engine, log=writer, clock=clock)
    gateway.log_plan(plan_record(plan, plan_path, plan_path.read_bytes()))
    for event in run.events:
        clock.now = event.clock
        if event.kind == "state":
            assert event.state is not None
            gateway.on_state(event.state, transport="sim")
        elif event.kind == "tick":
            gateway.tick()
        else:
            assert event.setpoint is not None
            gateway.on_setpoint(event.setpoint, transport="sim")
    gateway.shutdown()
    accepted = sum(d.kind == "setpoint" and d.outcome == "accepted" for d in run.decisions)
    return list(writer.paths), engine.counters.accepted, accepted
