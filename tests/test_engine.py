"""The decision engine's rules, driven directly with a fake clock (no sockets)."""

from __future__ import annotations

import math

import pytest
from roverguard.gateway.engine import Clock, Engine
from roverguard.monitor.admissible import intersect, nearest_in
from roverguard.monitor.checks import check_ctrl, check_ctrl_box
from roverguard.monitor.model import steering_curvature
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.schemas.model import ModelParams, RelativeWaypoint
from test_plan import branching_plan  # the plan with a branch and cycles

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MS = 1_000_000
WALL0 = 1_800_000_000 * 10**9


class Rig:
    """An engine with a fake clock, and helpers to feed it."""

    def __init__(self, **config: object) -> None:
        # One fake clock stamps everything: a shared clock's skew bound (1 ms) and a
        # short actuation bound, unless a test sets its own.
        config = {"max_clock_skew_s": 0.001, "actuation_bound_s": 0.001, **config}
        self.config = EngineConfig(vehicle="r1", params=PARAMS, **config)  # type: ignore[arg-type]
        self.plan = branching_plan()
        self.engine = Engine(self.config, self.plan)
        self.mono = 5_000 * MS
        self.wall = WALL0
        self.seq = 0

    def now(self) -> Clock:
        return Clock(self.mono, self.wall)

    def engine_age_s(self) -> float:
        """The age of the engine's newest state now (as the engine computes it)."""
        sensed = self.engine._sensed
        assert sensed is not None
        # Measured before its receipt, at its stamp up to the skew bound (and the
        # stamp's own error); then the actuation bound (engine rule 7).
        skew_ns = round(self.config.max_clock_skew_s * 1e9) + sensed.sample.stamp_err_ns
        age_ns = max(
            self.mono - sensed.received.mono_ns, self.wall - sensed.sample.stamp_ns + skew_ns, 0
        )
        return (age_ns + round(self.config.actuation_bound_s * 1e9)) / 1e9

    def advance(self, ms: float) -> None:
        self.mono += round(ms * MS)
        self.wall += round(ms * MS)

    def state(self, east: float, north: float, psi: float = 0.0, v: float = 2.0, **kw: object):  # type: ignore[no-untyped-def]
        self.seq += 1
        sample = StateSample(
            vehicle="r1",
            seq=self.seq,
            stamp_ns=self.wall + self.seq,  # distinct stamps at one fake instant
            east=east,
            north=north,
            psi=psi,
            v=v,
            **kw,  # type: ignore[arg-type]
        )
        return self.engine.on_state(sample, self.now())

    def setpoint(
        self,
        k: float = 0.0,
        a: float = 0.5,
        waypoint: str | None = None,
        stamp_offset_ms: float = 0,
        vehicle: str = "r1",
    ):  # type: ignore[no-untyped-def]
        self.seq += 1
        sp = Setpoint(
            vehicle=vehicle,
            seq=self.seq,
            # + seq ns: successive setpoints at one fake instant stay in order.
            stamp_ns=self.wall + round(stamp_offset_ms * MS) + self.seq,
            waypoint=waypoint or self.engine.current_waypoint,
            k=k,
            a=a,
        )
        return self.engine.on_setpoint(sp, self.now())


def test_fresh_setpoint_is_forwarded_unchanged() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    out = rig.setpoint(k=0.0, a=0.5)
    assert out.record.outcome == "accepted"
    assert out.command is not None and out.command.source == "accepted"
    assert (out.command.k, out.command.a) == (0.0, 0.5)
    assert out.command.valid_until_ns == rig.mono + 100 * MS
    assert out.command.v_target == pytest.approx(2.05)
    assert out.command.setpoint_seq == rig.seq  # the actuator side can match it
    assert out.record.verdict is not None and out.record.verdict.ok


@pytest.mark.parametrize(
    ("offset_ms", "reason"), [(-51, "stale"), (-49, None), (21, "future"), (19, None)]
)
def test_setpoint_age_and_skew(offset_ms: float, reason: str | None) -> None:
    rig = Rig(max_clock_skew_s=0.02)
    rig.state(0.0, 0.0, v=0.0)  # at rest: the aged box of the first decision stays small
    out = rig.setpoint(stamp_offset_ms=offset_ms)
    if reason is None:
        assert out.record.outcome == "accepted"
    else:
        assert out.record.outcome == "rejected" and out.record.reasons[0] == reason
        assert out.command is not None and out.command.source == "fallback"


