"""PX4 rovers over MAVLink: refused (fail closed), and why.

A PX4 rover in OFFBOARD does not execute what the gateway checks. Its offboard velocity
mode (``DifferentialOffboardMode.cpp`` and ``AckermannOffboardMode.cpp`` in
PX4-Autopilot's ``src/modules/rover_*``) turns a velocity into a speed ``|v|`` and a yaw
setpoint, the velocity's bearing ``atan2(vy, vx)``; the yaw rate of
SET_POSITION_TARGET_LOCAL_NED is never read. The gateway's BODY_NED command has the
bearing of the heading at receipt, so the rover holds its heading: the curvature the
controller monitor checked (docs/model.md "The command as executed") is not the one
driven, whatever k was accepted, the fallback's included. Speed + yaw rate reaches a PX4
rover only through uORB, e.g. PX4's own Zenoh link (adapters/px4_zenoh.py).

So with ``[mavlink] autopilot = "px4-rover"``, or whenever the vehicle's HEARTBEAT says
MAV_AUTOPILOT_PX4 and MAV_TYPE_GROUND_ROVER, the bridge
(adapters/mavlink_bridge.py) does not guard: a mode change to OFFBOARD is blocked
(``allowed_modes``), every setpoint is reported to the gateway as malformed with
``REFUSAL`` as the reason (so the decision log says why and the fallback brakes), a
vehicle already in OFFBOARD is commanded to Hold (``hold_command``), and the refusal
is logged once and shown in the bridge's status notes.
"""

from __future__ import annotations

from collections.abc import Collection

MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GROUND_ROVER = 10
MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
PX4_MAIN_MODE_AUTO = 4
PX4_AUTO_SUB_MODE_LOITER = 3  # a rover holds (Hold mode)
PX4_MAIN_MODE_OFFBOARD = 6
PX4_OFFBOARD = PX4_MAIN_MODE_OFFBOARD << 16
PX4_MAIN_MODE_MASK = 0xFF << 16

REFUSAL = (
    "PX4 rover over MAVLink is not guarded: PX4's rover offboard mode steers to the "
    "velocity's bearing and never reads the yaw rate, so the curvature the gateway checks "
    "would not be executed; OFFBOARD is blocked and the rover is held. Use PX4's Zenoh "
    "link ([px4_zenoh]) for speed + yaw-rate setpoints."
)


def px4_rover_refusal(profile: str, autopilot: int | None, vehicle_type: int | None) -> str | None:
    """Why the bridge must not guard this vehicle (None: nothing against it here).

    ``profile`` is ``[mavlink] autopilot``; ``autopilot`` and ``vehicle_type`` are the
    vehicle's HEARTBEAT fields (None until it is heard). ``"px4-rover"`` is refused from
    the start; any profile once the HEARTBEAT names a PX4 ground rover (under
    ``"ardupilot-rover"`` that is also a profile mismatch, which refuses on its own)."""
    if profile == "px4-rover":
        return REFUSAL
    if autopilot == MAV_AUTOPILOT_PX4 and vehicle_type == MAV_TYPE_GROUND_ROVER:
        return REFUSAL
    return None


def allowed_modes(modes: Collection[int], refused: bool) -> frozenset[int]:
    """The custom modes a controller may switch to: without PX4's OFFBOARD (any sub
    mode) when the vehicle is refused."""
    if not refused:
        return frozenset(modes)
    return frozenset(m for m in modes if m & PX4_MAIN_MODE_MASK != PX4_OFFBOARD)


def in_px4_offboard(custom_mode: int | None) -> bool:
    """Whether a PX4 HEARTBEAT's custom_mode is OFFBOARD (main mode 6)."""
    return custom_mode is not None and custom_mode & PX4_MAIN_MODE_MASK == PX4_OFFBOARD


def hold_command() -> tuple[int, tuple[float, float, float, float, float, float, float]]:
    """COMMAND_LONG (command, params 1-7) that puts a PX4 rover in Hold: DO_SET_MODE,
    custom mode AUTO / LOITER (what MAVSDK's ``hold`` sends)."""
    return (
        MAV_CMD_DO_SET_MODE,
        (
            float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(PX4_MAIN_MODE_AUTO),
            float(PX4_AUTO_SUB_MODE_LOITER),
            0.0,
            0.0,
            0.0,
            0.0,
        ),
    )
