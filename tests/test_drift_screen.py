"""The float screen in front of ANNULUS_DRIFT (monitor/checks.py annulus_drift_screen)
passes only boxes on which the real-valued clause holds, and most that the sound
evaluator passes (it must not make the check looser, and should make it cheaper)."""

from __future__ import annotations

import random
from fractions import Fraction

from roverguard.monitor.checks import ANN_DRIFT, annulus_drift_screen, evaluate_boxes


def _extremes(linear: Fraction, quadratic: Fraction, r: Fraction) -> tuple[Fraction, Fraction]:
    """min and max of linear t + quadratic t^2 over t in [-r, r], exactly."""
    points = [-r, r]
    if quadratic != 0:
        vertex = -linear / (2 * quadratic)
        if -r <= vertex <= r:
            points.append(vertex)
    values = [linear * t + quadratic * t * t for t in points]
    return min(values), max(values)


def real_clause_holds(eps: float, x: float, y: float, r: float, k: float, m: float) -> bool:
    """isAnnulus and |g| + m < eps on the whole box, in rationals: g(c + d) = g(c) +
    (k cx) dx + (k/2) dx^2 + (k cy - 1) dy + (k/2) dy^2, separable in dx and dy."""
    E, X, Y, R, K, M = map(Fraction, (eps, x, y, r, k, m))
    if abs(K) * E > 1:
        return False
    centre = K * (X * X + Y * Y - E * E) / 2 - Y
    lo1, hi1 = _extremes(K * X, K / 2, R)
    lo2, hi2 = _extremes(K * Y - 1, K / 2, R)
    worst = max(abs(centre + lo1 + lo2), abs(centre + hi1 + hi2))
    return worst + M < E


def test_the_screen_passes_only_what_the_real_clause_passes() -> None:
    rng = random.Random(41)
    screened = interval_passes = both = 0
    for _ in range(20000):
        eps = rng.choice([0.5, 1.0, 2.0])
        k = rng.choice([0.0, -0.0, rng.uniform(-1.0, 1.0) / eps, 1.0 / eps, 2.0**-40])
        x = rng.choice([rng.uniform(0.0, 60.0), rng.uniform(0.0, 3.0), 1e-300])
        if k != 0.0 and rng.random() < 0.5:  # near the circle of curvature k
            y0 = (1 - (1 - (k * x) ** 2) ** 0.5) / k if abs(k * x) < 1 else 1 / k
            y = y0 + rng.uniform(-1.2, 1.2) * eps
        else:
            y = rng.uniform(-1.5, 1.5) * eps
        r = rng.choice([0.0, 1e-3, 0.05, 0.3, rng.uniform(0.0, eps)])
        m = rng.choice([0.0, 1e-4, 0.01, rng.uniform(0.0, eps)])
        screen = annulus_drift_screen(eps, x, y, r, k, m)
        offset = (-r, r)
        interval = evaluate_boxes(
            ANN_DRIFT, ((x, x), (y, y), offset, offset, (k, k), (m, m), (eps, eps))
        ).ok
        if screen:
            assert real_clause_holds(eps, x, y, r, k, m), (eps, x, y, r, k, m)
            screened += 1
        if interval:
            interval_passes += 1
            both += screen
    assert screened > 3000  # the cases exercise both answers
    assert both >= 0.95 * interval_passes  # the evaluator is rarely needed


def test_the_screen_refuses_what_it_cannot_judge() -> None:
    nan, inf = float("nan"), float("inf")
    assert annulus_drift_screen(1.0, 5.0, 0.0, 0.1, 0.0, 0.0)  # straight ahead, on the line
    for bad in (nan, inf, -inf):
        assert not annulus_drift_screen(1.0, bad, 0.0, 0.1, 0.0, 0.0)
        assert not annulus_drift_screen(1.0, 5.0, bad, 0.1, 0.0, 0.0)
        assert not annulus_drift_screen(1.0, 5.0, 0.0, bad, 0.0, 0.0)
        assert not annulus_drift_screen(1.0, 5.0, 0.0, 0.1, bad, 0.0)
        assert not annulus_drift_screen(1.0, 5.0, 0.0, 0.1, 0.0, bad)
    assert not annulus_drift_screen(1.0, 5.0, 0.0, -0.1, 0.0, 0.0)  # no negative widths
    assert not annulus_drift_screen(1.0, 5.0, 0.0, 0.1, 0.0, -0.5)
    assert not annulus_drift_screen(1.0, 5.0, 0.0, 0.1, 1.0 + 2**-52, 0.0)  # |k| eps > 1
    assert annulus_drift_screen(1.0, 5.0, 0.0, 0.99, 0.0, 0.0)  # |y| <= 0.99 < eps
    assert not annulus_drift_screen(1.0, 5.0, 0.0, 1.0, 0.0, 0.0)  # |y| reaches eps
    assert not annulus_drift_screen(1.0, 5.0, 0.0, 0.99, 0.0, 0.02)  # and with the drift
