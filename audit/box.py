"""The box a decision must have been checked on, rebuilt from the logged inputs alone.

The audit does not trust the relative box the engine logged: it rebuilds the set of
states the rover may really be in at the decision's actuation from what the log holds
(the state sample, its receipt time, the decision's clocks, the plan's waypoint, the
parameters, the run's config and the curvatures of the commands in force), with code
of its own (docs/model.md "Frame and variables", "Plant"), and
:func:`implied_box` is the one place that rule lives. The engine's rule will become
tighter (prediction along the decisions in force); this function is then updated to
match, and the audit keeps flagging any logged box narrower than it.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

from roverguard.audit.reading import _Sample
from roverguard.schemas.plan import Waypoint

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


def _square(
    x: float,
    y: float,
    dxy: float,
    v: float,
    dv: float,
    v_lo: float,
    v_hi: float,
    *,
    age_ns: int,
    kappa: float,
) -> ImpliedBox:
    """The box of centre (x, y) and half-width ``dxy`` in both coordinates (bounds
    rounded outward), and the speed's centre, half-width and bounds as given."""
    x_lo, x_hi, y_lo, y_hi = _down(x - dxy), _up(x + dxy), _down(y - dxy), _up(y + dxy)
    return ImpliedBox(x, y, v, dxy, dv, x_lo, x_hi, y_lo, y_hi, v_lo, v_hi, age_ns, kappa)


@dataclass(frozen=True)
class LoggedInputs:
    """What the log says of one decision's box: the plan's waypoint, the state sample
    (pose, speed, sensing errors, stamp and its error), its receipt and the decision's
    clocks (ns), and the run's bounds on clock skew and actuation delay (ns)."""

    waypoint: Waypoint
    sample: _Sample
    received_mono_ns: int
    decided_mono_ns: int
    decided_wall_ns: int
    max_clock_skew_ns: int
    actuation_bound_ns: int

    def measured_ns(self) -> int:
        """How long before the decision the sample may have been measured, in ns
        (docs/model.md "Frame and variables": a sensor clock ahead by up to the skew bound
        makes its stamp look younger; the stamp has its own error)."""
        return max(
            self.decided_mono_ns - self.received_mono_ns,
            self.decided_wall_ns
            - self.sample.stamp_ns
            + self.max_clock_skew_ns
            + self.sample.stamp_err_ns,
            0,
        )

    def measurement_ns(self) -> int:
        """The earliest monotonic time the sample may have been measured at (the start of
        the window whose curvatures :func:`curvature_in_force` bounds)."""
        return self.decided_mono_ns - self.measured_ns()

    def frame_box(self) -> tuple[float, float, float]:
        """:func:`frame_box` of the waypoint relative to the sample's pose."""
        s = self.sample
        return frame_box(self.waypoint.east, self.waypoint.north, s.east, s.north, s.psi, s.pos_err)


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


def frame_box(
    wp_east: float, wp_north: float, east: float, north: float, psi: float, pos_err: float
) -> tuple[float, float, float]:
    """(x, y, dxy): the waypoint relative to the sensed pose, (x, y) = R(-psi) (wp -
    position), and a half-width holding the transform's rounding (``FRAME_REL_ERROR`` of
    |d_east| + |d_north|, ``FRAME_ABS_ERROR``) and the sensing error."""
    d_east = wp_east - east
    d_north = wp_north - north
    cos_psi, sin_psi = math.cos(psi), math.sin(psi)
    x = cos_psi * d_east + sin_psi * d_north
    y = cos_psi * d_north - sin_psi * d_east
    spread = _up(abs(d_east) + abs(d_north))
    frame = _up(_up(spread * FRAME_REL_ERROR) + FRAME_ABS_ERROR)
    return x, y, _up(frame + pos_err)


