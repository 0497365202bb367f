"""The decision log's own records: the envelope around every logged record, the gap
record, and the metadata keys written on every file.

Wire format (one MCAP message per logged record, JSON channel, JSON Schema)::

    {"seq":<int>,"link":"<64 hex chars>","record":<the record's msgspec.json bytes>}

The envelope is framed by hand, not encoded, so the bytes under ``record`` are exactly
the bytes the hash chain covers; a verifier rebuilds the framing from ``seq``, ``link``
and the raw record and refuses any message whose bytes differ.

Chain (one per run, across topics and rotated files, in the order written)::

    link[-1] = BLAKE2b-256(key, CHAIN_PERSON_PREFIX + run_id)
    link[i]  = BLAKE2b-256(key, link[i-1] || u64le(seq) || u64le(log_time_ns)
                                 || u32le(len(topic)) || topic || record bytes)

``key`` is empty for an unkeyed chain. ``log_time_ns`` is covered so a reordering of
MCAP log times is caught too. Seq 0 is the run's ``RunStartRecord`` (``START_TOPIC``):
the hashes of the MCAP metadata and attachments, which are outside the chain, so they
are chained through it (logs written before it existed start with the caller's first
record: their metadata is "not chained").

Schema evolution (old logs must still decode):
  * a key or field is only ever added, never renamed, retyped or removed;
  * ``LOG_FORMAT`` changes only when the framing or the chain formula changes, and
    readers keep accepting every earlier value they know;
  * ``GapRecord`` fields added later get defaults.
"""

from __future__ import annotations

from typing import Annotated, Generic, TypeVar

import msgspec

T = TypeVar("T")

# Sequence numbers: one counter per run, across all topics, starting at 0.
Seq = Annotated[int, msgspec.Meta(ge=0, description="sequence number within the run")]
# Hash-chain link as lowercase hex of a 32-byte BLAKE2b digest.
LinkHex = Annotated[
    str, msgspec.Meta(pattern="^[0-9a-f]{64}$", description="BLAKE2b-256 link, hex")
]

LOG_FORMAT = "roverguard-decision-log/1"
"""Value of ``META_FORMAT``; names the framing and the chain formula above."""

CHAIN_UNKEYED = "blake2b-256"
CHAIN_KEYED = "blake2b-256-keyed"
CHAIN_PERSON_PREFIX = b"roverguard/decision-log/1\x00"
"""Prefix of the genesis input, so a chain cannot be spliced onto another protocol's."""

GAP_TOPIC = "/roverguard/log/gap"
"""Reserved topic of ``GapRecord``; the writer registers it itself."""

START_TOPIC = "/roverguard/log/start"
"""Reserved topic of ``RunStartRecord``, the first record of a run (seq 0); the writer
registers and writes it itself."""

END_TOPIC = "/roverguard/log/end"
"""Reserved topic of ``RunEndRecord``, the last record of a run that closed; the writer
registers it itself."""

# Metadata record written first on every file: where the file sits in its run's chain.
META_LOG = "roverguard.log"
META_FORMAT = "format"
META_RUN_ID = "run_id"
META_FILE_INDEX = "file_index"
META_FILE_NAME = "file_name"
META_PREVIOUS_FILE = "previous_file"  # "" on file 0
META_PREVIOUS_LINK = "previous_link"  # genesis link on file 0
META_CHAIN = "chain"  # CHAIN_UNKEYED or CHAIN_KEYED
META_NEXT_SEQ = "next_seq"  # first seq this file can hold
META_STARTED_UTC = "run_started_utc"

META_RUN = "roverguard.run"
"""Second metadata record on every file: the caller's config and version strings,
kept apart from ``META_LOG`` so caller keys can never shadow chain keys."""


class Envelope(msgspec.Struct, Generic[T], frozen=True, forbid_unknown_fields=True):
    """One logged record as it appears on the wire; ``Envelope[R]`` gives a channel's
    JSON Schema, ``Envelope[msgspec.Raw]`` gives the exact record bytes to verify."""

    seq: Seq
    link: LinkHex
    record: T


