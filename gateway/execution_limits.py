"""Whether the vehicle executes a command as it was checked (issue 14, Deliver 1).

The controller monitor (docs/model.md, "Controller monitor") checks a curvature k and an
acceleration a over one cycle of length T. A speed + yaw-rate actuator (ArduPilot Rover
GUIDED, "TurnRateAndSpeed") is sent the yaw rate k v and the speed profile v + a t; its
own controllers then limit what it drives (schemas/execution.py). Where a limit binds,
the rover drives another (k, a) than the checked one -- a wider turn, a later stop -- so
the engine rejects such a command (rule 7a in gateway/engine.py): rejecting more is
always sound. ``execution_violation`` is that check, one pure function; the rest of this
module reads the limits from ArduPilot's parameters and says when a vehicle cannot
realise the model at all (``unrealisable``).

Every clause is monotone in the speed, so it is checked at the highest speed the cycle's
profile can reach (``v_max``: the box's highest speed, grown by a > 0 over T). Products
are rounded up (one ulp each) so that a float on the boundary never passes by rounding.

ArduPilot's units (AR_AttitudeControl.cpp, its parameter table and
``get_steering_out_rate``): ATC_STR_RAT_MAX deg/s, ATC_STR_ACC_MAX deg/s/s (the change
per loop is radians(ATC_STR_ACC_MAX) dt), ATC_TURN_MAX_G gravities (at least 0.1 g,
``get_turn_lat_accel_max``; GRAVITY_MSS = 9.80665), turned into a turn rate by
``get_turn_rate_from_lat_accel`` (speed floored at AR_ATTCONTROL_STEER_SPEED_MIN = 1 m/s)
and never below 1 deg/s; ATC_ACCEL_MAX and ATC_DECEL_MAX m/s/s (0 = no limit;
ATC_DECEL_MAX 0 = ATC_ACCEL_MAX).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.model import ModelParams
from roverguard.schemas.px4_zenoh import Px4RoverLimitParams

GRAVITY_MSS = 9.80665  # ArduPilot's AP_Math definitions.h
STEER_SPEED_MIN_MPS = 1.0  # AR_ATTCONTROL_STEER_SPEED_MIN
TURN_RATE_FLOOR_RAD_S = math.radians(1.0)  # "do not limit to less than 1 deg/s"
TURN_MAX_G_FLOOR = 0.1  # get_turn_lat_accel_max: MAX(_turn_lateral_G_max, 0.1f)

ARDUPILOT_LIMIT_PARAMETERS = (
    "WP_SPEED",
    "ATC_STR_RAT_MAX",
    "ATC_STR_ACC_MAX",
    "ATC_TURN_MAX_G",
    "ATC_ACCEL_MAX",
    "ATC_DECEL_MAX",
)
"""The parameters the ArduPilot Rover profile must know before it guards."""
ARDUPILOT_OPTIONAL_PARAMETERS = ("GUID_TIMEOUT",)
"""Read where present (ArduPilot PR #34085); 3 s hard-coded otherwise."""


def _times_up(x: float, y: float) -> float:
    """x y rounded up by one ulp (both finite, >= 0): never below the exact product."""
    product = x * y
    return math.nextafter(product, math.inf) if product != 0.0 else 0.0


def cycle_top_speed(v_high: float, a: float, T: float) -> float:
    """The highest speed the cycle's profile can reach from a box whose highest speed is
    ``v_high`` (docs/model.md, Plant: v' = a for T): v_high + max(a, 0) T, rounded up."""
    if a <= 0.0:
        return v_high
    return math.nextafter(v_high + a * T, math.inf)


def execution_violation(
    limits: ExecutionLimits | None,
    k: float,
    a: float,
    v_high: float,
    k_in_force: float,
    T: float,
) -> str | None:
    """Why the vehicle would not execute (k, a) for the cycle as checked, or None.

    ``v_high``: the highest speed of the box the command is checked on (at its
    actuation); ``k_in_force``: the curvature of the decision in force, whose yaw rate
    the vehicle is driving when this one arrives (0 with none). Clauses, each at the
    cycle's top speed v = ``cycle_top_speed`` (every one grows with v):

    1. turn rate:      |k| v <= turn_rate_max
    2. lateral:        |k| v <= max(lateral_accel_max / max(v, floor), turn_rate_floor)
    3. slew at switch: |k - k_in_force| v <= turn_accel_max T (the new yaw rate is
       reached within the cycle)
    4. slew in cycle:  |k| |a| <= turn_accel_max (the yaw rate k v(t) follows the speed)
    5. speed ramp:     a <= accel_max and -a <= decel_max

    A 0 limit is no limit. The string names the clause and its numbers."""
    if limits is None:
        return None
    v = cycle_top_speed(v_high, a, T)
    rate = _times_up(abs(k), v)
    cap = limits.turn_rate_max_rad_s
    if cap > 0.0 and rate > cap:
        return (
            f"execution-limit turn-rate: |k| v = {rate:.6g} rad/s > {cap:.6g} rad/s at v = {v:.6g}"
        )
    lateral = limits.lateral_accel_max_mps2
    if lateral > 0.0:
        allowed = max(
            lateral / max(v, limits.lateral_speed_floor_mps), limits.turn_rate_floor_rad_s
        )
        if rate > allowed:
            return (
                f"execution-limit lateral: |k| v = {rate:.6g} rad/s > {allowed:.6g} rad/s"
                f" ({lateral:.6g} m/s^2 at v = {v:.6g})"
            )
    slew = limits.turn_accel_max_rad_s2
    if slew > 0.0:
        step = _times_up(abs(k - k_in_force), v)
        budget = slew * T
        if step > budget:
            return (
                f"execution-limit slew: |k - k_in_force| v = {step:.6g} rad/s > {budget:.6g}"
                f" rad/s ({slew:.6g} rad/s^2 over T = {T:.6g} s)"
            )
        drift = _times_up(abs(k), abs(a))
        if drift > slew:
            return f"execution-limit slew: |k a| = {drift:.6g} rad/s^2 > {slew:.6g} rad/s^2"
    if limits.accel_max_mps2 > 0.0 and a > limits.accel_max_mps2:
        return f"execution-limit accel: a = {a:.6g} m/s^2 > {limits.accel_max_mps2:.6g} m/s^2"
    if limits.decel_max_mps2 > 0.0 and -a > limits.decel_max_mps2:
        return f"execution-limit decel: a = {a:.6g} m/s^2 < -{limits.decel_max_mps2:.6g} m/s^2"
    return None


def _tighter(x: float, y: float) -> float:
    """The tighter of two limits where 0 means none."""
    if x <= 0.0:
        return y
    if y <= 0.0:
        return x
    return min(x, y)


def tightest(*limits: ExecutionLimits | None) -> ExecutionLimits | None:
    """Limits that hold whenever each of ``limits`` does (None entries ignored): checking
    the tightest of a configured and a vehicle-reported set never loosens either. The
    floors (which only loosen the lateral clause) are taken at their smallest."""
    present = [item for item in limits if item is not None]
    if not present:
        return None
    out = present[0]
    for item in present[1:]:
        out = ExecutionLimits(
            turn_rate_max_rad_s=_tighter(out.turn_rate_max_rad_s, item.turn_rate_max_rad_s),
            turn_accel_max_rad_s2=_tighter(out.turn_accel_max_rad_s2, item.turn_accel_max_rad_s2),
            lateral_accel_max_mps2=_tighter(
                out.lateral_accel_max_mps2, item.lateral_accel_max_mps2
            ),
            # A higher speed floor divides by more (tighter); a lower rate floor allows less.
            lateral_speed_floor_mps=max(out.lateral_speed_floor_mps, item.lateral_speed_floor_mps),
            turn_rate_floor_rad_s=min(out.turn_rate_floor_rad_s, item.turn_rate_floor_rad_s),
            accel_max_mps2=_tighter(out.accel_max_mps2, item.accel_max_mps2),
            decel_max_mps2=_tighter(out.decel_max_mps2, item.decel_max_mps2),
        )
    return out


def ardupilot_limits(params: Mapping[str, float]) -> ExecutionLimits:
    """ArduPilot Rover's execution limits from its parameter values (names as in
    ``ARDUPILOT_LIMIT_PARAMETERS``; all of them must be present). Units: the module
    docstring. A negative value is ArduPilot's "disabled" (``is_positive`` fails): 0."""
    missing = [name for name in ARDUPILOT_LIMIT_PARAMETERS if name not in params]
    if missing:
        raise ValueError(f"ArduPilot parameters not known: {', '.join(missing)}")
    for name in ARDUPILOT_LIMIT_PARAMETERS:
        if not math.isfinite(params[name]):
            raise ValueError(f"ArduPilot parameter {name} is not finite: {params[name]!r}")
    accel = max(0.0, params["ATC_ACCEL_MAX"])
    decel = max(0.0, params["ATC_DECEL_MAX"])
    return ExecutionLimits(
        turn_rate_max_rad_s=math.radians(max(0.0, params["ATC_STR_RAT_MAX"])),
        turn_accel_max_rad_s2=math.radians(max(0.0, params["ATC_STR_ACC_MAX"])),
        lateral_accel_max_mps2=max(params["ATC_TURN_MAX_G"], TURN_MAX_G_FLOOR) * GRAVITY_MSS,
        lateral_speed_floor_mps=STEER_SPEED_MIN_MPS,
        turn_rate_floor_rad_s=TURN_RATE_FLOOR_RAD_S,
        accel_max_mps2=accel,
        decel_max_mps2=decel if decel > 0.0 else accel,
    )


def unrealisable(limits: ExecutionLimits, params: ModelParams) -> str | None:
    """Why a vehicle with ``limits`` cannot realise the model at all, or None.

    The model's fallback brakes at B (docs/model.md, "Fallback"): a vehicle whose speed
    ramp slows it by less than B per second stops later than the monitor assumed, so no
    decision is safe on it. (An acceleration ramp below A is not fatal: commands with
    a above it are rejected by ``execution_violation``, clause 5.)"""
    decel = limits.decel_max_mps2
    if 0.0 < decel < params.B:
        return (
            f"the vehicle decelerates at most {decel:g} m/s^2 (ATC_DECEL_MAX, or ATC_ACCEL_MAX"
            f" when it is 0) but the model brakes at B = {params.B:g} m/s^2: set ATC_DECEL_MAX"
            f" >= {params.B:g} or lower B"
        )
    return None


# --- PX4 rovers -----------------------------------------------------------------------
#
# What a PX4 differential rover does with the speed + yaw-rate setpoints the PX4 Zenoh
# adapter streams (adapters/px4_zenoh.py), read from PX4-Autopilot's source:
#
# - src/modules/rover_differential/DifferentialRateControl/DifferentialRateControl.cpp
#   @011a4138: a yaw-rate setpoint of magnitude <= RO_YAW_RATE_TH (deg/s) is driven as 0;
#   the rest goes to RoverControl::rateControl with RO_YAW_ACCEL_LIM and RO_YAW_DECEL_LIM
#   (deg/s^2, converted with M_DEG_TO_RAD_F).
# - src/lib/rover_control/RoverControl.cpp@09e70b00, ``rateControl``: the adjusted
#   setpoint is slewed at RO_YAW_ACCEL_LIM while |setpoint| >= |measured yaw rate| and at
#   RO_YAW_DECEL_LIM otherwise, each only when > FLT_EPSILON (else taken at once);
#   ``speedControl``: the same for the speed with RO_ACCEL_LIM / RO_DECEL_LIM (m/s^2;
#   no deceleration limit: only magnitudes are compared, so it is not slowed).
# - src/modules/rover_differential/DifferentialSpeedControl/DifferentialSpeedControl.cpp
#   @0471c22e: the speed setpoint is clamped to +-RO_SPEED_LIM (m/s), and its sanity
#   check refuses RO_SPEED_LIM < FLT_EPSILON (the rover then does not drive).
# - src/modules/rover_differential/DifferentialAttControl/DifferentialAttControl.cpp
#   @0c61e96f: the attitude loop's rate setpoints are clamped to RO_YAW_RATE_LIM (deg/s),
#   whose sanity check refuses RO_YAW_RATE_LIM < FLT_EPSILON. The rate controller read
#   above does not clamp a rate setpoint arriving from outside; the gateway checks the
#   cap anyway (the parameter's documented meaning, "used to cap yaw rate setpoints",
#   rovercontrol_params.yaml@245be21f; checking more is sound).
# - src/lib/rover_control/rovercontrol_params.yaml@245be21f: the units above; -1
#   disables RO_YAW_ACCEL_LIM, RO_YAW_DECEL_LIM, RO_ACCEL_LIM, RO_DECEL_LIM.
#
# Not captured by ExecutionLimits: DifferentialSpeedControl lowers the speed when the
# wheel-speed difference the yaw rate needs saturates the motors (|speed| / RO_MAX_THR_SPEED
# > 1 - |normalized speed difference|). With the speed and yaw-rate loops' outputs inside
# [-1, 1] this is a matter of the rover's tuning (RO_MAX_THR_SPEED, RD_WHEEL_TRACK); the
# plant monitor watches the executed motion.

PX4_FLT_EPSILON = 1.1920929e-07  # FLT_EPSILON: PX4's "configured" test for a limit

PX4_LIMIT_PARAMETERS = (
    "RO_YAW_RATE_LIM",
    "RO_YAW_ACCEL_LIM",
    "RO_YAW_DECEL_LIM",
    "RO_YAW_RATE_TH",
    "RO_SPEED_LIM",
    "RO_ACCEL_LIM",
    "RO_DECEL_LIM",
)
"""The PX4 rover parameters the gateway must be told (``[px4_zenoh.params]``)."""


def _px4_limit(value: float) -> float:
    """A PX4 slew limit as ExecutionLimits holds it: PX4 applies it only when it is
    above FLT_EPSILON (-1 disables it); 0 here means no limit."""
    return value if value > PX4_FLT_EPSILON else 0.0


def px4_rover_limits(params: Px4RoverLimitParams) -> ExecutionLimits:
    """A PX4 differential rover's execution limits from its parameters (PX4's units:
    the comment above). The yaw-rate slew is one limit in ExecutionLimits, so the tighter
    of RO_YAW_ACCEL_LIM and RO_YAW_DECEL_LIM is checked both ways (rejecting more is
    sound). PX4 has no lateral-acceleration limit. RO_SPEED_LIM is not an ExecutionLimits
    field: it is the engine's ``speed_cap_mps`` (gateway/service.py)."""
    return ExecutionLimits(
        turn_rate_max_rad_s=math.radians(_px4_limit(params.RO_YAW_RATE_LIM)),
        turn_accel_max_rad_s2=math.radians(
            _tighter(_px4_limit(params.RO_YAW_ACCEL_LIM), _px4_limit(params.RO_YAW_DECEL_LIM))
        ),
        accel_max_mps2=_px4_limit(params.RO_ACCEL_LIM),
        decel_max_mps2=_px4_limit(params.RO_DECEL_LIM),
    )


def px4_unrealisable(params: Px4RoverLimitParams, model: ModelParams) -> str | None:
    """Why a PX4 differential rover with ``params`` cannot realise the model as the
    gateway checks it, or None (each reason names the parameter and what to set):

    1. RO_YAW_RATE_LIM or RO_SPEED_LIM not above FLT_EPSILON: PX4's sanity checks fail
       and its controllers do not run as read;
    2. RO_YAW_RATE_TH > 0: a yaw rate |k| v at most that is driven as 0, a straight line
       where an arc was checked (the checked k is not executed at low speeds or for
       gentle curves);
    3. RO_DECEL_LIM in (0, B): the rover slows by less than the fallback's B per second
       and stops later than the monitor assumed (``unrealisable``)."""
    for name in ("RO_YAW_RATE_LIM", "RO_SPEED_LIM"):
        value = getattr(params, name)
        if value <= PX4_FLT_EPSILON:
            return (
                f"{name} = {value:g}: PX4's rover controllers refuse to run with it not "
                f"above 0; set it to the vehicle's value"
            )
    if params.RO_YAW_RATE_TH > 0.0:
        return (
            f"RO_YAW_RATE_TH = {params.RO_YAW_RATE_TH:g} deg/s: PX4 drives yaw-rate "
            f"setpoints up to it as 0 (straight where the checked curvature turns); set "
            f"RO_YAW_RATE_TH = 0 on the vehicle and here"
        )
    decel = _px4_limit(params.RO_DECEL_LIM)
    if 0.0 < decel < model.B:
        return (
            f"RO_DECEL_LIM = {decel:g} m/s^2 but the model brakes at B = {model.B:g} m/s^2: "
            f"set RO_DECEL_LIM >= {model.B:g} (or -1) or lower B"
        )
    return None