def implied_box(inputs: LoggedInputs, *, A: float, B: float, kappa: float) -> ImpliedBox:
    """The box the decision must be checked on (see the module docstring). The rule:

    1. Frame (docs/model.md "Frame and variables"): the waypoint relative to the sensed pose,
       (x, y) = R(-psi) (wp - position), with a rigorous bound of this transform's
       rounding (``FRAME_REL_ERROR`` of |d_east| + |d_north|, ``FRAME_ABS_ERROR``) plus
       the sensing error ``pos_err``; the speed v with ``v_err``.
    2. Age: how long before actuation the sample may have been measured, in ns:
       ``max(decided_mono - received_mono, decided_wall - stamp + max_clock_skew +
       stamp_err) + actuation_bound``, at least the actuation bound (a sensor clock
       ahead by up to the skew bound makes its stamp look younger; the stamp has its own
       error; the command is executed up to the actuation bound after the check).
    3. Motion over that age (docs/model.md "Plant": v' = a in [-B, A], v >= 0, curvature at
       most ``kappa``, the largest |k| in force since the measurement): the robot drives
       at most S = v_hi age + A age^2 / 2; the waypoint moves by at most S (the robot's
       displacement) plus r kappa S (the heading's turn, r = |x| + |y| + 2 dxy bounds its
       distance) in each coordinate; the speed changes by at most max(A, B) age.
    Every step rounds up, so the real-valued set is inside the box.
    """
    x, y, dxy = inputs.frame_box()
    v = inputs.sample.v
    dv = inputs.sample.v_err
    age_ns = inputs.measured_ns() + inputs.actuation_bound_ns
    if age_ns > 0:
        age_s = _up(age_ns / 1e9)
        v_high = _up(v + inputs.sample.v_err)
        driven = _up(_up(v_high * age_s) + _up(_up(0.5 * A * age_s) * age_s))
        distance = _up(_up(abs(x) + abs(y)) + _up(2.0 * dxy))
        moved = _up(driven + _up(_up(distance * kappa) * driven))
        dxy = _up(dxy + moved)
        dv = _up(dv + _up(max(A, B) * age_s))
    v_lo = max(0.0, _down(v - dv)) if dv > 0.0 else v
    v_hi = _up(v + dv) if dv > 0.0 else v
    return _square(x, y, dxy, v, dv, v_lo, v_hi, age_ns=age_ns, kappa=kappa)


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


# -- the predicted box (the engine's rule "predicted"), transcribed independently --------
#
# docs/model.md "Plant" between the measurement and the actuation: the commands in force,
# each taking effect up to the actuation bound after its decision; arcs of constant k
# and a, braking stopping at v = 0. The engine (monitor/predict.py) encloses the relative
# waypoint after each stretch ("piece") of known or bounded duration; this is the same
# bound, written again from its statement:
#   the length driven s in [s_lo, s_hi]; nominal arc (k_n, s_n) at the middles;
#   centre c' = R(-k_n s_n) (c - P(k_n, s_n));
#   heading error dth = dk s_hi + |k_n| ds; deviation
#   e = ds |(k_n x, k_n y - 1)| + dk s_hi (|c| + s_hi) + dk s_hi^2 / 2;
#   half-width r' = r (|cos| + |sin| + 2 dth) + e + rounding (2^-40 of the magnitudes).
# The audit's frame transform is its own and tighter (2^-49): its box is inside the
# engine's when both follow the rule.

_REL = 2.0**-40
_TINY = 1e-300


@dataclass(frozen=True)
class Command:
    """A command as the plant executes it: decided at ``t_ns`` (mono), curvature, acceleration."""

    t_ns: int
    k: float
    a: float


def _driven(v: float, a: float, tau: float) -> float:
    if a >= 0.0 or v + a * tau >= 0.0:
        return v * tau + 0.5 * a * tau * tau
    return v * v / (-2.0 * a)


