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

import msgspec
import pytest
from plans import make_plan
from roverguard.adapters.mavlink_mapping import actuation_setpoint
from roverguard.gateway.engine import Clock, Engine
from roverguard.gateway.plan import Plan, load_plan
from roverguard.monitor.frames import Pose, relative_waypoint
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim import ground_truth
from roverguard.sim.controllers import make_controller
from roverguard.sim.worlds import world_path

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MONO0 = 1_000_000_000
WALL0 = 1_700_000_000_000_000_000
MS = 1_000_000
VEHICLE = "rover1"
BRIDGE_LEAD_NS = round(  # the bridge's default lead (MavlinkConfig.command_lead_s)
    next(f.default for f in msgspec.structs.fields(MavlinkConfig) if f.name == "command_lead_s")
    * 1e9
)
TUNED_ARDUPILOT = ground_truth.ArduRoverParams(
    WP_SPEED=100.0, ATC_ACCEL_MAX=PARAMS.A, ATC_DECEL_MAX=PARAMS.B
)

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
    ardupilot: ground_truth.ArduRoverParams = TUNED_ARDUPILOT
    # Propose at every delivered state (an event-driven controller) instead of every
    # control_ms: each decision is made on a state of computed age 0.
    control_on_state: bool = False
    # The speed-target actuator gets what the MAVLink bridge sends: the command in force
    # re-sent at every delivered state and at least every T/2 as its profile then (with
    # the bridge's lead), yaw rate k v_sensed, a stop once it expired
    # (adapters/mavlink_bridge.py). False: the mapping before issue 12 (one target per
    # decision, v_target and yaw rate k v_target, held).
    resend_on_state: bool = True
    # What the engine is told its actuator steers by (None: as the actuator really does).
    steering_checked: Literal["curvature", "yaw-rate"] | None = None


@dataclass
class Outcome:
    judgement: ground_truth.Judgement
    truth: list[ground_truth.TruthSample]
    received: list[ground_truth.ReceivedCommand]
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


def bridge_target(
    command: Command, now_ns: int, v_sensed: float | None, v_sensed_at_ns: int | None
) -> ground_truth.SpeedTarget:
    """What the MAVLink bridge sends for ``command`` at ``now_ns`` (actuation_setpoint)."""
    if now_ns >= command.valid_until_ns:
        return ground_truth.SpeedTarget(0.0, 0.0)
    sp = actuation_setpoint(
        command,
        now_ns,
        lead_ns=BRIDGE_LEAD_NS,
        period_s=PARAMS.T,
        v_sensed=v_sensed,
        wp_speed=TUNED_ARDUPILOT.WP_SPEED,
        v_sensed_at_ns=v_sensed_at_ns,
    )
    return ground_truth.SpeedTarget(sp.vx, -sp.yaw_rate)  # MAVLink's yaw rate is clockwise


