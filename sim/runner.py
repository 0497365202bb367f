"""The in-process simulation loop: vehicle, controller and the real decision engine.

No network, no threads, no clock reads: sim time is an integer count of nanoseconds, and
the engine's ``Clock`` is derived from it (mono = ``MONO_ORIGIN_NS`` + sim time, wall =
``WALL_ORIGIN_NS`` + sim time), so a run is a pure function of its inputs and seed.

Events, on integer-ns grids starting at 0 (at equal times in this order):

1. sensor (every ``sensor_period_s``): the vehicle is sensed, ``Engine.on_state`` runs
   the plant monitor and plan progress;
2. tick (every ``tick_period_s``): ``Engine.on_tick``, the watchdog;
3. control (every ``control_period_s``, default T/2): the controller proposes from the
   newest sample, ``Engine.on_setpoint`` decides; the command goes to the vehicle.

Ground truth is checked every ``check_period_s`` against the safety property of docs/model.md
"Theorems" (Safety), followed along the plan by a truth tracker that is independent of
the controller and of the engine:

- goal: on entering the goal ball of the next waypoint, |p - wp| <= eps, the speed
  must be in [vl, vh] (else a goal violation);
- annulus: the distance from the circle (or line) of the decision in force, through the
  sensed pose it was made at with its curvature k, must stay <= eps (each excursion is
  one annulus violation). This is the theorem's "stays in the annulus".

Both make up ``safety_violations``. Stricter than the theorem, and reported apart as
``path_excursions``: the distance from the plan's segment being driven (or the one just
left) > eps. Ann (docs/model.md "Controller monitor") only keeps the *waypoint* within eps of
the circle the rover drives; far from a waypoint it leaves the rover almost no steering
freedom (``roverguard.sim.controllers``), so on long segments a disturbed rover drives a
chain of admissible arcs that can bulge away from the plan's line or arc by more than
eps while every decision is safe by the model.

A run ends on completion (a lap back to the start, the plan's end, or
``max_waypoints``), at ``max_sim_time_s``, or when the truth stands still for
``stuck_after_s`` without progress.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from roverguard.gateway.engine import MONITOR_REASONS, Clock, Engine
from roverguard.gateway.plan import Plan, Segment, load_plan
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord, StateRecord
from roverguard.sim.controllers import Controller, distance_to_segment, make_controller
from roverguard.sim.vehicles import BicycleParams, Vehicle, make_vehicle
from roverguard.sim.worlds import world_path

MONO_ORIGIN_NS = 1_000_000_000  # the fake monotonic clock reads 1 s at sim time 0
WALL_ORIGIN_NS = 1_700_000_000_000_000_000  # the fake wall clock: 2023-11-14 22:13:20 UTC

# The paper's simulation settings (docs/model.md "Reference settings").
PAPER_PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)

EndReason = Literal["lap", "plan-end", "waypoints", "timeout", "stuck"]


def clock_at(sim_ns: int) -> Clock:
    """The engine's clock reading at sim time ``sim_ns``."""
    return Clock(mono_ns=MONO_ORIGIN_NS + sim_ns, wall_ns=WALL_ORIGIN_NS + sim_ns)


@dataclass(frozen=True)
class RunSettings:
    """Rates and limits of one run (seconds; None: derived from T)."""

    control_period_s: float | None = None  # default T / 2
    sensor_period_s: float | None = None  # default T / 4
    tick_period_s: float = 0.01
    check_period_s: float = 0.005
    trajectory_period_s: float = 0.1  # one trajectory point per this much sim time
    laps: int = 1
    max_waypoints: int | None = None  # complete after reaching this many waypoints
    max_sim_time_s: float = 1800.0
    stuck_after_s: float = 20.0


@dataclass(frozen=True)
class TrajectoryPoint:
    """One point of a run, for plots: truth, sensed and what drove the actuators."""

    t: float  # s, sim time
    east: float  # m, truth
    north: float
    psi: float  # rad
    v: float  # m/s
    k: float  # 1/m, curvature actually driven
    a: float  # m/s^2, acceleration actually applied
    actuation: str  # "idle", "accepted", "fallback", "expired"
    target: str  # the engine's current waypoint


