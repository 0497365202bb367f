"""The decision log written by its own process, so the decision path shares no GIL with it.

Why: over MAVLink at 1 kHz the log's writer thread (hash chain, MCAP framing,
compression, fsync) took about 100 us of CPU per setpoint inside the gateway, and every
command that arrived while it held the GIL waited for it (bench/gateway.py, ``gw-nolog``
against ``gateway``). Here the gateway keeps only what must happen in order with its
decisions:

* ``DecisionLogProcess.write`` (same interface as ``DecisionLogWriter``) assigns the
  seq, encodes the record (msgspec JSON, a few microseconds, after the command is out)
  and appends it to a batch. It never blocks on I/O.
* A feeder thread hands the batch to the log process through a pipe every 5 ms
  (``os.write`` releases the GIL). Records that would wait beyond ``queue_limit`` are
  dropped, counted and named in a gap record, exactly as the writer thread does.
* The log process (``python -m roverguard.decisionlog.process``) runs a
  ``DecisionLogWriter`` on what it reads: the same files, chain, flush and fsync
  periods, rotation. It reports its counters as JSON lines on its stdout every flush.

Life cycle: the log process ignores SIGINT and SIGTERM (a Ctrl-C or systemd stop
reaches the whole process group; the gateway closes the log itself) and finishes its
file when the pipe closes -- when the gateway closes the log, or dies: ``kill -9`` of the
gateway alone leaves a complete file; ``kill -9`` of both leaves a torn one for
``roverguard recover``, losing at most the last flush period (0.2 s) and batch (5 ms).
If the log process dies or its disk fails, the failure is sticky, as with the writer
thread: later records are dropped and counted, and ``close`` raises.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Unpack

import msgspec
from roverguard.decisionlog.chain import (
    DEFAULT_QUEUE_LIMIT,
    DecisionLogError,
    envelope_schema,
    frozen_struct_type,
    gap_record,
    note_dropped,
    refuse_other_type,
    refuse_record,
)
from roverguard.decisionlog.writer import DecisionLogWriter, FileOptions
from roverguard.schemas.log import GAP_TOPIC, GapRecord, LogCounters

__all__ = ["DecisionLogProcess", "main"]

_FRAME = struct.Struct("<BHIQq")  # kind, topic index, payload length, seq, log_time_ns
_RECORD, _REGISTER, _CLOSE = 0, 1, 2  # _CLOSE: the run closed; its seq is the end record's
_LENGTH = struct.Struct("<I")
FEED_INTERVAL_S = 0.005
"""How often the feeder hands a batch to the log process: adds at most this to the
kill -9 loss window, and costs one pipe write per period instead of one per record."""
REPORT_INTERVAL_S = 0.2
"""How often the log process reports its counters (the status line's log figures)."""
NICENESS = 10
"""The log process runs at a lower CPU priority than the gateway: on a small companion
computer its flushes (chunk finalize, zstd, fsync) must not preempt the decision path;
its pipe and queue absorb the delay."""
_CHILD_QUEUE_LIMIT = 65_536
"""Records the log process lets queue for its writer before it stops reading the pipe
(the gateway's own ``queue_limit`` then decides what is dropped)."""


class _Init(msgspec.Struct, frozen=True, kw_only=True):
    """What the log process needs to open the run's files (first message on its stdin):
    the writer's arguments, ``started`` as ISO 8601 text."""

    directory: str
    stem: str
    run_id: str
    started_utc: str
    options: FileOptions


class _Report(msgspec.Struct, frozen=True, kw_only=True):
    """The log process's counters and files (one JSON line on its stdout)."""

    counters: LogCounters
    paths: list[str]
    error: str = ""  # the log could not be opened (the process then exits)


_EMPTY = LogCounters(written=0, dropped=0, gaps=0, queued=0, bytes=0, files=0, failed="")


class DecisionLogProcess:
    """``DecisionLogWriter``'s interface, with the writing done by a child process (see
    the module docstring). Arguments as ``DecisionLogWriter``'s; a bad directory or
    setting raises ``DecisionLogError`` here, as there."""

    def __init__(
        self,
        directory: Path,
        *,
        stem: str,
        queue_limit: int = DEFAULT_QUEUE_LIMIT,
        run_id: str | None = None,
        start_timeout_s: float = 30.0,
        **options: Unpack[FileOptions],
    ) -> None:
        unknown = sorted(options.keys() - FileOptions.__optional_keys__)
        if unknown:  # as a signature would: the log process's decoder drops unknown keys
            raise TypeError(f"DecisionLogProcess got unexpected keyword arguments {unknown}")
        directory = Path(directory)
        if queue_limit < 1:
            raise DecisionLogError(f"{directory}: queue_limit must be >= 1, got {queue_limit}")
        self._directory = directory
        self._queue_limit = queue_limit
        self.run_id = run_id or uuid.uuid4().hex
        init = _Init(
            directory=str(directory),
            stem=stem,
            run_id=self.run_id,
            started_utc=datetime.now(UTC).isoformat(),
            options=options,
        )
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "roverguard.decisionlog.process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            close_fds=True,
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._pipe = self._proc.stdin.fileno()
        self._reports: IO[bytes] = self._proc.stdout
        data = msgspec.msgpack.encode(init)
        report = None
        with contextlib.suppress(OSError):
            _write_all(self._pipe, _LENGTH.pack(len(data)) + data)
            report = self._read_report(start_timeout_s)
        if report is None or report.error:
            self._abandon()
            why = "did not start" if report is None else report.error
            raise DecisionLogError(f"{directory}: log process: {why}")
        self._report = report

        self._lock = threading.Lock()
        self._topics: dict[str, tuple[int, type[msgspec.Struct]]] = {}
        self._batch: list[bytes] = []
        self._queued = 0  # records in the batch, under _lock
        self._in_pipe = 0  # records in the batch the feeder is writing
        self._next_seq = 1  # seq 0: the run's start record, which the log process writes
        self._pending_gaps: list[list[int]] = []  # inclusive [first, last], under _lock
        self._dropped = 0
        self._gaps = 0
        self._closed = False
        self._failed = ""
        self.register(GAP_TOPIC, GapRecord)
        self._feeder = threading.Thread(target=self._feed, name="decision-log-feed", daemon=True)
        self._reader = threading.Thread(target=self._read, name="decision-log-report", daemon=True)
        self._feeder.start()
        self._reader.start()

    # ---------------------------------------------------------------- caller side

    @property
    def pid(self) -> int:
        """The log process's pid."""
        return self._proc.pid

    @property
    def paths(self) -> list[Path]:
        """Files of this run so far, in chain order (as of the last report)."""
        return [Path(p) for p in self._report.paths]

    def register(self, topic: str, struct_type: type[msgspec.Struct]) -> None:
        """Declare a topic and its record type; its channel appears in every file."""
        frozen_struct_type(self._directory, topic, struct_type)
        with self._lock:
            known = self._topics.get(topic)
            if known is not None:
                refuse_other_type(self._directory, topic, known[1], struct_type)
                return
            index = len(self._topics)
            self._topics = {**self._topics, topic: (index, struct_type)}
            name = f"{struct_type.__module__}.{struct_type.__qualname__}"
            payload = msgspec.msgpack.encode((topic, name, envelope_schema(struct_type)))
            self._batch.append(_FRAME.pack(_REGISTER, index, len(payload), 0, 0))
            self._batch.append(payload)

    def write(self, topic: str, record: msgspec.Struct, log_time_ns: int) -> int:
        """Assign ``record`` the next seq, encode it and add it to the next batch;
        return the seq. Never blocks on I/O. Past ``queue_limit`` waiting records (or
        once the log failed) the record is dropped and counted; a gap record follows."""
        spec = self._topics.get(topic)
        if spec is None or type(record) is not spec[1]:  # refuse_record says which
            refuse_record(self._directory, topic, spec is not None, spec and spec[1], record)
        assert spec is not None  # refuse_record raised otherwise
        data = msgspec.json.encode(record)
        with self._lock:
            if self._closed:
                raise DecisionLogError(f"{self._directory}: write on a closed log ({topic!r})")
            seq = self._next_seq
            self._next_seq = seq + 1
            if self._failed or self._queued + self._in_pipe >= self._queue_limit:
                self._drop_locked(seq)
            else:
                self._batch.append(_FRAME.pack(_RECORD, spec[0], len(data), seq, log_time_ns))
                self._batch.append(data)
                self._queued += 1
        return seq

    def counters(self) -> LogCounters:
        """The log process's last report with this side's drops, gaps and batch."""
        theirs = self._report.counters
        return LogCounters(
            written=theirs.written,
            dropped=self._dropped + theirs.dropped,
            gaps=self._gaps,
            queued=self._queued + self._in_pipe + theirs.queued,
            bytes=theirs.bytes,
            files=theirs.files,
            failed=self._failed or theirs.failed,
        )

    def close(self, timeout_s: float = 30.0) -> LogCounters:
        """Hand over the last batch and any gap record, close the pipe and wait for the
        log process to finish its file. Raises ``DecisionLogError`` if the log failed."""
        with self._lock:
            self._closed = True
        self._feeder.join(timeout_s)
        try:
            code = self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._abandon()
            raise DecisionLogError(
                f"{self._directory}: log process did not finish within {timeout_s} s"
            ) from None
        self._reader.join(timeout_s)
        counters = self.counters()
        if counters.failed or code != 0:
            why = counters.failed or f"log process exited with code {code}"
            raise DecisionLogError(f"{self._directory}: decision log failed: {why}")
        return counters

    def __enter__(self) -> DecisionLogProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- threads

    def _drop_locked(self, seq: int) -> None:
        self._dropped += 1
        note_dropped(self._pending_gaps, seq)

    def _take_batch(self) -> tuple[list[bytes], int, bool]:
        """The batch, with a gap record after it if records were dropped (it takes the
        next seq, so file order stays seq order); and whether the log is closing."""
        with self._lock:
            batch, self._batch = self._batch, []
            count, self._queued = self._queued, 0
            self._in_pipe = count
            closing = self._closed
            if self._pending_gaps and not self._failed:
                gap = gap_record(self._pending_gaps, self._dropped)
                self._pending_gaps = []
                seq = self._next_seq
                self._next_seq = seq + 1
                data = msgspec.json.encode(gap)
                index = self._topics[GAP_TOPIC][0]
                batch += [_FRAME.pack(_RECORD, index, len(data), seq, time.time_ns()), data]
                self._gaps += 1
            if closing and not self._failed:
                # The run closed (not died): the log process ends it with the end record.
                seq = self._next_seq
                self._next_seq = seq + 1
                batch.append(_FRAME.pack(_CLOSE, 0, 0, seq, time.time_ns()))
        return batch, count, closing

    def _feed(self) -> None:
        while True:
            time.sleep(FEED_INTERVAL_S)
            batch, count, closing = self._take_batch()
            if batch and self._failed:
                self._fail(self._failed, count)  # nowhere to write them: counted
            elif batch:
                try:
                    _write_all(self._pipe, b"".join(batch))
                except OSError as error:  # the log process is gone
                    self._fail(f"log process unreachable: {error.strerror}", count)
            self._in_pipe = 0
            if closing:
                break
        # Through its file object (unbuffered use: nothing to flush), so the descriptor
        # is closed exactly once.
        stdin = self._proc.stdin
        if stdin is not None:
            with contextlib.suppress(OSError):
                stdin.close()

    def _fail(self, why: str, lost: int) -> None:
        with self._lock:
            if not self._failed:
                self._failed = why
            self._dropped += lost

    def _read(self) -> None:
        while True:
            line = self._reports.readline()
            if not line:
                break
            with contextlib.suppress(msgspec.DecodeError, msgspec.ValidationError):
                report = msgspec.json.decode(line, type=_Report)
                self._report = report
                if report.counters.failed and not self._failed:
                    self._fail(report.counters.failed, 0)
        if not self._closed:
            code = self._proc.wait()
            # Records already handed over (in the pipe, or queued in the dead process)
            # and not in its last report are lost too, and must be counted (found in
            # review: 3,000 missing seqs counted nowhere). Its last report may be up to
            # REPORT_INTERVAL_S old, so some counted here may be on disk after all: the
            # count errs on the side of "maybe lost", never of "written".
            with self._lock:
                theirs = self._report.counters
                lost = (
                    self._next_seq
                    - theirs.written
                    - theirs.dropped
                    - self._dropped
                    - self._queued  # still in the batch: the feeder counts those
                    - self._in_pipe  # being written now: the failed write counts those
                )
            self._fail(f"log process exited with code {code}", max(0, lost))

    def _read_report(self, timeout_s: float) -> _Report | None:
        ready, _, _ = select.select([self._reports], [], [], timeout_s)
        if not ready:
            return None
        line = self._reports.readline()
        if not line:
            return None
        try:
            return msgspec.json.decode(line, type=_Report)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return None

    def _abandon(self) -> None:
        """Stop a log process that failed to start or to finish (by its pid)."""
        with contextlib.suppress(OSError):
            self._proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(5.0)
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


# --------------------------------------------------------------------------- child


def _read_exact(stream: IO[bytes], size: int) -> bytes | None:
    data = stream.read(size)
    if data is None or len(data) < size:
        return None
    return data


def main() -> int:
    """The log process: read the init message and records from stdin, write them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(NICENESS)
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    out_lock = threading.Lock()

    def report(writer: DecisionLogWriter | None, error: str = "") -> None:
        counters = _EMPTY if writer is None else writer.counters()
        paths = [] if writer is None else [str(p) for p in writer.paths]
        line = msgspec.json.encode(_Report(counters=counters, paths=paths, error=error))
        with out_lock, contextlib.suppress(OSError):
            stdout.write(line + b"\n")
            stdout.flush()

    head = _read_exact(stdin, _LENGTH.size)
    body = None if head is None else _read_exact(stdin, _LENGTH.unpack(head)[0])
    if body is None:
        return 2
    try:
        init = msgspec.msgpack.decode(body, type=_Init)
        writer = DecisionLogWriter(
            Path(init.directory),
            stem=init.stem,
            run_id=init.run_id,
            started=datetime.fromisoformat(init.started_utc),
            **init.options,
        )
    except (
        DecisionLogError,
        msgspec.DecodeError,
        msgspec.ValidationError,
        KeyError,
        ValueError,
    ) as error:
        report(None, str(error))
        return 1
    report(writer)
    done = threading.Event()

    def keep_reporting() -> None:
        while not done.wait(REPORT_INTERVAL_S):
            report(writer)

    reporter = threading.Thread(target=keep_reporting, name="log-report", daemon=True)
    reporter.start()
    topics: list[str] = []
    code = 0
    end_seq: int | None = None  # the gateway closed the run (not died): its end record
    try:
        while True:
            header = _read_exact(stdin, _FRAME.size)
            if header is None:
                break  # the gateway closed the log, or died
            kind, index, length, seq, log_time_ns = _FRAME.unpack(header)
            if kind == _CLOSE:
                end_seq = seq
                break
            payload = _read_exact(stdin, length)
            if payload is None:
                break  # torn mid-record: the gateway died while writing
            if kind == _REGISTER:
                topic, schema_name, schema = msgspec.msgpack.decode(payload)
                topics.append(topic)
                writer.register_encoded(topic, schema_name, schema)
                continue
            writer.write_encoded(seq, topics[index], payload, log_time_ns)
            while writer.counters().queued > _CHILD_QUEUE_LIMIT:
                time.sleep(0.001)  # let the writer catch up; the pipe backs up meanwhile
    except (DecisionLogError, IndexError, ValueError, msgspec.DecodeError) as error:
        sys.stderr.write(f"roverguard log process: {error}\n")
        code = 1
    done.set()
    try:
        writer.close(end=end_seq is not None, end_seq=end_seq)
    except DecisionLogError:
        code = 1
    report(writer)
    return code


if __name__ == "__main__":
    sys.exit(main())
