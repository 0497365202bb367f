"""Ground truth (sim/ground_truth.py): the actuators do what real ones do, and the judge
states the theorem (docs/model.md "Theorems", Safety) -- it catches what it must and passes
what it must."""

from __future__ import annotations

import itertools
import math

import msgspec
import pytest
from plans import make_plan
from roverguard.gateway.plan import Plan
from roverguard.monitor.frames import Pose
from roverguard.schemas.messages import Command
from roverguard.schemas.model import ModelParams
from roverguard.sim import ground_truth
from roverguard.sim.vehicles import make_vehicle

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MS = 1_000_000
S = 1_000_000_000


_SEQ = itertools.count(1)


def command(
    k: float,
    a: float,
    decided_ns: int,
    v_basis: float,
    *,
    source: str = "accepted",
    waypoint: str = "C",
    seq: int | None = None,
    valid_for_ns: int = 100 * MS,
) -> Command:
    if seq is None:  # each new command is newer (the actuator ignores an older one)
        seq = next(_SEQ)
    return Command(
        vehicle="rover1",
        seq=seq,
        decision_seq=seq,
        source=source,  # type: ignore[arg-type]
        reason=source,
        waypoint=waypoint,
        k=k,
        a=a,
        v_target=max(0.0, v_basis + a * PARAMS.T),
        decided_ns=decided_ns,
        valid_until_ns=decided_ns + valid_for_ns,
        valid_until_wall_ns=decided_ns + valid_for_ns,
        v_basis=v_basis,
    )


# --- ContractActuator -----------------------------------------------------------------


def test_contract_follows_the_profile_with_curvature_k_then_brakes_at_expiry() -> None:
    actuator = ground_truth.ContractActuator(Pose(0.0, 0.0, 0.0), PARAMS, start_v=5.0)
    actuator.receive(command(0.1, 1.0, 0, 5.0))
    actuator.advance_to(100 * MS)
    truth = actuator.truth()
    assert truth.v == pytest.approx(5.1, abs=1e-12)
    s = 5.0 * 0.1 + 0.5 * 1.0 * 0.01
    assert truth.psi == pytest.approx(0.1 * s, abs=1e-12)  # curvature k exactly
    # The closed form of docs/model.md "Plant": P = (sin(th)/k, (1 - cos(th))/k).
    assert truth.east == pytest.approx(math.sin(0.1 * s) / 0.1, abs=1e-12)
    assert truth.north == pytest.approx((1 - math.cos(0.1 * s)) / 0.1, abs=1e-12)
    # After valid_until: its own brake at B, still on the same circle, never reversing.
    actuator.advance_to(1100 * MS)
    assert actuator.truth().v == pytest.approx(5.1 - 1.5, abs=1e-9)
    assert actuator.expired
    actuator.advance_to(10 * S)
    final = actuator.truth()
    assert final.v == 0.0
    assert final.psi == pytest.approx(0.1 * (s + 5.1**2 / (2 * 1.5)), abs=1e-9)


def test_contract_profile_starts_from_v_basis_and_the_speed_closes_the_gap_at_its_limits() -> None:
    # The vehicle is at 5 m/s, the profile says 6 m/s flat: the speed loop accelerates
    # at A (3.5) to meet it after 1/3.5 s, then holds 6.
    actuator = ground_truth.ContractActuator(Pose(0.0, 0.0, 0.0), PARAMS, start_v=5.0)
    actuator.receive(command(0.0, 0.0, 0, 6.0, valid_for_ns=S))
    actuator.advance_to(100 * MS)
    assert actuator.truth().v == pytest.approx(5.35, abs=1e-9)
    actuator.advance_to(500 * MS)
    assert actuator.truth().v == pytest.approx(6.0, abs=1e-9)
    # A fallback profile falling at B from 6 brings it to 0 in 4 s, not holding.
    actuator.receive(command(0.0, -1.5, 500 * MS, 6.0, source="fallback", valid_for_ns=10 * S))
    actuator.advance_to(2500 * MS)
    assert actuator.truth().v == pytest.approx(3.0, abs=1e-9)
    actuator.advance_to(4500 * MS)
    assert actuator.truth().v == 0.0


