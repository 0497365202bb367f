"""The decision log's hash chain and record framing (docs/model.md is not
involved: this is the log's integrity): genesis and chain links, the run's start record
that chains its metadata and attachments, each file's header, gap records, the writer's type checks.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import msgspec
from mcap.records import Metadata
from roverguard.schemas.log import (
    CHAIN_KEYED,
    CHAIN_PERSON_PREFIX,
    CHAIN_UNKEYED,
    LOG_FORMAT,
    META_CHAIN,
    META_FILE_INDEX,
    META_FILE_NAME,
    META_FORMAT,
    META_LOG,
    META_NEXT_SEQ,
    META_PREVIOUS_FILE,
    META_PREVIOUS_LINK,
    META_RUN_ID,
    META_STARTED_UTC,
    AttachmentDigest,
    Envelope,
    GapRecord,
    LogCounters,
    RunStartRecord,
)

DEFAULT_QUEUE_LIMIT = 65_536
"""About a minute of decisions at 1 kHz: rides out a stalled disk without dropping."""
DEFAULT_FLUSH_INTERVAL_S = 0.2
"""Chunk finalize + flush period: the kill -9 loss window (measured ~0.2-0.3 s)."""
DEFAULT_FSYNC_INTERVAL_S = 1.0
"""fsync period: the power-loss window; fsync is slow on SD cards, so not every flush."""
DEFAULT_CHUNK_BYTES = 1 << 20
"""Upper bound of a chunk between flushes (uncompressed)."""

_POLL_S = 0.005
"""Writer thread's sleep when the queue is empty; adds at most this to the loss window."""
_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_OPCODE = 0x02
_FOOTER_RECORD_LEN = 1 + 8 + 20  # opcode, length, summary_start, offset_start, crc
_LINK_BYTES = 32
_CHAIN_HEADER = struct.Struct("<QQI")  # seq, log_time_ns, len(topic)
_RECOVER_CMD = "roverguard recover"
_ENVELOPE: Any = Envelope  # subscripted with runtime types, which mypy cannot check


class DecisionLogError(Exception):
    """Anything wrong with a decision log: the message names the file and the fault."""


# --------------------------------------------------------------------------- chain


def _check_key(hmac_key: bytes | None) -> bytes:
    """BLAKE2b takes keys of 1-64 bytes; an empty key means unkeyed."""
    if hmac_key is None:
        return b""
    if not 1 <= len(hmac_key) <= 64:
        raise DecisionLogError(f"hmac_key must be 1-64 bytes for BLAKE2b, got {len(hmac_key)}")
    return hmac_key


def genesis_link(run_id: str, hmac_key: bytes | None = None) -> bytes:
    """The link before seq 0, bound to the run so two runs' chains cannot be spliced."""
    key = _check_key(hmac_key)
    return hashlib.blake2b(
        CHAIN_PERSON_PREFIX + run_id.encode(), digest_size=_LINK_BYTES, key=key
    ).digest()


def chain_link(
    previous: bytes, seq: int, log_time_ns: int, topic: str, record: bytes, key: bytes
) -> bytes:
    """link[i] = BLAKE2b-256(key, link[i-1] || seq || log_time || topic || record)."""
    topic_bytes = topic.encode()
    h = hashlib.blake2b(previous, digest_size=_LINK_BYTES, key=key)
    h.update(_CHAIN_HEADER.pack(seq, log_time_ns, len(topic_bytes)))
    h.update(topic_bytes)
    h.update(record)
    return h.digest()


def _frame(seq: int, link: bytes, record: bytes) -> bytes:
    """The envelope's exact bytes; verification rebuilds and compares them."""
    return b'{"seq":%d,"link":"%s","record":%s}' % (seq, link.hex().encode(), record)


def envelope_schema(struct_type: type[msgspec.Struct]) -> bytes:
    """JSON Schema of ``Envelope[struct_type]`` with the root inlined (no top-level
    ``$ref``), which is the shape viewers such as Foxglove expect."""
    schema: dict[str, Any] = msgspec.json.schema(_ENVELOPE[struct_type])
    defs: dict[str, Any] = dict(schema.get("$defs", {}))
    ref = schema.get("$ref", "")
    root: dict[str, Any] = dict(defs.pop(ref.rsplit("/", 1)[-1])) if ref else dict(schema)
    root["title"] = f"roverguard envelope of {struct_type.__name__}"
    root["description"] = "seq: run-wide sequence number; link: hash-chain link; record"
    root = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root}
    if defs:
        root["$defs"] = defs
    return msgspec.json.encode(root)


def run_start_record(
    metadata: dict[str, str], attachments: Sequence[tuple[str, bytes]], started_utc: str
) -> RunStartRecord:
    """The start record of a run with this ``META_RUN`` metadata and these attachments."""
    return RunStartRecord(
        run_metadata_sha256={
            key: hashlib.sha256(value.encode("utf-8")).hexdigest()
            for key, value in sorted(metadata.items())
        },
        attachments=[
            AttachmentDigest(name=name, sha256=hashlib.sha256(data).hexdigest(), size=len(data))
            for name, data in attachments
        ],
        started_utc=started_utc,
    )


