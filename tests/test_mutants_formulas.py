"""The model's monitors against docs/model.md, transcribed a second time (bench/mutation/).

``test_modelplex`` checks the controller monitor against KeYmaera X's own ModelPlex output;
nothing derives the plant monitor PM, the loop invariant J, the goal ball or the safe
arrival from an independent source, so a mutant of those formula trees (or of the
expression trees and evaluators under them) survived every test. Here each formula is
written again, straight from docs/model.md's text, as plain Python on exact rationals
(``fractions``), sharing nothing with ``monitor/model.py``, ``expr.py`` or ``evaluate.py``,
and compared clause by clause with:

* the exact evaluator of the model's trees (``compile_exact``), and
* the sound (interval) evaluator at points (``monitor.check_*``; points are decided
  exactly, docs/model.md "Arithmetic").

The inputs are drawn from grids of binary fractions and built to sit exactly on the
boundary of one comparison (w = 0, w = vh, t = T, |y| = eps, the stopping distance equal
to d, ...), so that a mutant turning ``<=`` into ``<``, or one sign, changes the verdict
of some case.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from fractions import Fraction as Q
from typing import Any

import numpy as np
import pytest
from roverguard.monitor.checks import (
    CTRL,
    PLANT,
    J,
    check_annulus_box,
    check_batch,
    check_ctrl,
    check_ctrl_box,
    check_feasible,
    check_go,
    check_invariant,
    check_plant,
    check_plant_box,
)
from roverguard.monitor.evaluate import compile_exact
from roverguard.monitor.model import (
    ANNULUS,
    ANNULUS_DRIFT,
    CTRL_MONITOR,
    FEAS,
    GO,
    GOAL_BALL,
    INVARIANT,
    PLANT_MONITOR,
    SAFE_ARRIVAL,
)
from roverguard.schemas.model import ModelParams, RelativeWaypoint

Env = dict[str, Q]


# -- docs/model.md, transcribed ---------------------------------------------------------------
def _f(e: Env) -> Q:
    return (1 + abs(e["k"]) * e["eps"]) ** 2


def _d(e: Env) -> Q:
    return max(abs(e["x"]), abs(e["y"]))


def _ann(e: Env) -> bool:
    """Ann = |k| eps <= 1 and |k (x^2 + y^2 - eps^2) / 2 - y| < eps."""
    k, x, y, eps = e["k"], e["x"], e["y"], e["eps"]
    return abs(k) * eps <= 1 and abs(k * (x * x + y * y - eps * eps) / 2 - y) < eps


def _limits(e: Env) -> bool:
    """0 <= vl < vh and A T <= vh - vl and B T <= vh - vl."""
    vl, vh = e["vl"], e["vh"]
    return 0 <= vl < vh and e["A"] * e["T"] <= vh - vl and e["B"] * e["T"] <= vh - vl


def _upper(e: Env, h: Q, w: Q) -> bool:
    """f (v h + a h^2/2 + (w^2 - vh^2) / (2 B)) + eps <= d."""
    travel = e["v"] * h + e["a"] * h * h / 2
    return _f(e) * (travel + (w * w - e["vh"] ** 2) / (2 * e["B"])) + e["eps"] <= _d(e)


def _lower(e: Env, h: Q, w: Q) -> bool:
    """f (v h + a h^2/2 + (vl^2 - w^2) / (2 A)) + eps <= d."""
    travel = e["v"] * h + e["a"] * h * h / 2
    return _f(e) * (travel + (e["vl"] ** 2 - w * w) / (2 * e["A"])) + e["eps"] <= _d(e)


def feas(e: Env) -> dict[str, bool]:
    return {"Ann": _ann(e), "x>0": e["x"] > 0, "limits": _limits(e)}


def go(e: Env) -> dict[str, bool]:
    v, a, vl, vh, T = e["v"], e["a"], e["vl"], e["vh"], e["T"]
    w = v + a * T
    return {
        "Go.range": -e["B"] <= a <= e["A"],
        "Go.brake": w >= 0,
        "Go.upper": (v <= vh and w <= vh) or _upper(e, T, w),
        "Go.lower": (vl <= v and vl <= w) or _lower(e, T, w),
    }


def ctrl(e: Env) -> dict[str, bool]:
    return {**feas(e), **go(e), "v>=0": e["v"] >= 0}


def plant(e: Env) -> dict[str, bool]:
    """PM (docs/model.md, "Plant monitor"), tau = T - t, w = v + a tau."""
    v, a, vl, vh, t, T = e["v"], e["a"], e["vl"], e["vh"], e["t"], e["T"]
    tau = T - t
    w = v + a * tau
    return {
        "PM.speed": v >= 0,
        "PM.time": 0 <= t <= T,
        "Ann": _ann(e),
        "PM.brake": w >= 0,
        "PM.upper": (a >= 0 and w <= vh) or (a <= 0 and v <= vh) or _upper(e, tau, w),
        "PM.lower": (a >= 0 and v >= vl) or (a <= 0 and w >= vl) or _lower(e, tau, w),
    }


def _lim(e: Env, v1: Q, v2: Q, c: Q) -> bool:
    """Lim(v1, v2, c) = v1 <= v2 or f (v1^2 - v2^2) / (2 c) + eps <= d."""
    return v1 <= v2 or _f(e) * (v1 * v1 - v2 * v2) / (2 * c) + e["eps"] <= _d(e)


def invariant(e: Env) -> dict[str, bool]:
    v = e["v"]
    return {
        "J.speed": v >= 0,
        "Ann": _ann(e),
        "limits": _limits(e),
        "J.upper": _lim(e, v, e["vh"], e["B"]),
        "J.lower": _lim(e, e["vl"], v, e["A"]),
    }


def annulus(e: Env) -> dict[str, bool]:
    return {"Ann": _ann(e)}


def annulus_drift(e: Env) -> dict[str, bool]:
    """Ann with the band narrowed by the drift m (docs/model.md, "The command as
    executed"): |k| eps <= 1 and |k (x^2 + y^2 - eps^2) / 2 - y| + m < eps, the
    waypoint given as a point plus an offset, x = cx + dx, y = cy + dy."""
    k, eps = e["k"], e["eps"]
    x, y = e["cx"] + e["dx"], e["cy"] + e["dy"]
    band = abs(k * (x * x + y * y - eps * eps) / 2 - y)
    return {"AnnDrift": abs(k) * eps <= 1 and band + e["m"] < eps}


def goal_ball(e: Env) -> dict[str, bool]:
    """|(x, y)| <= eps."""
    return {"goal": e["x"] ** 2 + e["y"] ** 2 <= e["eps"] ** 2}


def safe_arrival(e: Env) -> dict[str, bool]:
    """vl <= v <= vh."""
    return {"safe.speed": e["vl"] <= e["v"] <= e["vh"]}


# -- cases ------------------------------------------------------------------------------------
def _grid(rng: random.Random, lo: int, hi: int, per: int = 4) -> Q:
    """A binary fraction in [lo, hi] on a grid of 1/per (exact as a float)."""
    return Q(rng.randint(lo * per, hi * per), per)


def _case(rng: random.Random) -> Env:
    """One case on binary-fraction grids, often placed exactly on one boundary."""
    A = rng.choice([Q(1, 2), Q(1), Q(2), Q(3)])
    B = rng.choice([Q(1, 2), Q(1), Q(2), Q(4)])
    T = rng.choice([Q(1, 4), Q(1, 2), Q(1)])
    eps = rng.choice([Q(1, 2), Q(1), Q(2)])
    k = rng.choice([Q(0), Q(0), Q(1, 4), Q(-1, 4), Q(1, 2) / eps, 1 / eps, -1 / eps, 2 / eps])
    x = _grid(rng, -2, 24)
    # mostly on the annulus: y near k x^2 / 2 (the circle's offset for small angles)
    y = (k * x * x / 2) + _grid(rng, -2, 2) * eps / 2 if rng.random() < 0.8 else _grid(rng, -8, 8)
    y = Q(float(y))  # a float, as the monitors take
    vl = _grid(rng, 0, 6, 2) if rng.random() < 0.9 else Q(-1, 2)
    vh = vl + rng.choice([max(A, B) * T, _grid(rng, 0, 6, 2), Q(0), Q(-1, 2)])
    v = _grid(rng, 0, 12, 2) if rng.random() < 0.95 else Q(-1, 2)
    t = rng.choice([Q(0), T / 2, T, T / 4, -T / 4, T + T / 4])
    tau = T - t
    a = _grid(rng, -8, 6)
    target = rng.randrange(13)
    h = tau if rng.random() < 0.5 else T  # PM uses tau, Go uses T
    if target == 1 and h != 0:  # w = 0
        a = -v / h
    elif target == 2 and h != 0:  # w = vh
        a = (vh - v) / h
    elif target == 3 and h != 0:  # w = vl
        a = (vl - v) / h
    elif target == 4:  # a at a range end, or zero
        a = rng.choice([-B, A, Q(0)])
    elif target == 5:  # v at a limit
        v = rng.choice([vl, vh])
    elif target == 6:  # |y| = eps on the straight line: Ann.band's boundary
        k, y = Q(0), rng.choice([eps, -eps])
    elif target in (7, 8, 9):  # a stopping distance exactly d (straight line, |y| < eps)
        k = Q(0)
        w = v + a * h
        e = {"v": v, "a": a, "k": k, "eps": eps}
        travel = v * h + a * h * h / 2
        if target == 7:
            need = travel + (w * w - vh * vh) / (2 * B) + eps
        elif target == 8:
            need = travel + (vl * vl - w * w) / (2 * A) + eps
        else:  # J's Lim(v, vh, B) or Lim(vl, v, A)
            need = (v * v - vh * vh) / (2 * B) + eps
            if rng.random() < 0.5:
                need = (vl * vl - v * v) / (2 * A) + eps
        del e
        if need > 0:
            x = need
            y = _grid(rng, -1, 1) * eps / 2
            if rng.random() < 0.3:  # the infinity norm's other side: |y| = d >= |x|
                x, y = _grid(rng, 0, 1), rng.choice([need, -need])
                k = Q(0)
    elif target == 10:  # goal ball's edge: x^2 + y^2 = eps^2
        x, y = rng.choice([(eps, Q(0)), (Q(0), eps), (-eps, Q(0)), (Q(3, 5) * eps, Q(4, 5) * eps)])
    elif target == 11:  # |k| eps = 1 exactly
        k = rng.choice([1 / eps, -1 / eps])
    elif target == 12:  # near the waypoint (d < eps + travel): the distance disjuncts
        # fail, so PM's and Go's speed disjuncts decide, with a small a of either sign
        x, y = rng.choice([Q(0), eps / 2, eps]), rng.choice([Q(0), eps / 4])
        a = rng.choice([Q(1, 4), Q(1, 2), Q(3, 4), Q(-1, 4), Q(-1, 2)])
        v = rng.choice([vl, vh, (vl + vh) / 2, vh + 1, max(vl - 1, Q(0))])
    # the yaw-rate actuator's drift (ANNULUS_DRIFT), drawn last: the draws above are
    # those of the cases before the drift monitor existed
    drift = rng.choice([Q(0), eps / 8, eps / 4, eps / 2, eps])
    dx, dy = rng.choice([Q(0), eps / 4, -eps / 2]), rng.choice([Q(0), -eps / 4, eps / 2])
    # every input is a float, as the monitors see it
    e: Env = {
        name: Q(float(value))
        for name, value in {
            "x": x, "y": y, "v": v, "k": k, "a": a, "vl": vl, "vh": vh,
            "A": A, "B": B, "T": T, "eps": eps, "t": t, "m": drift,
            "cx": x - dx, "cy": y - dy, "dx": dx, "dy": dy,
        }.items()
    }  # fmt: skip
    return e


CASES = [_case(random.Random(seed)) for seed in range(2500)]

MONITORS: list[tuple[object, Callable[[Env], dict[str, bool]]]] = [
    (PLANT_MONITOR, plant),
    (INVARIANT, invariant),
    (CTRL_MONITOR, ctrl),
    (FEAS, feas),
    (GO, go),
    (ANNULUS, annulus),
    (ANNULUS_DRIFT, annulus_drift),
    (GOAL_BALL, goal_ball),
    (SAFE_ARRIVAL, safe_arrival),
]


@pytest.mark.parametrize(
    ("monitor", "oracle"),
    MONITORS,
    ids=[m.name for m, _ in MONITORS],  # type: ignore[attr-defined]
)
def test_the_exact_evaluator_of_each_monitor_is_docs_model_md(
    monitor: object, oracle: Callable[[Env], dict[str, bool]]
) -> None:
    """Clause by clause, the model's tree evaluated in rationals is docs/model.md's
    formula, on every case; and the cases reach both truth values of every clause (the
    test could fail)."""
    exact = compile_exact(monitor)  # type: ignore[arg-type]
    names = [clause.name for clause in monitor.clauses]  # type: ignore[attr-defined]
    inputs = monitor.inputs  # type: ignore[attr-defined]
    seen: dict[str, set[bool]] = {name: set() for name in names}
    for e in CASES:
        expected = oracle(e)
        assert list(expected) == names
        clauses, _ = exact([float(e[name]) for name in inputs])
        got = dict(zip(names, clauses, strict=True))
        assert got == expected, {n: float(e[n]) for n in inputs}
        for name in names:
            seen[name].add(expected[name])
    assert all(values == {True, False} for values in seen.values()), seen


def _params(e: Env) -> ModelParams:
    return ModelParams(A=float(e["A"]), B=float(e["B"]), T=float(e["T"]), eps=float(e["eps"]))


def _waypoint(e: Env) -> RelativeWaypoint:
    return RelativeWaypoint(x=float(e["x"]), y=float(e["y"]), vl=float(e["vl"]), vh=float(e["vh"]))


def _failed(expected: dict[str, bool]) -> tuple[str, ...]:
    return tuple(name for name, ok in expected.items() if not ok)


def test_the_sound_evaluator_at_points_is_docs_model_md() -> None:
    """The gateway's interval evaluator, at points, names exactly the clauses that
    docs/model.md's formulas fail (points are decided exactly: docs/model.md,
    "Arithmetic"), for PM, J, the controller monitor, Feas, Go and Ann."""
    accepted = {"plant": 0, "J": 0, "ctrl": 0}
    for e in CASES:
        p, wp = _params(e), _waypoint(e)
        v, k, a, t = float(e["v"]), float(e["k"]), float(e["a"]), float(e["t"])
        verdict = check_plant(p, v, wp, k, a, t)
        assert verdict.failed == _failed(plant(e)), e
        assert verdict.ok == all(plant(e).values())
        accepted["plant"] += verdict.ok
        verdict = check_invariant(p, v, wp, k)
        assert verdict.failed == _failed(invariant(e)), e
        accepted["J"] += verdict.ok
        verdict = check_ctrl(p, v, wp, k, a)
        assert verdict.failed == _failed(ctrl(e)), e
        accepted["ctrl"] += verdict.ok
        assert check_go(p, v, wp, k, a).failed == _failed(go(e)), e
        assert check_feasible(p, wp, k).failed == _failed(feas({**e, "v": Q(0), "a": Q(0)})), e
        x, y = float(e["x"]), float(e["y"])
        ann = check_annulus_box(float(e["eps"]), (x, x), (y, y), k)
        assert ann.ok == _ann(e), e
    # each monitor accepted some cases and rejected others
    assert all(0 < n < len(CASES) for n in accepted.values()), accepted


@pytest.mark.parametrize(
    ("monitor", "compiled", "oracle"),
    [(PLANT_MONITOR, PLANT, plant), (INVARIANT, J, invariant), (CTRL_MONITOR, CTRL, ctrl)],
    ids=["plant", "J", "ctrl"],
)
def test_the_numpy_batch_is_docs_model_md(monitor: Any, compiled: Any, oracle: Any) -> None:
    """The batch evaluator (numpy intervals, exact where unknown) gives each row's clause
    truths as docs/model.md's formulas do."""
    names = [clause.name for clause in monitor.clauses]
    cols = {name: np.array([float(e[name]) for e in CASES]) for name in monitor.inputs}
    batch = check_batch(compiled, cols)
    for j, e in enumerate(CASES):
        expected = oracle(e)
        got = {name: bool(batch.clause_ok[i, j]) for i, name in enumerate(names)}
        assert got == expected, e


