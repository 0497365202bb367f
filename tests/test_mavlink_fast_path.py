"""The MAVLink bridge's per-command shortcuts give what they replace, bit for bit.

``actuation_target`` (the speed and yaw rate of every frame the bridge sends) is
``actuation_setpoint`` written out; ``encode_velocity_frame`` is ``encode_frame`` around
the payload ``_SPTL.unpacker`` packs; ``frame_crc`` (adapters/mavlink_parse.py) is pymavlink's ``x25crc``. Each is checked
here against a copy of the code it replaced (the composition of ``profile_speed`` and
the frame conversions; the generic pack and frame), on random inputs that include the
edges (NaN, infinities, -0.0, values past float32, times before the decision), and the
bridge's own frames against the frames the replaced code built.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import threading
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import hypothesis.strategies as st
import pytest
from commands import make_command
from hypothesis import given, settings
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters import mavlink_bridge
from roverguard.adapters.mavlink_bridge import (
    FLOAT32_MAX,
    MavlinkBridge,
    Signer,
    _Writer,
    encode_frame,
    encode_velocity_frame,
    open_link,
)
from roverguard.adapters.mavlink_mapping import (
    MASK_COMMAND,
    MAV_FRAME_BODY_NED,
    STOP_SETPOINT,
    VelocitySetpoint,
    actuation_setpoint,
    actuation_target,
    profile_speed,
)
from roverguard.adapters.mavlink_parse import frame_crc
from roverguard.monitor.frames import yaw_rate_ccw_to_ned, yaw_rate_from_curvature
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.schemas.messages import Command
from test_mavlink_bridge import PARAMS, FakePort, wait_for

_SPTL = mavlink2.MAVLink_set_position_target_local_ned_message


# -- the replaced code, kept as the reference ------------------------------------------------
def reference_setpoint(
    command: Command,
    now_ns: int,
    *,
    lead_ns: int,
    period_s: float,
    v_sensed: float | None,
    wp_speed: float,
    v_sensed_at_ns: int | None = None,
) -> VelocitySetpoint:
    """``actuation_setpoint`` as it was (adapters/mavlink_mapping.py before the fast path)."""
    speed = min(profile_speed(command, now_ns + lead_ns, period_s), wp_speed)
    if v_sensed is None:
        turn_speed = speed
    elif v_sensed_at_ns is None:
        turn_speed = max(0.0, v_sensed)
    else:
        elapsed = max(0, now_ns - v_sensed_at_ns) / 1e9
        turn_speed = min(max(0.0, v_sensed + command.a * elapsed), max(v_sensed, wp_speed))
    rate_cw = yaw_rate_ccw_to_ned(yaw_rate_from_curvature(command.k, turn_speed))
    if rate_cw == 0.0:
        rate_cw = 0.0
    return VelocitySetpoint(MAV_FRAME_BODY_NED, MASK_COMMAND, speed, 0.0, rate_cw)


def reference_frame(
    sp: VelocitySetpoint, seq: int, system: int, component: int, boot_ms: int, target: int,
    target_component: int, signer: Signer | None,
) -> bytes:  # fmt: skip
    """The bridge's ``_write_setpoint`` frame as it was: the float32 check, the generic
    pack, ``encode_frame``."""
    if not (
        abs(sp.vx) <= FLOAT32_MAX and abs(sp.vy) <= FLOAT32_MAX and abs(sp.yaw_rate) <= FLOAT32_MAX
    ):
        sp = STOP_SETPOINT
    payload = _SPTL.unpacker.pack(
        boot_ms, 0.0, 0.0, 0.0, sp.vx, sp.vy, 0.0, 0.0, 0.0, 0.0, 0.0, sp.yaw_rate,
        sp.type_mask, target, target_component, sp.coordinate_frame,
    )  # fmt: skip
    return encode_frame(_SPTL, seq, system, component, payload, signer)


def bits(*values: float) -> bytes:
    """Floats as their IEEE bits: equal means the same value, -0.0 and NaN included."""
    return struct.pack(f"<{len(values)}d", *values)


# -- strategies ---------------------------------------------------------------------------------
EDGES = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e-300, 5e-324, FLOAT32_MAX, 3.5e38, 1e308]
floats_any = st.one_of(st.sampled_from(EDGES), st.floats(allow_nan=True, allow_infinity=True))
speeds = st.one_of(st.floats(0.0, 40.0), st.sampled_from([0.0, 1.0, 1.0 + 1e-12, 25.0]))
accels = st.one_of(st.floats(-10.0, 10.0), st.sampled_from([0.0, -0.0, -1.5, 3.5]))
curvatures = st.one_of(st.floats(-2.0, 2.0), st.sampled_from([0.0, -0.0, 1e-300, -1.0]))
T_NS = 10**12


@st.composite
def commands(draw: Any, wild: bool = False) -> Command:
    """Commands as the engine makes them (``wild``: any floats at all)."""
    a = draw(floats_any if wild else accels)
    v_basis = draw(floats_any if wild else speeds)
    # v_target on its profile's end, or off it (a pre-contract command), or anywhere.
    on_profile = max(0.0, v_basis + a * 0.1)
    v_target = draw(
        floats_any
        if wild
        else st.one_of(st.just(on_profile), speeds, st.just(on_profile * (1 + 1e-10)))
    )
    decided = draw(st.integers(T_NS - 10**9, T_NS + 10**9))
    return make_command(
        k=draw(floats_any if wild else curvatures), a=a, v_target=v_target, v_basis=v_basis,
        decided_ns=decided, valid_until_ns=decided + 100_000_000,
    )  # fmt: skip


@st.composite
def actuations(draw: Any, wild: bool = False) -> dict[str, Any]:
    sensed = draw(st.one_of(st.none(), floats_any if wild else speeds, st.sampled_from(EDGES)))
    return {
        "command": draw(commands(wild)),
        "now_ns": draw(st.integers(T_NS - 2 * 10**9, T_NS + 2 * 10**9)),
        "lead_ns": draw(st.sampled_from([0, 10_000_000, 5_000_000]) | st.integers(0, 10**9)),
        "period_s": draw(st.sampled_from([0.1, 0.05]) | st.floats(0.001, 1.0)),
        "v_sensed": sensed,
        "wp_speed": draw(st.sampled_from([5.0, 2.0, 30.0]) | st.floats(0.1, 100.0)),
        "v_sensed_at_ns": draw(st.none() | st.integers(T_NS - 2 * 10**9, T_NS + 2 * 10**9)),
    }


# -- actuation_target == the composition it replaced ---------------------------------------------
def check_actuation(case: dict[str, Any]) -> None:
    expected = reference_setpoint(**case)
    speed, rate = actuation_target(
        case["command"], case["now_ns"], case["lead_ns"], case["period_s"], case["v_sensed"],
        case["wp_speed"], case["v_sensed_at_ns"],
    )  # fmt: skip
    assert bits(speed, rate) == bits(expected.vx, expected.yaw_rate), case
    got = actuation_setpoint(**case)
    assert got[:2] == expected[:2] and bits(*got[2:]) == bits(*expected[2:])


@settings(max_examples=800, deadline=None)
@given(actuations())
def test_actuation_target_is_the_composition(case: dict[str, Any]) -> None:
    check_actuation(case)


@settings(max_examples=500, deadline=None)
@given(actuations(wild=True))
def test_actuation_target_is_the_composition_on_any_floats(case: dict[str, Any]) -> None:
    check_actuation(case)


def test_actuation_target_edges() -> None:
    # Before the decision, at the cap, braking to 0, a pre-contract command, -0.0 rates.
    for command in (
        make_command(k=0.3, a=-1.5, v_target=9.7, v_basis=9.85, decided_ns=T_NS),
        make_command(k=-0.0, a=0.0, v_target=0.0, v_basis=0.0, decided_ns=T_NS),
        make_command(k=0.1, a=1.0, v_target=3.0, v_basis=0.0, decided_ns=T_NS),  # old engine
        make_command(k=1e-300, a=3.5, v_target=30.0, v_basis=29.65, decided_ns=T_NS),
    ):
        for now in (T_NS - 10**8, T_NS, T_NS + 5 * 10**7, T_NS + 10**10):
            for sensed, at in ((None, None), (0.0, None), (-1.0, now), (4.0, now - 10**7)):
                check_actuation({
                    "command": command, "now_ns": now, "lead_ns": 10_000_000,
                    "period_s": 0.1, "v_sensed": sensed, "wp_speed": 5.0,
                    "v_sensed_at_ns": at,
                })  # fmt: skip


# -- the frame ---------------------------------------------------------------------------------
frame_fields = st.fixed_dictionaries(
    {
        "seq": st.integers(0, 255),
        "system": st.integers(0, 255),
        "component": st.integers(0, 255),
        "boot_ms": st.integers(0, 2**32 - 1),
        "vx": st.floats(-FLOAT32_MAX, FLOAT32_MAX, width=32) | st.sampled_from(EDGES[:5]),
        "vy": st.sampled_from([0.0, -0.0, 1.5]),
        "rate": st.floats(-FLOAT32_MAX, FLOAT32_MAX, width=32) | st.sampled_from(EDGES[:5]),
        "mask": st.sampled_from([MASK_COMMAND, 0, 0xFFFF]),
        "target": st.integers(0, 255),
        "target_component": st.integers(0, 255),
        "frame": st.sampled_from([MAV_FRAME_BODY_NED, 0, 1, 255]),
    }
)


@settings(max_examples=500, deadline=None)
@given(frame_fields, st.booleans())
def test_velocity_frame_is_encode_frame(f: dict[str, Any], signed: bool) -> None:
    payload = _SPTL.unpacker.pack(
        f["boot_ms"], 0.0, 0.0, 0.0, f["vx"], f["vy"], 0.0, 0.0, 0.0, 0.0, 0.0, f["rate"],
        f["mask"], f["target"], f["target_component"], f["frame"],
    )  # fmt: skip
    signers = [Signer(b"k" * 32, 3), Signer(b"k" * 32, 3)] if signed else [None, None]
    expected = encode_frame(_SPTL, f["seq"], f["system"], f["component"], payload, signers[0])
    got = encode_velocity_frame(
        f["seq"], f["system"], f["component"], f["boot_ms"], f["vx"], f["vy"], f["rate"],
        f["mask"], f["target"], f["target_component"], f["frame"], signers[1],
    )  # fmt: skip
    if signed:  # the signatures' timestamps are the wall clock's: compare all else
        assert signers[0] is not None and signers[1] is not None
        assert got[:-13] == expected[:-13]
        assert got[-13] == expected[-13]  # the link id
    else:
        assert got == expected
    parsed = mavlink2.MAVLink(None).parse_buffer(got)
    assert parsed and parsed[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED"


def test_signed_velocity_frame_is_encode_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mavlink_bridge, "signing_timestamp_now", lambda: 123_456_789)
    payload = _SPTL.unpacker.pack(7, 0, 0, 0, 1.5, 0, 0, 0, 0, 0, 0, -0.2, 1479, 1, 1, 8)
    expected = encode_frame(_SPTL, 9, 240, 191, payload, Signer(b"s" * 32, 4))
    got = encode_velocity_frame(9, 240, 191, 7, 1.5, 0.0, -0.2, 1479, 1, 1, 8, Signer(b"s" * 32, 4))
    assert got == expected


@settings(max_examples=500, deadline=None)
@given(st.binary(min_size=1, max_size=300), st.integers(0, 255))
def test_crc_is_x25crc(data: bytes, extra: int) -> None:
    crc = mavlink2.x25crc(data[1:])
    crc.accumulate(bytes((extra,)))  # pymavlink's frame CRC: header and payload, then extra
    assert frame_crc(data, extra) == crc.crc
    assert frame_crc(data, extra) == mavlink2._x25crc_slow(data[1:] + bytes((extra,))).crc


# -- the bridge sends what the replaced code sent ------------------------------------------------
class KeepLink:
    fd = None

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


class Clock:
    def __init__(self) -> None:
        self.now = T_NS

    def mono(self) -> int:
        return self.now


def bridge_on_fakes() -> tuple[MavlinkBridge, KeepLink, Clock]:
    cfg = MavlinkConfig(
        controller="udpin:127.0.0.1:0", vehicle="udpout:127.0.0.1:9", vehicle_system_id=1
    )
    engine = EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=cfg.wp_speed)
    bridge = MavlinkBridge(cfg, engine)
    clock = Clock()
    bridge._mono = clock.mono
    bridge._started_ns = T_NS - 10**9
    link = KeepLink()
    bridge._vehicle = link
    bridge._gateway_mav = mavlink2.MAVLink(_Writer(link), srcSystem=240, srcComponent=191)
    bridge._port = FakePort()
    return bridge, link, clock


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(commands(), st.integers(0, 2 * 10**8), st.none() | speeds | floats_any,
                  st.booleans()),
        min_size=1, max_size=6,
    )
)  # fmt: skip
def test_bridge_frames_are_the_reference(steps: list[tuple[Command, int, Any, bool]]) -> None:
    """send_command and the re-send at a state (_actuate) write the frames the replaced
    code wrote: the stop once expired, the float32 guard, the sequence and boot time."""
    bridge, link, clock = bridge_on_fakes()
    cfg = bridge.config
    for command, advance, sensed, resend in steps:
        bridge._v_sensed, bridge._v_sensed_ns = sensed, clock.now - 3_000_000
        seq = bridge._gateway_mav.seq
        if resend and bridge._in_force is not None:
            clock.now += advance
            bridge._actuate()
            command = bridge._in_force
        else:
            clock.now = command.decided_ns + advance
            bridge.send_command(command)
        if clock.now >= command.valid_until_ns:
            sp = STOP_SETPOINT
        else:
            sp = reference_setpoint(
                command, clock.now, lead_ns=bridge._lead_ns, period_s=PARAMS.T,
                v_sensed=sensed, wp_speed=cfg.wp_speed, v_sensed_at_ns=bridge._v_sensed_ns,
            )  # fmt: skip
        boot_ms = ((clock.now - bridge._started_ns) // 1_000_000) % 2**32
        expected = reference_frame(sp, seq, 240, 191, boot_ms, 1, cfg.vehicle_component_id, None)
        assert link.frames[-1] == expected
    assert len(link.frames) == len(steps)


# -- the receive loop reads what select says has data ---------------------------------------
class CountingReads:
    """Wraps a link's ``recv``: how many reads returned data and how many nothing."""

    def __init__(self, link: Any) -> None:
        self.recv = link.recv
        self.full = 0
        self.empty = 0
        self.lock = threading.Lock()
        link.recv = self

    def __call__(self, n: int | None = None) -> Any:
        data = self.recv() if n is None else self.recv(n)
        with self.lock:
            if data:
                self.full += 1
            else:
                self.empty += 1
        return data


