"""Plans: the directed graph of waypoints that the rover follows (docs/model.md "Plans").

A plan file (``roverguard.schemas.plan``) is loaded, checked and turned into a ``Plan``:
waypoints joined by segments, lines (k = 0) and arcs (k != 0), branches and cycles
allowed. Every check that fails raises ``PlanError``, whose message names the file, the
field (msgspec's ``$.segments[3].to`` path) and the reason::

    plan rect.toml: at $.waypoints[2].vh: Expected `float`, got `str`
    plan x.toml: at $.segments[4].to: unknown waypoint 'q'

Rules a loaded plan satisfies:

1. Waypoint ids are unique; the start and every segment end refer to existing waypoints;
   no two segments join the same ordered pair; every waypoint is reachable from the start.
2. Speed limits satisfy 0 <= vl < vh (the schema). Whether vh - vl >= A T and B T
   depends on the rover: ``check_limits``. Whether the limits can be met by braking and
   accelerating between waypoints: ``speed_conflicts``. Smoothness: ``tangent_breaks``.
3. Every segment's goal lies strictly ahead, x > 0, of the pose the segment starts at
   (docs/model.md "Controller monitor", Feas; "Plans"). A line always has x = its length. An
   arc turning through theta has x = sin(theta) / |k|, which is not positive from half a
   circle on, so arcs are split automatically into equal pieces of at most 90 degrees.
   The intermediate waypoints get ids ``"<from>~<to>#<i>"`` (i = 1, 2, ...; authored ids
   cannot contain ``~`` or ``#``) and the destination's speed limit: the author sets the
   limit at a waypoint for the segment that leads to it (slow before and through a tight
   turn), so every piece of that arc keeps it. The union of both ends' limits would allow
   the approach speed deep into the turn, and the pieces are shorter than the arc, so it
   would also leave less room to brake before the destination.

Geometry (docs/model.md "Plant", closed form): a robot at pose (e, n, psi) driving arc length s
along curvature k reaches heading psi + k s, having moved along the chord of length
2 sin(k s / 2) / k in direction psi + k s / 2 (s when k = 0).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import msgspec
from roverguard.monitor.frames import Pose, heading_difference, relative_waypoint, wrap_pi
from roverguard.schemas.plan import ArcSegment, LineSegment, PlanFile, Waypoint

MAX_PIECE_TURN = math.pi / 2.0  # rad; the longest piece an arc is split into (rule 3)
# An arc's chord may exceed its diameter by this relative amount (rounding of k = 1/r
# written in decimal) and still count as a half circle.
CHORD_SLACK = 1.0e-9
# A piece counts as at most 90 degrees when within this many radians of it, so an
# authored quarter circle is not split into two pieces over rounding.
TURN_SLACK = 1.0e-9


class PlanError(Exception):
    """A plan that cannot be loaded or used: names the file, the field and the reason."""


@dataclass(frozen=True)
class Segment:
    """One line (k = 0) or arc (k != 0) of a plan, after subdivision; every field in
    the plan's ENU frame (m, rad counter-clockwise from +east). Headings are not wrapped
    (end.psi = start.psi + k length exactly); compare them with ``heading_difference``."""

    from_id: str
    to_id: str
    k: float  # 1/m, > 0 turns left
    start: Pose  # the pose the segment starts at: its start point and start tangent
    end: Pose
    length: float  # m, > 0
    source: int  # index in the file's segments list ($.segments[source]) it came from

    @property
    def is_arc(self) -> bool:
        return self.k != 0.0

    @property
    def turn(self) -> float:
        """Signed heading change over the segment, rad (> 0 is a left turn)."""
        return self.k * self.length

    @property
    def centre(self) -> tuple[float, float] | None:
        """Centre (east, north) of an arc's circle, m; None for a line."""
        if self.k == 0.0:
            return None
        # The centre lies 1/k along the left normal (-sin psi, cos psi).
        return (
            self.start.east - math.sin(self.start.psi) / self.k,
            self.start.north + math.cos(self.start.psi) / self.k,
        )

    def goal_relative(self) -> tuple[float, float]:
        """The segment's end point in the robot frame of its start pose (x ahead, y left)."""
        return relative_waypoint(
            self.start.east, self.start.north, self.start.psi, self.end.east, self.end.north
        )

    def pose_at(self, s: float) -> Pose:
        """The pose after arc length s (m, 0 <= s <= length) along the segment."""
        if not 0.0 <= s <= self.length:
            raise ValueError(f"arc length {s} m outside segment of length {self.length} m")
        if s == self.length:
            return self.end  # exactly the next segment's start, no rounding
        return pose_along(self.start, self.k, s)

    def sample(self, max_spacing: float = 1.0) -> tuple[Pose, ...]:
        """Poses from start to end (both included), at most max_spacing m apart."""
        if not max_spacing > 0.0:
            raise ValueError(f"max_spacing must be > 0, got {max_spacing}")
        count = max(1, math.ceil(self.length / max_spacing))
        return (*(self.pose_at(self.length * i / count) for i in range(count)), self.end)


