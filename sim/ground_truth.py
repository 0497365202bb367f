"""Ground truth: actuators that execute commands as real actuators do, and a judge that
states the safety theorem on the true trajectory (docs/model.md "Theorems", issues 12 and 13).

Pure: no I/O, no threads, no clock reads. Times are integer nanoseconds on the gateway
host's monotonic clock (the base of ``Command.decided_ns`` and ``valid_until_ns``).
Frames as in ``roverguard.schemas.messages``: local ENU in m, heading psi in rad
counter-clockwise from +east, speed >= 0 in m/s, yaw rates counter-clockwise-positive.

Two actuators, neither of which assumes the model's behaviour:

- ``ContractActuator``: the Zenoh command contract (the engine contract, item 3): the
  speed follows the command's profile v(t) = max(0, v_basis + a (t - decided_ns)),
  the yaw rate is k times the actual speed (so the curvature driven is k), and after
  ``valid_until_ns`` it brakes on its own (default at B) to 0, holding k, never
  reversing. A real speed loop cannot jump: when the speed is off the profile it
  closes the gap at its acceleration limits (default: the model's A up, B down).
  Integrated exactly (closed form between events).
- ``SpeedTargetActuator``: ArduPilot Rover in GUIDED receiving SET_POSITION_TARGET with
  a velocity and a yaw rate (``/work/shared/research/autopilots.md``): speed target =
  |v| clamped to WP_SPEED, yaw rate passed through; at each loop tick (SCHED_LOOP_RATE)
  the desired speed is ramped toward the target at ATC_ACCEL_MAX / ATC_DECEL_MAX and
  the desired turn rate is slewed by ATC_STR_ACC_MAX, capped at ATC_STR_RAT_MAX and
  by the lateral acceleration limit ATC_TURN_MAX_G g / max(|v|, 1 m/s) (not below
  1 deg/s); the inner loops are ideal (the vehicle drives the desired speed and turn
  rate). The yaw rate does not scale with the speed, so the curvature driven is
  r / v, not the one checked, and a skid-steer rover at v = 0 turns in place. The last
  target is held for GUID_TIMEOUT (3 s); after that ``stop_vehicle``: speed ramped to
  0 at the decel limit, steering 0.

The judge (``judge``) replays the plan's true progress on the true trajectory and counts
goal balls entered with v outside [vl, vh] and exits from the annulus (Ann) of the
command in force. It does not share code with ``gateway/engine.py`` or
``monitor/model.py``: Ann and the goal-ball test are written here from docs/model.md.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import msgspec
from roverguard.gateway.plan import Plan
from roverguard.monitor.frames import Pose
from roverguard.schemas.messages import Command
from roverguard.schemas.model import ModelParams

GRAVITY = 9.80665  # m/s^2, ArduPilot's GRAVITY_MSS
ON_PROFILE = 1e-8
"""m/s: a speed this close to the contract's profile is on it. Events are rounded up to
the next ns, so a meeting leaves a gap of at most (A + B) 1 ns; it is closed by snapping."""


class TruthSample(msgspec.Struct, frozen=True):
    """The true state of the vehicle at one instant (not what its sensors say)."""

    time_ns: int  # monotonic, ns
    east: float  # m
    north: float  # m
    psi: float  # rad, ccw from +east, not wrapped
    v: float  # m/s, >= 0
    yaw_rate: float = 0.0  # rad/s, ccw, what the vehicle turns at now
    accel: float = 0.0  # m/s^2, what the speed changes at now


class ReceivedCommand(msgspec.Struct, frozen=True):
    """A command as the actuator received it: when, what, and (when known) the waypoint
    the controller's setpoint named (the hint for the successor at a branch)."""

    time_ns: int  # monotonic, ns, receipt at the actuator
    command: Command
    named: str | None = None


# --- the contract actuator ----------------------------------------------------------


class ContractSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How a ``ContractActuator`` executes; None: the model's value (A or B)."""

    # Braking after valid_until, m/s^2 (the actuator's own brake), default B.
    expiry_brake: float | None = None
    # The speed loop's limits when the speed is off the profile, m/s^2 (default A, B).
    max_accel: float | None = None
    max_decel: float | None = None
    # "profile": the contract (v_basis + a t). "acceleration": a applied to the
    # vehicle's own speed, ignoring v_basis (the model's plant; for engines that do not
    # fill v_basis yet).
    follow: Literal["profile", "acceleration"] = "profile"


def _advance_pose(pose: Pose, v: float, accel: float, yaw_rate: float, dt: float) -> Pose:
    """Exact when the curvature yaw_rate / v is constant along the step (the contract)
    or when accel = 0; else the heading is taken as uniform in arc length rather than in
    time, a lateral error of at most |yaw_rate accel| dt^3 / 8 (see SpeedTargetActuator)."""
    s = v * dt + 0.5 * accel * dt * dt
    turn = yaw_rate * dt
    half = 0.5 * turn
    # chord = s sin(half) / half, the arc's chord; series for tiny turns (no 0/0).
    chord = s * (1.0 - half * half / 6.0) if abs(half) < 1e-6 else s * math.sin(half) / half
    direction = pose.psi + half
    return Pose(
        pose.east + chord * math.cos(direction),
        pose.north + chord * math.sin(direction),
        pose.psi + turn,
    )


def _arc_pose(pose: Pose, k: float, s: float) -> Pose:
    """docs/model.md "Plant", closed form: arc length s at curvature k, along the chord."""
    turn = k * s
    half = 0.5 * turn
    chord = s * (1.0 - half * half / 6.0) if abs(half) < 1e-6 else 2.0 * math.sin(half) / k
    direction = pose.psi + half
    return Pose(
        pose.east + chord * math.cos(direction),
        pose.north + chord * math.sin(direction),
        pose.psi + turn,
    )


