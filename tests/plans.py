"""Small plans the tests share, built through plan_from_dict as a plan file would be."""

from __future__ import annotations

from roverguard.gateway.plan import Plan, plan_from_dict


def line_ab(name: str, b_east: float, vh: float, *, a_vl: float = 0.0, b_vl: float = 0.0) -> Plan:
    """Plan ``name``: waypoint a at the origin, b ``b_east`` m east of it, one line
    a -> b; a's speed band [a_vl, vh], b's [b_vl, vh]."""
    return plan_from_dict(
        {
            "name": name,
            "start": "a",
            "waypoints": [
                {"id": "a", "east": 0.0, "north": 0.0, "vl": a_vl, "vh": vh},
                {"id": "b", "east": b_east, "north": 0.0, "vl": b_vl, "vh": vh},
            ],
            "segments": [{"kind": "line", "from": "a", "to": "b"}],
        }
    )