class AttachmentDigest(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """One MCAP attachment of the run, by name and the sha256 of its bytes."""

    name: str
    sha256: str
    size: Annotated[int, msgspec.Meta(ge=0)]


class RunStartRecord(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The run's metadata and attachments, chained: written first (seq 0) on
    ``START_TOPIC``. MCAP metadata records and attachments are outside the hash chain;
    this record holds their hashes inside it, so a config rewritten in a log (a deleted
    ``max_state_age_s``, another ``eps`` or policy) or a swapped plan attachment fails
    verification. Every file of the run must carry exactly this metadata (``META_RUN``)
    and these attachments. A run without it was written before it existed: its metadata
    is not chained."""

    run_metadata_sha256: dict[str, str]
    """sha256 (hex) of the UTF-8 bytes of every ``META_RUN`` value, by key."""
    attachments: list[AttachmentDigest]
    """Every attachment every file carries, in the order written."""
    started_utc: str
    """When the run started, ISO 8601 UTC (``META_STARTED_UTC``)."""


class RunEndRecord(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The run closed: written last, on ``END_TOPIC``, and chained like every record.
    A run without it crashed, was killed, or had its log cut short (a truncated chain
    still verifies up to where it stops); a record after it was appended later."""

    records: Annotated[int, msgspec.Meta(ge=0)]
    """Records in the run before this one (every topic, gap records included)."""
    closed_utc: str
    """When the writer closed, ISO 8601 UTC."""


class GapRecord(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Sequence numbers the writer dropped because its queue was full.

    Written on ``GAP_TOPIC`` after the drops, with its own seq, so a reader that sees a
    hole in the numbering finds it explained later in the log, never silently.
    """

    missing: list[tuple[Seq, Seq]]
    """Inclusive ranges ``(first, last)`` of dropped seqs, ascending, non-overlapping."""
    count: Annotated[int, msgspec.Meta(ge=1)]
    """Number of seqs in ``missing``."""
    dropped_total: Annotated[int, msgspec.Meta(ge=1)]
    """Drops in the whole run so far, this record included."""

    def __post_init__(self) -> None:
        total = 0
        previous_last = -2
        for first, last in self.missing:
            if first > last or first <= previous_last + 1:
                raise ValueError(f"gap ranges must be ascending and disjoint, got {self.missing!r}")
            total += last - first + 1
            previous_last = last
        if total != self.count:
            raise ValueError(f"gap count {self.count} != {total} seqs in {self.missing!r}")

    def seqs(self) -> list[int]:
        """Every missing seq, expanded (for tests and audits of small gaps)."""
        return [s for first, last in self.missing for s in range(first, last + 1)]


class LogCounters(msgspec.Struct, frozen=True, kw_only=True):
    """Snapshot of the writer for a status display; counts since the writer started."""

    written: int  # records on disk (or in the open chunk), gap records included
    dropped: int  # records refused because the queue was full or the writer failed
    gaps: int  # gap records written
    queued: int  # records waiting for the writer thread
    bytes: int  # bytes in all files of this run, as of the last flush
    files: int  # files opened
    failed: str  # "" while healthy; the writer thread's error otherwise


# --- topic names -------------------------------------------------------------------

RECORD_KINDS = ("decision", "state", "setpoint", "plan", "rejected", "execution_limits")
"""The gateway's record topics. Since issue 15 each is namespaced by the vehicle,
``/<vehicle>/<kind>`` (a fleet's merged logs do not collide); logs written before carry
``/<kind>``. Readers accept both (``record_kind``)."""

_VEHICLE_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


def vehicle_topic(vehicle: str, kind: str) -> str:
    """The topic of ``kind`` records (a ``RECORD_KINDS`` name) for ``vehicle``."""
    return f"/{vehicle}/{kind}"


def record_kind(topic: str) -> str:
    """``/decision`` for ``/decision`` (the old name) and for ``/<vehicle>/decision``;
    likewise for every ``RECORD_KINDS``; any other topic is returned unchanged."""
    parts = topic.split("/")
    if len(parts) == 2 and parts[0] == "" and parts[1] in RECORD_KINDS:
        return topic
    if (
        len(parts) == 3
        and parts[0] == ""
        and parts[2] in RECORD_KINDS
        and parts[1]
        and set(parts[1]) <= _VEHICLE_CHARS
    ):
        return "/" + parts[2]
    return topic


def topic_vehicle(topic: str) -> str | None:
    """The vehicle a ``/<vehicle>/<kind>`` record topic names; None for the old names
    and for every other topic."""
    parts = topic.split("/")
    if len(parts) == 3 and record_kind(topic) != topic:
        return parts[1]
    return None


DERIVED_CHANNEL_KEY = "roverguard.derived"
"""MCAP channel metadata key of a derived channel (the Foxglove scene, decisionlog/scene.py):
plain JSON messages outside the hash chain, views of chained records that verify, the
audit and ``open_log`` skip. Hiding a chained record by relabelling its channel derived
cannot pass unnoticed: its seq would be missing from the chain, which verify reports."""


class SceneSource(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """What a log writer needs to add the Foxglove scene of a run (decisionlog/scene.py)
    beside its records: the vehicle, the model's eps, and which attachment is the plan
    (its file name, and "toml" or "json")."""

    vehicle: str
    eps: float
    plan_attachment: str
    plan_format: str = "toml"
    # Drawings a second, at most, of decisions and of states (LogConfig.scene_hz).
    max_hz: float = 20.0
