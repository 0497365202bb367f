"""The decision log written by its own process (decisionlog/process.py): the same files
as the writer thread's, drops named in gap records, a dead log process a sticky failure."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader
from netutil import wait_for
from roverguard.decisionlog.chain import DecisionLogError, envelope_schema
from roverguard.decisionlog.process import _CLOSE, _FRAME, FEED_INTERVAL_S, DecisionLogProcess
from roverguard.decisionlog.reading import open_log, verify_chain, verify_runs
from roverguard.gateway.runtime import LOG_TOPICS, REJECTED_TOPIC, register_log_topics
from roverguard.schemas.log import END_TOPIC, GAP_TOPIC, START_TOPIC, GapRecord
from roverguard.schemas.records import RejectedInputRecord

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench import alive  # noqa: E402

# The close frame a gateway sends last (decisionlog/process.py): the end record takes seq 3.
_CLOSE_FRAME = _FRAME.pack(_CLOSE, 0, 0, 4, 0)


def rejected(i: int, error: str | None = None) -> RejectedInputRecord:
    """Record ``i`` (stamped i ns), its error ``error`` or ``record {i}``."""
    return RejectedInputRecord(
        received_mono_ns=i,
        received_wall_ns=i,
        transport="test",
        channel="controller",
        error=f"record {i}" if error is None else error,
        raw=None,
    )


def read_back(path: Path) -> tuple[list[int], list[GapRecord]]:
    seqs: list[int] = []
    gaps: list[GapRecord] = []
    for entry in open_log(path, {**LOG_TOPICS, GAP_TOPIC: GapRecord}):
        if entry.topic in (END_TOPIC, START_TOPIC):
            continue  # the run's end and start records (tests of them read them themselves)
        seqs.append(entry.seq)
        if entry.topic == GAP_TOPIC:
            gaps.append(entry.envelope.record)
    return seqs, gaps


def test_records_reach_a_valid_chained_file(tmp_path: Path) -> None:
    log = DecisionLogProcess(
        tmp_path, stem="t", metadata={"who": "test"}, attachments=[("plan.toml", b"x = 1")]
    )
    pid = log.pid
    register_log_topics(log)
    for i in range(5000):
        assert log.write(REJECTED_TOPIC, rejected(i), time.time_ns()) == i + 1
    counters = log.close()
    # and the run's start record (seq 0), which the log process writes
    assert counters.written == 5001 and counters.dropped == 0 and not counters.failed
    assert wait_for(lambda: not alive(pid), timeout=10)
    (path,) = log.paths
    with path.open("rb") as stream:
        reader = make_reader(stream)
        assert {c.topic for c in reader.get_summary().channels.values()} >= set(LOG_TOPICS)
        assert [a.name for a in reader.iter_attachments()] == ["plan.toml"]
        assert any(m.metadata.get("who") == "test" for m in reader.iter_metadata())
    assert verify_chain(path) is None
    seqs, gaps = read_back(path)
    assert seqs == list(range(1, 5001)) and not gaps
    assert verify_runs(path)[1][0].metadata_chained  # the metadata and plan are chained


def test_a_bad_directory_or_record_is_a_clear_error(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(DecisionLogError, match=f"{missing}.*does not exist"):
        DecisionLogProcess(missing, stem="t")
    # The writer's options reach the writer in the log process, which checks them there;
    # a misspelt one is refused here, as a signature would refuse it.
    with pytest.raises(DecisionLogError, match=r"log process: .*rotate_bytes must be >= 4096"):
        DecisionLogProcess(tmp_path, stem="t", rotate_bytes=10)
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['rotate_byte'\]"):
        DecisionLogProcess(tmp_path, stem="t", rotate_byte=4096)  # type: ignore[call-arg]
    log = DecisionLogProcess(tmp_path, stem="t")
    try:
        register_log_topics(log)
        with pytest.raises(DecisionLogError, match="'/nope' is not registered"):
            log.write("/nope", rejected(0), 0)
        with pytest.raises(DecisionLogError, match="expects RejectedInputRecord, got GapRecord"):
            log.write(REJECTED_TOPIC, GapRecord(missing=[(0, 0)], count=1, dropped_total=1), 0)
    finally:
        log.close()


def test_a_stalled_log_process_drops_into_a_gap_record(tmp_path: Path) -> None:
    """Past queue_limit waiting records, writes are dropped and counted; the gap record
    that follows names exactly the missing seqs: every seq is in the file or a gap."""
    log = DecisionLogProcess(tmp_path, stem="t", queue_limit=200)
    register_log_topics(log)
    big = "x" * 4000  # fills the pipe quickly while the log process is stopped
    os.kill(log.pid, signal.SIGSTOP)
    try:
        for i in range(2000):
            log.write(REJECTED_TOPIC, rejected(i, big), time.time_ns())
            if i % 50 == 0:
                time.sleep(FEED_INTERVAL_S)
        assert log.counters().dropped > 0
    finally:
        os.kill(log.pid, signal.SIGCONT)
    counters = log.close()
    (path,) = log.paths
    seqs, gaps = read_back(path)
    named = {s for gap in gaps for first, last in gap.missing for s in range(first, last + 1)}
    assert counters.dropped == len(named) > 0 and counters.gaps == len(gaps)
    assert sorted(set(seqs) | named) == list(range(1, max(seqs) + 1))
    assert not set(seqs) & named
    assert verify_chain(path) is None


def test_a_dead_log_process_is_a_sticky_failure(tmp_path: Path) -> None:
    log = DecisionLogProcess(tmp_path, stem="t")
    register_log_topics(log)
    log.write(REJECTED_TOPIC, rejected(0), time.time_ns())
    os.kill(log.pid, signal.SIGKILL)
    assert wait_for(lambda: bool(log.counters().failed), timeout=10)
    assert "log process" in log.counters().failed
    dropped = log.counters().dropped
    log.write(REJECTED_TOPIC, rejected(1), time.time_ns())  # never blocks, never raises
    assert log.counters().dropped == dropped + 1
    with pytest.raises(DecisionLogError, match="decision log failed"):
        log.close()


def test_signals_to_the_group_do_not_stop_the_log_process(tmp_path: Path) -> None:
    """Ctrl-C or systemd's SIGTERM reach the whole group: the log process waits for
    the gateway to close the log, so the shutdown fallback is still logged."""
    log = DecisionLogProcess(tmp_path, stem="t")
    register_log_topics(log)
    for signum in (signal.SIGINT, signal.SIGTERM):
        os.kill(log.pid, signum)
    time.sleep(0.2)
    assert alive(log.pid)
    log.write(REJECTED_TOPIC, rejected(0), time.time_ns())
    assert log.close().written == 2  # with the run's start record


def test_records_in_flight_when_the_log_process_dies_are_counted(tmp_path: Path) -> None:
    """kill -9 of the log process while records stream in (found in review: the records
    in the pipe and in its queue were neither written nor counted as dropped)."""
    log = DecisionLogProcess(tmp_path, stem="t")
    register_log_topics(log)
    issued = 0
    for i in range(20000):
        log.write(REJECTED_TOPIC, rejected(i), time.time_ns())
        issued += 1
        if i % 200 == 0:
            time.sleep(0.001)
        if i == 15000:
            os.kill(log.pid, signal.SIGKILL)
    assert wait_for(lambda: bool(log.counters().failed), timeout=10)
    with pytest.raises(DecisionLogError, match="decision log failed"):
        log.close()
    counters = log.counters()
    assert counters.written + counters.dropped >= issued  # every record accounted for


@pytest.mark.parametrize(
    ("tail", "closed"),
    [
        (b"", False),  # EOF: the gateway died
        (_CLOSE_FRAME[:10], False),  # died while writing its close frame
        (_CLOSE_FRAME, True),  # the gateway closed the run
    ],
    ids=["eof", "torn-close", "close"],
)
def test_the_log_process_ends_the_run_only_when_its_gateway_closed_it(
    tmp_path: Path, tail: bytes, closed: bool
) -> None:
    """Driven through its pipe as the gateway drives it: three records, then the tail.
    Only a whole close frame gives the run its end record; end of input without one
    (the gateway was killed) leaves a complete file that is not closed."""
    from datetime import UTC, datetime

    from roverguard.decisionlog import process as log_process

    init = log_process._Init(
        directory=str(tmp_path),
        stem="run",
        run_id="r1",
        started_utc=datetime.now(UTC).isoformat(),
        options={"library": "test"},
    )
    data = msgspec.msgpack.encode(init)
    stream = log_process._LENGTH.pack(len(data)) + data
    schema = msgspec.msgpack.encode(
        (REJECTED_TOPIC, "Rejected", envelope_schema(RejectedInputRecord))
    )
    stream += log_process._FRAME.pack(log_process._REGISTER, 0, len(schema), 0, 0) + schema
    for i in range(3):
        record = msgspec.json.encode(rejected(i))
        seq = i + 1  # seq 0: the start record, which the log process writes itself
        stream += log_process._FRAME.pack(log_process._RECORD, 0, len(record), seq, i) + record
    proc = subprocess.Popen(
        [sys.executable, "-m", "roverguard.decisionlog.process"],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
    )
    try:
        assert proc.stdin is not None
        proc.stdin.write(stream + tail)
        proc.stdin.close()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    broken, (end,) = verify_runs(tmp_path)
    assert broken is None and end.closed is closed
    assert end.last_seq == (4 if closed else 3) and end.metadata_chained
