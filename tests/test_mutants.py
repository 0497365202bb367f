"""Tests written to kill mutants of the trusted core (bench/mutation/README.md).

Each test states an independent expected value (a hand-computed float, an exact rational
computed with ``fractions``, a geometric fact), not the implementation's expression.
"""

from __future__ import annotations

import math
import os
import random
from fractions import Fraction
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from commands import make_command
from plans import make_plan
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_mapping import (
    MASK_VELOCITY,
    MASK_VELOCITY_YAW_RATE,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    MavlinkError,
    Sensed,
    actuation_setpoint,
    intent,
    map_position_target_local_ned,
    profile_basis,
    profile_speed,
    quaternion_yaw,
)
from roverguard.gateway.engine import Clock, Engine
from roverguard.monitor import arith
from roverguard.monitor.arith import (
    FALSE_I,
    TRUE_I,
    UNKNOWN_I,
    Uncertain,
    down,
    fraction_to_float_down,
    fraction_to_float_up,
    up,
)
from roverguard.monitor.frames import curvature_from_yaw_rate
from roverguard.monitor.model import fallback_acceleration, steering_curvature
from roverguard.monitor.predict import Enclosure, Piece, advance, widen
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams

# -- monitor/arith.py (docs/model.md, "Arithmetic") ----------------------------------------


def test_up_and_down_step_one_ulp_outward() -> None:
    """The neighbours of 1.0 are 1 + 2^-52 above and 1 - 2^-53 below (binary64); of 0
    the smallest subnormals; the outward step of an infinite bound keeps it finite on
    the inner side (the invariants of the module docstring)."""
    assert up(1.0) == float.fromhex("0x1.0000000000001p+0")
    assert down(1.0) == float.fromhex("0x1.fffffffffffffp-1")
    assert up(-1.0) == -float.fromhex("0x1.fffffffffffffp-1")
    assert down(-1.0) == -float.fromhex("0x1.0000000000001p+0")
    assert up(0.0) == 5e-324 and down(0.0) == -5e-324
    assert down(math.inf) == 1.7976931348623157e308
    assert up(-math.inf) == -1.7976931348623157e308
    assert up(math.inf) == math.inf and down(-math.inf) == -math.inf
    assert math.inf == arith.INF and -math.inf == arith.NINF


def test_outward_rounding_encloses_the_real_sum_and_product() -> None:
    """For floats a, b the real a + b and a * b lie in [down(fl), up(fl)] and, for
    operations that round, strictly inside fl's neighbours, not at fl itself."""
    rng = random.Random(13)
    inexact = 0
    for _ in range(2000):
        a, b = rng.uniform(-1e3, 1e3), rng.uniform(-1e3, 1e3)
        for real, fl in ((Fraction(a) + Fraction(b), a + b), (Fraction(a) * Fraction(b), a * b)):
            assert Fraction(down(fl)) < real < Fraction(up(fl)) or real == Fraction(fl)
            if real != Fraction(fl):
                inexact += 1
                assert Fraction(down(fl)) < real < Fraction(up(fl))
    assert inexact > 1000  # the property was exercised on inexact results


@pytest.mark.parametrize(
    ("value", "below", "above"),
    [
        (Fraction(1, 3), 0.3333333333333333, 0.33333333333333337),
        (Fraction(-1, 3), -0.33333333333333337, -0.3333333333333333),
        (Fraction(2, 3), 0.6666666666666666, 0.6666666666666667),
        (Fraction(1, 10), 0.09999999999999999, 0.1),
    ],
)
def test_fraction_to_float_brackets_an_inexact_rational(
    value: Fraction, below: float, above: float
) -> None:
    """The largest float <= value and the smallest float >= value: neighbouring floats
    (hand-checked: 1/3 rounds down to 0x1.5555555555555p-2, 1/10 rounds up to 0.1)."""
    assert fraction_to_float_down(value) == below
    assert fraction_to_float_up(value) == above
    assert Fraction(below) < value < Fraction(above)
    assert math.nextafter(below, math.inf) == above