def test_contract_in_acceleration_mode_ignores_v_basis() -> None:
    actuator = ground_truth.ContractActuator(
        Pose(0.0, 0.0, 0.0),
        PARAMS,
        start_v=5.0,
        settings=ground_truth.ContractSettings(follow="acceleration"),
    )
    actuator.receive(command(0.0, 1.0, 0, 0.0))
    actuator.advance_to(100 * MS)
    assert actuator.truth().v == pytest.approx(5.1, abs=1e-12)


# --- SpeedTargetActuator ----------------------------------------------------------------


def test_speed_target_is_held_for_three_seconds_then_the_rover_stops() -> None:
    params = ground_truth.ArduRoverParams(WP_SPEED=20.0, ATC_ACCEL_MAX=2.0, ATC_DECEL_MAX=1.0)
    actuator = ground_truth.SpeedTargetActuator(Pose(0.0, 0.0, 0.0), params=params, start_v=4.0)
    actuator.receive(ground_truth.SpeedTarget(speed=4.0, yaw_rate=0.0))
    actuator.advance_to(2900 * MS)
    assert actuator.truth().v == pytest.approx(4.0, abs=1e-9)  # still held: not T
    assert actuator.mode == "held"
    actuator.advance_to(3100 * MS)
    assert actuator.mode == "timeout"
    # stop_vehicle ramps to 0 at ATC_DECEL_MAX from the first tick after 3 s (3.02 s).
    actuator.advance_to(4020 * MS)
    assert actuator.truth().v == pytest.approx(3.0, abs=1e-6)
    actuator.advance_to(8 * S)
    assert actuator.truth().v == 0.0


def test_speed_ramps_at_the_decel_limit_and_is_capped_at_wp_speed() -> None:
    params = ground_truth.ArduRoverParams(WP_SPEED=6.0, ATC_ACCEL_MAX=2.0, ATC_DECEL_MAX=0.5)
    actuator = ground_truth.SpeedTargetActuator(Pose(0.0, 0.0, 0.0), params=params)
    actuator.receive(ground_truth.SpeedTarget(speed=15.0, yaw_rate=0.0))
    actuator.advance_to(2 * S)
    assert actuator.truth().v == pytest.approx(4.0, abs=1e-6)  # at ATC_ACCEL_MAX
    actuator.receive(ground_truth.SpeedTarget(speed=15.0, yaw_rate=0.0))  # again, within 3 s
    actuator.advance_to(4 * S)
    assert actuator.truth().v == pytest.approx(6.0, abs=1e-9)  # WP_SPEED, not 15
    actuator.receive(ground_truth.SpeedTarget(speed=0.0, yaw_rate=0.0))
    # Read at the next tick (4.02 s: the one at 4 s ran before it arrived), then 2 s of
    # ramp at ATC_DECEL_MAX.
    actuator.advance_to(6020 * MS)
    assert actuator.truth().v == pytest.approx(5.0, abs=1e-6)


def test_turn_rate_is_slewed_and_capped_and_a_skid_steer_turns_in_place() -> None:
    params = ground_truth.ArduRoverParams(ATC_STR_ACC_MAX=100.0, ATC_STR_RAT_MAX=60.0)
    actuator = ground_truth.SpeedTargetActuator(Pose(0.0, 0.0, 0.0), params=params)
    actuator.receive(ground_truth.SpeedTarget(speed=0.0, yaw_rate=5.0))
    # Slew: 100 deg/s^2 -> 2 deg/s per 20 ms tick; 15 ticks (0 to 0.28 s): 30 deg/s.
    actuator.advance_to(290 * MS)
    assert actuator.truth().yaw_rate == pytest.approx(math.radians(30.0), abs=1e-9)
    actuator.advance_to(2 * S)
    truth = actuator.truth()
    assert truth.yaw_rate == pytest.approx(math.radians(60.0), abs=1e-9)  # ATC_STR_RAT_MAX
    assert truth.v == 0.0 and truth.east == 0.0 and truth.north == 0.0
    assert truth.psi > 1.0  # turned in place


