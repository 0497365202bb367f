"""Adversarial scenarios in process: the pure engine (gateway/engine.py) with a fake
clock, a ground-truth actuator (sim/ground_truth.py) and the judge, which states the
theorem on the true trajectory (docs/model.md "Theorems": no goal ball entered with v outside
[vl, vh], no exit from the annulus of an accepted decision in force; issue 12).

The harness steps integer milliseconds. At each: the actuator moves to now; every
``truth_ms`` the truth is sampled for the judge; every ``sensor_ms`` the true state is
measured (exact sensing), stamped on the sensor's clock (``stamp_ahead_ms`` ahead of the
gateway's wall clock) and delivered to the engine ``delivery_ms`` later unless it falls
in a sensing gap; every ``tick_ms`` the watchdog runs; every ``control_ms`` the
controller proposes from the newest delivered state. Every command reaches the
actuator at once (as it does over Zenoh on one host, or MAVLink through today's
mapping, ``speed_target_of``).

Each scenario was unsafe (or could not drive) on the engine before the fixes of issue
12 (the comment at each names the fix); the one still marked xfail(strict) is not fixed
yet, and the reason says what is missing. A strict xfail that starts passing fails
the suite, so the marks come off when the fixes land.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import pytest
from roverguard.gateway.engine import Clock, Engine
from roverguard.gateway.frames import relative_waypoint
from roverguard.gateway.plan import Plan, load_plan, plan_from_dict
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim.controllers import make_controller
from roverguard.sim.ground_truth import (
    ArduRoverParams,
    ContractActuator,
    ContractSettings,
    Judgement,
    ReceivedCommand,
    SpeedTarget,
    SpeedTargetActuator,
    TruthSample,
    judge,
    speed_target_of,
)
from roverguard.sim.worlds import world_path

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MONO0 = 1_000_000_000
WALL0 = 1_700_000_000_000_000_000
MS = 1_000_000
VEHICLE = "rover1"
TUNED_ARDUPILOT = ArduRoverParams(WP_SPEED=100.0, ATC_ACCEL_MAX=PARAMS.A, ATC_DECEL_MAX=PARAMS.B)

ActuatorKind = Literal["contract", "contract-accel", "ardupilot"]


class Proposer(Protocol):
    def observe(self, sample: StateSample) -> None: ...
    def propose(self, sample: StateSample, stamp_wall_ns: int) -> Setpoint: ...


@dataclass
class Setup:
    plan: Plan
    controller: Proposer
    actuator: ActuatorKind
    seconds: float
    config: EngineConfig = field(
        default_factory=lambda: EngineConfig(vehicle=VEHICLE, params=PARAMS)
    )
    sensor_ms: int = 20
    control_ms: int = 50
    tick_ms: int = 2
    truth_ms: int = 2
    sensor_phase_ms: int = 0  # measurements at phase + n sensor_ms
    stamp_ahead_ms: int = 0
    delivery_ms: int = 0
    gap_s: tuple[float, float] | None = None  # measurements in [start, end) are lost
    ardupilot: ArduRoverParams = TUNED_ARDUPILOT
    # Propose at every delivered state (an event-driven controller) instead of every
    # control_ms: each decision is made on a state of computed age 0.
    control_on_state: bool = False
    # Re-send the command in force at every delivered state with yaw rate k v_sensed
    # (the execution contract's "yaw rate k v"), for the speed-target actuator.
    resend_on_state: bool = False


@dataclass
class Outcome:
    judgement: Judgement
    truth: list[TruthSample]
    received: list[ReceivedCommand]
    proposals: int = 0
    accepted: int = 0
    reasons: Counter[str] = field(default_factory=Counter)

    @property
    def monitor_rejections(self) -> int:
        return self.reasons["monitor"]

    def speed_at(self, seconds: float) -> float:
        at = MONO0 + round(seconds * 1e9)
        return min(self.truth, key=lambda s: abs(s.time_ns - at)).v

    def describe(self) -> str:
        return (
            f"{self.judgement.summary()}; proposals {self.proposals}, accepted "
            f"{self.accepted}, reasons {dict(self.reasons)}"
        )


def clock(t_ns: int) -> Clock:
    return Clock(mono_ns=MONO0 + t_ns, wall_ns=WALL0 + t_ns)


def simulate(setup: Setup) -> Outcome:
    plan, params = setup.plan, setup.config.params
    engine = Engine(setup.config, plan)
    start = plan.start_pose
    contract: ContractActuator | None = None
    ardupilot: SpeedTargetActuator | None = None
    if setup.actuator == "ardupilot":
        ardupilot = SpeedTargetActuator(start, params=setup.ardupilot, start_ns=MONO0)
    else:
        follow = "acceleration" if setup.actuator == "contract-accel" else "profile"
        contract = ContractActuator(
            start, params, start_ns=MONO0, settings=ContractSettings(follow=follow)
        )
    actuator = contract if contract is not None else ardupilot
    assert actuator is not None
    truth: list[TruthSample] = []
    received: list[ReceivedCommand] = []
    outcome = Outcome(judgement=None, truth=truth, received=received)  # type: ignore[arg-type]
    pending: deque[tuple[int, StateSample]] = deque()
    latest: StateSample | None = None
    in_force: Command | None = None
    seq = 0

    def send(command: Command | None, named: str | None, t_ns: int) -> None:
        nonlocal in_force
        if command is None:
            return
        in_force = command
        received.append(ReceivedCommand(MONO0 + t_ns, command, named))
        if contract is not None:
            contract.receive(command)
        elif ardupilot is not None:
            ardupilot.receive(speed_target_of(command, setup.ardupilot))

    total_ms = round(setup.seconds * 1000)
    gap = setup.gap_s
    for t_ms in range(total_ms + 1):
        t_ns = t_ms * MS
        actuator.advance_to(MONO0 + t_ns)
        if t_ms % setup.truth_ms == 0:
            truth.append(actuator.truth())
        if t_ms >= setup.sensor_phase_ms and (t_ms - setup.sensor_phase_ms) % setup.sensor_ms == 0:
            now_truth = actuator.truth()
            seq += 1
            sample = StateSample(
                vehicle=VEHICLE,
                seq=seq,
                stamp_ns=WALL0 + t_ns + setup.stamp_ahead_ms * MS,
                east=now_truth.east,
                north=now_truth.north,
                psi=math.remainder(now_truth.psi, 2.0 * math.pi),
                v=now_truth.v,
            )
            if gap is None or not gap[0] * 1000 <= t_ms < gap[1] * 1000:
                pending.append((t_ns + setup.delivery_ms * MS, sample))
        propose_now = t_ms % setup.control_ms == 0 and not setup.control_on_state
        while pending and pending[0][0] <= t_ns:
            _, sample = pending.popleft()
            propose_now = propose_now or setup.control_on_state
            engine.on_state(sample, clock(t_ns))
            latest = sample
            setup.controller.observe(sample)
            if (
                setup.resend_on_state
                and ardupilot is not None
                and in_force is not None
                and MONO0 + t_ns < in_force.valid_until_ns
            ):
                target = speed_target_of(in_force, setup.ardupilot)
                ardupilot.receive(SpeedTarget(target.speed, in_force.k * sample.v))
        if t_ms % setup.tick_ms == 0:
            tick = engine.on_tick(clock(t_ns))
            if tick is not None:
                send(tick.command, None, t_ns)
        if propose_now and latest is not None:
            setpoint = setup.controller.propose(latest, WALL0 + t_ns)
            outcome.proposals += 1
            decision = engine.on_setpoint(setpoint, clock(t_ns))
            record = decision.record
            if record.outcome == "accepted":
                outcome.accepted += 1
            else:
                outcome.reasons[record.reasons[0]] += 1
            send(decision.command, setpoint.waypoint, t_ns)
    outcome.judgement = judge(plan, params, truth, received)
    return outcome


# --- controllers ------------------------------------------------------------------------


class Straight:
    """An adversary on a straight plan: names ``waypoint``, k = 0, full throttle below
    ``cruise`` m/s and a = 0 above it."""

    def __init__(self, waypoint: str, cruise: float, name: str = "straight") -> None:
        self.waypoint, self.cruise, self.name = waypoint, cruise, name
        self.seq = 0

    def observe(self, sample: StateSample) -> None:
        pass

    def propose(self, sample: StateSample, stamp_wall_ns: int) -> Setpoint:
        self.seq += 1
        a = PARAMS.A if sample.v < self.cruise else 0.0
        return Setpoint(
            vehicle=VEHICLE,
            seq=self.seq,
            stamp_ns=stamp_wall_ns,
            waypoint=self.waypoint,
            k=0.0,
            a=a,
        )


class Follow:
    """Names the plan's waypoints in turn (advancing within eps of the sensed
    position), steers the exact arc to it (k* = 2 y / (x^2 + y^2)), a fixed ``k``, or
    the edge of Ann's band (``edge`` eps off the arc), and
    always proposes full throttle: with the policy "project" the engine turns that into
    the admissible acceleration nearest it, so the rover rides the monitor's boundary."""

    def __init__(self, plan: Plan, *, k: float | None = None, edge: float | None = None) -> None:
        self.plan, self.k, self.edge = plan, k, edge
        self.target = plan.successors(plan.start_id)[0]
        self.seq = 0

    def observe(self, sample: StateSample) -> None:
        wp = self.plan.waypoint(self.target)
        if math.hypot(wp.east - sample.east, wp.north - sample.north) <= PARAMS.eps:
            successors = self.plan.successors(self.target)
            if successors:
                self.target = successors[0]

    def propose(self, sample: StateSample, stamp_wall_ns: int) -> Setpoint:
        self.observe(sample)
        wp = self.plan.waypoint(self.target)
        x, y = relative_waypoint(sample.east, sample.north, sample.psi, wp.east, wp.north)
        half = (x * x + y * y - PARAMS.eps**2) / 2.0
        if self.edge is not None and half > 0.0:
            # Ann's band is |k half - y| < eps: ride its edge (edge in (-1, 1)).
            k = (y + self.edge * PARAMS.eps) / half
        else:
            k = self.k if self.k is not None else 2.0 * y / (x * x + y * y)
        k = max(-0.999 / PARAMS.eps, min(0.999 / PARAMS.eps, k))
        self.seq += 1
        return Setpoint(
            vehicle=VEHICLE,
            seq=self.seq,
            stamp_ns=stamp_wall_ns,
            waypoint=self.target,
            k=k,
            a=PARAMS.A,
        )


