"""The MAVLink bridge over real pymavlink UDP links on 127.0.0.1 (free ports picked at
run time): emulated vehicle <-> bridge <-> a test offboard client. Every thread and
socket a test opens is closed by the test."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import netutil
import pytest
from commands import make_command
from plans import line_ab
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import MavlinkBridge, open_link
from roverguard.gateway.engine import Engine
from roverguard.gateway.runtime import Gateway
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord
from roverguard.sim.mavlink_vehicle import MavlinkVehicle

pytestmark = pytest.mark.network

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
CLIENT_SYSID = 245
GATEWAY_SYSID = 240
BODY_NED = 8
MASK_VEL_YAW_RATE = 1479  # what the gateway sends (vz used, as 0)
MASK_POSITION = 3580


def wait_for(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    return netutil.wait_for(predicate, timeout, interval=0.005)


def velocity(vx: float, yaw_rate: float = 0.0, target: int = 1) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target, 1, BODY_NED, MASK_VEL_YAW_RATE, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yaw_rate
    )


def position(north: float, east: float) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, MASK_POSITION, north, east, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )


def keep_receiving(
    link: Any, stop: threading.Event, lock: threading.Lock, received: list[Any]
) -> None:
    """Append every message ``link`` receives to ``received`` (under ``lock``) until
    ``stop`` is set."""
    while not stop.is_set():
        msg = link.recv_match(blocking=True, timeout=0.02)
        if msg is not None:
            with lock:
                received.append(msg)


class Client:
    """A test offboard program: a receive thread and a 50 Hz setpoint stream."""

    def __init__(self, port: int, sysid: int = CLIENT_SYSID) -> None:
        self.link = open_link(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=190)
        self.lock = threading.Lock()
        self.received: list[Any] = []
        self.stream: Callable[[], Any] | None = None
        self.sent = 0
        self.last_sent_ns = 0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._receive, daemon=True),
            threading.Thread(target=self._send, daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def send(self, msg: Any) -> None:
        with self.lock:
            self.link.mav.send(msg)

    def heartbeat(self) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))

    def _receive(self) -> None:
        keep_receiving(self.link, self._stop, self.lock, self.received)

    def _send(self) -> None:
        next_ns = time.monotonic_ns()
        while not self._stop.is_set():
            factory = self.stream
            if factory is not None:
                self.send(factory())
                self.sent += 1
                self.last_sent_ns = time.monotonic_ns()
            next_ns += 20_000_000
            self._stop.wait(max(0.0, (next_ns - time.monotonic_ns()) / 1e9))

    def messages(self, name: str) -> list[Any]:
        with self.lock:
            return [m for m in self.received if m.get_type() == name]

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.link.close()


class Recorder:
    """A second sink on the gateway: every command and decision, in order."""

    name = "recorder"

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.commands: list[Command] = []
        self.decisions: list[DecisionRecord] = []

    def send_command(self, command: Command) -> None:
        with self.lock:
            self.commands.append(command)

    def send_decision(self, record: DecisionRecord) -> None:
        with self.lock:
            self.decisions.append(record)

    def snapshot(self) -> list[DecisionRecord]:
        with self.lock:
            return list(self.decisions)


def line_plan() -> Any:
    return line_ab("line", 100.0, 5.0)


def start_bridged_gateway(
    engine: Engine, mavlink: MavlinkConfig
) -> tuple[Gateway, Recorder, MavlinkBridge, Client]:
    """A gateway on ``engine`` with a recorder and a MAVLink bridge on ``mavlink``
    attached, the bridge started, the watchdog running, and a client on the bridge's
    controller port (the caller stops them)."""
    gateway = Gateway(engine)
    recorder = Recorder()
    bridge = MavlinkBridge(mavlink, engine.config)
    gateway.attach(bridge)
    gateway.attach(recorder)
    bridge.start(gateway)
    assert bridge.controller_port is not None
    client = Client(bridge.controller_port)
    gateway.start_watchdog()
    return gateway, recorder, bridge, client


def config(vehicle_port: int, **extra: Any) -> MavlinkConfig:
    return MavlinkConfig(
        controller="udpin:127.0.0.1:0", vehicle=f"udpout:127.0.0.1:{vehicle_port}", **extra
    )


def mavlink_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("roverguard-mavlink")]


@contextmanager
def running_vehicle(**options: Any) -> Iterator[MavlinkVehicle]:
    """The vehicle emulator (``options`` to MavlinkVehicle) on a free 127.0.0.1 UDP port,
    closed on leaving."""
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, **options).start()
    try:
        yield sim
    finally:
        sim.close()


@pytest.fixture
def vehicle() -> Iterator[MavlinkVehicle]:
    with running_vehicle() as sim:
        yield sim


# -- the full loop: emulator <-> bridge <-> gateway (engine, watchdog) <-> client ---------
def test_bridge_end_to_end_with_the_gateway(vehicle: MavlinkVehicle) -> None:
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS, max_state_age_s=0.1), line_plan())
    assert vehicle.port is not None
    gateway, recorder, bridge, client = start_bridged_gateway(engine, config(vehicle.port))
    try:
        client.heartbeat()
        # Vehicle -> controller: the vehicle's HEARTBEAT reaches the client.
        assert wait_for(lambda: any(m.get_srcSystem() == 1 for m in client.messages("HEARTBEAT")))
        assert wait_for(lambda: bridge.vehicle_system_id == 1)
        assert wait_for(lambda: gateway.latest_state() is not None)
        # Controller -> vehicle: COMMAND_LONG arm reaches the vehicle; its ACK comes back.
        client.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert wait_for(lambda: vehicle.armed)
        assert "COMMAND_LONG" in vehicle.received_types
        assert wait_for(lambda: bool(client.messages("COMMAND_ACK")))

        # A safe setpoint stream (1 m/s straight) is checked, accepted and reaches the vehicle.
        client.stream = lambda: velocity(1.0)
        assert wait_for(lambda: vehicle.snapshot()[1] > 0.9, timeout=3.0)
        accepted = [d for d in recorder.snapshot() if d.outcome == "accepted"]
        assert accepted and accepted[-1].setpoint is not None
        assert accepted[-1].setpoint.k == 0.0 and accepted[-1].setpoint.waypoint == "b"

        # Too tight a turn (k = -2 1/m, |k| eps > 1) is replaced by the fallback.
        mark = len(vehicle.setpoints())
        client.stream = lambda: velocity(1.0, yaw_rate=2.0)
        assert wait_for(lambda: sum("monitor" in d.reasons for d in recorder.snapshot()) >= 5)
        after = vehicle.setpoints()[mark:]
        assert after and all(abs(s.fields["yaw_rate"]) < 1.0 for s in after)

        # Position targets never reach the vehicle: rejected as malformed.
        client.stream = lambda: position(50.0, 50.0)
        assert wait_for(lambda: sum(d.kind == "malformed" for d in recorder.snapshot()) >= 5)

        # Safe again, then the client goes silent: the watchdog's fallback reaches the
        # vehicle within T (plus one 20 ms tick) of the last decision.
        client.stream = lambda: velocity(1.0)
        time.sleep(0.3)
        client.stream = None
        time.sleep(0.05)
        assert wait_for(lambda: any(d.kind == "watchdog" for d in recorder.snapshot()))
        decisions = recorder.snapshot()
        first_wd = next(i for i, d in enumerate(decisions) if d.kind == "watchdog")
        last_sp = decisions[first_wd - 1]
        assert last_sp.kind == "setpoint" and last_sp.outcome == "accepted"
        gap_ns = decisions[first_wd].decided_mono_ns - last_sp.decided_mono_ns
        assert gap_ns <= PARAMS.T * 1e9
        deadline = last_sp.decided_mono_ns + (PARAMS.T + 0.02) * 1e9

        def arrived() -> list[Any]:
            return [
                s
                for s in vehicle.setpoints()
                if decisions[first_wd].decided_mono_ns <= s.received_mono_ns
            ]

        # The vehicle's receive thread may not have read it yet: wait for it; its own
        # receipt stamp is what is checked against the deadline. (A re-send of the
        # accepted command written just before the watchdog's decision may arrive
        # after it: the braking one is among those that arrived by the deadline.)
        assert wait_for(lambda: bool(arrived()), timeout=2.0)
        assert any(s.fields["vx"] < 1.0 for s in arrived() if s.received_mono_ns <= deadline)
        assert wait_for(lambda: vehicle.snapshot()[1] < 1e-3, timeout=3.0)  # stopped
        # The braking was re-sent as its profile: the speed targets the vehicle got fell
        # from about 1 m/s to 0, in many steps (not one value held, issue 12 A.1).
        braking = [s.fields["vx"] for s in arrived()]
        assert braking[-1] == 0.0
        assert len({round(v, 3) for v in braking if 0.0 < v < 0.95}) >= 5, braking

        # Everything that reached the vehicle came from the gateway, as a 1479 velocity.
        for s in vehicle.setpoints():
            assert s.name == "SET_POSITION_TARGET_LOCAL_NED"
            assert s.src_system == GATEWAY_SYSID and s.fields["type_mask"] == MASK_VEL_YAW_RATE
            assert s.fields["coordinate_frame"] == BODY_NED
        status = bridge.status()
        assert status.controller.setpoints >= status.controller.mapped > 0
        assert status.controller.rejected >= 5 and status.controller.relayed >= 2
        assert status.vehicle.relayed > 0 and status.vehicle.states > 0
        assert status.vehicle.sent == len(recorder.commands)
    finally:
        client.close()
        gateway.shutdown()
        bridge.close()
    assert not mavlink_threads()


def test_command_echoes_the_setpoints_time_boot_ms(vehicle: MavlinkVehicle) -> None:
    """The command answering a setpoint carries its time_boot_ms (the vehicle side can
    correlate); commands from other decisions (watchdog) carry the bridge's clock."""
    engine = Engine(EngineConfig(vehicle="r1", params=PARAMS, max_state_age_s=0.1), line_plan())
    gateway = Gateway(engine)
    assert vehicle.port is not None
    bridge = MavlinkBridge(config(vehicle.port), engine.config)
    gateway.attach(bridge)
    bridge.start(gateway)
    assert bridge.controller_port is not None
    client = Client(bridge.controller_port)
    gateway.start_watchdog()
    marker = 3_000_000_123

    def echoed() -> list[Any]:
        return [
            s
            for s in vehicle.setpoints("SET_POSITION_TARGET_LOCAL_NED")
            if s.src_system == GATEWAY_SYSID and s.fields["time_boot_ms"] == marker
        ]

    try:
        assert wait_for(lambda: gateway.latest_state() is not None)
        msg = velocity(1.0)
        msg.time_boot_ms = marker
        client.send(msg)
        assert wait_for(lambda: bool(echoed()))
        assert len(echoed()) == 1
        assert echoed()[0].fields["type_mask"] == MASK_VEL_YAW_RATE
        assert wait_for(lambda: len(vehicle.setpoints()) > 3)  # the watchdog's fallbacks
        others = [
            s.fields["time_boot_ms"]
            for s in vehicle.setpoints("SET_POSITION_TARGET_LOCAL_NED")
            if s.src_system == GATEWAY_SYSID and s.fields["time_boot_ms"] != marker
        ]
        assert others and all(t < 10**7 for t in others)
    finally:
        client.close()
        gateway.shutdown()
        bridge.close()