def pose_along(start: Pose, k: float, s: float) -> Pose:
    """The pose reached from ``start`` after arc length s (m) at curvature k (1/m):
    docs/model.md "Plant", closed form, written along the chord so small k s stays exact."""
    turn = k * s
    chord = s if k == 0.0 else 2.0 * math.sin(turn / 2.0) / k
    chord_direction = start.psi + turn / 2.0
    return Pose(
        start.east + chord * math.cos(chord_direction),
        start.north + chord * math.sin(chord_direction),
        start.psi + turn,
    )


@dataclass(frozen=True)
class Plan:
    """A checked plan: waypoints (authored and generated) joined by segments."""

    name: str
    start_id: str
    start_pose: Pose  # at the start waypoint, along the first segment leaving it; psi in (-pi, pi]
    waypoints: Mapping[str, Waypoint]  # authored in file order, then generated ones
    segments: tuple[Segment, ...]
    _successors: Mapping[str, tuple[str, ...]] = field(repr=False)
    _segment_by_ends: Mapping[tuple[str, str], Segment] = field(repr=False)

    @property
    def segment_count(self) -> int:
        return len(self.segments)

    def successors(self, waypoint_id: str) -> tuple[str, ...]:
        """Ids of the waypoints one segment away, in file order; () at a dead end."""
        self.waypoint(waypoint_id)  # unknown ids are an error, not a dead end
        return self._successors.get(waypoint_id, ())

    def waypoint(self, waypoint_id: str) -> Waypoint:
        try:
            return self.waypoints[waypoint_id]
        except KeyError:
            raise KeyError(f"plan {self.name}: no waypoint {waypoint_id!r}") from None

    def segment(self, from_id: str, to_id: str) -> Segment:
        try:
            return self._segment_by_ends[(from_id, to_id)]
        except KeyError:
            raise KeyError(f"plan {self.name}: no segment {from_id!r} -> {to_id!r}") from None


# --- loading ------------------------------------------------------------------------


def load_plan(path: str | Path) -> Plan:
    """Read a plan from a .toml or .json file and check it (rules 1 to 3)."""
    file_path = Path(path)
    source = file_path.name
    suffix = file_path.suffix.lower()
    if suffix not in (".toml", ".json"):
        raise PlanError(f"plan {source}: unknown file type {suffix!r}; use .toml or .json")
    try:
        data = file_path.read_bytes()
    except OSError as error:
        raise PlanError(f"plan {source}: cannot read file: {error.strerror}") from None
    return plan_from_bytes(data, "toml" if suffix == ".toml" else "json", source)


