"""The controller monitor agrees with the one KeYmaera X derived (ModelPlex).

``tests/data/ctrl_monitor.kyx.txt`` is KeYmaera X's own controller monitor for the
waypoint model. It is parsed here by an independent parser (``tests/kyx.py``) and
evaluated exactly with Fractions, in its own frame and units: xg = our y, yg = our x;
distances and speeds in dm and dm/s, time in ds, k in 1/(100 m), A and B in dm/s^2,
eps in m (``/work/shared/modelplex/README.md``). ``vpost = v`` and ``tpost = 0`` are
bookkeeping, bound so they hold. The gateway's ``check_ctrl`` must give the same answer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from kyx import compile_formula, parse, symbols
from roverguard.monitor.admissible import breakpoints
from roverguard.monitor.checks import check_ctrl
from roverguard.schemas.model import ModelParams, RelativeWaypoint

KYX_FILE = Path(__file__).parent / "data" / "ctrl_monitor.kyx.txt"
KYX_TEXT = KYX_FILE.read_text()
N_RANDOM = 12_000
N_BOUNDARY = 14_000
N_DYADIC = 6_000


@dataclass(frozen=True)
class Case:
    """One controller decision in the gateway's frame and SI units."""

    params: ModelParams
    v: float
    waypoint: RelativeWaypoint
    k: float
    a: float

    def __str__(self) -> str:
        p, w = self.params, self.waypoint
        return (
            f"A={p.A!r} B={p.B!r} T={p.T!r} eps={p.eps!r} v={self.v!r} x={w.x!r} y={w.y!r} "
            f"vl={w.vl!r} vh={w.vh!r} k={self.k!r} a={self.a!r}"
        )


KyxMonitor = Callable[[Case], bool]


def kyx_monitor(
    text: str = KYX_TEXT, *, swap_axes: bool = True, or_binds_tighter: bool = False
) -> KyxMonitor:
    """The ModelPlex formula as a predicate on a :class:`Case`, evaluated exactly."""
    function, order = compile_formula(parse(text, or_binds_tighter=or_binds_tighter))
    ten, hundred = Fraction(10), Fraction(100)

    def evaluate(case: Case) -> bool:
        p, w = case.params, case.waypoint
        ours_x, ours_y = Fraction(w.x), Fraction(w.y)
        xg, yg = (ours_y, ours_x) if swap_axes else (ours_x, ours_y)
        v = ten * Fraction(case.v)  # dm/s
        env = {
            "xgpost": ten * xg,  # dm
            "ygpost": ten * yg,
            "kpost": hundred * Fraction(case.k),  # 1/(100 m)
            "apost": ten * Fraction(case.a),  # dm/s^2
            "vlpost": ten * Fraction(w.vl),
            "vhpost": ten * Fraction(w.vh),
            "v": v,
            "vpost": v,  # bookkeeping: vpost = v holds
            "tpost": Fraction(0),  # bookkeeping: tpost = 0 holds
            "A": ten * Fraction(p.A),
            "B": ten * Fraction(p.B),
            "T": ten * Fraction(p.T),  # ds
            "eps": Fraction(p.eps),  # m
        }
        return bool(function(*(env[name] for name in order)))

    return evaluate


def gateway_monitor(case: Case) -> bool:
    return check_ctrl(case.params, case.v, case.waypoint, case.k, case.a).ok


# -- case generation ----------------------------------------------------------------------

REFERENCE = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)


def _params(rng: np.random.Generator) -> ModelParams:
    if rng.random() < 0.3:
        return REFERENCE
    return ModelParams(
        A=float(rng.uniform(0.2, 6.0)),
        B=float(rng.uniform(0.2, 6.0)),
        T=float(rng.uniform(0.01, 0.5)),
        eps=float(rng.uniform(0.05, 3.0)),
    )


def _ulps(value: float, n: int) -> float:
    """``value`` moved by ``n`` floats (n < 0: down)."""
    direction = math.inf if n > 0 else -math.inf
    for _ in range(abs(n)):
        value = math.nextafter(value, direction)
    return value


