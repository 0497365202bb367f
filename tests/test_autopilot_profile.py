"""Autopilot profiles over a real MAVLink link (adapters/autopilot_profile.py): the
HEARTBEAT is checked, ArduPilot's execution parameters are read at start and on change,
and guarding is refused (every setpoint malformed -> the fallback brakes) while they are
unknown or the vehicle cannot realise the model. Loopback UDP, free ports."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from typing import Any

import pytest
from netutil import wait_for
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.autopilot_profile import ProfileGate
from roverguard.adapters.mavlink_bridge import MavlinkBridge, bound_port, open_link
from roverguard.gateway.engine import Engine
from roverguard.gateway.runtime import Gateway
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import StateSample, Status
from roverguard.schemas.model import ModelParams
from roverguard.sim.mavlink_vehicle import MavlinkVehicle
from test_mavlink_bridge import keep_receiving, line_plan

pytestmark = pytest.mark.network

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
ROVER = 10
ARDUPILOT = 3
PX4 = 12
BOAT = 11  # MAV_TYPE_SURFACE_BOAT
VALUES = {
    "WP_SPEED": 2.0,
    "ATC_STR_RAT_MAX": 120.0,
    "ATC_STR_ACC_MAX": 120.0,
    "ATC_TURN_MAX_G": 0.6,
    "ATC_ACCEL_MAX": 3.5,
    "ATC_DECEL_MAX": 1.5,
}


class HandVehicle:
    """A flight controller driven by the test: it sends what the test says and keeps
    what the bridge sends it."""

    def __init__(self) -> None:
        self.link = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
        self.port = bound_port(self.link)
        self.received: list[Any] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        keep_receiving(self.link, self._stop, self.lock, self.received)

    def requested(self) -> set[str]:
        with self.lock:
            return {str(m.param_id) for m in self.received if m.get_type() == "PARAM_REQUEST_READ"}

    def heartbeat(self, autopilot: int, mav_type: int = ROVER) -> None:
        self.link.mav.send(mavlink2.MAVLink_heartbeat_message(mav_type, autopilot, 1, 15, 4, 3))

    def param(self, name: str, value: float) -> None:
        self.link.mav.send(mavlink2.MAVLink_param_value_message(name.encode(), value, 9, 7, 65535))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.link.close()


class FakePort:
    """The gateway side: records malformed setpoints and the limits it is given."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.malformed: list[str] = []
        self.limits: list[ExecutionLimits | None] = []

    def on_setpoint(self, setpoint: Any, *, transport: str, raw: bytes | None = None) -> None:
        raise AssertionError("no setpoint may reach the gateway in these tests")

    def on_malformed_setpoint(
        self, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        with self.lock:
            self.malformed.append(error)

    def on_state(self, sample: StateSample, *, transport: str) -> None:
        pass

    def on_rejected_input(
        self, channel: str, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        pass

    def on_vehicle_limits(self, limits: ExecutionLimits | None) -> None:
        with self.lock:
            self.limits.append(limits)

    def latest_state(self) -> StateSample | None:
        return None  # a guarded setpoint is then malformed for "no sensed state yet"

    def current_waypoint(self) -> str:
        return "b"

    def status(self) -> Status:
        raise NotImplementedError

    def errors(self) -> list[str]:
        with self.lock:
            return list(self.malformed)


def velocity(vx: float = 1.0) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 8, 1479, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0.0
    )


@pytest.fixture
def rig() -> Iterator[tuple[HandVehicle, MavlinkBridge, FakePort, Any]]:
    vehicle = HandVehicle()
    engine = EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=2.0)
    config = MavlinkConfig(
        controller="udpin:127.0.0.1:0",
        vehicle=f"udpout:127.0.0.1:{vehicle.port}",
        param_retry_s=0.2,
    )
    bridge = MavlinkBridge(config, engine)
    port = FakePort()
    bridge.start(port)
    controller = open_link(
        f"udpout:127.0.0.1:{bridge.controller_port}", source_system=245, source_component=190
    )
    try:
        yield vehicle, bridge, port, controller
    finally:
        controller.close()
        bridge.close()
        vehicle.close()


def refusal(bridge: MavlinkBridge) -> str | None:
    return bridge.status().refusal


def test_the_default_profile_is_ardupilot_and_refuses_before_any_heartbeat() -> None:
    config = MavlinkConfig(controller="udpin:127.0.0.1:0", vehicle="udpout:127.0.0.1:9")
    assert config.autopilot == "ardupilot-rover"
    gate = ProfileGate(config.autopilot, PARAMS, config.wp_speed)
    assert gate.refusal is not None and "no HEARTBEAT" in gate.refusal
    assert ProfileGate("generic", PARAMS, 2.0).refusal is None
    px4 = ProfileGate("px4-rover", PARAMS, 2.0)
    px4.on_heartbeat(PX4, ROVER)
    assert px4.refusal is not None and "yaw rate" in px4.refusal
    assert px4.parameters_to_request() == []


