"""The state at actuation, predicted along the decisions in force (docs/model.md, "Plant").

The controller monitor is evaluated at the state the rover is in when a decision takes
effect; the sensed sample is older. Between the sample's measurement and the decision's
actuation the plant drives the decisions in force: the closed-form arcs of docs/model.md
("Plant": constant k and a, s = v t + a t^2 / 2, braking stopping at v = 0). This module
encloses the relative waypoint and the speed after such a stretch, soundly, where the
stretch is a sequence of ``Piece``s each with

- a duration known only to lie in [tau_lo, tau_hi] (the measurement time is known to
  within the clock-skew bound, the actuation to within its bound), and
- a curvature in [k_lo, k_hi] and an acceleration in [a_lo, a_hi] (around a switch of
  decisions either one may be in force: the hull of both).

The enclosure of one piece, from a box (centre c, half-width r in the max norm) and a
speed interval [v_lo, v_hi]: the arc length driven lies in [s_lo, s_hi]; the nominal
motion is the arc of the middle curvature k_n over the middle length s_n, moving c to
c' = R(-th_n)(c - P(k_n, s_n)). Any real motion of the piece ends within

    e = ds |(k_n x, k_n y - 1)| + dk s_hi (|c| + s_hi) + dk s_hi^2 / 2

of c' (Euclidean; dk, ds the half-widths of the curvature and length intervals: the
heading differs by at most dth = dk s_hi + |k_n| ds, the robot's position by at most
dk s^2/2 + ds, and a heading error dth moves a point at distance rho by at most
rho dth) -- sharpened for the length: along the nominal arc the waypoint turns about
the arc's centre at |(k_n x, k_n y - 1)| per metre, so a length error ds moves it by at
most ds times that (1 on a straight line, about 1 for a waypoint on the arc's circle)
instead of ds (1 + |k_n| rho); and the box's own width turns with the heading: r' = r (|cos th_n| +
|sin th_n| + 2 dth) + e, plus the rounding of computing c' (bounded by a relative 2^-40
of the magnitudes involved). Every bound is rounded up.

Along an arc of the decision's own curvature the waypoint stays on its circle (the
annulus is invariant under the plant), which a box cannot show: the engine checks the
monitor on several boxes, each for a part of the uncertain end time (``split``), when
the whole enclosure is inconclusive.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import NamedTuple, TypeVar

from roverguard.monitor.arith import up

# The rounding of the nominal transform (a handful of correctly rounded operations and
# sin/cos within 1 ulp): a relative 2^-40 of |c| + s covers it with a wide margin.
TRANSFORM_REL_ERROR = 2.0**-40
TRANSFORM_ABS_ERROR = 1e-300

H = TypeVar("H")


class Piece(NamedTuple):
    """A stretch of the plant under the decisions possibly in force (durations in s)."""

    tau_lo: float
    tau_hi: float
    k_lo: float
    k_hi: float
    a_lo: float
    a_hi: float
    # A yaw-rate actuator's largest |omega - k v| over the piece, rad/s: the heading may
    # differ from k s by up to this times the duration (EngineConfig.steering).
    turn_rate_error: float = 0.0


class Enclosure(NamedTuple):
    """The relative waypoint (x, y) within ``r`` in the max norm, and the speed in
    [v_lo, v_hi] (m, m/s)."""

    x: float
    y: float
    r: float
    v_lo: float
    v_hi: float


def distance_driven(v: float, a: float, tau: float) -> float:
    """The arc length of docs/model.md's plant from speed v at acceleration a for tau
    seconds, braking stopping at v = 0 (the real value; the caller rounds)."""
    if a >= 0.0 or v + a * tau >= 0.0:
        return v * tau + 0.5 * a * tau * tau
    return v * v / (-2.0 * a)


def _arc_length_bounds(piece: Piece, v_lo: float, v_hi: float) -> tuple[float, float]:
    """[s_lo, s_hi] driven over the piece: the distance grows with v, a and tau.
    The float evaluation is widened by a relative 2^-40 outward."""
    s_lo = distance_driven(v_lo, piece.a_lo, piece.tau_lo)
    s_hi = distance_driven(v_hi, piece.a_hi, piece.tau_hi)
    s_lo = max(0.0, s_lo - abs(s_lo) * TRANSFORM_REL_ERROR - TRANSFORM_ABS_ERROR)
    s_hi = up(s_hi + abs(s_hi) * TRANSFORM_REL_ERROR + TRANSFORM_ABS_ERROR)
    return s_lo, s_hi


def _speed_bounds(piece: Piece, v_lo: float, v_hi: float) -> tuple[float, float]:
    """The speed after the piece: v' = a while v > 0, stopping at 0."""
    lo_tau = piece.tau_hi if piece.a_lo < 0.0 else piece.tau_lo
    hi_tau = piece.tau_hi if piece.a_hi > 0.0 else piece.tau_lo
    low = v_lo + piece.a_lo * lo_tau
    high = v_hi + piece.a_hi * hi_tau
    low = max(0.0, low - abs(low) * TRANSFORM_REL_ERROR - TRANSFORM_ABS_ERROR)
    high = max(0.0, up(high + abs(high) * TRANSFORM_REL_ERROR + TRANSFORM_ABS_ERROR))
    return low, high