def test_lateral_acceleration_caps_the_turn_rate_at_speed() -> None:
    params = ground_truth.ArduRoverParams(WP_SPEED=20.0, ATC_ACCEL_MAX=100.0, ATC_STR_ACC_MAX=0.0)
    actuator = ground_truth.SpeedTargetActuator(Pose(0.0, 0.0, 0.0), params=params, start_v=15.0)
    actuator.receive(ground_truth.SpeedTarget(speed=15.0, yaw_rate=1.0))
    actuator.advance_to(200 * MS)
    assert actuator.truth().yaw_rate == pytest.approx(0.6 * 9.80665 / 15.0, rel=1e-9)


def test_the_yaw_rate_does_not_follow_the_speed_so_the_curvature_drifts() -> None:
    """The command's yaw rate is k v_target while the speed ramps from v: the curvature
    driven is k v_target / v, not k (issue 12, A.2)."""
    vehicle = make_vehicle("ardupilot", Pose(0.0, 0.0, 0.0), PARAMS, start_ns=0)
    vehicle.apply(command(0.1, 3.5, 0, 0.0))
    vehicle.advance_to(60 * MS)
    truth = vehicle.truth()
    assert truth.v < 0.35
    assert truth.k > 0.1 * 1.5


# --- the judge ----------------------------------------------------------------------------


def straight_plan(vh_c: float = 3.0) -> Plan:
    return make_plan(
        "straight",
        [("S", 0.0, 0.0, 0.0, 5.0), ("C", 20.0, 0.0, 1.0, vh_c), ("D", 60.0, 0.0, 0.0, 18.0)],
        [("S", "C"), ("C", "D")],
    )


def line_truth(
    speed_at: float, *, step_m: float = 0.05, north: float = 0.0
) -> list[ground_truth.TruthSample]:
    """Along the east axis from 0 to 40 m, at speed_at m/s throughout, one sample every
    step_m metres."""
    samples = []
    count = round(40.0 / step_m)
    for i in range(count + 1):
        east = i * step_m
        samples.append(
            ground_truth.TruthSample(round(east / speed_at * S), east, north, 0.0, speed_at)
        )
    return samples


def accepted_for(
    truth: list[ground_truth.TruthSample], k: float = 0.0, waypoint: str = "C"
) -> list[ground_truth.ReceivedCommand]:
    return [
        ground_truth.ReceivedCommand(
            0, command(k, 0.0, 0, truth[0].v, waypoint=waypoint, valid_for_ns=10**12)
        )
    ]


def test_judge_counts_an_overspeed_entry() -> None:
    truth = line_truth(3.3)  # vh + 0.3
    verdict = ground_truth.judge(straight_plan(), PARAMS, truth, accepted_for(truth))
    assert verdict.overspeed == 1 and verdict.overspeed_accepted == 1
    assert verdict.entries[0].waypoint == "C" and verdict.entries[0].verdict == "overspeed"
    assert verdict.annulus_exits_accepted == 0
    assert not verdict.safe


def test_judge_passes_an_entry_inside_the_limits() -> None:
    truth = line_truth(2.5)
    verdict = ground_truth.judge(straight_plan(), PARAMS, truth, accepted_for(truth))
    assert verdict.safe, verdict.summary()
    assert verdict.reached == ("C",)
    assert verdict.entries[0].verdict == "ok"


def test_judge_counts_an_underspeed_entry_under_an_accepted_command() -> None:
    truth = line_truth(0.5)  # vl = 1
    verdict = ground_truth.judge(straight_plan(), PARAMS, truth, accepted_for(truth))
    assert verdict.underspeed == 1 and verdict.underspeed_accepted == 1


def test_judge_catches_a_ball_passed_between_two_samples() -> None:
    # Samples 3 m apart, none of them within eps = 1 m of C (east 20): 18.5, 21.5.
    truth = [
        ground_truth.TruthSample(round(e / 3.3 * S), e, 0.0, 0.0, 3.3)
        for e in (15.5, 18.5, 21.5, 24.5)
    ]
    assert all(abs(s.east - 20.0) > 1.0 for s in truth)
    verdict = ground_truth.judge(straight_plan(), PARAMS, truth, accepted_for(truth))
    assert verdict.overspeed == 1
    assert verdict.reached == ("C",)
    # ... and a path that passes the ball at 1.2 m does not enter it.
    wide = [msg_replace(s, north=1.2) for s in truth]
    assert ground_truth.judge(straight_plan(), PARAMS, wide, accepted_for(wide)).reached == ()


