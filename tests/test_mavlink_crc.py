"""The MAVLink CRC the bridge relies on (every frame in is checked with it, every frame
out carries it) is pymavlink's accelerated one (``fastcrc``, a dependency: the pure-Python
CRC was a tenth of the setpoint path), and it agrees with pymavlink's pure-Python
reference (CRC-16/MCRF4XX) on any bytes."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import hypothesis.strategies as st
from hypothesis import given, settings
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import encode_frame


def test_pymavlink_uses_the_accelerated_crc() -> None:
    assert mavlink2.mcrf4xx is not None, "fastcrc is not installed (see pyproject.toml)"
    assert mavlink2.x25crc is mavlink2._x25crc_fast


@settings(max_examples=500, deadline=None)
@given(first=st.binary(max_size=300), second=st.binary(max_size=20))
def test_accelerated_crc_matches_the_reference(first: bytes, second: bytes) -> None:
    fast, slow = mavlink2._x25crc_fast(first), mavlink2._x25crc_slow(first)
    assert fast.crc == slow.crc
    fast.accumulate(second)  # pymavlink adds the CRC extra byte this way
    slow.accumulate(second)
    assert fast.crc == slow.crc


def test_known_check_value() -> None:
    # CRC-16/MCRF4XX of "123456789" is 0x6F91 (the catalogued check value).
    assert mavlink2.x25crc(b"123456789").crc == 0x6F91


def test_a_frame_the_bridge_encodes_parses_with_a_valid_crc() -> None:
    msg = mavlink2.MAVLink_heartbeat_message(10, 3, 129, 15, 4, 3)
    payload = msg.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1))[10:-2]
    frame = encode_frame(mavlink2.MAVLink_heartbeat_message, 7, 1, 1, payload, None)
    parser = mavlink2.MAVLink(None)
    parsed = parser.parse_buffer(frame)
    assert parsed is not None and len(parsed) == 1
    assert parsed[0].get_type() == "HEARTBEAT" and parsed[0].custom_mode == 15
    corrupt = frame[:-1] + bytes([frame[-1] ^ 0xFF])
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    bad = parser.parse_buffer(corrupt) or []
    assert all(m.get_type() == "BAD_DATA" for m in bad)
