"""The simulator: vehicles, controllers, the in-process runner and the study."""

from __future__ import annotations

import math

import pytest
from commands import make_command
from roverguard.gateway.plan import load_plan, pose_along
from roverguard.monitor.checks import check_ctrl
from roverguard.monitor.frames import Pose
from roverguard.schemas.messages import Command
from roverguard.schemas.model import RelativeWaypoint
from roverguard.schemas.records import DecisionRecord
from roverguard.sim.controllers import (
    CURVATURE_SAFETY,
    annulus_band,
    distance_to_segment,
    make_controller,
    track_error,
)
from roverguard.sim.runner import MONO_ORIGIN_NS, PAPER_PARAMS, RunSettings, run_world
from roverguard.sim.study import render_csv, render_markdown, run_study
from roverguard.sim.vehicles import IdealDubins, KinematicBicycle
from roverguard.sim.worlds import world_path

PARAMS = PAPER_PARAMS
# Clover is 7.6 km a lap: the tests drive its first leaf and notch (6 of 24 segments).
CLOVER_PART = RunSettings(max_waypoints=6)


def settings_for(world: str) -> RunSettings:
    return CLOVER_PART if world == "clover" else RunSettings()


def command(k: float, a: float, decided_ns: int, valid_for_ns: int = 100_000_000) -> Command:
    return make_command(
        vehicle="rover1", reason="accepted", waypoint="w", k=k, a=a, decided_ns=decided_ns,
        valid_until_ns=decided_ns + valid_for_ns, valid_until_wall_ns=decided_ns + valid_for_ns,
    )  # fmt: skip


# --- vehicles ------------------------------------------------------------------------


def test_ideal_dubins_follows_the_closed_form() -> None:
    vehicle = IdealDubins(Pose(0.0, 0.0, 0.0), PARAMS, start_ns=0)
    vehicle.apply(command(0.05, 2.0, 0, valid_for_ns=10**9))
    vehicle.advance_to(300_000_000)
    vehicle.advance_to(800_000_000)
    truth = vehicle.truth()
    t = 0.8
    expected = pose_along(Pose(0.0, 0.0, 0.0), 0.05, 2.0 * t * t / 2.0)
    assert truth.east == pytest.approx(expected.east, abs=1e-12)
    assert truth.north == pytest.approx(expected.north, abs=1e-12)
    assert truth.psi == pytest.approx(expected.psi, abs=1e-12)
    assert truth.v == pytest.approx(1.6, abs=1e-12)
    sample = vehicle.sense(1, 123)
    assert (sample.east, sample.north, sample.v) == (truth.east, truth.north, truth.v)
    assert sample.stamp_ns == 123


def test_expired_command_brakes_at_B_holding_steering() -> None:
    vehicle = IdealDubins(Pose(0.0, 0.0, 0.0), PARAMS, start_ns=0)
    vehicle.apply(command(0.0, 3.0, 0, valid_for_ns=10**9))
    vehicle.advance_to(10**9)  # 3 m/s
    vehicle.apply(command(0.1, 0.0, 10**9, valid_for_ns=10**8))
    vehicle.advance_to(10**9 + 10**8 + 10**9)  # 0.1 s coasting, then 1 s of braking
    truth = vehicle.truth()
    assert truth.actuation == "expired"
    assert truth.v == pytest.approx(3.0 - PARAMS.B * 1.0)
    assert truth.k == 0.1
    vehicle.advance_to(10 * 10**9)
    assert vehicle.truth().v == 0.0  # stops, never reverses


def test_bicycle_brakes_on_expiry_and_is_deterministic() -> None:
    def drive(seed: int) -> tuple[float, float, float, float]:
        bike = KinematicBicycle(Pose(0.0, 0.0, 0.0), PARAMS, seed=seed, start_ns=0)
        bike.apply(command(0.02, 3.0, 0, valid_for_ns=2 * 10**9))
        bike.advance_to(2 * 10**9)
        fast = bike.truth().v
        bike.advance_to(3 * 10**9)  # expired for 1 s
        truth = bike.truth()
        assert truth.actuation == "expired"
        assert truth.v < fast - 0.8 * PARAMS.B
        sample = bike.sense(1, 0)
        return truth.east, truth.north, sample.east, sample.v

    assert drive(7) == drive(7)
    assert drive(7) != drive(8)


# --- controllers ---------------------------------------------------------------------


def test_annulus_band_is_what_the_monitor_admits() -> None:
    eps = PARAMS.eps
    for x, y in ((50.0, 3.0), (300.0, -20.0), (4.0, 0.5)):
        low, high = annulus_band(x, y, eps, 0.999)
        waypoint = RelativeWaypoint(x=x, y=y, vl=0.0, vh=10.0)
        for k in (low, (low + high) / 2.0, high):
            assert check_ctrl(PARAMS, 5.0, waypoint, k, 0.0).ok
        outside = annulus_band(x, y, eps, 1.001)
        assert outside is not None
        assert not check_ctrl(PARAMS, 5.0, waypoint, outside[1], 0.0).ok
    assert annulus_band(0.5, 0.2, eps, 0.5) is None  # inside the goal ball


def test_track_error_and_distance_on_lines_and_arcs() -> None:
    plan = load_plan(world_path("rect"))
    line = plan.segment("sw_out", "s_mid")  # east along north = 0
    assert track_error(line, 50.0, 0.4) == pytest.approx((0.4, 0.0))
    assert distance_to_segment(line, 50.0, -0.7) == pytest.approx(0.7)
    assert distance_to_segment(line, 130.0, 0.0) == pytest.approx(10.0)  # past its end
    arc = plan.segment("se_in", "se_out")  # left turn, centre (210, 30), radius 30
    left, heading = track_error(arc, 210.0 + 29.0 * math.cos(-0.5), 30.0 + 29.0 * math.sin(-0.5))
    assert left == pytest.approx(1.0)  # nearer the centre of a left turn: left of the path
    assert heading == pytest.approx(-0.5 + math.pi / 2.0)
    assert distance_to_segment(arc, 240.5, 30.0) == pytest.approx(0.5)


