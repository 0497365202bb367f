"""Configuration of the Zenoh bridge (adapters/zenoh_bridge.py)."""

from __future__ import annotations

from typing import Literal

import msgspec


class ZenohConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Zenoh session and key expressions. Multicast scouting stays off unless enabled:
    give explicit endpoints such as ``tcp/127.0.0.1:7447``."""

    enabled: bool = True
    mode: Literal["peer", "client"] = "peer"
    connect: list[str] = msgspec.field(default_factory=list)
    listen: list[str] = msgspec.field(default_factory=list)
    # Key expressions live under <prefix>/<vehicle>/: setpoint, state, plan, command,
    # decision, status.
    prefix: str = "roverguard"
    encoding: Literal["msgpack", "json"] = "msgpack"
    multicast_scouting: bool = False
