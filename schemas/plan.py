"""Plan files: waypoints with speed limits, joined by lines and arcs.

Frame: a local ENU frame in metres (``east``, ``north``); headings are counter-clockwise
from +east in radians, as in docs/model.md "Frame and variables". A plan is the graph of
docs/model.md "Plans": waypoints joined by lines (k = 0) and arcs (k != 0); branches (several
segments leaving one waypoint) and cycles are allowed.

How an arc is given: ``k`` is the signed curvature in 1/m, ``k > 0`` turning left
(counter-clockwise seen from above, centre on the left of the direction of travel),
``k < 0`` turning right. Through two points there are two arcs of radius ``1/|k|`` that
turn the chosen way: the one shorter than half a circle (``large = false``, the default)
and the one longer (``large = true``). A half circle is the same either way. The arc's
start tangent follows from the points, so the author keeps the plan smooth by placing
the points; ``roverguard.gateway.plan`` derives all geometry and splits long arcs.

These structs check what one record can check on its own (types, bounds, ``vl < vh``,
``k != 0``). Rules across records (unique ids, references, reachability, geometry) are
``roverguard.gateway.plan``'s, so its messages can name the offending record.

Schema evolution (plan files are kept next to logs and must keep loading):
- ``schema_version`` is 1. Files may omit it; a reader rejects versions it does not know.
- Unknown fields are rejected, so a typo never silently drops a limit. A new field is
  therefore always optional with a default that means "the old behaviour", and files
  that use it are only read by readers that know it.
- Never rename a field, change its unit or type, or narrow its bounds; never reuse a
  removed name. A change in meaning is a new field or ``schema_version = 2``.
- Segment kinds are a tagged union on ``kind``; a new kind is a new tag, never a new
  meaning for ``line`` or ``arc``.
- Generated waypoint ids contain ``~`` and ``#``; authored ids may not, so they never
  collide (see ``WaypointId``).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

WaypointId = Annotated[
    str,
    msgspec.Meta(
        min_length=1,
        max_length=64,
        # (?!\n): in Python's re, $ also matches before a final newline.
        pattern=r"^[A-Za-z0-9_.:-]+(?!\n)$",
        description="waypoint name; letters, digits and _ . : - (no ~ or #, kept for "
        "generated ids)",
    ),
]
Metres = Annotated[
    float,
    msgspec.Meta(ge=-1.0e7, le=1.0e7, description="ENU coordinate in the plan's frame, m"),
]
Speed = Annotated[
    float, msgspec.Meta(ge=0.0, le=100.0, description="speed limit bound, m/s, never negative")
]
Curvature = Annotated[
    float,
    msgspec.Meta(ge=-100.0, le=100.0, description="signed curvature, 1/m; > 0 turns left (ccw)"),
]
PlanName = Annotated[str, msgspec.Meta(min_length=1, max_length=200)]
MIN_ARC_CURVATURE = 1.0e-6  # 1/m


class Waypoint(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """A waypoint and the speed limit [vl, vh] that must hold on arrival (docs/model.md
    "Frame and variables")."""

    id: WaypointId
    east: Metres  # m
    north: Metres  # m
    vl: Speed  # m/s, lowest speed allowed on arrival
    vh: Speed  # m/s, highest speed allowed on arrival

    def __post_init__(self) -> None:
        # Feas needs 0 <= vl < vh (docs/model.md "Controller monitor").
        if not self.vl < self.vh:
            raise ValueError(
                f"speed limit of waypoint {self.id!r} needs vl < vh, got vl={self.vl} vh={self.vh}"
            )


class _Segment(
    msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True, tag_field="kind"
):
    """What every segment has: the waypoints it goes from and to (``kind`` names the shape)."""

    from_: WaypointId = msgspec.field(name="from")
    to: WaypointId

    def __post_init__(self) -> None:
        if self.from_ == self.to:
            raise ValueError(f"segment from {self.from_!r} to itself")


class LineSegment(_Segment, frozen=True, tag="line"):
    """A straight segment (k = 0) from one waypoint to another."""


class ArcSegment(_Segment, frozen=True, tag="arc"):
    """A circular arc of signed curvature ``k`` (1/m, > 0 turns left) from one waypoint
    to another; ``large`` picks the arc longer than half a circle."""

    k: Curvature  # 1/m
    large: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.k == 0.0:
            raise ValueError('an arc needs k != 0; write kind = "line" for a straight segment')
        if abs(self.k) < MIN_ARC_CURVATURE:
            # Flatter arcs (radius over 1000 km) overflow the arc geometry: use a line.
            raise ValueError(
                f"an arc needs |k| >= {MIN_ARC_CURVATURE} 1/m (radius <= 1000 km), got {self.k!r};"
                ' write kind = "line" for a straight segment'
            )


Segment = LineSegment | ArcSegment


class PlanFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """A whole plan file: its name, the waypoint the rover starts at (its heading is the
    start tangent of the first listed segment leaving it), waypoints and segments."""

    name: PlanName
    start: WaypointId
    waypoints: Annotated[tuple[Waypoint, ...], msgspec.Meta(min_length=2, max_length=100_000)]
    segments: Annotated[tuple[Segment, ...], msgspec.Meta(min_length=1, max_length=100_000)]
    schema_version: Literal[1] = 1