def simulate(setup: Setup) -> Outcome:
    plan, params = setup.plan, setup.config.params
    config = setup.config
    if setup.steering_checked is not None:
        config = msgspec.structs.replace(config, steering=setup.steering_checked)
    elif setup.actuator == "ardupilot" and setup.resend_on_state:
        # The bridge's engine checks a yaw-rate actuator as one (gateway/service.py).
        config = msgspec.structs.replace(config, steering="yaw-rate")
    engine = Engine(config, plan)
    start = plan.start_pose
    contract: ground_truth.ContractActuator | None = None
    ardupilot: ground_truth.SpeedTargetActuator | None = None
    if setup.actuator == "ardupilot":
        ardupilot = ground_truth.SpeedTargetActuator(start, params=setup.ardupilot, start_ns=MONO0)
    else:
        follow = "acceleration" if setup.actuator == "contract-accel" else "profile"
        contract = ground_truth.ContractActuator(
            start, params, start_ns=MONO0, settings=ground_truth.ContractSettings(follow=follow)
        )
    actuator = contract if contract is not None else ardupilot
    assert actuator is not None
    truth: list[ground_truth.TruthSample] = []
    received: list[ground_truth.ReceivedCommand] = []
    outcome = Outcome(judgement=None, truth=truth, received=received)  # type: ignore[arg-type]
    pending: deque[tuple[int, StateSample]] = deque()
    latest: StateSample | None = None
    in_force: Command | None = None
    v_sensed: float | None = None
    v_sensed_at_ns: int | None = None
    last_sent_ns = 0
    seq = 0

    def actuate(t_ns: int) -> None:
        nonlocal last_sent_ns
        assert ardupilot is not None and in_force is not None
        ardupilot.receive(bridge_target(in_force, MONO0 + t_ns, v_sensed, v_sensed_at_ns))
        last_sent_ns = t_ns

    def send(command: Command | None, named: str | None, t_ns: int) -> None:
        nonlocal in_force
        if command is None:
            return
        in_force = command
        received.append(ground_truth.ReceivedCommand(MONO0 + t_ns, command, named))
        if contract is not None:
            contract.receive(command)
        elif ardupilot is not None and setup.resend_on_state:
            actuate(t_ns)
        elif ardupilot is not None:
            ardupilot.receive(ground_truth.speed_target_of(command, setup.ardupilot))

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
            if setup.resend_on_state and ardupilot is not None:
                v_sensed = sample.v
                v_sensed_at_ns = MONO0 + sample.stamp_ns - WALL0 - setup.stamp_ahead_ms * MS
                if in_force is not None:
                    actuate(t_ns)
        if (
            setup.resend_on_state
            and ardupilot is not None
            and in_force is not None
            and (t_ns - last_sent_ns) * 2 >= round(config.yaw_rate_hold_s * 1e9)
        ):
            actuate(t_ns)  # states are late: the bridge's own re-send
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
    outcome.judgement = ground_truth.judge(plan, params, truth, received)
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
    return make_plan(
        "line",
        [
            ("S", 0.0, 0.0, 0.0, 5.0),
            ("C", c_east, 0.0, 0.0, c_vh),
            ("D", c_east + 140.0, 0.0, 0.0, 18.0),
        ],
        [("S", "C"), ("C", "D")],
    )


def project_config(**changes: float) -> EngineConfig:
    """Policy "project" (the admissible a nearest the proposal), with ``changes``."""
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
    return make_plan(
        "arc",
        [("S", 0.0, 0.0, 0.0, 10.0), ("C", 20.0, 20.0, 0.0, 10.0), ("D", 20.0, 100.0, 0.0, 10.0)],
        [("S", "C", 0.05), ("C", "D")],
    )


# The yaw-rate hold alone: no lateral-acceleration cap or turn-rate slew in the way, a
# loop that reads every target at once (the actuation bound is 0 here). ArduPilot's
# lateral-G cap and its 50 Hz loop are bounds of their own (issue 14).
YAW_RATE_ONLY_ARDUPILOT = msgspec.structs.replace(
    TUNED_ARDUPILOT, ATC_TURN_MAX_G=10.0, ATC_STR_ACC_MAX=1e6, SCHED_LOOP_RATE=1000.0
)


@pytest.mark.parametrize("edge", [0.999, 0.9], ids=["1mm-inside", "10cm-inside"])
def test_speed_ramps_within_a_cycle_keep_the_checked_curvature(edge: float) -> None:
    """Full throttle from rest on the speed-target actuator through the bridge's mapping
    (the command in force re-sent at each state, yaw rate k v_sensed), steering ``edge``
    eps off the arc, on Ann's band (the engine's policy "project" choosing a): while the
    speed ramps between two re-sends the yaw rate lags k v, so the curvature driven is
    not the one checked. States every 10 ms and a decision every 50 ms on a state of
    computed age 0 (no skew allowance, the actuator's 1 ms loop as the actuation bound), so the engine accepts down to
    the smallest margin it can prove. Safe on ground truth either way (the monitor
    narrows Ann's band by the drift the yaw rate may add: model.py ANNULUS_DRIFT); 10 cm
    inside the band leaves room for that drift, so the rover drives. Unsafe before issue
    12, A.2: 0.1-0.4 mm annulus exits."""
    plan = arc_plan()
    outcome = simulate(
        Setup(
            plan,
            Follow(plan, edge=edge),
            "ardupilot",
            seconds=8.0,
            config=project_config(max_clock_skew_s=0.0, actuation_bound_s=0.001),
            sensor_ms=10,
            control_ms=50,
            ardupilot=YAW_RATE_ONLY_ARDUPILOT,
        )
    )
    assert_safe(outcome)
    if edge < 0.99:
        assert outcome.accepted > 0.5 * outcome.proposals, outcome.describe()
        assert "C" in outcome.judgement.reached, outcome.describe()


