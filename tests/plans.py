"""Small plans the tests share, built through plan_from_dict as a plan file would be.

:func:`plan_data` writes a plan file's dict from rows, so that a test shows only what
differs between its plans: waypoints as ``(id, east, north, vl, vh)`` (the first is the
start) and segments as ``(from, to)`` for a line or ``(from, to, k)`` / ``(from, to, k,
large)`` for an arc.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from roverguard.gateway.plan import Plan, plan_from_dict

WaypointRow = tuple[str, float, float, float, float]
SegmentRow = tuple[str, str] | tuple[str, str, float] | tuple[str, str, float, bool]
_WAYPOINT_KEYS = ("id", "east", "north", "vl", "vh")


def _segment(row: SegmentRow) -> dict[str, Any]:
    ends = {"from": row[0], "to": row[1]}
    if len(row) == 2:
        return {"kind": "line", **ends}
    arc = {"kind": "arc", **ends, "k": row[2]}
    return arc if len(row) == 3 else {**arc, "large": row[3]}


def plan_data(
    name: str, waypoints: Sequence[WaypointRow], segments: Sequence[SegmentRow]
) -> dict[str, Any]:
    """The plan file's dict (name, start = the first waypoint, waypoints, segments)."""
    return {
        "name": name,
        "start": waypoints[0][0],
        "waypoints": [dict(zip(_WAYPOINT_KEYS, row, strict=True)) for row in waypoints],
        "segments": [_segment(row) for row in segments],
    }


def make_plan(name: str, waypoints: Sequence[WaypointRow], segments: Sequence[SegmentRow]) -> Plan:
    """:func:`plan_data` read as a plan file is read."""
    return plan_from_dict(plan_data(name, waypoints, segments))


def line_ab(name: str, b_east: float, vh: float, *, a_vl: float = 0.0, b_vl: float = 0.0) -> Plan:
    """Plan ``name``: waypoint a at the origin, b ``b_east`` m east of it, one line
    a -> b; a's speed band [a_vl, vh], b's [b_vl, vh]."""
    return make_plan(name, [("a", 0.0, 0.0, a_vl, vh), ("b", b_east, 0.0, b_vl, vh)], [("a", "b")])
