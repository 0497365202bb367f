"""Recovering a log torn by a crash: every complete record, re-chained into a new file."""

from __future__ import annotations

import os
from pathlib import Path

import msgspec
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer
from roverguard.decisionlog.chain import DecisionLogError
from roverguard.decisionlog.reading import (
    _RAW_ENVELOPE,
    RecoverReport,
    _scan,
    is_derived,
    is_torn,
)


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