def metadata_mismatch(
    start: RunStartRecord, metadata: dict[str, str], attachments: Sequence[tuple[str, bytes]]
) -> str:
    """Why a file's ``META_RUN`` metadata and attachments are not the ones the run's start
    record chains ("" if they are)."""
    found = run_start_record(metadata, attachments, start.started_utc)
    problems: list[str] = []
    expected = start.run_metadata_sha256
    for key in sorted(set(expected) | set(found.run_metadata_sha256)):
        if key not in found.run_metadata_sha256:
            problems.append(f"run metadata {key!r} was removed")
        elif key not in expected:
            problems.append(f"run metadata {key!r} was added")
        elif expected[key] != found.run_metadata_sha256[key]:
            problems.append(
                f"run metadata {key!r} has sha256 {found.run_metadata_sha256[key]}, the start "
                f"record chains {expected[key]}"
            )
    want = [(a.name, a.sha256) for a in start.attachments]
    got = [(a.name, a.sha256) for a in found.attachments]
    if sorted(want) != sorted(got):
        problems.append(f"attachments (name, sha256) are {got}, the start record chains {want}")
    return "; ".join(problems)


def file_header(
    *,
    run_id: str,
    index: int,
    name: str,
    previous_file: str,
    previous_link: bytes,
    keyed: bool,
    next_seq: int,
    started_utc: str,
) -> dict[str, str]:
    """A log file's ``META_LOG`` metadata: the format, and where the file stands in its
    run (what ``log_header`` gives a reader to chain it to the file before it)."""
    return {
        META_FORMAT: LOG_FORMAT,
        META_RUN_ID: run_id,
        META_FILE_INDEX: str(index),
        META_FILE_NAME: name,
        META_PREVIOUS_FILE: previous_file,
        META_PREVIOUS_LINK: previous_link.hex(),
        META_CHAIN: CHAIN_KEYED if keyed else CHAIN_UNKEYED,
        META_NEXT_SEQ: str(next_seq),
        META_STARTED_UTC: started_utc,
    }


def log_header(path: Path, records: Sequence[object]) -> dict[str, str]:
    """The ``META_LOG`` metadata (``file_header``) among a file's ``records``; a file
    without it, or of another format, is not a decision log this code reads."""
    for record in records:
        if isinstance(record, Metadata) and record.name == META_LOG:
            if record.metadata.get(META_FORMAT) != LOG_FORMAT:
                raise DecisionLogError(
                    f"{path}: unknown log format {record.metadata.get(META_FORMAT)!r}, "
                    f"expected {LOG_FORMAT!r}"
                )
            return dict(record.metadata)
    raise DecisionLogError(f"{path}: no {META_LOG!r} metadata; not a roverguard decision log")


def note_dropped(gaps: list[list[int]], seq: int) -> None:
    """Add a dropped ``seq`` to ``gaps`` (inclusive ``[first, last]`` ranges, ascending)."""
    if gaps and gaps[-1][1] == seq - 1:
        gaps[-1][1] = seq
    else:
        gaps.append([seq, seq])


def gap_record(gaps: list[list[int]], dropped_total: int) -> GapRecord:
    """The gap record naming every seq in ``gaps``."""
    missing = [(first, last) for first, last in gaps]
    count = sum(last - first + 1 for first, last in missing)
    return GapRecord(missing=missing, count=count, dropped_total=dropped_total)


class DecisionLog(Protocol):
    """What the gateway needs of its log: ``DecisionLogWriter`` (a writer thread) or
    ``DecisionLogProcess`` (a writer process, decisionlog/process.py)."""

    def register(self, topic: str, struct_type: type[msgspec.Struct]) -> None: ...

    def write(self, topic: str, record: msgspec.Struct, log_time_ns: int) -> int: ...

    def counters(self) -> LogCounters: ...

    def close(self, timeout_s: float = 30.0) -> LogCounters: ...

    @property
    def paths(self) -> list[Path]: ...


def frozen_struct_type(directory: Path, topic: str, struct_type: type[msgspec.Struct]) -> None:
    """Refuse a record type that is not a frozen msgspec.Struct: records are encoded
    after ``write`` returns, so a mutable one could be logged in a later form."""
    config = getattr(struct_type, "__struct_config__", None)
    if config is None or not config.frozen:
        raise DecisionLogError(
            f"{directory}: topic {topic!r}: {struct_type!r} must be a frozen "
            "msgspec.Struct (records are encoded after write() returns)"
        )


def _type_name(struct_type: type[msgspec.Struct] | None) -> str:
    return "encoded records" if struct_type is None else struct_type.__name__


def refuse_other_type(
    directory: Path,
    topic: str,
    known: type[msgspec.Struct] | None,
    struct_type: type[msgspec.Struct],
) -> None:
    """A topic registered again must name the same record type."""
    if known is not struct_type:
        raise DecisionLogError(
            f"{directory}: topic {topic!r} is already registered with {_type_name(known)}, "
            f"got {struct_type.__name__}"
        )


def refuse_record(
    directory: Path,
    topic: str,
    registered: bool,
    expected: type[msgspec.Struct] | None,
    record: msgspec.Struct,
) -> None:
    """A record must go to a registered topic, as that topic's type."""
    if not registered:
        raise DecisionLogError(f"{directory}: topic {topic!r} is not registered")
    if type(record) is not expected:
        raise DecisionLogError(
            f"{directory}: topic {topic!r} expects {_type_name(expected)}, "
            f"got {type(record).__name__}"
        )


# --------------------------------------------------------------------------- writer
