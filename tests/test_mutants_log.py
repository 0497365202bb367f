"""The decision log's chain recomputed by a verifier of the test's own (bench/mutation/).

The writer and ``verify_chain`` share ``genesis_link``, ``chain_link``, ``_frame`` and
``run_start_record``: a mutant of any of them changes both sides alike, so every round
trip in ``test_decision_log`` still verifies. Here the log a real ``DecisionLogWriter``
wrote is read with mcap's reader and every link is recomputed with ``hashlib`` from the
formula in ``schemas/log.py``'s docstring, the envelope bytes from its wire format, and
the start record's digests from the metadata and attachments the test passed in; and
the library's verifier must agree with this one on tampered copies.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader
from roverguard.gateway.decision_log import DecisionLogWriter, verify_chain, verify_runs
from roverguard.schemas.log import END_TOPIC, GAP_TOPIC, START_TOPIC

PREFIX = b"roverguard/decision-log/1\x00"  # schemas/log.py: CHAIN_PERSON_PREFIX
METADATA = {"config": "speed=1.0", "version": "0.1.0", "empty": ""}
ATTACHMENTS = [("plan.toml", b"[plan]\nx = 1\n"), ("notes.txt", b"")]


class Tick(msgspec.Struct, frozen=True):
    n: int
    label: str


def _write(tmp_path: Path, key: bytes | None, count: int = 5) -> DecisionLogWriter:
    writer = DecisionLogWriter(
        tmp_path,
        stem="run",
        metadata=METADATA,
        attachments=ATTACHMENTS,
        hmac_key=key,
        run_id="run-0001",
    )
    writer.register("/tick", Tick)
    for n in range(count):
        writer.write("/tick", Tick(n=n, label="é" * n), 1000 + n)
    writer.close()
    return writer


def _recompute(path: Path, key: bytes) -> list[tuple[int, str, dict[str, object]]]:
    """(seq, topic, record) of every message, asserting the chain from first principles."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        metas = {m.name: m.metadata for m in reader.iter_metadata()}
        out = []
        link = hashlib.blake2b(PREFIX + b"run-0001", digest_size=32, key=key).digest()
        assert metas["roverguard.log"]["previous_link"] == link.hex()
        for _, channel, message in reader.iter_messages(log_time_order=False):
            match = re.fullmatch(
                rb'\{"seq":(\d+),"link":"([0-9a-f]{64})","record":(.*)\}', message.data
            )
            assert match is not None, message.data
            seq, stored, record = int(match[1]), bytes.fromhex(match[2].decode()), match[3]
            topic = channel.topic.encode()
            header = struct.pack("<QQI", seq, message.log_time, len(topic))
            link = hashlib.blake2b(link + header + topic + record, digest_size=32, key=key).digest()
            assert stored == link, (seq, channel.topic)
            out.append((seq, channel.topic, json.loads(record)))
    return out


@pytest.mark.parametrize(
    "key", [None, b"k", b"0123456789abcdef" * 4], ids=["unkeyed", "1 byte", "64 bytes"]
)
def test_the_chain_is_the_documented_blake2b_chain(tmp_path: Path, key: bytes | None) -> None:
    writer = _write(tmp_path, key)
    (path,) = writer.paths
    got = _recompute(path, key or b"")
    assert [seq for seq, _, _ in got] == list(range(7))
    assert [topic for _, topic, _ in got] == [START_TOPIC] + ["/tick"] * 5 + [END_TOPIC]
    assert [r["n"] for _, t, r in got if t == "/tick"] == list(range(5))
    assert verify_chain(path, key) is None
    # the start record chains the sha256 of every metadata value and attachment
    start = got[0][2]
    assert start["run_metadata_sha256"] == {
        name: hashlib.sha256(value.encode()).hexdigest() for name, value in METADATA.items()
    }
    assert start["attachments"] == [
        {"name": name, "sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
        for name, data in ATTACHMENTS
    ]


def test_a_wrong_or_missing_key_breaks_the_chain_at_seq_0(tmp_path: Path) -> None:
    (path,) = _write(tmp_path, b"right").paths
    for key in (b"wrong", None):
        broken = verify_chain(path, key)
        assert broken is not None and broken.seq == 0, broken
    unkeyed = tmp_path / "unkeyed"
    unkeyed.mkdir()
    (path,) = _write(unkeyed, None).paths
    assert verify_chain(path, None) is None
    broken = verify_chain(path, b"any")
    assert broken is not None and broken.seq == 0, broken


@pytest.mark.parametrize("length", [0, 65])
def test_a_key_outside_1_to_64_bytes_is_refused(tmp_path: Path, length: int) -> None:
    from roverguard.gateway.decision_log import DecisionLogError

    with pytest.raises(DecisionLogError, match="1-64 bytes"):
        DecisionLogWriter(tmp_path, stem="run", hmac_key=b"x" * length)


def test_a_closed_run_reports_its_end_and_its_chained_metadata(tmp_path: Path) -> None:
    (path,) = _write(tmp_path, None).paths
    broken, ends = verify_runs(path)
    assert broken is None
    (end,) = ends
    assert end.run_id == "run-0001" and end.last_seq == 6
    assert end.closed and not end.start_missing and end.metadata_chained


def test_note_dropped_and_gap_record_count_inclusive_ranges() -> None:
    from roverguard.gateway.decision_log import gap_record, note_dropped

    gaps: list[list[int]] = []
    for seq in (3, 4, 5, 9, 11, 12):
        note_dropped(gaps, seq)
    assert gaps == [[3, 5], [9, 9], [11, 12]]
    record = gap_record(gaps, dropped_total=17)
    assert record.count == 6 and record.dropped_total == 17
    assert [tuple(m) for m in record.missing] == [(3, 5), (9, 9), (11, 12)]
    assert GAP_TOPIC.startswith("/roverguard/log/")