def test_stale_state_and_no_state() -> None:
    rig = Rig()
    out = rig.setpoint()
    assert out.record.reasons == ("no-state", "brake-blind")
    assert out.command is not None and out.command.a == -PARAMS.B
    rig.state(0.0, 0.0, v=3.0)
    rig.advance(51)
    out = rig.setpoint()
    assert out.record.reasons == ("state-stale", "brake-stale")
    assert out.command is not None and out.command.a == -PARAMS.B


def test_wrong_vehicle_and_out_of_plan() -> None:
    rig = Rig()
    rig.state(0.0, 0.0)
    assert rig.setpoint(vehicle="r2").record.reasons[0] == "vehicle"
    assert rig.setpoint(waypoint="c").record.reasons[0] == "out-of-plan"
    assert rig.setpoint(waypoint="nonexistent").record.reasons[0] == "out-of-plan"


def test_monitor_rejection_brakes_and_steers_toward_the_waypoint() -> None:
    rig = Rig()
    rig.state(18.0, 0.5, v=4.9)  # waypoint b is 2 m ahead, 0.5 m to the right
    out = rig.setpoint(k=0.0, a=3.5)  # past vh = 5 this close to b: Go.upper fails
    assert out.record.outcome == "rejected" and out.record.reasons[0] == "monitor"
    assert out.record.verdict is not None and "Go.upper" in out.record.verdict.failed
    cmd = out.command
    assert cmd is not None and cmd.source == "fallback" and cmd.reason == "brake-steer"
    assert cmd.a == max(-PARAMS.B, -4.9 / PARAMS.T)
    x, y = 2.0, -0.5
    assert cmd.k == pytest.approx(2 * y / (x * x + y * y))


def test_fallback_holds_last_k_when_k_star_leaves_the_annulus() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=1.0)
    assert rig.setpoint(k=0.001, a=0.0).record.outcome == "accepted"
    # Now the waypoint is beside the robot: x <= 0 for b, so k* is not used.
    rig.advance(10)
    rig.state(20.0, 5.0, psi=math.pi / 2, v=1.0)
    out = rig.setpoint(k=0.0, a=0.0)
    assert out.command is not None and out.command.reason == "brake-hold"
    assert out.command.k == 0.001


def test_watchdog_fires_at_T_minus_guard() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    assert rig.setpoint().record.outcome == "accepted"
    decided = rig.mono
    rig.advance(30)
    rig.state(0.06, 0.0, v=2.0)
    rig.advance(59)  # 89 ms after the decision: not yet
    assert rig.engine.on_tick(rig.now()) is None
    rig.advance(1)  # 90 ms = T - guard
    out = rig.engine.on_tick(rig.now())
    assert out is not None and out.record.kind == "watchdog"
    assert out.command is not None and out.command.source == "fallback"
    assert out.command.decided_ns - decided == 90 * MS
    # The next watchdog fallback follows T - guard after this one.
    rig.advance(89)
    assert rig.engine.on_tick(rig.now()) is None
    rig.advance(1)
    assert rig.engine.on_tick(rig.now()) is not None


def test_plant_monitor_against_the_decision_in_force() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    rig.setpoint(k=0.0, a=0.5)
    rig.advance(50)
    ok = rig.state(0.1, 0.0, v=2.025)
    assert ok.record.plant is not None and ok.record.plant.ok
    rig.advance(60)  # 110 ms after the decision: t > T
    late = rig.state(0.2, 0.0, v=2.05)
    assert late.record.plant is not None and "PM.time" in late.record.plant.failed
    assert rig.engine.counters.plant_failures == 1


def test_plan_progress_and_branch_choice() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    assert rig.engine.current_waypoint == "b"
    # The controller names the right branch (a successor of b) before b is reached.
    rig.state(18.0, 0.0, v=2.0)
    k_arc = steering_curvature(30.0 - 18.0, -10.0)  # the exact arc to b~d#1 at (30, -10)
    out = rig.setpoint(k=k_arc, a=0.0, waypoint="b~d#1")
    assert out.record.outcome == "accepted", out.record.verdict
    reached = rig.state(19.5, 0.0, v=2.0)
    assert reached.advanced and rig.engine.current_waypoint == "b~d#1"
    assert rig.engine.counters.waypoints_reached == 1


