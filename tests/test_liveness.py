"""Liveness: the proof's speed strategy reaches the goal ball at a speed inside [vl, vh].

docs/model.md, Theorem 2: while v > 0 and x > 0, choosing only a (k, waypoint and limits
fixed) by a = A while v < vl, a = 0 while vl <= v <= vh, a = -B while v > vh, from J,
reaches |(x, y)| <= eps with vl <= v <= vh. Each choice must pass Go (docs/model.md: with J,
a = A gives exactly J's Lim(vl, v, A) as Go's lower distance condition, a = -B exactly
Lim(v, vh, B) as the upper one, and a = 0 inside the window makes both trivial), and so
the full controller monitor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from modelparams import OTHER_ROVERS, PAPER
from roverguard.monitor.checks import check_ctrl, check_go, check_invariant
from roverguard.schemas.model import ModelParams, RelativeWaypoint

SEED = 20190202
RUNS = 300
SUBSTEPS = 16
MAX_CYCLES = 20_000
PARAM_SETS = (
    PAPER,
    *OTHER_ROVERS,
    ModelParams(A=0.7, B=0.3, T=0.5, eps=0.3),
)


@dataclass(frozen=True)
class Start:
    params: ModelParams
    waypoint: RelativeWaypoint
    k: float
    v: float


def strategy(params: ModelParams, v: float, waypoint: RelativeWaypoint) -> float:
    """The liveness proof's choice of acceleration."""
    if v < waypoint.vl:
        return params.A
    if v > waypoint.vh:
        return -params.B
    return 0.0


def plant(x: float, y: float, v: float, k: float, a: float, t: float) -> tuple[float, float, float]:
    """docs/model.md closed-form plant ((1 - cos th) written as 2 sin^2(th/2))."""
    arc = v * t + a * t * t / 2
    th = k * arc
    if k == 0.0:
        px, py = arc, 0.0
    else:
        px, py = math.sin(th) / k, 2 * math.sin(th / 2) ** 2 / k
    c, s = math.cos(th), math.sin(th)
    dx, dy = x - px, y - py
    return c * dx + s * dy, -s * dx + c * dy, v + a * t


def _with_margin(start: Start) -> bool:
    """J holds, also with v moved 1e-6 further out of the window (so the float drift of a
    long run cannot turn a J that holds with equality into a rejection)."""
    p, w, v, k = start.params, start.waypoint, start.v, start.k
    if not check_invariant(p, v, w, k).ok:
        return False
    if v < w.vl:
        return check_invariant(p, v * (1 - 1e-6), w, k).ok
    if v > w.vh:
        return check_invariant(p, v * (1 + 1e-6) + 1e-9, w, k).ok
    return True


def starts(seed: int = SEED, n: int = RUNS) -> list[Start]:
    """States in J with v >= 0.2 and x > 0, waypoint at most 0.8 eps off the circle,
    up to about 15 m (or 0.85 of a half turn) ahead; speeds below, in and above the
    window, often as far out as J allows."""
    rng = np.random.default_rng(seed)
    found: list[Start] = []
    while len(found) < n:
        p = PARAM_SETS[int(rng.integers(len(PARAM_SETS)))]
        need = max(p.A, p.B) * p.T
        r = rng.random()
        k = 0.0 if r < 0.2 else float(rng.uniform(-1, 1)) / p.eps * float(rng.random())
        length = float(rng.uniform(1.2 * p.eps, 15.0))
        if k != 0.0:
            length = min(length, 0.85 * math.pi / abs(k))
        offset = float(rng.uniform(-0.8, 0.8)) * p.eps
        phi = k * length
        if k == 0.0:
            x, y = length, offset
        else:
            sign = math.copysign(1.0, k)
            x = math.sin(phi) / k + offset * sign * math.sin(phi)
            y = 2 * math.sin(phi / 2) ** 2 / k - offset * sign * math.cos(phi)
        vl = 0.0 if rng.random() < 0.3 else float(rng.uniform(0, 8))
        vh = vl + need * float(rng.uniform(1, 3)) + float(rng.uniform(0, 4))
        r = rng.random()
        if r < 0.3:
            v = float(rng.uniform(0.2, max(vl, 0.3)))
        elif r < 0.6:
            v = float(rng.uniform(max(vl, 0.2), vh))
        else:
            v = float(rng.uniform(vh, vh + 10))
        start = Start(p, RelativeWaypoint(x=x, y=y, vl=vl, vh=vh), k, max(v, 0.2))
        if x > 0 and _with_margin(start):
            found.append(start)
    return found


