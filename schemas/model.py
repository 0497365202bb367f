"""Model parameters, waypoints and verdicts (docs/model.md, "Frame and variables").

Schema evolution: fields are only ever added, with defaults, never renamed or retyped,
so decision logs written by older versions still decode. Input structs forbid unknown
fields (a typo is an error, not a silently ignored setting).
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar

import msgspec

Positive = Annotated[float, msgspec.Meta(gt=0.0, description="finite, > 0")]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, description="finite, >= 0")]


class FiniteInput(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """An input struct whose float fields must all be finite (the bounds of ``Positive``
    and the like let an infinity through)."""

    # What an error names before the field (a config section: "execution limits: ").
    finite_context: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for name in self.__struct_fields__:
            value = getattr(self, name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(
                    f"{self.finite_context}`{name}` must be a finite number, got {value!r}"
                )


class ModelParams(FiniteInput, frozen=True):
    """A, B, T, eps: the model's constants (docs/model.md, "Frame and variables")."""

    A: Annotated[Positive, msgspec.Meta(description="maximum acceleration, m/s^2")]
    B: Annotated[Positive, msgspec.Meta(description="maximum braking, m/s^2")]
    T: Annotated[Positive, msgspec.Meta(description="longest time between decisions, s")]
    eps: Annotated[Positive, msgspec.Meta(description="path width and goal radius, m")]


class RelativeWaypoint(FiniteInput, frozen=True):
    """A waypoint in the robot frame (+x ahead, +y left) with its arrival speed window."""

    x: Annotated[float, msgspec.Meta(description="ahead of the robot, m")]
    y: Annotated[float, msgspec.Meta(description="left of the robot, m")]
    vl: Annotated[float, msgspec.Meta(description="lowest arrival speed, m/s")]
    vh: Annotated[float, msgspec.Meta(description="highest arrival speed, m/s")]


class Verdict(msgspec.Struct, frozen=True, omit_defaults=True):
    """What a monitor said: accepted or not, which clauses failed, and by how much.

    ``failed`` names the clauses (docs/model.md names: ``Ann``, ``x>0``, ``limits``,
    ``Go.range``, ``Go.brake``, ``Go.upper``, ``Go.lower``, ``PM.time`` ...) that are
    not certainly true. ``undecided`` is the subset that was unknown (box inputs only:
    point inputs are always decided exactly). ``margins`` maps each comparison to
    ``rhs - lhs`` in floats, > 0 where it holds: for people and plots, never to decide.
    """

    ok: bool
    failed: tuple[str, ...] = ()
    undecided: tuple[str, ...] = ()
    margins: dict[str, float] | None = None