def test_plan_progress_default_successor() -> None:
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    rig.setpoint()
    rig.state(19.2, 0.3, v=2.0)
    assert rig.engine.current_waypoint == "b~c#1"


def test_project_policy_returns_a_checked_acceleration() -> None:
    rig = Rig(fallback_policy="project")
    rig.state(18.0, 0.0, v=4.9)
    out = rig.setpoint(k=0.0, a=3.5)
    assert out.record.reasons == ("monitor", "projected")
    cmd = out.command
    assert cmd is not None and cmd.reason == "projected" and cmd.k == 0.0 and cmd.a < 3.5
    waypoint = RelativeWaypoint(x=2.0, y=0.0, vl=0.0, vh=5.0)
    assert check_ctrl(PARAMS, 4.9, waypoint, 0.0, cmd.a).ok
    assert out.record.fallback_verdict is not None and out.record.fallback_verdict.ok


def test_project_policy_brakes_when_feas_fails() -> None:
    rig = Rig(fallback_policy="project")
    rig.state(0.0, 0.0, v=2.0)
    out = rig.setpoint(k=0.5, a=0.0)  # |k| eps <= 1 but b is far off that circle
    assert out.record.reasons[0] == "monitor"
    assert out.command is not None and out.command.reason.startswith("brake")


def test_shutdown_stops_accepting() -> None:
    rig = Rig()
    rig.state(0.0, 0.0)
    out = rig.engine.on_shutdown(rig.now())
    assert out.record.kind == "shutdown" and out.command is not None
    assert out.command.source == "fallback"
    assert rig.setpoint().record.reasons[0] == "stopped"
    assert rig.engine.on_tick(Clock(rig.mono + 10**9, rig.wall)) is None


def test_out_of_order_and_future_states_are_not_used() -> None:
    rig = Rig()
    rig.state(0.0, 0.0)
    rig.advance(10)
    sample = StateSample(
        vehicle="r1", seq=99, stamp_ns=rig.wall - 20 * MS, east=5.0, north=0.0, psi=0.0, v=1.0
    )
    out = rig.engine.on_state(sample, rig.now())
    assert out.record.rejected == "out-of-order"
    future = StateSample(
        vehicle="r1", seq=100, stamp_ns=rig.wall + 50 * MS, east=5.0, north=0.0, psi=0.0, v=1.0
    )
    assert rig.engine.on_state(future, rig.now()).record.rejected == "future"


def test_sensing_error_box_makes_acceptance_stricter() -> None:
    rig = Rig()
    # Right at the limit: v = vh - a T would pass exactly; with speed error it must not.
    rig.state(18.8, 0.0, v=4.95)
    assert rig.setpoint(k=0.0, a=0.4).record.outcome == "accepted"
    rig.advance(5)
    rig.state(18.8, 0.0, v=4.95, v_err=0.1)
    out = rig.setpoint(k=0.0, a=0.4)
    assert out.record.outcome == "rejected" and out.record.reasons[0] == "monitor"


def test_malformed_payload_fails_closed() -> None:
    rig = Rig()
    rig.state(0.0, 0.0)
    out = rig.engine.on_malformed("Expected `float`, got `str` - at `$.k`", rig.now())
    assert out.record.kind == "malformed" and out.record.outcome == "rejected"
    assert out.command is not None and out.command.source == "fallback"
    assert rig.engine.counters.malformed == 1


def test_every_setpoint_gets_exactly_one_decision_with_increasing_seq() -> None:
    rig = Rig()
    seqs = []
    for i in range(50):
        rig.advance(20)
        rig.state(0.04 * i, 0.0, v=2.0)
        seqs.append(rig.setpoint(a=(3.5 if i % 7 == 0 else 0.0)).record.seq)
    assert seqs == list(range(1, 51))
    status = rig.engine.status()
    assert status.decisions == 50 and status.accepted + status.fallbacks == 50