def _box_around(rng: random.Random, e: Env, names: tuple[str, ...]) -> dict[str, tuple[Q, Q]]:
    """A box of binary-fraction width (0 for some inputs) around the case."""
    box = {}
    for name in names:
        width = rng.choice([Q(0), Q(0), Q(1, 64), Q(1, 8), Q(1, 2)])
        offset = width * Q(rng.randint(0, 4), 4)
        box[name] = (e[name] - offset, e[name] - offset + width)
    return box


def _points(rng: random.Random, box: dict[str, tuple[Q, Q]]) -> list[dict[str, Q]]:
    """Corners (all of them for up to 4 wide inputs, else 16 at random) and 8 interior points."""
    wide = [name for name, (lo, hi) in box.items() if lo < hi]
    corners = []
    for bits in range(1 << min(len(wide), 4)) if len(wide) <= 4 else range(16):
        corner = {}
        for i, name in enumerate(wide):
            pick = (bits >> i) & 1 if len(wide) <= 4 else rng.getrandbits(1)
            corner[name] = box[name][pick]
        corners.append(corner)
    inner = [
        {name: lo + (hi - lo) * Q(rng.randint(0, 16), 16) for name, (lo, hi) in box.items()}
        for _ in range(8)
    ]
    centre = {name: lo for name, (lo, _) in box.items()}
    return [{**centre, **c} for c in corners] + inner