class ContractActuator:
    """Executes ``Command`` as the Zenoh contract states (module docstring).

    Between events the curvature k and the acceleration are constant, so the pose is
    the closed form of docs/model.md "Plant" (arc length s = v t + acc t^2 / 2, heading
    change k s), with no integration error beyond rounding. Events: a command's
    receipt, its ``valid_until_ns``, the speed meeting the profile, the profile or the
    speed reaching 0.
    """

    def __init__(
        self,
        start: Pose,
        params: ModelParams,
        *,
        start_ns: int = 0,
        start_v: float = 0.0,
        settings: ContractSettings | None = None,
    ) -> None:
        settings = settings or ContractSettings()
        self.settings = settings
        self.expiry_brake = params.B if settings.expiry_brake is None else settings.expiry_brake
        self.max_accel = params.A if settings.max_accel is None else settings.max_accel
        self.max_decel = params.B if settings.max_decel is None else settings.max_decel
        self._pose = start
        self._v = start_v
        self._time_ns = start_ns
        self._command: Command | None = None
        self._accel_now = 0.0

    @property
    def time_ns(self) -> int:
        return self._time_ns

    @property
    def command(self) -> Command | None:
        return self._command

    @property
    def expired(self) -> bool:
        command = self._command
        return command is not None and self._time_ns >= command.valid_until_ns

    def receive(self, command: Command) -> None:
        """The command takes force now (``time_ns``): call ``advance_to`` first. One
        older than the command held (by seq: a late delivery) is ignored, as the
        contract requires (schemas/messages.py, Command)."""
        held = self._command
        if held is not None and command.seq <= held.seq:
            return
        self._command = command

    def _profile(self, command: Command, at_ns: int) -> float:
        return max(0.0, command.v_basis + command.a * (at_ns - command.decided_ns) / 1e9)

    def _piece(self, limit_ns: int) -> tuple[float, float, int]:
        """(k, acceleration, end ns) of the motion from now until the next event."""
        command, now, v = self._command, self._time_ns, self._v
        if command is None:
            return 0.0, 0.0, limit_ns
        k = command.k
        if now >= command.valid_until_ns:  # the actuator's own brake, holding k
            return k, (-self.expiry_brake if v > 0.0 else 0.0), limit_ns
        end = min(limit_ns, command.valid_until_ns)
        if self.settings.follow == "acceleration":
            accel = command.a if (command.a > 0.0 or v > 0.0) else 0.0
            return k, accel, end
        target = self._profile(command, now)
        slope = command.a if (target > 0.0 or command.a > 0.0) else 0.0
        gap = target - v
        if abs(gap) <= ON_PROFILE:
            # On the profile (met at an event rounded up to the ns): follow it exactly,
            # until it reaches 0.
            self._v = target
            if slope < 0.0 and target > 0.0:
                end = min(end, now + max(1, math.ceil(target / -slope * 1e9)))
            return k, slope, end
        rate = self.max_accel if gap > 0.0 else -self.max_decel
        if v <= 0.0 and rate < 0.0:
            return k, 0.0, end  # never reverses
        closing = rate - slope  # how fast the gap closes
        if closing * gap > 0.0:
            end = min(end, now + max(1, math.ceil(gap / closing * 1e9)))
        if rate < 0.0:
            end = min(end, now + max(1, math.ceil(v / -rate * 1e9)))
        if slope < 0.0 and target > 0.0:
            end = min(end, now + max(1, math.ceil(target / -slope * 1e9)))
        return k, rate, end

    def advance_to(self, time_ns: int) -> None:
        if time_ns < self._time_ns:
            raise ValueError(f"time runs forward: {time_ns} ns < {self._time_ns} ns")
        while self._time_ns < time_ns:
            k, accel, end = self._piece(time_ns)
            dt = (end - self._time_ns) / 1e9
            v = self._v
            if accel < 0.0 and v + accel * dt <= 0.0:
                t_stop = v / -accel
                s = v * t_stop + 0.5 * accel * t_stop * t_stop
                new_v = 0.0
            else:
                s = v * dt + 0.5 * accel * dt * dt
                new_v = max(0.0, v + accel * dt)
            if s > 0.0:
                self._pose = _arc_pose(self._pose, k, s)
            self._v = new_v
            self._accel_now = accel
            self._time_ns = end

    def truth(self) -> TruthSample:
        command = self._command
        k = 0.0 if command is None else command.k
        pose = self._pose
        return TruthSample(
            self._time_ns, pose.east, pose.north, pose.psi, self._v, k * self._v, self._accel_now
        )


# --- the speed-target actuator (ArduPilot Rover GUIDED) --------------------------------


class ArduRoverParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """ArduPilot Rover's parameters that shape GUIDED execution, with ArduPilot's names
    and defaults (libraries/APM_Control/AR_AttitudeControl.cpp; Rover/mode_guided.cpp)."""

    WP_SPEED: float = 2.0  # m/s, cap on the commanded speed
    ATC_ACCEL_MAX: float = 1.0  # m/s^2, speed ramp up (AR_ATTCONTROL_THR_ACCEL_MAX)
    ATC_DECEL_MAX: float = 0.0  # m/s^2, speed ramp down; 0: ATC_ACCEL_MAX
    ATC_STR_ACC_MAX: float = 120.0  # deg/s^2, turn-rate slew
    ATC_STR_RAT_MAX: float = 120.0  # deg/s, turn-rate cap
    ATC_TURN_MAX_G: float = 0.6  # g, lateral acceleration cap
    GUID_TIMEOUT: float = 3.0  # s, a target is held this long (hard-coded before PR #34085)
    SCHED_LOOP_RATE: float = 50.0  # Hz, the main loop that reads targets and runs control

    @property
    def decel_max(self) -> float:
        return self.ATC_DECEL_MAX if self.ATC_DECEL_MAX > 0.0 else self.ATC_ACCEL_MAX


class SpeedTarget(msgspec.Struct, frozen=True):
    """What SET_POSITION_TARGET_LOCAL_NED (velocity + yaw rate) gives the autopilot."""

    speed: float  # m/s, |(vx, vy)| before the WP_SPEED clamp, forward
    yaw_rate: float  # rad/s, ccw-positive (MAVLink's is clockwise: negate at the bridge)