@dataclass
class Outcome:
    reached: bool
    cycles: int
    problems: list[str]


def drive(start: Start) -> Outcome:
    """Run the strategy cycle by cycle, checking the goal at SUBSTEPS points per cycle."""
    p, k = start.params, start.k
    vl, vh = start.waypoint.vl, start.waypoint.vh
    x, y, v = start.waypoint.x, start.waypoint.y, start.v
    problems: list[str] = []
    for cycle in range(MAX_CYCLES):
        waypoint = RelativeWaypoint(x=x, y=y, vl=vl, vh=vh)
        a = strategy(p, v, waypoint)
        if not check_go(p, v, waypoint, k, a).ok:
            problems.append(f"cycle {cycle}: check_go rejects a={a} at v={v!r} {waypoint}")
        if not check_ctrl(p, v, waypoint, k, a).ok:
            problems.append(f"cycle {cycle}: check_ctrl rejects a={a} at v={v!r} {waypoint}")
        if problems:
            return Outcome(False, cycle, problems)
        for j in range(1, SUBSTEPS + 1):
            xs, ys, vs = plant(x, y, v, k, a, p.T * j / SUBSTEPS)
            if xs * xs + ys * ys <= p.eps**2:
                if not vl - 1e-9 <= vs <= vh + 1e-9:
                    problems.append(f"cycle {cycle}: in the goal ball at v={vs!r}")
                    return Outcome(False, cycle, problems)
                if vl <= vs <= vh:
                    return Outcome(True, cycle, problems)
        x, y, v = plant(x, y, v, k, a, p.T)
    return Outcome(False, MAX_CYCLES, ["goal not reached"])


def test_strategy_reaches_the_goal() -> None:
    """From every start, every strategy choice passes check_go and check_ctrl, and the
    goal ball is reached with vl <= v <= vh (never entered at a wrong speed)."""
    failures = []
    cycles = 0
    for start in starts():
        outcome = drive(start)
        cycles += outcome.cycles
        if not outcome.reached:
            failures.append(f"{start}: {outcome.problems}")
    assert not failures, f"{len(failures)} runs failed:\n" + "\n".join(failures[:10])
    assert cycles > 10 * RUNS  # runs are not trivially short


def test_starts_cover_all_three_phases() -> None:
    """The starts exercise a = A, a = 0 and a = -B, with J close to tight."""
    phases = {strategy(s.params, s.v, s.waypoint) / s.params.A for s in starts(n=RUNS)}
    assert {0.0, 1.0} <= phases
    assert any(s.v > s.waypoint.vh for s in starts(n=RUNS))


def test_liveness_check_can_fail() -> None:
    """Holding a = A throughout (ignoring vh) is caught: some start then enters the goal
    ball too fast, or check_go rejects a choice."""
    caught = 0
    for start in starts(n=60):
        p, k, w = start.params, start.k, start.waypoint
        x, y, v = w.x, w.y, start.v
        for _ in range(MAX_CYCLES):
            waypoint = RelativeWaypoint(x=x, y=y, vl=w.vl, vh=w.vh)
            if not check_go(p, v, waypoint, k, p.A).ok:
                caught += 1
                break
            x, y, v = plant(x, y, v, k, p.A, p.T)
            if x * x + y * y <= p.eps**2:
                caught += not w.vl <= v <= w.vh
                break
    assert caught >= 30, caught
