"""rmw_zenoh's wire format, for any program that talks to ROS 2 nodes over Zenoh.

Pure functions and small types, no sockets: the ROS 2 adapter (adapters/ros2_zenoh.py)
and the PX4 Zenoh adapter build on them. Read from ros2/rmw_zenoh ``docs/design.md``
(2feea92) and ``rmw_zenoh_cpp/src/detail/{liveliness_utils,qos,attachment_helpers}.cpp``
(the Jazzy/Rolling form, rmw_zenoh >= 0.2.4):

- **Data key** ``<domain>/<topic without its leading />/<pkg>::msg::dds_::<T>_/<hash>``,
  the hash ``RIHS01_<64 hex>`` (REP-2016) or ``TypeHashNotSupported`` (PX4 built
  without type hashes). Key expressions match exactly: a different hash, i.e. a
  different definition, never meets ours.
- **Payload** CDR with its 4-byte encapsulation header (``00 01 00 00`` little-endian).
  Decoding tolerates trailing bytes (PX4 appends padding; rosbags refuses more than 3).
- **Attachment** 33 bytes: int64 sequence number LE, int64 source timestamp LE (ns
  since the UNIX epoch), u8 16 (the GID's length, zenoh-ext's sequence prefix), the
  16-byte GID. rmw_zenoh's subscriptions drop samples without one.
- **GID** XXH3-128 of the entity's liveliness token, low 64 bits then high 64 bits, each
  little-endian.
- **Liveliness tokens** ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<ns>/<node>``
  and, for publishers and subscriptions, ``/<topic>/<type>/<hash>/<qos>``; ``/`` in a
  name becomes ``%``; the QoS string leaves out every value equal to rmw_zenoh's default
  (reliable, volatile, keep-last 42, infinite deadline/lifespan/lease, automatic).

Message definitions come from .msg files (``schemas/ros_msgs/<pkg>/msg/*.msg``, ROS 2
Jazzy) through rosbags: the RIHS01 hash is computed from them, never written down.
"""

from __future__ import annotations

import enum
import importlib.resources
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import xxhash
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

ROS_MSGS_RELEASE = "jazzy"
"""The ROS 2 release whose interface definitions schemas/ros_msgs/ holds."""

CDR_LE_HEADER = b"\x00\x01\x00\x00"
"""Encapsulation header of plain little-endian CDR (XCDR1), what rmw_zenoh sends."""
_CDR_HEADERS = {b"\x00\x00": False, b"\x00\x01": True}  # big-endian, little-endian

TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
"""The hash part of a key from a publisher built without type hashes (PX4's option)."""

GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
_ATTACHMENT = struct.Struct("<qqB16s")

LIVELINESS_PREFIX = "@ros2_lv"


class RosWireError(ValueError):
    """A payload, attachment, key or definition that does not follow the wire format."""


def bundled_msg_root() -> Path:
    """The .msg definitions shipped with roverguard (``<pkg>/msg/<Type>.msg``)."""
    return Path(str(importlib.resources.files("roverguard.schemas") / "ros_msgs"))


def _msg_files(root: Path) -> Iterable[tuple[str, Path]]:
    for path in sorted(root.glob("*/msg/*.msg")):
        yield f"{path.parent.parent.name}/msg/{path.stem}", path


