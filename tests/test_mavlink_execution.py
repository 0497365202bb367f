"""Over MAVLink, what is checked is what the vehicle executes, on the state it is in
(issue 12: A.1 brake on a speed-target actuator, A.2 yaw rate k v_sensed, A.3 the
speed cap, A.4 valid-until, B.5 vehicle time).

Most tests drive the bridge on a fake vehicle link and a fake clock (no sockets): the
frames it writes are parsed back, vehicle messages are real pymavlink messages. The
last ones run the ArduPilot Rover emulator over UDP on 127.0.0.1 (free ports).
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import time
from collections.abc import Iterator
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from commands import make_command
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import (
    MavlinkBridge,
    MavlinkError,
    _Writer,
    check_speed_cap,
    open_link,
)
from roverguard.adapters.mavlink_mapping import (
    AttitudePairer,
    PositionReading,
    VehicleClock,
    actuation_setpoint,
    boot_ms_difference,
    profile_speed,
)
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import Command, StateSample
from roverguard.sim.mavlink_vehicle import MavlinkVehicle, RoverParams
from test_mavlink_bridge import PARAMS, FakePort, wait_for

PARAMS_T = 0.1
T_NS = 100_000_000
MS = 1_000_000
VEHICLE_BOOT_MONO_NS = 5_000_000_000  # the fake vehicle booted at gateway mono 5 s
WALL_MINUS_MONO_NS = 1_700_000_000_000_000_000


# -- fakes ---------------------------------------------------------------------------------
class FakeClock:
    def __init__(self, mono_ns: int) -> None:
        self.mono_ns = mono_ns

    def mono(self) -> int:
        return self.mono_ns

    def wall(self) -> int:
        return self.mono_ns + WALL_MINUS_MONO_NS

    def advance_ms(self, ms: float) -> None:
        self.mono_ns += round(ms * MS)


class FakeLink:
    """A link that keeps what is written to it."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []
        self.fd = None

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))

    def messages(self, name: str | None = None) -> list[Any]:
        parser = mavlink2.MAVLink(None)
        out = []
        for frame in self.frames:
            for msg in parser.parse_buffer(frame) or []:
                if name is None or msg.get_type() == name:
                    out.append(msg)
        return out

    def recv(self) -> bytes:
        return b""  # nothing waiting (the bridge reads the controller before a state)

    def close(self) -> None:
        pass


class TimedPort(FakePort):
    """FakePort that also keeps each state's receipt time."""

    def __init__(self) -> None:
        super().__init__()
        self.received_wall: list[int] = []

    def on_state(self, sample: StateSample, *, transport: str) -> None:
        with self.lock:
            self.states.append(sample)
            self.received_wall.append(time.time_ns())


def from_vehicle(msg: Any, system: int = 1, component: int = 1) -> Any:
    """``msg`` as the bridge reads it from the vehicle (packed, parsed back)."""
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    buf = msg.pack(mav)
    parsed = mavlink2.MAVLink(None).parse_buffer(buf)
    assert parsed
    return parsed[0]