def _piece(
    state: tuple[float, float, float, float, float],
    tau_lo: float,
    tau_hi: float,
    hull: tuple[float, float, float, float],
) -> tuple[float, float, float, float, float]:
    """(x, y, r, v_lo, v_hi) after a stretch under curvatures [k_lo, k_hi] and
    accelerations [a_lo, a_hi] lasting tau_lo to tau_hi seconds."""
    x, y, r, v_lo, v_hi = state
    k_lo, k_hi, a_lo, a_hi = hull
    s_lo = _driven(v_lo, a_lo, tau_lo)
    s_hi = _driven(v_hi, a_hi, tau_hi)
    s_lo = max(0.0, s_lo - abs(s_lo) * _REL - _TINY)
    s_hi = _up(s_hi + abs(s_hi) * _REL + _TINY)
    low = v_lo + a_lo * (tau_hi if a_lo < 0.0 else tau_lo)
    high = v_hi + a_hi * (tau_hi if a_hi > 0.0 else tau_lo)
    new_v_lo = max(0.0, low - abs(low) * _REL - _TINY)
    new_v_hi = max(0.0, _up(high + abs(high) * _REL + _TINY))
    k_n = 0.5 * k_lo + 0.5 * k_hi
    dk = _up(max(k_hi - k_n, k_n - k_lo))
    s_n = 0.5 * s_lo + 0.5 * s_hi
    ds = _up(max(s_hi - s_n, s_n - s_lo))
    th = k_n * s_n
    if th == 0.0:
        px, py = s_n, 0.0
    else:
        px = math.sin(th) / k_n
        py = 2.0 * math.sin(0.5 * th) ** 2 / k_n
    c, s = math.cos(th), math.sin(th)
    new_x = c * (x - px) + s * (y - py)
    new_y = c * (y - py) - s * (x - px)
    rho = _up(_up(math.hypot(x, y)) + s_hi)
    dth = _up(_up(dk * s_hi) + _up(abs(k_n) * ds))
    flow = _up(_up(math.hypot(k_n * x, k_n * y - 1.0)) * (1.0 + 2.0**-40) + 2.0**-1000)
    e = _up(_up(_up(ds * flow) + _up(_up(dk * s_hi) * rho)) + _up(_up(0.5 * dk) * _up(s_hi * s_hi)))
    turn = _up(_up(abs(c) + abs(s)) + _up(2.0 * dth))
    rounding = _up(_up(_up(abs(x) + abs(y)) + _up(abs(px) + abs(py))) * _REL + _TINY)
    return new_x, new_y, _up(_up(_up(r * turn) + e) + rounding), new_v_lo, new_v_hi


def _in_force_hull(
    history: Sequence[Command], t0: float, t1: float, act_ns: int, T_ns: int
) -> tuple[float, float, float, float] | None:
    """(k_lo, k_hi, a_lo, a_hi) over the commands possibly in force at some time in
    [t0, t1]: one made by t1 whose successor may take effect after t0. None when no
    command was certainly in force at t0, or one may have outlived its valid_until."""
    ks: list[float] = []
    as_: list[float] = []
    certain = False
    for index, command in enumerate(history):
        if command.t_ns > t1:
            break
        successor = history[index + 1] if index + 1 < len(history) else None
        if successor is not None and successor.t_ns + act_ns <= t0:
            continue  # certainly replaced before t0
        ends = t1 if successor is None else min(t1, successor.t_ns + act_ns)
        if ends > command.t_ns + T_ns:
            return None
        ks.append(command.k)
        as_.append(command.a)
        if command.t_ns + act_ns <= t0:
            certain = True
    if not certain or not ks:
        return None
    return min(ks), max(ks), min(as_), max(as_)


def _exact_stretch(
    state: tuple[float, float, float, float, float],
    history: Sequence[Command],
    t0: int,
    t1: int,
    act_ns: int,
    T_ns: int,
) -> tuple[float, float, float, float, float] | None:
    """The enclosure after [t0, t1] (known duration), cut where a command is made or
    its actuation bound ends."""
    cuts = sorted({t0, t1} | {p for c in history for p in (c.t_ns, c.t_ns + act_ns) if t0 < p < t1})
    # Consecutive stretches under the same commands are one (the engine's rule too).
    stretches: list[tuple[int, tuple[float, float, float, float]]] = []
    for begin, end in itertools.pairwise(cuts):
        if end <= begin:
            continue
        hull = _in_force_hull(history, begin, end, act_ns, T_ns)
        if hull is None:
            return None
        if stretches and stretches[-1][1] == hull:
            stretches[-1] = (stretches[-1][0] + (end - begin), hull)
        else:
            stretches.append((end - begin, hull))
    for ns, hull in stretches:
        tau = ns / 1e9
        state = _piece(state, tau, tau, hull)
    return state


