"""Tests written to kill mutants of expr.py, admissible.py and the engine's rules
(bench/mutation/README.md). Each states its expected value independently: a string
written by hand, an interval computed by hand, the rule as the module docstring states it.
"""

from __future__ import annotations

from fractions import Fraction

import msgspec
import pytest
from plans import make_plan
from roverguard.monitor.admissible import Budget, BudgetExhausted, intersect, nearest_in
from roverguard.monitor.expr import (
    Clause,
    Monitor,
    Var,
    absolute,
    all_of,
    any_of,
    comparisons,
    maximum,
    monitor_comparisons,
    render,
    render_formula,
    sq,
    variables,
)
from roverguard.schemas.messages import Setpoint, StateSample
from test_execution_rules import MS, PARAMS, Rig, plan_scd

x, y = Var("x"), Var("y")


# -- monitor/expr.py: infix rendering ------------------------------------------------------
@pytest.mark.parametrize(
    ("term", "text"),
    [
        (-x, "-(x)"),
        (sq(x), "(x)^2"),
        (sq(x - y), "((x - y))^2"),
        (absolute(x - y), "|(x - y)|"),
        (maximum(absolute(x), y), "max(|x|, y)"),
        (x * 2 + y / 3, "((x * 2) + (y / 3))"),
        (-(sq(y)), "-((y)^2)"),
    ],
)
def test_render_writes_each_node_in_infix(term: object, text: str) -> None:
    assert render(term) == text  # type: ignore[arg-type]


def test_render_formula_joins_and_or() -> None:
    formula = any_of(all_of(x.le(1, "a"), y.lt(x, "b")), sq(x).ge(y, "c"))
    assert render_formula(formula) == "((x <= 1 and y < x) or y <= (x)^2)"


# -- monitor/admissible.py: intervals ------------------------------------------------------
@pytest.mark.parametrize(
    ("intervals", "a", "expected"),
    [
        ([(0.0, 1.0), (5.0, 6.0)], 4.5, (5.0, (5.0, 6.0))),  # the later interval is nearer
        ([(0.0, 1.0), (5.0, 6.0)], 1.5, (1.0, (0.0, 1.0))),
        ([(0.0, 1.0), (5.0, 6.0)], 5.5, (5.5, (5.0, 6.0))),  # inside: a itself
        ([(-3.0, -2.0), (-1.0, 0.0), (2.0, 3.0)], 1.25, (2.0, (2.0, 3.0))),
        ([], 1.0, None),
    ],
)
def test_nearest_in_is_the_nearest_value(
    intervals: list[tuple[float, float]], a: float, expected: object
) -> None:
    assert nearest_in(intervals, a) == expected


def test_nearest_in_of_a_non_finite_a_is_a_lower_end() -> None:
    assert nearest_in([(1.0, 2.0), (3.0, 4.0)], float("nan")) == (1.0, (1.0, 2.0))


@pytest.mark.parametrize(
    ("first", "second", "common"),
    [
        ([(0.0, 2.0), (4.0, 6.0)], [(1.0, 5.0)], ((1.0, 2.0), (4.0, 5.0))),
        ([(1.0, 5.0)], [(0.0, 2.0), (4.0, 6.0)], ((1.0, 2.0), (4.0, 5.0))),
        ([(0.0, 2.0)], [(2.0, 3.0)], ((2.0, 2.0),)),  # closed: a touching end is common
        ([(0.0, 1.0)], [(1.5, 3.0)], ()),
        ([(0.0, 1.0), (2.0, 3.0), (4.0, 5.0)], [(0.5, 4.5)], ((0.5, 1.0), (2.0, 3.0), (4.0, 4.5))),
    ],
)
def test_intersect_is_the_common_part(
    first: list[tuple[float, float]], second: list[tuple[float, float]], common: object
) -> None:
    assert intersect(first, second) == common


