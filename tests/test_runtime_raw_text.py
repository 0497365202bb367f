"""``raw_text`` (the raw input a log record keeps) gives what it gave before its
shortcut: UTF-8 text as is, anything else ``base64:...``, for every first byte."""

from __future__ import annotations

import base64

import hypothesis.strategies as st
from hypothesis import given, settings
from roverguard.gateway.runtime import raw_text


def reference_raw_text(raw: bytes | None) -> str | None:
    """``raw_text`` before the shortcut: try UTF-8, else base64."""
    if raw is None:
        return None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return "base64:" + base64.b64encode(raw).decode("ascii")


def test_every_first_byte() -> None:
    tails = [b"", b"a", b"\x80", b"\xbf\xbf", b"\x80\x80\x80", b"\xa9 ok", b"\xfd\x00"]
    for first in range(256):
        for tail in tails:
            raw = bytes((first,)) + tail
            assert raw_text(raw) == reference_raw_text(raw), raw


def test_none_and_empty() -> None:
    assert raw_text(None) is None
    assert raw_text(b"") == ""


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=80) | st.text(max_size=40).map(lambda t: t.encode("utf-8")))
def test_any_bytes(raw: bytes) -> None:
    assert raw_text(raw) == reference_raw_text(raw)