def predicted_part(
    inputs: LoggedInputs,
    *,
    T: float,
    deviation_mps: float,
    deviation_mps2: float,
    history: Sequence[Command],
    split: tuple[int, int, int, int] = (0, 1, 0, 1),
) -> ImpliedBox | None:
    """The states the logged inputs allow at actuation under the rule "predicted", for
    the part ``split`` = (i of n measurement times, j of m actuation times): the sample
    (its own frame transform and sensing error, as :func:`implied_box`) carried along
    ``history`` (the commands made before this decision, in time order). None when the
    rule cannot apply (no command certainly in force at the measurement)."""
    x0, y0, r0 = inputs.frame_box()
    v, v_err = inputs.sample.v, inputs.sample.v_err
    v0_lo = max(0.0, _down(v - v_err)) if v_err > 0.0 else v
    v0_hi = _up(v + v_err) if v_err > 0.0 else v
    slack = inputs.max_clock_skew_ns + inputs.sample.stamp_err_ns
    decided_mono_ns = inputs.decided_mono_ns
    actuation_bound_ns = inputs.actuation_bound_ns
    received_age = decided_mono_ns - inputs.received_mono_ns
    stamp_age = inputs.decided_wall_ns - inputs.sample.stamp_ns
    youngest = max(0, received_age, stamp_age - slack)
    oldest = max(0, received_age, stamp_age + slack)
    i, n, j, m = split
    if not (0 <= i < n and 0 <= j < m):
        return None
    T_ns = round(T * 1e9)
    m_lo, m_hi = decided_mono_ns - oldest, decided_mono_ns - youngest
    a0 = m_lo + (m_hi - m_lo) * i // n
    b0 = m_lo + (m_hi - m_lo) * (i + 1) // n
    start: tuple[float, float, float, float, float] = (x0, y0, r0, v0_lo, v0_hi)
    if b0 > a0:
        hull = _in_force_hull(history, a0, b0, actuation_bound_ns, T_ns)
        if hull is None:
            return None
        start = _piece(start, 0.0, (b0 - a0) / 1e9, hull)
    state = _exact_stretch(start, history, b0, decided_mono_ns, actuation_bound_ns, T_ns)
    if state is None:
        return None
    lo = decided_mono_ns + actuation_bound_ns * j // m
    hi = decided_mono_ns + actuation_bound_ns * (j + 1) // m
    if lo > decided_mono_ns:
        state = _exact_stretch(state, history, decided_mono_ns, lo, actuation_bound_ns, T_ns)
        if state is None:
            return None
    if hi > lo:
        hull = _in_force_hull(history, lo, hi, actuation_bound_ns, T_ns)
        if hull is None:
            return None
        state = _piece(state, 0.0, (hi - lo) / 1e9, hull)
    x, y, r, v_lo, v_hi = state
    horizon = (oldest + actuation_bound_ns) / 1e9
    r = _up(r + _up(deviation_mps * horizon))
    v_lo = max(0.0, v_lo - _up(deviation_mps2 * horizon) - abs(v_lo) * _REL)
    v_hi = _up(v_hi + _up(deviation_mps2 * horizon))
    v_mid = 0.5 * v_lo + 0.5 * v_hi
    dv = _up(0.5 * v_hi - 0.5 * v_lo) if v_hi > v_lo else 0.0
    return _square(x, y, r, v_mid, dv, v_lo, v_hi, age_ns=oldest + actuation_bound_ns, kappa=0.0)