def plan_from_bytes(
    data: bytes, file_format: Literal["toml", "json"], source: str = "<bytes>"
) -> Plan:
    """A plan from the bytes of a TOML or JSON plan file; ``source`` names it in errors."""
    if file_format == "json":
        try:
            plan_file = msgspec.json.decode(data, type=PlanFile)
        except msgspec.ValidationError as error:
            raise _validation_error(source, error) from None
        except msgspec.DecodeError as error:
            raise PlanError(f"plan {source}: invalid JSON: {error}") from None
        except RecursionError:
            raise PlanError(f"plan {source}: invalid JSON: nested too deeply") from None
        return plan_from_file(plan_file, source)
    try:
        table = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as error:
        raise PlanError(f"plan {source}: not UTF-8: {error.reason}") from None
    except ValueError as error:  # TOMLDecodeError, and ints beyond Python's digit limit
        raise PlanError(f"plan {source}: invalid TOML: {error}") from None
    except RecursionError:
        raise PlanError(f"plan {source}: invalid TOML: nested too deeply") from None
    return plan_from_dict(table, source)


def plan_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Plan:
    """A plan from decoded TOML (or any dict of plain values)."""
    _reject_non_finite(data, "$", source)
    try:
        plan_file = msgspec.convert(data, PlanFile)
    except msgspec.ValidationError as error:
        raise _validation_error(source, error) from None
    return plan_from_file(plan_file, source)


def _validation_error(source: str, error: msgspec.ValidationError) -> PlanError:
    # msgspec writes "<reason> - at `$.path`"; we lead with the path.
    reason, separator, where = str(error).rpartition(" - at `")
    if not separator:
        return PlanError(f"plan {source}: at $: {error}")
    return PlanError(f"plan {source}: at {where.rstrip('`')}: {reason}")


def _reject_non_finite(value: object, path: str, source: str) -> None:
    # TOML has nan and inf; msgspec's bound checks would report them as out of range.
    if isinstance(value, float) and not math.isfinite(value):
        raise PlanError(f"plan {source}: at {path}: not a finite number ({value})")
    if isinstance(value, Mapping):
        for key, item in value.items():
            _reject_non_finite(item, f"{path}.{key}", source)
    elif isinstance(value, list | tuple):
        for index, item in enumerate(value):
            _reject_non_finite(item, f"{path}[{index}]", source)


# --- checking and building ------------------------------------------------------------