@dataclass
class RunResult:
    """What a run measured; rates as fractions in [0, 1] (see the properties)."""

    world: str
    controller: str
    vehicle: str
    seed: int
    completed: bool = False
    end_reason: EndReason = "timeout"
    sim_time_s: float = 0.0
    distance_m: float = 0.0
    waypoints_reached: int = 0
    proposals: int = 0  # setpoints proposed by the controller
    accepted: int = 0
    ctrl_failures: int = 0  # proposals the controller monitor rejected
    screened: int = 0  # proposals rejected before the monitor (stale, out-of-plan ...)
    decisions: int = 0  # every command the engine issued
    fallbacks: int = 0  # commands from the fallback (rejections and watchdog)
    watchdog: int = 0
    states: int = 0
    plant_checks: int = 0  # states checked against a decision in force
    plant_failures: int = 0
    fallback_time_s: float = 0.0  # time driven by the fallback or the actuators' own brake
    goal_violations: int = 0  # entered a goal ball with v outside [vl, vh]
    annulus_violations: int = 0  # left the annulus of the decision in force
    max_annulus_deviation_m: float = 0.0
    path_excursions: int = 0  # farther than eps from the plan's segment (not the model's)
    max_path_deviation_m: float = 0.0
    goal_misses: int = 0  # waypoints the truth passed without entering their goal ball
    trajectory: list[TrajectoryPoint] = field(default_factory=list, repr=False)
    records: list[DecisionRecord] = field(default_factory=list, repr=False)

    @property
    def average_speed(self) -> float:
        """m/s over the whole run."""
        return self.distance_m / self.sim_time_s if self.sim_time_s > 0 else 0.0

    @property
    def ctrl_failure_rate(self) -> float:
        """Share of proposals the controller monitor rejected."""
        return self.ctrl_failures / self.proposals if self.proposals else 0.0

    @property
    def plant_failure_rate(self) -> float:
        """Share of checked states that failed the plant monitor."""
        return self.plant_failures / self.plant_checks if self.plant_checks else 0.0

    @property
    def fallback_time_rate(self) -> float:
        return self.fallback_time_s / self.sim_time_s if self.sim_time_s > 0 else 0.0

    @property
    def safety_violations(self) -> int:
        """Violations of the safety theorem's postcondition on ground truth."""
        return self.goal_violations + self.annulus_violations


class TruthTracker:
    """Follows the plan on ground truth (first successors), independent of the
    controller and the engine; checks the safety property of docs/model.md "Theorems"."""

    def __init__(self, plan: Plan, eps: float) -> None:
        self.plan = plan
        self.eps = eps
        self.previous = plan.start_id
        successors = plan.successors(plan.start_id)
        self.target = successors[0]
        self.reached = 0
        self.laps = 0
        self.at_end = False
        self.outside = False
        self._last_distance = math.inf
        self._arriving: dict[str, list[Segment]] = {}
        for segment in plan.segments:
            self._arriving.setdefault(segment.to_id, []).append(segment)

    def segments(self) -> list[Segment]:
        """The segment being driven and those that arrive where it starts."""
        current = self.plan.segment(self.previous, self.target)
        return [current, *self._arriving.get(self.previous, [])]

    def check(self, result: RunResult, east: float, north: float, v: float, engine_at: str) -> None:
        wp = self.plan.waypoint(self.target)
        distance = math.hypot(wp.east - east, wp.north - north)
        entered = distance <= self.eps
        passed = (
            not entered
            and engine_at != self.target
            and distance > self._last_distance
            and distance > self.eps
            and engine_at in self.plan.successors(self.target)
        )
        if entered and not wp.vl <= v <= wp.vh:
            result.goal_violations += 1
        if passed:
            result.goal_misses += 1
        self._last_distance = distance
        if entered or passed:
            self._advance()
        deviation = min(distance_to_segment(s, east, north) for s in self.segments())
        result.max_path_deviation_m = max(result.max_path_deviation_m, deviation)
        if deviation > self.eps and not self.outside:
            result.path_excursions += 1
        self.outside = deviation > self.eps

    def _advance(self) -> None:
        self.reached += 1
        if self.target == self.plan.start_id:
            self.laps += 1
        successors = self.plan.successors(self.target)
        if not successors:
            self.at_end = True
            return
        self.previous, self.target = self.target, successors[0]
        self._last_distance = math.inf


