"""Reading decision logs back: open a log, list a run's files, detect torn files, verify
the hash chain of a run (keyed or not) and iterate its entries.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from roverguard.decisionlog.chain import (
    _ENVELOPE,
    _FOOTER_OPCODE,
    _FOOTER_RECORD_LEN,
    _MAGIC,
    _RECOVER_CMD,
    DecisionLogError,
    _check_key,
    _frame,
    chain_link,
    genesis_link,
    log_header,
    metadata_mismatch,
)
from roverguard.schemas.log import (
    DERIVED_CHANNEL_KEY,
    END_TOPIC,
    GAP_TOPIC,
    META_FILE_INDEX,
    META_FILE_NAME,
    META_NEXT_SEQ,
    META_PREVIOUS_FILE,
    META_PREVIOUS_LINK,
    META_RUN,
    META_RUN_ID,
    RECORD_KINDS,
    START_TOPIC,
    Envelope,
    GapRecord,
    RunEndRecord,
    RunStartRecord,
    record_kind,
)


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
        meta = log_header(path, metadata)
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
        meta = log_header(path, records)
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


def iter_entries(paths: Iterable[Path | str]) -> Iterator[LogEntry]:
    """``open_log`` over several files in order (a rotated run)."""
    for path in paths:
        yield from open_log(path)
