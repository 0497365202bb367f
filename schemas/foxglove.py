"""Foxglove's well-known message types, as far as roverguard's scene uses them.

Foxglove's 3D and Map panels recognise a channel by its schema name (``foxglove.
SceneUpdate``, ``foxglove.FrameTransform``, ``foxglove.PosesInFrame``) and read JSON
messages whose fields follow Foxglove's JSON Schemas (foxglove-sdk, ``schemas/
jsonschema``): the Structs below carry those field names and types, and ``json_schema``
gives the schema the channel declares (every ``$ref`` inlined, titled with Foxglove's
name, as Foxglove's own schema files are). Enumerations are integers, as in Foxglove's
JSON: ``LinePrimitive.type`` 0 line strip, 1 line loop, 2 line list;
``SceneEntityDeletion.type`` 0 matching id, 1 all.

Only the fields roverguard fills are declared; every one of them is Foxglove's, with
Foxglove's meaning (the descriptions are Foxglove's own, where a field's name does not
say it). Schema evolution: fields are only added.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import msgspec

LINE_STRIP = 0
LINE_LOOP = 1
LINE_LIST = 2
DELETE_MATCHING_ID = 0
DELETE_ALL = 1


class Time(msgspec.Struct, frozen=True):
    sec: int
    nsec: int

    @classmethod
    def of_ns(cls, ns: int) -> Time:
        ns = max(0, ns)
        return cls(ns // 1_000_000_000, ns % 1_000_000_000)


class Duration(msgspec.Struct, frozen=True):
    sec: int = 0
    nsec: int = 0


class Vector3(msgspec.Struct, frozen=True):
    x: float
    y: float
    z: float = 0.0


class Point3(msgspec.Struct, frozen=True):
    x: float
    y: float
    z: float = 0.0


class Quaternion(msgspec.Struct, frozen=True):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


class Pose(msgspec.Struct, frozen=True):
    position: Annotated[Vector3, msgspec.Meta(description="Point denoting position in 3D space")]
    orientation: Annotated[
        Quaternion, msgspec.Meta(description="Quaternion denoting orientation in 3D space")
    ] = Quaternion()


class Color(msgspec.Struct, frozen=True):
    r: Annotated[float, msgspec.Meta(description="Red value between 0 and 1")]
    g: Annotated[float, msgspec.Meta(description="Green value between 0 and 1")]
    b: Annotated[float, msgspec.Meta(description="Blue value between 0 and 1")]
    a: Annotated[float, msgspec.Meta(description="Alpha value between 0 and 1")] = 1.0


class KeyValuePair(msgspec.Struct, frozen=True):
    key: str
    value: str


class LinePrimitive(msgspec.Struct, frozen=True):
    type: int
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3]
    color: Color
    colors: list[Color] = msgspec.field(default_factory=list)
    indices: list[int] = msgspec.field(default_factory=list)


class SpherePrimitive(msgspec.Struct, frozen=True):
    pose: Pose
    size: Annotated[
        Vector3, msgspec.Meta(description="Size (diameter) of the sphere along each axis")
    ]
    color: Color


class CubePrimitive(msgspec.Struct, frozen=True):
    pose: Pose
    size: Annotated[Vector3, msgspec.Meta(description="Size of the cube along each axis")]
    color: Color


class ArrowPrimitive(msgspec.Struct, frozen=True):
    pose: Pose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: Color


class TextPrimitive(msgspec.Struct, frozen=True):
    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class SceneEntity(msgspec.Struct, frozen=True):
    timestamp: Time
    frame_id: Annotated[str, msgspec.Meta(description="Frame of reference")]
    id: Annotated[
        str,
        msgspec.Meta(
            description="Identifier for the entity. A entity will replace any prior entity"
            " on the same topic with the same `id`."
        ),
    ]
    lifetime: Annotated[
        Duration,
        msgspec.Meta(
            description="Length of time (relative to `timestamp`) after which the entity"
            " should be automatically removed. Zero value indicates the entity should remain"
            " visible until it is replaced or deleted."
        ),
    ]
    frame_locked: Annotated[
        bool,
        msgspec.Meta(
            description="Whether the entity should keep its location in the fixed frame"
            " (false) or follow the frame specified in `frame_id` as it moves relative to the"
            " fixed frame (true)"
        ),
    ]
    metadata: list[KeyValuePair] = msgspec.field(default_factory=list)
    arrows: list[ArrowPrimitive] = msgspec.field(default_factory=list)
    cubes: list[CubePrimitive] = msgspec.field(default_factory=list)
    spheres: list[SpherePrimitive] = msgspec.field(default_factory=list)
    lines: list[LinePrimitive] = msgspec.field(default_factory=list)
    texts: list[TextPrimitive] = msgspec.field(default_factory=list)


class SceneEntityDeletion(msgspec.Struct, frozen=True):
    timestamp: Annotated[
        Time,
        msgspec.Meta(
            description="Timestamp of the deletion. Only matching entities earlier than this"
            " timestamp will be deleted."
        ),
    ]
    type: Annotated[int, msgspec.Meta(description="Type of deletion action to perform")]
    id: Annotated[
        str, msgspec.Meta(description="Identifier which must match if `type` is `MATCHING_ID`.")
    ]


class SceneUpdate(msgspec.Struct, frozen=True):
    deletions: list[SceneEntityDeletion] = msgspec.field(default_factory=list)
    entities: list[SceneEntity] = msgspec.field(default_factory=list)


class FrameTransform(msgspec.Struct, frozen=True):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class PosesInFrame(msgspec.Struct, frozen=True):
    timestamp: Time
    frame_id: str
    poses: list[Pose]


FOXGLOVE_TYPES: dict[str, type[msgspec.Struct]] = {
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.PosesInFrame": PosesInFrame,
}


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str):
            name = ref.rsplit("/", 1)[-1]
            inlined = _inline(defs[name], defs)
            assert isinstance(inlined, dict)
            return {**inlined, **{k: _inline(v, defs) for k, v in node.items() if k != "$ref"}}
        return {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline(item, defs) for item in node]
    return node


def json_schema(name: str) -> bytes:
    """The JSON Schema of Foxglove type ``name`` (a key of ``FOXGLOVE_TYPES``), refs
    inlined, titled ``name``: what an MCAP channel or a live channel declares."""
    struct_type = FOXGLOVE_TYPES[name]
    generated = msgspec.json.schema(struct_type)
    schema = _inline(generated, generated.get("$defs", {}))
    schema["title"] = name
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()