@dataclass(frozen=True)
class DecisionCircle:
    """The circle (k != 0) or line (k = 0) a decision drives, through the sensed pose it
    was made at, tangent to its heading (docs/model.md "Plant")."""

    east: float
    north: float
    psi: float
    k: float

    def distance(self, east: float, north: float) -> float:
        d_east, d_north = east - self.east, north - self.north
        if self.k == 0.0:
            return abs(math.cos(self.psi) * d_north - math.sin(self.psi) * d_east)
        radius = 1.0 / self.k  # signed: the centre lies radius along the left normal
        centre_east = -math.sin(self.psi) * radius
        centre_north = math.cos(self.psi) * radius
        return abs(math.hypot(d_east - centre_east, d_north - centre_north) - abs(radius))


def _period_ns(seconds: float) -> int:
    period = round(seconds * 1e9)
    if period <= 0:
        raise ValueError(f"period must be > 0 s, got {seconds}")
    return period


def run(
    plan: Plan,
    controller: Controller,
    vehicle: Vehicle,
    engine_config: EngineConfig,
    *,
    world: str | None = None,
    vehicle_kind: str = "",
    seed: int = 0,
    settings: RunSettings | None = None,
    keep_records: bool = False,
    on_decision: Callable[[DecisionRecord], None] | None = None,
    on_state: Callable[[StateRecord], None] | None = None,
) -> RunResult:
    """Drive ``vehicle`` with ``controller`` through a fresh ``Engine`` until the run
    ends (module docstring). The vehicle must start at sim time 0 on the engine's
    monotonic clock, i.e. at ``MONO_ORIGIN_NS``. ``on_decision`` / ``on_state`` see
    every record as it is made (e.g. a decision-log writer)."""
    settings = settings or RunSettings()
    params = engine_config.params
    engine = Engine(engine_config, plan)
    result = RunResult(
        world=world or plan.name,
        controller=controller.name,
        vehicle=vehicle_kind or type(vehicle).__name__,
        seed=seed,
    )
    if vehicle.time_ns != MONO_ORIGIN_NS:
        raise ValueError(f"vehicle must start at {MONO_ORIGIN_NS} ns, got {vehicle.time_ns}")
    control_ns = _period_ns(settings.control_period_s or params.T / 2.0)
    sensor_ns = _period_ns(settings.sensor_period_s or params.T / 4.0)
    tick_ns = _period_ns(settings.tick_period_s)
    check_ns = _period_ns(settings.check_period_s)
    trajectory_ns = _period_ns(settings.trajectory_period_s)
    end_ns = _period_ns(settings.max_sim_time_s)
    stuck_ns = _period_ns(settings.stuck_after_s)

    tracker = TruthTracker(plan, params.eps)
    next_sensor = next_tick = next_control = next_check = next_trajectory = 0
    latest: StateSample | None = None
    sensor_seq = 0
    last_check_ns = 0
    last_progress_ns = 0
    last_reached = 0
    truth = vehicle.truth()
    previous_position = (truth.east, truth.north)

    circle: DecisionCircle | None = None
    outside_annulus = False

    def apply(command: Command | None, record: DecisionRecord) -> None:
        nonlocal circle
        if command is not None:
            vehicle.apply(command)
            sensed = record.state
            circle = (
                None
                if sensed is None
                else DecisionCircle(sensed.east, sensed.north, sensed.psi, command.k)
            )
            result.decisions += 1
            if command.source == "fallback":
                result.fallbacks += 1
        if keep_records:
            result.records.append(record)
        if on_decision is not None:
            on_decision(record)

    now_ns = 0
    while True:
        now_ns = min(next_sensor, next_tick, next_control, next_check)
        if now_ns > end_ns:
            now_ns = end_ns
            result.end_reason = "timeout"
            break
        vehicle.advance_to(MONO_ORIGIN_NS + now_ns)
        clock = clock_at(now_ns)

        if now_ns == next_check:
            truth = vehicle.truth()
            step_s = (now_ns - last_check_ns) / 1e9
            last_check_ns = now_ns
            if truth.actuation in ("fallback", "expired"):
                result.fallback_time_s += step_s
            result.distance_m += math.hypot(
                truth.east - previous_position[0], truth.north - previous_position[1]
            )
            previous_position = (truth.east, truth.north)
            tracker.check(result, truth.east, truth.north, truth.v, engine.current_waypoint)
            if circle is not None:
                off = circle.distance(truth.east, truth.north)
                result.max_annulus_deviation_m = max(result.max_annulus_deviation_m, off)
                if off > params.eps and not outside_annulus:
                    result.annulus_violations += 1
                outside_annulus = off > params.eps
            if tracker.reached != last_reached or truth.v > 0.05:
                last_reached = tracker.reached
                last_progress_ns = now_ns
            if now_ns >= next_trajectory:
                result.trajectory.append(
                    TrajectoryPoint(
                        now_ns / 1e9,
                        truth.east,
                        truth.north,
                        truth.psi,
                        truth.v,
                        truth.k,
                        truth.a,
                        truth.actuation,
                        engine.current_waypoint,
                    )
                )
                next_trajectory += trajectory_ns
            next_check += check_ns
            if tracker.at_end:
                result.completed, result.end_reason = True, "plan-end"
                break
            if tracker.laps >= settings.laps:
                result.completed, result.end_reason = True, "lap"
                break
            if settings.max_waypoints is not None and tracker.reached >= settings.max_waypoints:
                result.completed, result.end_reason = True, "waypoints"
                break
            if now_ns - last_progress_ns >= stuck_ns:
                result.end_reason = "stuck"
                break

        if now_ns == next_sensor:
            sensor_seq += 1
            latest = vehicle.sense(sensor_seq, clock.wall_ns)
            state = engine.on_state(latest, clock)
            result.states += 1
            plant = state.record.plant
            if plant is not None:
                result.plant_checks += 1
                if not plant.ok:
                    result.plant_failures += 1
            if on_state is not None:
                on_state(state.record)
            if state.decision is not None:  # a plant-monitor failure's fallback
                apply(state.decision.command, state.decision.record)
            controller.observe(latest)
            next_sensor += sensor_ns

        if now_ns == next_tick:
            outcome = engine.on_tick(clock)
            if outcome is not None:
                apply(outcome.command, outcome.record)
                result.watchdog += 1
            next_tick += tick_ns

        if now_ns == next_control:
            if latest is not None:
                setpoint = controller.propose(latest, clock.wall_ns)
                result.proposals += 1
                decision = engine.on_setpoint(setpoint, clock)
                if decision.record.outcome == "accepted":
                    result.accepted += 1
                elif decision.record.reasons[0] in MONITOR_REASONS:
                    result.ctrl_failures += 1
                else:
                    result.screened += 1
                apply(decision.command, decision.record)
            next_control += control_ns

    result.sim_time_s = now_ns / 1e9
    result.waypoints_reached = tracker.reached
    return result


