"""Vehicle models for the simulator: transport-free, deterministic given a seed.

Four plants, one interface (``Vehicle``):

- ``IdealDubins``: the model's own plant (docs/model.md "Plant"), advanced by its closed form
  (``roverguard.gateway.plan.pose_along``) to any instant, with exact sensing. Under it
  every accepted decision behaves exactly as the proof assumes.
- ``KinematicBicycle``: reality that looks like Dubins only at a distance (the role
  AirSim played in the paper): first-order steering and throttle lag, residual
  understeer and a speed-dependent side slip, actuator and sensor noise, integrated at a
  fixed physics rate (200 Hz by default) independent of the control period.
- ``GroundTruthVehicle``: the actuators of ``roverguard.sim.ground_truth``, which
  execute commands as real actuators do rather than as the model assumes: kind
  ``"contract"`` (the Zenoh command contract: the speed profile from ``v_basis`` at
  ``a``, yaw rate k v, its own brake after ``valid_until_ns``) and ``"ardupilot"``
  (ArduPilot Rover GUIDED: a speed target and a yaw rate, ramped and slewed at its
  limits, the last target held for 3 s).

Time is the gateway host's monotonic clock in integer nanoseconds (the base of
``Command.valid_until_ns``); a vehicle starts at ``start_ns`` and only moves forward.

The actuator side of the first two plants obeys docs/model.md "Fallback" on its own: a command is used
until its ``valid_until_ns``; after that, with no newer command, the actuators brake at
the model's B without reversing and hold the last steering (``expired`` in the truth).
Before the first command the vehicle stands still.

Frames (``roverguard.schemas.messages``): local ENU in m, heading psi in rad
counter-clockwise from +east, speed >= 0 in m/s, curvature k > 0 turning left.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Literal, Protocol

from roverguard.gateway.plan import pose_along
from roverguard.monitor.frames import Pose, wrap_pi
from roverguard.schemas.messages import Command, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim.ground_truth import (
    ArduRoverParams,
    ContractActuator,
    ContractSettings,
    SpeedTargetActuator,
    speed_target_of,
)

Actuation = Literal["idle", "accepted", "fallback", "expired"]
"""What drives the actuators now: nothing yet, an accepted decision, the gateway's
fallback, or the actuators' own brake after the command in force expired."""


@dataclass(frozen=True)
class TruthState:
    """Ground truth of a vehicle (not what its sensors say)."""

    time_ns: int  # monotonic, ns
    east: float  # m
    north: float  # m
    psi: float  # rad, ccw from +east, not wrapped
    v: float  # m/s, >= 0
    k: float  # 1/m, the curvature actually driven now
    a: float  # m/s^2, the acceleration actually applied now
    actuation: Actuation


class Vehicle(Protocol):
    """A simulated vehicle: commands in, sensed samples and ground truth out."""

    vehicle_id: str

    @property
    def time_ns(self) -> int: ...

    def apply(self, command: Command) -> None:
        """Use ``command`` from now until its ``valid_until_ns`` (or a newer command)."""

    def advance_to(self, time_ns: int) -> None:
        """Move the physics forward to ``time_ns`` (monotonic ns, >= ``time_ns`` now)."""

    def sense(self, seq: int, stamp_wall_ns: int) -> StateSample:
        """A state sample as the sensors see it now, stamped with wall time."""

    def truth(self) -> TruthState:
        """The ground truth now."""


@dataclass
class _CommandInForce:
    k: float
    a: float
    valid_until_ns: int
    source: Actuation


class _Commanded:
    """A simulated vehicle's clock and the command it holds (until its expiry)."""

    _time_ns: int
    _command: _CommandInForce | None

    @property
    def time_ns(self) -> int:
        return self._time_ns

    def apply(self, command: Command) -> None:
        self._command = _CommandInForce(
            command.k, command.a, command.valid_until_ns, command.source
        )