def plan_from_file(plan_file: PlanFile, source: str = "<plan>") -> Plan:
    """Check a decoded plan file across records (rule 1), derive the geometry of every
    segment, split long arcs (rule 3), and build the ``Plan``."""

    def fail(path: str, reason: str) -> PlanError:
        return PlanError(f"plan {source}: at {path}: {reason}")

    # (1a) Unique ids.
    index_of: dict[str, int] = {}
    for index, waypoint in enumerate(plan_file.waypoints):
        if waypoint.id in index_of:
            first = index_of[waypoint.id]
            raise fail(
                f"$.waypoints[{index}].id",
                f"duplicate waypoint id {waypoint.id!r} (first at $.waypoints[{first}])",
            )
        index_of[waypoint.id] = index
    by_id = {waypoint.id: waypoint for waypoint in plan_file.waypoints}

    # (1b) References exist.
    if plan_file.start not in by_id:
        raise fail("$.start", f"unknown waypoint {plan_file.start!r}")
    first_at: dict[tuple[str, str], int] = {}
    for index, authored in enumerate(plan_file.segments):
        for end_name, end_id in (("from", authored.from_), ("to", authored.to)):
            if end_id not in by_id:
                raise fail(
                    f"$.segments[{index}].{end_name}",
                    f"segment {index} refers to unknown waypoint {end_id!r}",
                )
        # (1c) One segment per ordered pair, so segment(from, to) is a function.
        ends = (authored.from_, authored.to)
        if ends in first_at:
            raise fail(
                f"$.segments[{index}]",
                f"duplicate segment {ends[0]!r} -> {ends[1]!r} "
                f"(first at $.segments[{first_at[ends]}])",
            )
        first_at[ends] = index

    # Geometry of each authored segment, then its pieces.
    segments: list[Segment] = []
    generated: dict[str, Waypoint] = {}
    for index, authored in enumerate(plan_file.segments):
        origin, destination = by_id[authored.from_], by_id[authored.to]
        try:
            whole = _authored_geometry(origin, destination, authored, index)
        except ValueError as error:
            raise fail(f"$.segments[{index}]", str(error)) from None
        pieces, new_waypoints = _split(whole, destination)
        for piece in pieces:
            x, _ = piece.goal_relative()
            if not x > 0.0:  # the guarantee of rule 3; a failure here is a bug
                raise fail(
                    f"$.segments[{index}]",
                    f"piece {piece.from_id!r} -> {piece.to_id!r} ends at x = {x} m, "
                    "not ahead of its start",
                )
        segments.extend(pieces)
        generated.update((waypoint.id, waypoint) for waypoint in new_waypoints)

    successors: dict[str, list[str]] = {}
    for segment in segments:
        successors.setdefault(segment.from_id, []).append(segment.to_id)

    # (1d) A start heading, and everything reachable from the start.
    if plan_file.start not in successors:
        raise fail("$.start", f"start waypoint {plan_file.start!r} has no segment leaving it")
    reached = {plan_file.start}
    frontier = [plan_file.start]
    while frontier:
        for next_id in successors.get(frontier.pop(), []):
            if next_id not in reached:
                reached.add(next_id)
                frontier.append(next_id)
    for index, waypoint in enumerate(plan_file.waypoints):
        if waypoint.id not in reached:
            raise fail(
                f"$.waypoints[{index}]",
                f"waypoint {waypoint.id!r} is not reachable from start {plan_file.start!r}",
            )

    start_waypoint = by_id[plan_file.start]
    first_segment = next(s for s in segments if s.from_id == plan_file.start)
    return Plan(
        name=plan_file.name,
        start_id=plan_file.start,
        start_pose=Pose(
            start_waypoint.east, start_waypoint.north, wrap_pi(first_segment.start.psi)
        ),
        waypoints=MappingProxyType(by_id | generated),
        segments=tuple(segments),
        _successors=MappingProxyType({key: tuple(ids) for key, ids in successors.items()}),
        _segment_by_ends=MappingProxyType({(s.from_id, s.to_id): s for s in segments}),
    )


def _authored_geometry(
    origin: Waypoint, destination: Waypoint, authored: LineSegment | ArcSegment, index: int
) -> Segment:
    """The segment as written: start pose, end pose and length from its end points and,
    for an arc, k and the large flag. Raises ValueError for impossible geometry."""
    d_east = destination.east - origin.east
    d_north = destination.north - origin.north
    chord = math.hypot(d_east, d_north)
    if chord == 0.0:
        raise ValueError(f"waypoints {origin.id!r} and {destination.id!r} coincide")
    chord_direction = math.atan2(d_north, d_east)
    if not isinstance(authored, ArcSegment):
        psi = chord_direction
        length = chord
        k = 0.0
    else:
        k = authored.k
        radius = 1.0 / abs(k)
        half_chord_ratio = chord / (2.0 * radius)
        if half_chord_ratio > 1.0 + CHORD_SLACK:
            raise ValueError(
                f"arc with k = {k} 1/m (radius {radius} m) cannot join points {chord} m "
                "apart: the chord is longer than the diameter"
            )
        small_turn = 2.0 * math.asin(min(half_chord_ratio, 1.0))  # rad, in (0, pi]
        turn = 2.0 * math.pi - small_turn if authored.large else small_turn
        length = turn * radius
        # The chord bisects the turn (tangent-chord angle is half the arc).
        psi = chord_direction - math.copysign(turn / 2.0, k)
    start = Pose(origin.east, origin.north, psi)
    end = Pose(destination.east, destination.north, psi + k * length)
    return Segment(origin.id, destination.id, k, start, end, length, index)