def test_the_drift_margin_rejects_what_a_held_yaw_rate_drives_out_of_the_band() -> None:
    """One decision from a state of age 0 at 5 m/s, full throttle, the waypoint 1 mm
    inside Ann's band of the proposed k: the model accepts it (an engine told its
    actuator drives the curvature accepts), but the bridge re-sends the yaw rate only
    every yaw_rate_hold_s / 2 (the speed estimate carried along the command), so each
    yaw rate lags the ramping speed for that long, and the band value moves about |x|
    |k| a hold T / 4 (about 1.4 mm here), out of the band on ground truth. The engine
    told the truth about its actuator rejects it (annulus-drift); its fallback stays
    inside."""
    k, eps = 0.02, PARAMS.eps
    x = 40.0
    # g = k (x^2 + y^2 - eps^2) / 2 - y = -(eps - 1 mm), solved for y (the root near
    # 22 m): a yaw rate that lags the rising speed turns too little, g' = x (omega - k v)
    # < 0, which moves g out through -eps.
    g = -(eps - 0.001)
    y = (1.0 - math.sqrt(1.0 - k * (k * (x * x - eps * eps) - 2.0 * g))) / k
    plan = make_plan("drift", [("S", 0.0, 0.0, 0.0, 20.0), ("C", x, y, 0.0, 20.0)], [("S", "C")])
    sample = StateSample(
        vehicle=VEHICLE, seq=1, stamp_ns=WALL0, east=0.0, north=0.0, psi=0.0, v=5.0
    )
    setpoint = Setpoint(vehicle=VEHICLE, seq=1, stamp_ns=WALL0, waypoint="C", k=k, a=PARAMS.A)
    outcomes = {}
    for steering in ("curvature", "yaw-rate"):
        config = EngineConfig(
            vehicle=VEHICLE,
            params=PARAMS,
            max_clock_skew_s=0.0,
            actuation_bound_s=0.0,
            steering=steering,
        )
        engine = Engine(config, plan)
        engine.on_state(sample, clock(0))
        outcomes[steering] = engine.on_setpoint(setpoint, clock(0))
    assert outcomes["curvature"].command.source == "accepted"
    rejected = outcomes["yaw-rate"]
    assert rejected.command.source == "fallback"
    assert rejected.record.reasons[0] == "annulus-drift"

    # Ground truth: the speed-target actuator as the bridge drives it when no newer
    # state arrives: the command re-sent every yaw_rate_hold_s / 2 as its profile then,
    # yaw rate k times the sample's speed carried along the command.
    resend_ms = round(EngineConfig(vehicle=VEHICLE, params=PARAMS).yaw_rate_hold_s * 500)

    def band_excess(command: Command) -> float:
        actuator = ground_truth.SpeedTargetActuator(
            Pose(0.0, 0.0, 0.0), params=YAW_RATE_ONLY_ARDUPILOT, start_ns=MONO0, start_v=5.0
        )
        worst = -math.inf
        for t_ms in range(0, 101):
            actuator.advance_to(MONO0 + t_ms * MS)
            if t_ms % resend_ms == 0:
                actuator.receive(bridge_target(command, MONO0 + t_ms * MS, sample.v, MONO0))
            wx, wy = ground_truth.relative_position(actuator.truth(), x, y)
            worst = max(worst, ground_truth.annulus_value(command.k, wx, wy, eps))
        return worst

    assert band_excess(outcomes["curvature"].command) > 0.0  # out of the band
    assert band_excess(rejected.command) < 0.0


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