@pytest.mark.parametrize("value", [Fraction(1, 2), Fraction(-3, 4), Fraction(0), Fraction(5)])
def test_fraction_to_float_is_exact_on_a_float(value: Fraction) -> None:
    """A rational that is a float converts to itself both ways: no needless widening."""
    assert fraction_to_float_down(value) == float(value)
    assert fraction_to_float_up(value) == float(value)


def test_fraction_to_float_random_rationals() -> None:
    rng = random.Random(7)
    for _ in range(500):
        value = Fraction(rng.randint(-(10**20), 10**20), rng.randint(1, 10**20))
        lo, hi = fraction_to_float_down(value), fraction_to_float_up(value)
        assert Fraction(lo) <= value <= Fraction(hi)
        assert Fraction(math.nextafter(lo, math.inf)) > value
        assert Fraction(math.nextafter(hi, -math.inf)) < value


def test_three_valued_truth_is_a_kleene_lattice() -> None:
    """Three distinct truth values ordered FALSE < UNKNOWN < TRUE, so ``and`` = min and
    ``or`` = max give Kleene logic (the evaluators compile formulas to min/max)."""
    assert len(Uncertain) == 3
    assert {Uncertain(FALSE_I), Uncertain(UNKNOWN_I), Uncertain(TRUE_I)} == set(Uncertain)
    assert Uncertain(FALSE_I) is Uncertain.FALSE
    assert Uncertain(UNKNOWN_I) is Uncertain.UNKNOWN
    assert Uncertain(TRUE_I) is Uncertain.TRUE
    assert min(TRUE_I, UNKNOWN_I) == UNKNOWN_I and min(FALSE_I, UNKNOWN_I) == FALSE_I
    assert max(FALSE_I, UNKNOWN_I) == UNKNOWN_I and max(TRUE_I, UNKNOWN_I) == TRUE_I
    assert [u.is_certainly() for u in (Uncertain.FALSE, Uncertain.UNKNOWN, Uncertain.TRUE)] == [
        False,
        False,
        True,
    ]
    for u in Uncertain:
        with pytest.raises(TypeError):
            bool(u)


# -- monitor/frames.py ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaw_rate", "speed", "k"),
    [(0.5, 0.5, 1.0), (-0.1, 0.25, -0.4), (0.3, 3.0, 0.1), (0.02, 1e-3, 20.0)],
)
def test_curvature_at_slow_speeds(yaw_rate: float, speed: float, k: float) -> None:
    """k = psi_dot / v for every v > 0, slow ones included (docs/model.md, "Plant"): a
    rover creeping at 0.5 m/s turning at 0.5 rad/s drives a 1 m radius."""
    assert curvature_from_yaw_rate(yaw_rate, speed) == pytest.approx(k, rel=1e-15)


@pytest.mark.parametrize("speed", [0.0, -0.0, -1.0, math.inf, math.nan])
def test_curvature_undefined_without_forward_speed(speed: float) -> None:
    with pytest.raises(ValueError):
        curvature_from_yaw_rate(0.1, speed)


# -- monitor/model.py: the fallback and the steering arc (docs/model.md, "Fallback") --------


def _smallest_float_at_least(value: Fraction) -> float:
    f = float(value)
    return math.nextafter(f, math.inf) if Fraction(f) < value else f


@pytest.mark.parametrize(
    ("v", "B", "T", "expected"),
    [
        (1.0, 2.0, 0.1, -2.0),  # v / T = 10 > B: brake at B
        (0.1, 2.0, 0.1, -1.0),  # v / T = 1 < B: stop exactly at T
        (0.2, 2.0, 0.1, -2.0),  # v / T = 2 = B: both
        (0.0, 2.0, 0.1, 0.0),  # standing still: no reverse
        (-0.5, 2.0, 0.1, 0.0),
    ],
)
def test_fallback_acceleration_by_hand(v: float, B: float, T: float, expected: float) -> None:
    """max(-B, -v/T), and 0 at v <= 0 (docs/model.md, "Fallback")."""
    a = fallback_acceleration(v, B, T)
    assert a == expected
    assert Fraction(v) + Fraction(a) * Fraction(T) >= 0 or v <= 0