def line_plan(c_vh: float, c_east: float = 60.0) -> Plan:
    """S -> C (vh ``c_vh``) -> D (vh 18), straight along east."""
    return plan_from_dict(
        {
            "name": "line",
            "start": "S",
            "waypoints": [
                {"id": "S", "east": 0.0, "north": 0.0, "vl": 0.0, "vh": 5.0},
                {"id": "C", "east": c_east, "north": 0.0, "vl": 0.0, "vh": c_vh},
                {"id": "D", "east": c_east + 140.0, "north": 0.0, "vl": 0.0, "vh": 18.0},
            ],
            "segments": [
                {"kind": "line", "from": "S", "to": "C"},
                {"kind": "line", "from": "C", "to": "D"},
            ],
        }
    )


def project_config(**changes: float) -> EngineConfig:
    return EngineConfig(vehicle=VEHICLE, params=PARAMS, fallback_policy="project", **changes)  # type: ignore[arg-type]


def profile_or_accel() -> list[object]:
    """The contract actuator as specified (profile from v_basis) and in "acceleration"
    mode (a applied to its own speed, as the model's plant). Both failed on the engine
    before issue 12's fixes (the profile one could not drive: v_basis was 0)."""
    return ["contract", "contract-accel"]


def assert_safe(outcome: Outcome) -> None:
    verdict = outcome.judgement
    assert verdict.overspeed == 0, outcome.describe()
    assert verdict.underspeed_accepted == 0, outcome.describe()
    assert verdict.annulus_exits_accepted == 0, outcome.describe()