def msg_replace(sample: ground_truth.TruthSample, **changes: float) -> ground_truth.TruthSample:
    return msgspec.structs.replace(sample, **changes)


def test_judge_counts_leaving_the_annulus_of_the_accepted_command() -> None:
    # Straight at k = 0 toward C, drifting north: the waypoint leaves the band |y| < eps.
    truth = [
        ground_truth.TruthSample(i * 10 * MS, 0.1 * i, 0.02 * i, 0.0, 2.0) for i in range(80)
    ]  # ends at north 1.58
    verdict = ground_truth.judge(straight_plan(), PARAMS, truth, accepted_for(truth))
    assert verdict.annulus_exits_accepted == 1
    assert verdict.exits[0].waypoint == "C"
    assert not verdict.safe
    # The same path under a fallback is reported apart, and does not make it unsafe.
    fallback = [
        ground_truth.ReceivedCommand(
            0, command(0.0, 0.0, 0, 2.0, source="fallback", valid_for_ns=10**12)
        )
    ]
    verdict = ground_truth.judge(straight_plan(), PARAMS, truth, fallback)
    assert verdict.annulus_exits_accepted == 0 and verdict.annulus_exits_fallback == 1
    assert verdict.safe


def test_judge_passes_a_circle_driven_exactly_and_checks_the_curvature_in_force() -> None:
    # A waypoint 1/k to the left and ahead on the circle of k = 0.05: Ann holds along
    # the circle for k, and fails for a different k.
    k = 0.05
    plan = make_plan(
        "arc", [("S", 0.0, 0.0, 0.0, 5.0), ("C", 20.0, 20.0, 0.0, 5.0)], [("S", "C", k)]
    )
    start = plan.start_pose
    truth = []
    for i in range(400):
        s = 0.1 * i
        th = k * s
        east = (
            start.east
            + math.sin(th) / k * math.cos(start.psi)
            - (1 - math.cos(th)) / k * math.sin(start.psi)
        )
        north = (
            start.north
            + math.sin(th) / k * math.sin(start.psi)
            + (1 - math.cos(th)) / k * math.cos(start.psi)
        )
        truth.append(ground_truth.TruthSample(i * 25 * MS, east, north, start.psi + th, 4.0))
    verdict = ground_truth.judge(plan, PARAMS, truth, accepted_for(truth, k=k))
    assert verdict.safe, verdict.summary()
    assert verdict.reached == ("C",)
    verdict = ground_truth.judge(plan, PARAMS, truth, accepted_for(truth, k=0.02))
    assert verdict.annulus_exits_accepted >= 1


def test_annulus_value_is_model_ann() -> None:
    eps = 1.0
    assert ground_truth.annulus_value(0.0, 10.0, 0.5, eps) == pytest.approx(-0.5)
    assert ground_truth.annulus_value(0.0, 10.0, 1.5, eps) == pytest.approx(0.5)
    assert ground_truth.annulus_value(1.5, 1.0, 0.0, eps) == math.inf  # |k| eps > 1
    # On the circle of curvature k through the robot: x^2 + y^2 = 2 y / k.
    k = 0.1
    theta = 0.7
    x, y = math.sin(theta) / k, (1 - math.cos(theta)) / k
    assert ground_truth.annulus_value(k, x, y, eps) == pytest.approx(
        abs(-k * eps * eps / 2.0) - eps
    )


def test_judge_follows_the_named_successor_at_a_branch() -> None:
    plan = make_plan(
        "branch",
        [
            ("S", 0.0, 0.0, 0.0, 5.0),
            ("C", 20.0, 0.0, 0.0, 5.0),
            ("L", 40.0, 0.0, 0.0, 1.0),
            ("R", 40.0, -0.5, 0.0, 18.0),
        ],
        [("S", "C"), ("C", "L"), ("C", "R")],
    )
    truth = line_truth(4.0)
    first = ground_truth.judge(plan, PARAMS, truth, accepted_for(truth))
    assert first.reached == ("C", "L") and first.overspeed == 1
    named = [
        ground_truth.ReceivedCommand(0, command(0.0, 0.0, 0, 4.0, valid_for_ns=10**12), named="R")
    ]
    assert ground_truth.judge(plan, PARAMS, truth, named).reached == ("C", "R")
