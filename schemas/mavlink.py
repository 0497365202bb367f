"""Configuration of the MAVLink bridge (adapters/mavlink_bridge.py)."""

from __future__ import annotations

from typing import Annotated

import msgspec


class MavlinkConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Two links: ``controller`` (the untrusted offboard program connects here as if to
    the vehicle) and ``vehicle`` (the flight controller). pymavlink connection strings,
    e.g. ``udpin:127.0.0.1:14540`` or ``udpout:127.0.0.1:14557`` or ``/dev/ttyACM0``."""

    controller: str
    vehicle: str
    enabled: bool = True
    # Speed that SET_ATTITUDE_TARGET thrust +-1 stands for (ArduPilot Rover WP_SPEED), m/s.
    wp_speed: Annotated[float, msgspec.Meta(gt=0.0)] = 2.0