@pytest.mark.parametrize(
    ("check", "oracle", "names"),
    [
        (check_plant_box, plant, ("x", "y", "v", "k", "a", "vl", "vh", "t")),
        (check_ctrl_box, ctrl, ("x", "y", "v", "k", "a", "vl", "vh")),
    ],
    ids=["plant", "ctrl"],
)
def test_box_verdicts_enclose_docs_model_md(
    check: Any, oracle: Any, names: tuple[str, ...]
) -> None:
    """Over a box (the interval evaluator's real use), a clause accepted holds at every
    point of the box and a clause certainly false (failed, not undecided) fails at every
    point, by docs/model.md's formulas; a box of zero width is decided as its point."""
    rng = random.Random(7)
    decided = {"held": 0, "false": 0}
    for e in CASES[:1000]:
        box = _box_around(rng, e, names)
        verdict = check(
            _params(e), {name: (float(lo), float(hi)) for name, (lo, hi) in box.items()}
        )
        expected_true = {name for name in oracle(e)}
        for point in _points(rng, box):
            truths = oracle({**e, **point})
            for name in expected_true:
                if name not in verdict.failed:
                    assert truths[name], (name, e, box, point)
                elif name not in verdict.undecided:
                    assert not truths[name], (name, e, box, point)
        if all(lo == hi for lo, hi in box.values()):
            assert verdict.failed == _failed(oracle(e)) and not verdict.undecided, e
        else:  # clauses decided over a box of some width: the checks above had work
            decided["held"] += len(set(expected_true) - set(verdict.failed))
            decided["false"] += len(set(verdict.failed) - set(verdict.undecided))
    assert decided["held"] > 1000 and decided["false"] > 200, decided


