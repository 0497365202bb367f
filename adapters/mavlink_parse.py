"""pymavlink's parser, with a shortcut for the datagram every setpoint arrives in.

``parse_datagram(mav, data)`` returns what ``mav.parse_buffer(data)`` returns and leaves
``mav`` as it would: the message objects (fields, ``_msgbuf``, ``_payload``, ``_crc``,
``_header``, ``_signed``) and the parser's state and counters. For the common datagram --
one whole unsigned MAVLink 2 frame with a valid CRC, of a message without arrays or
strings, nothing pending in the parser, no signing, no callback -- it decodes the frame
directly: one header read, fastcrc, one unpack. That is what ``parse_buffer`` does for
such a frame, without its two ``parse_char`` rounds, its per-call helper lookups and the
generic field handling for arrays and strings; on this busy host it was a quarter of
the gateway's Python time per setpoint (py-spy, ``bench.gateway --transport mavlink``).
Anything else -- a bad CRC, a partial or concatenated frame, MAVLink 1, a signed frame,
an unknown id -- goes to ``parse_buffer`` untouched, which then says what is wrong
exactly as before (``BAD_DATA`` and its counters). tests/test_mavlink_parse.py checks
the two give equal messages and equal parser state on random and corrupted streams.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["frame_crc", "parse_datagram"]

_MARKER_V2 = mavlink2.PROTOCOL_MARKER_V2
_HEADER_LEN = mavlink2.HEADER_LEN_V2  # 10
_FRAME_OVERHEAD = _HEADER_LEN + 2  # header and checksum, unsigned
_PAYLOAD_AT = 6  # pymavlink's ``_payload`` starts at byte 6 (sic) of the frame
_CRC_INIT = 0xFFFF  # x25crc's initial value
_MCRF4XX: Callable[[bytes, int], int] | None = mavlink2.mcrf4xx
"""fastcrc's CRC-16/MCRF4XX, which pymavlink's ``x25crc`` calls (None without fastcrc:
then no shortcut)."""
_CRC_EXTRA_BYTES = tuple(bytes((extra,)) for extra in range(256))
_NOT_PLAIN = object()


def frame_crc(header_and_payload: bytes, crc_extra: int) -> int:
    """The MAVLink checksum of a frame up to its checksum (the start byte is not
    covered), with the message's CRC extra byte: pymavlink's ``x25crc`` in one call --
    fastcrc's function itself, as ``x25crc`` calls it from its initial value, without
    the object and type checks around it (tests/test_mavlink_fast_path.py: equal to
    ``x25crc``); ``x25crc`` where fastcrc is missing."""
    data = header_and_payload[1:] + _CRC_EXTRA_BYTES[crc_extra]
    if _MCRF4XX is not None:
        return _MCRF4XX(data, _CRC_INIT)
    return int(mavlink2.x25crc(data).crc)


_Plain = tuple[Any, struct.Struct, tuple[int, ...], int, int]
_plain_types: dict[int, _Plain | object] = {}


def _plain(msgid: int) -> _Plain | None:
    """(class, unpacker, field order, payload size, CRC extra) of a message id whose
    payload decodes without pymavlink's array and string handling (no array field, no
    char field); None for any other (or an unknown id)."""
    found = _plain_types.get(msgid)
    if found is None:
        msgtype = mavlink2.mavlink_map.get(msgid)
        found = _NOT_PLAIN
        if msgtype is not None:
            lengths = list(msgtype.lengths)
            text = any(code in msgtype.unpacker.format for code in "csp")
            if sum(lengths) == len(lengths) and not text:
                found = (
                    msgtype,
                    msgtype.unpacker,
                    tuple(msgtype.orders),
                    msgtype.unpacker.size,
                    msgtype.crc_extra,
                )
        _plain_types[msgid] = found
    return None if found is _NOT_PLAIN else found  # type: ignore[return-value]


def parse_datagram(mav: Any, data: bytes) -> list[Any] | None:
    """``mav.parse_buffer(data)``, the same result and the same effect on ``mav``
    (a ``pymavlink`` ardupilotmega ``MAVLink``), faster for one plain frame."""
    size = len(data)
    if (
        size < _FRAME_OVERHEAD
        or data[0] != _MARKER_V2
        or data[2] != 0  # incompat flags: signed (or unknown flags) go the long way
        or data[1] + _FRAME_OVERHEAD != size  # exactly one whole frame
        or type(mav) is not mavlink2.MAVLink
        or mav.buf_index != len(mav.buf)  # bytes of an earlier read pending
        or mav.signing.secret_key is not None
        or mav.callback is not None
        or mavlink2.MAVLINK_IGNORE_CRC
        or _MCRF4XX is None
    ):
        return mav.parse_buffer(data)  # type: ignore[no-any-return]
    msgid = data[7] | (data[8] << 8) | (data[9] << 16)
    plain = _plain(msgid)
    if plain is None:
        return mav.parse_buffer(data)  # type: ignore[no-any-return]
    msgtype, unpacker, order, payload_size, crc_extra = plain
    end = size - 2
    crc = data[end] | (data[end + 1] << 8)
    if crc != frame_crc(data[:end], crc_extra):
        return mav.parse_buffer(data)  # type: ignore[no-any-return]  # BAD_DATA, counted
    payload = data[_HEADER_LEN:end]
    if len(payload) < payload_size:  # MAVLink 2 trims trailing zeros: put them back
        payload += bytes(payload_size - len(payload))
    values = unpacker.unpack(payload[:payload_size])
    try:
        msg = msgtype(*[values[i] for i in order])
    except Exception:  # pymavlink makes this a BAD_DATA: let it
        return mav.parse_buffer(data)  # type: ignore[no-any-return]
    msgbuf = bytearray(data)
    msg._signed = False
    msg._msgbuf = msgbuf
    msg._payload = msgbuf[_PAYLOAD_AT:end]
    msg._crc = crc
    msg._header = mavlink2.MAVLink_header(
        msgid, 0, data[3], data[1], data[4], data[5], data[6]
    )  # id, incompat and compat flags, length, seq, system, component
    # The parser as parse_buffer leaves it: buffer emptied (a new one), the next frame's
    # minimum length expected, the counters moved.
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = _FRAME_OVERHEAD
    mav.have_prefix_error = False
    mav.total_bytes_received += size
    mav.total_packets_received += 1
    return [msg]
