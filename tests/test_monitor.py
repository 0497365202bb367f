"""The sound evaluator agrees with the exact real-valued formula, and naive floats do not.

docs/model.md, "Arithmetic": point verdicts of the sound evaluator must be identical to the
exact (rational) evaluation of the same formulas, in both directions, on random and on
boundary-targeted inputs; a naive round-to-nearest evaluation accepts cases the formula
rejects.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from roverguard.monitor.arith import Uncertain
from roverguard.monitor.checks import (
    CTRL,
    PLANT,
    check_batch,
    check_ctrl,
    check_ctrl_box,
    check_plant,
    exact_fallback_count,
)
from roverguard.monitor.evaluate import compile_exact, exact_env, exact_term
from roverguard.monitor.model import CTRL_MONITOR, PLANT_MONITOR, fallback_acceleration
from roverguard.schemas.model import ModelParams, RelativeWaypoint

EXACT_CTRL = compile_exact(CTRL_MONITOR)
EXACT_PLANT = compile_exact(PLANT_MONITOR)
CTRL_CLAUSES = [c.name for c in CTRL_MONITOR.clauses]
PLANT_CLAUSES = [c.name for c in PLANT_MONITOR.clauses]


def _ulps(rng: np.random.Generator, value: float) -> float:
    """Move ``value`` by a few ulps either way (lands on both sides of a boundary)."""
    for _ in range(int(rng.integers(0, 4))):
        value = math.nextafter(value, math.inf if rng.random() < 0.5 else -math.inf)
    return value


def _ctrl_case(rng: np.random.Generator) -> dict[str, float]:
    """One controller case: uniform, or aimed at the boundary of one comparison."""
    A, B = float(rng.uniform(0.5, 5.0)), float(rng.uniform(0.5, 5.0))
    T, eps = float(rng.uniform(0.01, 0.5)), float(rng.uniform(0.1, 2.0))
    k = float(rng.uniform(-1.0, 1.0) / eps)
    x = float(rng.uniform(0.1, 40.0))
    y = float(k * x * x / 2 + rng.uniform(-1.2, 1.2) * eps)
    vl = float(rng.uniform(0.0, 10.0))
    vh = float(vl + rng.uniform(0.0, 10.0))
    v = float(rng.uniform(0.0, 20.0))
    a = float(rng.uniform(-B, A))
    target = int(rng.integers(0, 12))
    if target == 1:  # Ann.curvature: |k| eps = 1
        k = math.copysign(1.0, k) / eps
    elif target == 2:  # Ann.band: |k (x^2 + y^2 - eps^2)/2 - y| = eps
        side = eps if rng.random() < 0.5 else -eps
        if k == 0.0:
            y = -side
        else:
            c2, c1, c0 = k / 2, -1.0, k * (x * x - eps * eps) / 2 - side
            disc = c1 * c1 - 4 * c2 * c0
            if disc >= 0:
                y = (-c1 - math.sqrt(disc)) / (2 * c2)
    elif target == 3:  # limits: vh - vl = max(A, B) T
        vh = vl + max(A, B) * T
    elif target == 4:  # Go.brake: v + a T = 0
        a = -v / T
    elif target == 5:  # Go.upper.w<=vh: v + a T = vh
        a = (vh - v) / T
    elif target == 6:  # Go.lower.vl<=w
        a = (vl - v) / T
    elif target == 7:  # v at a limit
        v = vh if rng.random() < 0.5 else vl
    elif target in (8, 9):  # Go.upper.dist / Go.lower.dist: put the waypoint on the edge
        f = (1 + abs(k) * eps) ** 2
        w = v + a * T
        travel = v * T + a * T * T / 2
        speed = (w * w - vh * vh) / (2 * B) if target == 8 else (vl * vl - w * w) / (2 * A)
        need = f * (travel + speed) + eps
        if need > 0:
            x = need
            y = float(rng.uniform(-1, 1)) * x
    elif target == 10:  # a at the range ends
        a = -B if rng.random() < 0.5 else A
    values = {
        "x": x,
        "y": y,
        "v": v,
        "k": k,
        "a": a,
        "vl": vl,
        "vh": vh,
        "A": A,
        "B": B,
        "T": T,
        "eps": eps,
    }
    if target:
        for name in ("x", "y", "v", "k", "a", "vl", "vh"):
            if rng.random() < 0.3:
                values[name] = _ulps(rng, values[name])
    values["v"] = max(values["v"], 0.0)
    return values


def _expected(exact_fn: object, names: list[str], values: tuple[float, ...]) -> list[str]:
    clauses, _ = exact_fn(values)  # type: ignore[operator]
    return [name for name, ok in zip(names, clauses, strict=True) if not ok]


def test_uncertain_refuses_bool() -> None:
    for value in Uncertain:
        with pytest.raises(TypeError):
            bool(value)
    assert Uncertain.TRUE.is_certainly()
    assert not Uncertain.UNKNOWN.is_certainly()


@pytest.mark.slow
def test_sound_equals_exact_ctrl_100k() -> None:
    rng = np.random.default_rng(20261212)
    fallbacks_before = exact_fallback_count()
    mismatches: list[tuple[dict[str, float], list[str], tuple[str, ...]]] = []
    accepted = 0
    n = 100_000
    for _ in range(n):
        case = _ctrl_case(rng)
        params = ModelParams(A=case["A"], B=case["B"], T=case["T"], eps=case["eps"])
        wp = RelativeWaypoint(x=case["x"], y=case["y"], vl=case["vl"], vh=case["vh"])
        verdict = check_ctrl(params, case["v"], wp, case["k"], case["a"])
        expected = _expected(
            EXACT_CTRL, CTRL_CLAUSES, tuple(case[name] for name in CTRL_MONITOR.inputs)
        )
        accepted += verdict.ok
        if list(verdict.failed) != expected or verdict.ok != (not expected):
            mismatches.append((case, expected, verdict.failed))
    assert not mismatches, mismatches[:5]
    # The boundary cases really reached the exact evaluator, and both verdicts occurred.
    assert exact_fallback_count() - fallbacks_before > 500
    assert 1000 < accepted < n - 1000


@pytest.mark.slow
def test_sound_equals_exact_plant_30k() -> None:
    rng = np.random.default_rng(7)
    mismatches = []
    for _ in range(30_000):
        case = _ctrl_case(rng)
        t = float(
            rng.choice([0.0, case["T"], _ulps(rng, case["T"]), rng.uniform(-0.1, 1.2) * case["T"]])
        )
        if rng.random() < 0.3:  # PM.brake boundary: v + a (T - t) = 0
            case["a"] = -case["v"] / max(case["T"] - t, 1e-3)
        params = ModelParams(A=case["A"], B=case["B"], T=case["T"], eps=case["eps"])
        wp = RelativeWaypoint(x=case["x"], y=case["y"], vl=case["vl"], vh=case["vh"])
        verdict = check_plant(params, case["v"], wp, case["k"], case["a"], t)
        values = (*(case[name] for name in CTRL_MONITOR.inputs), t)
        expected = _expected(EXACT_PLANT, PLANT_CLAUSES, values)
        if list(verdict.failed) != expected:
            mismatches.append((case, t, expected, verdict.failed))
    assert not mismatches, mismatches[:5]


def test_naive_float_accepts_what_the_formula_rejects() -> None:
    """Why the interval layer exists: at Go.brake's boundary, v + a T rounds to >= 0."""
    v, T = 0.13436424411240122, 0.1771150605405849
    a = -v / T
    assert v + a * T >= 0.0  # naive floats: accepted
    assert Fraction(v) + Fraction(a) * Fraction(T) < 0  # the real-valued formula: rejected
    params = ModelParams(A=3.5, B=1.5, T=T, eps=1.0)
    wp = RelativeWaypoint(x=12.0, y=0.5, vl=0.0, vh=6.0)
    naive_clauses, _, _ = CTRL.naive.function(12.0, 0.5, v, 0.01, a, 0.0, 6.0, 3.5, 1.5, T, 1.0)
    assert all(naive_clauses), "the naive evaluator accepts this decision"
    verdict = check_ctrl(params, v, wp, 0.01, a)
    assert not verdict.ok and verdict.failed == ("Go.brake",)