@pytest.mark.parametrize(("x", "y"), [(12.0, 0.5), (0.5, 12.0), (-12.0, 3.0)])
def test_a_distance_margin_is_d_minus_the_stopping_distance(x: float, y: float) -> None:
    """The margins (docs: rhs - lhs, for people and plots) of Go's distance comparisons
    use d = max(|x|, |y|): docs/model.md's Go.upper.dist and Go.lower.dist by hand."""
    A, B, T, eps = 3.5, 1.5, 0.1, 1.0
    v, k, a, vl, vh = 9.0, 0.01, 0.5, 2.0, 6.0
    verdict = check_ctrl(
        ModelParams(A=A, B=B, T=T, eps=eps),
        v,
        RelativeWaypoint(x=x, y=y, vl=vl, vh=vh),
        k,
        a,
        margins=True,
    )
    assert verdict.margins is not None
    f, d, w = (1 + abs(k) * eps) ** 2, max(abs(x), abs(y)), v + a * T
    travel = v * T + a * T * T / 2
    upper = f * (travel + (w * w - vh * vh) / (2 * B)) + eps
    lower = f * (travel + (vl * vl - w * w) / (2 * A)) + eps
    assert verdict.margins["Go.upper.dist"] == pytest.approx(d - upper, rel=1e-12)
    assert verdict.margins["Go.lower.dist"] == pytest.approx(d - lower, rel=1e-12)
