"""Helpers for log-tampering tests: copy an MCAP file record by record with mcap's own
Writer, letting a test change one kind of record on the way (a forged or damaged log)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

from mcap.records import Channel, DataEnd, Header, Message
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from roverguard.decisionlog.reading import open_log
from roverguard.schemas.records import DecisionRecord

MessageEdit = Callable[[Message], bytes | None]
"""The message's new data, or None to drop it."""
MetadataEdit = Callable[[str, dict[str, str]], dict[str, str]]
"""A metadata record's new map, from its name and a copy of its map."""
AttachmentEdit = Callable[[str, bytes], bytes]
"""An attachment's new data, from its name and data."""
ChannelMetadata = Callable[[Channel], dict[str, str]]
"""A channel's metadata in the copy (without this hook the copy's channels have none)."""
Finish = Callable[[Writer, dict[str, int]], None]
"""Called before the copy is finished, with the writer and the copy's channel ids by topic."""


def rewrite_mcap(
    src: Path,
    dst: Path,
    *,
    message: MessageEdit | None = None,
    metadata: MetadataEdit | None = None,
    attachment: AttachmentEdit | None = None,
    channel_metadata: ChannelMetadata | None = None,
    finish: Finish | None = None,
) -> None:
    """Write ``dst`` as a copy of ``src`` through mcap's Writer (so the copy is a
    well-formed file: indexes and CRCs are the writer's), each hook changing its kind of
    record; without hooks the records are copied as they are, up to the data end."""
    channels: dict[str, int] = {}
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout)
        for record in StreamReader(fin).records:
            kind = type(record).__name__
            if isinstance(record, Header):
                writer.start(record.profile, record.library)
            elif isinstance(record, DataEnd):
                break
            elif kind == "Schema":
                writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if channel_metadata is None:
                    channel_id = writer.register_channel(
                        record.topic, record.message_encoding, record.schema_id
                    )
                else:
                    channel_id = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        record.schema_id,
                        channel_metadata(record),
                    )
                channels[record.topic] = channel_id
            elif kind == "Metadata":
                entries = record.metadata
                if metadata is not None:
                    entries = metadata(record.name, dict(entries))
                writer.add_metadata(record.name, entries)
            elif kind == "Attachment":
                data = record.data
                if attachment is not None:
                    data = attachment(record.name, data)
                writer.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, data
                )
            elif isinstance(record, Message):
                message_data = record.data if message is None else message(record)
                if message_data is None:
                    continue
                writer.add_message(
                    record.channel_id, record.log_time, message_data, record.publish_time
                )
        if finish is not None:
            finish(writer, channels)
        writer.finish()


def logged_decisions(paths: Iterable[Path]) -> list[DecisionRecord]:
    """Every /decision record in the log files ``paths``, in order."""
    return [
        e.envelope.record
        for path in paths
        for e in open_log(path, {"/decision": DecisionRecord})
        if e.kind == "/decision"
    ]
