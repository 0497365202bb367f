"""A decision is checked at the current state (docs/model.md, "Controller monitor"), but the
sample it has is older: the box it is checked on is widened for the motion the plant
allows since the measurement (gateway/engine.py ``aged_box``), so re-using one sample
for several setpoints cannot accept what the current state rejects."""

from __future__ import annotations

import math

import hypothesis.strategies as st
import pytest
from hypothesis import given, settings
from roverguard.gateway.engine import aged_box, curvature_bound, state_age_ns
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import RelativeBox
from test_engine import PARAMS, Rig


def drive(x: float, y: float, v: float, k: float, a: float, t: float) -> tuple[float, float, float]:
    """docs/model.md, Plant, closed form (constant k and a; the robot stops at v = 0): the
    waypoint's new relative position and the new speed after ``t``."""
    if a < 0.0:
        t = min(t, v / -a)  # stopped: it stays
    s = v * t + a * t * t / 2.0
    th = k * s
    # The arc as s sin(th) / th rather than sin(th) / k: with a subnormal k the product
    # th rounds (k = 5e-324, s = 0.625 gave th = 5e-324 and sin(th) / k = 1.0 m for a
    # 0.625 m drive; a mutation run's shrinker found it), the ratio does not.
    if th == 0.0:
        px, py = s, 0.0
    else:
        px, py = s * (math.sin(th) / th), s * ((1.0 - math.cos(th)) / th)
    dx, dy = x - px, y - py
    c, si = math.cos(th), math.sin(th)
    return c * dx + si * dy, -si * dx + c * dy, v + a * t


@settings(max_examples=400, deadline=None)
@given(
    x=st.floats(-80.0, 80.0),
    y=st.floats(-80.0, 80.0),
    v=st.floats(0.0, 40.0),
    dv=st.floats(0.0, 0.5),
    age=st.floats(1e-4, 0.2),
    kappa=st.floats(0.0, 1.0),
    k_share=st.floats(-1.0, 1.0),
    a_share=st.floats(-1.0, 1.0),
    v_share=st.floats(-1.0, 1.0),
    t_share=st.floats(0.0, 1.0),
)
def test_aged_box_holds_every_motion_the_plant_allows(
    x: float,
    y: float,
    v: float,
    dv: float,
    age: float,
    kappa: float,
    k_share: float,
    a_share: float,
    v_share: float,
    t_share: float,
) -> None:
    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    box = aged_box(RelativeBox(x=x, y=y, vl=0.0, vh=10.0, v=v, dv=dv), params, age, kappa)
    v0 = max(0.0, v + v_share * dv)  # the true speed, within the sensing error
    a = a_share * (params.A if a_share > 0 else params.B)
    x1, y1, v1 = drive(x, y, v0, k_share * kappa, a, t_share * age)
    slack = 1e-9 * (1.0 + abs(x) + abs(y))  # the float closed form's own rounding
    assert abs(x1 - x) <= box.dxy + slack and abs(y1 - y) <= box.dxy + slack
    assert v - box.dv - 1e-12 <= v1 <= v + box.dv + 1e-12
    assert (box.age_s, box.kappa) == (age, kappa)


def test_a_fresh_sample_is_not_widened() -> None:
    box = RelativeBox(x=5.0, y=1.0, vl=0.0, vh=5.0, v=3.0, dxy=0.01)
    aged = aged_box(box, PARAMS, 0.0, 0.2)
    assert (aged.dxy, aged.dv, aged.age_s) == (0.01, 0.0, 0.0)


def test_state_age_is_the_longer_of_receipt_and_measurement() -> None:
    assert state_age_ns(100, 1_000, 90, 995) == 10  # received 10 ns ago, measured 5
    assert state_age_ns(100, 1_000, 98, 980) == 20  # a transport delay before receipt
    assert state_age_ns(100, 1_000, 100, 1_005) == 0  # a stamp ahead: not negative


def test_curvature_bound_covers_the_decision_in_force_then_and_since() -> None:
    history = [(10, 0.05), (20, 0.5), (30, 0.01), (40, 0.02)]
    assert curvature_bound(history, 35, 1.0) == 0.02  # in force at 35: 30's, then 40's
    assert curvature_bound(history, 30, 1.0) == 0.02  # decided at 30: in force from 30
    assert curvature_bound(history, 25, 1.0) == 0.5  # 20's was in force at 25
    assert curvature_bound(history, 15, 1.0) == 0.5
    assert curvature_bound(history, 5, 2.0) == 0.5  # before any decision: 1/eps
    assert curvature_bound(history, 5, 1.0) == 1.0
    assert curvature_bound([], 5, 4.0) == 0.25


def test_one_sample_does_not_accept_what_the_current_state_rejects() -> None:
    """One sample at 4.9 m/s, 2.362 m before a waypoint with vh = 5 (found in review):
    a = A is admissible at the sample, but not once the robot has driven on with it; the
    same sample must not make every later a = A look fine."""
    # (Almost) no skew or actuation slack: the first decision is checked on the sample.
    rig = Rig(max_clock_skew_s=1e-6, actuation_bound_s=0.0)  # plan a (0, 0) -> b (20, 0), vh(b) = 5
    rig.state(20.0 - 2.362, 0.0, v=4.9)
    outcomes = []
    for step_ms in (0, 10, 10, 10, 10, 9):
        rig.advance(step_ms)
        out = rig.setpoint(k=0.0, a=3.5)
        outcomes.append(out.record.outcome)
        relative = out.record.relative
        assert relative is not None and relative.age_s == rig.engine_age_s()
    assert outcomes[0] == "accepted"
    assert outcomes[1:] == ["rejected"] * 5


def test_the_box_follows_the_decision_in_force() -> None:
    """A decision on a sample 20 ms old is checked where the decision in force (k = 0,
    a = 0.5, accepted on the fresh sample) has taken the robot: 20 to 21 ms further
    on (the actuation bound is 1 ms), not on a box grown by everything the plant
    allows (monitor/predict.py)."""
    rig = Rig()
    rig.state(0.0, 0.0, v=2.0)
    assert rig.setpoint(k=0.0, a=0.5).record.outcome == "accepted"
    rig.advance(5)  # a fresh sample, measured with that decision in force
    rig.state(2.0 * 0.005 + 0.25 * 0.005**2, 0.0, v=2.0025)
    first = rig.setpoint(k=0.0, a=0.5)
    assert first.record.outcome == "accepted"
    fresh = first.record.relative
    assert fresh is not None
    rig.advance(20)
    sensed = rig.engine._sensed
    assert sensed is not None
    # The predicted box (the engine tries the cheaper aged box first, and the state is
    # young enough here for it to pass: the prediction is what this test is about).
    older = rig.engine._decision_relative(sensed, rig.engine.current_waypoint, rig.now())
    assert fresh is not None
    assert older.rule == "predicted" and older.age_s == pytest.approx(rig.engine_age_s())
    assert older.kappa == 0.0  # the decision in force since: k = 0
    # The true state, for every time the model allows: on the line, 2 t + t^2/4 on.
    for elapsed in (0.020, 0.0205, 0.021):
        driven = 2.0025 * elapsed + 0.25 * elapsed * elapsed
        assert abs(older.x - (fresh.x - driven)) <= older.dxy
        assert abs(older.v - (2.0025 + 0.5 * elapsed)) <= older.dv + 1e-12
    # Not the 4 cm driven: the motion is predicted; what remains is mostly the model
    # deviation allowance (0.5 m/s over the 22 ms horizon) and the 1 ms actuation bound.
    assert older.dxy < 0.02
