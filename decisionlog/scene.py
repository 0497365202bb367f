"""The scene of a run, for Foxglove: derived from the records, never read back.

One ``SceneBuilder`` per vehicle turns the records the gateway logs (its plan, each
decision, each state) into Foxglove messages, for the live view (gateway/live_view.py)
and for the MCAP log (decisionlog/, channels outside the hash chain: they
are views of chained records, and the audit never reads them). Topics, all under the
vehicle's namespace ``/<vehicle>/``:

* ``scene`` (foxglove.SceneUpdate): the plan's lines and arcs, each waypoint's goal
  ball (radius eps, coloured by its speed limit vh: blue slow to red fast).
* ``annulus`` (foxglove.SceneUpdate): the annulus of the decision in force: the circle
  (or line) of its curvature through the pose it was decided at, with the band of
  half-width eps the rover must stay in (docs/model.md "Controller monitor"), green
  for an accepted command, red for the fallback.
* ``markers`` (foxglove.SceneUpdate): a dot where each decision was made, green
  accepted, red fallback (kept for ``MARKER_LIFETIME_S``).
* ``rover`` (foxglove.SceneUpdate): the rover's pose as an arrow in its own frame and
  its position error box (pos_err half-widths).
* ``tf`` (foxglove.FrameTransform) ``world`` -> ``<vehicle>``; ``pose``
  (foxglove.PosesInFrame): the sensed pose in ``world``.
* ``plot`` (roverguard.scene.PlotSample): flat numbers for the Plot panel, the speed
  against the current waypoint's [vl, vh], the command's k and a, accepted/fallback.

Frames: ``world`` is the plan's ENU frame (x east, y north, m); heading psi
counter-clockwise from east is a rotation about z.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import msgspec
from roverguard.gateway.plan import Plan
from roverguard.schemas import foxglove as fg
from roverguard.schemas.records import DecisionRecord, StateRecord

WORLD_FRAME = "world"
MARKER_LIFETIME_S = 30
ARC_STEP_M = 1.0  # polyline spacing of arcs
ANNULUS_LENGTH_M = 80.0  # how much of the decision's circle (or line) is drawn ahead
SCENE_SCHEMA = "foxglove.SceneUpdate"
TF_SCHEMA = "foxglove.FrameTransform"
POSES_SCHEMA = "foxglove.PosesInFrame"
PLOT_SCHEMA = "roverguard.scene.PlotSample"

GREEN = fg.Color(0.1, 0.75, 0.2, 0.9)
RED = fg.Color(0.9, 0.1, 0.1, 0.9)
GREY = fg.Color(0.6, 0.6, 0.6, 1.0)
ROVER = fg.Color(0.1, 0.3, 0.9, 1.0)


class PlotSample(msgspec.Struct, frozen=True, kw_only=True):
    """One flat sample per decision or state, for the Plot panel (``/<vehicle>/plot.v``,
    ``.vl``, ``.vh`` ...). ``kind`` is "state" or "decision"; on a decision ``accepted``
    is 1 or 0 and ``fallback`` its complement, on a state both are -1."""

    kind: str
    seq: int
    t: float  # s, wall clock of the record
    v: float  # m/s, sensed (the decision's state on a decision)
    vl: float  # m/s, the current waypoint's speed limit
    vh: float
    waypoint: str
    k: float = 0.0  # 1/m, the command's (decision only)
    a: float = 0.0  # m/s^2
    accepted: int = -1
    fallback: int = -1
    pos_err: float = 0.0


def plot_schema() -> bytes:
    return msgspec.json.encode(
        {**msgspec.json.schema(PlotSample), "title": PLOT_SCHEMA, "type": "object"}
    )


SCHEMAS: dict[str, bytes] = {
    SCENE_SCHEMA: fg.json_schema(SCENE_SCHEMA),
    TF_SCHEMA: fg.json_schema(TF_SCHEMA),
    POSES_SCHEMA: fg.json_schema(POSES_SCHEMA),
    PLOT_SCHEMA: plot_schema(),
}

# topic suffix -> schema name, in the order a viewer lists them
SCENE_TOPICS: dict[str, str] = {
    "scene": SCENE_SCHEMA,
    "annulus": SCENE_SCHEMA,
    "markers": SCENE_SCHEMA,
    "rover": SCENE_SCHEMA,
    "tf": TF_SCHEMA,
    "pose": POSES_SCHEMA,
    "plot": PLOT_SCHEMA,
}

Message = tuple[str, str, bytes]  # topic, schema name, JSON payload
_ENCODER = msgspec.json.Encoder()


def _yaw(psi: float) -> fg.Quaternion:
    return fg.Quaternion(0.0, 0.0, math.sin(psi / 2.0), math.cos(psi / 2.0))


def _at(east: float, north: float, psi: float = 0.0, z: float = 0.0) -> fg.Pose:
    return fg.Pose(fg.Vector3(east, north, z), _yaw(psi))


IDENTITY = _at(0.0, 0.0)


def speed_colour(vh: float, lowest: float, highest: float) -> fg.Color:
    """Blue for the plan's slowest goal, red for its fastest (by vh)."""
    share = 0.5 if highest <= lowest else (vh - lowest) / (highest - lowest)
    return fg.Color(share, 0.2, 1.0 - share, 0.35)