def _arc_displacement(k: float, s: float) -> tuple[float, float, float]:
    """(P_x, P_y, th): where an arc of curvature k and length s takes the robot, in its
    frame at the start (docs/model.md, Plant), in forms that stay accurate as k s -> 0."""
    th = k * s
    if th == 0.0:
        return s, 0.0, 0.0
    half = 0.5 * th
    sin_half = math.sin(half)
    px = math.sin(th) / k
    py = 2.0 * sin_half * sin_half / k
    return px, py, th


def drive(
    x: float, y: float, v: float, k: float, a: float, tau: float
) -> tuple[float, float, float]:
    """The relative waypoint and the speed after the plant's arc (docs/model.md, Plant)
    of curvature k at acceleration a for tau seconds from speed v, braking stopping at
    v = 0: one motion, in floats (no enclosure; ``advance`` bounds every motion)."""
    s = distance_driven(v, a, tau)
    px, py, th = _arc_displacement(k, s)
    cos_th, sin_th = math.cos(th), math.sin(th)
    dx, dy = x - px, y - py
    return cos_th * dx + sin_th * dy, -sin_th * dx + cos_th * dy, max(0.0, v + a * tau)


INFLATE = 1.0 + 2.0**-40
"""The bounds below are sums and products of a few dozen non-negative floats: each
rounding errs by at most 2^-53 relative, so inflating the rounded total by 2^-40 (and
adding ``TRANSFORM_ABS_ERROR`` against underflow) bounds the real value; one step per
bound instead of one per operation."""


def advance(box: Enclosure, piece: Piece) -> Enclosure:
    """The enclosure after ``piece`` (the module docstring gives the bound)."""
    s_lo, s_hi = _arc_length_bounds(piece, box.v_lo, box.v_hi)
    v_lo, v_hi = _speed_bounds(piece, box.v_lo, box.v_hi)
    k_n = 0.5 * piece.k_lo + 0.5 * piece.k_hi
    dk = max(piece.k_hi - k_n, k_n - piece.k_lo) * INFLATE + TRANSFORM_ABS_ERROR
    s_n = 0.5 * s_lo + 0.5 * s_hi
    ds = max(s_hi - s_n, s_n - s_lo) * INFLATE + TRANSFORM_ABS_ERROR
    px, py, th = _arc_displacement(k_n, s_n)
    cos_th, sin_th = math.cos(th), math.sin(th)
    bx, by = box.x, box.y
    dx, dy = bx - px, by - py
    x = cos_th * dx + sin_th * dy
    y = -sin_th * dx + cos_th * dy
    rho = math.hypot(bx, by) + s_hi
    # A yaw-rate actuator's extra turn: the waypoint turns that much more about the
    # robot (rho times it) and the robot's path bends by at most s_hi times it.
    extra_turn = piece.turn_rate_error * piece.tau_hi
    heading = (dk * s_hi + abs(k_n) * ds + extra_turn) * INFLATE
    # Along the nominal arc the waypoint turns about the circle's centre (0, 1/k_n) in
    # the robot frame at the constant rate |(k_n x, k_n y - 1)| per metre driven; the
    # subtraction may cancel, so its rounding is bounded absolutely.
    flow = math.hypot(k_n * bx, k_n * by - 1.0) + 2.0**-50 * (abs(k_n * by) + 1.0)
    deviation = ds * flow + dk * s_hi * rho + 0.5 * dk * s_hi * s_hi + extra_turn * (rho + s_hi)
    turn = abs(cos_th) + abs(sin_th) + 2.0 * heading
    rounding = (abs(bx) + abs(by) + abs(px) + abs(py)) * TRANSFORM_REL_ERROR
    r = (box.r * turn + deviation + rounding) * INFLATE + TRANSFORM_ABS_ERROR
    return Enclosure(x=x, y=y, r=r, v_lo=v_lo, v_hi=v_hi)


def merge_stretches(
    stretches: Iterable[tuple[float, H | None]],
) -> list[tuple[float, H]] | None:
    """Consecutive stretches under the same decisions' hull as one (the same motions: a
    controller that holds its decision adds no pieces), durations summed (integer ns:
    exactly);
    None at the first stretch without a hull (read no further)."""
    merged: list[tuple[float, H]] = []
    for ns, hull in stretches:
        if hull is None:
            return None
        if merged and merged[-1][1] == hull:
            merged[-1] = (merged[-1][0] + ns, hull)
        else:
            merged.append((ns, hull))
    return merged


def advance_all(box: Enclosure, pieces: list[Piece]) -> Enclosure:
    for piece in pieces:
        box = advance(box, piece)
    return box


def widen(box: Enclosure, position: float, speed: float) -> Enclosure:
    """``box`` widened by an allowance for motion beyond the model (m, m/s)."""
    if position == 0.0 and speed == 0.0:
        return box
    return Enclosure(
        x=box.x,
        y=box.y,
        r=up(box.r + position),
        v_lo=max(0.0, box.v_lo - speed - abs(box.v_lo) * TRANSFORM_REL_ERROR),
        v_hi=up(box.v_hi + speed),
    )
