"""Decision log: round trip, schemas, sequence numbers, gaps, rotation, chain, crashes."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgspec
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Message
from mcap.writer import CompressionType, Writer
from mcaputil import rewrite_mcap
from roverguard.decisionlog.chain import DecisionLogError, chain_link
from roverguard.decisionlog.reading import RunEnd, is_torn, open_log, verify_chain, verify_runs
from roverguard.decisionlog.recover import recover
from roverguard.decisionlog.writer import DecisionLogWriter
from roverguard.schemas.log import END_TOPIC, GAP_TOPIC, META_LOG, START_TOPIC, GapRecord


class Verdict(msgspec.Struct, frozen=True):
    """A decision-like record for the writer: numbers and a string."""

    v: float
    w: float
    clause: str


# A second record type, on a topic of its own.
Tick = msgspec.defstruct("Tick", [("n", int)], frozen=True)


def make_writer(tmp_path: Path, **kwargs: object) -> DecisionLogWriter:
    options: dict[str, object] = {
        "stem": "run",
        "metadata": {"config": "speed=1.0", "version": "0.1.0"},
        "attachments": [("plan.toml", b"[plan]\nx = 1\n")],
    }
    options.update(kwargs)
    writer = DecisionLogWriter(tmp_path, **options)  # type: ignore[arg-type]
    writer.register("/verdict", Verdict)
    writer.register("/tick", Tick)
    return writer


def messages(
    path: Path, *, end: bool = False, start: bool = False
) -> list[tuple[str, dict[str, object], int]]:
    """(topic, decoded envelope, log_time) through mcap's own make_reader; without the
    run's end record (which, if there, must be last) unless ``end``, and without its start
    record (seq 0, which, if there, must be first) unless ``start``."""
    with open(path, "rb") as f:
        got = [
            (channel.topic, json.loads(message.data), message.log_time)
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False)
        ]
    ends = [i for i, (topic, _, _) in enumerate(got) if topic == END_TOPIC]
    assert ends in ([], [len(got) - 1])
    starts = [i for i, (topic, _, _) in enumerate(got) if topic == START_TOPIC]
    assert starts in ([], [0])
    got = got if end else got[: len(got) - len(ends)]
    return got if start else got[len(starts) :]


def copy_mcap(
    src: Path,
    dst: Path,
    alter_seq: int | None = None,
    drop_seq: int | None = None,
    append_tick: bool = False,
):
    """Rewrite a log with mcap's Writer, optionally altering or dropping one message, or
    appending a /tick record correctly chained after the last one (an unkeyed chain)."""
    last: tuple[int, bytes, int] | None = None  # seq, link, log_time of the last message

    def message(record: Message) -> bytes | None:
        nonlocal last
        seq = json.loads(record.data)["seq"]
        data = record.data
        if seq == drop_seq:
            return None
        if seq == alter_seq:
            data = data.replace(b'"v":', b'"v":1', 1)  # v=0.5 becomes v=10.5
            assert data != record.data
        envelope = json.loads(data)
        last = (envelope["seq"], bytes.fromhex(envelope["link"]), record.log_time)
        return data

    def finish(writer: Writer, channels: dict[str, int]) -> None:
        if append_tick:
            tick_channel = channels.get("/tick")
            assert last is not None and tick_channel is not None
            seq, time_ns, raw = last[0] + 1, last[2] + 1, b'{"n":99}'
            link = chain_link(last[1], seq, time_ns, "/tick", raw, b"")
            frame = b'{"seq":%d,"link":"%s","record":%s}' % (seq, link.hex().encode(), raw)
            writer.add_message(tick_channel, time_ns, frame, time_ns)

    rewrite_mcap(src, dst, message=message, finish=finish)


def test_round_trip_through_make_reader(tmp_path: Path) -> None:
    writer = make_writer(tmp_path)
    seqs = [
        writer.write("/verdict", Verdict(v=0.5 * i, w=-0.1, clause="3"), 1000 + i)
        for i in range(50)
    ]
    seqs.append(writer.write("/tick", Tick(n=7), 2000))
    counters = writer.close()
    assert seqs == list(range(1, 52))  # seq 0 is the run's start record
    assert counters.written == 52 and counters.dropped == 0 and counters.files == 1
    (path,) = writer.paths
    assert path.name.startswith("run-") and path.name.endswith("-0000.mcap")
    got = messages(path)
    assert [env["seq"] for _, env, _ in got] == list(range(1, 52))
    assert got[3][0] == "/verdict" and got[3][1]["record"] == {"v": 1.5, "w": -0.1, "clause": "3"}
    assert got[3][2] == 1003
    assert got[-1][0] == "/tick" and got[-1][1]["record"] == {"n": 7}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = [(a.name, a.data) for a in reader.iter_attachments()]
    assert meta["roverguard.run"] == {"config": "speed=1.0", "version": "0.1.0"}
    assert meta[META_LOG]["file_index"] == "0" and meta[META_LOG]["previous_file"] == ""
    assert attachments == [("plan.toml", b"[plan]\nx = 1\n")]
    decoded = list(open_log(path, {"/verdict": Verdict}))
    assert decoded[0].topic == START_TOPIC and decoded[0].seq == 0
    topic, seq, log_time, envelope = decoded[4]
    assert (topic, seq, log_time) == ("/verdict", 4, 1003)
    assert envelope.record == Verdict(v=1.5, w=-0.1, clause="3")
    assert decoded[-2].envelope.record == {"n": 7}
    assert decoded[-1].topic == END_TOPIC and decoded[-1].seq == 52  # the run closed
    assert decoded[-1].envelope.record["records"] == 52
    assert verify_runs(path) == (None, [RunEnd(writer.run_id, 52, True, metadata_chained=True)])


def test_channels_are_json_with_valid_json_schemas(tmp_path: Path) -> None:
    writer = make_writer(tmp_path)
    writer.write("/verdict", Verdict(v=1.0, w=2.0, clause="1"), 1)
    writer.close()
    with open(writer.paths[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert set(by_topic) == {"/verdict", "/tick", GAP_TOPIC, END_TOPIC, START_TOPIC}
    for channel in by_topic.values():
        assert channel.message_encoding == "json"
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema"
        body = json.loads(schema.data)
        assert body["type"] == "object" and "$ref" not in body
        assert body["required"] == ["seq", "link", "record"]
        ref = body["properties"]["record"]["$ref"]
        assert ref.startswith("#/$defs/") and ref.split("/")[-1] in body["$defs"]
    verdict = json.loads(summary.schemas[by_topic["/verdict"].schema_id].data)
    assert verdict["$defs"]["Verdict"] == msgspec.json.schema(Verdict)["$defs"]["Verdict"]
    # every message carries exactly the schema's properties
    (_, envelope, _) = messages(writer.paths[0])[0]
    assert set(envelope) == set(verdict["properties"])
    assert set(envelope["record"]) == set(verdict["$defs"]["Verdict"]["required"])


def test_write_rejects_unregistered_topic_wrong_type_and_unfrozen(tmp_path: Path) -> None:
    class Loose(msgspec.Struct):
        x: int

    writer = make_writer(tmp_path)
    with pytest.raises(DecisionLogError, match="'/nope' is not registered"):
        writer.write("/nope", Tick(n=1), 0)
    with pytest.raises(DecisionLogError, match="expects Verdict, got Tick"):
        writer.write("/verdict", Tick(n=1), 0)
    with pytest.raises(DecisionLogError, match=r"must be a frozen msgspec\.Struct"):
        writer.register("/loose", Loose)
    writer.close()
    with pytest.raises(DecisionLogError, match="closed log"):
        writer.write("/tick", Tick(n=1), 0)


def test_sequence_numbers_contiguous_across_threads(tmp_path: Path) -> None:
    writer = make_writer(tmp_path)

    def burst(topic: str) -> None:
        for i in range(500):
            if topic == "/tick":
                writer.write(topic, Tick(n=i), i)
            else:
                writer.write(topic, Verdict(v=i, w=0.0, clause="2"), i)

    threads = [threading.Thread(target=burst, args=(t,)) for t in ("/tick", "/verdict") * 2]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    writer.close()
    seqs = [env["seq"] for _, env, _ in messages(writer.paths[0])]
    assert seqs == list(range(1, 2001))  # file order is seq order
    assert verify_chain(writer.paths[0]) is None


def test_overflow_writes_gap_record_with_exact_missing_seqs(tmp_path: Path) -> None:
    writer = make_writer(tmp_path, queue_limit=5)
    deadline = time.monotonic() + 5
    while writer.counters().written < 1 and time.monotonic() < deadline:
        time.sleep(0.001)  # the start record (seq 0) is written before the pause
    release = threading.Event()
    original = writer._write_item

    def paused(item, **options):  # type: ignore[no-untyped-def]
        release.wait(10)
        original(item, **options)

    writer._write_item = paused  # type: ignore[method-assign]
    assert writer.write("/tick", Tick(n=0), 0) == 1  # seq 0 is the start record
    while writer.counters().queued and time.monotonic() < deadline:
        time.sleep(0.001)  # writer thread holds seq 1, paused
    for n in range(1, 9):
        writer.write("/tick", Tick(n=n), n)  # seqs 2..6 fit, 7..9 are dropped
    assert writer.counters().dropped == 3
    release.set()
    while writer.counters().queued and time.monotonic() < deadline:
        time.sleep(0.001)  # let the writer catch up, else the tiny queue drops again
    for n in range(9, 12):
        writer.write("/tick", Tick(n=n), n)
    counters = writer.close()
    assert counters.dropped == 3 and counters.gaps == 1
    got = messages(writer.paths[0])
    gaps = [
        msgspec.convert(env["record"], GapRecord) for topic, env, _ in got if topic == GAP_TOPIC
    ]
    assert gaps == [GapRecord(missing=[(7, 9)], count=3, dropped_total=3)]
    assert gaps[0].seqs() == [7, 8, 9]
    seqs = [env["seq"] for _, env, _ in got]
    assert seqs == sorted(seqs)
    # the start record, 12 writes and the gap's own seq
    assert sorted([0, *seqs, 7, 8, 9]) == list(range(14))
    assert verify_chain(writer.paths[0]) is None  # the hole is declared


def test_gap_pending_at_close_is_written(tmp_path: Path) -> None:
    writer = make_writer(tmp_path, queue_limit=1)
    for n in range(2000):
        writer.write("/tick", Tick(n=n), n)
    counters = writer.close()
    got = messages(writer.paths[0])
    written = {env["seq"] for topic, env, _ in got if topic != GAP_TOPIC}
    # A gap record takes a seq of its own (mid-stream when the queue drains, else at close).
    gap_seqs = {env["seq"] for topic, env, _ in got if topic == GAP_TOPIC}
    declared = set()
    for topic, env, _ in got:
        if topic == GAP_TOPIC:
            declared |= set(msgspec.convert(env["record"], GapRecord).seqs())
    assert counters.dropped == len(declared) > 0
    assert len(written) + len(declared) == 2000
    assert written | declared | gap_seqs == set(range(1, 2001 + len(gap_seqs)))
    assert not written & declared and not gap_seqs & (written | declared)
    assert verify_chain(writer.paths[0]) is None


def test_size_rotation_chains_end_to_end(tmp_path: Path) -> None:
    writer = make_writer(tmp_path, rotate_bytes=8192)
    for i in range(3000):
        writer.write("/verdict", Verdict(v=i * 0.001, w=float(i), clause=str(i % 7)), i)
    counters = writer.close()
    paths = writer.paths
    assert len(paths) >= 3 and counters.files == len(paths)
    assert [p.name[-10:] for p in paths] == [f"-{i:04d}.mcap" for i in range(len(paths))]
    seqs = [env["seq"] for p in paths for _, env, _ in messages(p)]
    assert seqs == list(range(1, 3001))
    for previous, path in itertools.pairwise(paths):
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}[META_LOG]
            assert [a.name for a in reader.iter_attachments()] == ["plan.toml"]
        assert meta["previous_file"] == previous.name
        assert meta["previous_link"] == messages(previous)[-1][1]["link"]
        assert os.path.getsize(path) < 8192 * 2
    assert verify_chain(paths) is None
    assert verify_chain(tmp_path) is None  # a directory verifies in name order
    # a missing middle file is caught at the next file
    broken = verify_chain([paths[0], paths[2]])
    assert broken is not None and broken.file == str(paths[2])
    assert "does not continue" in broken.reason


def test_time_rotation(tmp_path: Path) -> None:
    writer = make_writer(tmp_path, rotate_seconds=0.25)
    for i in range(60):
        writer.write("/tick", Tick(n=i), i)
        time.sleep(0.01)
    writer.close()
    assert len(writer.paths) >= 2
    assert verify_chain(writer.paths) is None


def test_altered_record_breaks_chain_at_that_seq(tmp_path: Path) -> None:
    writer = make_writer(tmp_path)
    for i in range(100):
        writer.write("/verdict", Verdict(v=0.5, w=float(i), clause="4"), i)
    writer.close()
    tampered = tmp_path / "tampered.mcap"
    copy_mcap(writer.paths[0], tampered, alter_seq=42)
    assert messages(tampered, start=True)[42][1]["record"]["v"] == 10.5
    broken = verify_chain(tampered)
    assert broken is not None
    assert (broken.seq, broken.topic, broken.position) == (42, "/verdict", 42)
    assert broken.reason.startswith("link does not match the record")
    assert "seq 42" in str(broken)
    # an untouched copy verifies, so the break is the alteration and not the copying
    clean = tmp_path / "clean.mcap"
    copy_mcap(writer.paths[0], clean)
    assert verify_chain(clean) is None


def test_removed_record_is_an_undeclared_hole(tmp_path: Path) -> None:
    writer = make_writer(tmp_path)
    for i in range(20):
        writer.write("/tick", Tick(n=i), i)
    writer.close()
    cut = tmp_path / "cut.mcap"
    copy_mcap(writer.paths[0], cut, drop_seq=7)
    broken = verify_chain(cut)
    assert broken is not None and broken.seq == 8  # seq 8's link no longer follows
    assert broken.reason.startswith("link does not match the record")


def test_keyed_chain_needs_the_right_key(tmp_path: Path) -> None:
    key = b"k" * 32
    writer = make_writer(tmp_path, hmac_key=key)
    for i in range(10):
        writer.write("/tick", Tick(n=i), i)
    writer.close()
    path = writer.paths[0]
    assert verify_chain(path, hmac_key=key) is None
    for wrong in (b"x" * 32, None):
        broken = verify_chain(path, hmac_key=wrong)
        assert broken is not None and broken.file == str(path)
        assert (broken.seq, broken.topic, broken.position) == (0, START_TOPIC, 0)
    with pytest.raises(DecisionLogError, match="1-64 bytes"):
        verify_chain(path, hmac_key=b"")


def test_torn_file_is_recognised_and_recovered(tmp_path: Path) -> None:
    writer = make_writer(tmp_path, flush_interval_s=0.01)
    for i in range(300):
        writer.write("/tick", Tick(n=i), i)
        time.sleep(0.001)  # spread over many chunks, so a cut leaves whole ones
    writer.close()
    whole = writer.paths[0]
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(whole.read_bytes()[: os.path.getsize(whole) * 2 // 3])
    assert is_torn(torn) and not is_torn(whole)
    with pytest.raises(DecisionLogError, match=r"torn\.mcap.*roverguard recover .*torn\.mcap"):
        list(open_log(torn))
    report = recover(torn, tmp_path / "fixed.mcap")
    assert report.torn and report.records > 0 and report.stopped_by
    assert report.first_seq == 0 and report.last_seq == report.records - 1
    assert report.metadata == 2 and report.attachments == 1
    assert not is_torn(report.output)
    assert verify_chain(report.output) is None
    with pytest.raises(DecisionLogError, match="must differ"):
        recover(torn, torn)


CHILD = textwrap.dedent(
    """
    import sys, time, msgspec
    from pathlib import Path
    from roverguard.decisionlog.writer import DecisionLogWriter

    class Decision(msgspec.Struct, frozen=True):
        t: float
        fields: dict[str, float]
        notes: list[str]

    w = DecisionLogWriter(Path(sys.argv[1]), stem="crash", metadata={"k": "v"},
                          attachments=[("plan.toml", b"p")])
    w.register("/decision", Decision)
    print("ready", flush=True)
    start = time.monotonic()
    i = 0
    while True:
        d = Decision(t=i * 1e-3, fields={f"f{k}": k * 0.5 for k in range(12)},
                     notes=["clause 3", "admissible"])
        seq = w.write("/decision", d, time.time_ns())
        print(seq, time.monotonic(), flush=True)
        i += 1
        time.sleep(max(0.0, start + i * 1e-3 - time.monotonic()))
    """
)


@pytest.mark.slow
def test_kill_9_loses_at_most_the_last_second(tmp_path: Path) -> None:
    out_path = tmp_path / "child.out"
    log_dir = tmp_path / "log"
    log_dir.mkdir()
    with open(out_path, "w") as out:
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(log_dir)], stdout=out, stderr=subprocess.PIPE
        )
    try:
        deadline = time.monotonic() + 20
        while "ready" not in out_path.read_text() and time.monotonic() < deadline:
            assert child.poll() is None, child.stderr.read() if child.stderr else ""
            time.sleep(0.01)
        time.sleep(1.5)
        killed_at = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(10)
    enqueued = [
        (int(seq), float(t))
        for seq, t in (line.split() for line in out_path.read_text().splitlines()[1:])
        if t.replace(".", "").isdigit()
    ]
    assert len(enqueued) > 1000  # ~1000/s for 1.5 s
    (torn,) = log_dir.glob("crash-*.mcap")
    assert is_torn(torn)
    with open(torn, "rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    report = recover(torn, tmp_path / "recovered.mcap")
    seqs = [env["seq"] for _, env, _ in messages(report.output, start=True)]
    assert seqs == list(range(len(seqs)))
    must_have = [seq for seq, t in enqueued if t < killed_at - 1.0]
    assert must_have and set(must_have) <= set(seqs)
    assert report.last_seq == seqs[-1] and report.attachments == 1
    assert verify_chain(report.output) is None
    lost = [t for seq, t in enqueued if seq > seqs[-1]]
    window = killed_at - min(lost) if lost else 0.0
    print(f"kill -9 loss window: {window * 1e3:.0f} ms ({len(lost)} records)")
    assert window < 1.0


def test_a_damaged_chunk_mid_file_is_found_not_hidden(tmp_path: Path) -> None:
    """One flipped byte inside the third chunk of a complete file (found in review: verify
    said "chain intact" after 15 of 400 records, open_log yielded those 15, recover said
    nothing): verify names the damage, open_log refuses the file, recover says where it
    stopped."""
    import struct

    writer = make_writer(tmp_path, chunk_bytes=2048, compression=CompressionType.NONE)
    for n in range(400):
        writer.write("/tick", Tick(n), 1_000 + n)
    writer.close()
    (path,) = writer.paths
    data = bytearray(path.read_bytes())
    position, chunks = 8, []
    while data[position] != 0x0F:  # to DataEnd, one record at a time (opcode, length)
        (length,) = struct.unpack_from("<Q", data, position + 1)
        if data[position] == 0x06:
            chunks.append((position, position + 9 + length))
        position += 9 + length
    start, end = chunks[2]
    data[(start + end) // 2] ^= 0x55
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))

    broken = verify_chain(damaged)
    assert broken is not None and "the file is damaged" in broken.reason
    with pytest.raises(DecisionLogError, match="the file is damaged"):
        list(open_log(damaged))
    report = recover(damaged, tmp_path / "out.mcap")
    assert report.stopped_by and report.records < 400


def test_verify_a_lone_later_file_and_a_directory_of_two_runs(tmp_path: Path) -> None:
    """Found in review: a lone rotated file (index > 0) failed with "seqs 0..N missing",
    and a directory holding two runs (a restart) with "file 0 follows another file"."""
    first = make_writer(tmp_path, rotate_bytes=4096, chunk_bytes=1024)
    for n in range(600):
        first.write("/tick", Tick(n), 1_000 + n)
    first.close()
    assert len(first.paths) >= 2
    assert verify_chain(first.paths[1]) is None  # checked from its own metadata
    second = make_writer(tmp_path)  # a restart: a new run in the same directory
    for n in range(10):
        second.write("/tick", Tick(n), 2_000 + n)
    second.close()
    assert verify_chain(tmp_path) is None
    # Each run is still checked whole: a file missing from the middle of the first run
    # breaks it.
    if len(first.paths) >= 3:
        first.paths[1].unlink()
        broken = verify_chain(tmp_path)
        assert broken is not None and "does not continue" in broken.reason


def test_a_closed_run_ends_with_its_end_record_and_a_cut_one_does_not(tmp_path: Path) -> None:
    """The chain verifies up to wherever a log stops, so a log cut short looked whole
    (found in review). A run that closed ends with a chained end record; without it
    verify_runs says the run was not closed, and a record after it is a break."""
    writer = make_writer(tmp_path)
    for n in range(20):
        writer.write("/tick", Tick(n=n), n)
    writer.close()
    (path,) = writer.paths
    assert verify_runs(path) == (
        None,
        [RunEnd(writer.run_id, 21, closed=True, metadata_chained=True)],
    )

    cut = tmp_path / "cut" / "cut.mcap"
    cut.parent.mkdir()
    copy_mcap(path, cut, drop_seq=21)  # the end record, as a truncation would lose it
    broken, ends = verify_runs(cut)
    assert broken is None
    assert ends == [RunEnd(writer.run_id, 20, closed=False, metadata_chained=True)]
    assert "not closed" in str(ends[0])

    appended = tmp_path / "appended" / "appended.mcap"
    appended.parent.mkdir()
    copy_mcap(path, appended, append_tick=True)
    broken, ends = verify_runs(appended)
    assert broken is not None and broken.seq == 22 and "after the run's end" in broken.reason
    # appended to the cut copy instead (no end record), the same record is just the next
    copy_mcap(cut, appended, append_tick=True)
    assert verify_runs(appended)[0] is None


def test_a_rotated_run_missing_its_first_files_is_not_whole(tmp_path: Path) -> None:
    """A lone later file verifies from the link its metadata stores, so files cut from
    the front of a run went unnoticed (found in review, keyed chain included): the end
    record counts the run's records, and a run that does not start at file 0 or holds
    fewer is not reported closed."""
    key = b"k" * 32
    writer = make_writer(tmp_path, rotate_bytes=4096, hmac_key=key)
    for n in range(200):
        writer.write("/tick", Tick(n=n), n)
    writer.close()
    assert len(writer.paths) >= 3
    assert verify_runs(tmp_path, hmac_key=key)[1][0].closed
    for path in writer.paths[:2]:
        path.unlink()
    broken, (end,) = verify_runs(tmp_path, hmac_key=key)
    assert broken is None and not end.closed and end.start_missing
    assert "not whole" in str(end)


def test_closing_never_rotates_in_an_empty_last_file(tmp_path: Path) -> None:
    """The final gap and end records do not trigger a size rotation (found in review:
    an empty last file, which verified alone as "not closed")."""
    for count in range(1, 90, 3):
        directory = tmp_path / f"c{count}"
        directory.mkdir()
        writer = make_writer(directory, rotate_bytes=4096, flush_interval_s=100.0)
        for n in range(count):
            writer.write("/tick", Tick(n=n), n)
        writer.close()
        last = list(open_log(writer.paths[-1]))
        assert last and last[-1].topic == END_TOPIC, (count, len(writer.paths))


# ------------------------------------------------------------------ the start record


def _rewrite_metadata(src: Path, dst: Path, edit: object, attachment: object = None) -> None:
    """A copy of ``src`` with its run metadata passed through ``edit(dict) -> dict`` and
    its attachments through ``attachment(name, data) -> data`` (messages unchanged)."""
    rewrite_mcap(
        src,
        dst,
        metadata=lambda name, entries: edit(entries) if name == "roverguard.run" else entries,  # type: ignore[operator]
        attachment=attachment,  # type: ignore[arg-type]
    )


CONFIG = {
    "plan": "rect.toml",
    "engine": {
        "vehicle": "r1",
        "params": {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0},
        "max_state_age_s": 0.05,
        "fallback_policy": "brake",
    },
}


@pytest.mark.parametrize(
    "change",
    ["delete max_state_age_s", "change eps", "change the policy", "add a key", "drop the config"],
)
def test_rewriting_the_config_fails_verification(tmp_path: Path, change: str) -> None:
    """The run metadata (the gateway's config) is outside the chain; the start record
    holds its hashes inside it, so any rewrite of it is a broken chain."""
    writer = make_writer(tmp_path, metadata={"config": json.dumps(CONFIG), "version": "1"})
    for i in range(10):
        writer.write("/tick", Tick(n=i), i)
    writer.close()
    (path,) = writer.paths
    assert verify_runs(path) == (None, [RunEnd(writer.run_id, 11, True, metadata_chained=True)])

    def edit(metadata: dict[str, str]) -> dict[str, str]:
        config = json.loads(metadata["config"])
        if change == "delete max_state_age_s":
            del config["engine"]["max_state_age_s"]
        elif change == "change eps":
            config["engine"]["params"]["eps"] = 0.5
        elif change == "change the policy":
            config["engine"]["fallback_policy"] = "project"
        elif change == "add a key":
            return {**metadata, "note": "harmless?"}
        else:
            return {"version": metadata["version"]}
        return {**metadata, "config": json.dumps(config)}

    rewritten = tmp_path / "rewritten" / "r.mcap"
    rewritten.parent.mkdir()
    _rewrite_metadata(path, rewritten, edit)
    broken = verify_chain(rewritten)
    assert broken is not None and broken.topic == START_TOPIC and broken.seq == 0
    assert "metadata not as chained" in broken.reason
    assert ("'note' was added" if change == "add a key" else "'config'") in broken.reason
    # an unchanged copy verifies: the break is the rewrite, not the copying
    same = tmp_path / "same" / "s.mcap"
    same.parent.mkdir()
    _rewrite_metadata(path, same, lambda metadata: metadata)
    assert verify_chain(same) is None


def test_a_swapped_attachment_fails_verification(tmp_path: Path) -> None:
    writer = make_writer(tmp_path, rotate_bytes=4096)
    for i in range(300):
        writer.write("/tick", Tick(n=i), i)
    writer.close()
    assert len(writer.paths) >= 2
    assert verify_chain(writer.paths) is None
    # the plan swapped in a later file only: each file is checked against the start record
    later = tmp_path / "swapped" / writer.paths[1].name
    later.parent.mkdir()
    _rewrite_metadata(writer.paths[1], later, lambda m: m, lambda name, data: b"x = 2\n")
    broken = verify_chain([writer.paths[0], later, *writer.paths[2:]])
    assert broken is not None and broken.file == str(later)
    assert "attachments" in broken.reason


def test_a_log_without_a_start_record_reads_as_metadata_not_chained(tmp_path: Path) -> None:
    """A log written before start records existed: its chain starts with the caller's
    first record at seq 0. It still verifies and reads; its metadata is not chained."""
    from roverguard.decisionlog.chain import genesis_link

    path = tmp_path / "old.mcap"
    run_id = "old-run"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start("", "old roverguard")
        writer.add_metadata(
            META_LOG,
            {
                "format": "roverguard-decision-log/1",
                "run_id": run_id,
                "file_index": "0",
                "file_name": path.name,
                "previous_file": "",
                "previous_link": genesis_link(run_id).hex(),
                "chain": "blake2b-256",
                "next_seq": "0",
                "run_started_utc": "2025-01-01T00:00:00+00:00",
            },
        )
        writer.add_metadata("roverguard.run", {"config": json.dumps(CONFIG)})
        schema = writer.register_schema("Tick", "jsonschema", b"{}")
        channel = writer.register_channel("/tick", "json", schema)
        link = genesis_link(run_id)
        for seq in range(5):
            raw = b'{"n":%d}' % seq
            link = chain_link(link, seq, seq, "/tick", raw, b"")
            frame = b'{"seq":%d,"link":"%s","record":%s}' % (seq, link.hex().encode(), raw)
            writer.add_message(channel, seq, frame, seq)
        writer.finish()
    broken, (end,) = verify_runs(path)
    assert broken is None and not end.metadata_chained and not end.closed
    assert "metadata not chained" in str(end)
    assert [e.seq for e in open_log(path)] == list(range(5))