def run_world(
    world: str,
    controller: str,
    *,
    vehicle: str = "bicycle",
    seed: int = 0,
    params: ModelParams = PAPER_PARAMS,
    settings: RunSettings | None = None,
    fallback_policy: Literal["brake", "project"] = "brake",
    bicycle: BicycleParams | None = None,
    keep_records: bool = False,
    on_decision: Callable[[DecisionRecord], None] | None = None,
    on_state: Callable[[StateRecord], None] | None = None,
) -> RunResult:
    """One run of a shipped world (``roverguard.sim.worlds.WORLD_NAMES``) with a named
    controller (``roverguard.sim.controllers.CONTROLLER_NAMES``) and vehicle
    (``"ideal"`` or ``"bicycle"``), with the paper's parameters by default."""
    plan = load_plan(world_path(world))
    vehicle_id = "rover1"
    # One simulated clock stamps the states and the setpoints: the skew bound is that
    # of a shared clock (1 ms, conservative), not the default for separate hosts; and
    # the runner applies each command to the vehicle at its decision instant, so the
    # check-to-actuation bound is 0 (over a network the default 5 ms holds it).
    config = EngineConfig(
        vehicle=vehicle_id,
        params=params,
        fallback_policy=fallback_policy,
        max_clock_skew_s=0.001,
        actuation_bound_s=0.0,
    )
    return run(
        plan,
        make_controller(controller, plan, params, seed=seed, vehicle_id=vehicle_id),
        make_vehicle(
            vehicle,
            plan.start_pose,
            params,
            seed=seed,
            start_ns=MONO_ORIGIN_NS,
            vehicle_id=vehicle_id,
            bicycle=bicycle,
        ),
        config,
        world=world,
        vehicle_kind=vehicle,
        seed=seed,
        settings=settings,
        keep_records=keep_records,
        on_decision=on_decision,
        on_state=on_state,
    )
