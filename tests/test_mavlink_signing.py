"""MAVLink 2 signing on the bridge's links, over real pymavlink UDP links on 127.0.0.1:
key files, signed / unsigned / wrongly signed / replayed frames, the id allowlists, the
counters, and that what the gateway writes on a signing link is signed."""

from __future__ import annotations

import hashlib
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import (
    MavlinkBridge,
    MavlinkError,
    Signer,
    encode_frame,
    load_signing_key,
    reframe,
    signing_timestamp_now,
)
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.mavlink import MavlinkConfig
from roverguard.sim.mavlink_vehicle import MavlinkVehicle
from test_mavlink_bridge import (
    CLIENT_SYSID,
    PARAMS,
    Client,
    FakePort,
    command,
    mavlink_threads,
    running_vehicle,
    velocity,
    wait_for,
)

pytestmark = pytest.mark.network

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))


def key_file(tmp_path: Path, name: str, data: bytes, mode: int = 0o600) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    path.chmod(mode)
    return path


class SignedClient(Client):
    """A test offboard program whose link signs with ``key`` (None: unsigned)."""

    def __init__(
        self, port: int, key: bytes | None, sysid: int = CLIENT_SYSID, link_id: int = 3
    ) -> None:
        super().__init__(port, sysid)
        if key is not None:
            # Accept only frames signed with our key: what the gateway relays must be.
            self.link.setup_signing(key, sign_outgoing=True, link_id=link_id)

    def frame(self, msg: Any) -> bytes:
        """``msg`` packed (and signed) as the link would send it, without sending."""
        with self.lock:
            buf = bytes(msg.pack(self.link.mav))
            self.link.mav.seq = (self.link.mav.seq + 1) % 256
            return buf

    def write(self, buf: bytes) -> None:
        with self.lock:
            self.link.write(buf)


@pytest.fixture
def signed_vehicle() -> Iterator[MavlinkVehicle]:
    with running_vehicle(signing_key=OTHER_KEY) as sim:
        yield sim


@pytest.fixture
def vehicle() -> Iterator[MavlinkVehicle]:
    with running_vehicle() as sim:
        yield sim


def bridge_config(tmp_path: Path, vehicle_port: int | None, **extra: Any) -> MavlinkConfig:
    return MavlinkConfig(
        controller="udpin:127.0.0.1:0",
        vehicle=f"udpout:127.0.0.1:{vehicle_port}",
        controller_signing_key_file=str(key_file(tmp_path, "controller.key", KEY)),
        vehicle_system_id=1,
        **extra,
    )


# -- key files ---------------------------------------------------------------------------
def test_key_files_raw_hex_and_refusals(tmp_path: Path) -> None:
    assert load_signing_key(key_file(tmp_path, "raw.key", KEY)) == KEY
    assert load_signing_key(key_file(tmp_path, "hex.key", KEY.hex().encode() + b"\n")) == KEY
    upper = key_file(tmp_path, "upper.key", b"  " + KEY.hex().upper().encode() + b"\r\n")
    assert load_signing_key(upper) == KEY
    for mode in (0o644, 0o640, 0o604, 0o620):  # as ssh: no access for group or others
        with pytest.raises(MavlinkError, match="too open"):
            load_signing_key(key_file(tmp_path, f"open{mode:o}.key", KEY, mode))
    with pytest.raises(MavlinkError, match=r"32-byte key.*got 31 bytes"):
        load_signing_key(key_file(tmp_path, "short.key", KEY[:31]))
    with pytest.raises(MavlinkError, match="32-byte key"):
        load_signing_key(key_file(tmp_path, "nothex.key", b"zz" * 32))
    with pytest.raises(MavlinkError, match="all-zero"):
        load_signing_key(key_file(tmp_path, "zero.key", bytes(32)))
    with pytest.raises(MavlinkError, match="cannot read"):
        load_signing_key(tmp_path / "missing.key")
    with pytest.raises(MavlinkError, match="not a regular file"):
        load_signing_key(tmp_path)


def test_config_names_key_files_and_bridge_reads_them(tmp_path: Path) -> None:
    key_file(tmp_path, "c.key", KEY)
    config = MavlinkConfig(
        controller="udpin:127.0.0.1:0",
        vehicle="udpout:127.0.0.1:9",
        controller_signing_key_file="c.key",  # relative: to the config file's folder
        controller_component_ids=[190],
    )
    engine = EngineConfig(vehicle="r1", params=PARAMS)
    MavlinkBridge(config, engine, base_dir=tmp_path)  # reads the key; opens nothing
    with pytest.raises(MavlinkError, match="controller_signing_key_file"):
        MavlinkBridge(config, engine, base_dir=tmp_path / "elsewhere")
    key_file(tmp_path, "v.key", KEY, 0o644)
    world_readable = MavlinkConfig(
        controller="udpin:127.0.0.1:0",
        vehicle="udpout:127.0.0.1:9",
        vehicle_signing_key_file=str(tmp_path / "v.key"),
    )
    with pytest.raises(MavlinkError, match=r"vehicle_signing_key_file.*too open"):
        MavlinkBridge(world_readable, engine)
    with pytest.raises(ValueError, match="path of a key file"):
        MavlinkConfig(controller="udpin:1.2.3.4:1", vehicle="/dev/x", vehicle_signing_key_file="")