def test_naive_float_unsound_on_the_annulus_edge() -> None:
    """A second family: waypoints exactly on the annulus edge, found by search."""
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(20000):
        k, x, eps = float(rng.uniform(0.01, 0.5)), float(rng.uniform(1, 20)), 1.0
        c2, c1, c0 = k / 2, -1.0, k * (x * x - eps * eps) / 2 - eps
        disc = c1 * c1 - 4 * c2 * c0
        if disc < 0:
            continue
        y = (-c1 - math.sqrt(disc)) / (2 * c2)
        naive_ok = abs(k * (x * x + y * y - eps * eps) / 2 - y) < eps
        env = exact_env({"x": x, "y": y, "k": k, "eps": eps})
        band = CTRL_MONITOR.clauses[0].formula.parts[1]  # type: ignore[union-attr]
        exact_ok = exact_term(band.lhs, env) < exact_term(band.rhs, env)
        if naive_ok and not exact_ok:
            found += 1
            params = ModelParams(A=3.5, B=1.5, T=0.1, eps=eps)
            verdict = check_ctrl(params, 1.0, RelativeWaypoint(x=x, y=y, vl=0.0, vh=6.0), k, 0.0)
            assert "Ann" in verdict.failed
    assert found > 10


def point_box(**point: float) -> dict[str, tuple[float, float]]:
    """The box of zero width at ``point`` (check_ctrl_box's inputs x y v k a vl vh)."""
    return {name: (value, value) for name, value in point.items()}