def test_comparisons_lists_every_comparison_left_to_right() -> None:
    first, second, third = x.le(1, "a"), y.lt(x, "b"), sq(x).ge(y, "c")
    formula = any_of(all_of(first, second), third)
    assert [c.name for c in comparisons(formula)] == ["a", "b", "c"]
    assert comparisons(formula)[0] is first
    monitor = Monitor(
        name="m",
        inputs=("x", "y"),
        clauses=(Clause("one", formula, ""), Clause("two", x.gt(y, "d"), "")),
    )
    assert [c.name for c in monitor_comparisons(monitor)] == ["a", "b", "c", "d"]


def test_variables_of_a_term() -> None:
    assert variables(maximum(absolute(x - 2), sq(y) / 3)) == {"x", "y"}
    assert variables(sq(x) * 4) == {"x"}


@pytest.mark.parametrize("evaluations", [0, 1, 3])
def test_a_budget_allows_exactly_its_evaluations(evaluations: int) -> None:
    budget = Budget(evaluations)
    for _ in range(evaluations):
        budget.spend()
    with pytest.raises(BudgetExhausted):
        budget.spend()


# -- gateway/engine.py: screening and passing through the goal ball ------------------------
def _sample(rig: Rig, east: float, north: float, v: float, vehicle: str = "r1") -> StateSample:
    rig.seq += 1
    return StateSample(
        vehicle=vehicle, seq=rig.seq, stamp_ns=rig.wall, east=east, north=north, psi=0.0, v=v
    )


def test_a_state_of_any_other_vehicle_is_refused() -> None:
    """Rule: a sample of another vehicle is never used, whatever its name sorts as."""
    for other in ("r0", "r2", "R1", ""):
        rig = Rig()
        out = rig.engine.on_state(_sample(rig, 0.0, 0.0, 1.0, vehicle=other), rig.now())
        assert out.record.rejected == "vehicle", other
        # not taken as the rover's state: a setpoint then still has none to be checked on
        assert rig.setpoint("C").record.reasons[0] == "no-state", other


def test_a_setpoint_naming_a_waypoint_off_the_plan_is_refused_whatever_its_name() -> None:
    """Z -> M -> Y -> A: at M (successor Y) a setpoint naming A, which sorts below M,
    is out of plan, as one naming Z, which sorts above it."""
    plan = make_plan(
        "names",
        [
            ("Z", 0.0, 0.0, 0.0, 18.0),
            ("M", 60.0, 0.0, 0.0, 18.0),
            ("Y", 120.0, 0.0, 0.0, 18.0),
            ("A", 180.0, 0.0, 0.0, 18.0),
        ],
        [("Z", "M"), ("M", "Y"), ("Y", "A")],
    )
    for name, reason in (("A", "out-of-plan"), ("Z", "out-of-plan")):
        rig = Rig(plan)
        rig.state(0.0, 2.0)  # in Z's ball: M is current
        assert rig.engine.current_waypoint == "M"
        assert rig.setpoint(name).record.reasons[0] == reason, name
    rig = Rig(plan)
    rig.state(0.0, 2.0)
    assert "out-of-plan" not in rig.setpoint("Y").record.reasons  # the successor is in plan


@pytest.mark.parametrize(("offset", "advances"), [(0.0, True), (1.2, False)])
def test_a_ball_crossed_diagonally_between_two_samples_advances_the_plan(
    offset: float, advances: bool
) -> None:
    """At 60 m/s the rover drives 3.3 m in 55 ms: from (58.9, -1.1) to (61.1, 1.1) its
    straight path (k = 0 in force) passes through C = (60, 0), with neither sample in
    C's ball (1.56 m away). The chord's closest point to C is found by projecting on the
    chord, |e|^2 = ex^2 + ey^2; the same chord shifted 1.2 m north-west (perpendicular
    to it) passes 1.2 m from C: no visit."""
    shift_e, shift_n = -offset / 2**0.5, offset / 2**0.5
    rig = Rig(plan_scd(vh_c=65.0))
    rig.engine.on_state(_sample(rig, 57.0 + shift_e, -3.0 + shift_n, 60.0), rig.now())
    assert rig.setpoint("C", k=0.0, a=0.0).command is not None  # k = 0 in force
    rig.advance(47.5)
    before = rig.engine.on_state(_sample(rig, 58.9 + shift_e, -1.1 + shift_n, 60.0), rig.now())
    assert before.record.advanced_to is None
    rig.advance(55)
    after = rig.engine.on_state(_sample(rig, 61.1 + shift_e, 1.1 + shift_n, 60.0), rig.now())
    assert (after.record.advanced_to == "D") is advances


