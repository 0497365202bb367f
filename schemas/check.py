"""The lines of ``roverguard check``: JSON Lines in, one JSON line out per line.

Schema evolution: new optional fields only; the ``kind`` tag values never change.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from roverguard.schemas.model import FiniteInput, ModelParams, RelativeWaypoint

Speed = Annotated[float, msgspec.Meta(ge=0.0, description="forward speed, m/s, >= 0")]


class CtrlCheck(FiniteInput, frozen=True, tag_field="kind", tag="ctrl"):
    """A controller decision to check: Feas and Go at speed v (docs/model.md)."""

    params: ModelParams
    v: Speed
    waypoint: RelativeWaypoint
    k: Annotated[float, msgspec.Meta(description="curvature, 1/m, > 0 turns left")]
    a: Annotated[float, msgspec.Meta(description="acceleration, m/s^2")]


class PlantCheck(FiniteInput, frozen=True, tag_field="kind", tag="plant"):
    """A sensed state to check against the decision in force, t after it (docs/model.md, PM)."""

    params: ModelParams
    v: Speed
    waypoint: RelativeWaypoint
    k: float
    a: float
    t: Annotated[float, msgspec.Meta(description="time since the decision, s")]


CheckLine = CtrlCheck | PlantCheck


class CheckReply(msgspec.Struct, frozen=True):
    """The verdict for one well-formed line."""

    ok: bool
    failed: list[str]
    margins: dict[str, float]
    # UNSET (absent) unless --admissible; then a list, and a number or null (none exists).
    admissible: list[tuple[float, float]] | msgspec.UnsetType = msgspec.UNSET
    projected: float | msgspec.UnsetType | None = msgspec.UNSET


class CheckError(msgspec.Struct, frozen=True, kw_only=True):
    """The answer to a malformed line: never ok."""

    ok: Literal[False] = False
    error: str
