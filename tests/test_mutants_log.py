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
from collections.abc import Callable
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from roverguard.decisionlog.reading import verify_chain, verify_runs
from roverguard.decisionlog.writer import DecisionLogWriter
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
    from roverguard.decisionlog.chain import DecisionLogError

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
    from roverguard.decisionlog.chain import gap_record, note_dropped

    gaps: list[list[int]] = []
    for seq in (3, 4, 5, 9, 11, 12):
        note_dropped(gaps, seq)
    assert gaps == [[3, 5], [9, 9], [11, 12]]
    record = gap_record(gaps, dropped_total=17)
    assert record.count == 6 and record.dropped_total == 17
    assert [tuple(m) for m in record.missing] == [(3, 5), (9, 9), (11, 12)]
    assert GAP_TOPIC.startswith("/roverguard/log/")


# -- tampered logs, built by hand ----------------------------------------------------------
def _rewrite(
    src: Path,
    dst: Path,
    *,
    messages: Callable[[list[tuple[str, int, int, bytes]]], list[tuple[str, int, int, bytes]]]
    | None = None,
    meta: Callable[[dict[str, str]], dict[str, str]] | None = None,
    raw: Callable[[int, bytes], bytes] | None = None,
) -> None:
    """Copy a log file with mcap's own Writer. ``messages`` edits the (topic, log_time,
    seq, record) list, which is then chained again from the file's previous link with
    the documented formula (unkeyed: anyone can do it); ``meta`` edits the chain
    metadata; ``raw`` replaces a message's bytes by position, unchained."""
    with src.open("rb") as stream:
        records = list(StreamReader(stream).records)
    with dst.open("wb") as out:
        writer = Writer(out)
        topics: dict[int, str] = {}
        ids: dict[str, int] = {}
        pending: list[tuple[str, int, int, bytes]] = []
        stored: list[tuple[int, int, bytes]] = []
        link = b""
        for record in records:
            if isinstance(record, Header):
                writer.start(record.profile, record.library)
            elif isinstance(record, DataEnd):
                break
            elif isinstance(record, Schema):
                writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                ids[record.topic] = writer.register_channel(
                    record.topic, record.message_encoding, record.schema_id
                )
                topics[record.id] = record.topic
            elif isinstance(record, Metadata):
                data = dict(record.metadata)
                if record.name == "roverguard.log":
                    link = bytes.fromhex(data["previous_link"])
                    data = meta(data) if meta else data
                writer.add_metadata(record.name, data)
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, record.data
                )
            elif isinstance(record, Message):
                envelope = json.loads(record.data)
                body = record.data[record.data.index(b'"record":') + 9 : -1]
                pending.append((topics[record.channel_id], record.log_time, envelope["seq"], body))
                stored.append((record.channel_id, record.log_time, record.data))
        if messages is None:
            for position, (channel_id, log_time, data) in enumerate(stored):
                data = raw(position, data) if raw else data
                writer.add_message(channel_id, log_time, data, log_time)
        else:
            for topic, log_time, seq, body in messages(pending):
                header = struct.pack("<QQI", seq, log_time, len(topic.encode()))
                link = hashlib.blake2b(
                    link + header + topic.encode() + body, digest_size=32
                ).digest()
                frame = b'{"seq":%d,"link":"%s","record":%s}' % (seq, link.hex().encode(), body)
                writer.add_message(ids[topic], log_time, frame, log_time)
        writer.finish()


def test_a_rechained_copy_verifies(tmp_path: Path) -> None:
    """The hand-built copies below differ from the original only where each test says:
    unchanged, a copy chained again by this file's formula verifies."""
    (path,) = _write(tmp_path, None).paths
    copy = tmp_path / "copy.mcap"
    _rewrite(path, copy, messages=lambda m: m)
    assert verify_chain(copy) is None


def test_a_record_replayed_with_an_earlier_seq_is_refused(tmp_path: Path) -> None:
    """An unkeyed chain can be rebuilt by anyone: a record replayed later with its old
    seq (2 after 4) and every link recomputed must still fail, on the seq order."""
    (path,) = _write(tmp_path, None).paths
    copy = tmp_path / "replayed.mcap"

    def replay(m: list[tuple[str, int, int, bytes]]) -> list[tuple[str, int, int, bytes]]:
        assert [seq for _, _, seq, _ in m[:5]] == [0, 1, 2, 3, 4]
        return [*m[:5], m[2], *m[5:]]

    _rewrite(path, copy, messages=replay)
    broken = verify_chain(copy)
    assert broken is not None and broken.seq == 2 and "does not follow 4" in broken.reason, broken


def test_a_message_that_is_not_an_envelope_breaks_with_seq_minus_1(tmp_path: Path) -> None:
    """ChainBreak.seq is -1 where the record has no seq to name (its envelope does not
    decode)."""
    (path,) = _write(tmp_path, None).paths
    copy = tmp_path / "garbage.mcap"
    _rewrite(path, copy, raw=lambda i, data: b"not an envelope" if i == 3 else data)
    broken = verify_chain(copy)
    assert broken is not None, broken
    assert (broken.seq, broken.position, broken.topic) == (-1, 3, "/tick"), broken
    assert "envelope does not decode" in broken.reason


def _two_files(tmp_path: Path) -> list[Path]:
    """The first two files of a run rotated at 4 KiB (the writer is asynchronous, so
    how many files 200 records fill is not fixed; two at least)."""
    writer = DecisionLogWriter(tmp_path, stem="run", rotate_bytes=4096, run_id="run-0001")
    writer.register("/tick", Tick)
    for n in range(200):
        writer.write("/tick", Tick(n=n, label="x" * 40), 1000 + n)
    writer.close()
    assert len(writer.paths) >= 2
    return writer.paths[:2]


def test_a_file_that_does_not_continue_the_previous_link_is_refused(tmp_path: Path) -> None:
    """File 1 claims a previous link of all zeros (below every real link, so a mutant
    comparing links by ``>`` would let it through to the next check): the break is the
    file not continuing file 0, at the first seq file 1 would hold."""
    first, second = _two_files(tmp_path)
    assert verify_chain([first, second]) is None
    with second.open("rb") as stream:
        next_seq = int(
            {m.name: m.metadata for m in make_reader(stream).iter_metadata()}["roverguard.log"][
                "next_seq"
            ]
        )
    forged = tmp_path / "forged" / second.name
    forged.parent.mkdir()
    _rewrite(second, forged, meta=lambda d: {**d, "previous_link": "00" * 32})
    broken = verify_chain([first, forged])
    assert broken is not None and "does not continue" in broken.reason, broken
    assert broken.seq == next_seq and broken.position == 0, broken