def test_fallback_acceleration_is_the_smallest_float_at_least_max_of_minus_b_and_minus_v_over_t() -> (
    None
):
    """Not merely -B <= a <= 0 (a = 0 passes that): a is max(-B, -v/T) in exact
    arithmetic, rounded up to the nearest float (toward zero: v + a T >= 0 exactly),
    so the fallback brakes as hard as the model allows."""
    rng = random.Random(5)
    brake_at_b = stop_at_t = rounded = 0
    for _ in range(3000):
        v = rng.choice([rng.uniform(0.0, 0.5), rng.uniform(0.0, 10.0)])
        B = rng.uniform(0.5, 8.0)
        T = rng.uniform(0.01, 0.5)
        exact = max(-Fraction(B), -Fraction(v) / Fraction(T))
        expected = _smallest_float_at_least(exact)
        a = fallback_acceleration(v, B, T)
        assert a == expected, (v, B, T)
        if exact == -Fraction(B):
            brake_at_b += 1
        else:
            stop_at_t += 1
            rounded += float(-v / T) != a
    assert brake_at_b > 100 and stop_at_t > 100 and rounded > 100


@pytest.mark.parametrize(
    ("x", "y", "k"),
    [
        (0.0, 1.0, 2.0),  # the waypoint 1 m to the left: a half circle of radius 1/2
        (1.0, 1.0, 1.0),  # a quarter circle of radius 1 centred at (0, 1)
        (-1.0, 1.0, 1.0),  # three quarters of the same circle
        (1.0, -1.0, -1.0),  # to the right: turn right
        (2.0, 0.0, 0.0),  # straight ahead
        (0.0, 0.0, 0.0),  # at the waypoint: no arc, wheels straight
        (0.0, -4.0, -0.5),
    ],
)
def test_steering_curvature_by_hand(x: float, y: float, k: float) -> None:
    assert steering_curvature(x, y) == k


def test_steering_curvature_is_the_arc_through_the_waypoint() -> None:
    """The circle tangent to the heading at the robot with curvature k (centre (0, 1/k))
    passes through the waypoint: x^2 + (y - 1/k)^2 = 1/k^2, i.e. k (x^2 + y^2) = 2 y."""
    rng = random.Random(3)
    for _ in range(2000):
        x, y = rng.uniform(-50.0, 50.0), rng.uniform(-50.0, 50.0)
        k = steering_curvature(x, y)
        residual = Fraction(k) * (Fraction(x) ** 2 + Fraction(y) ** 2) - 2 * Fraction(y)
        assert abs(residual) <= 1e-12 * (x * x + y * y) * abs(k) + 1e-300
        assert (k > 0) == (y > 0) and (k < 0) == (y < 0)


# -- adapters/mavlink_mapping.py: the command and setpoint mapping ----------------------
PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
T_NS = 100_000_000


def _target(mask: int, vx: float, vy: float, *, frame: int, yaw_rate: float = 0.0) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, 0.0, 0.0, 0.0, vx, vy, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate
    )


def _command(*, k: float = 0.0, a: float = 0.0, v_basis: float, v_target: float) -> Command:
    return make_command(
        k=k, a=a, v_target=v_target, v_basis=v_basis,
        decided_ns=10**12, valid_until_ns=10**12 + T_NS,
    )  # fmt: skip


def _quaternion(yaw: float, pitch: float, roll: float) -> list[float]:
    """(w, x, y, z) of the NED-to-body rotation yaw about z, then pitch about y, then
    roll about x: the product of the three axis quaternions (Hamilton convention)."""

    def mul(p: tuple[float, ...], q: tuple[float, ...]) -> tuple[float, ...]:
        w1, x1, y1, z1 = p
        w2, x2, y2, z2 = q
        return (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        )

    qz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    qy = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
    qx = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    return list(mul(mul(qz, qy), qx))


@pytest.mark.parametrize(
    ("yaw", "pitch", "roll"), [(0.7, 0.2, 0.3), (-2.0, -0.15, 0.4), (2.5, 0.3, -0.35)]
)
def test_quaternion_yaw_of_a_tilted_vehicle(yaw: float, pitch: float, roll: float) -> None:
    """The heading of a vehicle rolled and pitched on a slope is still its yaw (the
    existing tests use level quaternions only, where x = y = 0)."""
    assert quaternion_yaw(_quaternion(yaw, pitch, roll)) == pytest.approx(yaw, abs=1e-12)


