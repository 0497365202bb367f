"""The MCAP decision log: every gateway decision, hash-chained, written off the hot path.

Why it looks like this:
  * The gateway must never wait on a disk. ``DecisionLogWriter.write`` only assigns a
    sequence number and enqueues; one background thread encodes (msgspec.json), chains
    and writes. A full queue drops the record, counts it, and a ``GapRecord`` naming the
    exact missing seqs follows in the log: the caller is never blocked and nothing is
    lost silently.
  * Tamper evidence is a BLAKE2b-256 hash chain (keyed when ``hmac_key`` is given) over
    the exact record bytes, one chain per run across topics and rotated files; the
    formula and wire framing are in ``roverguard.schemas.log``. ``verify_chain`` returns
    the first broken link. MCAP metadata and attachments sit outside the chain, so the
    run's first record (seq 0, ``RunStartRecord``) holds their hashes: verification
    checks every file's run metadata (the config) and attachments (the plan) against it.
  * Crash safety: chunks are finalized and the file flushed every ``flush_interval_s``
    (0.2 s), so after ``kill -9`` only the records of the last unfinished chunk are lost
    (the page cache holds what was flushed); ``fsync`` every ``fsync_interval_s`` (1 s)
    bounds the loss on power failure too. A torn file has no summary, so
    ``mcap.reader.make_reader`` refuses it; ``recover`` rewrites every complete record
    into a valid file.
  * Channels are JSON with JSON Schemas, so Foxglove opens the log as is.

One exception type, ``DecisionLogError``, names the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import os
import queue
import struct
import threading
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, NamedTuple, Protocol

import msgspec
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from roverguard.schemas.log import (
    CHAIN_KEYED,
    CHAIN_PERSON_PREFIX,
    CHAIN_UNKEYED,
    DERIVED_CHANNEL_KEY,
    END_TOPIC,
    GAP_TOPIC,
    LOG_FORMAT,
    META_CHAIN,
    META_FILE_INDEX,
    META_FILE_NAME,
    META_FORMAT,
    META_LOG,
    META_NEXT_SEQ,
    META_PREVIOUS_FILE,
    META_PREVIOUS_LINK,
    META_RUN,
    META_RUN_ID,
    META_STARTED_UTC,
    RECORD_KINDS,
    START_TOPIC,
    AttachmentDigest,
    Envelope,
    GapRecord,
    LogCounters,
    RunEndRecord,
    RunStartRecord,
    SceneSource,
    record_kind,
)

__all__ = [
    "ChainBreak",
    "DecisionLog",
    "DecisionLogError",
    "DecisionLogWriter",
    "LogEntry",
    "RecoverReport",
    "RunEnd",
    "envelope_schema",
    "frozen_struct_type",
    "gap_record",
    "is_torn",
    "iter_entries",
    "log_files",
    "note_dropped",
    "open_log",
    "recover",
    "refuse_other_type",
    "refuse_record",
    "run_start_record",
    "verify_chain",
    "verify_runs",
]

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
    ``DecisionLogProcess`` (a writer process, gateway/log_process.py)."""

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


@dataclass(frozen=True, slots=True)
class _Topic:
    struct_type: type[msgspec.Struct] | None  # None: records arrive encoded (log process)
    schema_name: str
    schema: bytes


_Item = tuple[int, str, msgspec.Struct | msgspec.Raw, int]  # seq, topic, record, log_time_ns
_STOP = object()


class _OpenFile:
    """One MCAP file being written, and what the chain needs to know about it."""

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer) -> None:
        self.path = path
        self.stream = stream
        self.writer = writer
        self.channels: dict[str, int] = {}
        self.derived: dict[str, int] = {}  # scene channels (outside the chain)
        self.opened_at = time.monotonic()
        self.pending = 0  # uncompressed bytes added since the last flush
        self.ratio = 1.0  # compressed / uncompressed of the last flushed chunk
        # File size at the last flush: the rotation check uses it instead of calling
        # tell() per record (a system call that cost the decision path at kHz rates).
        self.flushed_size = 0