def _near(rng: np.random.Generator, value: float) -> float:
    """``value`` itself, a few ulps off, or a small relative step off."""
    r = rng.random()
    if r < 0.3:
        return value
    if r < 0.7:
        return _ulps(value, int(rng.integers(-4, 5)))
    return value * (1.0 + float(rng.normal(0.0, 1e-9))) + float(rng.normal(0.0, 1e-12))


def _on_annulus(
    rng: np.random.Generator, k: float, eps: float, length: float, offset: float
) -> tuple[float, float]:
    """The point ``length`` along the circle of curvature k, ``offset`` outward from it.

    The band quantity k (x^2 + y^2 - eps^2)/2 - y crosses +-eps exactly at offset +-eps,
    so |offset| < eps is (up to rounding) Ann."""
    if k == 0.0:
        return length, offset
    phi = k * length
    s = math.copysign(1.0, k)
    return (
        math.sin(phi) / k + offset * s * math.sin(phi),
        (1.0 - math.cos(phi)) / k - offset * s * math.cos(phi),
    )


def _curvature(rng: np.random.Generator, eps: float) -> float:
    r = rng.random()
    if r < 0.15:
        return 0.0
    if r < 0.25:
        return _near(rng, float(rng.choice([-1.0, 1.0])) / eps)
    return float(rng.uniform(-1.05, 1.05)) / eps * float(rng.random() ** 2)


def _limits(rng: np.random.Generator, params: ModelParams) -> tuple[float, float]:
    vl = 0.0 if rng.random() < 0.25 else float(rng.uniform(0.0, 12.0))
    need = max(params.A, params.B) * params.T
    r = rng.random()
    if r < 0.25:
        width = _near(rng, need)
    elif r < 0.3:
        width = need * float(rng.uniform(0.5, 1.0))
    else:
        width = need * float(rng.uniform(1.0, 6.0)) + float(rng.uniform(0.0, 10.0))
    return vl, vl + width


def _speed(rng: np.random.Generator, vl: float, vh: float) -> float:
    r = rng.random()
    if r < 0.25:
        return max(0.0, _near(rng, vh))
    if r < 0.45:
        return max(0.0, _near(rng, vl))
    if r < 0.5:
        return 0.0
    return float(rng.uniform(0.0, 1.4 * vh + 1.0))


def _acceleration(
    rng: np.random.Generator, params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float
) -> float:
    r = rng.random()
    if r < 0.55:
        ends = breakpoints(params, v, waypoint, k) or [-params.B, params.A]
        return _near(rng, float(rng.choice(ends)))
    if r < 0.65:
        return _near(rng, float(rng.choice([-params.B, params.A, -v / params.T])))
    return float(rng.uniform(-params.B - 0.5, params.A + 0.5))


def uniform_cases(rng: np.random.Generator, n: int) -> Iterator[Case]:
    """Every input independent and uniform: mostly off the annulus, a broad sweep."""
    for _ in range(n):
        p = _params(rng)
        vl = float(rng.uniform(0.0, 10.0)) if rng.random() < 0.9 else -float(rng.random())
        waypoint = RelativeWaypoint(
            x=float(rng.uniform(-5.0, 40.0)),
            y=float(rng.uniform(-3.0, 3.0)) * (1.0 if rng.random() < 0.7 else 10.0),
            vl=vl,
            vh=vl + float(rng.uniform(-0.5, 12.0)),
        )
        k = float(rng.uniform(-1.2, 1.2)) / p.eps * (1.0 if rng.random() < 0.5 else 0.05)
        v = float(rng.uniform(0.0, 25.0))
        yield Case(p, v, waypoint, k, float(rng.uniform(-p.B - 1.0, p.A + 1.0)))