class RosTypes:
    """Message types from .msg definitions: their RIHS01 hashes, DDS names and CDR.

    ``roots`` are folders laid out ``<pkg>/msg/<Type>.msg`` (ROS's share/ layout); the
    bundled Jazzy definitions are always loaded first, later roots add packages.
    """

    def __init__(self, *roots: Path | str, include_bundled: bool = True) -> None:
        self.store: Typestore = get_typestore(Stores.EMPTY)
        dirs = [bundled_msg_root()] if include_bundled else []
        dirs += [Path(root) for root in roots]
        found: dict[str, Any] = {}
        for root in dirs:
            if not root.is_dir():
                raise RosWireError(f"message definitions: {root} is not a folder")
            for name, path in _msg_files(root):
                try:
                    found.update(get_types_from_msg(path.read_text(encoding="utf-8"), name))
                except Exception as error:  # rosbags raises its own parse errors
                    raise RosWireError(f"message definition {path}: {error}") from error
        self.store.register(found)
        self._hashes: dict[str, str] = {}

    def _known(self, typename: str) -> None:
        if typename not in self.store.types:
            raise RosWireError(
                f"unknown message type {typename!r} (expected pkg/msg/Type, one of "
                f"{', '.join(sorted(self.store.types))})"
            )

    def type_hash(self, typename: str) -> str:
        """``RIHS01_<64 hex>`` of ``pkg/msg/Type`` (REP-2016), from its definition."""
        cached = self._hashes.get(typename)
        if cached is None:
            self._known(typename)
            try:
                cached = self.store.hash_rihs01(typename)
            except Exception as error:  # a referenced type that is not loaded
                raise RosWireError(f"type hash of {typename}: {error}") from error
            self._hashes[typename] = cached
        return cached

    def new(self, typename: str, **fields: Any) -> Any:
        """A message object (rosbags dataclass) of ``pkg/msg/Type``."""
        self._known(typename)
        return self.store.types[typename](**fields)

    def encode(self, message: Any, typename: str) -> bytes:
        """Little-endian CDR with its encapsulation header, as rmw_zenoh publishes."""
        self._known(typename)
        return bytes(self.store.serialize_cdr(message, typename, little_endian=True))

    def decode(self, payload: bytes | memoryview, typename: str) -> Any:
        """The message in ``payload`` (header + CDR); trailing bytes are ignored.

        Raises RosWireError naming the type and what is wrong.
        """
        self._known(typename)
        data = memoryview(payload)
        if len(data) < 4:
            raise RosWireError(f"{typename}: payload of {len(data)} bytes has no CDR header")
        little_endian = _CDR_HEADERS.get(bytes(data[:2]))
        if little_endian is None:
            raise RosWireError(
                f"{typename}: unsupported CDR encapsulation {bytes(data[:4]).hex(' ')} "
                "(expected 00 01 00 00, plain CDR)"
            )
        msgdef = self.store.get_msgdef(typename)
        func = msgdef.deserialize_cdr_le if little_endian else msgdef.deserialize_cdr_be
        try:
            # Called directly rather than through Typestore.deserialize_cdr: that one
            # refuses more than 3 trailing bytes, which PX4's payloads may carry.
            message, _ = func(data[4:], 0, msgdef.cls, self.store)
        except (struct.error, UnicodeDecodeError, ValueError, IndexError) as error:
            raise RosWireError(
                f"{typename}: payload of {len(data)} bytes does not decode: {error}"
            ) from error
        return message


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_`` (the type's name in keys and tokens)."""
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise RosWireError(f"type name {typename!r}: expected pkg/msg/Type")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def _check_topic(topic: str) -> str:
    if not topic.startswith("/") or topic.endswith("/") or "//" in topic or len(topic) < 2:
        raise RosWireError(f"topic {topic!r}: expected a fully qualified name such as /cmd_vel")
    if any(c in topic for c in "*$?#% "):
        raise RosWireError(f"topic {topic!r}: contains a character not allowed in a key")
    return topic


def topic_key(domain_id: int, topic: str, typename: str, type_hash: str | None) -> str:
    """The data key expression of ``topic``; ``type_hash`` None gives the
    ``TypeHashNotSupported`` form."""
    if domain_id < 0:
        raise RosWireError(f"domain id {domain_id}: expected >= 0")
    name = _check_topic(topic).strip("/")
    return f"{domain_id}/{name}/{dds_type_name(typename)}/{type_hash or TYPE_HASH_NOT_SUPPORTED}"


# -- attachment ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Attachment:
    """What rmw_zenoh attaches to every published sample."""

    sequence: int
    """Per-publisher sequence number, from 1."""
    timestamp_ns: int
    """Source timestamp, ns since the UNIX epoch."""
    gid: bytes
    """The publisher's 16-byte GID (``gid_of`` its liveliness token)."""

    def encode(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise RosWireError(f"attachment: GID of {len(self.gid)} bytes, expected 16")
        return _ATTACHMENT.pack(self.sequence, self.timestamp_ns, GID_SIZE, self.gid)

    @classmethod
    def decode(cls, data: bytes | memoryview | None) -> Attachment:
        if data is None:
            raise RosWireError("attachment: missing (rmw_zenoh sends one with every sample)")
        raw = bytes(data)
        if len(raw) != ATTACHMENT_SIZE:
            raise RosWireError(
                f"attachment: {len(raw)} bytes, expected {ATTACHMENT_SIZE} "
                "(int64 sequence, int64 timestamp, u8 16, 16-byte GID)"
            )
        sequence, timestamp_ns, gid_len, gid = _ATTACHMENT.unpack(raw)
        if gid_len != GID_SIZE:
            raise RosWireError(f"attachment: GID length byte {gid_len}, expected 16")
        return cls(sequence, timestamp_ns, gid)


def gid_of(liveliness_token: str) -> bytes:
    """The entity's GID: XXH3-128 of its token, low then high 64 bits, little-endian."""
    return xxhash.xxh3_128_intdigest(liveliness_token.encode()).to_bytes(16, "little")


# -- liveliness tokens -------------------------------------------------------------------
class EntityKind(enum.StrEnum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


class Reliability(enum.IntEnum):  # rmw_qos_reliability_policy_e
    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(enum.IntEnum):  # rmw_qos_durability_policy_e
    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(enum.IntEnum):  # rmw_qos_history_policy_e
    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


DEFAULT_DEPTH = 42
"""rmw_zenoh's depth for depth 0, and the default left out of the QoS string."""


@dataclass(frozen=True, slots=True)
class Qos:
    """The QoS an entity announces (deadline, lifespan and lease: infinite; liveliness:
    automatic -- the only values rmw_zenoh implements, left out of the string)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = DEFAULT_DEPTH

    def to_keyexpr(self) -> str:
        """rmw_zenoh's ``qos_to_keyexpr``: ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:lv,s,ns``
        with every default left empty."""
        rel = "" if self.reliability == Reliability.RELIABLE else str(int(self.reliability))
        dur = "" if self.durability == Durability.VOLATILE else str(int(self.durability))
        hist = "" if self.history == History.KEEP_LAST else str(int(self.history))
        depth = "" if self.depth == DEFAULT_DEPTH else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


def mangle(name: str) -> str:
    """rmw_zenoh's ``mangle_name``: each ``/`` becomes ``%``."""
    return name.replace("/", "%")


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A publisher's or subscription's topic, type and QoS, for its token."""

    topic: str
    typename: str
    type_hash: str | None
    qos: Qos = Qos()


@dataclass(frozen=True, slots=True)
class Entity:
    """One ROS 2 graph entity as rmw_zenoh announces it."""

    domain_id: int
    zid: str
    """The Zenoh session id as a string (``str(session.info.zid())``)."""
    node_id: int
    entity_id: int
    kind: EntityKind
    node_name: str
    namespace: str = "/"
    enclave: str = "/"
    endpoint: Endpoint | None = None

    def __post_init__(self) -> None:
        if self.kind in (EntityKind.NODE,) and self.endpoint is not None:
            raise RosWireError("a node's token carries no topic")
        if self.kind != EntityKind.NODE and self.endpoint is None:
            raise RosWireError(f"a {self.kind.name.lower()} token needs its topic")
        if not self.node_name or "/" in self.node_name:
            raise RosWireError(f"node name {self.node_name!r}: expected a plain name")
        if not self.namespace.startswith("/"):
            raise RosWireError(f"namespace {self.namespace!r}: expected to start with /")

    def token(self) -> str:
        parts = [
            LIVELINESS_PREFIX,
            str(self.domain_id),
            self.zid,
            str(self.node_id),
            str(self.entity_id),
            self.kind.value,
            mangle(self.enclave),
            mangle(self.namespace),
            mangle(self.node_name),
        ]
        if self.endpoint is not None:
            ep = self.endpoint
            parts += [
                mangle(_check_topic(ep.topic)),
                mangle(dds_type_name(ep.typename)),
                ep.type_hash or TYPE_HASH_NOT_SUPPORTED,
                ep.qos.to_keyexpr(),
            ]
        return "/".join(parts)

    def gid(self) -> bytes:
        return gid_of(self.token())


@dataclass(frozen=True, slots=True)
class ParsedToken:
    """The parts of a liveliness token (names demangled)."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: EntityKind
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: str | None = None


def parse_token(token: str) -> ParsedToken:
    """Split a liveliness token (as rmw_zenoh's ``Entity::make`` does)."""
    parts = token.split("/")
    if len(parts) < 9 or parts[0] != LIVELINESS_PREFIX or any(not p for p in parts):
        raise RosWireError(f"liveliness token {token!r}: expected @ros2_lv/ and 9 or 13 parts")
    try:
        kind = EntityKind(parts[5])
        domain_id = int(parts[1])
    except ValueError as error:
        raise RosWireError(f"liveliness token {token!r}: {error}") from error
    common = (
        domain_id,
        parts[2],
        parts[3],
        parts[4],
        kind,
        parts[6].replace("%", "/"),
        parts[7].replace("%", "/"),
        parts[8].replace("%", "/"),
    )
    if kind == EntityKind.NODE:
        if len(parts) != 9:
            raise RosWireError(f"liveliness token {token!r}: a node token has 9 parts")
        return ParsedToken(*common)
    if len(parts) != 13:
        raise RosWireError(f"liveliness token {token!r}: a {kind.name.lower()} token has 13 parts")
    return ParsedToken(
        *common,
        topic=parts[9].replace("%", "/"),
        dds_type=parts[10],
        type_hash=parts[11],
        qos=parts[12],
    )
