"""The box a decision must have been checked on, rebuilt from the logged inputs alone.

The audit does not trust the relative box the engine logged: it rebuilds the set of
states the rover may really be in at the decision's actuation from what the log holds
(the state sample, its receipt time, the decision's clocks, the plan's waypoint, the
parameters, the run's config and the curvatures of the commands in force), with code
of its own (MODEL.md "Frame and variables", "Plant"), and
:func:`implied_box` is the one place that rule lives. The engine's rule will become
tighter (prediction along the decisions in force); this function is then updated to
match, and the audit keeps flagging any logged box narrower than it.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

FRAME_REL_ERROR = 2.0**-49
"""Bound of this module's frame transform error relative to |d_east| + |d_north|: two
rounded subtractions (2^-53 each), cos and sin within 8 ulps of [0.5, 1) (2^-50), two
rounded products and a rounded sum (2^-53 each): under 2^-49 with margin."""
FRAME_ABS_ERROR = 2.0**-1071
"""Absolute allowance for the five roundings that may underflow (each <= 2^-1075)."""


def _up(value: float) -> float:
    return math.nextafter(value, math.inf)


def _down(value: float) -> float:
    return math.nextafter(value, -math.inf)


def seconds_to_ns(seconds: float) -> int:
    """A configured duration in integer nanoseconds (the config's seconds at ns
    resolution: 0.02 is 20 000 000 ns, not the float's 20 000 000.0000000004)."""
    return round(Fraction(seconds) * 1_000_000_000)


@dataclass(frozen=True)
class ImpliedBox:
    """The states the logged inputs allow at actuation, in the robot frame of the
    sample: the waypoint in [x_lo, x_hi] x [y_lo, y_hi], the speed in [v_lo, v_hi]
    (bounds rounded outward: the real-valued set is inside). ``x``, ``y``, ``v`` are the
    centre; ``dxy``, ``dv`` the half-widths; ``age_ns`` and ``kappa`` what widened it."""

    x: float
    y: float
    v: float
    dxy: float
    dv: float
    x_lo: float
    x_hi: float
    y_lo: float
    y_hi: float
    v_lo: float
    v_hi: float
    age_ns: int
    kappa: float


def curvature_in_force(
    times_ns: Sequence[int], curvatures: Sequence[float], since_ns: int, before: int, eps: float
) -> float:
    """The largest |k| of the commands in force at any time from ``since_ns`` until the
    decision: the one in force at ``since_ns`` and every later one, among the first
    ``before`` commands (``times_ns`` ascending, ``curvatures`` their |k|). With none in
    force at ``since_ns``: at least 1/eps, the largest curvature Ann admits (rounded up)."""
    first = bisect.bisect_right(times_ns, since_ns, 0, before) - 1  # in force at since_ns
    window = curvatures[max(first, 0) : before]
    bound = max(window, default=0.0)
    if first < 0:
        bound = max(bound, _up(1.0 / eps))
    return bound


def implied_box(
    *,
    wp_east: float,
    wp_north: float,
    east: float,
    north: float,
    psi: float,
    v: float,
    pos_err: float,
    v_err: float,
    stamp_ns: int,
    stamp_err_ns: int,
    received_mono_ns: int,
    decided_mono_ns: int,
    decided_wall_ns: int,
    A: float,
    B: float,
    max_clock_skew_ns: int,
    actuation_bound_ns: int,
    kappa: float,
) -> ImpliedBox:
    """The box the decision must be checked on (see the module docstring). The rule:

    1. Frame (MODEL.md "Frame and variables"): the waypoint relative to the sensed pose,
       (x, y) = R(-psi) (wp - position), with a rigorous bound of this transform's
       rounding (``FRAME_REL_ERROR`` of |d_east| + |d_north|, ``FRAME_ABS_ERROR``) plus
       the sensing error ``pos_err``; the speed v with ``v_err``.
    2. Age: how long before actuation the sample may have been measured, in ns:
       ``max(decided_mono - received_mono, decided_wall - stamp + max_clock_skew +
       stamp_err) + actuation_bound``, at least the actuation bound (a sensor clock
       ahead by up to the skew bound makes its stamp look younger; the stamp has its own
       error; the command is executed up to the actuation bound after the check).
    3. Motion over that age (MODEL.md "Plant": v' = a in [-B, A], v >= 0, curvature at
       most ``kappa``, the largest |k| in force since the measurement): the robot drives
       at most S = v_hi age + A age^2 / 2; the waypoint moves by at most S (the robot's
       displacement) plus r kappa S (the heading's turn, r = |x| + |y| + 2 dxy bounds its
       distance) in each coordinate; the speed changes by at most max(A, B) age.
    Every step rounds up, so the real-valued set is inside the box.
    """
    d_east = wp_east - east
    d_north = wp_north - north
    cos_psi, sin_psi = math.cos(psi), math.sin(psi)
    x = cos_psi * d_east + sin_psi * d_north
    y = cos_psi * d_north - sin_psi * d_east
    spread = _up(abs(d_east) + abs(d_north))
    frame = _up(_up(spread * FRAME_REL_ERROR) + FRAME_ABS_ERROR)
    dxy = _up(frame + pos_err)
    dv = v_err

    measured_ns = max(
        decided_mono_ns - received_mono_ns,
        decided_wall_ns - stamp_ns + max_clock_skew_ns + stamp_err_ns,
        0,
    )
    age_ns = measured_ns + actuation_bound_ns
    if age_ns > 0:
        age_s = _up(age_ns / 1e9)
        v_high = _up(v + v_err)
        driven = _up(_up(v_high * age_s) + _up(_up(0.5 * A * age_s) * age_s))
        distance = _up(_up(abs(x) + abs(y)) + _up(2.0 * dxy))
        moved = _up(driven + _up(_up(distance * kappa) * driven))
        dxy = _up(dxy + moved)
        dv = _up(dv + _up(max(A, B) * age_s))
    return ImpliedBox(
        x=x,
        y=y,
        v=v,
        dxy=dxy,
        dv=dv,
        x_lo=_down(x - dxy),
        x_hi=_up(x + dxy),
        y_lo=_down(y - dxy),
        y_hi=_up(y + dxy),
        v_lo=max(0.0, _down(v - dv)) if dv > 0.0 else v,
        v_hi=_up(v + dv) if dv > 0.0 else v,
        age_ns=age_ns,
        kappa=kappa,
    )


def measurement_ns(
    *,
    stamp_ns: int,
    stamp_err_ns: int,
    received_mono_ns: int,
    decided_mono_ns: int,
    decided_wall_ns: int,
    max_clock_skew_ns: int,
) -> int:
    """The earliest monotonic time the sample may have been measured at (the start of
    the window whose curvatures :func:`curvature_in_force` bounds)."""
    measured = max(
        decided_mono_ns - received_mono_ns,
        decided_wall_ns - stamp_ns + max_clock_skew_ns + stamp_err_ns,
        0,
    )
    return decided_mono_ns - measured


def contains(
    outer: tuple[float, float, float, float, float],
    inner: ImpliedBox,
) -> str:
    """ "" if the logged box ``outer`` = (x, y, v, dxy, dv) holds ``inner``, else which
    side it cuts (a logged box narrower than the logged inputs imply: the engine
    under-widened). A relative 1e-12 is allowed for the rounding of the bound's own
    arithmetic (two honest computations of it differ by ulps), nothing more."""
    x, y, v, dxy, dv = outer
    tol_xy = 1e-12 * (abs(inner.x) + abs(inner.y) + inner.dxy) + 1e-300
    tol_v = 1e-12 * (abs(inner.v) + inner.dv) + 1e-300
    cuts: list[str] = []
    if x - dxy > inner.x - inner.dxy + tol_xy or x + dxy < inner.x + inner.dxy - tol_xy:
        cuts.append("x")
    if y - dxy > inner.y - inner.dxy + tol_xy or y + dxy < inner.y + inner.dxy - tol_xy:
        cuts.append("y")
    v_lo = max(0.0, v - dv)
    inner_v_lo = max(0.0, inner.v - inner.dv)
    if v_lo > inner_v_lo + tol_v or v + dv < inner.v + inner.dv - tol_v:
        cuts.append("v")
    return ", ".join(cuts)
