"""admissible_accelerations and project agree with check_go, which decides Go exactly.

For random states near and far from the limits: the returned intervals are sorted,
disjoint and inside [-B, A]; their ends and interior points pass check_go; points 1e-6
beyond an end (other than -B or A) fail it; a fine grid scan of check_go finds nothing
admissible outside the set (up to one grid step) and nothing inadmissible inside it;
project returns the proposal when it passes, else the nearest admissible value, and
None exactly when the set is empty.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from roverguard.monitor.admissible import admissible_accelerations, project
from roverguard.monitor.checks import check_go
from roverguard.schemas.model import ModelParams, RelativeWaypoint

SEED = 20190303
N_STATES = 1_500
N_GRID_STATES = 800
GRID = 400
Interval = tuple[float, float]


@dataclass(frozen=True)
class State:
    params: ModelParams
    v: float
    waypoint: RelativeWaypoint
    k: float

    def go(self, a: float) -> bool:
        return check_go(self.params, self.v, self.waypoint, self.k, a).ok

    def __str__(self) -> str:
        p, w = self.params, self.waypoint
        return (
            f"A={p.A!r} B={p.B!r} T={p.T!r} eps={p.eps!r} v={self.v!r} x={w.x!r} y={w.y!r} "
            f"vl={w.vl!r} vh={w.vh!r} k={self.k!r}"
        )


def _states(seed: int, n: int) -> list[State]:
    """Goal distances from inside the ball to far, speeds at 0, at vl, at vh and between,
    windows from exactly max(A, B) T wide (and narrower: infeasible) to wide."""
    rng = np.random.default_rng(seed)
    out: list[State] = []
    for _ in range(n):
        if rng.random() < 0.3:
            p = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
        else:
            p = ModelParams(
                A=float(rng.uniform(0.2, 6)),
                B=float(rng.uniform(0.2, 6)),
                T=float(rng.uniform(0.01, 0.5)),
                eps=float(rng.uniform(0.05, 3)),
            )
        need = max(p.A, p.B) * p.T
        vl = 0.0 if rng.random() < 0.3 else float(rng.uniform(0, 12))
        r = rng.random()
        width = need if r < 0.2 else need * float(rng.uniform(0.5 if r < 0.3 else 1, 5))
        vh = vl + width
        r = rng.random()
        v = float(rng.choice([0.0, vl, vh])) if r < 0.35 else float(rng.uniform(0, 1.5 * vh + 1))
        # Distance: where the speed conditions bite (about the braking distance) or far.
        reach = (v * v + vh * vh) / (2 * min(p.A, p.B)) + v * p.T + p.eps
        dist = (
            float(rng.uniform(0, 1.5)) * reach if rng.random() < 0.8 else float(rng.uniform(0, 60))
        )
        k = 0.0 if rng.random() < 0.3 else float(rng.uniform(-1, 1)) / p.eps
        angle = float(rng.uniform(-1.2, 1.2))
        x, y = dist * math.cos(angle), dist * math.sin(angle)
        out.append(State(p, v, RelativeWaypoint(x=x, y=y, vl=vl, vh=vh), k))
    return out


@pytest.fixture(scope="module")
def states() -> list[State]:
    return _states(SEED, N_STATES)


@pytest.fixture(scope="module")
def intervals(states: list[State]) -> list[tuple[Interval, ...]]:
    return [admissible_accelerations(s.params, s.v, s.waypoint, s.k) for s in states]


def _inside(a: float, sets: tuple[Interval, ...]) -> bool:
    return any(lo <= a <= hi for lo, hi in sets)


def test_intervals_are_sorted_disjoint_and_in_range(
    states: list[State], intervals: list[tuple[Interval, ...]]
) -> None:
    """Each answer is a sorted tuple of disjoint closed intervals inside [-B, A]."""
    for s, sets in zip(states, intervals, strict=True):
        for lo, hi in sets:
            assert -s.params.B <= lo <= hi <= s.params.A, (str(s), sets)
        for (_, hi), (lo, _) in itertools.pairwise(sets):
            assert hi < lo, (str(s), sets)
    # Not vacuous: empty sets, single intervals and several intervals all occur.
    counts = {len(sets) for sets in intervals}
    assert {0, 1, 2} <= counts, counts


def test_ends_and_interior_pass_go(
    states: list[State], intervals: list[tuple[Interval, ...]]
) -> None:
    """Every end, and points inside, of every interval pass check_go."""
    rng = np.random.default_rng(SEED + 1)
    bad = []
    for s, sets in zip(states, intervals, strict=True):
        for lo, hi in sets:
            for a in (lo, hi, *(float(u) for u in rng.uniform(lo, hi, 3)), lo + (hi - lo) / 2):
                if not s.go(a):
                    bad.append(f"{s}: a={a!r} in {(lo, hi)} fails check_go")
    assert not bad, "\n".join(bad[:10])


def beyond_problems(s: State, sets: tuple[Interval, ...]) -> tuple[int, list[str]]:
    """(points checked, problems): a 1e-6 beyond an end (not -B or A, not inside another
    interval) that passes check_go."""
    bad = []
    checked = 0
    for lo, hi in sets:
        for end, outward in ((lo, -1.0), (hi, 1.0)):
            if end in (-s.params.B, s.params.A):
                continue
            a = end + outward * 1e-6 * max(1.0, abs(end))
            if _inside(a, sets) or not -s.params.B <= a <= s.params.A:
                continue
            checked += 1
            if s.go(a):
                bad.append(f"{s}: a={a!r} just outside {sets} passes check_go")
    return checked, bad


def test_points_beyond_the_ends_fail_go(
    states: list[State], intervals: list[tuple[Interval, ...]]
) -> None:
    """1e-6 outside an end that is not -B or A (and not inside another interval) fails
    check_go: the set is not much smaller than the real one."""
    bad = []
    checked = 0
    for s, sets in zip(states, intervals, strict=True):
        n, problems = beyond_problems(s, sets)
        checked += n
        bad += problems
    assert checked > 200, checked
    assert not bad, "\n".join(bad[:10])


def test_project(states: list[State], intervals: list[tuple[Interval, ...]]) -> None:
    """project(a) is None exactly for an empty set; otherwise it passes check_go, is a
    itself when a passes, and is no farther from a than the nearest point of the set."""
    rng = np.random.default_rng(SEED + 2)
    bad = []
    for s, sets in zip(states, intervals, strict=True):
        A, B = s.params.A, s.params.B
        proposals = [float(a) for a in rng.uniform(-B - 2, A + 2, 4)]
        for lo, hi in sets:
            proposals += [lo, hi, math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)]
            proposals += [lo - 0.01, hi + 0.01]
        for a in proposals:
            got = project(s.params, s.v, s.waypoint, s.k, a)
            if not sets:
                if got is not None:
                    bad.append(f"{s}: empty set but project({a!r}) = {got!r}")
                continue
            if got is None or not s.go(got):
                bad.append(f"{s}: project({a!r}) = {got!r} does not pass check_go")
                continue
            if s.go(a) and got != a:
                bad.append(f"{s}: a={a!r} passes but project gives {got!r}")
            nearest = min(abs(min(max(a, lo), hi) - a) for lo, hi in sets)
            if abs(got - a) > nearest:
                bad.append(f"{s}: project({a!r}) = {got!r}, but {nearest!r} away is in {sets}")
    assert not bad, "\n".join(bad[:10])


def test_project_non_finite(states: list[State], intervals: list[tuple[Interval, ...]]) -> None:
    """A non-finite proposal is never returned: project gives an admissible value or None."""
    for s, sets in list(zip(states, intervals, strict=True))[:200]:
        for a in (math.nan, math.inf, -math.inf):
            got = project(s.params, s.v, s.waypoint, s.k, a)
            assert (got is None) == (not sets), str(s)
            assert got is None or (math.isfinite(got) and s.go(got)), (str(s), a, got)


def grid_problems(s: State, sets: tuple[Interval, ...]) -> tuple[int, list[str]]:
    """(grid points admitted, problems): over GRID+1 evenly spaced a in [-B, A], a value
    check_go accepts outside the set (by more than a grid step), or a value inside the set
    that check_go rejects."""
    A, B = s.params.A, s.params.B
    step = (A + B) / GRID
    bad = []
    admitted = 0
    for value in np.linspace(-B, A, GRID + 1):
        a = float(value)
        passes = s.go(a)
        admitted += passes
        if passes and not any(lo - step <= a <= hi + step for lo, hi in sets):
            bad.append(f"{s}: a={a!r} passes check_go, set is {sets}")
        if not passes and _inside(a, sets):
            bad.append(f"{s}: a={a!r} fails check_go, set is {sets}")
    return admitted, bad


def test_matches_a_grid_scan(states: list[State], intervals: list[tuple[Interval, ...]]) -> None:
    """Brute force: on a grid of GRID+1 values of a in [-B, A], every value check_go
    accepts lies in the set (within one grid step), and every value inside passes."""
    bad = []
    admitted = 0
    for s, sets in list(zip(states, intervals, strict=True))[:N_GRID_STATES]:
        n, problems = grid_problems(s, sets)
        admitted += n
        bad += problems
    assert not bad, "\n".join(bad[:10])
    assert 0.1 * N_GRID_STATES * GRID < admitted < 0.9 * N_GRID_STATES * GRID, admitted


def test_checks_can_fail() -> None:
    """The checks have teeth: a set with its inner ends moved 1e-3 inward is caught by the
    beyond-the-end check, one moved 1e-3 outward or with an interval dropped by the grid
    scan (on states where those changes matter)."""
    shrunk = padded = dropped = 0
    for s in _states(SEED + 3, 150):
        sets = admissible_accelerations(s.params, s.v, s.waypoint, s.k)
        if not sets:
            continue
        A, B = s.params.A, s.params.B
        narrow = tuple(
            (lo if lo == -B else lo + 1e-3, hi if hi == A else hi - 1e-3)
            for lo, hi in sets
            if hi - lo > 3e-3
        )
        shrunk += bool(beyond_problems(s, narrow)[1])
        wide = tuple((max(-B, lo - 0.05 * (A + B)), min(A, hi + 0.05 * (A + B))) for lo, hi in sets)
        padded += bool(grid_problems(s, wide)[1])
        dropped += bool(grid_problems(s, sets[1:])[1])
    assert shrunk > 20, shrunk
    assert padded > 20, padded
    assert dropped > 20, dropped