def _split(whole: Segment, destination: Waypoint) -> tuple[list[Segment], list[Waypoint]]:
    """Equal pieces of at most 90 degrees, with the generated intermediate waypoints
    (rule 3); a line or a short arc is its own single piece."""
    count = max(1, math.ceil((abs(whole.turn) - TURN_SLACK) / MAX_PIECE_TURN))
    if count == 1:
        return [whole], []
    piece_length = whole.length / count
    # Every cut pose is computed once from the whole arc, so one piece's end is exactly
    # the next piece's start.
    cuts = [
        whole.start,
        *(pose_along(whole.start, whole.k, piece_length * i) for i in range(1, count)),
        whole.end,
    ]
    ids = [
        whole.from_id,
        *(f"{whole.from_id}~{whole.to_id}#{i}" for i in range(1, count)),
        whole.to_id,
    ]
    pieces = [
        Segment(ids[i], ids[i + 1], whole.k, cuts[i], cuts[i + 1], piece_length, whole.source)
        for i in range(count)
    ]
    waypoints = [
        Waypoint(ids[i], cuts[i].east, cuts[i].north, destination.vl, destination.vh)
        for i in range(1, count)
    ]
    return pieces, waypoints


# --- questions about a loaded plan ------------------------------------------------------


def check_limits(plan: Plan, A: float, B: float, T: float) -> tuple[str, ...]:
    """Ids of the waypoints whose limit is too narrow for a rover with maximum
    acceleration A, maximum braking B (m/s^2) and decision period T (s): Feas needs
    A T <= vh - vl and B T <= vh - vl (docs/model.md "Controller monitor")."""
    return tuple(
        waypoint.id
        for waypoint in plan.waypoints.values()
        if not _limit_wide_enough(waypoint.vh - waypoint.vl, A, B, T)
    )


def _limit_wide_enough(width: float, A: float, B: float, T: float) -> bool:
    # Feas: A T <= vh - vl and B T <= vh - vl; one decision period of full throttle or
    # full braking must fit inside the limit.
    return width >= A * T and width >= B * T


@dataclass(frozen=True)
class SpeedConflict:
    """A segment over which the destination's limit cannot be reached in time."""

    from_id: str  # "" for the start, where the rover is at rest
    to_id: str
    bound: Literal["upper", "lower"]
    needed: float  # m, distance the monitor needs, f * (v1^2 - v2^2) / (2 c) + eps
    available: float  # m, |(x, y)|inf of the goal less the eps of the goal ball left behind


def speed_conflicts(plan: Plan, A: float, B: float, eps: float) -> tuple[SpeedConflict, ...]:
    """Segments whose destination limit cannot be met from the origin's limit.

    The rover takes a segment's goal once it is within eps of the origin, at any speed
    in the origin's [vl, vh]; from then on the loop invariant J (docs/model.md "Loop invariant
    J") needs Lim(v, vh, B) and Lim(vl, v, A) for the new goal. So, with (x, y) the goal
    relative to the segment's start pose, d = |(x, y)|inf - eps (the rover may be eps
    nearer) and f = (1 + |k| eps)^2:

    - upper: vh_from <= vh_to  or  f (vh_from^2 - vh_to^2) / (2 B) + eps <= d
    - lower: vl_from >= vl_to  or  f (vl_to^2 - vl_from^2) / (2 A) + eps <= d

    and from the start, at rest exactly at the start waypoint, the first goals' vl must be
    reachable: f vl_to^2 / (2 A) + eps <= |(x, y)|inf. This is stricter than physics
    (v^2 - 2 B L over the arc length L) because the monitor measures the straight-line
    infinity-norm distance; a plan that passes it lets a controller that brakes and
    accelerates in time keep every decision admissible."""
    conflicts: list[SpeedConflict] = []
    for segment in plan.segments:
        origin = plan.waypoint(segment.from_id)
        destination = plan.waypoint(segment.to_id)
        x, y = segment.goal_relative()
        distance = max(abs(x), abs(y))
        f = (1.0 + abs(segment.k) * eps) ** 2
        if origin.vh > destination.vh:
            needed = f * (origin.vh**2 - destination.vh**2) / (2.0 * B) + eps
            if needed > distance - eps:
                conflicts.append(
                    SpeedConflict(origin.id, destination.id, "upper", needed, distance - eps)
                )
        if origin.vl < destination.vl:
            needed = f * (destination.vl**2 - origin.vl**2) / (2.0 * A) + eps
            if needed > distance - eps:
                conflicts.append(
                    SpeedConflict(origin.id, destination.id, "lower", needed, distance - eps)
                )
        if segment.from_id == plan.start_id:
            needed = f * destination.vl**2 / (2.0 * A) + eps
            if needed > distance:
                conflicts.append(SpeedConflict("", destination.id, "lower", needed, distance))
    return tuple(conflicts)