@pytest.mark.network
def test_receive_loop_reads_only_links_with_data() -> None:
    """Over UDP on 127.0.0.1: the vehicle link is read only when a datagram waits (no
    read finds it empty), the controller link once more per burst; every frame on
    either link is still handled, a controller flood included."""
    vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle_sock.bind(("127.0.0.1", 0))
    vehicle_sock.settimeout(3.0)
    cfg = MavlinkConfig(
        controller="udpin:127.0.0.1:0",
        vehicle=f"udpout:127.0.0.1:{vehicle_sock.getsockname()[1]}",
        vehicle_system_id=1,
        autopilot="generic",
    )
    bridge = MavlinkBridge(
        cfg, EngineConfig(vehicle="r1", params=PARAMS, speed_cap_mps=cfg.wp_speed)
    )
    controller = None
    try:
        bridge.start(FakePort())
        vehicle_reads = CountingReads(bridge._vehicle)
        controller_reads = CountingReads(bridge._controller)
        _, bridge_addr = vehicle_sock.recvfrom(4096)  # its HEARTBEAT: where it listens
        vehicle_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        port = bridge.controller_port
        assert port is not None
        controller = open_link(f"udpout:127.0.0.1:{port}", source_system=245)
        heartbeat = mavlink2.MAVLink_heartbeat_message(10, 3, 129, 15, 4, 3)
        for round_ in range(20):
            vehicle_sock.sendto(bytes(heartbeat.pack(vehicle_mav)), bridge_addr)
            for _ in range(10 if round_ % 5 else 200):  # now and then a flood
                controller.mav.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            time.sleep(0.002)
        counts = bridge._controller_counters.values
        assert wait_for(lambda: bridge._vehicle_counters.values["relayed"] >= 20, 10.0)
        ok = wait_for(lambda: counts["relayed"] == 16 * 10 + 4 * 200, 10.0)
        assert ok, (dict(counts), controller_reads.full, controller_reads.empty)
        assert vehicle_reads.full >= 20
        assert vehicle_reads.empty == 0
        # The controller link: reads that found nothing end bursts (at most one each,
        # and a state's burst: none here, the generic vehicle sends no state).
        assert controller_reads.empty <= controller_reads.full + 1
    finally:
        bridge.close()
        if controller is not None:
            controller.close()
        vehicle_sock.close()