StoppedReason = Literal["idle", "held", "timeout"]


class SpeedTargetActuator:
    """ArduPilot Rover GUIDED, turn rate and speed (module docstring).

    Integration: the loop ticks every 1 / SCHED_LOOP_RATE from ``start_ns``; at a tick
    it reads the newest target (a target arriving between ticks waits for the next:
    up to one loop period of latency) and sets the desired speed and turn rate for the
    next period. Over the period the speed ramps linearly to the desired speed (an
    ideal speed loop) and the turn rate is constant. The pose is integrated in fixed
    steps of ``step_s`` (default 1 ms) along arcs; taking the heading as uniform in arc
    length rather than in time is off laterally by at most |r a| step^3 / 8 per step
    (r the yaw rate, a the acceleration): 1.4e-9 m a step at r = 2 rad/s,
    a = 5.5 m/s^2, i.e. under 1.4e-5 m over 10 s.
    """

    def __init__(
        self,
        start: Pose,
        *,
        params: ArduRoverParams | None = None,
        start_ns: int = 0,
        start_v: float = 0.0,
        step_s: float = 0.001,
    ) -> None:
        self.params = params or ArduRoverParams()
        self._pose = start
        self._v = start_v
        self._time_ns = start_ns
        self._loop_ns = round(1e9 / self.params.SCHED_LOOP_RATE)
        self._next_tick_ns = start_ns
        self._step_ns = max(1, round(step_s * 1e9))
        self._target: SpeedTarget | None = None
        self._target_ns = 0
        self._desired_speed = start_v
        self._rate = 0.0  # rad/s, the desired (= executed) turn rate this period
        self._accel = 0.0  # m/s^2, this period's speed ramp
        self.mode: StoppedReason = "idle"

    @property
    def time_ns(self) -> int:
        return self._time_ns

    def receive(self, target: SpeedTarget) -> None:
        """A new target at ``time_ns`` (call ``advance_to`` first); read at the next tick."""
        self._target = target
        self._target_ns = self._time_ns

    def _tick(self, now_ns: int) -> None:
        p = self.params
        dt = self._loop_ns / 1e9
        target = self._target
        timed_out = target is not None and now_ns - self._target_ns > round(p.GUID_TIMEOUT * 1e9)
        if target is None or timed_out:
            # stop_vehicle: speed to 0 at the decel limit, steering 0 (no turn rate).
            self.mode = "idle" if target is None else "timeout"
            speed_target, rate = 0.0, 0.0
            self._rate = 0.0
        else:
            self.mode = "held"
            speed_target = min(max(target.speed, 0.0), p.WP_SPEED)
            change = math.radians(p.ATC_STR_ACC_MAX) * dt
            rate = target.yaw_rate
            if change > 0.0:
                rate = min(max(rate, self._rate - change), self._rate + change)
            if p.ATC_STR_RAT_MAX > 0.0:
                cap = math.radians(p.ATC_STR_RAT_MAX)
                rate = min(max(rate, -cap), cap)
            # get_turn_lat_accel_max: MAX(ATC_TURN_MAX_G, 0.1) g (AR_AttitudeControl.h).
            lateral = max(p.ATC_TURN_MAX_G, 0.1) * GRAVITY / max(abs(self._v), 1.0)
            g_cap = max(lateral, math.radians(1.0))
            rate = min(max(rate, -g_cap), g_cap)
            self._rate = rate
        desired = self._desired_speed
        if speed_target > desired:
            desired = min(speed_target, desired + p.ATC_ACCEL_MAX * dt)
        else:
            desired = max(speed_target, desired - p.decel_max * dt)
        self._desired_speed = desired
        self._accel = (desired - self._v) / dt

    def advance_to(self, time_ns: int) -> None:
        if time_ns < self._time_ns:
            raise ValueError(f"time runs forward: {time_ns} ns < {self._time_ns} ns")
        while True:
            if self._time_ns == self._next_tick_ns:
                self._tick(self._time_ns)
                self._next_tick_ns += self._loop_ns
            if self._time_ns >= time_ns:
                return
            end = min(time_ns, self._next_tick_ns, self._time_ns + self._step_ns)
            dt = (end - self._time_ns) / 1e9
            accel = self._accel
            v = self._v
            if accel < 0.0 and v + accel * dt < 0.0:
                accel = -v / dt
            self._pose = _advance_pose(self._pose, v, accel, self._rate, dt)
            self._v = max(0.0, v + accel * dt)
            self._time_ns = end

    def truth(self) -> TruthSample:
        pose = self._pose
        return TruthSample(
            self._time_ns, pose.east, pose.north, pose.psi, self._v, self._rate, self._accel
        )