def boundary_cases(rng: np.random.Generator, n: int) -> Iterator[Case]:
    """Waypoints near the annulus edge, limits near A T and B T, v near vl or vh, a at
    (or a few ulps off) the breakpoints of Go: where a wrong comparison would show."""
    for _ in range(n):
        p = _params(rng)
        k = _curvature(rng, p.eps)
        u = rng.random()
        offset_unit = _near(rng, float(rng.choice([-1.0, 1.0]))) if u < 0.4 else rng.uniform(-1, 1)
        max_length = 40.0 if k == 0.0 else min(40.0, 3.3 / abs(k))
        length = float(rng.uniform(0.0, 1.0) ** 2) * max_length + float(rng.uniform(0, 2 * p.eps))
        x, y = _on_annulus(rng, k, p.eps, length, float(offset_unit) * p.eps)
        if rng.random() < 0.05:
            x = _near(rng, 0.0) if rng.random() < 0.5 else abs(x) * 1e-9
        vl, vh = _limits(rng, p)
        waypoint = RelativeWaypoint(x=x, y=y, vl=vl, vh=vh)
        v = _speed(rng, vl, vh)
        yield Case(p, v, waypoint, k, _acceleration(rng, p, v, waypoint, k))


def dyadic_cases(rng: np.random.Generator, n: int) -> Iterator[Case]:
    """Small dyadic values (multiples of 1/8): exact ties (w = vh, |band| = eps, distance
    margin exactly 0) occur often, so every < versus <= is exercised."""
    grid = 0.125
    made = 0
    while made < n:
        p = ModelParams(
            A=float(rng.integers(1, 9)) * 0.5,
            B=float(rng.integers(1, 9)) * 0.5,
            T=float(rng.choice([0.125, 0.25, 0.5, 1.0])),
            eps=float(rng.choice([0.5, 1.0, 2.0])),
        )
        vl = float(rng.integers(0, 12)) * 0.5
        waypoint = RelativeWaypoint(
            x=float(rng.integers(-2, 40)) * grid * 2,
            y=float(rng.integers(-24, 25)) * grid,
            vl=vl,
            vh=vl + max(p.A, p.B) * p.T + float(rng.integers(-1, 12)) * grid * 2,
        )
        k = float(rng.integers(-8, 9)) * grid / p.eps
        band = Fraction(k) * (
            Fraction(waypoint.x) ** 2 + Fraction(waypoint.y) ** 2 - Fraction(p.eps) ** 2
        ) / 2 - Fraction(waypoint.y)
        if abs(band) > p.eps and rng.random() < 0.85:
            continue  # mostly on the annulus or exactly on its edge
        made += 1
        v = float(rng.integers(0, 60)) * grid
        a = float(rng.integers(int(-p.B / grid) - 2, int(p.A / grid) + 3)) * grid
        yield Case(p, v, waypoint, k, a)


def all_cases(seed: int = 20190101) -> list[Case]:
    rng = np.random.default_rng(seed)
    return [
        *uniform_cases(rng, N_RANDOM),
        *boundary_cases(rng, N_BOUNDARY),
        *dyadic_cases(rng, N_DYADIC),
    ]


@pytest.fixture(scope="module")
def cases() -> list[Case]:
    return all_cases()


# -- the parser ---------------------------------------------------------------------------


def test_parser_precedence_and_terms() -> None:
    """The parser follows KeYmaera X: & tighter than |, * tighter than +, -x^2 = -(x^2),
    left-associative - and /; evaluation is exact."""

    def value(text: str, **env: Fraction) -> bool:
        function, order = compile_formula(parse(text))
        return bool(function(*(env[name] for name in order)))

    assert value("1<2 | 2<1 & 3<1")  # 1<2 | (2<1 & 3<1)
    assert not value("(1<2 | 2<1) & 3<1")
    assert value("2+3*4=14 & 10-4-3=3 & 8/4/2=1 & -2^2=-4 & -x*y=-(x*y)", x=Fraction(3), y=2)
    assert value("abs(-3)=3 & abs(x)*eps()<=1", x=Fraction(-1, 3), eps=Fraction(3))
    assert value("1/10+2/10=3/10 & 0.1+0.2=0.3")  # exact, not floats
    assert value("((1<2))&(2>1|1>=2)&!(1=2)&1!=2")
    assert not value("1 = 2 | (3 <= 2 & 1 < 2)")
    with pytest.raises(ValueError):
        parse("1 < 2 &")
    with pytest.raises(ValueError):
        parse("1 < (2 | 3)")


