"""The verified model, written once (docs/model.md; KeYmaera X ``ral/relative-full.kyx``).

Frame (docs/model.md, "Frame and variables"): robot-relative, the robot at the origin heading
along +x, +y to its left. The .kyx file heads along +y instead, so its ``xg`` is our
``y`` and its ``yg`` is our ``x``; it also scales units (dm, ds, 1/(100 m)) for integer
arithmetic, which we do not need: here every quantity is in SI units.

Units: x, y, eps in m; v, vl, vh in m/s; a, A, B in m/s^2; k in 1/m; t, T in s.

Every formula below is an expression tree (:mod:`roverguard.monitor.expr`); the exact,
interval, vectorised and naive evaluators all compile these trees, so this file is the
only place where the mathematics is written. Each clause names the docs/model.md section and
the .kyx definition it mirrors, numbered like the .kyx file's comments.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Literal

from roverguard.monitor.expr import (
    Clause,
    Formula,
    Monitor,
    Term,
    Var,
    absolute,
    all_of,
    any_of,
    maximum,
    sq,
)

# -- inputs (docs/model.md, "Frame and variables") ------------------------------------------
x = Var("x")  # waypoint ahead of the robot, m
y = Var("y")  # waypoint to the robot's left, m
v = Var("v")  # forward speed, m/s
k = Var("k")  # curvature, 1/m; k > 0 turns left
a = Var("a")  # acceleration, m/s^2
vl = Var("vl")  # lowest speed allowed on arrival, m/s
vh = Var("vh")  # highest speed allowed on arrival, m/s
t = Var("t")  # time since the decision in force, s
A = Var("A")  # maximum acceleration, m/s^2 (> 0)
B = Var("B")  # maximum braking, m/s^2 (> 0)
T = Var("T")  # longest time between decisions, s (> 0)
eps = Var("eps")  # width of the bloated path and radius of the goal ball, m (> 0)
# roverguard's addition (docs/model.md "The command as executed"): how far the band
# value k (x^2 + y^2 - eps^2) / 2 - y may move while a decision is in force, m (>= 0),
# and the waypoint written as a point (cx, cy) plus an offset (dx, dy) from it, m.
m = Var("m")
cx, cy, dx, dy = Var("cx"), Var("cy"), Var("dx"), Var("dy")

PARAMS = ("A", "B", "T", "eps")
CTRL_INPUTS = ("x", "y", "v", "k", "a", "vl", "vh", *PARAMS)
PLANT_INPUTS = (*CTRL_INPUTS, "t")
INVARIANT_INPUTS = ("x", "y", "v", "k", "vl", "vh", *PARAMS)


# -- shared definitions -------------------------------------------------------------------
def goal_distance() -> Term:
    """d = |(x, y)|inf: the distance measure of the speed conditions (docs/model.md)."""
    return maximum(absolute(x), absolute(y))


def annulus_factor() -> Term:
    """f = (1 + |k| eps)^2: the outer arc of the annulus is longer than the inner one."""
    return sq(1 + absolute(k) * eps)


def is_annulus() -> Formula:
    """.kyx isAnnulus: k and eps define an annulus, |k| eps <= 1 (docs/model.md, Ann)."""
    return (absolute(k) * eps).le(1, "Ann.curvature")


def on_annulus() -> Formula:
    """.kyx onAnnulus: the waypoint lies within eps of the circle of curvature k through
    the robot tangent to its heading, |k (x^2 + y^2 - eps^2) / 2 - y| < eps (docs/model.md, Ann).
    """
    return absolute(k * (sq(x) + sq(y) - sq(eps)) / 2 - y).lt(eps, "Ann.band")


def ann() -> Formula:
    """Ann = isAnnulus and onAnnulus (docs/model.md, "Controller monitor")."""
    return all_of(is_annulus(), on_annulus())


def controllable_speed_goal() -> Formula:
    """.kyx controllableSpeedGoal: 0 <= vl < vh and A T <= vh - vl and B T <= vh - vl:
    the speed window is wide enough to brake or accelerate for one cycle (docs/model.md, Feas).
    """
    return all_of(
        vl.ge(0, "limits.vl>=0"),
        vl.lt(vh, "limits.vl<vh"),
        (A * T).le(vh - vl, "limits.AT"),
        (B * T).le(vh - vl, "limits.BT"),
    )


def controllable_goal_dist(v1: Term, v2: Term, c: Term, name: str) -> Formula:
    """.kyx controllableGoalDist, docs/model.md Lim(v1, v2, c):
    v1 <= v2 or f (v1^2 - v2^2) / (2 c) + eps <= d -- far enough to change speed at rate c.
    """
    return any_of(
        v1.le(v2, f"{name}.speed"),
        (annulus_factor() * (sq(v1) - sq(v2)) / (2 * c) + eps).le(goal_distance(), f"{name}.dist"),
    )


def cycle_distance(horizon: Term, accel: Term) -> Term:
    """v h + a h^2 / 2: the arc length driven in time h at constant acceleration."""
    return v * horizon + accel * sq(horizon) / 2


def stopping_margin(horizon: Term, w: Term, bound: Literal["upper", "lower"]) -> Formula:
    """f (v h + a h^2/2 + change) + eps <= d (docs/model.md, Go and PM): after driving h
    at a, there is room before the goal ball to get from w back inside the speed limit:
    ``upper``, change = (w^2 - vh^2) / (2 B), braking at B under vh; ``lower``, change =
    (vl^2 - w^2) / (2 A), accelerating at A up to vl."""
    change = (sq(w) - sq(vh)) / (2 * B) if bound == "upper" else (sq(vl) - sq(w)) / (2 * A)
    return (annulus_factor() * (cycle_distance(horizon, a) + change) + eps).le(
        goal_distance(), f"{bound}.dist"
    )


def _prefixed(prefix: str, formula: Formula) -> Formula:
    """The same formula with its comparison names under ``prefix`` (e.g. ``Go.upper.dist``)."""
    from roverguard.monitor.expr import And, Cmp, Or

    if isinstance(formula, Cmp):
        return Cmp(f"{prefix}.{formula.name}", formula.op, formula.lhs, formula.rhs)
    parts = tuple(_prefixed(prefix, part) for part in formula.parts)
    return And(parts) if isinstance(formula, And) else Or(parts)


# -- controller monitor (docs/model.md, "Controller monitor"; .kyx admissibleAcc) -------------
def _go_clauses() -> tuple[Clause, ...]:
    w = v + a * T  # speed at the end of the cycle
    under_vh = all_of(v.le(vh, "Go.upper.v<=vh"), w.le(vh, "Go.upper.w<=vh"))
    over_vl = all_of(vl.le(v, "Go.lower.vl<=v"), vl.le(w, "Go.lower.vl<=w"))
    return (
        Clause(
            "Go.range",
            all_of(a.ge(-B, "Go.range.lower"), a.le(A, "Go.range.upper")),
            "(1) chosen acceleration is in range: -B <= a <= A",
        ),
        Clause(
            "Go.brake",
            w.ge(0, "Go.brake"),
            "(2) chosen braking does not stop too early: v + a T >= 0",
        ),
        Clause(
            "Go.upper",
            any_of(under_vh, _prefixed("Go", stopping_margin(T, w, "upper"))),
            "(3) chosen acceleration is safe for the speed upper bound vh",
        ),
        Clause(
            "Go.lower",
            any_of(over_vl, _prefixed("Go", stopping_margin(T, w, "lower"))),
            "(4) chosen acceleration is safe for the speed lower bound vl",
        ),
    )


def _feas_clauses() -> tuple[Clause, ...]:
    return (
        Clause("Ann", ann(), "waypoint on the annulus of curvature k (isAnnulus, onAnnulus)"),
        Clause("x>0", x.gt(0, "x>0"), "waypoint ahead of the robot (onUpperHalfPlane)"),
        Clause(
            "limits", controllable_speed_goal(), "speed window wide enough (controllableSpeedGoal)"
        ),
    )


CTRL_MONITOR = Monitor(
    name="ctrl",
    inputs=CTRL_INPUTS,
    clauses=(
        *_feas_clauses(),
        *_go_clauses(),
        # The proof assumes v >= 0 (plant domain); KeYmaera X's derived monitor ends
        # with (v>=0 & 0<=T): a negative sensed speed is outside the model.
        Clause("v>=0", v.ge(0, "v>=0"), "sensed speed not negative (ModelPlex: v>=0)"),
    ),
)
"""ctrl monitor = Feas and Go, at the current sensed v (docs/model.md, "Controller monitor")."""

FEAS = Monitor(name="feas", inputs=CTRL_INPUTS, clauses=_feas_clauses())
"""Feas alone: the a-independent part of the controller monitor."""

GO = Monitor(name="go", inputs=CTRL_INPUTS, clauses=_go_clauses())
"""Go alone: the conditions on the acceleration a (.kyx admissibleAcc)."""


# -- plant monitor (docs/model.md, "Plant monitor") -------------------------------------------
def _plant_clauses() -> tuple[Clause, ...]:
    tau = T - t  # time left in the cycle
    w = v + a * tau  # speed at the end of the cycle
    # Within the limit for the rest of the cycle: speeding up, its end speed; slowing, now.
    under_vh = (
        all_of(a.ge(0, "PM.upper.a>=0"), w.le(vh, "PM.upper.w<=vh")),
        all_of(a.le(0, "PM.upper.a<=0"), v.le(vh, "PM.upper.v<=vh")),
    )
    over_vl = (
        all_of(a.ge(0, "PM.lower.a>=0"), v.ge(vl, "PM.lower.v>=vl")),
        all_of(a.le(0, "PM.lower.a<=0"), w.ge(vl, "PM.lower.w>=vl")),
    )
    return (
        Clause("PM.speed", v.ge(0, "PM.speed"), "speed never negative"),
        Clause(
            "PM.time",
            all_of(t.ge(0, "PM.time.lower"), t.le(T, "PM.time.upper")),
            "the decision in force is at most T old: 0 <= t <= T",
        ),
        Clause("Ann", ann(), "still on the annulus of curvature k"),
        Clause("PM.brake", w.ge(0, "PM.brake"), "braking does not stop before the cycle ends"),
        Clause(
            "PM.upper",
            any_of(*under_vh, _prefixed("PM", stopping_margin(tau, w, "upper"))),
            "speed upper bound still controllable over the time left",
        ),
        Clause(
            "PM.lower",
            any_of(*over_vl, _prefixed("PM", stopping_margin(tau, w, "lower"))),
            "speed lower bound still controllable over the time left",
        ),
    )


PLANT_MONITOR = Monitor(name="plant", inputs=PLANT_INPUTS, clauses=_plant_clauses())
"""PM: the differential invariant of the safety proof (docs/model.md, "Plant monitor")."""


# -- loop invariant (docs/model.md, "Loop invariant J"; .kyx J) -------------------------------
INVARIANT = Monitor(
    name="J",
    inputs=INVARIANT_INPUTS,
    clauses=(
        Clause("J.speed", v.ge(0, "J.speed"), "speed never negative"),
        Clause("Ann", ann(), "on the annulus (isAnnulus, onAnnulus)"),
        Clause("limits", controllable_speed_goal(), "controllableSpeedGoal"),
        Clause("J.upper", controllable_goal_dist(v, vh, B, "J.upper"), "Lim(v, vh, B)"),
        Clause("J.lower", controllable_goal_dist(vl, v, A, "J.lower"), "Lim(vl, v, A)"),
    ),
)
"""J: holds before every decision (docs/model.md, "Loop invariant J")."""


ANNULUS = Monitor(
    name="ann",
    inputs=("x", "y", "k", "eps"),
    clauses=(Clause("Ann", ann(), "on the annulus of curvature k (isAnnulus, onAnnulus)"),),
)
"""Ann alone: whether a curvature keeps the waypoint on its annulus (for the fallback)."""


def on_annulus_with_drift() -> Formula:
    """onAnnulus with the band narrowed by the drift m: |g| + m < eps, g = k (x^2 + y^2 -
    eps^2) / 2 - y. Along any motion g changes at g' = x (omega - k v) (omega the yaw
    rate driven), 0 when the curvature driven is k (the plant); a yaw-rate actuator
    drives omega = k v_est, so g moves by at most m = max|x| integral |omega - k v|
    (docs/model.md "The command as executed"), and this keeps Ann for the whole cycle.

    g is written around a point: with x = cx + dx, y = cy + dy it is exactly
    k (cx^2 + cy^2 - eps^2) / 2 - cy + dx k (2 cx + dx) / 2 + dy (k (2 cy + dy) / 2 - 1),
    so that over a box (dx, dy in [-r, r]) interval arithmetic sees g's slope (about
    |k cx| and |k cy - 1|) instead of the widths of x^2 and y^2 (far from the robot the
    plain form is wider than the band itself)."""
    at_centre = k * (sq(cx) + sq(cy) - sq(eps)) / 2 - cy
    offset = dx * (k * (2 * cx + dx) / 2) + dy * (k * (2 * cy + dy) / 2 - 1)
    return (absolute(at_centre + offset) + m).lt(eps, "AnnDrift.band")


ANNULUS_DRIFT = Monitor(
    name="ann-drift",
    inputs=("cx", "cy", "dx", "dy", "k", "m", "eps"),
    clauses=(
        Clause(
            "AnnDrift",
            all_of(is_annulus(), on_annulus_with_drift()),
            "on the annulus of curvature k with room for the yaw-rate actuator's drift m",
        ),
    ),
)
"""Ann for a yaw-rate actuator: the band narrowed by the drift its turn may add."""


# -- safety property and fallback (docs/model.md, "Theorems", "Fallback") ---------------------
GOAL_BALL = Monitor(
    name="goal",
    inputs=("x", "y", "eps"),
    clauses=(Clause("goal", (sq(x) + sq(y)).le(sq(eps), "goal"), "|(x,y)| <= eps"),),
)
"""In the goal ball: where the safety theorem demands vl <= v <= vh."""

SAFE_ARRIVAL = Monitor(
    name="safe",
    inputs=("v", "vl", "vh"),
    clauses=(
        Clause(
            "safe.speed",
            all_of(vl.le(v, "safe.vl<=v"), v.le(vh, "safe.v<=vh")),
            "vl <= v <= vh (the safety theorem's postcondition inside the goal ball)",
        ),
    ),
)


def fallback_acceleration(v_: float, B_: float, T_: float) -> float:
    """a = max(-B, -v / T): brake as hard as allowed without reversing (docs/model.md, Fallback).

    -v/T rounded to nearest can make v + a T exactly negative (it does for about 40 % of
    random v and T), so the float is stepped toward zero until v + a T >= 0 holds in
    exact rational arithmetic: the fallback itself satisfies Go.brake.
    """
    if v_ <= 0.0:
        return 0.0
    candidate = max(-B_, -v_ / T_)
    v_exact, t_exact = Fraction(v_), Fraction(T_)
    while v_exact + Fraction(candidate) * t_exact < 0:
        candidate = math.nextafter(candidate, 0.0)
    return candidate


def steering_curvature(x_: float, y_: float) -> float:
    """k* = 2 y / (x^2 + y^2): the exact arc through the robot and the waypoint
    (docs/model.md, Fallback). Keeps Ann whenever |k*| eps <= 1; the caller checks that."""
    r2 = x_ * x_ + y_ * y_
    if r2 == 0.0:
        return 0.0
    return 2.0 * y_ / r2