class _SceneChannels:
    """The Foxglove scene of a run's records (gateway/scene.py), written beside them on
    derived channels: plain JSON (what Foxglove reads), outside the hash chain (views
    of chained records; the audit reads only the records). A failure here never
    touches the records: the scene stops and ``error`` says why."""

    def __init__(self, builder: Any) -> None:
        self.builder = builder
        self.error = ""
        from roverguard.gateway.scene import SCHEMAS

        self._schemas = SCHEMAS

    @classmethod
    def make(
        cls, source: SceneSource | None, attachments: list[tuple[str, bytes]]
    ) -> _SceneChannels | None:
        if source is None:
            return None
        from roverguard.gateway.plan import plan_from_bytes
        from roverguard.gateway.scene import SceneBuilder

        data = dict(attachments).get(source.plan_attachment)
        if data is None:
            raise DecisionLogError(f"scene: no attachment {source.plan_attachment!r}")
        from roverguard.gateway.plan import PlanError

        try:
            plan = plan_from_bytes(
                data, "json" if source.plan_format == "json" else "toml", source.plan_attachment
            )
        except PlanError as error:
            raise DecisionLogError(f"scene: {error}") from None
        return cls(SceneBuilder(source.vehicle, source.eps, plan))

    def _channel(self, opened: _OpenFile, topic: str, schema_name: str) -> int:
        channel = opened.derived.get(topic)
        if channel is None:
            schema = opened.writer.register_schema(
                schema_name, "jsonschema", self._schemas[schema_name]
            )
            channel = opened.writer.register_channel(
                topic, "json", schema, metadata={DERIVED_CHANNEL_KEY: "scene"}
            )
            opened.derived[topic] = channel
        return channel

    def _write(self, opened: _OpenFile, messages: list[tuple[str, str, bytes]], t: int) -> int:
        size = 0
        for topic, schema_name, payload in messages:
            opened.writer.add_message(
                self._channel(opened, topic, schema_name),
                log_time=t,
                data=payload,
                publish_time=t,
            )
            size += len(payload)
        return size

    def file_opened(self, opened: _OpenFile, now_ns: int) -> None:
        """Every file starts with the scene's channels and the plan."""
        if self.error:
            return
        for topic, schema_name in self.builder.topics():
            self._channel(opened, topic, schema_name)
        self._write(opened, self.builder.plan_scene(now_ns), now_ns)

    def derive(self, opened: _OpenFile, topic: str, data: bytes, log_time_ns: int) -> int:
        """The scene messages of one record (bytes added), if it has any."""
        if self.error:
            return 0
        kind = record_kind(topic)
        if kind not in ("/decision", "/state", "/plan"):
            return 0
        from roverguard.schemas.records import DecisionRecord, PlanRecord, StateRecord

        try:
            if kind == "/decision":
                messages = self.builder.decision(
                    msgspec.json.decode(data, type=DecisionRecord), log_time_ns
                )
            elif kind == "/state":
                messages = self.builder.state(
                    msgspec.json.decode(data, type=StateRecord), log_time_ns
                )
            else:
                plan = msgspec.json.decode(data, type=PlanRecord)
                if plan.content is None:
                    return 0  # the plan the run started with: already drawn
                from roverguard.gateway.plan import plan_from_bytes

                self.builder.set_plan(plan_from_bytes(plan.content.encode(), "json", plan.source))
                messages = self.builder.plan_scene(log_time_ns)
            return self._write(opened, messages, log_time_ns)
        except Exception as error:  # the scene is a view: it must never cost a record
            self.error = f"{type(error).__name__}: {error}"
            return 0


