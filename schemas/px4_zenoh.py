"""Configuration of the PX4 Zenoh link (adapters/px4_zenoh.py).

Schema evolution: fields are only added, always with a default, never renamed, retyped
or removed. Unknown fields are errors naming the field.
"""

from __future__ import annotations

import math
import re
from typing import Annotated

import msgspec
from roverguard.schemas.zenoh import ZenohConfig

# A topic prefix as PX4 writes its topics: "/" then names of letters, digits, "_".
_PREFIX = re.compile(r"(?:/[A-Za-z][A-Za-z0-9_]*)+")


def _px4_session() -> ZenohConfig:
    return ZenohConfig(mode="client")


class Px4RoverLimitParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """``[px4_zenoh.params]``: the PX4 parameters that bound what a differential rover
    executes from the gateway's speed + yaw-rate setpoints, by PX4's names and in PX4's
    units, as set on the vehicle (PX4-Autopilot ``src/lib/rover_control/
    rovercontrol_params.yaml``; gateway/execution_limits.py ``px4_rover_limits`` says how
    each is executed). PX4's Zenoh link carries no parameter protocol, so the operator
    states them here; every one is required (no default can stand for a vehicle's
    tuning), and a value PX4 treats as "disabled" (-1) is written as such."""

    # Yaw-rate cap, deg/s (> 0: PX4's rate-control sanity check refuses 0).
    RO_YAW_RATE_LIM: float
    # How fast the magnitude of the yaw-rate setpoint may grow, deg/s^2 (-1: no limit).
    RO_YAW_ACCEL_LIM: float
    # How fast the magnitude of the yaw-rate setpoint may shrink, deg/s^2 (-1: no limit).
    RO_YAW_DECEL_LIM: float
    # Yaw-rate setpoints of at most this magnitude are driven as 0, deg/s (PX4's default
    # is 3; the gateway needs 0: see docs/autopilots.md).
    RO_YAW_RATE_TH: float
    # Speed setpoints are clamped to +-this, m/s (> 0: PX4's speed-control sanity check).
    RO_SPEED_LIM: float
    # Speed ramp up, m/s^2 (-1: no limit).
    RO_ACCEL_LIM: float
    # Speed ramp down, m/s^2 (-1: no limit; below the model's B the gateway refuses).
    RO_DECEL_LIM: float

    def __post_init__(self) -> None:
        for name in self.__struct_fields__:
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(
                    f"px4_zenoh.params: `{name}` must be a finite number, got {value!r}"
                )


class Px4ZenohConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The gateway as PX4's offboard commander over PX4's own Zenoh link (PX4 v1.17's
    ``zenoh`` module: uORB topics as rmw_zenoh keys, CDR payloads).

    The gateway streams OffboardControlMode (velocity), SurfaceVehicleSpeedSetpoint,
    SurfaceVehicleRateSetpoint and SurfaceVehicleAttitudeSetpoint (yaw NaN) for the
    command in force at ``stream_hz``, on ``input_prefix`` -- the private topics PX4's
    inputs are remapped to on its SD card, which the router lets only the gateway put
    to (deploy/zenoh/px4_acl.json5) -- and reads VehicleOdometry from ``output_prefix``
    as its state. The controller's setpoints arrive over ``[zenoh]`` as usual.
    """

    enabled: bool = True
    # The Zenoh session to PX4's router (connect/listen, TLS, user-password identity).
    # ``prefix`` and ``encoding`` there are unused: PX4's keys are rmw_zenoh's.
    session: ZenohConfig = msgspec.field(default_factory=_px4_session)
    # PX4's ZENOH_DOMAIN_ID: the first part of every key.
    domain_id: Annotated[int, msgspec.Meta(ge=0, le=232)] = 0
    # Where PX4 subscribes to the inputs the gateway sends (SD card zenoh/sub.csv,
    # README "PX4 rover over Zenoh"). "/fmu/in" (PX4's default) lets anyone who can put
    # there drive the rover around the gateway: use a private prefix and the router ACL.
    input_prefix: str = "/rg/fmu/in"
    # Where PX4 publishes its outputs (zenoh/pub.csv): vehicle_odometry under it.
    output_prefix: str = "/fmu/out"
    # CONFIG_ZENOH_KEY_TYPE_HASH: keys end in RIHS01_<hash> (true) or TypeHashNotSupported.
    type_hash: bool = True
    # How often the command in force is sent (PX4 needs the offboard signal at > 2 Hz;
    # the rover's setpoints at >= 30 Hz), Hz.
    stream_hz: Annotated[float, msgspec.Meta(ge=30.0, le=1000.0)] = 50.0
    # The speed profile is sent evaluated this far ahead (half the stream period
    # centres the error, as [mavlink] command_lead_s), s.
    command_lead_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.01
    # Vehicle time (adapters/px4_zenoh.py OneWayClock): the gateway maps PX4's boot
    # time to its own clock from one-way samples, so it must assume how quickly the
    # fastest of them arrives: at least one VehicleOdometry in every clock window
    # reaches the gateway within this long of its publication. Added to every state's
    # stamp uncertainty; too small is unsound, too large only rejects more, s.
    link_latency_bound_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.005
    # How far PX4's clock may drift from the gateway host's, parts per million.
    clock_drift_ppm: Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)] = 200.0
    # Position and speed sensing error bounds written into each state (half-widths).
    pos_err_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e6)] = 0.0
    v_err_mps: Annotated[float, msgspec.Meta(ge=0.0, le=1.0e4)] = 0.0
    # The vehicle's PX4 parameters that bound execution (its own table): required by the
    # gateway, which refuses to start without them (nothing else can tell it what PX4
    # will execute); None only for tools that use the wire format alone.
    params: Px4RoverLimitParams | None = None

    def __post_init__(self) -> None:
        for name in ("input_prefix", "output_prefix"):
            value = getattr(self, name)
            if _PREFIX.fullmatch(value) is None:
                raise ValueError(
                    f"px4_zenoh: `{name}` must be a topic prefix such as /fmu/in, got {value!r}"
                )
        if self.input_prefix == self.output_prefix:
            raise ValueError("px4_zenoh: `input_prefix` and `output_prefix` must differ")
        for name in ("pos_err_m", "v_err_mps"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"px4_zenoh: `{name}` must be a finite number")