def test_without_a_decision_in_force_a_crossing_is_not_certain() -> None:
    """With no decision in force the path may curve at up to 1/eps (curvature_bound),
    and a curve of length L strays up to L^2 / (2 eps) from its chord: at 40 m/s over
    55 ms (L = 2.2 m, 2.4 m of doubt > eps) the straight chord through C proves nothing,
    so the plan does not advance (with the time in seconds mis-scaled, L = 0.93 m, it
    did)."""
    rig = Rig(plan_scd(vh_c=45.0))
    rig.engine.on_state(_sample(rig, 57.0, 0.0, 40.0), rig.now())
    rig.advance(47.5)
    before = rig.engine.on_state(_sample(rig, 58.9, 0.0, 40.0), rig.now())
    assert before.record.advanced_to is None
    rig.advance(55)
    after = rig.engine.on_state(_sample(rig, 61.1, 0.0, 40.0), rig.now())
    assert after.record.advanced_to is None
    assert rig.engine.current_waypoint == "C"


@pytest.mark.parametrize(
    ("v", "stamp_err_ns", "advances"),
    [(40.0, 0, True), (40.0, 100_000, True), (45.0, 0, False)],
)
def test_a_crossing_on_a_curve_leaves_a_margin_of_kappa_l_squared_over_2(
    v: float, stamp_err_ns: int, advances: bool
) -> None:
    """_passed_through's rule (its docstring) on exact numbers: with curvature kappa in
    force the path may stray kappa L^2 / 2 from the chord, L = v dt + A dt^2 / 2 and dt
    the time between the stamps plus both stamp errors. The chord from (59.25, -0.75) to
    (60.75, 0.75) runs through C = (60, 0); both ends are 1.06 m from C, outside its
    ball. k = 1/3 in force (accepted at 10 m/s: the arc from (57, -3) through C), then
    the rover is sensed at 40 m/s (the plant monitor's fallback, if any, counts in kappa
    too): at 40 m/s over 55 ms
    (+0.2 ms of stamp error) the margin 1 - L^2 / 6 is about 0.19 m >= 0: it passed;
    at 45 m/s L = 2.48 m and the margin is negative: not certain."""
    rig = Rig(plan_scd(vh_c=65.0))
    rig.engine.on_state(_sample(rig, 57.0, -3.0, 10.0), rig.now())
    out = rig.setpoint("C", k=1.0 / 3.0, a=0.0)
    assert out.command is not None and out.command.reason == "accepted"
    commanded = [out.command.k]
    rig.advance(47.5)
    before = _sample(rig, 59.25, -0.75, v)
    before = msgspec.structs.replace(before, stamp_err_ns=stamp_err_ns)
    seen = rig.engine.on_state(before, rig.now())
    assert seen.record.advanced_to is None
    if seen.decision is not None:  # the plant monitor's fallback (the speed jumped)
        assert seen.decision.command is not None
        commanded.append(seen.decision.command.k)
    kappa = Fraction(max(abs(k) for k in commanded))  # the largest in force since
    assert kappa > 0
    rig.advance(55)
    after = msgspec.structs.replace(_sample(rig, 60.75, 0.75, v), stamp_err_ns=stamp_err_ns)
    # the docstring's rule, in exact arithmetic (the chord passes through C: d = 0)
    dt = Fraction(after.stamp_ns - before.stamp_ns + 2 * stamp_err_ns, 10**9)
    length = Fraction(v) * dt + Fraction(PARAMS.A) * dt * dt / 2
    margin = Fraction(PARAMS.eps) - kappa * length * length / 2
    assert (margin >= 0) is advances, (float(kappa), float(length), float(margin))
    result = rig.engine.on_state(after, rig.now())
    assert (result.record.advanced_to == "D") is advances