def _sample(
    vehicle_id: str,
    seq: int,
    stamp_wall_ns: int,
    east: float,
    north: float,
    psi: float,
    v: float,
    pos_err: float = 0.0,
    v_err: float = 0.0,
) -> StateSample:
    return StateSample(
        vehicle=vehicle_id,
        seq=seq,
        stamp_ns=stamp_wall_ns,
        east=east,
        north=north,
        psi=wrap_pi(psi),
        v=max(0.0, v),
        pos_err=pos_err,
        v_err=v_err,
    )


class IdealDubins(_Commanded):
    """The model's plant, ideal Dubins (docs/model.md "Plant"), in closed form.

    Between two events (a command, its expiry, the vehicle stopping) k and a are
    constant, so the pose follows ``pose_along`` exactly: arc length
    s = v t + a t^2 / 2, heading change k s. Braking stops at v = 0 and never reverses
    (the model's v >= 0). Sensing is exact (``pos_err = v_err = 0``); there is no
    randomness, so it needs no seed.

    Parameters: ``start`` pose (ENU), ``params`` (B is the actuators' own brake after a
    command expires), ``start_ns`` (monotonic ns), ``vehicle_id``.
    """

    def __init__(
        self, start: Pose, params: ModelParams, *, start_ns: int = 0, vehicle_id: str = "rover1"
    ) -> None:
        self.vehicle_id = vehicle_id
        self._params = params
        self._pose = start
        self._v = 0.0
        self._time_ns = start_ns
        self._command: _CommandInForce | None = None

    def _actuation(self) -> tuple[float, float, Actuation]:
        """(k, a, source) used at the current instant."""
        command = self._command
        if command is None:
            return 0.0, 0.0, "idle"
        if self._time_ns >= command.valid_until_ns:
            return command.k, (-self._params.B if self._v > 0.0 else 0.0), "expired"
        return command.k, command.a, command.source

    def advance_to(self, time_ns: int) -> None:
        if time_ns < self._time_ns:
            raise ValueError(f"time runs forward: {time_ns} ns < {self._time_ns} ns")
        while self._time_ns < time_ns:
            k, a, _ = self._actuation()
            end_ns = time_ns
            command = self._command
            if command is not None and self._time_ns < command.valid_until_ns < end_ns:
                end_ns = command.valid_until_ns  # the actuators switch to braking there
            dt = (end_ns - self._time_ns) / 1e9
            if a < 0.0 and self._v + a * dt <= 0.0:
                # Stops within the interval: drive to the stop, then stand still.
                t_stop = -self._v / a
                s = self._v * t_stop + a * t_stop * t_stop / 2.0
                self._v = 0.0
            else:
                s = self._v * dt + a * dt * dt / 2.0
                self._v = max(0.0, self._v + a * dt)
            if s > 0.0:
                self._pose = pose_along(self._pose, k, s)
            self._time_ns = end_ns

    def sense(self, seq: int, stamp_wall_ns: int) -> StateSample:
        pose = self._pose
        return _sample(
            self.vehicle_id, seq, stamp_wall_ns, pose.east, pose.north, pose.psi, self._v
        )

    def truth(self) -> TruthState:
        k, a, source = self._actuation()
        pose = self._pose
        return TruthState(self._time_ns, pose.east, pose.north, pose.psi, self._v, k, a, source)