class Rig:
    """A bridge with fake links, a fake clock and a fake gateway port."""

    def __init__(self, engine: EngineConfig | None = None, **config: Any) -> None:
        self.clock = FakeClock(10_000_000_000)
        cfg = MavlinkConfig(
            controller="udpin:127.0.0.1:0",
            vehicle="udpout:127.0.0.1:9",
            vehicle_system_id=1,
            **config,
        )
        engine = engine or EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=cfg.wp_speed)
        self.bridge = MavlinkBridge(cfg, engine)
        self.bridge._mono = self.clock.mono
        self.bridge._wall = self.clock.wall
        self.vehicle = FakeLink()
        self.controller = FakeLink()
        self.bridge._vehicle = self.vehicle
        self.bridge._controller = self.controller
        self.bridge._gateway_mav = mavlink2.MAVLink(
            _Writer(self.vehicle), srcSystem=240, srcComponent=191
        )
        self.port = FakePort()
        self.bridge._port = self.port

    def vehicle_ns(self, mono_ns: int | None = None) -> int:
        return (self.clock.mono_ns if mono_ns is None else mono_ns) - VEHICLE_BOOT_MONO_NS

    def feed(self, msg: Any) -> None:
        self.bridge._on_vehicle_message(from_vehicle(msg))

    def sync(self, out_ms: float = 1.0, back_ms: float = 3.0) -> None:
        """One TIMESYNC round trip: the request takes ``out_ms``, the answer ``back_ms``."""
        self.bridge._send_timesync(self.clock.mono_ns)
        request = self.vehicle.messages("TIMESYNC")[-1]
        assert request.tc1 == 0
        self.clock.advance_ms(out_ms)
        tc1 = (self.vehicle_ns() // 1000) * 1000  # ArduPilot: boot us x 1000 at receipt
        self.clock.advance_ms(back_ms)
        self.feed(mavlink2.MAVLink_timesync_message(tc1, request.ts1))

    def state_pair(self, measured_mono_ns: int, north: float = 0.0, vn: float = 0.0) -> None:
        """ATTITUDE + LOCAL_POSITION_NED measured at ``measured_mono_ns`` (heading
        north), read now."""
        boot_ms = self.vehicle_ns(measured_mono_ns) // MS
        self.feed(mavlink2.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        self.feed(
            mavlink2.MAVLink_local_position_ned_message(boot_ms, north, 0.0, 0.0, vn, 0.0, 0.0)
        )

    def setpoints(self) -> list[Any]:
        return self.vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")


def command(
    now_ns: int, *, k: float = 0.0, a: float = 0.0, v_basis: float = 0.0, source: str = "accepted"
) -> Command:
    return make_command(
        source=source,  # type: ignore[arg-type]
        k=k, a=a, v_target=max(0.0, v_basis + a * PARAMS.T), v_basis=v_basis,
        decided_ns=now_ns, valid_until_ns=now_ns + T_NS,
        valid_until_wall_ns=now_ns + T_NS + WALL_MINUS_MONO_NS,
    )  # fmt: skip


# -- A.1 / A.2: the command in force, as executed -------------------------------------------
def test_profile_and_actuation_setpoint() -> None:
    now = 10**12
    brake = command(now, a=-1.5, v_basis=9.85, source="fallback")
    # The profile falls at B from v_basis, re-evaluated at each send (not 9.85 held).
    speeds = [profile_speed(brake, now + i * 20 * MS, PARAMS.T) for i in range(6)]
    assert speeds == pytest.approx([9.85 - 1.5 * 0.02 * i for i in range(6)])
    assert profile_speed(brake, now + 10 * 10**9, PARAMS.T) == 0.0  # stops at 0
    # The lead: v(now + lead), capped at wp_speed; yaw rate -k v_sensed (clockwise).
    left = command(now, k=0.2, a=1.0, v_basis=1.0)
    sp = actuation_setpoint(
        left, now, lead_ns=10 * MS, period_s=PARAMS.T, v_sensed=1.9, wp_speed=5.0
    )
    assert sp.vx == pytest.approx(1.01) and sp.yaw_rate == pytest.approx(-0.38)  # left: ccw
    capped = actuation_setpoint(
        command(now, k=-0.5, a=3.5, v_basis=4.9),
        now + 50 * MS,
        lead_ns=10 * MS,
        period_s=PARAMS.T,
        v_sensed=2.0,
        wp_speed=5.0,
    )
    assert capped.vx == 5.0 and capped.yaw_rate == pytest.approx(1.0)  # right: cw positive
    # Near v = 0 the yaw rate is k v ~ 0: a skid-steer does not turn in place.
    parked = actuation_setpoint(left, now, lead_ns=0, period_s=PARAMS.T, v_sensed=0.0, wp_speed=5.0)
    assert parked.yaw_rate == 0.0 and math.copysign(1.0, parked.yaw_rate) == 1.0
    # The lead's bound: between sends ``gap`` apart, the target errs from v(t) by at
    # most |a| max(lead, gap - lead).
    gap, lead = 20 * MS, 10 * MS
    for t in range(now, now + T_NS - gap, 7 * MS):
        sent = actuation_setpoint(
            brake, t, lead_ns=lead, period_s=PARAMS.T, v_sensed=None, wp_speed=50.0
        )
        for u in range(t, t + gap + 1, MS):
            assert (
                abs(sent.vx - profile_speed(brake, u, PARAMS.T))
                <= 1.5 * max(lead, gap - lead) / 1e9 + 1e-12
            )


def test_a_command_without_its_profile_keeps_the_old_meaning() -> None:
    """A command from an engine that predates the contract (v_basis left 0) is read as
    the profile through v_target at decided + T."""
    now = 10**12
    old = make_command(reason="", v_target=1.0, decided_ns=now, valid_until_ns=now + T_NS)
    assert profile_speed(old, now + 30 * MS, PARAMS.T) == pytest.approx(1.0)
    stopped_blind = command(now, a=-1.5, v_basis=0.0, source="fallback")
    assert profile_speed(stopped_blind, now, PARAMS.T) == 0.0


def test_the_bridge_resends_the_command_in_force_at_each_state() -> None:
    rig = Rig()
    rig.sync()
    clock = rig.clock
    start = clock.mono_ns
    rig.bridge.send_command(command(start, k=0.2, a=-1.5, v_basis=2.0))
    first = rig.setpoints()[-1]
    assert first.vx == pytest.approx(2.0 - 1.5 * 0.01)  # v(now + 10 ms lead)
    assert first.type_mask == 1479 and first.coordinate_frame == 8 and first.target_system == 1
    # Each state read re-sends it: the profile then, the yaw rate at the speed just read.
    for i in range(1, 4):
        clock.advance_ms(20)
        rig.state_pair(clock.mono_ns - 5 * MS, north=0.1 * i, vn=1.9)
        sent = rig.setpoints()[-1]
        assert sent.vx == pytest.approx(2.0 - 1.5 * (0.02 * i + 0.01))
        # k > 0: left, clockwise < 0; the speed read (measured 5 ms ago, to the ms)
        # carried to now along the command's a = -1.5.
        assert sent.yaw_rate == pytest.approx(-0.2 * (1.9 - 1.5 * 0.005), abs=0.2 * 1.5 * 0.0011)
    status = rig.bridge.status()
    assert status.vehicle.resent == 3 and status.vehicle.sent == 1 and status.command == "in_force"


def test_the_bridge_stops_the_vehicle_once_the_command_expires() -> None:
    rig = Rig()
    rig.sync()
    clock = rig.clock
    rig.bridge.send_command(command(clock.mono_ns, k=0.3, a=0.0, v_basis=1.5))
    clock.advance_ms(100)  # valid_until: no new command came
    for _ in range(3):
        rig.state_pair(clock.mono_ns - 5 * MS, vn=1.5)
        stop = rig.setpoints()[-1]
        assert (stop.vx, stop.vy, stop.yaw_rate) == (0.0, 0.0, 0.0)
        clock.advance_ms(20)
    status = rig.bridge.status()
    assert status.vehicle.expired_stops == 3 and status.command == "expired"
    assert any("stop" in note for note in status.notes)
    # A new command ends it.
    rig.bridge.send_command(command(clock.mono_ns, a=1.0, v_basis=1.0))
    assert rig.setpoints()[-1].vx == pytest.approx(1.01)
    assert rig.bridge.status().command == "in_force"


def test_the_timer_resends_when_states_are_late() -> None:
    """No state arrives: the receive loop re-sends the command in force every
    yaw_rate_hold_s / 2 (20 ms by default; never less often than T/2)."""
    rig = Rig(wp_speed=5.0)
    clock = rig.clock
    rig.bridge._timers(50 * MS)  # heartbeat, TIMESYNC request
    start = clock.mono_ns
    rig.bridge.send_command(command(start, a=-1.5, v_basis=3.0, source="fallback"))
    sent = len(rig.setpoints())
    clock.advance_ms(19)
    wake = rig.bridge._timers(50 * MS)
    assert len(rig.setpoints()) == sent and wake <= start + 20 * MS <= start + T_NS // 2
    clock.advance_ms(1)
    rig.bridge._timers(50 * MS)
    assert len(rig.setpoints()) == sent + 1
    assert rig.setpoints()[-1].vx == pytest.approx(3.0 - 1.5 * 0.03)
    clock.advance_ms(80)  # at valid_until: the stop
    rig.bridge._timers(50 * MS)
    assert rig.setpoints()[-1].vx == 0.0 and rig.bridge.status().vehicle.expired_stops == 1


# -- A.3: the speed cap ---------------------------------------------------------------------
def test_speed_cap_must_match_the_engine() -> None:
    assert check_speed_cap(2.0, 2.0) is None
    assert "speed_cap_mps = 2.0" in (check_speed_cap(0.0, 2.0) or "")
    assert "3.0 m/s" in (check_speed_cap(3.0, 2.0) or "")
    with pytest.raises(MavlinkError, match="speed_cap_mps"):
        Rig(EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=3.0))
    assert Rig().bridge.status().speed_cap_checked
    unchecked = Rig(EngineConfig(vehicle="r1", params=PARAMS)).bridge.status()
    assert not unchecked.speed_cap_checked and any("wp_speed" in n for n in unchecked.notes)
    # The bridge never sends above wp_speed.
    rig = Rig(wp_speed=1.0)
    rig.bridge.send_command(command(rig.clock.mono_ns, a=3.5, v_basis=0.9))
    rig.clock.advance_ms(60)
    rig.bridge._timers(50 * MS)
    assert rig.setpoints()[-1].vx == 1.0


# -- B.5: vehicle time ----------------------------------------------------------------------
def test_no_state_before_timesync() -> None:
    rig = Rig()
    rig.state_pair(rig.clock.mono_ns)
    assert rig.port.states == []
    status = rig.bridge.status()
    assert status.vehicle.untimed == 1 and status.clock_offset_ns is None
    assert any("TIMESYNC" in note for note in status.notes)


def test_a_state_read_50_ms_late_is_stamped_50_ms_old() -> None:
    rig = Rig()
    rig.sync(out_ms=1.0, back_ms=3.0)  # round trip 4 ms, asymmetric
    status = rig.bridge.status()
    assert status.vehicle.timesync_answers == 1
    assert status.clock_offset_ns == pytest.approx(-VEHICLE_BOOT_MONO_NS, abs=2 * MS + 1000)
    measured = rig.clock.mono_ns
    rig.clock.advance_ms(50)  # read 50 ms after the measurement
    rig.state_pair(measured)
    (sample,) = rig.port.states
    true_wall = measured + WALL_MINUS_MONO_NS
    # Within its stated uncertainty of the true measurement time: half the round trip
    # (2 ms), tc1's resolution (1 us), half of time_boot_ms's (0.5 ms).
    assert abs(sample.stamp_ns - true_wall) <= sample.stamp_err_ns
    assert 2 * MS <= sample.stamp_err_ns <= 2 * MS + MS
    age = rig.clock.wall() - sample.stamp_ns
    assert 50 * MS - sample.stamp_err_ns <= age <= 50 * MS + sample.stamp_err_ns
    # Not the receipt time (what the bridge stamped before).
    assert rig.clock.wall() - sample.stamp_ns > 45 * MS


def test_position_is_paired_with_the_attitude_of_its_time() -> None:
    rig = Rig()
    rig.sync()
    t = rig.vehicle_ns() // MS
    rig.clock.advance_ms(100)  # all of them measured before they are read
    # Two ATTITUDEs; the position of the first one's time arrives after both.
    rig.feed(mavlink2.MAVLink_attitude_message(t, 0, 0, 0.0, 0, 0, 0))  # north
    rig.feed(mavlink2.MAVLink_attitude_message(t + 20, 0, 0, math.pi / 2, 0, 0, 0))  # east
    rig.feed(mavlink2.MAVLink_local_position_ned_message(t, 1.0, 2.0, 0, 0.0, 0.0, 0))
    (sample,) = rig.port.states
    assert sample.psi == pytest.approx(math.pi / 2)  # heading north (ENU psi), not east
    assert (sample.east, sample.north) == (2.0, 1.0)
    # Position first, its ATTITUDE after: paired when it comes, gap 0.
    rig.feed(mavlink2.MAVLink_local_position_ned_message(t + 40, 1.0, 2.0, 0, 0.0, 0.0, 0))
    assert len(rig.port.states) == 1
    rig.feed(mavlink2.MAVLink_attitude_message(t + 40, 0, 0, math.pi, 0, 0, 0))
    assert len(rig.port.states) == 2 and rig.port.states[-1].psi == pytest.approx(-math.pi / 2)
    # No ATTITUDE of its time: the nearest within max_attitude_age_s, the gap added to
    # the uncertainty.
    err_exact = rig.port.states[-1].stamp_err_ns
    rig.feed(mavlink2.MAVLink_local_position_ned_message(t + 50, 1.0, 2.0, 0, 0.0, 0.0, 0))
    rig.feed(mavlink2.MAVLink_attitude_message(t + 60, 0, 0, 0.0, 0, 0, 0))
    assert len(rig.port.states) == 3
    assert rig.port.states[-1].stamp_err_ns - err_exact == pytest.approx(10 * MS, abs=1000)


def test_pairer_drops_a_position_with_no_attitude_near_it() -> None:
    pairer = AttitudePairer(tolerance_ms=20)
    assert pairer.on_attitude(100, 0.1) == []
    assert pairer.on_position(PositionReading(200, 0, 0, 0, 0)) == []  # waits
    (pairing,) = pairer.on_attitude(240, 0.2)  # later than it: none of its time will come
    assert pairing.yaw is None
    assert boot_ms_difference(5, 2**32 - 5) == 10 and boot_ms_difference(2**32 - 5, 5) == -10


def test_vehicle_clock_estimate_drift_and_jumps() -> None:
    clock = VehicleClock(drift_ppm=100.0)
    assert clock.to_mono(123, 0) is None
    ts1 = clock.request(1_000_000)
    assert not clock.answer(5, ts1 + 1, 2_000_000)  # not ours
    assert clock.answer(50_000_000, ts1, 9_000_000)  # rtt 8 ms
    estimate = clock.estimate
    assert estimate is not None and estimate.half_width_ns == 4_000_000 + 1000
    # The bound grows by the drift: 100 ppm of 10 s is 1 ms.
    assert clock.error_ns(estimate, 9_000_000 + 10**10) == 5_000_000 + 1000
    # A tighter answer replaces it; one inconsistent beyond both bounds is a jump.
    ts1 = clock.request(20_000_000)
    assert clock.answer(45_000_000 + 20_500_000, ts1, 21_000_000)
    assert clock.estimate is not None and clock.estimate.round_trip_ns == 1_000_000
    assert clock.jumps == 0
    ts1 = clock.request(30_000_000)
    assert clock.answer(1_000_000, ts1, 31_000_000)  # the vehicle rebooted
    assert clock.jumps == 1 and clock.estimate is not None
    assert clock.estimate.offset_ns == 1_000_000 - 30_500_000


def test_a_stamp_from_the_future_drops_the_estimate() -> None:
    rig = Rig()
    rig.sync()
    rig.state_pair(rig.clock.mono_ns + 200 * MS)  # measured 200 ms from now: impossible
    assert rig.port.states == [] and rig.bridge.status().vehicle.bad_stamp == 1
    assert rig.bridge.status().clock_offset_ns is None
    assert any("future" in error for error in rig.port.rejected)


def test_timesync_answers_to_the_bridge_are_not_relayed() -> None:
    rig = Rig()
    rig.sync()
    assert rig.controller.messages("TIMESYNC") == []
    # The vehicle's own request (and answers to others) are relayed as before.
    rig.feed(mavlink2.MAVLink_timesync_message(0, 77))
    rig.feed(mavlink2.MAVLink_timesync_message(5, 78))
    assert [m.ts1 for m in rig.controller.messages("TIMESYNC")] == [77, 78]


# -- the emulator executes as ArduPilot Rover -----------------------------------------------
@pytest.fixture
def rover() -> Iterator[tuple[MavlinkVehicle, Any]]:
    sim = MavlinkVehicle(
        "udpin:127.0.0.1:0", params=PARAMS, rover=RoverParams(ATC_ACCEL_MAX=3.5, ATC_DECEL_MAX=1.5)
    ).start()
    assert sim.port is not None
    link = open_link(f"udpout:127.0.0.1:{sim.port}", source_system=240, source_component=191)
    try:
        yield sim, link
    finally:
        link.close()
        sim.close()


def body_target(vx: float, yaw_rate: float) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 8, 1479, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yaw_rate
    )