def test_duplicates_replays_and_reordered_setpoints_are_rejected() -> None:
    rig = Rig()
    rig.state(0.0, 0.0)
    first = Setpoint(vehicle="r1", seq=1, stamp_ns=rig.wall, waypoint="b", k=0.0, a=0.1)
    assert rig.engine.on_setpoint(first, rig.now()).record.outcome == "accepted"
    assert rig.engine.on_setpoint(first, rig.now()).record.reasons[0] == "out-of-order"
    rig.advance(5)
    older = Setpoint(vehicle="r1", seq=2, stamp_ns=rig.wall - 10 * MS, waypoint="b", k=0.0, a=0.1)
    assert rig.engine.on_setpoint(older, rig.now()).record.reasons[0] == "out-of-order"
    newer = Setpoint(vehicle="r1", seq=3, stamp_ns=rig.wall, waypoint="b", k=0.0, a=0.1)
    assert rig.engine.on_setpoint(newer, rig.now()).record.outcome == "accepted"


def test_repeated_or_old_state_does_not_look_fresh() -> None:
    """A sensor repeating its last sample (same stamp), or a backlog of old samples,
    must not keep the state fresh: decisions then fall back (fault-suite finding)."""
    rig = Rig()
    sample = StateSample(
        vehicle="r1", seq=1, stamp_ns=rig.wall, east=0.0, north=0.0, psi=0.0, v=2.0
    )
    rig.engine.on_state(sample, rig.now())
    for _ in range(10):
        rig.advance(20)
        assert rig.engine.on_state(sample, rig.now()).record.rejected == "repeat"
    assert rig.setpoint().record.reasons[0] == "state-stale"
    # Received just now, but measured 200 ms ago (a drained backlog): stale as well.
    old = StateSample(
        vehicle="r1", seq=2, stamp_ns=rig.wall - 200 * MS + 1, east=0.0, north=0.0, psi=0.0, v=2.0
    )
    rig.engine.on_state(old, rig.now())
    assert rig.setpoint().record.reasons[0] == "state-stale"


def test_plant_monitor_point_clauses_are_decided_exactly_on_boxes() -> None:
    """PM.brake reads only v, a, t and T: with those exact it is decided exactly even
    though x and y are boxes (no false plant failures at standstill)."""
    from roverguard.monitor.checks import check_plant_box

    boxes = {"x": (84.8, 84.80000001), "y": (-1e-9, 1e-9), "v": (0.0, 0.0), "k": (0.0, 0.0),
             "a": (0.0, 0.0), "vl": (0.0, 0.0), "vh": (18.0, 18.0), "t": (0.015, 0.015)}  # fmt: skip
    assert check_plant_box(PARAMS, boxes).ok


@pytest.mark.parametrize(
    "case", ["other vehicle", "stale", "out-of-order", "out-of-plan", "after shutdown"]
)
def test_project_policy_never_projects_a_screened_out_setpoint(case: str) -> None:
    """Only a setpoint that passed the screening rules and failed the monitor may be
    projected; any other is answered by braking (found in review: a replayed setpoint's
    a was commanded, and after shutdown the engine kept sending accelerations)."""
    rig = Rig(fallback_policy="project")
    rig.state(0.0, 0.0, v=2.0)
    if case == "other vehicle":
        out = rig.setpoint(k=0.0, a=0.7, vehicle="r2")
    elif case == "stale":
        out = rig.setpoint(k=0.0, a=0.7, stamp_offset_ms=-500)
    elif case == "out-of-order":
        assert rig.setpoint(k=0.0, a=0.3, stamp_offset_ms=0.5).record.outcome == "accepted"
        rig.state(0.0, 0.0, v=2.0)
        out = rig.setpoint(k=0.0, a=0.9, stamp_offset_ms=-0.5)
    elif case == "out-of-plan":
        out = rig.setpoint(k=0.0, a=0.7, waypoint="c")
    else:
        rig.engine.on_shutdown(rig.now())
        out = rig.setpoint(k=0.0, a=0.7)
    assert out.record.outcome == "rejected"
    assert out.command is not None and out.command.source == "fallback"
    assert out.command.reason != "projected" and out.command.a < 0.0