def speed_target_of(command: Command, params: ArduRoverParams) -> SpeedTarget:
    """Today's MAVLink mapping of a command (adapters/mavlink_mapping.py): forward speed
    v_target, yaw rate k times the speed the vehicle is sent (v_target capped at
    WP_SPEED), fixed for the cycle while the speed ramps."""
    speed = min(command.v_target, params.WP_SPEED)
    return SpeedTarget(speed=speed, yaw_rate=command.k * speed)


# --- the judge ---------------------------------------------------------------------------


def annulus_value(k: float, x: float, y: float, eps: float) -> float:
    """How far the waypoint (x, y) is from the annulus of curvature k (docs/model.md Ann:
    |k| eps <= 1 and |k (x^2 + y^2 - eps^2) / 2 - y| < eps): the second term minus eps
    (< 0 inside), or +inf when |k| eps > 1."""
    if abs(k) * eps > 1.0:
        return math.inf
    return abs(k * (x * x + y * y - eps * eps) / 2.0 - y) - eps


def relative_position(sample: TruthSample, east: float, north: float) -> tuple[float, float]:
    """(x ahead, y left) of a point in the true robot frame (docs/model.md "Frame")."""
    d_east, d_north = east - sample.east, north - sample.north
    cos_psi, sin_psi = math.cos(sample.psi), math.sin(sample.psi)
    return cos_psi * d_east + sin_psi * d_north, -sin_psi * d_east + cos_psi * d_north


Source = Literal["idle", "accepted", "fallback", "expired"]


class BallEntry(msgspec.Struct, frozen=True):
    """A goal ball entered by the truth (the first point of the true path within eps)."""

    waypoint: str
    time_ns: int
    v: float  # m/s, at the crossing (interpolated); the worse of it and the first sample inside
    vl: float
    vh: float
    source: Source  # what was in force then
    verdict: Literal["ok", "overspeed", "underspeed"]


class AnnulusExit(msgspec.Struct, frozen=True):
    """A true sample outside the annulus of the command in force (the first of a run)."""

    time_ns: int
    waypoint: str
    k: float
    source: Source
    command_seq: int
    excess: float  # m, annulus_value: how far outside


class Judgement(msgspec.Struct, frozen=True):
    """The theorem on ground truth (docs/model.md "Theorems", Safety)."""

    overspeed: int
    overspeed_accepted: int
    underspeed: int
    underspeed_accepted: int
    annulus_exits_accepted: int
    annulus_exits_fallback: int  # fallback commands, and the actuator's own brake after expiry
    reached: tuple[str, ...]
    entries: tuple[BallEntry, ...]
    exits: tuple[AnnulusExit, ...]
    max_speed: float
    final_waypoint: str | None

    @property
    def safe(self) -> bool:
        """What must hold: no overspeed, no underspeed and no annulus exit under an
        accepted command (a fallback may stop short; its exits are reported)."""
        return (
            self.overspeed == 0
            and self.underspeed_accepted == 0
            and self.annulus_exits_accepted == 0
        )

    def summary(self) -> str:
        return (
            f"overspeed {self.overspeed} (accepted {self.overspeed_accepted}), underspeed "
            f"{self.underspeed} (accepted {self.underspeed_accepted}), annulus exits accepted "
            f"{self.annulus_exits_accepted} fallback {self.annulus_exits_fallback}, reached "
            f"{len(self.reached)}, max v {self.max_speed:.3f}"
        )