def test_parser_reads_the_modelplex_file() -> None:
    """The file parses completely and mentions exactly the expected symbols."""
    variables, constants = symbols(parse(KYX_TEXT))
    assert variables == {
        "xgpost",
        "ygpost",
        "kpost",
        "apost",
        "vlpost",
        "vhpost",
        "v",
        "vpost",
        "tpost",
    }
    assert constants == {"A", "B", "T", "eps"}
    shared = Path("/work/shared/modelplex/ctrl_monitor.kyx.txt")
    if shared.exists():
        assert shared.read_text().strip() in KYX_TEXT


# -- agreement ------------------------------------------------------------------------------


def _disagreements(monitor: KyxMonitor, cases: list[Case]) -> list[tuple[Case, bool, bool]]:
    found = []
    for case in cases:
        expected, got = monitor(case), gateway_monitor(case)
        if expected != got:
            found.append((case, expected, got))
    return found


def test_check_ctrl_agrees_with_modelplex(cases: list[Case]) -> None:
    """check_ctrl(...).ok equals KeYmaera X's controller monitor, evaluated exactly, on
    uniform, boundary and exact-tie cases (v >= 0, as README's comparison assumes)."""
    monitor = kyx_monitor()
    accepted = 0
    disagreements = []
    for case in cases:
        expected, got = monitor(case), gateway_monitor(case)
        accepted += expected
        if expected != got:
            disagreements.append(f"{case}: ModelPlex {expected}, check_ctrl {got}")
    assert len(cases) >= 30_000
    assert not disagreements, f"{len(disagreements)} disagreements:\n" + "\n".join(
        disagreements[:20]
    )
    # Not vacuous: both verdicts occur often.
    assert 5_000 < accepted < len(cases) - 5_000, accepted


def test_boundary_cases_sit_on_the_boundary(cases: list[Case]) -> None:
    """The boundary generator really produces near-ties: among its cases, flipping a by a
    few ulps changes the verdict often (otherwise the agreement test proves less)."""
    monitor = kyx_monitor()
    boundary = cases[N_RANDOM : N_RANDOM + 2_000]
    flips = 0
    for case in boundary:
        moved = Case(case.params, case.v, case.waypoint, case.k, _ulps(case.a, 8))
        moved_down = Case(case.params, case.v, case.waypoint, case.k, _ulps(case.a, -8))
        flips += monitor(moved) != monitor(moved_down)
    assert flips >= 100, flips


def test_agreement_test_can_fail(cases: list[Case]) -> None:
    """The comparison has teeth: reading the file with the axes unswapped, or with | binding
    tighter than &, disagrees with check_ctrl on many of the same cases."""
    sample = cases[N_RANDOM : N_RANDOM + 3_000]
    unswapped = _disagreements(kyx_monitor(swap_axes=False), sample)
    wrong_precedence = _disagreements(kyx_monitor(or_binds_tighter=True), sample)
    assert len(unswapped) > 50
    assert len(wrong_precedence) > 50


NEGATIVE_SPEED = Case(REFERENCE, -0.1, RelativeWaypoint(x=50.0, y=0.0, vl=0.0, vh=18.0), 0.0, 3.5)


def test_negative_speed_is_rejected_like_modelplex() -> None:
    """A sensed v < 0 is outside the model: ModelPlex's monitor rejects it (`v>=0`)."""
    assert not kyx_monitor()(NEGATIVE_SPEED)
    assert not gateway_monitor(NEGATIVE_SPEED)