@pytest.mark.network
def test_emulator_ramps_clamps_and_limits_the_turn(rover: tuple[MavlinkVehicle, Any]) -> None:
    sim, link = rover
    link.mav.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert wait_for(lambda: sim.armed)
    mark = time.monotonic_ns()
    for _ in range(50):  # 1 s: 5 m/s (above WP_SPEED 2) and 3 rad/s clockwise
        link.mav.send(body_target(5.0, 3.0))
        time.sleep(0.02)
    trace = [e for e in sim.history() if e[0] > mark]
    assert max(s for _, _, s, _ in trace) == pytest.approx(2.0)  # clamped to WP_SPEED
    rate_cap = math.radians(120.0)  # ATC_STR_RAT_MAX
    slew = math.radians(120.0)  # ATC_STR_ACC_MAX
    for (t0, _, s0, r0), (t1, _, s1, r1) in itertools.pairwise(trace):
        dt = (t1 - t0) / 1e9
        assert s1 - s0 <= 3.5 * dt + 1e-9  # ATC_ACCEL_MAX
        assert abs(r1 - r0) <= slew * dt + 1e-9
        lateral = 0.6 * 9.80665 / max(s1, 1.0)
        assert abs(r1) <= min(rate_cap, max(lateral, math.radians(1.0))) + 1e-9
    assert all(r <= 0.0 for *_, r in trace)  # clockwise (MAVLink +) is a right turn
    assert trace[-1][3] == pytest.approx(-rate_cap)