@dataclass
class _CommandState:
    index: int = -1
    waypoint: str | None = None  # the waypoint its annulus is judged against
    outside: bool = False


def _first_entry(
    p0: TruthSample, p1: TruthSample, east: float, north: float, eps: float, u_from: float
) -> float | None:
    """The smallest u in [u_from, 1] where the straight path p0 -> p1 is within eps of
    (east, north), or None."""
    de0, dn0 = p0.east - east, p0.north - north
    de, dn = p1.east - p0.east, p1.north - p0.north
    a = de * de + dn * dn
    b = 2.0 * (de0 * de + dn0 * dn)
    c = de0 * de0 + dn0 * dn0 - eps * eps

    def inside(u: float) -> bool:
        e, n = de0 + u * de, dn0 + u * dn
        return e * e + n * n <= eps * eps

    if inside(u_from):
        return u_from
    if a == 0.0:
        return None
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return None
    root = math.sqrt(disc)
    for u in sorted(((-b - root) / (2.0 * a), (-b + root) / (2.0 * a))):
        if u_from <= u <= 1.0:
            return u
    return None


def judge(
    plan: Plan,
    params: ModelParams,
    truth: Sequence[TruthSample],
    commands: Sequence[ReceivedCommand],
    *,
    annulus_tolerance: float = 1e-6,
) -> Judgement:
    """Replay the plan's true progress on ``truth`` (dense, in time order) and count
    what the theorem forbids, given the ``commands`` as the actuator received them.

    Progress: the current waypoint starts at the start's first successor and advances
    when the true path enters its eps ball (between two samples the path is taken as
    straight, so a ball passed between samples counts); at a branch, to the successor
    the command in force named (``ReceivedCommand.named``, else its waypoint) if it is
    one, else the first. Each entry is judged at the crossing (speed interpolated) and
    at the first sample inside: v outside [vl, vh] is an overspeed or an underspeed,
    attributed to what was in force (accepted, fallback, expired: the actuator's own
    brake after valid_until, idle).

    Annulus: at every sample, the true relative position of the command's waypoint
    must satisfy Ann for the command's k (within ``annulus_tolerance`` m for the
    integration's rounding). The waypoint is fixed per command: the judge's current
    waypoint when the command took force, or the one the truth just reached if the
    command names that one (an engine that advances one sample later is not at fault).
    Ann is invariant along the model's motion for fixed k and waypoint, so a later
    advance does not change it. Each run of samples outside counts once.
    """
    eps = params.eps
    times = [c.time_ns for c in commands]
    current: str | None = plan.successors(plan.start_id)[0]
    last_reached: str | None = plan.start_id
    reached: list[str] = []
    entries: list[BallEntry] = []
    exits: list[AnnulusExit] = []
    counts = {"over": 0, "over_acc": 0, "under": 0, "under_acc": 0, "ann_acc": 0, "ann_fb": 0}
    state = _CommandState()
    max_speed = 0.0

    def in_force(at_ns: int) -> tuple[int, Source]:
        index = bisect.bisect_right(times, at_ns) - 1
        if index < 0:
            return -1, "idle"
        command = commands[index].command
        if at_ns >= command.valid_until_ns:
            return index, "expired"
        return index, command.source

    previous: TruthSample | None = None
    for sample in truth:
        max_speed = max(max_speed, sample.v)
        start = previous if previous is not None else sample
        u_from = 0.0
        while current is not None:
            wp = plan.waypoint(current)
            u = _first_entry(start, sample, wp.east, wp.north, eps, u_from)
            if u is None:
                break
            t_ns = start.time_ns + round(u * (sample.time_ns - start.time_ns))
            v_cross = start.v + u * (sample.v - start.v)
            index, source = in_force(t_ns)
            speeds = [v_cross]
            d_east, d_north = sample.east - wp.east, sample.north - wp.north
            if d_east * d_east + d_north * d_north <= eps * eps:
                speeds.append(sample.v)  # the first sample inside
            over = max(speeds) > wp.vh
            under = min(speeds) < wp.vl
            verdict: Literal["ok", "overspeed", "underspeed"] = (
                "overspeed" if over else "underspeed" if under else "ok"
            )
            if over:
                counts["over"] += 1
                counts["over_acc"] += source == "accepted"
            if under:
                counts["under"] += 1
                counts["under_acc"] += source == "accepted"
            worst = max(speeds) if over else min(speeds) if under else v_cross
            entries.append(BallEntry(current, t_ns, worst, wp.vl, wp.vh, source, verdict))
            reached.append(current)
            successors = plan.successors(current)
            last_reached = current
            if not successors:
                current = None
                break
            hint = None
            if index >= 0:
                hint = commands[index].named or commands[index].command.waypoint
            current = hint if hint in successors else successors[0]
            u_from = u

        index, source = in_force(sample.time_ns)
        if index >= 0:
            received = commands[index]
            if index != state.index:
                named = received.command.waypoint
                waypoint = named if named == last_reached and named is not None else current
                state = _CommandState(index, waypoint or last_reached, False)
            if state.waypoint is not None:
                wp = plan.waypoint(state.waypoint)
                x, y = relative_position(sample, wp.east, wp.north)
                excess = annulus_value(received.command.k, x, y, eps)
                outside = excess > annulus_tolerance
                if outside and not state.outside:
                    exits.append(
                        AnnulusExit(
                            sample.time_ns,
                            state.waypoint,
                            received.command.k,
                            source,
                            received.command.seq,
                            excess,
                        )
                    )
                    if source == "accepted":
                        counts["ann_acc"] += 1
                    else:
                        counts["ann_fb"] += 1
                state.outside = outside
        previous = sample

    return Judgement(
        overspeed=counts["over"],
        overspeed_accepted=counts["over_acc"],
        underspeed=counts["under"],
        underspeed_accepted=counts["under_acc"],
        annulus_exits_accepted=counts["ann_acc"],
        annulus_exits_fallback=counts["ann_fb"],
        reached=tuple(reached),
        entries=tuple(entries),
        exits=tuple(exits),
        max_speed=max_speed,
        final_waypoint=current,
    )


