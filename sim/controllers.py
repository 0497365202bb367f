"""Untrusted controllers for the simulator: the paper's and a few more (docs/model.md
"Reference settings from the paper's simulation").

A controller sees only state samples and the plan, tracks its own progress along the
plan (the target advances to its first successor once the sensed position is within
eps of it, docs/model.md "Theorems": the goal ball), and proposes a ``Setpoint`` (waypoint
id, curvature k, acceleration a) every control period. Nothing here is trusted: the
gateway checks every proposal.

Steering and the monitor. Ann (docs/model.md "Controller monitor") admits a curvature k only
if the waypoint (x, y) lies within eps of the circle of curvature k through the robot,
|k (x^2 + y^2 - eps^2) / 2 - y| < eps: a band of curvatures of width about
4 eps / (x^2 + y^2) around the exact arc k* = 2 y / (x^2 + y^2). Far from the waypoint
the band is narrow (7e-6 1/m at 300 m), so a controller that wants its decisions
admitted steers inside it (``annulus_band``), and respects |k| eps <= 1; near the
waypoint the band widens and the controller's own feedback law decides.

- ``BangBang``: full left or full right, i.e. the left or right edge of the admissible
  band (capped at the controller's full lock), by the sign of the PD tracking error;
  throttle bang-bang around the PD1 speed.
- ``PD`` (PD1, PD2, PD3): k = k_path + (P sin(heading error) + D (signed distance to
  the path)) / v, a yaw-rate correction (``pd_steering``), clipped into the band; throttle and brake bang-bang (a = A below the target
  speed, -B above) around a target inside the waypoint's limit, vl + fraction (vh - vl).
  Gains as in the paper: P = 2, D = 0.25 on Rect, P = 6, D = 0.75 on the others.
- ``Liveness``: the proof's strategy (docs/model.md "Theorems", Liveness): k = k* along the
  arc to the waypoint, a = A while v < vl, 0 while vl <= v <= vh, -B while v > vh.
- ``Reckless``: a bad controller to exercise the fallback: ``overspeed`` (always full
  throttle, admissible steering) or ``random`` (seeded random k and a).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from roverguard.gateway.plan import Plan, Segment
from roverguard.monitor.frames import relative_waypoint, wrap_pi, wrap_two_pi
from roverguard.monitor.model import steering_curvature
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.schemas.model import ModelParams

# Curvature the controllers never exceed in magnitude, as a fraction of 1/eps (Ann's
# isAnnulus, |k| eps <= 1), so rounding never takes them over the edge.
CURVATURE_SAFETY = 1.0 - 1e-6
# Where in the admissible band the controllers aim at most: this fraction of its
# half-width, leaving room for the plant to drift before the next decision.
PD_BAND_MARGIN = 0.5
BANG_BANG_BAND_MARGIN = 0.8
BANG_BANG_FULL_LOCK = 0.2  # 1/m, the bang-bang controller's full left or right
PD_MIN_SPEED = 1.0  # m/s, the speed below which the PD's yaw-rate law stops growing


# --- geometry -----------------------------------------------------------------------


def track_error(segment: Segment, east: float, north: float) -> tuple[float, float]:
    """(signed distance, path heading) of a point against the segment's line or circle:
    the distance in m, > 0 when the point is left of the path (seen along it), and the
    path's heading (rad) at the point's projection."""
    start = segment.start
    if segment.k == 0.0:
        cos_psi, sin_psi = math.cos(start.psi), math.sin(start.psi)
        left = cos_psi * (north - start.north) - sin_psi * (east - start.east)
        return left, start.psi
    centre = segment.centre
    assert centre is not None
    radius = 1.0 / abs(segment.k)
    d_east, d_north = east - centre[0], north - centre[1]
    distance = math.hypot(d_east, d_north)
    # A left turn (k > 0) has its centre on the left: nearer the centre is more left.
    left = math.copysign(radius - distance, segment.k)
    heading = math.atan2(d_north, d_east) + math.copysign(math.pi / 2.0, segment.k)
    return left, heading


def distance_to_segment(segment: Segment, east: float, north: float) -> float:
    """Distance (m) from a point to the segment itself (the line piece or the arc,
    ends included): the quantity that must stay <= eps (the path's annulus)."""
    start, end = segment.start, segment.end
    if segment.k == 0.0:
        cos_psi, sin_psi = math.cos(start.psi), math.sin(start.psi)
        along = cos_psi * (east - start.east) + sin_psi * (north - start.north)
        along = min(max(along, 0.0), segment.length)
        return math.hypot(
            east - (start.east + along * cos_psi), north - (start.north + along * sin_psi)
        )
    centre = segment.centre
    assert centre is not None
    radius = 1.0 / abs(segment.k)
    start_angle = math.atan2(start.north - centre[1], start.east - centre[0])
    angle = math.atan2(north - centre[1], east - centre[0])
    swept = wrap_two_pi(math.copysign(1.0, segment.k) * (angle - start_angle))
    if swept <= abs(segment.turn):
        return abs(math.hypot(east - centre[0], north - centre[1]) - radius)
    return min(
        math.hypot(east - start.east, north - start.north),
        math.hypot(east - end.east, north - end.north),
    )


def annulus_band(x: float, y: float, eps: float, margin: float) -> tuple[float, float] | None:
    """The curvatures that keep the waypoint (x, y) within ``margin`` eps of the circle
    through the robot (docs/model.md Ann, onAnnulus, with the band shrunk by ``margin`` in
    (0, 1]), intersected with |k| eps <= 1 (isAnnulus). None inside the goal ball or
    when the intersection is empty."""
    half = (x * x + y * y - eps * eps) / 2.0
    if half <= 0.0:
        return None
    k_max = CURVATURE_SAFETY / eps
    low = max(-k_max, (y - margin * eps) / half)
    high = min(k_max, (y + margin * eps) / half)
    return (low, high) if low <= high else None


def _clip(value: float, band: tuple[float, float] | None, limit: float) -> float:
    if band is not None:
        value = min(max(value, band[0]), band[1])
    return min(max(value, -limit), limit)


# --- the controllers --------------------------------------------------------------------


class Controller(Protocol):
    """An untrusted controller: a state sample in, a proposed decision out."""

    name: str

    @property
    def target(self) -> str: ...

    def observe(self, sample: StateSample) -> None:
        """A state sample between proposals (progress along the plan)."""

    def propose(self, sample: StateSample, stamp_wall_ns: int) -> Setpoint:
        """The decision for this state, stamped with the controller's wall time."""


@dataclass(frozen=True)
class Situation:
    """What every controller works from: the segment it follows and its target
    waypoint in the robot frame of the sample (docs/model.md "Frame and variables")."""

    segment: Segment
    x: float  # m, target ahead
    y: float  # m, target to the left
    vl: float  # m/s
    vh: float  # m/s


def _segment_distance(start: tuple[float, float], sample: StateSample, wp: Any) -> float:
    """Distance from the waypoint to the chord from ``start`` to the sample."""
    ex, ey = sample.east - start[0], sample.north - start[1]
    wx, wy = wp.east - start[0], wp.north - start[1]
    length2 = ex * ex + ey * ey
    t = 0.0 if length2 == 0.0 else min(1.0, max(0.0, (wx * ex + wy * ey) / length2))
    return math.hypot(wx - t * ex, wy - t * ey)


class PlanFollower:
    """Progress along the plan (shared by all controllers) and the Setpoint plumbing.

    The target starts at the plan's start (where the rover stands, so it is passed at
    once; a controller started elsewhere joins the nearest segment) and advances to its
    first successor whenever the sensed position is within eps of it; at the plan's end
    it stays on the last waypoint.
    """

    name = "follower"

    def __init__(self, plan: Plan, params: ModelParams, *, vehicle_id: str = "rover1") -> None:
        self.plan = plan
        self.params = params
        self.vehicle_id = vehicle_id
        self._previous: str | None = None
        self._target = plan.start_id
        self._seq = 0
        # The last sensed position: a fast rover can cross a goal ball between two
        # samples (the gateway then advances, so the controller must too).
        self._last_position: tuple[float, float] | None = None

    @property
    def target(self) -> str:
        return self._target

    def _update_target(self, sample: StateSample) -> None:
        eps = self.params.eps
        if self._previous is None:
            start = self.plan.waypoint(self._target)
            if math.hypot(start.east - sample.east, start.north - sample.north) > eps:
                # Started (or restarted) away from the plan's start: join the segment the
                # rover is nearest to and head for its end.
                nearest = min(
                    self.plan.segments,
                    key=lambda seg: distance_to_segment(seg, sample.east, sample.north),
                )
                self._previous, self._target = nearest.from_id, nearest.to_id
        last, self._last_position = self._last_position, (sample.east, sample.north)
        while True:
            wp = self.plan.waypoint(self._target)
            here = math.hypot(wp.east - sample.east, wp.north - sample.north)
            crossed = last is not None and _segment_distance(last, sample, wp) <= eps
            if here > eps and not crossed:
                return
            successors = self.plan.successors(self._target)
            if not successors:
                return
            self._previous, self._target = self._target, successors[0]
            last = None  # one crossing advances once

    def observe(self, sample: StateSample) -> None:
        """Every state sample the controller receives (its subscription), so a fast
        rover's pass through a goal ball between two control periods is not missed."""
        self._update_target(sample)

    def situation(self, sample: StateSample) -> Situation:
        self._update_target(sample)
        wp = self.plan.waypoint(self._target)
        previous = self._previous if self._previous is not None else self.plan.start_id
        segment = self.plan.segment(previous, self._target)
        x, y = relative_waypoint(sample.east, sample.north, sample.psi, wp.east, wp.north)
        return Situation(segment, x, y, wp.vl, wp.vh)

    def propose(self, sample: StateSample, stamp_wall_ns: int) -> Setpoint:
        situation = self.situation(sample)
        k, a = self.decide(sample, situation)
        self._seq += 1
        return Setpoint(
            vehicle=self.vehicle_id,
            seq=self._seq,
            stamp_ns=stamp_wall_ns,
            waypoint=self._target,
            k=k,
            a=a,
        )

    def decide(self, sample: StateSample, situation: Situation) -> tuple[float, float]:
        """(k, a) for this state; each controller's own law."""
        raise NotImplementedError

    def bang_bang_throttle(self, v: float, v_target: float) -> float:
        """Full throttle below the target speed, full brake above (a in {A, -B})."""
        return self.params.A if v < v_target else -self.params.B


@dataclass(frozen=True)
class Gains:
    """PD steering gains: k = k_path + P sin(heading error) + D (distance to path)."""

    P: float  # 1/m per unit of sin(heading error)
    D: float  # 1/m per m of distance


RECT_GAINS = Gains(P=2.0, D=0.25)
OTHER_GAINS = Gains(P=6.0, D=0.75)


def paper_gains(plan: Plan) -> Gains:
    """The paper's gains for a world: P = 2, D = 0.25 on Rect; P = 6, D = 0.75 else."""
    return RECT_GAINS if plan.name.lower() == "rect" else OTHER_GAINS


def pd_steering(gains: Gains, sample: StateSample, segment: Segment) -> float:
    """The PD law before any clipping: the path's curvature plus a yaw-rate correction
    P sin(heading error) + D (signed distance), steering right when left of the path,
    divided by the speed (k = yaw rate / v, docs/model.md "Plant"; at least ``PD_MIN_SPEED``).

    In time, the heading error then decays at rate P (1/s) and the offset obeys
    d'' + P d' + v D d = 0: damped for the paper's gains at the worlds' speeds. Read
    as a curvature directly (1/m), P = 6 would overshoot whenever v P dt > 2, i.e. from
    about 7 m/s at dt = T / 2."""
    left, path_heading = track_error(segment, sample.east, sample.north)
    heading_error = wrap_pi(path_heading - sample.psi)
    correction = gains.P * math.sin(heading_error) - gains.D * left
    return segment.k + correction / max(sample.v, PD_MIN_SPEED)


class _Tracking(PlanFollower):
    """A follower that steers by the PD tracking law (``gains``) and throttles
    bang-bang around vl + speed_fraction (vh - vl) of the target waypoint."""

    default_name = ""

    def __init__(
        self,
        plan: Plan,
        params: ModelParams,
        *,
        speed_fraction: float,
        gains: Gains | None = None,
        name: str | None = None,
        vehicle_id: str = "rover1",
    ) -> None:
        super().__init__(plan, params, vehicle_id=vehicle_id)
        if not 0.0 <= speed_fraction <= 1.0:
            raise ValueError(f"speed_fraction must be in [0, 1], got {speed_fraction}")
        self.name = self.default_name if name is None else name
        self.speed_fraction = speed_fraction
        self.gains = gains or paper_gains(plan)

    def throttle(self, sample: StateSample, situation: Situation) -> float:
        v_target = situation.vl + self.speed_fraction * (situation.vh - situation.vl)
        return self.bang_bang_throttle(sample.v, v_target)


class PD(_Tracking):
    """PD steering clipped into the admissible band, bang-bang throttle around
    vl + speed_fraction (vh - vl) of the target waypoint (PD1 slowest)."""

    default_name = "PD"

    def decide(self, sample: StateSample, situation: Situation) -> tuple[float, float]:
        eps = self.params.eps
        band = annulus_band(situation.x, situation.y, eps, PD_BAND_MARGIN)
        k = _clip(pd_steering(self.gains, sample, situation.segment), band, CURVATURE_SAFETY / eps)
        return k, self.throttle(sample, situation)


class BangBang(_Tracking):
    """Full left or full right: the edge of the admissible band (at most the full lock)
    on the side the PD tracking error asks for; bang-bang throttle like PD1."""

    default_name = "BB"
    full_lock_max = BANG_BANG_FULL_LOCK

    @property
    def full_lock(self) -> float:
        """The full lock, at most what the annulus admits (CURVATURE_SAFETY / eps)."""
        return min(self.full_lock_max, CURVATURE_SAFETY / self.params.eps)

    def decide(self, sample: StateSample, situation: Situation) -> tuple[float, float]:
        band = annulus_band(situation.x, situation.y, self.params.eps, BANG_BANG_BAND_MARGIN)
        wanted = pd_steering(self.gains, sample, situation.segment)
        if band is None:
            k = math.copysign(self.full_lock, wanted)
        else:
            k = band[1] if wanted >= situation.segment.k else band[0]
        k = min(max(k, -self.full_lock), self.full_lock)
        return k, self.throttle(sample, situation)


class Liveness(PlanFollower):
    """The liveness proof's strategy (docs/model.md "Theorems"): steer along the exact arc to
    the waypoint, k* = 2 y / (x^2 + y^2); a = A while v < vl, 0 inside [vl, vh], -B above."""

    name = "liveness"

    def decide(self, sample: StateSample, situation: Situation) -> tuple[float, float]:
        limit = CURVATURE_SAFETY / self.params.eps
        k = min(max(steering_curvature(situation.x, situation.y), -limit), limit)
        if sample.v < situation.vl:
            return k, self.params.A
        if sample.v > situation.vh:
            return k, -self.params.B
        return k, 0.0


RecklessMode = Literal["overspeed", "random"]


class Reckless(PlanFollower):
    """A bad controller. ``overspeed``: admissible steering (k*) but always full
    throttle, so only the monitor keeps it under the limits. ``random``: k uniform in
    [-0.5, 0.5] / eps and a uniform in [-B, 2 A], from ``random.Random(f"{seed}:reckless")``."""

    def __init__(
        self,
        plan: Plan,
        params: ModelParams,
        *,
        mode: RecklessMode = "overspeed",
        seed: int = 0,
        vehicle_id: str = "rover1",
    ) -> None:
        super().__init__(plan, params, vehicle_id=vehicle_id)
        self.mode = mode
        self.name = f"reckless-{mode}"
        self._rng = random.Random(f"{seed}:reckless")

    def decide(self, sample: StateSample, situation: Situation) -> tuple[float, float]:
        params = self.params
        if self.mode == "random":
            k = self._rng.uniform(-0.5, 0.5) / params.eps
            return k, self._rng.uniform(-params.B, 2.0 * params.A)
        limit = CURVATURE_SAFETY / params.eps
        k = min(max(steering_curvature(situation.x, situation.y), -limit), limit)
        return k, params.A


# --- the paper's line-up ------------------------------------------------------------------

# Target speed inside each waypoint's window, vl + fraction (vh - vl): PD1 slowest.
SPEED_FRACTIONS: dict[str, float] = {"PD1": 0.25, "PD2": 0.5, "PD3": 0.75}
BANG_BANG_SPEED_FRACTION = SPEED_FRACTIONS["PD1"]

CONTROLLER_NAMES: tuple[str, ...] = (
    "BB",
    "PD1",
    "PD2",
    "PD3",
    "liveness",
    "overspeed",
    "random",
)
PAPER_CONTROLLERS: tuple[str, ...] = ("BB", "PD1", "PD2", "PD3", "liveness")


def make_controller(
    name: str, plan: Plan, params: ModelParams, *, seed: int = 0, vehicle_id: str = "rover1"
) -> PlanFollower:
    """A controller by name (one of ``CONTROLLER_NAMES``, case-insensitive), with the
    paper's gains for the plan's world."""
    key = {n.lower(): n for n in CONTROLLER_NAMES}.get(name.lower())
    if key is None:
        raise ValueError(
            f"unknown controller {name!r}; known controllers: {', '.join(CONTROLLER_NAMES)}"
        )
    if key in SPEED_FRACTIONS:
        return PD(
            plan, params, speed_fraction=SPEED_FRACTIONS[key], name=key, vehicle_id=vehicle_id
        )
    if key == "BB":
        return BangBang(
            plan, params, speed_fraction=BANG_BANG_SPEED_FRACTION, vehicle_id=vehicle_id
        )
    if key == "liveness":
        return Liveness(plan, params, vehicle_id=vehicle_id)
    mode: RecklessMode = "overspeed" if key == "overspeed" else "random"
    return Reckless(plan, params, mode=mode, seed=seed, vehicle_id=vehicle_id)