def test_plan_advances_only_when_certainly_inside_the_goal_ball() -> None:
    """Within eps for every position the sensing error allows (found in review: the
    float test advanced at exact distances just beyond eps, and ignored pos_err)."""
    rig = Rig()
    assert rig.engine.current_waypoint == "b"  # at (20, 0); eps = 1
    assert rig.state(19.1, 0.0, pos_err=0.2).advanced is False  # 0.9 + 0.2 > 1
    assert rig.engine.current_waypoint == "b"
    # Rounded to nearest this is inside; exactly, 1.8e-17 m^2 outside.
    de, dn = -0.878031170352322, 0.4786034516065797
    assert de * de + dn * dn <= 1.0
    assert rig.state(20.0 + de, dn).advanced is False
    assert rig.state(19.1, 0.0).advanced is True  # 0.9 with exact sensing: inside


def test_project_policy_projects_on_the_whole_box_with_sensing_error_and_age() -> None:
    """With real sensing error and a state some ms old, project still finds an
    admissible a (it had braked whenever the box was more than a point), and that a
    passes the sound monitor on the very box the decision record holds."""
    rig = Rig(fallback_policy="project")
    rig.state(18.0, 0.0, v=4.9, pos_err=0.05, v_err=0.02)
    rig.advance(8.0)
    out = rig.setpoint(k=0.0, a=3.5)
    assert out.record.reasons == ("monitor", "projected")
    cmd, relative = out.command, out.record.relative
    assert cmd is not None and cmd.reason == "projected" and cmd.k == 0.0
    assert relative is not None and relative.age_s > 0.0 and relative.dxy > 0.05
    assert -PARAMS.B <= cmd.a < 3.5
    boxes = rig.engine._ctrl_boxes(relative, cmd.k, cmd.a)
    assert check_ctrl_box(PARAMS, boxes).ok
    # and it is the nearest such a to within a few percent of the admitted range: a bit
    # more is rejected on the box
    more = rig.engine._ctrl_boxes(relative, cmd.k, cmd.a + 0.05 * (PARAMS.A + PARAMS.B))
    assert not check_ctrl_box(PARAMS, more).ok


def test_intersect_and_nearest_in() -> None:
    assert intersect([(-1.0, 0.0), (1.0, 2.0)], [(-0.5, 1.5)]) == ((-0.5, 0.0), (1.0, 1.5))
    assert intersect([(-1.0, 0.0)], [(0.5, 1.0)]) == ()
    assert intersect([(0.0, 1.0)], [(1.0, 2.0)]) == ((1.0, 1.0),)
    assert nearest_in([(-1.0, 0.0), (1.0, 2.0)], 0.8) == (1.0, (1.0, 2.0))
    assert nearest_in([(-1.0, 0.0), (1.0, 2.0)], 0.2) == (0.0, (-1.0, 0.0))
    assert nearest_in([(-1.0, 0.0)], -0.5) == (-0.5, (-1.0, 0.0))
    assert nearest_in([], 0.0) is None


def test_projection_search_is_bounded_and_brakes_when_spent(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The projection runs under the decision lock: its search makes at most
    PROJECTION_EVALUATIONS monitor evaluations (found in review: a controller could pick
    setpoints whose search took 260 evaluations, 22 ms), and a spent budget brakes."""
    import roverguard.monitor.admissible as admissible
    from roverguard.gateway.engine import PROJECTION_EVALUATIONS
    from roverguard.schemas.records import RelativeBox

    calls = [0]
    passes = admissible._passes

    def counted(*args: object) -> bool:
        calls[0] += 1
        return passes(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(admissible, "_passes", counted)
    engine = Rig(fallback_policy="project").engine
    # The reviewer's hill-climbed worst case (x, y, vl, vh, v, dxy, dv; k, a).
    relative = RelativeBox(x=30.5, y=-0.233, vl=1.138, vh=10.457, v=13.87, dxy=0.0505, dv=0.0257)
    setpoint = Setpoint(vehicle="r1", seq=1, stamp_ns=1, waypoint="b", k=-0.0005, a=2.9)
    assert engine._projected(relative, setpoint) is None  # the budget ran out: brake
    assert PROJECTION_EVALUATIONS <= calls[0] <= PROJECTION_EVALUATIONS + 1

    # An ordinary projection fits in the budget and still projects.
    calls[0] = 0
    rig = Rig(fallback_policy="project")
    rig.state(18.0, 0.0, v=4.9, pos_err=0.05, v_err=0.02)
    rig.advance(8.0)
    out = rig.setpoint(k=0.0, a=3.5)
    assert out.command is not None and out.command.reason == "projected"
    assert calls[0] <= PROJECTION_EVALUATIONS