def _arc_points(
    east: float, north: float, psi: float, k: float, length: float, offset: float = 0.0
) -> list[fg.Point3]:
    """Points along the curve of curvature k from (east, north) heading psi, shifted
    ``offset`` m to the left of it (the annulus's edges), ``ARC_STEP_M`` apart."""
    count = max(2, math.ceil(length / ARC_STEP_M) + 1)
    points = []
    for i in range(count):
        s = length * i / (count - 1)
        if k == 0.0:
            e, n, h = east + s * math.cos(psi), north + s * math.sin(psi), psi
        else:
            h = psi + k * s
            e = east + (math.sin(h) - math.sin(psi)) / k
            n = north - (math.cos(h) - math.cos(psi)) / k
        points.append(fg.Point3(e - offset * math.sin(h), n + offset * math.cos(h), 0.0))
    return points


def _line(points: list[fg.Point3], colour: fg.Color, thickness: float) -> fg.LinePrimitive:
    return fg.LinePrimitive(
        type=fg.LINE_STRIP,
        pose=IDENTITY,
        thickness=thickness,
        scale_invariant=True,
        points=points,
        color=colour,
    )


class SceneBuilder:
    """Foxglove messages of one vehicle's records (module docstring)."""

    def __init__(self, vehicle: str, eps: float, plan: Plan | None = None) -> None:
        self.vehicle = vehicle
        self.eps = eps
        self.plan = plan
        self._limits: dict[str, tuple[float, float]] = {}
        if plan is not None:
            self.set_plan(plan)

    def topic(self, suffix: str) -> str:
        return f"/{self.vehicle}/{suffix}"

    def topics(self) -> list[tuple[str, str]]:
        """(topic, schema name) of every scene channel."""
        return [(self.topic(suffix), schema) for suffix, schema in SCENE_TOPICS.items()]

    def set_plan(self, plan: Plan) -> None:
        self.plan = plan
        self._limits = {wid: (wp.vl, wp.vh) for wid, wp in plan.waypoints.items()}

    def _message(self, suffix: str, value: msgspec.Struct) -> Message:
        return (self.topic(suffix), SCENE_TOPICS[suffix], _ENCODER.encode(value))

    def plan_scene(self, stamp_ns: int) -> list[Message]:
        """The plan: one entity of lines and arcs, one of goal balls (with labels)."""
        plan = self.plan
        if plan is None:
            return []
        stamp = fg.Time.of_ns(stamp_ns)
        lines = []
        for segment in plan.segments:
            start = segment.start
            points = _arc_points(start.east, start.north, start.psi, segment.k, segment.length)
            lines.append(_line(points, GREY, 2.0))
        speeds = [wp.vh for wp in plan.waypoints.values()]
        lowest, highest = min(speeds, default=0.0), max(speeds, default=0.0)
        balls, texts = [], []
        for wp in plan.waypoints.values():
            balls.append(
                fg.SpherePrimitive(
                    pose=_at(wp.east, wp.north),
                    size=fg.Vector3(2 * self.eps, 2 * self.eps, 2 * self.eps),
                    color=speed_colour(wp.vh, lowest, highest),
                )
            )
            texts.append(
                fg.TextPrimitive(
                    pose=_at(wp.east, wp.north, z=self.eps),
                    billboard=True,
                    font_size=12.0,
                    scale_invariant=True,
                    color=fg.Color(1.0, 1.0, 1.0, 1.0),
                    text=f"{wp.id} [{wp.vl:g}, {wp.vh:g}] m/s",
                )
            )
        entities = [
            self._entity(stamp, "plan", lines=lines, meta={"plan": plan.name}),
            self._entity(stamp, "goals", spheres=balls, texts=texts),
        ]
        update = fg.SceneUpdate(
            deletions=[fg.SceneEntityDeletion(stamp, fg.DELETE_ALL, "")], entities=entities
        )
        return [self._message("scene", update)]

    def _entity(
        self,
        stamp: fg.Time,
        entity_id: str,
        *,
        frame: str = WORLD_FRAME,
        lifetime_s: int = 0,
        meta: dict[str, str] | None = None,
        lines: Iterable[fg.LinePrimitive] = (),
        spheres: Iterable[fg.SpherePrimitive] = (),
        cubes: Iterable[fg.CubePrimitive] = (),
        arrows: Iterable[fg.ArrowPrimitive] = (),
        texts: Iterable[fg.TextPrimitive] = (),
    ) -> fg.SceneEntity:
        return fg.SceneEntity(
            timestamp=stamp,
            frame_id=frame,
            id=entity_id,
            lifetime=fg.Duration(lifetime_s, 0),
            frame_locked=frame != WORLD_FRAME,
            metadata=[fg.KeyValuePair(k, v) for k, v in (meta or {}).items()],
            lines=list(lines),
            spheres=list(spheres),
            cubes=list(cubes),
            arrows=list(arrows),
            texts=list(texts),
        )

    def decision(self, record: DecisionRecord, log_time_ns: int) -> list[Message]:
        """The annulus of the decision now in force, its marker, a plot sample."""
        state, command = record.state, record.command
        stamp = fg.Time.of_ns(log_time_ns)
        accepted = record.outcome == "accepted"
        colour = GREEN if accepted else RED
        waypoint = record.current_waypoint
        vl, vh = self._limits.get(waypoint, (math.nan, math.nan))
        out: list[Message] = []
        if state is not None and command is not None:
            e, n, psi, k = state.east, state.north, state.psi, command.k
            length = ANNULUS_LENGTH_M if k == 0.0 else min(ANNULUS_LENGTH_M, 2 * math.pi / abs(k))
            edge = fg.Color(colour.r, colour.g, colour.b, 0.5)
            lines = [
                _line(_arc_points(e, n, psi, k, length), colour, 2.0),
                _line(_arc_points(e, n, psi, k, length, self.eps), edge, 1.0),
                _line(_arc_points(e, n, psi, k, length, -self.eps), edge, 1.0),
            ]
            meta = {
                "seq": str(record.seq),
                "outcome": record.outcome,
                "reasons": ",".join(record.reasons),
                "k": f"{k:.6g}",
                "a": f"{command.a:.6g}",
            }
            annulus = self._entity(stamp, "annulus", lines=lines, meta=meta)
            out.append(self._message("annulus", fg.SceneUpdate(entities=[annulus])))
            marker = self._entity(
                stamp,
                f"decision-{record.seq}",
                lifetime_s=MARKER_LIFETIME_S,
                meta=meta,
                spheres=[
                    fg.SpherePrimitive(
                        pose=_at(e, n, z=0.05),
                        size=fg.Vector3(0.6, 0.6, 0.6) if accepted else fg.Vector3(1.2, 1.2, 1.2),
                        color=colour,
                    )
                ],
            )
            out.append(self._message("markers", fg.SceneUpdate(entities=[marker])))
        sample = PlotSample(
            kind="decision",
            seq=record.seq,
            t=log_time_ns / 1e9,
            v=state.v if state is not None else math.nan,
            vl=vl,
            vh=vh,
            waypoint=waypoint,
            k=command.k if command is not None else math.nan,
            a=command.a if command is not None else math.nan,
            accepted=1 if accepted else 0,
            fallback=0 if accepted else 1,
            pos_err=state.pos_err if state is not None else 0.0,
        )
        out.append(self._message("plot", sample))
        return out

    def state(self, record: StateRecord, log_time_ns: int) -> list[Message]:
        """The rover's frame, pose, arrow and error box; a plot sample."""
        sample = record.sample
        stamp = fg.Time.of_ns(log_time_ns)
        frame = self.vehicle
        tf = fg.FrameTransform(
            timestamp=stamp,
            parent_frame_id=WORLD_FRAME,
            child_frame_id=frame,
            translation=fg.Vector3(sample.east, sample.north, 0.0),
            rotation=_yaw(sample.psi),
        )
        poses = fg.PosesInFrame(
            timestamp=stamp,
            frame_id=WORLD_FRAME,
            poses=[_at(sample.east, sample.north, sample.psi)],
        )
        box = max(2 * sample.pos_err, 0.05)
        rover = self._entity(
            stamp,
            "rover",
            frame=frame,
            meta={"v": f"{sample.v:.3f}", "waypoint": record.current_waypoint},
            arrows=[
                fg.ArrowPrimitive(
                    pose=IDENTITY,
                    shaft_length=1.5,
                    shaft_diameter=0.3,
                    head_length=0.8,
                    head_diameter=0.7,
                    color=ROVER,
                )
            ],
            cubes=[
                fg.CubePrimitive(
                    pose=IDENTITY,
                    size=fg.Vector3(box, box, 0.1),
                    color=fg.Color(ROVER.r, ROVER.g, ROVER.b, 0.3),
                )
            ],
        )
        vl, vh = self._limits.get(record.current_waypoint, (math.nan, math.nan))
        plot = PlotSample(
            kind="state",
            seq=record.seq,
            t=log_time_ns / 1e9,
            v=sample.v,
            vl=vl,
            vh=vh,
            waypoint=record.current_waypoint,
            pos_err=sample.pos_err,
        )
        return [
            self._message("tf", tf),
            self._message("pose", poses),
            self._message("rover", fg.SceneUpdate(entities=[rover])),
            self._message("plot", plot),
        ]