@pytest.mark.network
def test_emulator_turns_in_place_at_zero_speed(rover: tuple[MavlinkVehicle, Any]) -> None:
    """Why the bridge sends k v_sensed: ArduPilot executes a yaw rate at speed 0."""
    sim, link = rover
    link.mav.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert wait_for(lambda: sim.armed)
    for _ in range(25):
        link.mav.send(body_target(0.0, -0.5))
        time.sleep(0.02)
    pose, v = sim.snapshot()
    assert v == 0.0 and (pose.east, pose.north) == (0.0, 0.0) and pose.psi > 0.1


@pytest.mark.network
def test_emulator_answers_timesync_as_ardupilot(rover: tuple[MavlinkVehicle, Any]) -> None:
    sim, link = rover
    for _ in range(3):  # a stalled host may lose the first exchange: retry
        sent = time.monotonic_ns()
        link.mav.send(mavlink2.MAVLink_timesync_message(0, 4242))
        answer = link.recv_match(type="TIMESYNC", blocking=True, timeout=2.0)
        received = time.monotonic_ns()
        if answer is not None:
            break
    assert answer is not None and answer.ts1 == 4242
    assert answer.tc1 % 1000 == 0  # boot microseconds x 1000
    assert sim.boot_ns(sent) - 1000 <= answer.tc1 <= sim.boot_ns(received)
    link.mav.send(mavlink2.MAVLink_timesync_message(answer.tc1, 4243))  # an answer: ignored
    assert link.recv_match(type="TIMESYNC", blocking=True, timeout=0.3) is None