@pytest.mark.parametrize(("a", "v_sample"), [(-1.5, 0.25), (1.0, 0.5), (-1.5, 2.0), (2.0, 0.0)])
def test_a_legacy_command_starts_from_its_sample_speed(a: float, v_sample: float) -> None:
    """A command without its profile (v_basis = 0, from an engine before the execution
    contract) has v_target = max(0, v + a T) for the sample speed v: its profile starts
    at v (including where v + a T is small, just above a T's worth of braking)."""
    legacy = _command(a=a, v_basis=0.0, v_target=max(0.0, v_sample + a * PARAMS.T))
    assert profile_basis(legacy, PARAMS.T) == pytest.approx(v_sample, abs=1e-12)


@pytest.mark.parametrize(("a", "v_basis"), [(2.0, 1.0), (-1.5, 1.0), (-1.5, 0.1), (0.0, 0.7)])
def test_a_command_with_its_profile_starts_from_v_basis(a: float, v_basis: float) -> None:
    for v_target in (max(0.0, v_basis + a * PARAMS.T), 0.0, v_basis / 2):
        # At or below its profile's end (a capped target too) it is never read as legacy.
        if v_target <= max(0.0, v_basis + a * PARAMS.T):
            assert (
                profile_basis(_command(a=a, v_basis=v_basis, v_target=v_target), PARAMS.T)
                == v_basis
            )


def test_profile_speed_one_second_on_is_v_basis_plus_a() -> None:
    """v(decided + 1 s) = v_basis + a * 1 s, to the rounding of the sum (not a
    relative 1e-6: nanoseconds are 1e-9 s)."""
    brake = _command(a=-1.5, v_basis=9.85, v_target=9.7)
    t = brake.decided_ns + 10**9
    assert abs(profile_speed(brake, t, PARAMS.T) - (9.85 - 1.5)) <= 1e-12
    assert abs(profile_speed(brake, t + 2 * 10**9, PARAMS.T) - (9.85 - 4.5)) <= 1e-12
    assert profile_speed(brake, brake.decided_ns - 5 * 10**9, PARAMS.T) == 9.85


@pytest.mark.parametrize("v_sensed", [None, 0.0, 1.0, 2.5])
def test_the_setpoint_has_no_sideways_velocity(v_sensed: float | None) -> None:
    """The model's rover moves along its heading (docs/model.md, Plant): body vy is 0."""
    sp = actuation_setpoint(
        _command(k=0.3, a=1.0, v_basis=1.0, v_target=1.1),
        10**12,
        lead_ns=10**7,
        period_s=PARAMS.T,
        v_sensed=v_sensed,
        wp_speed=5.0,
    )
    assert sp.vy == 0.0 and sp.vx > 0.0
    assert (sp.coordinate_frame, sp.type_mask) == (MAV_FRAME_BODY_NED, 1479)


@pytest.mark.parametrize("vx", [0.0, -0.0])
def test_a_velocity_stop_is_a_stop(vx: float) -> None:
    """vx = vy = 0 (signed zeros too) with only the velocity used: stop, no turn; the
    acceleration brakes toward 0 from the sensed 1 m/s: max(-B, -1 / T) = -1.5."""
    for frame in (MAV_FRAME_BODY_NED, MAV_FRAME_LOCAL_NED):
        out = map_position_target_local_ned(
            _target(MASK_VELOCITY, vx, 0.0, frame=frame), Sensed(0.3, 1.0), PARAMS, 2.0
        )
        assert (out.kind, out.v_cmd, out.yaw_rate_ccw, out.k, out.a) == (
            "velocity",
            0.0,
            0.0,
            0.0,
            -1.5,
        )


@pytest.mark.parametrize(("vx", "vy"), [(math.inf, 0.0), (1.0, -math.inf), (-math.inf, 0.0)])
def test_an_infinite_velocity_is_rejected(vx: float, vy: float) -> None:
    """An infinite forward speed would map to (k, a) = (0, A), finite: it must be
    rejected for the field, not pass as "accelerate at A"."""
    for frame in (MAV_FRAME_BODY_NED, MAV_FRAME_LOCAL_NED):
        with pytest.raises(MavlinkError, match="finite"):
            map_position_target_local_ned(
                _target(MASK_VELOCITY_YAW_RATE, vx, vy, frame=frame, yaw_rate=0.1),
                Sensed(0.0, 1.0),
                PARAMS,
                2.0,
            )