def test_a_setpoint_of_any_other_vehicle_is_refused() -> None:
    for other in ("r0", "r2", ""):
        rig = Rig()
        rig.state(0.0, 1.0)
        rig.seq += 1
        setpoint = Setpoint(
            vehicle=other, seq=rig.seq, stamp_ns=rig.wall - MS, waypoint="C", k=0.0, a=0.0
        )
        out = rig.engine.on_setpoint(setpoint, rig.now())
        assert out.record.reasons[0] == "vehicle", other


@pytest.mark.parametrize(("policy", "accepted"), [("widen", False), ("count", True)])
def test_after_a_plant_failure_the_prediction_is_withheld(policy: str, accepted: bool) -> None:
    """A sample the plant monitor rejects (1.05 m beside C's line with k = 0 in force:
    Ann fails) departed from the model, so unless the policy only counts failures the
    next decision is not checked on boxes predicted along the decisions in force, which
    assume that model. 1.4 m before C (vh 3) at 2.95 m/s, 20 ms later, a setpoint steering
    onto the arc through C: the box aged at A for 20 ms reaches 3.02 m/s and fails
    Go.upper; the prediction (a = 0 in force) keeps 2.95 and passes. So "widen" (whose
    name sorts above "count", as "fallback" does) rejects and "count" accepts."""
    rig = Rig(on_plant_failure=policy)
    rig.bootstrap(58.6, 2.95)
    rig.advance(5)
    seen = rig.engine.on_state(_sample(rig, 58.63, -1.05, 2.95), rig.now())
    assert seen.record.plant is not None and seen.record.plant.failed == ("Ann",)
    rig.advance(20)
    x, y = 60.0 - 58.63 - 2.95 * 0.02, 1.05
    out = rig.setpoint(rig.engine.current_waypoint, k=2 * y / (x * x + y * y))
    assert (out.record.outcome == "accepted") is accepted, out.record.reasons
    assert out.record.relative is not None
    assert (out.record.relative.rule == "predicted") is accepted


def test_a_stale_state_brake_starts_from_the_predicted_lowest_speed() -> None:
    """Engine._speed_bounds: a brake on a stale state starts its profile from the lowest
    speed the prediction allows and bounds it by the highest (predicted v + dv), never
    less (mutant: v / dv, which with a wide speed box put the brake's start far below
    every speed the rover may have). Sensed 5 m/s +- 2 under a decision of a = 0, then
    the state goes stale: the rover is between 3 m/s and 7 m/s, less what the model's
    deviation allowance takes over the age."""
    from test_execution_rules import Rig, plan_scd

    rig = Rig(plan_scd(vh_c=45.0))
    rig.state(10.0, 5.0, v_err=2.0)
    assert rig.setpoint("C", k=0.0, a=0.0).command is not None
    rig.advance(20)
    rig.state(10.1, 5.0, v_err=2.0)  # measured under the decision in force
    assert rig.setpoint("C", k=0.0, a=0.0).record.outcome == "accepted"
    rig.advance(60)  # the state is older than max_state_age_s (0.05 s)
    outcome = rig.setpoint("C", k=0.0, a=0.0)
    command = outcome.command
    assert command.reason == "brake-stale", outcome.record.reasons
    lowest_true = 5.0 - 2.0 - 1.0 * 0.1  # sensed minus error minus 0.1 s of deviation
    assert lowest_true <= command.v_basis <= 5.0 - 2.0
