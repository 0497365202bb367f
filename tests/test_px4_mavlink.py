"""PX4 rovers over MAVLink fail closed (adapters/px4_mavlink.py): OFFBOARD is blocked, a
rover in OFFBOARD is held, setpoints are rejected with the reason, and it does not
drive. Loopback UDP, free ports; every thread and socket is closed by its test."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")

import netutil
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters import px4_mavlink
from roverguard.adapters.mavlink_mapping import (
    MessageFacts,
    RoutePolicy,
    Verdict,
    route_controller_message,
)
from roverguard.gateway.engine import Engine
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import DEFAULT_ALLOWED_MODES, PX4_HOLD, PX4_OFFBOARD, MavlinkConfig
from roverguard.schemas.model import ModelParams
from roverguard.sim.mavlink_vehicle import MavlinkVehicle
from test_mavlink_bridge import line_plan, start_bridged_gateway, velocity

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)


def wait_for(predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
    return netutil.wait_for(predicate, timeout, interval=0.005)


def do_set_mode_facts(params: tuple[float, ...]) -> MessageFacts:
    """A controller's (245/190) MAV_CMD_DO_SET_MODE (176) to the vehicle, with ``params``."""
    return MessageFacts(
        name="COMMAND_LONG",
        src_system=245,
        src_component=190,
        target_system=1,
        command=176,
        params=params,
    )


def test_which_vehicles_are_refused() -> None:
    refusal = px4_mavlink.px4_rover_refusal
    assert refusal("px4-rover", None, None) == px4_mavlink.REFUSAL  # from the start
    assert refusal("generic", None, None) is None  # not heard yet (setpoints wait anyway)
    assert refusal("generic", 12, 10) == px4_mavlink.REFUSAL  # PX4 ground rover
    assert refusal("generic", 3, 10) is None  # ArduPilot rover
    assert refusal("generic", 12, 2) is None  # a PX4 quadrotor is not a rover
    assert refusal("ardupilot-rover", 3, 10) is None
    assert refusal("ardupilot-rover", 12, 10) == px4_mavlink.REFUSAL  # whatever the profile
    assert "bearing" in px4_mavlink.REFUSAL and "yaw rate" in px4_mavlink.REFUSAL


def test_offboard_is_not_an_allowed_mode_when_refused() -> None:
    modes = px4_mavlink.allowed_modes(DEFAULT_ALLOWED_MODES, refused=True)
    assert PX4_OFFBOARD not in modes and PX4_HOLD in modes and 15 in modes
    assert px4_mavlink.allowed_modes([PX4_OFFBOARD | (1 << 24), 15], refused=True) == {15}
    assert px4_mavlink.allowed_modes(DEFAULT_ALLOWED_MODES, refused=False) == frozenset(
        DEFAULT_ALLOWED_MODES
    )
    policy = RoutePolicy(
        controller_system_ids=(),
        vehicle_system_id=1,
        allowed_custom_modes=modes,
        px4_modes=True,
        vehicle_custom_mode=PX4_HOLD,
    )
    set_mode = MessageFacts(
        name="SET_MODE",
        src_system=245,
        src_component=190,
        target_system=1,
        custom_mode=PX4_OFFBOARD,
    )
    assert route_controller_message(set_mode, policy).verdict is Verdict.BLOCK
    do_set_mode = do_set_mode_facts((1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # MAVSDK's offboard start
    assert route_controller_message(do_set_mode, policy).verdict is Verdict.BLOCK
    hold = do_set_mode_facts((1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0))
    assert route_controller_message(hold, policy).verdict is Verdict.RELAY
    assert px4_mavlink.in_px4_offboard(PX4_OFFBOARD) and not px4_mavlink.in_px4_offboard(PX4_HOLD)


@pytest.mark.network
def test_a_px4_rover_in_offboard_is_held_and_never_driven() -> None:
    """A PX4 rover emulator, armed and in OFFBOARD, behind a "generic" bridge: its
    HEARTBEAT gets it refused; the bridge commands Hold, every setpoint is a malformed
    decision naming the reason, a switch back to OFFBOARD is blocked, and it stays put."""
    vehicle = MavlinkVehicle(
        "udpin:127.0.0.1:0", params=PARAMS, autopilot="px4", armed=True, heartbeat_hz=5.0
    ).start()
    assert vehicle.port is not None and vehicle.mode == PX4_OFFBOARD
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS, max_state_age_s=0.1), line_plan())
    gateway, recorder, bridge, client = start_bridged_gateway(
        engine,
        MavlinkConfig(controller="udpin:127.0.0.1:0", vehicle=f"udpout:127.0.0.1:{vehicle.port}"),
    )
    try:
        client.heartbeat()
        assert wait_for(lambda: vehicle.mode == PX4_HOLD), vehicle.mode
        assert bridge.hold_requests >= 1
        assert px4_mavlink.REFUSAL in bridge.status().notes
        client.stream = lambda: velocity(1.0, yaw_rate=0.2)
        assert wait_for(
            lambda: (
                sum(
                    d.kind == "malformed" and "bearing" in (d.setpoint_error or "")
                    for d in recorder.snapshot()
                )
                >= 5
            )
        ), [d.setpoint_error for d in recorder.snapshot()[-3:]]
        # MAVSDK's offboard start (DO_SET_MODE main mode 6) is blocked and denied.
        client.send(mavlink2.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        assert wait_for(
            lambda: any(
                m.command == 176 and m.result == 2 and m.get_srcSystem() == 1
                for m in client.messages("COMMAND_ACK")
            )
        )
        time.sleep(0.3)
        assert vehicle.mode == PX4_HOLD
        assert all(d.outcome != "accepted" for d in recorder.snapshot())
        assert vehicle.snapshot()[1] == 0.0  # never drove
    finally:
        client.close()
        gateway.shutdown()
        bridge.close()
        vehicle.close()


def test_px4_emulator_steers_to_the_bearing_and_ignores_the_yaw_rate() -> None:
    """As PX4's DifferentialOffboardMode: a BODY_NED velocity with a yaw rate holds the
    heading (the bearing of the velocity), it does not turn."""
    vehicle = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, autopilot="px4", armed=True)
    msg = velocity(1.0, yaw_rate=0.5)
    with vehicle._lock:
        assert vehicle._guided_target(msg, time.monotonic_ns())
        assert vehicle._target_heading is not None
        assert abs(vehicle._target_heading - (1.5707963267948966 - vehicle.pose.psi)) < 1e-9
    vehicle.link.close()