@dataclass(frozen=True)
class BicycleParams:
    """Parameters of ``KinematicBicycle``; the defaults are a mid-size car whose low-level
    steering already maps curvature to wheel angle, so only residual errors remain.

    The reference point is the rear axle; the heading is the body's yaw, which the
    sensors report, while the body moves along yaw + slip.
    """

    wheelbase: float = 2.7  # m
    max_steer: float = 0.6  # rad (34 degrees) wheel angle at full lock
    steer_lag: float = 0.05  # s, first-order time constant of the wheel angle
    throttle_lag: float = 0.05  # s, first-order time constant of the acceleration
    # Residual understeer: curvature = tan(steer) / (wheelbase + understeer v^2),
    # s^2/m; 1e-4 loses 3 % of the curvature at 30 m/s.
    understeer: float = 1.0e-4
    # Side slip: the body moves at angle -slip_per_lateral_accel * v^2 k off its yaw
    # (outward in a turn), rad per m/s^2 of lateral acceleration.
    slip_per_lateral_accel: float = 1.0e-3
    max_accel: float = 4.0  # m/s^2, what the drivetrain can do (>= the model's A)
    max_brake: float = 6.0  # m/s^2, what the brakes can do (>= the model's B)
    # Actuator noise, white per physics step before the lag: wheel angle (rad) and
    # acceleration (m/s^2).
    steer_noise: float = 0.002
    accel_noise: float = 0.1
    # Sensor noise, white per sample: position (m, each axis), heading (rad), speed (m/s).
    position_noise: float = 0.02
    heading_noise: float = 0.0005
    speed_noise: float = 0.02
    physics_rate_hz: float = 200.0
    # Report the sensing error bounds in StateSample.pos_err / v_err as this many
    # standard deviations (0: report exact sensing, as the paper's simulation did).
    reported_error_sigmas: float = 0.0


class KinematicBicycle(_Commanded):
    """A kinematic bicycle with lagged, noisy actuators and noisy sensors.

    Each physics step of dt = 1 / ``physics_rate_hz`` (the command in force is read at
    the step's start; zero-order hold in between):

    1. targets: wheel angle atan(k L) (clamped to full lock) plus noise, acceleration
       a plus noise, clamped to [-max_brake, max_accel];
    2. first-order lags: steer += (target - steer)(1 - exp(-dt / steer_lag)), same for
       the acceleration with throttle_lag;
    3. v <- max(0, v + a dt) (brakes never reverse); with v_mid the step's mean speed,
       curvature k = tan(steer) / (L + understeer v_mid^2), slip
       beta = -slip_per_lateral_accel v_mid^2 k, and the rear axle moves v_mid dt along
       psi + k v_mid dt / 2 + beta while psi turns by k v_mid dt.

    Randomness: two ``random.Random`` streams seeded from ``seed`` (``"<seed>:actuators"``
    and ``"<seed>:sensors"``), so the same seed and the same calls give the same run, and
    sensing more often does not change the physics.
    """

    def __init__(
        self,
        start: Pose,
        params: ModelParams,
        *,
        seed: int,
        bicycle: BicycleParams | None = None,
        start_ns: int = 0,
        vehicle_id: str = "rover1",
    ) -> None:
        self.vehicle_id = vehicle_id
        self.bicycle = bicycle or BicycleParams()
        self._params = params
        self._seed = seed
        self._actuator_rng = random.Random(f"{seed}:actuators")
        self._sensor_rng = random.Random(f"{seed}:sensors")
        self._east, self._north, self._psi = start
        self._v = 0.0
        self._steer = 0.0  # rad, wheel angle
        self._accel = 0.0  # m/s^2, applied
        self._k = 0.0  # 1/m, curvature driven in the last step
        self._time_ns = start_ns
        self._dt_ns = round(1e9 / self.bicycle.physics_rate_hz)
        self._dt = self._dt_ns / 1e9
        self._next_step_ns = start_ns
        self._steer_gain = 1.0 - math.exp(-self._dt / self.bicycle.steer_lag)
        self._throttle_gain = 1.0 - math.exp(-self._dt / self.bicycle.throttle_lag)
        self._command: _CommandInForce | None = None
        self._actuation_now: Actuation = "idle"

    def _targets(self, at_ns: int) -> tuple[float, float, Actuation]:
        command = self._command
        if command is None:
            return 0.0, 0.0, "idle"
        if at_ns >= command.valid_until_ns:
            return command.k, -self._params.B, "expired"
        return command.k, command.a, command.source

    def advance_to(self, time_ns: int) -> None:
        if time_ns < self._time_ns:
            raise ValueError(f"time runs forward: {time_ns} ns < {self._time_ns} ns")
        while self._next_step_ns <= time_ns:
            self._step(self._next_step_ns)
            self._next_step_ns += self._dt_ns
        self._time_ns = time_ns

    def _step(self, at_ns: int) -> None:
        bike, rng, dt = self.bicycle, self._actuator_rng, self._dt
        k_cmd, a_cmd, self._actuation_now = self._targets(at_ns)
        steer_target = math.atan(k_cmd * bike.wheelbase) + rng.gauss(0.0, bike.steer_noise)
        steer_target = min(bike.max_steer, max(-bike.max_steer, steer_target))
        if self._actuation_now == "idle" or (a_cmd <= 0.0 and self._v == 0.0):
            accel_target = a_cmd  # standing still: no drivetrain noise
        else:
            accel_target = a_cmd + rng.gauss(0.0, bike.accel_noise)
        accel_target = min(bike.max_accel, max(-bike.max_brake, accel_target))
        self._steer += (steer_target - self._steer) * self._steer_gain
        self._accel += (accel_target - self._accel) * self._throttle_gain
        v_old = self._v
        self._v = max(0.0, v_old + self._accel * dt)
        v_mid = (v_old + self._v) / 2.0
        self._k = math.tan(self._steer) / (bike.wheelbase + bike.understeer * v_mid * v_mid)
        turn = self._k * v_mid * dt
        slip = -bike.slip_per_lateral_accel * v_mid * v_mid * self._k
        direction = self._psi + turn / 2.0 + slip
        self._east += v_mid * dt * math.cos(direction)
        self._north += v_mid * dt * math.sin(direction)
        self._psi += turn

    def sense(self, seq: int, stamp_wall_ns: int) -> StateSample:
        bike, rng = self.bicycle, self._sensor_rng
        sigmas = bike.reported_error_sigmas
        return _sample(
            self.vehicle_id,
            seq,
            stamp_wall_ns,
            self._east + rng.gauss(0.0, bike.position_noise),
            self._north + rng.gauss(0.0, bike.position_noise),
            self._psi + rng.gauss(0.0, bike.heading_noise),
            self._v + rng.gauss(0.0, bike.speed_noise) if self._v > 0.0 else 0.0,
            pos_err=sigmas * bike.position_noise * math.sqrt(2.0),
            v_err=sigmas * bike.speed_noise,
        )

    def truth(self) -> TruthState:
        return TruthState(
            self._time_ns,
            self._east,
            self._north,
            self._psi,
            self._v,
            self._k,
            self._accel,
            self._actuation_now,
        )


