"""rmw_zenoh's wire format (adapters/ros_wire.py) against upstream facts.

Expected values come from outside roverguard: the hashes and tokens printed in
ros2/rmw_zenoh docs/design.md (2feea92) and by ``ros2 topic info -v`` on Jazzy, the CDR
bytes built by hand from the .msg field order with struct.pack (XCDR1 alignment:
each primitive aligned to its size, counted from after the 4-byte header).
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
import xxhash
from roverguard.adapters import ros_wire as rw

TYPES = rw.RosTypes()

# Full RIHS01 hashes: design.md (String) and Jazzy's `ros2 topic info -v` (the others).
UPSTREAM_HASHES = {
    "std_msgs/msg/String": "df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "geometry_msgs/msg/Twist": "9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistStamped": (
        "5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    ),
    "nav_msgs/msg/Odometry": "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/Vector3": "cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
    "builtin_interfaces/msg/Time": (
        "b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"
    ),
    "geometry_msgs/msg/Pose": "d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/TwistWithCovariance": (
        "49f574f033f095d8b6cd1beaca5ca7925e296e84af1716d16c89d38b059c8c18"
    ),
}


@pytest.mark.parametrize("typename", sorted(UPSTREAM_HASHES))
def test_type_hash_matches_upstream(typename: str) -> None:
    assert TYPES.type_hash(typename) == "RIHS01_" + UPSTREAM_HASHES[typename]


def test_renamed_field_changes_the_hash(tmp_path) -> None:
    (tmp_path / "demo_msgs" / "msg").mkdir(parents=True)
    (tmp_path / "demo_msgs" / "msg" / "A.msg").write_text("float64 x\n")
    (tmp_path / "demo_msgs" / "msg" / "B.msg").write_text("float64 y\n")
    types = rw.RosTypes(tmp_path)
    assert types.type_hash("demo_msgs/msg/A") != types.type_hash("demo_msgs/msg/B")


def test_key_expressions_of_design_md() -> None:
    string_hash = TYPES.type_hash("std_msgs/msg/String")
    assert (
        rw.topic_key(0, "/chatter", "std_msgs/msg/String", string_hash)
        == "0/chatter/std_msgs::msg::dds_::String_/RIHS01_"
        "df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    assert rw.topic_key(0, "/robot1/chatter", "std_msgs/msg/String", string_hash).startswith(
        "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74"
    )
    assert (
        rw.topic_key(2, "/fmu/in/x", "px4_msgs/msg/VehicleCommand", None)
        == "2/fmu/in/x/px4_msgs::msg::dds_::VehicleCommand_/TypeHashNotSupported"
    )
    for bad in ("cmd_vel", "/cmd_vel/", "//a", "/a*", "/"):
        with pytest.raises(rw.RosWireError, match="topic"):
            rw.topic_key(0, bad, "std_msgs/msg/String", None)


def _string(text: str, pos: int) -> tuple[bytes, int]:
    """A CDR string at offset ``pos`` (4-aligned length incl. NUL, then the bytes)."""
    pad = b"\x00" * (-pos % 4)
    raw = text.encode() + b"\x00"
    return pad + struct.pack("<I", len(raw)) + raw, pos + len(pad) + 4 + len(raw)


def _align8(pos: int) -> tuple[bytes, int]:
    return b"\x00" * (-pos % 8), pos + (-pos % 8)


def test_twist_cdr_byte_for_byte() -> None:
    expected = rw.CDR_LE_HEADER + struct.pack("<6d", 0.5, 0.0, 0.0, 0.0, 0.0, -0.25)
    assert len(expected) == 52
    twist = TYPES.new(
        "geometry_msgs/msg/Twist",
        linear=TYPES.new("geometry_msgs/msg/Vector3", x=0.5, y=0.0, z=0.0),
        angular=TYPES.new("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=-0.25),
    )
    assert TYPES.encode(twist, "geometry_msgs/msg/Twist") == expected
    back = TYPES.decode(expected, "geometry_msgs/msg/Twist")
    assert (back.linear.x, back.angular.z) == (0.5, -0.25)


def _header(sec: int, nanosec: int, frame: str) -> tuple[bytes, int]:
    head = struct.pack("<iI", sec, nanosec)
    frame_bytes, pos = _string(frame, 8)
    return head + frame_bytes, pos


def test_twist_stamped_cdr_byte_for_byte() -> None:
    body, pos = _header(1700000000, 250_000_000, "base_link")
    pad, pos = _align8(pos)
    body += pad + struct.pack("<6d", 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    expected = rw.CDR_LE_HEADER + body
    assert len(expected) == 76
    vec = TYPES.store.types["geometry_msgs/msg/Vector3"]
    msg = TYPES.new(
        "geometry_msgs/msg/TwistStamped",
        header=TYPES.new(
            "std_msgs/msg/Header",
            stamp=TYPES.new("builtin_interfaces/msg/Time", sec=1700000000, nanosec=250_000_000),
            frame_id="base_link",
        ),
        twist=TYPES.new(
            "geometry_msgs/msg/Twist", linear=vec(1.0, 2.0, 3.0), angular=vec(4.0, 5.0, 6.0)
        ),
    )
    assert TYPES.encode(msg, "geometry_msgs/msg/TwistStamped") == expected
    back = TYPES.decode(expected, "geometry_msgs/msg/TwistStamped")
    assert back.header.frame_id == "base_link" and back.twist.angular.z == 6.0


def odometry_vector() -> bytes:
    """Odometry{stamp 12.5 s, frame odom, child base_link, pose, twist, covariances}."""
    body, pos = _header(12, 500_000_000, "odom")
    child, pos = _string("base_link", pos)
    body += child
    pad, pos = _align8(pos)
    pose_cov = [float(i) for i in range(36)]
    twist_cov = [-float(i) for i in range(36)]
    body += pad + struct.pack(
        "<3d4d", 1.5, -2.0, 0.0, 0.0, 0.0, 0.38268343236508984, 0.9238795325112867
    )
    body += struct.pack("<36d", *pose_cov)
    body += struct.pack("<6d", 0.7, 0.0, 0.0, 0.0, 0.0, 0.1)
    body += struct.pack("<36d", *twist_cov)
    return rw.CDR_LE_HEADER + body


def test_odometry_cdr_byte_for_byte() -> None:
    expected = odometry_vector()
    assert len(expected) == 724
    T = TYPES.store.types
    msg = TYPES.new(
        "nav_msgs/msg/Odometry",
        header=T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](12, 500_000_000), "odom"),
        child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            T["geometry_msgs/msg/Pose"](
                T["geometry_msgs/msg/Point"](1.5, -2.0, 0.0),
                T["geometry_msgs/msg/Quaternion"](
                    0.0, 0.0, 0.38268343236508984, 0.9238795325112867
                ),
            ),
            np.arange(36, dtype="float64"),
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            T["geometry_msgs/msg/Twist"](
                T["geometry_msgs/msg/Vector3"](0.7, 0.0, 0.0),
                T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.1),
            ),
            -np.arange(36, dtype="float64"),
        ),
    )
    assert TYPES.encode(msg, "nav_msgs/msg/Odometry") == expected
    back = TYPES.decode(expected, "nav_msgs/msg/Odometry")
    assert back.child_frame_id == "base_link"
    assert back.pose.pose.position.x == 1.5 and back.twist.covariance[35] == -35.0


def test_decode_tolerates_trailing_bytes_and_names_errors() -> None:
    twist = rw.CDR_LE_HEADER + struct.pack("<6d", 1, 2, 3, 4, 5, 6)
    assert TYPES.decode(twist + b"\x00" * 24, "geometry_msgs/msg/Twist").angular.z == 6.0
    with pytest.raises(rw.RosWireError, match="Twist: payload of 20 bytes does not decode"):
        TYPES.decode(twist[:20], "geometry_msgs/msg/Twist")
    with pytest.raises(rw.RosWireError, match="unsupported CDR encapsulation 00 07"):
        TYPES.decode(b"\x00\x07\x00\x00" + twist[4:], "geometry_msgs/msg/Twist")
    with pytest.raises(rw.RosWireError, match="no CDR header"):
        TYPES.decode(b"\x00", "geometry_msgs/msg/Twist")
    with pytest.raises(rw.RosWireError, match="unknown message type"):
        TYPES.decode(twist, "geometry_msgs/msg/Nope")


def test_attachment_layout() -> None:
    gid = bytes(range(16))
    raw = rw.Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    assert (
        raw == struct.pack("<q", 7) + struct.pack("<q", 1_700_000_000_123_456_789) + b"\x10" + gid
    )
    assert len(raw) == 33
    assert rw.Attachment.decode(raw) == rw.Attachment(7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(rw.RosWireError, match="32 bytes, expected 33"):
        rw.Attachment.decode(raw[:32])
    with pytest.raises(rw.RosWireError, match="length byte 15"):
        rw.Attachment.decode(raw[:16] + b"\x0f" + gid)
    with pytest.raises(rw.RosWireError, match="missing"):
        rw.Attachment.decode(None)


# Tokens printed in design.md (2feea92), and one with a non-default QoS (best effort,
# depth 1) as printed by a Jazzy `ros2 topic echo`'s subscription.
DESIGN_LISTENER_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_LISTENER_SUB = (
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
    "std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/"
    "::,10:,:,:,,"
)
DESIGN_TALKER_PUB = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    "std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/"
    "::,7:,:,:,,"
)


def test_liveliness_tokens_of_design_md() -> None:
    string = rw.Endpoint("/chatter", "std_msgs/msg/String", TYPES.type_hash("std_msgs/msg/String"))
    node = rw.Entity(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, rw.EntityKind.NODE, "listener")
    assert node.token() == DESIGN_LISTENER_NODE

    def chatter(zid: str, kind: rw.EntityKind, node_name: str, depth: int) -> rw.Entity:
        """Entity 10 of node 0 in domain 2: ``/chatter`` with a queue of ``depth``."""
        qos = rw.Qos(depth=depth)
        endpoint = rw.Endpoint(string.topic, string.typename, string.type_hash, qos)
        return rw.Entity(2, zid, 0, 10, kind, node_name, endpoint=endpoint)

    sub = chatter("aac3178e146ba6f1fc6e6a4085e77f21", rw.EntityKind.SUBSCRIPTION, "listener", 10)
    assert sub.token() == DESIGN_LISTENER_SUB
    pub = chatter("8b20917502ee955ac4476e0266340d5c", rw.EntityKind.PUBLISHER, "talker", 7)
    assert pub.token() == DESIGN_TALKER_PUB
    best_effort = rw.Qos(reliability=rw.Reliability.BEST_EFFORT, depth=1)
    assert best_effort.to_keyexpr() == "2::,1:,:,:,,"
    assert rw.Qos().to_keyexpr() == "::,:,:,:,,"


def test_parse_token_round_trip() -> None:
    parsed = rw.parse_token(DESIGN_LISTENER_SUB)
    assert parsed.kind == rw.EntityKind.SUBSCRIPTION and parsed.topic == "/chatter"
    assert (
        parsed.namespace == "/" and parsed.node_name == "listener" and parsed.qos == "::,10:,:,:,,"
    )
    assert rw.parse_token(DESIGN_LISTENER_NODE).topic is None
    with pytest.raises(rw.RosWireError, match="13 parts"):
        rw.parse_token(DESIGN_LISTENER_NODE.replace("/NN/", "/MP/"))


def test_gid_is_xxh3_128_of_the_token_low_half_first() -> None:
    digest = xxhash.xxh3_128_intdigest(DESIGN_TALKER_PUB.encode())
    low, high = digest & (2**64 - 1), digest >> 64
    assert rw.gid_of(DESIGN_TALKER_PUB) == struct.pack("<QQ", low, high)
    # xxhash's canonical (big-endian) digest is the same 16 bytes reversed.
    assert rw.gid_of(DESIGN_TALKER_PUB) == xxhash.xxh3_128_digest(DESIGN_TALKER_PUB.encode())[::-1]