# --- a Foxglove layout that shows a run at a glance (deploy/foxglove/) ---------------


def foxglove_layout(vehicles: Iterable[str]) -> dict[str, object]:
    """A Foxglove layout (Layouts > Import from file) for these vehicles' channels, live
    or from their logs: the 3D scene (plan, annulus in force, decisions, rover) of every
    vehicle, the speed of each against its waypoint's [vl, vh], when the fallback was in
    force, the decisions as they come, and the live status."""
    vehicles = list(vehicles)
    scene_topics = {
        f"/{v}/{suffix}": {"visible": True}
        for v in vehicles
        for suffix in ("scene", "annulus", "markers", "rover", "pose")
    }
    panels: dict[str, object] = {
        "3D!scene": {
            "followMode": "follow-none",
            "followTf": WORLD_FRAME,
            "scene": {"transforms": {"showLabel": False}},
            "cameraState": {
                "perspective": False,
                "distance": 250,
                "phi": 0,
                "thetaOffset": 0,
                "target": [0, 0, 0],
                "targetOffset": [0, 0, 0],
                "targetOrientation": [0, 0, 0, 1],
                "fovy": 45,
                "near": 0.5,
                "far": 5000,
            },
            "topics": scene_topics,
            "layers": {
                "grid": {
                    "visible": True,
                    "layerId": "foxglove.Grid",
                    "frameId": WORLD_FRAME,
                    "size": 1000,
                    "divisions": 100,
                }
            },
        },
        "Plot!speed": {
            "title": "speed against the waypoint's [vl, vh]",
            "showLegend": True,
            "xAxisVal": "timestamp",
            "paths": [
                {
                    "value": f'/{v}/plot{{kind=="state"}}.{field}',
                    "enabled": True,
                    "timestampMethod": "receiveTime",
                    "label": f"{v} {field}",
                }
                for v in vehicles
                for field in ("v", "vl", "vh")
            ],
        },
        "StateTransitions!fallback": {
            "title": "fallback in force (1) or accepted command (0)",
            "paths": [
                {
                    "value": f'/{v}/plot{{kind=="decision"}}.fallback',
                    "timestampMethod": "receiveTime",
                    "label": v,
                }
                for v in vehicles
            ],
        },
        "RawMessages!decision": {
            "topicPath": f"/{vehicles[0]}/decision.record" if vehicles else "",
            "diffEnabled": False,
            "expansion": "none",
        },
        "RawMessages!status": {
            "topicPath": f"/{vehicles[0]}/status" if vehicles else "",
            "expansion": "all",
        },
    }
    layout = {
        "direction": "row",
        "splitPercentage": 55,
        "first": "3D!scene",
        "second": {
            "direction": "column",
            "splitPercentage": 40,
            "first": "Plot!speed",
            "second": {
                "direction": "column",
                "splitPercentage": 35,
                "first": "StateTransitions!fallback",
                "second": {
                    "direction": "row",
                    "first": "RawMessages!decision",
                    "second": "RawMessages!status",
                },
            },
        },
    }
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": layout,
    }
