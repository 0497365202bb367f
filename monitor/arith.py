"""Sound arithmetic: three-valued truth and outward rounding (docs/model.md, "Arithmetic").

A float operation rounds to nearest, so the real result lies within one ulp of the float
result: stepping each bound one ulp outward with ``math.nextafter`` after every
operation gives an interval that is guaranteed to contain the real value. Comparing two
such intervals is three-valued: certainly true, certainly false, or unknown (they
overlap). Unknown is never collapsed silently: ``Uncertain`` refuses ``bool()``, so
``and``, ``or`` and ``if`` cannot turn it into an accept by accident.

Two invariants of outward rounding keep NaN out of the sums: a lower bound is never
``+inf`` (``nextafter(inf, -inf)`` is the largest float) and an upper bound never
``-inf``, so ``lo + lo`` and ``lo - hi`` cannot meet ``inf - inf``. Products of ``0`` and
an infinite bound are the one way NaN arises; they are widened to the infinite bound.
"""

from __future__ import annotations

import enum
import math
from fractions import Fraction

INF = math.inf
NINF = -math.inf


class Uncertain(enum.Enum):
    """The result of a comparison of intervals: certainly true, certainly false, unknown.

    The numeric values order the lattice for Kleene logic: ``and`` is ``min`` and ``or``
    is ``max`` (FALSE < UNKNOWN < TRUE). Evaluators use these integers internally.
    """

    FALSE = 0
    UNKNOWN = 1
    TRUE = 2

    def __bool__(self) -> bool:
        raise TypeError(
            "an Uncertain truth value cannot be used as a bool: decide it with "
            "is_certainly() or resolve UNKNOWN with the exact evaluator"
        )

    def is_certainly(self) -> bool:
        """True only for certainly-true: UNKNOWN counts as failed (docs/model.md, Arithmetic)."""
        return self is Uncertain.TRUE


FALSE_I = Uncertain.FALSE.value
UNKNOWN_I = Uncertain.UNKNOWN.value
TRUE_I = Uncertain.TRUE.value


def down(value: float) -> float:
    """The next float below ``value``: a lower bound of any real that rounds to it."""
    return math.nextafter(value, NINF)


def up(value: float) -> float:
    """The next float above ``value``: an upper bound of any real that rounds to it."""
    return math.nextafter(value, INF)


def fraction_to_float_down(value: Fraction) -> float:
    """The largest float <= value (for reporting exact bounds as floats, soundly)."""
    f = float(value)  # rounds to nearest
    if Fraction(f) > value:
        f = down(f)
    return f


def fraction_to_float_up(value: Fraction) -> float:
    """The smallest float >= value."""
    f = float(value)
    if Fraction(f) < value:
        f = up(f)
    return f
