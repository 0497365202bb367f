"""Plan progress replayed from the logged states, without trusting the engine's record.

docs/model.md "Plans" and the engine contract: decisions are monitored against the plan's
current waypoint. The engine records which waypoint that was; the audit does not take
its word: it replays progress from the logged ``/state`` records (those the engine used,
``rejected`` unset) in log order with the rule of :func:`reached`, and reports every
state at which the engine's recorded progress departs from it. The replayed current
waypoint of each decision is what the audit checks the decision's box and command
against.

Rule: the current waypoint is reached when the sensed position is certainly within eps
of it: for every position the sensing error ``pos_err`` allows (a square of half-width
pos_err around the sensed one), the distance is at most eps, in exact arithmetic. Then
the current waypoint becomes its successor: at a branch, the one the controller named
last (in an accepted setpoint, since the last advance) if it is a successor, else the
first. A waypoint without successors stays current. A new plan (a /plan record after the
first) restarts at its start's first successor.

It is also reached when the path since the previous used state certainly crossed its
ball (:func:`crossed`): a fast rover can pass a goal ball between two samples.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Literal

BAND = 1e-9
"""Within this relative distance of the ball's boundary an engine that rounds its check
of the distance up may not yet advance where the exact distance already allows it: both
are sound (advancing late keeps the reached waypoint's limits longer), so there the
audit follows the engine's record."""


def reached(
    wp_east: float, wp_north: float, east: float, north: float, pos_err: float, eps: float
) -> bool | None:
    """True: the position is certainly within eps of the waypoint (exact arithmetic),
    and not in the rounding band (the engine must advance); False: not certainly within
    eps (it must not); None: certainly within eps by less than ``BAND`` (it may)."""
    de = abs(wp_east - east) + pos_err
    dn = abs(wp_north - north) + pos_err
    d2 = de * de + dn * dn  # rounded: decides only far from the boundary
    e2 = eps * eps
    if d2 > e2 * (1.0 + 4 * BAND):
        return False
    exact_de = abs(Fraction(wp_east) - Fraction(east)) + Fraction(pos_err)
    exact_dn = abs(Fraction(wp_north) - Fraction(north)) + Fraction(pos_err)
    exact = exact_de * exact_de + exact_dn * exact_dn
    limit = Fraction(eps) * Fraction(eps)
    if exact > limit:
        return False
    return True if exact <= limit * (1 - Fraction(BAND)) else None


def crossed(
    wp: tuple[float, float],
    before: Any,
    after: Any,
    *,
    eps: float,
    A: float,
    kappa: float,
) -> bool:
    """The path between two sensed positions certainly came within eps of ``wp``: its
    length is at most L = (v + v_err) dt + A dt^2 / 2 from the first sample (dt between
    the stamps, plus both stamps' errors), its curvature at most ``kappa``, so every
    point of the chord lies within kappa L^2 / 2 of it; with the larger sensing error on
    top, the distance from ``wp`` to the chord must be at most eps minus both. Exact."""
    dt_ns = after.stamp_ns - before.stamp_ns + before.stamp_err_ns + after.stamp_err_ns
    if dt_ns <= 0:
        return False
    dt = Fraction(dt_ns, 10**9)
    length = (Fraction(before.v) + Fraction(before.v_err)) * dt + Fraction(A) * dt * dt / 2
    room = (
        Fraction(eps)
        - max(Fraction(before.pos_err), Fraction(after.pos_err))
        - Fraction(kappa) * length * length / 2
    )
    if room < 0:
        return False
    ax, ay = (
        Fraction(after.east) - Fraction(before.east),
        Fraction(after.north) - Fraction(before.north),
    )
    wx, wy = Fraction(wp[0]) - Fraction(before.east), Fraction(wp[1]) - Fraction(before.north)
    chord = ax * ax + ay * ay
    # Farther apart than the rover can have driven (plus both sensing errors): not a
    # motion of the model, so the chord says nothing about the path.
    reach = length + Fraction(before.pos_err) + Fraction(after.pos_err)
    if chord > reach * reach:
        return False
    t = (
        Fraction(0)
        if chord == 0
        else min(Fraction(1), max(Fraction(0), (wx * ax + wy * ay) / chord))
    )
    dx, dy = wx - t * ax, wy - t * ay
    return dx * dx + dy * dy <= room * room


EventKind = Literal["plan", "state", "decision"]


@dataclass(frozen=True)
class Departure:
    """A state at which the engine's recorded progress is not the replayed one."""

    seq: int
    message: str


@dataclass
class Replay:
    """``current[i]``: the replayed current waypoint at decision i (None: no usable plan
    in force); ``departures``: states where the engine's record departs from it."""

    current: list[str | None] = field(default_factory=list)
    departures: list[Departure] = field(default_factory=list)
    advances: int = 0


def replay(
    events: Sequence[tuple[EventKind, Any]],
    eps_of: Callable[[Any], float],
    *,
    accel_of: Callable[[Any], float] | None = None,
    skew_ns: int = 0,
    history_ns: int | None = None,
) -> Replay:
    """Replay progress over ``events`` in log order: ("plan", plan or None) for each
    /plan record (None: its content is not usable), ("state", state record) and
    ("decision", decision record); ``eps_of(decision)`` the eps it was decided with (the
    states use the last one, else 1 m is never assumed: no decision yet means no eps, and
    the first plan's states are replayed with the eps of the first decision after)."""
    out = Replay()
    # For the crossing rule: the previous used state, and each command's (time, |k|).
    previous: Any = None
    commands: list[tuple[int, float]] = []
    accel: float | None = None
    plan: Any = None
    current: str | None = None
    named: str | None = None
    eps: float | None = None
    # eps comes with the decisions; states before the first decision wait for it.
    first_eps = next((eps_of(value) for kind, value in events if kind == "decision"), None)
    # The engine keeps the curvatures in force for ``history_ns`` (max_state_age_s +
    # max_clock_skew_s + T) before its newest decision, and the one in force then: a
    # crossing since a state older than that is judged with 1/eps, as it does.
    eps = first_eps
    for kind, value in events:
        if kind == "plan":
            plan = value
            named = None
            current = None
            if plan is not None:
                successors = plan.successors(plan.start_id)
                current = successors[0] if successors else None
        elif kind == "decision":
            eps = eps_of(value)
            if accel_of is not None:
                accel = accel_of(value)
            if value.command is not None:
                commands.append((value.decided_mono_ns, abs(value.command.k)))
                if history_ns is not None:
                    horizon = value.decided_mono_ns - history_ns
                    while len(commands) > 1 and commands[1][0] <= horizon:
                        del commands[0]
            out.current.append(current)
            setpoint = value.setpoint
            if (
                current is not None
                and value.outcome == "accepted"
                and setpoint is not None
                and setpoint.waypoint != current
            ):
                named = setpoint.waypoint
        elif kind == "state":
            if value.rejected is not None or plan is None or current is None or eps is None:
                continue
            sample = value.sample
            before, previous = previous, value
            try:
                wp = plan.waypoint(current)
            except KeyError:
                continue
            verdict = reached(wp.east, wp.north, sample.east, sample.north, sample.pos_err, eps)
            if verdict is False and before is not None and accel is not None:
                kappa = _curvature_since(
                    commands, _earliest_measurement(before, value, skew_ns), eps
                )
                if crossed(
                    (wp.east, wp.north), before.sample, sample, eps=eps, A=accel, kappa=kappa
                ):
                    verdict = True
            recorded = value.advanced_to
            successors = plan.successors(current)
            if verdict is None:
                verdict = recorded is not None
            if verdict and successors:
                chosen = named if named in successors else successors[0]
                if recorded != chosen:
                    out.departures.append(
                        Departure(
                            value.seq,
                            f"state {value.seq}: the sensed position is certainly within eps "
                            f"of the current waypoint {current!r}, so {chosen!r} is current "
                            f"next, but the engine recorded "
                            + ("no advance" if recorded is None else f"an advance to {recorded!r}"),
                        )
                    )
                current, named = chosen, None
                out.advances += 1
            elif recorded is not None:
                out.departures.append(
                    Departure(
                        value.seq,
                        f"state {value.seq}: the engine advanced to {recorded!r}, but the "
                        f"sensed position (east {sample.east}, north {sample.north}, error "
                        f"{sample.pos_err}) is not certainly within eps = {eps} of the "
                        f"current waypoint {current!r}",
                    )
                )
    return out


def _earliest_measurement(before: Any, now: Any, skew_ns: int) -> int:
    """The earliest monotonic time the earlier state may have been measured, seen at
    the later state's receipt (its receipt, or its stamp within the skew bound and the
    stamp's own error, whichever is earlier)."""
    slack = skew_ns + before.sample.stamp_err_ns
    age = max(
        0,
        now.received_mono_ns - before.received_mono_ns,
        now.received_wall_ns - before.sample.stamp_ns + slack,
    )
    return int(now.received_mono_ns - age)


def _curvature_since(commands: Sequence[tuple[int, float]], since_ns: int, eps: float) -> float:
    """The largest |k| of the command in force at ``since_ns`` and every later one; at
    least 1/eps when none was in force then."""
    bound = 0.0
    for decided, magnitude in reversed(commands):
        bound = max(bound, magnitude)
        if decided <= since_ns:
            return bound
    return max(bound, 1.0 / eps)