class DecisionLogWriter:
    """Writes hash-chained records to MCAP from a background thread.

    ``write`` is safe from any thread and never blocks on I/O. Records must be frozen
    Structs (``register`` refuses others): encoding happens later on the writer thread,
    so a record mutated after ``write`` would be logged in its mutated form.

    Files: ``<stem>-<run start, UTC, %Y%m%dT%H%M%S + milliseconds + Z>-<index:04d>.mcap`` in ``directory``;
    one per run unless ``rotate_bytes`` (approximate, compressed) or ``rotate_seconds``
    is set. Every file carries the ``META_LOG`` and ``META_RUN`` metadata and every
    attachment, so any one file is self-describing for an audit.
    """

    def __init__(
        self,
        directory: Path,
        *,
        stem: str,
        rotate_bytes: int | None = None,
        rotate_seconds: float | None = None,
        metadata: dict[str, str] | None = None,
        attachments: list[tuple[str, bytes]] | None = None,
        hmac_key: bytes | None = None,
        queue_limit: int = DEFAULT_QUEUE_LIMIT,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        fsync_interval_s: float = DEFAULT_FSYNC_INTERVAL_S,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        compression: CompressionType = CompressionType.ZSTD,
        library: str = "roverguard",
        run_id: str | None = None,
        started: datetime | None = None,
        scene: SceneSource | None = None,
    ) -> None:
        directory = Path(directory)
        if not directory.is_dir():
            raise DecisionLogError(f"{directory}: log directory does not exist")
        if not stem or "/" in stem:
            raise DecisionLogError(f"{directory}: stem must be a non-empty name, got {stem!r}")
        if rotate_bytes is not None and rotate_bytes < 4096:
            raise DecisionLogError(f"{directory}: rotate_bytes must be >= 4096, got {rotate_bytes}")
        if rotate_seconds is not None and rotate_seconds <= 0:
            raise DecisionLogError(f"{directory}: rotate_seconds must be > 0, got {rotate_seconds}")
        if queue_limit < 1:
            raise DecisionLogError(f"{directory}: queue_limit must be >= 1, got {queue_limit}")
        self._key = _check_key(hmac_key)
        self._directory = directory
        self._stem = stem
        self._rotate_bytes = rotate_bytes
        self._rotate_seconds = rotate_seconds
        self._metadata = dict(metadata or {})
        self._attachments = list(attachments or [])
        self._queue_limit = queue_limit
        self._flush_interval = flush_interval_s
        self._fsync_interval = fsync_interval_s
        self._chunk_bytes = chunk_bytes
        self._compression = compression
        self._library = library
        self.run_id = run_id or uuid.uuid4().hex
        started = started or datetime.now(UTC)
        self._started_utc = started.isoformat()
        # To the millisecond: a gateway restarted within the same second (systemd's
        # Restart=) must not find its new run's file name taken (found in review).
        self._stamp = started.strftime("%Y%m%dT%H%M%S") + f"{started.microsecond // 1000:03d}Z"

        self._topics: dict[str, _Topic] = {}
        # The Foxglove scene beside the records (derived channels, outside the chain).
        self._scene = _SceneChannels.make(scene, self._attachments)
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[_Item | object] = queue.SimpleQueue()
        self._next_seq = 0
        self._closed = False
        self._stopped = False  # writer thread has consumed _STOP
        self._pending_gaps: list[list[int]] = []  # inclusive [first, last], under _lock
        self._dropped = 0
        self._written = 0
        self._gaps = 0
        self._bytes_closed = 0
        self._bytes = 0
        self._files = 0
        self._failed = ""
        self._paths: list[Path] = []
        self._link = genesis_link(self.run_id, hmac_key)
        self._last_seq = -1

        self.register(GAP_TOPIC, GapRecord)
        self.register(END_TOPIC, RunEndRecord)
        self.register(START_TOPIC, RunStartRecord)
        self._end_seq: int | None = None  # set by close(end=True): the end record's seq
        # The first file opens on the caller's thread so a bad directory fails here.
        self._file = self._open_file(0, previous_file="")
        # Seq 0: the metadata and attachments (outside the chain) chained by their hashes.
        start = run_start_record(self._metadata, self._attachments, self._started_utc)
        self._next_seq = 1
        self._queue.put((0, START_TOPIC, start, time.time_ns()))
        self._thread = threading.Thread(target=self._run, name="decision-log", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- caller side

    def register(self, topic: str, struct_type: type[msgspec.Struct]) -> None:
        """Declare a topic and its record type; its channel appears in every file."""
        frozen_struct_type(self._directory, topic, struct_type)
        known = self._topics.get(topic)
        if known is not None:
            refuse_other_type(self._directory, topic, known.struct_type, struct_type)
            return
        name = f"{struct_type.__module__}.{struct_type.__qualname__}"
        self._topics = {
            **self._topics,
            topic: _Topic(struct_type, name, envelope_schema(struct_type)),
        }

    def register_encoded(self, topic: str, schema_name: str, schema: bytes) -> None:
        """Declare a topic whose records arrive already encoded (``write_encoded``):
        the log process gets its schemas from the gateway this way."""
        if topic not in self._topics:
            self._topics = {**self._topics, topic: _Topic(None, schema_name, schema)}

    def write_encoded(self, seq: int, topic: str, data: bytes, log_time_ns: int) -> None:
        """Enqueue a record that the caller encoded (msgspec.json) and numbered: the log
        process's path, whose gateway assigns seqs, drops and gap records itself. Never
        drops; the caller bounds what it hands over."""
        if topic not in self._topics:
            raise DecisionLogError(f"{self._directory}: topic {topic!r} is not registered")
        with self._lock:
            if self._closed:
                raise DecisionLogError(f"{self._directory}: write on a closed log ({topic!r})")
            self._next_seq = max(self._next_seq, seq + 1)
            self._queue.put((seq, topic, msgspec.Raw(data), log_time_ns))

    def write(self, topic: str, record: msgspec.Struct, log_time_ns: int) -> int:
        """Assign ``record`` the next seq and enqueue it; return the seq.

        Never blocks on I/O and never encodes. If the queue is full (or the writer
        thread failed) the record is dropped and counted; a gap record follows.
        """
        spec = self._topics.get(topic)
        expected = None if spec is None else spec.struct_type
        refuse_record(self._directory, topic, spec is not None, expected, record)
        with self._lock:
            if self._closed:
                raise DecisionLogError(f"{self._directory}: write on a closed log ({topic!r})")
            seq = self._next_seq
            self._next_seq = seq + 1
            if self._failed or self._queue.qsize() >= self._queue_limit:
                self._drop_locked(seq)
            else:
                self._queue.put((seq, topic, record, log_time_ns))
        return seq

    def _drop_locked(self, seq: int) -> None:
        self._dropped += 1
        note_dropped(self._pending_gaps, seq)

    def counters(self) -> LogCounters:
        """A consistent-enough snapshot for a status line (read without the lock)."""
        return LogCounters(
            written=self._written,
            dropped=self._dropped,
            gaps=self._gaps,
            queued=self._queue.qsize(),
            bytes=self._bytes,
            files=self._files,
            failed=self._failed,
        )

    @property
    def paths(self) -> list[Path]:
        """Files of this run so far, in chain order."""
        return list(self._paths)

    def close(
        self, timeout_s: float = 30.0, *, end: bool = True, end_seq: int | None = None
    ) -> LogCounters:
        """Drain the queue, write any pending gap record and (``end``) the run's end
        record, finish and fsync the file. ``end_seq``: the end record's seq when the
        caller numbers records (the log process: its gateway's next seq); ``end=False``
        when the run did not close (the log process after its gateway died).

        Raises ``DecisionLogError`` if the writer thread failed, so a broken log is
        never mistaken for a complete one.
        """
        with self._lock:
            if not self._closed:
                self._closed = True
                if end:
                    self._end_seq = self._next_seq if end_seq is None else end_seq
                self._queue.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise DecisionLogError(
                f"{self._file.path}: writer thread did not finish within {timeout_s} s"
            )
        if self._failed:
            raise DecisionLogError(f"{self._file.path}: decision log failed: {self._failed}")
        return self.counters()

    def __enter__(self) -> DecisionLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- writer thread

    def _open_file(self, index: int, previous_file: str) -> _OpenFile:
        path = self._directory / f"{self._stem}-{self._stamp}-{index:04d}.mcap"
        try:
            stream: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed in _close_file
        except OSError as exc:
            raise DecisionLogError(f"{path}: cannot create log file: {exc}") from exc
        writer = Writer(stream, chunk_size=self._chunk_bytes, compression=self._compression)
        writer.start(profile="", library=self._library)
        writer.add_metadata(
            META_LOG,
            {
                META_FORMAT: LOG_FORMAT,
                META_RUN_ID: self.run_id,
                META_FILE_INDEX: str(index),
                META_FILE_NAME: path.name,
                META_PREVIOUS_FILE: previous_file,
                META_PREVIOUS_LINK: self._link.hex(),
                META_CHAIN: CHAIN_KEYED if self._key else CHAIN_UNKEYED,
                META_NEXT_SEQ: str(self._last_seq + 1),
                META_STARTED_UTC: self._started_utc,
            },
        )
        writer.add_metadata(META_RUN, self._metadata)
        now_ns = time.time_ns()
        for name, data in self._attachments:
            writer.add_attachment(now_ns, now_ns, name, "application/octet-stream", data)
        opened = _OpenFile(path, stream, writer)
        self._sync_channels(opened)
        if self._scene is not None:
            self._scene.file_opened(opened, now_ns)
        writer.flush()  # type: ignore[no-untyped-call]
        stream.flush()
        os.fsync(stream.fileno())
        self._paths.append(path)
        self._files += 1
        opened.flushed_size = stream.tell()
        self._bytes = self._bytes_closed + opened.flushed_size
        return opened

    def _channel(self, opened: _OpenFile, topic: str) -> int:
        channel = opened.channels.get(topic)
        if channel is None:
            spec = self._topics[topic]
            schema_id = opened.writer.register_schema(spec.schema_name, "jsonschema", spec.schema)
            channel = opened.writer.register_channel(topic, "json", schema_id)
            opened.channels[topic] = channel
        return channel

    def _sync_channels(self, opened: _OpenFile) -> None:
        """Give the file a channel for every registered topic, written to or not, so a
        viewer lists them all; ``register`` runs on the caller's thread, so this catches
        up from the writer thread."""
        if len(opened.channels) != len(self._topics):
            for topic in self._topics:
                self._channel(opened, topic)

    def _close_file(self, opened: _OpenFile) -> None:
        self._sync_channels(opened)
        opened.writer.finish()  # type: ignore[no-untyped-call]
        opened.stream.flush()
        os.fsync(opened.stream.fileno())
        self._bytes_closed += opened.stream.tell()
        self._bytes = self._bytes_closed
        opened.stream.close()

    def _flush(self, opened: _OpenFile, fsync: bool) -> None:
        before = opened.stream.tell()
        opened.writer.flush()  # type: ignore[no-untyped-call]  # finalizes the chunk, flushes
        opened.flushed_size = opened.stream.tell()
        if opened.pending:
            opened.ratio = max(0.01, (opened.flushed_size - before) / opened.pending)
        opened.pending = 0
        if fsync:
            os.fsync(opened.stream.fileno())
        self._bytes = self._bytes_closed + opened.flushed_size

    def _write_item(self, item: _Item, *, counted: bool = True, final: bool = False) -> None:
        """One record into the current file; ``final``: the close's last records (the
        final gap and end records), after which no file may be rotated in (it would be
        an empty last file)."""
        seq, topic, record, log_time_ns = item
        opened = self._file
        data = msgspec.json.encode(record)  # a msgspec.Raw (write_encoded) passes as is
        link = chain_link(self._link, seq, log_time_ns, topic, data, self._key)
        message = _frame(seq, link, data)
        opened.writer.add_message(
            self._channel(opened, topic),
            log_time=log_time_ns,
            data=message,
            publish_time=log_time_ns,
            sequence=seq & 0xFFFFFFFF,
        )
        self._link = link
        self._last_seq = seq
        self._written += counted  # the end record is the log's own: not counted
        if self._scene is not None:
            opened.pending += self._scene.derive(opened, topic, data, log_time_ns)
        opened.pending += len(message)
        if (
            not final
            and self._rotate_bytes is not None
            and opened.flushed_size + opened.pending * opened.ratio >= self._rotate_bytes
        ):
            self._rotate()

    def _rotate(self) -> None:
        previous = self._file
        self._close_file(previous)
        self._file = self._open_file(len(self._paths), previous_file=previous.path.name)

    def _take_gap_locked(self) -> tuple[int, GapRecord] | None:
        if not self._pending_gaps:
            return None
        gap = gap_record(self._pending_gaps, self._dropped)
        self._pending_gaps = []
        seq = self._next_seq
        self._next_seq = seq + 1
        return seq, gap

    def _enqueue_gap(self) -> None:
        """Gap records go through the queue (past its limit) so file order stays seq
        order; they are never dropped. Once closed, _STOP is queued, so the gap is left
        for the final write after it."""
        with self._lock:
            if self._closed:
                return
            gap = self._take_gap_locked()
            if gap is not None:
                self._queue.put((gap[0], GAP_TOPIC, gap[1], time.time_ns()))
                self._gaps += 1

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:
            # Sticky failure: later writes are counted as dropped, close() raises.
            with self._lock:
                self._failed = f"{type(exc).__name__}: {exc}"
            self._drain_failed()

    def _drain_failed(self) -> None:
        while not self._stopped:
            item = self._queue.get()
            if item is _STOP:
                self._stopped = True
                return
            with self._lock:
                self._dropped += 1

    def _loop(self) -> None:
        next_flush = time.monotonic() + self._flush_interval
        next_fsync = time.monotonic() + self._fsync_interval
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                # Poll instead of blocking in get(): a blocked consumer is woken by every
                # put(), and the GIL hand-off that follows lands on the caller's write().
                time.sleep(max(0.0, min(_POLL_S, next_flush - time.monotonic())))
                item = None
            if item is _STOP:
                self._stopped = True
                break
            self._sync_channels(self._file)
            if item is not None:
                self._write_item(item)  # type: ignore[arg-type]
            if self._pending_gaps:
                self._enqueue_gap()
            now = time.monotonic()
            if now >= next_flush:
                fsync = now >= next_fsync
                self._flush(self._file, fsync)
                next_flush = now + self._flush_interval
                if fsync:
                    next_fsync = now + self._fsync_interval
                if (
                    self._rotate_seconds is not None
                    and now - self._file.opened_at >= self._rotate_seconds
                ):
                    self._rotate()
        # _STOP is the last item: nothing can be enqueued after it, so the final gap
        # record (if any) takes the last seq and is written directly.
        with self._lock:
            gap = self._take_gap_locked()
        if gap is not None:
            self._gaps += 1
            self._write_item((gap[0], GAP_TOPIC, gap[1], time.time_ns()), final=True)
        end_seq = self._end_seq
        if end_seq is not None:
            end_seq = max(end_seq, self._last_seq + 1)
            ended = RunEndRecord(records=self._written, closed_utc=datetime.now(UTC).isoformat())
            self._write_item((end_seq, END_TOPIC, ended, time.time_ns()), counted=False, final=True)
        self._close_file(self._file)


# --------------------------------------------------------------------------- reading


class LogEntry(NamedTuple):
    """One logged record as read back: unpacks as ``topic, seq, log_time_ns, envelope``."""

    topic: str
    seq: int
    log_time_ns: int
    envelope: Envelope[Any]

    @property
    def kind(self) -> str:
        """The record kind: ``/decision`` for ``/<vehicle>/decision`` and for the old
        ``/decision`` alike (schemas/log.py ``record_kind``)."""
        return record_kind(self.topic)


@dataclass(frozen=True, slots=True)
class ChainBreak:
    """The first place a chain fails to verify."""

    seq: int  # seq of the offending record (-1 if the file has none)
    topic: str
    file: str
    position: int  # index of the message within its file, 0-based
    reason: str

    def __str__(self) -> str:
        return (
            f"{self.file}: chain broken at seq {self.seq} ({self.topic!r}, message "
            f"{self.position}): {self.reason}"
        )


@dataclass(frozen=True, slots=True)
class RunEnd:
    """How a verified run's chain ends (``verify_runs``)."""

    run_id: str
    last_seq: int
    # Its last record is the run's end record, and the run is all there: it starts at
    # file 0 and holds as many records as the end record counts.
    closed: bool
    start_missing: bool = False  # an end record, but files or records before are gone
    # Its start record (seq 0) was verified, and every file's metadata and attachments
    # are the ones it chains. False: a log from before start records existed, or a run
    # verified from a later file (the start record is in file 0).
    metadata_chained: bool = False

    def __str__(self) -> str:
        chained = "" if self.metadata_chained else "; metadata not chained"
        if self.closed:
            return (
                f"run {self.run_id}: closed cleanly (end record at seq {self.last_seq})" + chained
            )
        if self.start_missing:
            return (
                f"run {self.run_id}: not whole: it ends with its end record (seq "
                f"{self.last_seq}), but files or records before the first one here are missing"
                + chained
            )
        return (
            f"run {self.run_id}: not closed: no end record after seq {self.last_seq} (the "
            "gateway crashed or was killed, or the log was cut short)" + chained
        )


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What ``recover`` salvaged from a torn file."""

    source: Path
    output: Path
    torn: bool  # False if the source was already a complete file
    records: int  # messages copied
    first_seq: int | None
    last_seq: int | None
    schemas: int
    channels: int
    metadata: int
    attachments: int
    stopped_by: str  # why reading the source ended early ("" if it did not)


class _Scan(NamedTuple):
    header: Header | None
    records: list[Schema | Channel | Message | Metadata | Attachment]
    stopped_by: str


def _scan(path: Path) -> _Scan:
    """Read the data section in file order, tolerating a tear at the end.

    Any exception while reading marks the tear: a chunk is only yielded whole, so a
    chunk cut by a crash contributes nothing rather than garbage.
    """
    records: list[Schema | Channel | Message | Metadata | Attachment] = []
    header: Header | None = None
    stopped_by = ""
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Header):
                    header = record
                elif isinstance(record, Schema | Channel | Message | Metadata | Attachment):
                    records.append(record)
                elif isinstance(record, DataEnd):
                    break  # the summary repeats schemas and channels; skip it
    except OSError as exc:
        raise DecisionLogError(f"{path}: cannot read log file: {exc}") from exc
    except Exception as exc:
        stopped_by = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if header is None:
        raise DecisionLogError(f"{path}: not an MCAP file (no header): {stopped_by}")
    return _Scan(header, records, stopped_by)


def is_torn(path: Path | str) -> bool:
    """True if the file lacks a valid footer and summary, as after a crash."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            if size < len(_MAGIC) * 2 + _FOOTER_RECORD_LEN:
                return True
            f.seek(size - len(_MAGIC) - _FOOTER_RECORD_LEN)
            tail = f.read()
            if tail[-len(_MAGIC) :] != _MAGIC or tail[0] != _FOOTER_OPCODE:
                return True
            f.seek(0)
            make_reader(f).get_summary()
    except OSError as exc:
        raise DecisionLogError(f"{path}: cannot read log file: {exc}") from exc
    except (McapError, ValueError, struct.error):
        return True
    return False


def _scan_whole(path: Path) -> _Scan:
    """``_scan`` of a complete file (one with its summary), where reading may not stop
    early: a tear is the only excuse for that, so here it is damage (a flipped byte mid-
    file hid every later record from verify and the audit, found in review)."""
    scan = _scan(path)
    if scan.stopped_by:
        messages = sum(isinstance(r, Message) for r in scan.records)
        raise DecisionLogError(
            f"{path}: the file is damaged: reading stopped after {messages} messages "
            f"({scan.stopped_by}); `{_RECOVER_CMD} {path}` keeps the records before it"
        )
    return scan


def _require_whole(path: Path) -> None:
    if is_torn(path):
        raise DecisionLogError(
            f"{path}: log file is torn (no summary; the writer was killed or crashed); "
            f"run `{_RECOVER_CMD} {path}` to rewrite its complete records into a valid file"
        )


def _log_meta(path: Path, records: Sequence[object]) -> dict[str, str]:
    for record in records:
        if isinstance(record, Metadata) and record.name == META_LOG:
            if record.metadata.get(META_FORMAT) != LOG_FORMAT:
                raise DecisionLogError(
                    f"{path}: unknown log format {record.metadata.get(META_FORMAT)!r}, "
                    f"expected {LOG_FORMAT!r}"
                )
            return dict(record.metadata)
    raise DecisionLogError(f"{path}: no {META_LOG!r} metadata; not a roverguard decision log")


_RAW_ENVELOPE = msgspec.json.Decoder(Envelope[msgspec.Raw])


def is_derived(channel: Channel) -> bool:
    """A derived channel (the Foxglove scene): outside the chain (schemas/log.py)."""
    return DERIVED_CHANNEL_KEY in channel.metadata


def _derived_refused(channel: Channel) -> str:
    """Why a channel marked derived may not be (a record topic: the mark would hide
    its records from verification), or ""."""
    topic = channel.topic
    kind = record_kind(topic)
    if kind.lstrip("/") in RECORD_KINDS or topic in (START_TOPIC, GAP_TOPIC, END_TOPIC):
        return f"channel {topic!r} is a record topic but marked derived"
    return ""


def open_log(
    path: Path | str, types: dict[str, type[msgspec.Struct]] | None = None
) -> Iterator[LogEntry]:
    """Yield every record of a complete log file in file order.

    ``types`` maps topics to Struct types to decode into; other topics decode to plain
    JSON values (the gap topic always decodes to ``GapRecord``). A torn file raises
    ``DecisionLogError`` naming the file and the recover command.
    """
    path = Path(path)
    _require_whole(path)
    decoders: dict[str, msgspec.json.Decoder[Any]] = {
        GAP_TOPIC: msgspec.json.Decoder(Envelope[GapRecord])
    }
    for topic, struct_type in (types or {}).items():
        decoders[topic] = msgspec.json.Decoder(_ENVELOPE[struct_type])
    fallback: msgspec.json.Decoder[Any] = msgspec.json.Decoder(Envelope[Any])
    channels: dict[int, str] = {}
    derived: set[int] = set()
    for record in _scan_whole(path).records:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
            if is_derived(record):
                derived.add(record.id)
        elif isinstance(record, Message):
            if record.channel_id in derived:
                continue  # the scene: a view of the records, not a record
            topic = channels[record.channel_id]
            decoder = decoders.get(topic) or decoders.get(record_kind(topic), fallback)
            try:
                envelope = decoder.decode(record.data)
            except msgspec.DecodeError as exc:
                raise DecisionLogError(
                    f"{path}: record on {topic!r} at log time {record.log_time} does not "
                    f"decode: {exc}"
                ) from exc
            yield LogEntry(topic, envelope.seq, record.log_time, envelope)


def log_files(directory: Path | str, stem: str | None = None) -> list[Path]:
    """The ``.mcap`` files of a directory in name order (run stamp, then index)."""
    directory = Path(directory)
    pattern = f"{stem}-*.mcap" if stem else "*.mcap"
    return sorted(directory.glob(pattern))


def verify_chain(
    path_or_records: Path | str | Sequence[Path | str],
    hmac_key: bytes | None = None,
) -> ChainBreak | None:
    """Check the hash chain of one file or of a run's files in order (or a directory).

    Returns the first break (seq, topic, file, position, reason) or None if every link
    holds, every file continues the previous one, and every hole in the numbering is
    declared by a gap record. A lone file with index > 0 is checked from the link and the
    seq its metadata names; file 0 from the run's genesis link. A directory may hold
    several runs (a restart starts a new one): each is checked on its own, in order.
    """
    return verify_runs(path_or_records, hmac_key)[0]


def verify_runs(
    path_or_records: Path | str | Sequence[Path | str],
    hmac_key: bytes | None = None,
) -> tuple[ChainBreak | None, list[RunEnd]]:
    """``verify_chain``, and how each run that verified ends: closed (its last record
    is the end record) or not (crashed, killed, or cut short: a chain verifies up to
    wherever it stops, so only the end record tells a whole run from a truncated one)."""
    ends: list[RunEnd] = []
    if isinstance(path_or_records, str | Path):
        single = Path(path_or_records)
        if single.is_dir():
            runs = _runs_of(log_files(single))
            if not runs:
                raise DecisionLogError(f"{single}: no log files to verify")
            for run in runs:
                broken = _verify_run(run, hmac_key, ends)
                if broken is not None:
                    return broken, ends
            return None, ends
        paths = [single]
    else:
        paths = [Path(p) for p in path_or_records]
    if not paths:
        raise DecisionLogError(f"{path_or_records}: no log files to verify")
    return _verify_run(paths, hmac_key, ends), ends


def _runs_of(paths: Sequence[Path]) -> list[list[Path]]:
    """Files grouped by run id, runs in the order of their first file."""
    runs: dict[str, list[Path]] = {}
    for path in paths:
        _require_whole(path)
        # The metadata alone, through the summary's index (the file is whole): the
        # records are read once, by _verify_run.
        with path.open("rb") as stream:
            metadata = list(make_reader(stream).iter_metadata())
        meta = _log_meta(path, metadata)
        runs.setdefault(meta[META_RUN_ID], []).append(path)
    return list(runs.values())


def _verify_run(
    paths: Sequence[Path], hmac_key: bytes | None, ends: list[RunEnd]
) -> ChainBreak | None:
    key = _check_key(hmac_key)
    run_id = ""
    from_file_0 = False
    verified = 0  # records whose links held, before any end record
    end_counts: int | None = None  # RunEndRecord.records, once its link held

    link: bytes | None = None
    previous_name = ""
    last_seq = -1
    undeclared: list[tuple[int, int]] = []  # holes not yet explained by a gap record
    gap_decoder = msgspec.json.Decoder(GapRecord)
    end_decoder = msgspec.json.Decoder(RunEndRecord)
    start_decoder = msgspec.json.Decoder(RunStartRecord)
    run_start: RunStartRecord | None = None  # the run's start record, once its link held
    last_topic, last_file, last_position = "", "", -1
    for path in paths:
        _require_whole(path)
        scan = _scan(path)
        records = scan.records
        if scan.stopped_by:
            messages = sum(isinstance(r, Message) for r in records)
            return ChainBreak(
                last_seq + 1,
                "",
                str(path),
                messages,
                f"the file is damaged: reading stopped after {messages} messages "
                f"({scan.stopped_by})",
            )
        meta = _log_meta(path, records)
        run_id = meta[META_RUN_ID]
        start = bytes.fromhex(meta[META_PREVIOUS_LINK])
        if meta[META_FILE_INDEX] == "0":
            if link is not None:
                return ChainBreak(last_seq + 1, "", str(path), 0, "file 0 follows another file")
            # Start from the genesis we compute, not the stored one: a wrong key or an
            # edited run id then shows up as a broken link at seq 0.
            start = genesis_link(meta[META_RUN_ID], hmac_key)
        elif link is not None and (start != link or meta[META_PREVIOUS_FILE] != previous_name):
            return ChainBreak(
                last_seq + 1,
                "",
                str(path),
                0,
                f"file does not continue {previous_name!r} (previous_file "
                f"{meta[META_PREVIOUS_FILE]!r}, previous_link mismatch: {start != link})",
            )
        if link is None:
            from_file_0 = meta[META_FILE_INDEX] == "0"
        if link is None and meta[META_FILE_INDEX] != "0":
            last_seq = int(meta[META_NEXT_SEQ]) - 1  # a lone later file: from where it starts
        link = start
        channels: dict[int, str] = {}
        derived: set[int] = set()
        position = -1
        for record in records:
            if isinstance(record, Channel):
                channels[record.id] = record.topic
                if is_derived(record):
                    why = _derived_refused(record)
                    if why:
                        return ChainBreak(last_seq + 1, record.topic, str(path), position, why)
                    derived.add(record.id)
                continue
            if not isinstance(record, Message):
                continue
            if record.channel_id in derived:
                continue  # the scene: views of chained records, outside the chain
            position += 1
            topic = channels.get(record.channel_id, "")
            where = (str(path), position)
            try:
                envelope = _RAW_ENVELOPE.decode(record.data)
            except msgspec.DecodeError as exc:
                return ChainBreak(-1, topic, *where, f"envelope does not decode: {exc}")
            seq, raw = envelope.seq, bytes(envelope.record)
            if last_topic == END_TOPIC:
                return ChainBreak(
                    seq, topic, *where, "a record after the run's end record (appended later)"
                )
            if seq <= last_seq:
                return ChainBreak(seq, topic, *where, f"seq {seq} does not follow {last_seq}")
            stored = bytes.fromhex(envelope.link)
            if _frame(seq, stored, raw) != bytes(record.data):
                return ChainBreak(seq, topic, *where, "envelope bytes are not canonical")
            computed = chain_link(link, seq, record.log_time, topic, raw, key)
            if computed != stored:
                return ChainBreak(
                    seq, topic, *where, "link does not match the record (altered, or wrong key)"
                )
            if seq > last_seq + 1:
                undeclared.append((last_seq + 1, seq - 1))
            if topic == END_TOPIC:
                try:
                    end_counts = end_decoder.decode(raw).records
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    return ChainBreak(seq, topic, *where, f"end record does not decode: {exc}")
            else:
                verified += 1
            if topic == START_TOPIC:
                if seq != 0 or run_start is not None:
                    return ChainBreak(
                        seq, topic, *where, "a start record that is not the run's first record"
                    )
                try:
                    run_start = start_decoder.decode(raw)
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    return ChainBreak(seq, topic, *where, f"start record does not decode: {exc}")
            if topic == GAP_TOPIC:
                gap = gap_decoder.decode(raw)
                declared = set(gap.missing)
                undeclared = [hole for hole in undeclared if not _covered(hole, declared)]
            link, last_seq = computed, seq
            last_topic, last_file, last_position = topic, str(path), position
        if run_start is not None:
            # Metadata and attachments are outside the chain: each file's must be the ones
            # the start record chains.
            why = metadata_mismatch(run_start, *_run_metadata(records))
            if why:
                return ChainBreak(
                    0,
                    START_TOPIC,
                    str(path),
                    0,
                    f"metadata not as chained by the run's start: {why}",
                )
        previous_name = meta[META_FILE_NAME]
    if undeclared:
        first = undeclared[0][0]
        return ChainBreak(
            first,
            last_topic,
            last_file,
            last_position,
            f"seqs {undeclared[0][0]}..{undeclared[0][1]} are missing and no gap record "
            "declares them",
        )
    ended = last_topic == END_TOPIC
    whole = from_file_0 and end_counts == verified
    ends.append(
        RunEnd(
            run_id,
            last_seq,
            ended and whole,
            start_missing=ended and not whole,
            metadata_chained=run_start is not None,
        )
    )
    return None


def _run_metadata(
    records: Sequence[Schema | Channel | Message | Metadata | Attachment],
) -> tuple[dict[str, str], list[tuple[str, bytes]]]:
    """A file's ``META_RUN`` metadata and its attachments (name, bytes), in file order."""
    metadata: dict[str, str] = {}
    attachments: list[tuple[str, bytes]] = []
    for record in records:
        if isinstance(record, Metadata) and record.name == META_RUN:
            metadata = dict(record.metadata)
        elif isinstance(record, Attachment):
            attachments.append((record.name, bytes(record.data)))
    return metadata, attachments


def _covered(hole: tuple[int, int], declared: set[tuple[int, int]]) -> bool:
    """A hole is explained if some declared range contains it."""
    return any(first <= hole[0] and hole[1] <= last for first, last in declared)


# --------------------------------------------------------------------------- recovery


def recover(torn: Path | str, out: Path | str) -> RecoverReport:
    """Rewrite every complete record of ``torn`` (schemas, channels, messages, metadata,
    attachments, in file order) into a valid, indexed MCAP file at ``out``.

    The chain survives: messages are copied byte for byte with their log times, so
    ``verify_chain(out)`` holds for everything recovered.
    """
    torn, out = Path(torn), Path(out)
    if out.resolve() == torn.resolve():
        raise DecisionLogError(f"{out}: recover output must differ from its input")
    was_torn = is_torn(torn)
    scan = _scan(torn)
    assert scan.header is not None  # _scan raises otherwise
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    derived_ids: set[int] = set()  # the scene's channels: copied, their messages not counted
    counts = {"schemas": 0, "channels": 0, "metadata": 0, "attachments": 0, "records": 0}
    first_seq: int | None = None
    last_seq: int | None = None
    try:
        stream = open(out, "xb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise DecisionLogError(f"{out}: cannot create recovered file: {exc}") from exc
    with stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile=scan.header.profile, library=scan.header.library)
        for record in scan.records:
            if isinstance(record, Schema):
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data
                )
                counts["schemas"] += 1
            elif isinstance(record, Channel):
                channel_ids[record.id] = writer.register_channel(
                    record.topic,
                    record.message_encoding,
                    schema_ids.get(record.schema_id, 0),
                    record.metadata,
                )
                counts["channels"] += 1
                if is_derived(record):
                    derived_ids.add(record.id)
            elif isinstance(record, Message):
                if record.channel_id not in channel_ids:
                    raise DecisionLogError(
                        f"{torn}: message on unknown channel {record.channel_id}"
                    )
                writer.add_message(
                    channel_ids[record.channel_id],
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                if record.channel_id in derived_ids:
                    continue  # the scene: copied, not a record
                counts["records"] += 1
                try:
                    seq = _RAW_ENVELOPE.decode(record.data).seq
                except msgspec.DecodeError:
                    continue  # not a roverguard envelope: copied, not counted in seqs
                first_seq = seq if first_seq is None else first_seq
                last_seq = seq
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
                counts["metadata"] += 1
            else:
                writer.add_attachment(
                    record.create_time,
                    record.log_time,
                    record.name,
                    record.media_type,
                    record.data,
                )
                counts["attachments"] += 1
        writer.finish()  # type: ignore[no-untyped-call]
        stream.flush()
        os.fsync(stream.fileno())
    return RecoverReport(
        source=torn,
        output=out,
        torn=was_torn,
        first_seq=first_seq,
        last_seq=last_seq,
        stopped_by=scan.stopped_by,
        **counts,
    )


def iter_entries(paths: Iterable[Path | str]) -> Iterator[LogEntry]:
    """``open_log`` over several files in order (a rotated run)."""
    for path in paths:
        yield from open_log(path)
