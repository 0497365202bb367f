"""Every field an actuator reads, against the accepted setpoint or the model's fallback.

docs/model.md "Fallback" and the engine's execution contract, derived here with code of the
audit's own. A command's ``k``, ``a``, ``v_basis``, ``v_target``, ``decided_ns``,
``valid_until_ns``, ``valid_until_wall_ns`` and ``waypoint`` are checked:

* every command: ``decided_ns`` is the decision's monotonic time; it is valid after it and
  for at most T (``valid_until_ns``, ``valid_until_wall_ns``); its waypoint is the
  replayed current one (audit_progress); ``v_target = max(0, v_basis + a T)``, the speed
  profile's value at the end of the cycle.
* accepted: k and a are the setpoint's, or its capped form with ``speed_cap_mps`` (a
  lowered so the profile reaches the cap at T); ``v_basis`` is a speed of the box the
  monitor accepted (audit_box).
* fallback ``brake-blind`` (no state): k = 0, a = -B, v_basis = 0.
* ``brake-stale`` (the state is stale by the engine's rule): a = -B, the last accepted
  k, v_basis the highest speed the rover may have (the implied box's v_hi or above).
* ``brake-steer`` / ``brake-hold`` (fresh state): a = max(-B, -v_basis / T) stepped
  toward 0 until v_basis + a T >= 0 exactly; v_basis as for brake-stale; k the arc
  through the waypoint, k* = 2 y / (x^2 + y^2), with Ann holding on the implied box (the
  audit's own check), or the last accepted k (hold).
* ``projected`` (policy project only): the setpoint's k, and the command passes the
  controller monitor on the implied box (checked with the accepted decisions).

A log written before the engine filled ``v_basis`` (0 in every command while some
``v_target`` > 0) has ``v_target`` checked against the box's speeds instead, and says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

ULPS = 8
"""Tolerance, in ulps of the largest operand, of recomputed float expressions
(v_basis + a T): the same real formula evaluated in another order differs by a few."""


def fallback_acceleration(v: float, B: float, T: float) -> float:
    """a = max(-B, -v / T) (docs/model.md "Fallback") with v + a T >= 0 exactly: brake as
    hard as allowed without reversing; 0 at v <= 0. Derived here on its own: -v / T
    rounded up to a float (the nearest float, or the next one above it when that lies
    below), then the -B floor -- the engine steps the rounded quotient instead."""
    if v <= 0.0:
        return 0.0
    quotient = -Fraction(v) / Fraction(T)
    nearest = float(quotient)  # correctly rounded
    rounded_up = nearest if Fraction(nearest) >= quotient else math.nextafter(nearest, math.inf)
    return max(-B, rounded_up)


def steering_curvature(x: float, y: float) -> float:
    """k* = 2 y / (x^2 + y^2): the arc through the robot and the waypoint (docs/model.md
    "Fallback"); 0 at the waypoint itself."""
    r2 = x * x + y * y
    return 0.0 if r2 == 0.0 else 2.0 * y / r2


def close(a: float, b: float, ulps: int = ULPS) -> bool:
    """a and b within ``ulps`` ulps of the larger magnitude (or both tiny)."""
    scale = max(abs(a), abs(b), 1e-300)
    return abs(a - b) <= ulps * math.ulp(scale)


def profile_end(v_basis: float, a: float, T: float) -> float:
    """v(decided + T) = max(0, v_basis + a T) (the execution contract)."""
    return max(0.0, v_basis + a * T)


def capped(s_a: float, v_basis: float, cap: float, T: float) -> bool:
    """The setpoint's a would take the profile past the actuator's speed cap at T."""
    return cap > 0.0 and v_basis + s_a * T > cap


@dataclass(frozen=True)
class Expectation:
    """What one fallback must be: its reason and the (k, a) pairs it may carry."""

    reason: str
    pairs: tuple[tuple[float, float], ...]