def test_heartbeat_mismatch_refuses_to_guard(rig: Any) -> None:
    vehicle, bridge, port, controller = rig
    assert wait_for(lambda: bool(vehicle.received))  # the bridge's HEARTBEAT: a peer to answer
    vehicle.heartbeat(ARDUPILOT, BOAT)  # ArduPilot, but a boat, behind the rover profile
    assert wait_for(lambda: "autopilot 3, type 11" in (refusal(bridge) or ""))
    controller.mav.send(velocity())
    assert wait_for(lambda: bool(port.errors()))
    error = port.errors()[0]
    assert error.startswith(
        "not guarding: autopilot profile ardupilot-rover: the vehicle's HEARTBEAT"
    )
    assert "MAV_TYPE_GROUND_ROVER" in error
    assert vehicle.requested() == set()  # not the vehicle this profile reads
    assert any("not guarding" in note for note in bridge.status().notes)


def test_a_px4_rover_behind_the_ardupilot_profile_is_refused(rig: Any) -> None:
    """A PX4 rover fails the profile too; the PX4 refusal (adapters/px4_mavlink.py) is
    the reason the setpoints get (it says what to use instead)."""
    vehicle, bridge, port, controller = rig
    assert wait_for(lambda: bool(vehicle.received))
    vehicle.heartbeat(PX4)
    assert wait_for(lambda: "autopilot 12" in (refusal(bridge) or ""))
    controller.mav.send(velocity())
    assert wait_for(lambda: bool(port.errors()))
    assert "PX4" in port.errors()[0]


def test_parameters_unknown_refuse_then_guard_and_changes_take_effect(rig: Any) -> None:
    vehicle, bridge, port, controller = rig
    assert wait_for(lambda: bool(vehicle.received))
    vehicle.heartbeat(ARDUPILOT)
    wanted = {*VALUES, "GUID_TIMEOUT"}
    assert wait_for(lambda: wanted <= vehicle.requested())
    assert "parameters not yet read" in (refusal(bridge) or "")
    controller.mav.send(velocity())
    assert wait_for(lambda: bool(port.errors()))
    assert port.errors()[-1].startswith(
        "not guarding: autopilot profile ardupilot-rover: parameters"
    )
    # All but one: still refused, naming it; unknown ones are asked for again.
    for name, value in VALUES.items():
        if name != "ATC_TURN_MAX_G":
            vehicle.param(name, value)
    assert wait_for(lambda: (refusal(bridge) or "").endswith("not yet read: ATC_TURN_MAX_G"))
    asked = bridge.status().vehicle.param_requests
    assert wait_for(lambda: bridge.status().vehicle.param_requests > asked)
    vehicle.param("ATC_TURN_MAX_G", 0.6)
    assert wait_for(lambda: refusal(bridge) is None)
    assert wait_for(lambda: bool(port.limits) and port.limits[-1] is not None)
    limits = port.limits[-1]
    assert limits is not None and limits.turn_rate_max_rad_s == pytest.approx(math.radians(120.0))
    # Guarding: the setpoint gets past the profile (to the next rule: no state yet).
    n = len(port.errors())
    controller.mav.send(velocity())
    assert wait_for(lambda: len(port.errors()) > n)
    assert "no sensed state yet" in port.errors()[-1]
    # A change mid-run (a ground station's PARAM_SET; ArduPilot broadcasts PARAM_VALUE).
    vehicle.param("ATC_STR_RAT_MAX", 30.0)
    assert wait_for(
        lambda: (
            port.limits[-1] is not None
            and port.limits[-1].turn_rate_max_rad_s == pytest.approx(math.radians(30.0))
        )
    )
    # ATC_DECEL_MAX below B: refused at once, said without waiting for a setpoint.
    n = len(port.errors())
    vehicle.param("ATC_DECEL_MAX", 1.0)
    assert wait_for(lambda: len(port.errors()) > n)
    assert "ATC_DECEL_MAX" in port.errors()[-1] and port.errors()[-1].startswith("not guarding")
    assert port.limits[-1] is None
    assert "B = 1.5" in (refusal(bridge) or "")
    vehicle.param("ATC_DECEL_MAX", 2.0)
    assert wait_for(lambda: refusal(bridge) is None)
    # WP_SPEED below the bridge's wp_speed (the engine's cap): refused.
    vehicle.param("WP_SPEED", 1.0)
    assert wait_for(lambda: "WP_SPEED" in (refusal(bridge) or ""))


def test_emulator_parameter_change_reaches_the_engine() -> None:
    """End to end: the emulator answers the bridge's requests, then a PARAM_SET-like
    change on the vehicle (``set_param``) tightens what the engine checks."""
    plan = line_plan()
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS).start()
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=2.0), plan)
    gateway = Gateway(engine)
    bridge = MavlinkBridge(
        MavlinkConfig(controller="udpin:127.0.0.1:0", vehicle=f"udpout:127.0.0.1:{sim.port}"),
        engine.config,
    )
    gateway.attach(bridge)
    try:
        bridge.start(gateway)
        assert wait_for(lambda: bridge.status().refusal is None, timeout=10.0)
        limits = engine._execution_limits
        assert limits is not None and limits.decel_max_mps2 == PARAMS.B
        sim.set_param("ATC_STR_RAT_MAX", 10.0)
        assert wait_for(
            lambda: (
                engine._execution_limits is not None
                and engine._execution_limits.turn_rate_max_rad_s
                == pytest.approx(math.radians(10.0))
            ),
            timeout=10.0,
        )
        assert bridge.status().vehicle_params["ATC_STR_RAT_MAX"] == 10.0
    finally:
        gateway.shutdown()
        bridge.close()
        sim.close()