class CurvatureError(msgspec.Struct, frozen=True):
    """How far the curvature the vehicle truly drove was from the one the gateway
    checked, over the truth samples under accepted commands (``curvature_error``)."""

    samples: int  # truth samples measured
    max_abs: float  # 1/m, max |k_exec - k_checked|
    p99_abs: float  # 1/m, its 99th percentile
    max_rel: float  # max |k_exec - k_checked| / max(|k_checked|, 1e-3)


def curvature_error(
    truth: Sequence[TruthSample],
    commands: Sequence[ReceivedCommand],
    *,
    settle_ns: int,
    v_min: float = 1.0,
) -> CurvatureError:
    """The executed-vs-checked curvature error (issue 14, Deliver 2): at every truth
    sample while an accepted, unexpired command is in force (the newest by ``time_ns``),
    at least ``settle_ns`` after its decision (the vehicle's own loop must have run on
    it once: before that it still drives the previous command) and at a true speed of
    at least ``v_min`` (k_exec = yaw rate / v is ill-conditioned near rest),
    |yaw_rate / v - k|. ``commands`` in time order."""
    times = [c.time_ns for c in commands]
    errors: list[float] = []
    max_rel = 0.0
    for sample in truth:
        index = bisect.bisect_right(times, sample.time_ns) - 1
        if index < 0:
            continue
        received = commands[index]
        command = received.command
        if command.source != "accepted" or sample.time_ns >= command.valid_until_ns:
            continue
        if sample.time_ns - received.time_ns < settle_ns or sample.v < v_min:
            continue
        error = abs(sample.yaw_rate / sample.v - command.k)
        errors.append(error)
        max_rel = max(max_rel, error / max(abs(command.k), 1e-3))
    if not errors:
        return CurvatureError(0, 0.0, 0.0, 0.0)
    errors.sort()
    p99 = errors[min(len(errors) - 1, int(0.99 * len(errors)))]
    return CurvatureError(len(errors), errors[-1], p99, max_rel)