# -- the bridge alone, with a fake gateway port -----------------------------------------
class FakePort:
    """Records what the bridge hands the gateway; a fixed state (heading east, 1 m/s)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.setpoints: list[Setpoint] = []
        self.malformed: list[str] = []
        self.states: list[StateSample] = []
        self.rejected: list[str] = []
        self.state = StateSample(
            vehicle="r1", seq=1, stamp_ns=time.time_ns(), east=0, north=0, psi=0, v=1.0
        )

    def on_setpoint(self, setpoint: Setpoint, *, transport: str, raw: bytes | None = None) -> None:
        with self.lock:
            self.setpoints.append(setpoint)

    def on_malformed_setpoint(
        self, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        with self.lock:
            self.malformed.append(error)

    def on_rejected_input(
        self, channel: str, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        with self.lock:
            self.rejected.append(error)

    def on_state(self, sample: StateSample, *, transport: str) -> None:
        with self.lock:
            self.states.append(sample)

    def latest_state(self) -> StateSample | None:
        return self.state

    def current_waypoint(self) -> str:
        return "b"

    def status(self) -> Status:
        return Status(
            vehicle="r1", healthy=True, state="running", decisions=0, accepted=0, fallbacks=0,
            rejected_setpoints=0, malformed=0, plant_failures=0, current_waypoint="b",
            waypoints_reached=0, config_hash="",
        )  # fmt: skip


def test_bridge_maps_blocks_and_filters(vehicle: MavlinkVehicle) -> None:
    port = FakePort()
    assert vehicle.port is not None
    bridge = MavlinkBridge(
        config(vehicle.port, controller_system_ids=[CLIENT_SYSID], vehicle_system_id=1),
        EngineConfig(vehicle="r1", params=PARAMS),
    )
    bridge.start(port)
    assert bridge.controller_port is not None
    client = Client(bridge.controller_port)
    intruder = Client(bridge.controller_port, sysid=77)
    try:
        client.heartbeat()
        # State: the vehicle's LOCAL_POSITION_NED + ATTITUDE become StateSamples.
        assert wait_for(lambda: len(port.states) >= 3)
        assert port.states[-1].vehicle == "r1" and port.states[-1].psi == pytest.approx(
            0.0, abs=1e-6
        )

        # SET_ATTITUDE_TARGET 163: thrust 0.5 * WP_SPEED 2 = 1 m/s, yaw rate 0.3 cw.
        client.send(
            mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, 163, [1, 0, 0, 0], 0, 0, 0.3, 0.5)
        )
        client.send(velocity(2.0, yaw_rate=-0.4))
        assert wait_for(lambda: len(port.setpoints) == 2)
        att, vel = port.setpoints
        assert att.k == pytest.approx(-0.3) and att.a == pytest.approx(0.0)
        assert vel.k == pytest.approx(0.2) and vel.a == pytest.approx(3.5)  # clamped to A
        assert att.waypoint == "b" and abs(att.stamp_ns - time.time_ns()) < 2e9

        # Actuator-direct and motion commands are blocked (they never reach the vehicle)
        # and reported as rejected inputs, not as malformed setpoints: no fallback for
        # what cannot move the vehicle. Unmappable setpoints are malformed (fail closed).
        client.send(mavlink2.MAVLink_manual_control_message(1, 500, 0, 500, 0, 0))
        client.send(mavlink2.MAVLink_rc_channels_override_message(1, 1, *([1900] * 8)))
        client.send(mavlink2.MAVLink_command_long_message(1, 1, 183, 0, 1, 1900, 0, 0, 0, 0, 0))
        client.send(mavlink2.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [1.0] * 8))
        client.send(position(10.0, 0.0))
        client.send(
            mavlink2.MAVLink_set_position_target_global_int_message(
                0, 1, 1, 6, 3580, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
            )
        )
        client.send(velocity(-1.0))  # reverse
        assert wait_for(lambda: len(port.malformed) == 3)
        blocked = [r for r in port.rejected if r.startswith("blocked: ")]
        assert len(blocked) == 4, port.rejected
        assert blocked[0].startswith("blocked: MANUAL_CONTROL")
        assert blocked[2].startswith("blocked: COMMAND_LONG command 183")
        assert "position targets" in port.malformed[0] and "global" in port.malformed[1]
        assert "reverse" in port.malformed[2]
        assert wait_for(
            lambda: any(a.command == 183 and a.result == 2 for a in client.messages("COMMAND_ACK"))
        )

        # Not ours: an unexpected controller, a setpoint for another system.
        intruder.send(velocity(1.0))
        client.send(velocity(1.0, target=9))
        assert wait_for(lambda: bridge.status().controller.filtered >= 2)
        time.sleep(0.1)
        assert len(port.setpoints) == 2 and len(port.malformed) == 3
        status = bridge.status().controller
        assert (status.blocked, status.rejected, status.mapped) == (4, 3, 2)

        # Nothing of that reached the vehicle; the gateway's command does, re-encoded:
        # speed = its profile now (0.9 m/s falling at 1 m/s^2: the lead of 10 ms takes
        # 1 cm/s off), yaw rate = -k v_sensed = 0: the vehicle is at rest (no turning in
        # place).
        assert vehicle.setpoints() == []
        now = time.monotonic_ns()
        bridge.send_command(command(k=0.5, a=-1.0, v_target=0.8, v_basis=0.9, decided_ns=now))
        assert wait_for(lambda: len(vehicle.setpoints()) >= 1)
        sent = vehicle.setpoints()[0].fields
        assert (sent["type_mask"], sent["coordinate_frame"]) == (MASK_VEL_YAW_RATE, BODY_NED)
        assert sent["target_system"] == 1
        assert 0.85 < sent["vx"] <= 0.89 + 1e-6 and sent["yaw_rate"] == 0.0
    finally:
        intruder.close()
        client.close()
        bridge.close()
    assert not mavlink_threads()


def test_vehicle_holds_a_guided_target_then_stops() -> None:
    """The emulator holds the last guided target GUID_TIMEOUT (ArduPilot: 3 s; here
    0.5 s), not T: nothing but the gateway stops it sooner. Then it stops at
    ATC_DECEL_MAX (B)."""
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, timeout_s=0.5).start()
    assert sim.port is not None
    link = open_link(f"udpout:127.0.0.1:{sim.port}", source_system=GATEWAY_SYSID)
    try:
        link.mav.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert wait_for(lambda: sim.armed)
        for _ in range(60):  # 1.2 s at 50 Hz toward 2 m/s
            link.mav.send(velocity(2.0, yaw_rate=-0.2))
            time.sleep(0.02)
        last_sent = time.monotonic_ns()
        pose, v = sim.snapshot()
        assert v == pytest.approx(2.0, abs=0.05)
        assert pose.psi > 0.1  # yaw rate -0.2 cw is a left turn
        time.sleep(0.3)  # well past T, within GUID_TIMEOUT: still driving the target
        held = [
            (t, s) for t, _, s, _ in sim.history() if last_sent + 0.05e9 < t < last_sent + 0.3e9
        ]
        assert held and all(s == pytest.approx(2.0, abs=0.05) for _, s in held)
        assert wait_for(lambda: sim.snapshot()[1] == 0.0, timeout=0.5 + 2.0 / PARAMS.B + 2.0)
        # It stopped no sooner than the timeout and at no more than ATC_DECEL_MAX.
        trace = sim.history()
        slowing = [(t, s) for t, _, s, _ in trace if t > last_sent and s < 1.95]
        assert slowing and slowing[0][0] >= last_sent + 0.5e9
        speeds = [(t, s) for t, _, s, _ in trace if t > last_sent]
        for (t0, s0), (t1, s1) in itertools.pairwise(speeds):
            assert s0 - s1 <= PARAMS.B * (t1 - t0) / 1e9 + 1e-9
    finally:
        link.close()
        sim.close()


def command(
    k: float, a: float, v_target: float, *, v_basis: float = 0.0, decided_ns: int = 0
) -> Command:
    valid_until_ns = decided_ns + round(PARAMS.T * 1e9) if decided_ns else 0
    return make_command(
        source="fallback", k=k, a=a, v_target=v_target, v_basis=v_basis,
        decided_ns=decided_ns, valid_until_ns=valid_until_ns,
    )  # fmt: skip


def test_emulator_runs_as_a_module() -> None:
    """``python -m roverguard.sim.mavlink_vehicle --port N``: a rover HEARTBEAT comes back."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "roverguard.sim.mavlink_vehicle",
            "--port",
            "0",
            "--autopilot",
            "px4",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        port = int(line.split("udp 127.0.0.1:")[1].split()[0])
        link = open_link(f"udpout:127.0.0.1:{port}", source_system=GATEWAY_SYSID)
        try:
            link.mav.send(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
            msg = link.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
            assert msg is not None and (msg.type, msg.autopilot) == (10, 12)
            assert msg.custom_mode == 6 << 16  # PX4 OFFBOARD
        finally:
            link.close()
    finally:
        proc.terminate()
        proc.wait(timeout=5.0)


def test_px4_mode_changes_and_component_allowlist() -> None:
    """PX4's DO_SET_MODE names main / sub mode (MAVSDK: offboard 1, 6, 0; hold 129, 4,
    3); ArduPilot's names the mode number. Component ids have an allowlist too."""
    from roverguard.adapters.mavlink_mapping import (
        MessageFacts,
        RoutePolicy,
        Verdict,
        route_controller_message,
        set_mode_custom_mode,
    )
    from roverguard.schemas.mavlink import DEFAULT_ALLOWED_MODES, PX4_HOLD, PX4_OFFBOARD

    nan = float("nan")
    assert set_mode_custom_mode((1.0, 6.0, 0.0, nan), px4=True) == PX4_OFFBOARD
    assert set_mode_custom_mode((129.0, 4.0, 3.0), px4=True) == PX4_HOLD
    assert set_mode_custom_mode((1.0, 6.0, nan), px4=True) == PX4_OFFBOARD
    assert set_mode_custom_mode((1.0, 15.0), px4=False) == 15
    assert set_mode_custom_mode((0.0, 6.0, 0.0), px4=True) is None  # no custom mode flag
    assert set_mode_custom_mode((1.0, 6.5, 0.0), px4=True) is None
    assert set_mode_custom_mode((1.0, 300.0, 0.0), px4=True) is None
    policy = RoutePolicy((), 1, DEFAULT_ALLOWED_MODES, px4_modes=True)

    def verdict(params: tuple[float, ...], p: RoutePolicy = policy) -> Verdict:
        return route_controller_message(MessageFacts("COMMAND_LONG", 245, 1, 176, params), p)[0]

    assert verdict((1.0, 6.0, 0.0)) is Verdict.RELAY  # OFFBOARD
    assert verdict((129.0, 4.0, 3.0)) is Verdict.RELAY  # HOLD (AUTO_LOITER)
    assert verdict((1.0, 4.0, 4.0)) is Verdict.BLOCK  # AUTO_MISSION
    assert verdict((1.0, 4.0, 5.0)) is Verdict.BLOCK  # AUTO_RTL
    assert verdict((1.0, 1.0, 0.0)) is Verdict.BLOCK  # MANUAL
    ardupilot = policy._replace(px4_modes=False)
    assert verdict((1.0, 6.0, 0.0), ardupilot) is Verdict.BLOCK  # Rover RTL
    assert verdict((1.0, 15.0, 0.0), ardupilot) is Verdict.RELAY  # GUIDED
    only_190 = policy._replace(controller_component_ids=(190,))
    heartbeat = MessageFacts("HEARTBEAT", 245, src_component=190)
    assert route_controller_message(heartbeat, only_190).verdict is Verdict.RELAY
    other = route_controller_message(heartbeat._replace(src_component=191), only_190)
    assert other == (Verdict.FILTER, "component id 191 not allowed")
