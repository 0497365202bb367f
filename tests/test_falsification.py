"""Falsification: the model as implemented, run through the closed-form plant.

From states satisfying J (``check_invariant``) and decisions passing ``check_ctrl`` --
many of them at or a few ulps inside the ends of ``admissible_accelerations``, with
waypoints near the annulus edge and speeds at their limits -- the plant of docs/model.md is
run for several durations t in [0, T] (always 0 and T). At every end state J and PM must
hold and, inside the goal ball, vl <= v <= vh (the safety theorem).

The plant is computed in floats, so the end state is only known up to rounding. A
violation counts only where it is certain: J and PM are evaluated by the box monitors on
a box around the computed state (1e-9 relative plus 1e-12 times the size of the inputs,
far more than the rounding error), and a clause must be in ``failed`` and not in
``undecided``. A vectorised interval evaluation at the computed point (sound, from
``compile_numpy``) is used first only to skip boxes that cannot fail: a box whose every
point fails a clause contains the computed point, so a state whose point verdict is all
true cannot be a certain violation.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from modelparams import OTHER_ROVERS, PAPER
from roverguard.monitor.admissible import admissible_accelerations
from roverguard.monitor.arith import FALSE_I, TRUE_I
from roverguard.monitor.checks import (
    J,
    check_ctrl,
    check_invariant,
    check_plant,
    check_plant_box,
    evaluate_boxes,
)
from roverguard.monitor.evaluate import compile_interval
from roverguard.monitor.evaluate_numpy import compile_numpy
from roverguard.monitor.model import GOAL_BALL, INVARIANT, PLANT_MONITOR, SAFE_ARRIVAL
from roverguard.schemas.model import ModelParams, RelativeWaypoint

Array = npt.NDArray[np.float64]
SEED = 20190417
N_STATES = 20_000
MIN_DECISIONS = 100_000
REL_TOL = 1e-9
ABS_TOL = 1e-12

PLANT_NP = compile_numpy(PLANT_MONITOR)
J_NP = compile_numpy(INVARIANT)
GOAL_I = compile_interval(GOAL_BALL)
SAFE_I = compile_interval(SAFE_ARRIVAL)

PARAM_SETS = (
    PAPER,
    *OTHER_ROVERS,
    ModelParams(A=0.7, B=0.3, T=0.5, eps=0.2),
    ModelParams(A=2.5, B=2.0, T=0.02, eps=0.05),
)


@dataclass(frozen=True)
class Samples:
    """Columns of (state, decision) pairs; ``p`` indexes PARAM_SETS."""

    p: npt.NDArray[np.int64]
    x: Array
    y: Array
    v: Array
    k: Array
    vl: Array
    vh: Array
    a: Array

    def __len__(self) -> int:
        return len(self.x)

    def params(self, i: int) -> ModelParams:
        return PARAM_SETS[int(self.p[i])]

    def waypoint(self, i: int) -> RelativeWaypoint:
        return RelativeWaypoint(
            x=float(self.x[i]), y=float(self.y[i]), vl=float(self.vl[i]), vh=float(self.vh[i])
        )

    def describe(self, i: int) -> str:
        p = self.params(i)
        return (
            f"A={p.A} B={p.B} T={p.T} eps={p.eps} x={self.x[i]!r} y={self.y[i]!r} "
            f"v={self.v[i]!r} k={self.k[i]!r} vl={self.vl[i]!r} vh={self.vh[i]!r} a={self.a[i]!r}"
        )


def _param_columns(p: npt.NDArray[np.int64]) -> dict[str, Array]:
    return {
        name: np.array([getattr(s, name) for s in PARAM_SETS])[p] for name in ("A", "B", "T", "eps")
    }


# -- states satisfying J ------------------------------------------------------------------


def _toward_edge(rng: np.random.Generator, n: int) -> Array:
    """Offsets in units of eps: many within 1e-3 .. 1e-13 of +-1, the rest uniform."""
    edge = np.sign(rng.uniform(-1, 1, n)) * (1.0 - 10.0 ** -rng.uniform(3, 13, n))
    return np.where(rng.random(n) < 0.35, edge, rng.uniform(-1, 1, n))


def generate_states(rng: np.random.Generator, n: int) -> Samples:
    """Candidate states (a = 0 placeholder), filtered to x > 0 and J."""
    p = rng.integers(0, len(PARAM_SETS), n)
    P = _param_columns(p)
    eps, T = P["eps"], P["T"]
    need = np.maximum(P["A"], P["B"]) * T
    r = rng.random(n)
    k = np.where(r < 0.15, 0.0, rng.uniform(-1, 1, n) * rng.random(n) ** 2 / eps)
    k = np.where((r >= 0.15) & (r < 0.25), np.sign(rng.uniform(-1, 1, n)) / eps, k)
    vl = np.where(rng.random(n) < 0.25, 0.0, rng.uniform(0, 12, n))
    width = np.where(rng.random(n) < 0.3, need, need * rng.uniform(1, 4, n) + rng.uniform(0, 6, n))
    vh = vl + width
    r = rng.random(n)
    v = rng.uniform(0, 1.4 * vh + 1)
    v = np.where(r < 0.2, vh, v)
    v = np.where((r >= 0.2) & (r < 0.3), vh * (1 - 1e-12), v)
    v = np.where((r >= 0.3) & (r < 0.45), vl, v)
    v = np.where((r >= 0.45) & (r < 0.5), 0.0, v)
    # Arc length to the waypoint: half near the goal ball (so runs end inside it).
    near = eps + rng.uniform(-0.5, 2.0, n) * (v * T + need)
    far = rng.uniform(0, 1, n) ** 2 * np.minimum(40.0, 3.0 / np.maximum(np.abs(k), 1e-9))
    length = np.maximum(np.where(rng.random(n) < 0.5, near, far), 0.0)
    offset = _toward_edge(rng, n) * eps
    phi = k * length
    sign = np.sign(k)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(k == 0, length, np.sin(phi) / k + offset * sign * np.sin(phi))
        y = np.where(k == 0, offset, 2 * np.sin(phi / 2) ** 2 / k - offset * sign * np.cos(phi))
    keep = x > 0
    samples = Samples(p, x, y, v, k, vl, vh, np.zeros(n))
    samples = _select(samples, keep)
    ok = _point_all_true(J_NP, samples, include_a=False)
    unsure = np.flatnonzero(~ok)
    for i in unsure:
        ok[i] = check_invariant(
            samples.params(i), float(samples.v[i]), samples.waypoint(i), float(samples.k[i])
        ).ok
    return _select(samples, ok)


def _select(s: Samples, mask: npt.NDArray[Any]) -> Samples:
    return Samples(
        s.p[mask], s.x[mask], s.y[mask], s.v[mask], s.k[mask], s.vl[mask], s.vh[mask], s.a[mask]
    )


def _columns(s: Samples, *, include_a: bool = True) -> dict[str, Array]:
    cols = {"x": s.x, "y": s.y, "v": s.v, "k": s.k, "vl": s.vl, "vh": s.vh, **_param_columns(s.p)}
    if include_a:
        cols["a"] = s.a
    return cols


def _point_all_true(
    compiled: Any, s: Samples, *, include_a: bool = True, t: Array | None = None
) -> npt.NDArray[np.bool_]:
    cols = _columns(s, include_a=include_a)
    if t is not None:
        cols["t"] = t
    clauses, _ = compiled.function(cols)
    return np.all(clauses == TRUE_I, axis=0)


# -- decisions passing the controller monitor ------------------------------------------------


def _inward(value: float, toward: float, steps: int) -> float:
    for _ in range(steps):
        if value == toward:
            break
        value = math.nextafter(value, toward)
    return value


def generate_decisions(rng: np.random.Generator, states: Samples) -> Samples:
    """Per state: every end of every admissible interval, 1, 2 and 5 ulps inside it, and
    uniform values in [-B, A]; kept only where check_ctrl accepts (k as in the state)."""
    rows: list[int] = []
    accels: list[float] = []
    for i in range(len(states)):
        params, waypoint = states.params(i), states.waypoint(i)
        v, k = float(states.v[i]), float(states.k[i])
        candidates = [float(a) for a in rng.uniform(-params.B, params.A, 2)]
        for lo, hi in admissible_accelerations(params, v, waypoint, k):
            for steps in (0, 1, 2, 5):
                candidates += [_inward(lo, hi, steps), _inward(hi, lo, steps)]
        for a in dict.fromkeys(candidates):
            if check_ctrl(params, v, waypoint, k, a).ok:
                rows.append(i)
                accels.append(a)
    index = np.array(rows, dtype=np.int64)
    chosen = _select(states, index)
    return Samples(
        chosen.p, chosen.x, chosen.y, chosen.v, chosen.k, chosen.vl, chosen.vh, np.array(accels)
    )


# -- the plant ------------------------------------------------------------------------------

Plant = Callable[[Samples, Array], tuple[Array, Array, Array]]


def closed_form_plant(s: Samples, t: Array) -> tuple[Array, Array, Array]:
    """docs/model.md, Plant: s = v t + a t^2/2, th = k s, P = (sin th / k, (1 - cos th) / k)
    or (s, 0) for k = 0; new waypoint R(-th) ((x, y) - P); v' = v + a t. (1 - cos th) is
    computed as 2 sin^2(th/2): equal in the reals, without cancellation for small th.)"""
    arc = s.v * t + s.a * t * t / 2
    th = s.k * arc
    with np.errstate(divide="ignore", invalid="ignore"):
        px = np.where(s.k == 0, arc, np.sin(th) / s.k)
        py = np.where(s.k == 0, 0.0, 2 * np.sin(th / 2) ** 2 / s.k)
    dx, dy = s.x - px, s.y - py
    c, sn = np.cos(th), np.sin(th)
    return c * dx + sn * dy, -sn * dx + c * dy, s.v + s.a * t


def wrong_rotation_plant(s: Samples, t: Array) -> tuple[Array, Array, Array]:
    """A deliberately wrong plant (rotates by +th): the harness must notice."""
    x, y, v = closed_form_plant(s, t)
    th = s.k * (s.v * t + s.a * t * t / 2)
    c2, s2 = np.cos(2 * th), np.sin(2 * th)  # undo R(-th), apply R(+th)
    return c2 * x - s2 * y, s2 * x + c2 * y, v


# -- the harness ----------------------------------------------------------------------------


@dataclass
class Report:
    decisions: int  # how many (state, decision) pairs were driven
    end_states: int = 0
    box_checks: int = 0
    in_goal_ball: int = 0
    violations: Counter[str] = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)

    def add(self, what: str, s: Samples, i: int, t: float) -> None:
        self.violations[what] += 1
        if len(self.examples) < 10:
            self.examples.append(f"{what}: {s.describe(i)} t={t!r}")


def _box(value: float, scale: float) -> tuple[float, float]:
    tol = REL_TOL * abs(value) + ABS_TOL * scale
    return value - tol, value + tol


def durations(rng: np.random.Generator, s: Samples) -> list[Array]:
    T = _param_columns(s.p)["T"]
    n = len(s)
    return [
        np.zeros(n),
        T.copy(),
        rng.uniform(0, 1, n) * T,
        rng.uniform(0, 1, n) * T,
        T * (1 - 1e-9),
    ]


def run(
    rng: np.random.Generator, s: Samples, plant: Plant = closed_form_plant, chunk: int = 40_000
) -> Report:
    """Drive every decision for each duration; count certain violations."""
    report = Report(decisions=len(s))
    P_all = _param_columns(s.p)
    for t_all in durations(rng, s):
        for start in range(0, len(s), chunk):
            part = _select(s, slice(start, start + chunk))
            t = t_all[start : start + chunk]
            P = {name: col[start : start + chunk] for name, col in P_all.items()}
            x, y, v = plant(part, t)
            moved = Samples(part.p, x, y, v, part.k, part.vl, part.vh, part.a)
            report.end_states += len(part)
            pm_ok = _point_all_true(PLANT_NP, moved, t=t)
            j_ok = _point_all_true(J_NP, moved, include_a=False)
            ball = x * x + y * y <= P["eps"] ** 2 * (1 + 1e-6)
            report.in_goal_ball += int(np.count_nonzero(x * x + y * y <= P["eps"] ** 2))
            outside = ball & ((v < part.vl) | (v > part.vh))
            for i in np.flatnonzero(~pm_ok | ~j_ok | outside):
                _check_box(report, part, moved, i, float(t[i]))
    return report


def _check_box(report: Report, part: Samples, moved: Samples, i: int, t: float) -> None:
    report.box_checks += 1
    params = part.params(i)
    pos_scale = (
        1
        + abs(part.x[i])
        + abs(part.y[i])
        + abs(part.v[i]) * params.T
        + abs(part.a[i]) * params.T**2
    )
    v_scale = 1 + abs(part.v[i]) + abs(part.a[i]) * params.T
    bx, by = _box(float(moved.x[i]), pos_scale), _box(float(moved.y[i]), pos_scale)
    bv = _box(float(moved.v[i]), v_scale)
    k, a, vl, vh = float(part.k[i]), float(part.a[i]), float(part.vl[i]), float(part.vh[i])
    pm = check_plant_box(
        params,
        {
            "x": bx,
            "y": by,
            "v": bv,
            "k": (k, k),
            "a": (a, a),
            "vl": (vl, vl),
            "vh": (vh, vh),
            "t": (t, t),
        },
    )
    for clause in pm.failed:
        if clause not in pm.undecided:
            report.add(f"PM:{clause}", part, i, t)
    j = evaluate_boxes(
        J,
        (
            bx,
            by,
            bv,
            (k, k),
            (vl, vl),
            (vh, vh),
            *((p, p) for p in (params.A, params.B, params.T, params.eps)),
        ),
    )
    for clause in j.failed:
        if clause not in j.undecided:
            report.add(f"J:{clause}", part, i, t)
    (goal,), _ = GOAL_I.function(*bx, *by, params.eps, params.eps)
    (safe,), _ = SAFE_I.function(*bv, vl, vl, vh, vh)
    if goal == TRUE_I and safe == FALSE_I:
        report.add("goal ball: v outside [vl, vh]", part, i, t)


# -- tests ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def samples() -> Samples:
    rng = np.random.default_rng(SEED)
    return generate_decisions(rng, generate_states(rng, N_STATES))


def test_no_certain_violation(samples: Samples) -> None:
    """J and PM hold and the goal-ball speed property holds at every end state of >= 1e5
    accepted decisions (ends of the admissible set included), for t in {0, T, random}."""
    report = run(np.random.default_rng(SEED + 1), samples)
    assert report.decisions >= MIN_DECISIONS, report.decisions
    assert report.in_goal_ball >= 5_000, report.in_goal_ball  # the property is exercised
    assert not report.violations, f"{report.violations}\n" + "\n".join(report.examples)


def test_samples_sit_on_the_boundaries(samples: Samples) -> None:
    """Not vacuous: many decisions are at the edge of Go (a few ulps out is rejected),
    many waypoints within 1e-3 eps of the annulus edge, many speeds at vh."""
    idx = np.random.default_rng(SEED + 2).choice(len(samples), 4_000, replace=False)
    at_edge = 0
    for i in idx:
        params, waypoint = samples.params(i), samples.waypoint(i)
        v, k, a = float(samples.v[i]), float(samples.k[i]), float(samples.a[i])
        up = check_ctrl(params, v, waypoint, k, _inward(a, math.inf, 8)).ok
        down = check_ctrl(params, v, waypoint, k, _inward(a, -math.inf, 8)).ok
        at_edge += not (up and down)
    assert at_edge >= 1_000, at_edge
    eps = _param_columns(samples.p)["eps"]
    band = samples.k * (samples.x**2 + samples.y**2 - eps**2) / 2 - samples.y
    assert np.count_nonzero(np.abs(band) > eps * (1 - 1e-3)) >= 5_000
    assert np.count_nonzero(samples.v == samples.vh) >= 5_000


def test_point_prefilter_is_sound(samples: Samples) -> None:
    """The vectorised point verdict used to skip box checks never says true where the
    scalar monitor says false (cross-check on a random subset of moved states)."""
    rng = np.random.default_rng(SEED + 3)
    idx = rng.choice(len(samples), 3_000, replace=False)
    part = _select(samples, idx)
    t = rng.uniform(0, 1, len(part)) * _param_columns(part.p)["T"]
    x, y, v = closed_form_plant(part, t)
    moved = Samples(part.p, x, y, v, part.k, part.vl, part.vh, part.a)
    fast = _point_all_true(PLANT_NP, moved, t=t)
    for i in range(len(moved)):
        exact = check_plant(
            moved.params(i),
            float(v[i]),
            moved.waypoint(i),
            float(moved.k[i]),
            float(moved.a[i]),
            float(t[i]),
        ).ok
        assert exact or not fast[i], moved.describe(i)


def test_harness_finds_a_too_large_acceleration(samples: Samples) -> None:
    """The harness can fail: a = A + 1 (which check_ctrl rejects) near vh gives certain
    violations (PM, J, or speed inside the goal ball)."""
    idx = np.flatnonzero(samples.v >= samples.vh * (1 - 1e-9))[:3_000]
    part = _select(samples, idx)
    wrong = Samples(
        part.p, part.x, part.y, part.v, part.k, part.vl, part.vh, _param_columns(part.p)["A"] + 1
    )
    report = run(np.random.default_rng(SEED + 4), wrong)
    assert sum(report.violations.values()) > 100, report.violations
    assert report.violations["goal ball: v outside [vl, vh]"] > 0, report.violations


def test_harness_finds_a_wrong_plant(samples: Samples) -> None:
    """The harness can fail: a plant that turns the wrong way leaves the annulus (Ann
    certainly false under PM and J) for accepted decisions."""
    part = _select(samples, np.flatnonzero(np.abs(samples.k) > 0.1)[:3_000])
    report = run(np.random.default_rng(SEED + 5), part, plant=wrong_rotation_plant)
    assert report.violations["PM:Ann"] > 100, report.violations
