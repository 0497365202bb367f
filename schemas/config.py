"""The gateway's configuration: one TOML file, validated before any transport opens.

Every field is documented here; ``roverguard gateway --help`` and the examples in
``deploy/`` repeat them. Schema evolution: new fields always get defaults.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from roverguard.schemas.messages import VehicleId
from roverguard.schemas.model import ModelParams

Seconds = Annotated[float, msgspec.Meta(ge=0.0, le=3600.0, description="seconds")]
FallbackPolicy = Literal["brake", "project"]


class EngineConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The decision engine's rules (issue: the gateway process; MODEL.md)."""

    vehicle: VehicleId
    params: ModelParams
    # A setpoint whose own stamp is older than this at receipt is stale.
    max_setpoint_age_s: Seconds = 0.05
    # A setpoint stamped more than this in the future is rejected (clock skew bound).
    max_clock_skew_s: Seconds = 0.02
    # A setpoint checked against a state sample older than this is rejected.
    max_state_age_s: Seconds = 0.05
    # The watchdog issues a fallback when no decision was made for T minus this guard.
    watchdog_guard_s: Seconds = 0.01
    # What replaces a rejected setpoint: "brake" (MODEL.md Fallback) or "project"
    # (the admissible acceleration nearest the proposal, re-checked; else brake).
    fallback_policy: FallbackPolicy = "brake"

    def __post_init__(self) -> None:
        if self.watchdog_guard_s >= self.params.T:
            raise ValueError(
                f"`watchdog_guard_s` ({self.watchdog_guard_s}) must be less than T ({self.params.T})"
            )