def test_box_accepts_only_if_every_point_does() -> None:
    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    point = point_box(x=12.0, y=0.5, v=4.0, k=0.01, a=0.5, vl=2.0, vh=6.0)
    assert check_ctrl_box(params, point).ok
    small = dict(point, x=(11.9, 12.1), v=(3.9, 4.1))
    assert check_ctrl_box(params, small).ok
    # A box that straddles the v <= vh boundary of Go.upper while far from the goal is
    # fine (the distance disjunct holds); near the goal it must be rejected as unknown.
    near = dict(point, x=(2.0, 2.0), v=(5.9, 6.2), a=(0.0, 0.0))
    verdict = check_ctrl_box(params, near)
    assert not verdict.ok and "Go.upper" in verdict.failed
    # Every corner of an accepted box is accepted pointwise.
    for x in small["x"]:
        for v in small["v"]:
            assert check_ctrl(params, v, RelativeWaypoint(x=x, y=0.5, vl=2.0, vh=6.0), 0.01, 0.5).ok


def test_box_straddling_a_boundary_is_undecided() -> None:
    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    boxes = dict(point_box(x=12.0, y=0.5, k=0.01, a=-1.5, vl=0.0, vh=6.0), v=(0.0, 1.0))
    verdict = check_ctrl_box(params, boxes)
    assert not verdict.ok
    assert "Go.brake" in verdict.undecided


def test_fallback_acceleration_keeps_go_brake_exactly() -> None:
    """docs/model.md "Fallback": a = max(-B, -v/T), and as a float the one nearest it that
    keeps v + a T >= 0 exactly (the docstring: stepped toward 0). Not merely -B <= a <= 0
    with v + a T >= 0 -- a = 0 satisfies that (tests/test_deliberate_bugs.py)."""
    rng = np.random.default_rng(5)
    hard = 0
    for _ in range(5000):
        v, T = float(rng.uniform(0, 2)), float(rng.uniform(0.01, 0.3))
        B = float(rng.choice([10.0, rng.uniform(0.5, 10.0)]))
        a = fallback_acceleration(v, B, T)
        real = max(Fraction(-B), -Fraction(v) / Fraction(T)) if v > 0 else Fraction(0)
        assert Fraction(a) >= real  # never harder than the model's brake
        assert Fraction(v) + Fraction(a) * Fraction(T) >= 0
        # ... and no float lies between: one step harder would pass max(-B, -v/T).
        assert Fraction(math.nextafter(a, -math.inf)) < real or a == 0.0 == real
        hard += a == -B
    assert hard > 100  # the -B branch is exercised too
    assert fallback_acceleration(0.0, 1.5, 0.1) == 0.0
    assert fallback_acceleration(3.0, 1.5, 0.1) == -1.5


def test_batch_equals_scalar() -> None:
    rng = np.random.default_rng(11)
    cases = [_ctrl_case(rng) for _ in range(5000)]
    cols = {name: np.array([c[name] for c in cases]) for name in CTRL_MONITOR.inputs}
    batch = check_batch(CTRL, cols)
    for j, case in enumerate(cases):
        expected = _expected(
            EXACT_CTRL, CTRL_CLAUSES, tuple(case[name] for name in CTRL_MONITOR.inputs)
        )
        got = [name for i, name in enumerate(CTRL_CLAUSES) if not batch.clause_ok[i, j]]
        assert got == expected, case
    assert batch.exact_rows > 0


def test_batch_rejects_non_finite_rows() -> None:
    cols = {name: np.array([1.0, 1.0]) for name in PLANT_MONITOR.inputs}
    cols["x"] = np.array([np.nan, np.inf])
    assert not check_batch(PLANT, cols).ok.any()


def test_margins_sign_matches_comparisons() -> None:
    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    verdict = check_ctrl(
        params, 9.0, RelativeWaypoint(x=12.0, y=0.5, vl=2.0, vh=6.0), 0.01, 0.5, margins=True
    )
    assert verdict.failed == ("Go.upper",)
    assert verdict.margins is not None
    assert verdict.margins["Go.upper.v<=vh"] == pytest.approx(-3.0)
    assert verdict.margins["Go.upper.dist"] < 0 < verdict.margins["Go.lower.dist"]


@pytest.mark.parametrize(("k", "a"), [(1e308, 0.0), (0.0, 1e308), (-1e308, -1e308), (1e200, 1e200)])
def test_margins_of_extreme_inputs_survive_json(k: float, a: float) -> None:
    """Finite but extreme inputs make some margins infinite or NaN; JSON has neither
    (msgspec writes null, which a float field cannot read back: found in review, a log
    that open_log refused). They are clamped to the largest float, or left out."""
    import msgspec
    from roverguard.monitor.checks import check_ctrl
    from roverguard.schemas.model import Verdict

    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    waypoint = RelativeWaypoint(x=10.0, y=0.5, vl=0.0, vh=5.0)
    verdict = check_ctrl(params, 2.0, waypoint, k, a, margins=True)
    assert verdict.margins and all(math.isfinite(m) for m in verdict.margins.values())
    assert msgspec.json.decode(msgspec.json.encode(verdict), type=Verdict) == verdict