@pytest.mark.network
def test_late_telemetry_is_stamped_with_its_measurement_time() -> None:
    """The emulator sends each state 50 ms after it measured it: through the bridge (real
    links) every state's stamp is its true measurement time (the emulator's loop that
    measured that pose) within the stamp's uncertainty, not its receipt."""
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, telemetry_delay_s=0.05).start()
    assert sim.port is not None
    port = TimedPort()
    bridge = MavlinkBridge(
        MavlinkConfig(controller="udpin:127.0.0.1:0", vehicle=f"udpout:127.0.0.1:{sim.port}"),
        EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=2.0),
    )
    driver = open_link(f"udpout:127.0.0.1:{sim.port}", source_system=240, source_component=191)
    try:
        bridge.start(port)
        # Drive it (from a second link) so that each loop's pose is different.
        driver.mav.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert wait_for(lambda: sim.armed)
        stop = threading.Event()

        def drive() -> None:
            while not stop.is_set():
                driver.mav.send(body_target(1.0, 0.0))
                stop.wait(0.02)

        thread = threading.Thread(target=drive, daemon=True)
        thread.start()
        try:
            assert wait_for(lambda: sim.snapshot()[1] > 0.9, timeout=5.0)
            mark = len(port.states)
            assert wait_for(lambda: len(port.states) >= mark + 25, timeout=10.0), bridge.status()
        finally:
            stop.set()
            thread.join(timeout=2.0)
        with port.lock:
            states, received = port.states[mark:], port.received_wall[mark:]
        wall_minus_mono = time.time_ns() - time.monotonic_ns()
        history = sim.history()
        for sample, receipt in zip(states, received, strict=True):
            # The loop that measured this pose (float32 on the wire: 2 cm apart a loop).
            t_true = min(
                history,
                key=lambda e: math.hypot(e[1].east - sample.east, e[1].north - sample.north),
            )[0]
            true_wall = t_true + wall_minus_mono
            # +1 ms: the wall/monotonic reads here and in the bridge.
            assert abs(sample.stamp_ns - true_wall) <= sample.stamp_err_ns + MS, (
                (sample.stamp_ns - true_wall) / MS,
                sample.stamp_err_ns / MS,
            )
            assert receipt - sample.stamp_ns >= 50 * MS - sample.stamp_err_ns - MS
    finally:
        driver.close()
        bridge.close()
        sim.close()
