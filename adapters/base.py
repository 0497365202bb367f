"""The one interface every transport implements (mavlink-router's endpoints).

An adapter turns bytes into schema structs, hands them to the gateway, and writes out
what the gateway answers. It decides nothing about safety: the checks it does before
the gateway (wrong system id, unsigned frame, undecodable payload) only ever end in
"filtered" (not ours, dropped and counted) or "rejected" (handed to the gateway as
malformed, which fails closed) -- never in forwarding.
"""

from __future__ import annotations

from typing import Protocol

from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.schemas.records import DecisionRecord


def resend_interval_ns(engine: EngineConfig) -> int:
    """How often a bridge re-sends the command in force when no state came to re-send it:
    at least every T/2, and often enough that the actuator holds one yaw rate (this
    re-send plus its own loop) no longer than ``yaw_rate_hold_s``, the hold the engine's
    drift bound allows for (docs/model.md "The command as executed")."""
    half_period = round(engine.params.T * 1e9) // 2
    return max(1, min(half_period, round(engine.yaw_rate_hold_s * 1e9) // 2))


class GatewayPort(Protocol):
    """What an adapter may call on the gateway (thread-safe; see gateway/runtime.py)."""

    def on_setpoint(
        self, setpoint: Setpoint, *, transport: str, raw: bytes | None = None
    ) -> None: ...

    def on_malformed_setpoint(
        self, error: str, *, transport: str, raw: bytes | None = None
    ) -> None: ...

    def on_state(self, sample: StateSample, *, transport: str) -> None: ...

    def on_rejected_input(
        self, channel: str, error: str, *, transport: str, raw: bytes | None = None
    ) -> None: ...

    def latest_state(self) -> StateSample | None: ...

    def current_waypoint(self) -> str: ...

    def status(self) -> Status: ...


class CommandSink(Protocol):
    """Where decisions go: the actuator side (commands) and observers (decisions)."""

    name: str

    def send_command(self, command: Command) -> None:
        """The command, to the actuator side: called for every sink before any
        ``send_decision``, so no sink's decision work delays another's command."""
        ...

    def send_decision(self, record: DecisionRecord) -> None: ...


class Adapter(CommandSink, Protocol):
    """A transport endpoint: started with the gateway port, closed at shutdown."""

    def start(self, port: GatewayPort) -> None: ...

    def close(self) -> None: ...

    def report(self) -> dict[str, object]:
        """The transport's own counters, JSON-ready, for the structured status lines."""
        ...
