"""The MCAP decision log writer: every gateway decision, hash-chained, written off the
hot path by a thread with a bounded queue, rotated by size and time.
"""

from __future__ import annotations

import os
import queue
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, TypedDict

import msgspec
from mcap.writer import CompressionType, Writer
from roverguard.decisionlog.chain import (
    _POLL_S,
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_INTERVAL_S,
    DEFAULT_FSYNC_INTERVAL_S,
    DEFAULT_QUEUE_LIMIT,
    DecisionLogError,
    _check_key,
    _frame,
    chain_link,
    envelope_schema,
    file_header,
    frozen_struct_type,
    gap_record,
    genesis_link,
    note_dropped,
    refuse_other_type,
    refuse_record,
    run_start_record,
)
from roverguard.schemas.log import (
    DERIVED_CHANNEL_KEY,
    END_TOPIC,
    GAP_TOPIC,
    META_LOG,
    META_RUN,
    START_TOPIC,
    GapRecord,
    LogCounters,
    RunEndRecord,
    RunStartRecord,
    SceneSource,
    record_kind,
)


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


class _Outcome(msgspec.Struct):
    outcome: str


_OUTCOME_DECODER = msgspec.json.Decoder(_Outcome)


class _SceneChannels:
    """The Foxglove scene of a run's records (decisionlog/scene.py), written beside them on
    derived channels: plain JSON (what Foxglove reads), outside the hash chain (views
    of chained records; the audit reads only the records). A failure here never
    touches the records: the scene stops and ``error`` says why."""

    def __init__(self, builder: Any, max_hz: float = 20.0) -> None:
        self.builder = builder
        self.error = ""
        # Drawn at most every this many ns of log time (a decision: unless its outcome
        # differs from the last drawn); the records themselves are all written.
        self._gap_ns = round(1e9 / max_hz) if max_hz > 0 else 0
        self._drawn_ns: dict[str, int] = {}
        self._drawn_outcome = ""
        self._kinds: dict[str, str] = {}  # topic -> record_kind(topic), asked per record
        from roverguard.decisionlog.scene import SCHEMAS
        from roverguard.schemas.records import DecisionRecord, PlanRecord, StateRecord

        self._schemas = SCHEMAS
        self._decision, self._state, self._plan = DecisionRecord, StateRecord, PlanRecord

    @classmethod
    def make(
        cls, source: SceneSource | None, attachments: list[tuple[str, bytes]]
    ) -> _SceneChannels | None:
        if source is None:
            return None
        from roverguard.decisionlog.scene import SceneBuilder
        from roverguard.gateway.plan import plan_from_bytes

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
        return cls(SceneBuilder(source.vehicle, source.eps, plan), source.max_hz)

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
        kind = self._kinds.get(topic)
        if kind is None:
            kind = self._kinds[topic] = record_kind(topic)
        if kind not in ("/decision", "/state", "/plan"):
            return 0
        drawn = self._drawn_ns.get(kind)
        due = drawn is None or log_time_ns - drawn >= self._gap_ns
        try:
            if kind == "/decision":
                # The outcome alone first (msgspec skips the rest): most decisions at
                # 1 kHz are not drawn, and decoding each whole record was the log's cost.
                outcome = _OUTCOME_DECODER.decode(data).outcome
                if not due and outcome == self._drawn_outcome:
                    return 0
                record = msgspec.json.decode(data, type=self._decision)
                self._drawn_outcome = record.outcome
                self._drawn_ns[kind] = log_time_ns
                messages = self.builder.decision(record, log_time_ns)
            elif kind == "/state":
                if not due:
                    return 0
                self._drawn_ns[kind] = log_time_ns
                messages = self.builder.state(
                    msgspec.json.decode(data, type=self._state), log_time_ns
                )
            else:
                plan = msgspec.json.decode(data, type=self._plan)
                if plan.content is None:
                    return 0  # the plan the run started with: already drawn
                from roverguard.gateway.plan import plan_from_bytes

                self.builder.set_plan(plan_from_bytes(plan.content.encode(), "json", plan.source))
                messages = self.builder.plan_scene(log_time_ns)
            return self._write(opened, messages, log_time_ns)
        except Exception as error:  # the scene is a view: it must never cost a record
            self.error = f"{type(error).__name__}: {error}"
            return 0


class FileOptions(TypedDict, total=False):
    """How ``DecisionLogWriter`` writes a run's files: its keyword arguments of these
    names (their defaults are its own), which ``DecisionLogProcess`` takes as they are
    and hands whole to the writer in its log process."""

    rotate_bytes: int | None
    rotate_seconds: float | None
    metadata: dict[str, str] | None
    attachments: list[tuple[str, bytes]] | None
    hmac_key: bytes | None
    flush_interval_s: float
    fsync_interval_s: float
    chunk_bytes: int
    compression: CompressionType
    library: str
    scene: SceneSource | None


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
        header = file_header(
            run_id=self.run_id,
            index=index,
            name=path.name,
            previous_file=previous_file,
            previous_link=self._link,
            keyed=bool(self._key),
            next_seq=self._last_seq + 1,
            started_utc=self._started_utc,
        )
        writer.add_metadata(META_LOG, header)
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