def test_a_curvature_that_overflows_is_rejected() -> None:
    """A finite yaw rate over a tiny forward speed overflows k to inf (a finite): the
    setpoint is not representable and must not reach the monitor."""
    with pytest.raises(MavlinkError, match="not finite"):
        intent("velocity+yaw_rate", 1e-300, 1e10, Sensed(0.0, 1.0), PARAMS)


# -- gateway/engine.py: the command as executed, the blind brake, plan progress -------
MS = 1_000_000


def _plan(eps_wp: float = 60.0, vh_c: float = 18.0) -> Any:
    return make_plan(
        "line",
        [("S", 0.0, 0.0, 0.0, 18.0), ("C", eps_wp, 0.0, 0.0, vh_c), ("D", 200.0, 0.0, 0.0, 18.0)],
        [("S", "C"), ("C", "D")],
    )


class _Rig:
    """One engine on a fake clock (as tests/test_execution_rules.py's Rig)."""

    def __init__(self, params: ModelParams = PARAMS, plan: Any = None, **config: Any) -> None:
        config = {"max_clock_skew_s": 0.001, "actuation_bound_s": 0.001, **config}
        self.params = params
        self.engine = Engine(EngineConfig(vehicle="r1", params=params, **config), plan or _plan())
        self.mono = 5_000 * MS
        self.wall = 1_800_000_000 * 10**9
        self.seq = 0

    def now(self) -> Clock:
        return Clock(self.mono, self.wall)

    def state(self, east: float, v: float, **kw: Any) -> Any:
        self.seq += 1
        sample = StateSample(
            vehicle="r1",
            seq=self.seq,
            stamp_ns=self.wall + self.seq,
            east=east,
            north=0.0,
            psi=0.0,
            v=v,
            **kw,
        )
        return self.engine.on_state(sample, self.now())

    def setpoint(self, k: float = 0.0, a: float = 0.0) -> Any:
        self.seq += 1
        sp = Setpoint(
            vehicle="r1",
            seq=self.seq,
            stamp_ns=self.wall - MS + self.seq,
            waypoint=self.engine.current_waypoint,
            k=k,
            a=a,
        )
        return self.engine.on_setpoint(sp, self.now())


@pytest.mark.parametrize(
    ("cap", "v", "a"),
    [
        (5.0, 4.9, 3.5),
        (5.0, 4.99, 0.105),  # a T passes the cap, a - T would not
        (5.0, 4.7, 3.3),
        (5.0, 4.93, 1.1),
        (0.45, 0.15, 3.5),  # (cap - v) / T rounds up: v + a T lands above the cap
        (0.45, 0.16, 3.2),
    ],
)
def test_a_capped_command_reaches_the_cap_at_t_and_not_above(
    cap: float, v: float, a: float
) -> None:
    """Past a speed-target actuator's cap the executed acceleration is the one that
    reaches the cap at the end of the cycle (docs/model.md, Plant: constant a over T):
    (cap - v) / T for the profile's start v, never a profile above the cap."""
    rig = _Rig(speed_cap_mps=cap)
    rig.state(0.0, v)
    out = rig.setpoint(a=a)
    command = out.command
    assert out.record.outcome == "accepted" and command is not None
    assert command.reason == "accepted-capped"
    v0 = command.v_basis
    assert v0 + a * PARAMS.T > cap  # the setpoint as proposed would pass the cap
    assert v0 + command.a * PARAMS.T <= cap
    assert command.a == pytest.approx((cap - v0) / PARAMS.T, abs=1e-9)
    assert command.v_target == pytest.approx(cap, abs=1e-9) and command.v_target <= cap