GroundTruthKind = Literal["contract", "ardupilot"]


def tuned_ardupilot(params: ModelParams) -> ArduRoverParams:
    """ArduPilot's defaults, except what a rover tuned for the model needs: no speed
    cap below the plans' limits (WP_SPEED 100 m/s) and its speed ramps at the model's A
    and B (ATC_ACCEL_MAX, ATC_DECEL_MAX); ArduPilot's default 1 m/s^2 would make the
    fallback brake slower than the B the monitor assumes."""
    return ArduRoverParams(WP_SPEED=100.0, ATC_ACCEL_MAX=params.A, ATC_DECEL_MAX=params.B)


class GroundTruthVehicle:
    """A ``Vehicle`` whose actuators are ``roverguard.sim.ground_truth``'s, with exact
    sensing.

    ``"contract"``: ``ContractActuator`` receives each command as it is. ``"ardupilot"``:
    ``SpeedTargetActuator`` receives what today's MAVLink mapping sends for it
    (``speed_target_of``: speed v_target, yaw rate k times it) and holds it 3 s; it
    does not stop at ``valid_until_ns``. ``truth().actuation`` says what was last
    received (``"expired"`` after its ``valid_until_ns``), ``k`` the curvature driven
    (yaw rate / v; the command's k at rest).
    """

    def __init__(
        self,
        kind: GroundTruthKind,
        start: Pose,
        params: ModelParams,
        *,
        start_ns: int = 0,
        vehicle_id: str = "rover1",
        contract: ContractSettings | None = None,
        ardupilot: ArduRoverParams | None = None,
    ) -> None:
        self.vehicle_id = vehicle_id
        self.kind = kind
        self._command: Command | None = None
        self._contract: ContractActuator | None = None
        self._ardupilot: SpeedTargetActuator | None = None
        if kind == "contract":
            self._contract = ContractActuator(start, params, start_ns=start_ns, settings=contract)
        elif kind == "ardupilot":
            self.ardupilot_params = ardupilot or tuned_ardupilot(params)
            self._ardupilot = SpeedTargetActuator(
                start, params=self.ardupilot_params, start_ns=start_ns
            )
        else:
            raise ValueError(f"unknown ground-truth actuator {kind!r}")

    @property
    def time_ns(self) -> int:
        actuator = self._contract or self._ardupilot
        assert actuator is not None
        return actuator.time_ns

    def apply(self, command: Command) -> None:
        self._command = command
        if self._contract is not None:
            self._contract.receive(command)
        elif self._ardupilot is not None:
            self._ardupilot.receive(speed_target_of(command, self.ardupilot_params))

    def advance_to(self, time_ns: int) -> None:
        actuator = self._contract or self._ardupilot
        assert actuator is not None
        actuator.advance_to(time_ns)

    def _truth_sample(self) -> tuple[float, float, float, float, float, float]:
        actuator = self._contract or self._ardupilot
        assert actuator is not None
        truth = actuator.truth()
        return truth.east, truth.north, truth.psi, truth.v, truth.yaw_rate, truth.accel

    def sense(self, seq: int, stamp_wall_ns: int) -> StateSample:
        east, north, psi, v, _, _ = self._truth_sample()
        return _sample(self.vehicle_id, seq, stamp_wall_ns, east, north, psi, v)

    def truth(self) -> TruthState:
        east, north, psi, v, yaw_rate, accel = self._truth_sample()
        command = self._command
        actuation: Actuation
        if command is None:
            actuation, k = "idle", 0.0
        else:
            expired = self.time_ns >= command.valid_until_ns
            actuation = "expired" if expired else command.source
            k = yaw_rate / v if v > 0.0 else command.k
        return TruthState(self.time_ns, east, north, psi, v, k, accel, actuation)