@dataclass(frozen=True)
class TangentBreak:
    """A waypoint where an arriving and a leaving segment do not share a tangent."""

    waypoint_id: str
    arriving_from: str
    leaving_to: str
    angle: float  # rad, heading change at the waypoint, > 0 is a left kink


def tangent_breaks(plan: Plan, tolerance: float = 1.0e-6) -> tuple[TangentBreak, ...]:
    """Every (arriving, leaving) pair of segments whose headings differ by more than
    tolerance (rad) at their common waypoint: a Dubins-type robot cannot turn on the
    spot, so such a kink cannot be followed exactly."""
    arriving: dict[str, list[Segment]] = {}
    for segment in plan.segments:
        arriving.setdefault(segment.to_id, []).append(segment)
    breaks: list[TangentBreak] = []
    for leaving in plan.segments:
        for arrived in arriving.get(leaving.from_id, []):
            angle = heading_difference(leaving.start.psi, arrived.end.psi)
            if abs(angle) > tolerance:
                breaks.append(TangentBreak(leaving.from_id, arrived.from_id, leaving.to_id, angle))
    return tuple(breaks)


# --- geometry for plotting ------------------------------------------------------------


@dataclass(frozen=True)
class LineBand:
    """A line segment's annulus: the band of half-width eps around the line (m)."""

    start: tuple[float, float]  # (east, north)
    end: tuple[float, float]
    half_width: float


@dataclass(frozen=True)
class ArcBand:
    """An arc segment's annulus (docs/model.md "Controller monitor", Ann): the ring of width
    eps either side of the circle, from start_angle through the signed sweep (rad,
    angles of the points as seen from the centre, ccw from +east)."""

    centre: tuple[float, float]  # (east, north), m
    radius: float  # m
    inner_radius: float  # m, radius - eps (>= 0)
    outer_radius: float  # m, radius + eps
    start_angle: float  # rad
    sweep: float  # rad, > 0 counter-clockwise


def segment_bands(plan: Plan, eps: float) -> tuple[LineBand | ArcBand, ...]:
    """For each segment (in ``plan.segments`` order), the region within eps of it that
    the monitor's annulus check keeps the rover in, as plottable geometry."""
    bands: list[LineBand | ArcBand] = []
    for segment in plan.segments:
        centre = segment.centre
        if centre is None:
            bands.append(
                LineBand(
                    (segment.start.east, segment.start.north),
                    (segment.end.east, segment.end.north),
                    eps,
                )
            )
            continue
        radius = 1.0 / abs(segment.k)
        start_angle = math.atan2(segment.start.north - centre[1], segment.start.east - centre[0])
        bands.append(
            ArcBand(centre, radius, max(0.0, radius - eps), radius + eps, start_angle, segment.turn)
        )
    return tuple(bands)