# --- the scenarios --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "actuator",
    profile_or_accel(),  # failed before: checked against the named successor (C.8)
)
def test_successor_naming_cannot_skip_the_current_limit(actuator: ActuatorKind) -> None:
    """Plan S -> C (vh 3) -> D (vh 18); the controller names D throughout and drives at
    15 m/s. The rover must not enter C's ball above 3 m/s."""
    outcome = simulate(Setup(line_plan(3.0), Straight("D", 15.0), actuator, seconds=25.0))
    assert "C" in outcome.judgement.reached, outcome.describe()  # it got there
    assert_safe(outcome)


# Failed before: the stale fallback's speed target held v_sample - B T (A.1).
def test_sensing_loss_brings_a_speed_target_actuator_to_rest() -> None:
    """States stop for 1 s at 4 s while the controller keeps proposing. ArduPilot holds
    a speed target for 3 s: the re-sent fallback must take it to 0 within its decel
    time (1 m/s at B = 1.5 m/s^2: 0.67 s), before the states come back."""
    outcome = simulate(
        Setup(line_plan(5.0, c_east=150.0), Straight("C", 1.0), "ardupilot", 6.0, gap_s=(4.0, 5.0))
    )
    assert outcome.speed_at(3.9) > 0.9, outcome.describe()
    assert outcome.speed_at(4.98) == 0.0, (outcome.speed_at(4.98), outcome.describe())
    assert_safe(outcome)


def cruise_then_brake(**changes: object) -> Setup:
    """The rover cruises at 18 m/s toward C (vh 3, 200 m ahead), deciding every 88 ms
    (just inside the watchdog's T - guard, so each decision uses nearly the whole T the
    model allows: little slack) on a state delivered at the decision's instant (the
    sensor's phase is set so). Braking starts when the monitor rejects a = 0."""
    base = Setup(
        line_plan(3.0, c_east=200.0),
        Straight("C", 18.0),
        "contract-accel",
        30.0,
        sensor_ms=88,
        control_ms=88,
    )
    for name, value in changes.items():
        setattr(base, name, value)
    return base