VehicleKind = Literal["ideal", "bicycle", "contract", "ardupilot"]
VEHICLE_KINDS: tuple[VehicleKind, ...] = ("ideal", "bicycle", "contract", "ardupilot")


def make_vehicle(
    kind: str,
    start: Pose,
    params: ModelParams,
    *,
    seed: int = 0,
    start_ns: int = 0,
    vehicle_id: str = "rover1",
    bicycle: BicycleParams | None = None,
    contract: ContractSettings | None = None,
    ardupilot: ArduRoverParams | None = None,
) -> Vehicle:
    """A vehicle by name: ``"ideal"`` (``IdealDubins``, ignores the seed),
    ``"bicycle"`` (``KinematicBicycle``), ``"contract"`` or ``"ardupilot"``
    (``GroundTruthVehicle``; ``ardupilot`` defaults to ``tuned_ardupilot``)."""
    if kind == "ideal":
        return IdealDubins(start, params, start_ns=start_ns, vehicle_id=vehicle_id)
    if kind == "bicycle":
        return KinematicBicycle(
            start, params, seed=seed, bicycle=bicycle, start_ns=start_ns, vehicle_id=vehicle_id
        )
    if kind in ("contract", "ardupilot"):
        return GroundTruthVehicle(
            "contract" if kind == "contract" else "ardupilot",
            start,
            params,
            start_ns=start_ns,
            vehicle_id=vehicle_id,
            contract=contract,
            ardupilot=ardupilot,
        )
    raise ValueError(f"unknown vehicle {kind!r}; known vehicles: {', '.join(VEHICLE_KINDS)}")
