"""``parse_datagram`` is pymavlink's ``parse_buffer``: on random streams of datagrams --
whole frames of many message types, MAVLink 1 and 2, signed, trimmed, corrupted,
truncated, split, concatenated, garbage -- two twin parsers, one fed through
``parse_datagram`` and one through ``parse_buffer``, return equal messages (every
attribute, header and raw buffers included) and end in equal states (buffer, expected
length, counters), datagram after datagram."""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import hypothesis.strategies as st
from hypothesis import given, settings
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_parse import _plain, parse_datagram

KEY = b"k" * 32
MESSAGES = [
    mavlink2.MAVLink_set_position_target_local_ned_message(
        12345, 1, 1, 8, 1479, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, -0.1
    ),
    mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    ),  # trimmed to one byte
    mavlink2.MAVLink_set_position_target_local_ned_message(
        1, 1, 1, 1, 3580, float("nan"), -0.0, 1e30, 0, 0, 0, 0, 0, 0, 0, float("inf")
    ),
    mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
    mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
    mavlink2.MAVLink_local_position_ned_message(123, 1.0, 2.0, 0, 0.1, 2.0, 0),
    mavlink2.MAVLink_attitude_message(123, 0, 0, 1.5, 0, 0, 0),
    mavlink2.MAVLink_timesync_message(10**15, 42),
    mavlink2.MAVLink_set_mode_message(1, 1, 15),
    # arrays and strings: the long way
    mavlink2.MAVLink_set_attitude_target_message(1, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0.1, 0.5),
    mavlink2.MAVLink_param_value_message(b"WP_SPEED", 2.0, 9, 6, 1),
    mavlink2.MAVLink_statustext_message(5, b"roverguard: hello"),
    mavlink2.MAVLink_param_set_message(1, 1, b"WP_SPEED", 9.0, 9),
]


def frame(msg: Any, seq: int, system: int, component: int, how: str) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    if how == "signed":
        mav.signing.secret_key = KEY
        mav.signing.link_id = 2
        mav.signing.timestamp = 1000 + seq
        mav.signing.sign_outgoing = True
    return bytes(msg.pack(mav, force_mavlink1=how == "v1"))


@st.composite
def datagrams(draw: Any) -> bytes:
    msg = draw(st.sampled_from(MESSAGES))
    how = draw(st.sampled_from(["v2", "v2", "v2", "v1", "signed"]))
    data = frame(msg, draw(st.integers(0, 255)), draw(st.integers(1, 255)),
                 draw(st.integers(0, 255)), how)  # fmt: skip
    damage = draw(st.sampled_from(["none"] * 6 + ["flip", "cut", "split", "join", "junk"]))
    if damage == "flip":
        at = draw(st.integers(0, len(data) - 1))
        data = data[:at] + bytes((data[at] ^ draw(st.integers(1, 255)),)) + data[at + 1 :]
    elif damage in ("cut", "split"):  # split: the next datagram may hold the rest
        data = data[: draw(st.integers(1, len(data) - 1))]
    elif damage == "join":
        data += frame(draw(st.sampled_from(MESSAGES)), 7, 1, 1, "v2")
    elif damage == "junk":
        data = draw(st.binary(min_size=1, max_size=30)) + data
    return data


def snapshot(msg: Any) -> dict[str, str]:
    """Every attribute of a parsed message (the header's too), as reprs (NaN, -0.0)."""
    out = {k: repr(v) for k, v in vars(msg).items() if k != "_header"}
    out.update({f"header.{k}": repr(v) for k, v in vars(msg._header).items()})
    out["type"] = repr(type(msg))
    return out


def state(mav: Any) -> dict[str, Any]:
    keys = ("buf", "buf_index", "expected_length", "have_prefix_error", "total_bytes_received",
            "total_packets_received", "total_receive_errors")  # fmt: skip
    out = {k: getattr(mav, k) for k in keys}
    out["signing"] = repr(sorted(vars(mav.signing).items(), key=lambda kv: kv[0]))
    return out


def allow_unsigned(_mav: Any, _msg_id: int) -> bool:
    return True


def parser(signing: bool) -> Any:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    if signing:
        mav.signing.secret_key = KEY
        mav.signing.allow_unsigned_callback = allow_unsigned
    return mav


def outcome(call: Any) -> tuple[str, Any]:
    try:
        return "ok", call()
    except Exception as error:  # pymavlink raises MAVError without robust parsing
        return "raised", repr(error)


@settings(max_examples=600, deadline=None)
@given(st.lists(datagrams(), min_size=1, max_size=8), st.booleans(), st.booleans())
def test_parse_datagram_is_parse_buffer(stream: list[bytes], signing: bool, robust: bool) -> None:
    fast, reference = parser(signing), parser(signing)
    fast.robust_parsing = reference.robust_parsing = robust
    for data in stream:
        got = outcome(lambda d=data: parse_datagram(fast, d))
        expected = outcome(lambda d=data: reference.parse_buffer(d))
        assert got[0] == expected[0], (data, got, expected)
        if got[0] == "raised":
            assert got[1] == expected[1]
        elif expected[1] is None:
            assert got[1] is None
        else:
            assert [snapshot(m) for m in got[1]] == [snapshot(m) for m in expected[1]], data
        assert state(fast) == state(reference), data


def test_the_shortcut_is_taken_for_a_setpoint() -> None:
    """A setpoint frame decodes on the short path (a parser whose parse_buffer fails
    still parses it); a message with arrays or strings, an unknown id or a subclass
    of the parser does not qualify."""
    data = frame(MESSAGES[0], 3, 245, 190, "v2")

    def long_way(s: Any) -> Any:
        raise AssertionError("the long way")

    mav = mavlink2.MAVLink(None)
    mav.parse_buffer = long_way
    (msg,) = parse_datagram(mav, data) or []
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.vx == 2.0
    assert msg.get_srcSystem() == 245 and msg.get_seq() == 3
    assert _plain(mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED) is not None
    assert _plain(mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET) is None  # q[4]
    assert _plain(mavlink2.MAVLINK_MSG_ID_PARAM_VALUE) is None  # param_id char[16]
    assert _plain(999_999) is None

    class Subclass(mavlink2.MAVLink):
        def parse_buffer(self, s: Any) -> Any:
            return long_way(s)

    try:
        parse_datagram(Subclass(None), data)
    except AssertionError as error:
        assert "long way" in str(error)
    else:
        raise AssertionError("a MAVLink subclass took the shortcut")
