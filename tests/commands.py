"""A Command for tests that feed actuators, bridges and judges directly: every field
defaults to a plain value (one decision, seq 1, for vehicle "r1" toward "b", expired at
0), so a test names only the fields it is about."""

from __future__ import annotations

from roverguard.schemas.messages import Command, CommandSource


def make_command(
    *,
    vehicle: str = "r1",
    seq: int = 1,
    decision_seq: int = 1,
    source: CommandSource = "accepted",
    reason: str = "test",
    waypoint: str = "b",
    k: float = 0.0,
    a: float = 0.0,
    v_target: float = 0.0,
    decided_ns: int = 0,
    valid_until_ns: int = 0,
    valid_until_wall_ns: int = 0,
    setpoint_seq: int | None = None,
    v_basis: float = 0.0,
) -> Command:
    """A Command with these fields (schemas/messages.py); the two optional ones default
    as in Command itself."""
    return Command(
        vehicle=vehicle,
        seq=seq,
        decision_seq=decision_seq,
        source=source,
        reason=reason,
        waypoint=waypoint,
        k=k,
        a=a,
        v_target=v_target,
        decided_ns=decided_ns,
        valid_until_ns=valid_until_ns,
        valid_until_wall_ns=valid_until_wall_ns,
        setpoint_seq=setpoint_seq,
        v_basis=v_basis,
    )