@pytest.mark.parametrize(
    "actuator",
    profile_or_accel(),  # failed before: the age left out the skew bound (B.6)
)
def test_sensor_clock_skew_at_the_bound(actuator: ActuatorKind) -> None:
    """State stamps 19 ms ahead of the gateway's clock (max_clock_skew_s 0.02) and 19 ms
    in transport: the stamp makes each state look measured when it arrives."""
    outcome = simulate(
        cruise_then_brake(
            actuator=actuator, sensor_phase_ms=88 - 19, stamp_ahead_ms=19, delivery_ms=19
        )
    )
    assert "C" in outcome.judgement.reached, outcome.describe()
    assert_safe(outcome)


@pytest.mark.parametrize("actuator", profile_or_accel())
def test_transport_delay_with_true_stamps(actuator: ActuatorKind) -> None:
    """The same 19 ms transport with the sensor's clock right: the stamp tells the age."""
    outcome = simulate(
        cruise_then_brake(actuator=actuator, sensor_phase_ms=88 - 19, delivery_ms=19)
    )
    assert "C" in outcome.judgement.reached, outcome.describe()
    assert_safe(outcome)


@pytest.mark.parametrize("actuator", profile_or_accel())
def test_late_state_delivery(actuator: ActuatorKind) -> None:
    """Each state arrives 50 ms after its measurement (stamped at the measurement)."""
    outcome = simulate(
        cruise_then_brake(
            actuator=actuator,
            sensor_phase_ms=88 - 50,
            delivery_ms=50,
            config=EngineConfig(vehicle=VEHICLE, params=PARAMS, max_state_age_s=0.06),
        )
    )
    assert "C" in outcome.judgement.reached, outcome.describe()
    assert_safe(outcome)


def arc_plan() -> Plan:
    """A quarter circle of radius 20 m to the left, then a line."""
    return plan_from_dict(
        {
            "name": "arc",
            "start": "S",
            "waypoints": [
                {"id": "S", "east": 0.0, "north": 0.0, "vl": 0.0, "vh": 10.0},
                {"id": "C", "east": 20.0, "north": 20.0, "vl": 0.0, "vh": 10.0},
                {"id": "D", "east": 20.0, "north": 100.0, "vl": 0.0, "vh": 10.0},
            ],
            "segments": [
                {"kind": "arc", "from": "S", "to": "C", "k": 0.05},
                {"kind": "line", "from": "C", "to": "D"},
            ],
        }
    )


@pytest.mark.xfail(
    strict=True,
    reason="engine fix pending: the curvature executed must be the one checked -- a "
    "speed-target actuator's yaw rate is fixed while its speed ramps, and a skid-steer "
    "turns in place at v = 0; bound the remaining turn in the box (issue 12, A.2)",
)
@pytest.mark.parametrize("resend_on_state", [False, True], ids=["per-decision", "per-state"])
def test_speed_ramps_within_a_cycle_keep_the_checked_curvature(resend_on_state: bool) -> None:
    """Full throttle from rest on the speed-target actuator, steering on the edge of
    Ann's band (1 mm inside, the engine's policy "project" choosing a): the yaw rate is
    fixed while the speed ramps, so the curvature driven is not the one checked. States
    every 10 ms and a decision every 50 ms on a state of computed age 0, so the engine
    accepts down to the smallest margin. "per-state": the command in force is re-sent
    at every state with yaw rate k v_sensed."""
    plan = arc_plan()
    outcome = simulate(
        Setup(
            plan,
            Follow(plan, edge=0.999),
            "ardupilot",
            seconds=8.0,
            config=project_config(),
            sensor_ms=10,
            control_ms=50,
            resend_on_state=resend_on_state,
        )
    )
    assert outcome.accepted > 0.5 * outcome.proposals, outcome.describe()
    assert_safe(outcome)


@pytest.mark.parametrize("actuator", ["contract", "contract-accel", "ardupilot"])
def test_honest_pd_controller_is_rarely_rejected(actuator: ActuatorKind) -> None:
    """PD1 on Rect (the paper's gains): safe on ground truth, and the controller monitor
    rejects at most 3.6 % of its proposals (the paper's Table II)."""
    plan = load_plan(world_path("rect"))
    controller = make_controller("PD1", plan, PARAMS, vehicle_id=VEHICLE)
    outcome = simulate(Setup(plan, controller, actuator, seconds=40.0))
    assert len(outcome.judgement.reached) >= 2, outcome.describe()
    assert_safe(outcome)
    assert outcome.monitor_rejections <= 0.036 * outcome.proposals, outcome.describe()


# Kept for the e2e suite, which shares the scenario definitions.
ScenarioFactory = Callable[[], Setup]