def test_reframe_keeps_header_and_payload() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=9)
    msg = mavlink2.MAVLink_heartbeat_message(10, 12, 1, 6 << 16, 4, 3)
    plain = bytes(msg.pack(mav))
    assert reframe(plain, None) == plain
    signer = Signer(KEY, 5)
    signed = reframe(plain, signer)
    receiver = mavlink2.MAVLink(None)
    receiver.signing.secret_key = KEY
    decoded = receiver.decode(bytearray(signed))
    assert decoded.get_signed() and decoded.get_srcSystem() == 7 and decoded.get_srcComponent() == 9
    assert decoded.custom_mode == 6 << 16 and signed[-13] == 5
    assert reframe(signed, None) == plain  # a signature from another link is stripped
    v1 = mavlink2.MAVLink(None, srcSystem=7, srcComponent=9)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    as_v1 = bytes(msg.pack(v1, force_mavlink1=True))
    assert as_v1[0] == 0xFE and reframe(as_v1, None) == as_v1
    upgraded = receiver.decode(bytearray(reframe(as_v1, signer)))
    assert upgraded.get_signed() and upgraded.custom_mode == 6 << 16
    assert signer.signed == 2


def test_encode_frame_is_pymavlinks_frame() -> None:
    """The bridge's own command frames are byte for byte what pymavlink packs (trailing
    zeros trimmed, CRC extra), and decode signed with the link's key."""
    sptl = mavlink2.MAVLink_set_position_target_local_ned_message
    for values in [
        (123, 1, 1, 8, 1511, 0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.25),
        (0, 0, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # all zero
        (2**32 - 1, 255, 255, 1, 3559, 0.0, 0.0, 0.0, -2.0, 3.0, 0.0, 0, 0, 0, 0, 1e-9),
    ]:
        mav = mavlink2.MAVLink(None, srcSystem=200, srcComponent=191)
        mav.seq = 77
        msg = sptl(*values)
        expected = bytes(msg.pack(mav))
        boot, target, comp, frame, mask, *floats = values
        payload = sptl.unpacker.pack(boot, *floats, mask, target, comp, frame)
        assert encode_frame(sptl, 77, 200, 191, payload, None) == expected
        signer = Signer(KEY, 3)
        receiver = mavlink2.MAVLink(None)
        receiver.signing.secret_key = KEY
        decoded = receiver.decode(bytearray(encode_frame(sptl, 78, 200, 191, payload, signer)))
        assert decoded.get_signed() and decoded.get_seq() == 78
        assert decoded.yaw_rate == pytest.approx(floats[-1]) and decoded.type_mask == mask


# -- the controller link -----------------------------------------------------------------
def test_signed_accepted_unsigned_wrong_key_replay_rejected(
    tmp_path: Path, signed_vehicle: MavlinkVehicle
) -> None:
    assert signed_vehicle.port is not None
    port = FakePort()
    config = bridge_config(
        tmp_path,
        signed_vehicle.port,
        vehicle_signing_key_file=str(key_file(tmp_path, "vehicle.key", OTHER_KEY)),
        controller_system_ids=[CLIENT_SYSID, 77],
        controller_component_ids=[190],
    )
    bridge = MavlinkBridge(config, EngineConfig(vehicle="r1", params=PARAMS))
    bridge.start(port)
    assert bridge.controller_port is not None
    good = SignedClient(bridge.controller_port, KEY)
    unsigned = SignedClient(bridge.controller_port, None)
    wrong = SignedClient(bridge.controller_port, OTHER_KEY, link_id=3)
    try:
        good.heartbeat()
        # Vehicle -> controller: re-signed with the controller key (the client rejects
        # anything else), and the vehicle's frames were verified with the vehicle key.
        assert wait_for(lambda: any(m.get_signed() for m in good.messages("HEARTBEAT")))
        assert all(m.get_signed() for m in good.messages("ATTITUDE"))
        assert wait_for(lambda: len(port.states) >= 3)

        # A signed setpoint is mapped and handed to the gateway.
        good.send(velocity(1.0))
        assert wait_for(lambda: len(port.setpoints) == 1)

        # Unsigned and wrongly signed setpoints: rejected, counted, reported as malformed.
        unsigned.send(velocity(1.0))
        wrong.send(velocity(1.0))
        assert wait_for(lambda: len(port.malformed) == 2)
        assert port.malformed[0].startswith("unsigned frame")
        assert port.malformed[1].startswith("bad signature")
        # ... other unauthenticated frames are rejected inputs, not decisions.
        unsigned.heartbeat()
        assert wait_for(lambda: any("unsigned" in r for r in port.rejected))

        # Replay: a captured signed frame, sent twice; the second is refused.
        frame = good.frame(velocity(1.2))
        good.write(frame)
        assert wait_for(lambda: len(port.setpoints) == 2)
        good.write(frame)
        assert wait_for(lambda: len(port.malformed) == 3)
        assert port.malformed[2].startswith("replayed frame")
        # ... and an older one (the first setpoint's timestamp) too.
        good.write(reframe_with_timestamp(frame, KEY, 1))
        assert wait_for(lambda: len(port.malformed) == 4)

        # A forged frame with a far-future timestamp does not lock the real sender out
        # (the signature is checked before the stream's timestamp moves).
        good.write(forge(frame, OTHER_KEY, 2**47))
        assert wait_for(lambda: len(port.malformed) == 5)
        good.send(velocity(1.1))
        assert wait_for(lambda: len(port.setpoints) == 3)

        # Allowlists, on signed frames: system 78 and component 191 are not ours.
        intruder = SignedClient(bridge.controller_port, KEY, sysid=78)
        try:
            intruder.send(velocity(1.0))
            assert wait_for(lambda: any("system id 78" in r for r in port.rejected))
        finally:
            intruder.close()
        other_comp = mavlink2.MAVLink(None, srcSystem=77, srcComponent=191)
        other_comp.signing.secret_key = KEY
        other_comp.signing.sign_outgoing = True
        other_comp.signing.link_id = 9
        other_comp.signing.timestamp = signing_timestamp_now()
        good.write(bytes(velocity(1.0).pack(other_comp)))
        assert wait_for(lambda: any("component id 191" in r for r in port.rejected))
        time.sleep(0.1)

        status = bridge.status()
        c = status.controller
        assert (c.unsigned, c.bad_signature, c.replayed) == (2, 2, 2), c
        assert c.mapped == 3 and c.rejected == 5 and c.filtered >= 3
        assert len(port.setpoints) == 3 and len(port.malformed) == 5
        assert status.vehicle.unsigned == 0 and status.vehicle.bad_signature == 0

        # Gateway -> vehicle: signed with the vehicle key; the vehicle refused nothing.
        bridge.send_command(command(k=0.0, a=0.0, v_target=0.5))
        assert wait_for(lambda: len(signed_vehicle.setpoints()) == 1)
        assert signed_vehicle.setpoints()[0].signed
        assert signed_vehicle.signing_rejects == 0
    finally:
        for client in (good, unsigned, wrong):
            client.close()
        bridge.close()
    assert not mavlink_threads()


def reframe_with_timestamp(frame: bytes, key: bytes, timestamp: int) -> bytes:
    """``frame`` re-signed (correctly, with ``key``) at an old ``timestamp``."""
    body = frame[:-13]
    block = struct.pack("<BQ", frame[-13], timestamp)[:7]
    return body + block + hashlib.sha256(key + body + block).digest()[:6]


def forge(frame: bytes, wrong_key: bytes, timestamp: int) -> bytes:
    """``frame`` with a far-future timestamp, signed with a key the gateway does not hold."""
    return reframe_with_timestamp(frame, wrong_key, timestamp)


def test_unsigned_vehicle_is_refused(tmp_path: Path, vehicle: MavlinkVehicle) -> None:
    """A vehicle link with a key accepts no unsigned frame: no state, nothing relayed."""
    assert vehicle.port is not None
    port = FakePort()
    config = MavlinkConfig(
        controller="udpin:127.0.0.1:0",
        vehicle=f"udpout:127.0.0.1:{vehicle.port}",
        vehicle_signing_key_file=str(key_file(tmp_path, "vehicle.key", OTHER_KEY)),
    )
    bridge = MavlinkBridge(config, EngineConfig(vehicle="r1", params=PARAMS))
    bridge.start(port)
    assert bridge.controller_port is not None
    client = Client(bridge.controller_port)
    try:
        client.heartbeat()
        assert wait_for(lambda: bridge.status().vehicle.unsigned >= 10)
        status = bridge.status()
        assert status.vehicle.relayed == 0 and status.vehicle.states == 0
        assert bridge.vehicle_system_id is None and port.states == []
        assert any("unsigned frame" in r for r in port.rejected)
        assert client.messages("HEARTBEAT") == []
        # The vehicle (no key) reads the gateway's signed frames; it ignores signatures.
        assert wait_for(lambda: "HEARTBEAT" in vehicle.received_types)
        bridge.send_command(command(k=0.0, a=0.0, v_target=0.5))
        assert vehicle.setpoints() == []  # the vehicle's system id was never learned
        assert bridge.status().vehicle.unsent == 1
    finally:
        client.close()
        bridge.close()
    assert not mavlink_threads()