@pytest.mark.parametrize("name", ["BB", "PD1", "PD3", "liveness", "overspeed"])
def test_controllers_keep_curvature_within_isannulus(name: str) -> None:
    result = run_world(
        "turns",
        name,
        vehicle="bicycle",
        seed=3,
        settings=RunSettings(max_waypoints=4),
        keep_records=True,
    )
    proposals = [r.setpoint for r in result.records if r.setpoint is not None]
    assert proposals
    assert all(abs(p.k) * PARAMS.eps <= CURVATURE_SAFETY for p in proposals)


def test_unknown_controller_is_named() -> None:
    plan = load_plan(world_path("rect"))
    with pytest.raises(ValueError, match="unknown controller 'PD9'"):
        make_controller("PD9", plan, PARAMS)


# --- the runner, through the real engine -------------------------------------------------


@pytest.mark.parametrize("vehicle", ["ideal", "bicycle"])
@pytest.mark.parametrize("world", ["rect", "turns", "clover"])
def test_pd1_completes_every_world_safely(world: str, vehicle: str) -> None:
    result = run_world(world, "PD1", vehicle=vehicle, seed=1, settings=settings_for(world))
    assert result.completed, result.end_reason
    assert result.end_reason == ("waypoints" if world == "clover" else "lap")
    assert result.goal_violations == 0
    assert result.annulus_violations == 0
    assert result.safety_violations == 0
    # The paper's Table II: controller-monitor failures at most 3.6 % of cycles. (On the
    # bicycle, which is not the verified plant, plant-monitor failures issue fallbacks.)
    assert result.ctrl_failure_rate < (0.01 if vehicle == "ideal" else 0.036)
    if world != "clover":
        # On short segments PD1 also stays within eps of the plan's own path.
        assert result.path_excursions == 0, result.max_path_deviation_m


@pytest.mark.parametrize("world", ["rect", "turns", "clover"])
def test_liveness_on_the_ideal_plant_never_fails_the_plant_monitor(world: str) -> None:
    result = run_world(world, "liveness", vehicle="ideal", seed=0, settings=settings_for(world))
    assert result.completed
    assert result.plant_checks > 1000
    assert result.plant_failures == 0
    assert result.ctrl_failures == 0
    assert result.safety_violations == 0


@pytest.mark.parametrize("vehicle", ["ideal", "bicycle"])
def test_overspeed_triggers_the_fallback_and_stays_safe(vehicle: str) -> None:
    result = run_world("rect", "overspeed", vehicle=vehicle, seed=2)
    assert result.ctrl_failures > 100
    assert result.fallbacks >= result.ctrl_failures
    assert result.fallback_time_s > 10.0
    assert result.safety_violations == 0
    assert result.completed


def test_random_controller_is_contained() -> None:
    result = run_world(
        "rect", "random", vehicle="ideal", seed=5, settings=RunSettings(max_sim_time_s=30.0)
    )
    assert result.ctrl_failure_rate > 0.5
    assert result.safety_violations == 0


def test_same_seed_same_run_and_records_reach_the_hook() -> None:
    seen: list[DecisionRecord] = []
    first = run_world("rect", "PD2", vehicle="bicycle", seed=11, on_decision=seen.append)
    second = run_world("rect", "PD2", vehicle="bicycle", seed=11)
    other = run_world("rect", "PD2", vehicle="bicycle", seed=12)
    assert first.trajectory == second.trajectory
    assert (first.plant_failures, first.sim_time_s, first.decisions) == (
        second.plant_failures,
        second.sim_time_s,
        second.decisions,
    )
    assert first.trajectory != other.trajectory
    assert len(seen) == first.decisions
    assert seen[0].decided_mono_ns == MONO_ORIGIN_NS


# --- the study ---------------------------------------------------------------------------


def test_study_rows_and_renderers() -> None:
    rows = run_study(["rect"], ["PD1", "liveness"], [1], "ideal", processes=1)
    assert [(r.world, r.controller, r.seed) for r in rows] == [
        ("rect", "PD1", 1),
        ("rect", "liveness", 1),
    ]
    assert all(r.completed and r.safety_violations == 0 for r in rows)
    table = render_markdown(rows)
    assert table.splitlines()[0].startswith("| World | Controller | Completed")
    assert "| rect | PD1 | 1/1 |" in table
    csv_text = render_csv(rows)
    assert csv_text.splitlines()[0].startswith("world,controller,vehicle,seed,completed")
    assert len(csv_text.splitlines()) == 3


def test_controller_started_mid_plan_joins_the_nearest_segment() -> None:
    """A restarted controller process must not crash away from the plan's start."""
    from roverguard.gateway.plan import load_plan
    from roverguard.schemas.messages import StateSample
    from roverguard.sim.controllers import make_controller
    from roverguard.sim.runner import PAPER_PARAMS
    from roverguard.sim.worlds import world_path

    plan = load_plan(world_path("rect"))
    controller = make_controller("PD1", plan, PAPER_PARAMS)
    sample = StateSample(
        vehicle="rover1", seq=1, stamp_ns=1, east=240.0, north=60.0, psi=1.5708, v=5.0
    )
    setpoint = controller.propose(sample, 1)
    assert setpoint.waypoint == "e_mid"