@pytest.mark.parametrize(("v", "a"), [(2.0, 1.0), (4.0, 0.5), (4.9, 1.0)])
def test_a_command_within_the_cap_is_sent_as_proposed(v: float, a: float) -> None:
    rig = _Rig(speed_cap_mps=5.0)
    rig.state(0.0, v)
    out = rig.setpoint(a=a)
    command = out.command
    assert out.record.outcome == "accepted" and command is not None
    assert (command.reason, command.a) == ("accepted", a)


def test_no_state_yet_brakes_at_b_with_the_wheels_straight() -> None:
    """docs/model.md, "Fallback" with no state ever sensed: a = -B, k = 0 (no steering
    without knowing where the waypoint is)."""
    rig = _Rig()
    out = rig.setpoint(k=0.4, a=1.0)
    command = out.command
    assert command is not None and command.reason == "brake-blind"
    assert (command.k, command.a) == (0.0, -PARAMS.B)


@pytest.mark.parametrize(("eps", "inside", "outside"), [(0.5, 0.45, 0.55), (2.0, 1.9, 2.1)])
def test_the_goal_ball_has_radius_eps(eps: float, inside: float, outside: float) -> None:
    """The plan advances once the rover is certainly within eps of the waypoint, not 1 m
    (with eps = 1 both eps^2 and eps / eps are 1: the other tests cannot tell)."""
    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=eps)
    near = _Rig(params)
    near.state(60.0 - inside, 0.5)
    assert near.engine.current_waypoint == "D"
    far = _Rig(params)
    far.state(60.0 - outside, 0.5)
    assert far.engine.current_waypoint == "C"


@pytest.mark.parametrize(("east", "steers"), [(59.0, True), (60.0, False)])
def test_the_fallback_steers_only_toward_a_waypoint_ahead(east: float, steers: bool) -> None:
    """docs/model.md, "Fallback" and "Plans": the arc k* = 2 y / (x^2 + y^2) keeps Ann for a
    waypoint ahead (x > 0); at x = 0 it is a half circle, which plans never ask for, so
    the fallback holds the curvature instead. Rover 10 m right of C's line, at rest."""
    rig = _Rig()
    rig.engine.on_state(
        StateSample(
            vehicle="r1", seq=1, stamp_ns=rig.wall + 1, east=east, north=-10.0, psi=0.0, v=0.0
        ),
        rig.now(),
    )
    rig.seq = 1
    out = rig.setpoint(k=5.0)  # far off the annulus: rejected by the monitor
    command = out.command
    assert out.record.reasons[0] == "monitor" and command is not None
    x = 60.0 - east
    if steers:
        assert command.reason == "brake-steer"
        assert command.k == pytest.approx(2 * 10.0 / (x * x + 100.0), rel=1e-12)
    else:
        assert (command.reason, command.k) == ("brake-hold", 0.0)


def test_a_blind_brake_commands_no_speed() -> None:
    """With no state ever sensed the brake's profile starts at 0 m/s (a speed, never
    negative: docs/model.md, v >= 0) and its target is 0."""
    rig = _Rig()
    command = rig.setpoint(a=1.0).command
    assert command is not None and command.reason == "brake-blind"
    assert (command.v_basis, command.v_target) == (0.0, 0.0)


def test_the_project_policy_is_read_by_value() -> None:
    """A policy string built at run time (not the interned literal) still selects the
    projection: 2 m before C (vh 5) at 4.9 m/s, a = A fails the monitor and is
    projected to a checked acceleration, as test_engine's projection test."""
    policy = "".join(["pro", "ject"])
    rig = _Rig(plan=_plan(vh_c=5.0), fallback_policy=policy)
    rig.state(58.0, 4.9)
    out = rig.setpoint(a=3.5)
    assert out.record.reasons == ("monitor", "projected")
    assert out.command is not None and out.command.a < 3.5


# -- monitor/predict.py: the enclosure along the decisions in force --------------------


def _arc_truth(x: float, y: float, k: float, s: float) -> tuple[float, float]:
    """The waypoint (x, y) seen from the robot after it drove an arc of curvature k and
    length s from the origin heading +x (docs/model.md, Plant), by rotating the world."""
    if k == 0.0:
        px, py, th = s, 0.0, 0.0
    else:
        th = k * s
        px, py = math.sin(th) / k, (1.0 - math.cos(th)) / k
    dx, dy = x - px, y - py
    return math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy


@pytest.mark.parametrize(
    ("x", "y", "v", "tau", "k", "a"),
    [
        (20.0, 1.0, 5.0, 0.1, 0.0, 0.0),
        (20.0, -3.0, 5.0, 0.2, 0.5, 0.0),
        (-4.0, 2.0, 10.0, 0.05, -0.2, 1.0),
        (8.0, 8.0, 2.0, 0.3, 0.1, -1.5),
        (15.0, 0.0, 0.1, 0.3, 0.3, -1.5),  # brakes to a stop within the piece
    ],
)
def test_an_exact_piece_predicts_the_exact_arc(
    x: float, y: float, v: float, tau: float, k: float, a: float
) -> None:
    """With nothing uncertain (a point box, one duration, one k, one a) the enclosure
    is the closed-form motion itself, to rounding: not merely somewhere inside a wide
    box (the soundness tests in test_predict.py pass for any wider box)."""
    stop = -v / a if a < 0.0 else math.inf
    s = v * min(tau, stop) + 0.5 * a * min(tau, stop) ** 2
    v_end = max(0.0, v + a * tau)
    tx, ty = _arc_truth(x, y, k, s)
    out = advance(Enclosure(x, y, 0.0, v, v), Piece(tau, tau, k, k, a, a))
    assert abs(out.x - tx) <= 1e-9 and abs(out.y - ty) <= 1e-9
    assert out.r <= 1e-9
    assert out.v_lo <= v_end <= out.v_hi and out.v_hi - out.v_lo <= 1e-9


def test_a_curvature_interval_widens_by_its_own_width_only() -> None:
    """k in [0.9, 1.1] over 0.5 m from a waypoint 3 m ahead: the truth for every k in
    the interval lies in the box, and the box is no wider than a few times the spread
    of the truths (the bound's dk is the half-width 0.1, not a product of the k's)."""
    x, y, v, tau = 3.0, 0.0, 5.0, 0.1
    out = advance(Enclosure(x, y, 0.0, v, v), Piece(tau, tau, 0.9, 1.1, 0.0, 0.0))
    truths = [_arc_truth(x, y, 0.9 + 0.2 * i / 50, v * tau) for i in range(51)]
    spread = max(max(abs(tx - out.x), abs(ty - out.y)) for tx, ty in truths)
    assert spread <= out.r <= 4.0 * spread


def test_widen_adds_exactly_the_allowance() -> None:
    box = Enclosure(10.0, -2.0, 0.25, 3.0, 3.5)
    assert widen(box, 0.0, 0.0) == box  # no allowance: the same box
    wider = widen(box, 0.5, 0.0)
    assert wider.r >= 0.75 and wider.r == pytest.approx(0.75, abs=1e-12)
    assert (wider.x, wider.y) == (10.0, -2.0)
    faster = widen(box, 0.0, 0.2)
    assert faster.r == pytest.approx(0.25, abs=1e-12) and faster.r >= 0.25
    assert faster.v_lo <= 2.8 and faster.v_lo == pytest.approx(2.8, abs=1e-11)
    assert faster.v_hi >= 3.7 and faster.v_hi == pytest.approx(3.7, abs=1e-12)
    assert widen(Enclosure(0.0, 0.0, 0.0, 0.1, 0.2), 0.0, 0.5).v_lo == 0.0  # never < 0


@pytest.mark.parametrize(("k", "s"), [(0.5, 0.5), (-0.3, 1.0), (0.0, 1.0)])
def test_an_exact_piece_turns_the_box_without_growing_it(k: float, s: float) -> None:
    """A square of half-width r turned by th is enclosed by the square of half-width
    r (|cos th| + |sin th|) and by no smaller one: the heading's uncertainty adds nothing
    when k and the length are exact (v 5 m/s for s / 5 seconds)."""
    r = 0.1
    th = k * s
    out = advance(Enclosure(20.0, 1.0, r, 5.0, 5.0), Piece(s / 5.0, s / 5.0, k, k, 0.0, 0.0))
    turned = r * (abs(math.cos(th)) + abs(math.sin(th)))
    assert turned <= out.r <= turned + 1e-9
