"""The admissible accelerations: every a in [-B, A] that passes Go (docs/model.md, Go).

For fixed state, waypoint, limits and curvature, each condition of Go is linear or
quadratic in a: the range and w >= 0 are half-lines, the upper-speed condition is a
convex quadratic (an interval), the lower-speed condition a concave one (the complement
of an interval), each or-ed with a linear test. The admissible set is therefore a union
of intervals whose ends lie among a few closed-form breakpoints.

The breakpoints are computed in floats (they only guide the search); membership is
always decided by the sound monitor (:func:`roverguard.monitor.checks.check_go`):
each elementary piece between breakpoints is sampled at its midpoint, and each end of a
returned interval is moved inward, one float at a time, until the monitor accepts it.
So every value returned, the ends and :func:`project`'s answer, passes the monitor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from roverguard.monitor.checks import check_go
from roverguard.schemas.model import ModelParams, RelativeWaypoint

Interval = tuple[float, float]

_NUDGE_STEPS = 64


class BudgetExhausted(Exception):
    """A search used up its ``Budget`` of monitor evaluations."""


class Budget:
    """How many monitor evaluations a search may make. The gateway projects under its
    decision lock, and a controller can pick setpoints whose search runs long (found in
    review: up to 260 evaluations, 22 ms): past the budget the search stops
    (``BudgetExhausted``) and the caller brakes."""

    __slots__ = ("left",)

    def __init__(self, evaluations: int) -> None:
        self.left = evaluations

    def spend(self) -> None:
        if self.left <= 0:
            raise BudgetExhausted
        self.left -= 1


def _quadratic_roots(c2: float, c1: float, c0: float) -> list[float]:
    """Real roots of c2 a^2 + c1 a + c0, computed the numerically stable way."""
    if c2 == 0.0:
        return [] if c1 == 0.0 else [-c0 / c1]
    disc = c1 * c1 - 4.0 * c2 * c0
    if disc < 0.0:
        # Near-tangent cases: keep the vertex as a breakpoint so the search looks there.
        return [-c1 / (2.0 * c2)]
    root = math.sqrt(disc)
    q = -0.5 * (c1 + math.copysign(root, c1))
    roots = [q / c2]
    if q != 0.0:
        roots.append(c0 / q)
    roots.append(-c1 / (2.0 * c2))  # vertex: separates the two roots when they are close
    return roots


def breakpoints(params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float) -> list[float]:
    """Where the truth of a condition of Go can change, clipped to [-B, A]."""
    A, B, T, eps = params.A, params.B, params.T, params.eps
    vl, vh = waypoint.vl, waypoint.vh
    root_f = 1.0 + abs(k) * eps
    f = root_f * root_f  # not ** 2: that raises OverflowError where * gives inf
    d = max(abs(waypoint.x), abs(waypoint.y))
    points = [-B, A, -v / T, (vh - v) / T, (vl - v) / T]
    # f (v T + a T^2/2 + ((v + a T)^2 - vh^2) / (2B)) + eps - d = 0
    points += _quadratic_roots(
        f * T * T / (2.0 * B),
        f * (T * T / 2.0 + v * T / B),
        f * (v * T + (v * v - vh * vh) / (2.0 * B)) + eps - d,
    )
    # f (v T + a T^2/2 + (vl^2 - (v + a T)^2) / (2A)) + eps - d = 0
    points += _quadratic_roots(
        -f * T * T / (2.0 * A),
        f * (T * T / 2.0 - v * T / A),
        f * (v * T + (vl * vl - v * v) / (2.0 * A)) + eps - d,
    )
    inside = sorted({p for p in points if math.isfinite(p) and -B <= p <= A})
    return inside


def _passes(
    params: ModelParams,
    v: float,
    waypoint: RelativeWaypoint,
    k: float,
    a: float,
    budget: Budget | None = None,
) -> bool:
    if budget is not None:
        budget.spend()
    return check_go(params, v, waypoint, k, a).ok


def admissible_accelerations(
    params: ModelParams,
    v: float,
    waypoint: RelativeWaypoint,
    k: float,
    budget: Budget | None = None,
) -> tuple[Interval, ...]:
    """The union of closed intervals of a in [-B, A] that pass Go, sorted, disjoint.

    Every end of every interval passes the monitor. The ends are within a few ulps of
    the real boundaries (inward): the set is never larger than the real one at its ends.
    With a ``budget``, ``BudgetExhausted`` once it is spent.
    """
    points = breakpoints(params, v, waypoint, k)
    # Candidate pieces: each breakpoint, and the open gap to the next one.
    samples: list[tuple[float, float]] = []  # (lo, hi) of a piece, sampled in the middle
    for i, p in enumerate(points):
        samples.append((p, p))
        if i + 1 < len(points):
            samples.append((p, points[i + 1]))
    pieces: list[tuple[float, float, float]] = []  # (lo, hi, a sample known to pass)
    for lo, hi in samples:
        mid = lo if lo == hi else lo + (hi - lo) / 2.0
        if not _passes(params, v, waypoint, k, mid, budget):
            continue
        if pieces and pieces[-1][1] >= lo:
            pieces[-1] = (pieces[-1][0], max(pieces[-1][1], hi), pieces[-1][2])
        else:
            pieces.append((lo, hi, mid))
    result: list[Interval] = []
    for lo, hi, inner in pieces:
        low = _nudge(params, v, waypoint, k, lo, toward=inner, budget=budget)
        high = _nudge(params, v, waypoint, k, hi, toward=inner, budget=budget)
        if low is not None and high is not None and low <= high:
            result.append((low, high))
    return tuple(result)


def _nudge(
    params: ModelParams,
    v: float,
    waypoint: RelativeWaypoint,
    k: float,
    a: float,
    *,
    toward: float,
    budget: Budget | None = None,
) -> float | None:
    """Move ``a`` toward ``toward`` (a value known to pass) until the monitor accepts it:
    first a float at a time (the usual case is an end off by an ulp), then by bisection."""
    for _ in range(_NUDGE_STEPS):
        if _passes(params, v, waypoint, k, a, budget):
            return a
        if a == toward:
            return None
        a = math.nextafter(a, toward)
    good, bad = toward, a
    for _ in range(200):
        mid = bad + (good - bad) / 2.0
        if mid in (good, bad):
            break
        if _passes(params, v, waypoint, k, mid, budget):
            good = mid
        else:
            bad = mid
    return good if _passes(params, v, waypoint, k, good, budget) else None


def project(
    params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float, a: float
) -> float | None:
    """The admissible acceleration nearest to the proposed ``a``, or None if Go admits none.

    The answer is re-checked by the monitor before it is returned.
    """
    if math.isfinite(a) and _passes(params, v, waypoint, k, a):
        return a
    best: float | None = None
    for lo, hi in admissible_accelerations(params, v, waypoint, k):
        candidate = lo if not math.isfinite(a) else min(max(a, lo), hi)
        if not _passes(params, v, waypoint, k, candidate):
            candidate = lo if abs(lo - a) <= abs(hi - a) else hi
        if best is None or abs(candidate - a) < abs(best - a):
            best = candidate
    if best is not None and not _passes(params, v, waypoint, k, best):
        return None
    return best


def intersect(first: Sequence[Interval], second: Sequence[Interval]) -> tuple[Interval, ...]:
    """What two sorted unions of disjoint closed intervals have in common (the
    accelerations admitted at two speeds: the ends of each come from one of them)."""
    common: list[Interval] = []
    i = j = 0
    while i < len(first) and j < len(second):
        lo = max(first[i][0], second[j][0])
        hi = min(first[i][1], second[j][1])
        if lo <= hi:
            common.append((lo, hi))
        if first[i][1] < second[j][1]:
            i += 1
        else:
            j += 1
    return tuple(common)


def nearest_in(intervals: Sequence[Interval], a: float) -> tuple[float, Interval] | None:
    """The value of ``intervals`` nearest ``a`` (``a`` clamped into each), with the
    interval it lies in; None if there is none."""
    best: tuple[float, Interval] | None = None
    for lo, hi in intervals:
        candidate = min(max(a, lo), hi) if math.isfinite(a) else lo
        if best is None or abs(candidate - a) < abs(best[0] - a):
            best = (candidate, (lo, hi))
    return best
