"""Deliberate bugs, each caught (issue 13, "Done when", first bullet).

A review seeded the trusted core with bugs one at a time and found several that no test
noticed. Here each of them is applied in-process by monkeypatching (``BUGS``), and a
check of the suite is run on the real code (it must pass) and under the bug (it must
fail). Every check judges against an oracle that does not share the code it checks:

- docs/model.md's controller monitor written out below in exact rationals (``fractions``),
  not compiled from ``monitor/model.py``'s trees;
- docs/model.md's plant in closed form (the true state a decision is executed at);
- docs/model.md's fallback a = max(-B, -v/T), stepped to the nearest float that keeps
  v + a T >= 0 exactly (as ``fallback_acceleration``'s docstring states);
- the true trajectory of ``sim/ground_truth.py``'s ContractActuator and of the ArduPilot
  emulator ``sim/mavlink_vehicle.py``, with MAVLink's sign convention (common.xml:
  yaw rates clockwise-positive, NED) as the oracle of a turn's direction.

| bug | patched | caught by |
|---|---|---|
| outward rounding removed | ``arith.up``/``down`` (and their imports in engine, predict), the interval evaluator's ``_dn``/``_nx``, numpy's ``nextafter`` | ``check_ctrl_agrees_with_model_md`` |
| fallback a = 0 | ``model``/``engine.fallback_acceleration`` | ``check_fallback_is_the_models`` |
| ``aged_box`` returns its input | ``engine.aged_box`` | ``check_an_aged_state_is_not_taken_as_current`` |
| prediction does not move or widen | ``predict.advance`` returns its input | ``check_the_prediction_follows_the_decision_in_force`` |
| both of the last two | both | ``check_an_aged_state_is_not_taken_as_current`` |
| ``Go.upper`` comparison flipped | ``monitor.CTRL``, ``monitor.GO_ONLY`` rebuilt from a mutated tree | ``check_ctrl_agrees_with_model_md`` |
| MAVLink yaw-rate sign flipped in / out | ``mavlink_mapping.yaw_rate_ned_to_ccw`` / ``yaw_rate_ccw_to_ned`` | ``check_the_vehicle_turns_as_asked`` |
| ``valid_until`` = decision + 30 T | ``Engine._command`` | ``check_the_actuator_stops_after_the_gateway_dies`` |
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import re
from collections.abc import Callable, Iterator
from fractions import Fraction as Q
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import msgspec
import numpy as np
import pytest
import roverguard.adapters.mavlink_mapping as mavlink_mapping
import roverguard.gateway.engine as engine_module
import roverguard.monitor.arith as arith
import roverguard.monitor.checks as monitor
import roverguard.monitor.model as model
import roverguard.monitor.predict as predict
from roverguard.monitor.checks import check_ctrl
from roverguard.monitor.expr import And, Cmp, Formula, Monitor, Or
from roverguard.monitor.frames import Pose
from roverguard.schemas.messages import Command
from roverguard.schemas.model import ModelParams, RelativeWaypoint
from roverguard.sim.ground_truth import ContractActuator
from test_engine import PARAMS, Rig
from test_monitor import _ctrl_case

# ----------------------------------------------------------------------------- oracles


def model_md_ctrl(values: dict[str, float]) -> bool:
    """docs/model.md "Controller monitor" (Feas and Go, v >= 0) in exact rationals, written
    from docs/model.md's text (not from monitor/model.py's trees)."""
    x, y, v, k, a = (Q(values[n]) for n in ("x", "y", "v", "k", "a"))
    vl, vh, A, B, T, eps = (Q(values[n]) for n in ("vl", "vh", "A", "B", "T", "eps"))
    f = (1 + abs(k) * eps) ** 2
    d = max(abs(x), abs(y))
    w = v + a * T
    ann = abs(k) * eps <= 1 and abs(k * (x * x + y * y - eps * eps) / 2 - y) < eps
    feas = ann and x > 0 and 0 <= vl < vh and vh - vl >= A * T and vh - vl >= B * T
    travel = v * T + a * T * T / 2
    go = (
        -B <= a <= A
        and w >= 0
        and ((v <= vh and w <= vh) or f * (travel + (w * w - vh * vh) / (2 * B)) + eps <= d)
        and ((vl <= v and vl <= w) or f * (travel + (vl * vl - w * w) / (2 * A)) + eps <= d)
    )
    return feas and go and v >= 0


def model_md_fallback(v: float, B: float, T: float) -> float:
    """docs/model.md "Fallback": a = max(-B, -v/T), as the float nearest it from above (toward
    0, so v + a T >= 0 holds exactly): -B when -B >= -v/T, else the smallest float at
    or above -v/T; 0 at rest."""
    if v <= 0.0:
        return 0.0
    real = max(Q(-B), -Q(v) / Q(T))
    candidate = float(real)
    if Q(candidate) < real:
        candidate = math.nextafter(candidate, math.inf)
    return candidate


def plant(x: float, y: float, v: float, k: float, a: float, t: float) -> tuple[float, float, float]:
    """docs/model.md "Plant", closed form for constant k and a (stopping at v = 0)."""
    if a < 0.0:
        t = min(t, v / -a)
    s = v * t + a * t * t / 2.0
    th = k * s
    px, py = (s, 0.0) if k == 0.0 else (math.sin(th) / k, (1.0 - math.cos(th)) / k)
    dx, dy = x - px, y - py
    c, si = math.cos(th), math.sin(th)
    return c * dx + si * dy, -si * dx + c * dy, v + a * t


# ----------------------------------------------------------------------------- checks


def check_ctrl_agrees_with_model_md() -> None:
    """The sound point monitor's verdict is docs/model.md's, exactly, on boundary-targeted
    cases (test_monitor's generator) and on the Go.brake case where v + a T rounds to
    0 in floats but is negative in the reals (test_monitor)."""
    rng = np.random.default_rng(20240613)
    disagreements = []
    for _ in range(4000):
        case = _ctrl_case(rng)
        params = ModelParams(A=case["A"], B=case["B"], T=case["T"], eps=case["eps"])
        wp = RelativeWaypoint(x=case["x"], y=case["y"], vl=case["vl"], vh=case["vh"])
        got = check_ctrl(params, case["v"], wp, case["k"], case["a"]).ok
        if got != model_md_ctrl(case):
            disagreements.append(case)
    v, T = 0.13436424411240122, 0.1771150605405849
    brake = {"x": 12.0, "y": 0.5, "v": v, "k": 0.01, "a": -v / T, "vl": 0.0, "vh": 6.0}
    brake |= {"A": 3.5, "B": 1.5, "T": T, "eps": 1.0}
    assert not model_md_ctrl(brake)
    params = ModelParams(A=3.5, B=1.5, T=T, eps=1.0)
    wp = RelativeWaypoint(x=12.0, y=0.5, vl=0.0, vh=6.0)
    if check_ctrl(params, v, wp, 0.01, -v / T).ok:
        disagreements.append(brake)
    assert not disagreements, (
        f"{len(disagreements)} verdicts differ from docs/model.md: {disagreements[:3]}"
    )


def check_fallback_is_the_models() -> None:
    """The fallback is docs/model.md's max(-B, -v/T), stepped as documented (not merely in
    [-B, 0] with v + a T >= 0, which a = 0 satisfies) -- as a function and as the
    engine's command on a rejected setpoint, for the fastest speed its box allows."""
    rng = np.random.default_rng(7)
    for _ in range(3000):
        v, B, T = (
            float(rng.uniform(0, 3)),
            float(rng.uniform(0.5, 5)),
            float(rng.uniform(0.01, 0.5)),
        )
        got = model.fallback_acceleration(v, B, T)
        assert got == model_md_fallback(v, B, T), (
            f"fallback is not docs/model.md's: {got} at {v, B, T}"
        )
    for v in (0.05, 0.1, 2.0):  # below, at and above B T = 0.15
        rig = Rig()
        rig.state(5.0, 0.0, v=v)
        out = rig.setpoint(k=0.0, a=9.0)  # a > A: the monitor rejects it
        record = out.record
        assert record.outcome == "rejected" and out.command is not None
        assert record.relative is not None
        # Braking for the fastest speed the box allows (engine rule 7's fallback).
        v_high = math.nextafter(record.relative.v + record.relative.dv, math.inf)
        expected = model_md_fallback(v_high, PARAMS.B, PARAMS.T)
        assert out.command.a == expected, (
            f"fallback is not docs/model.md's: the engine braked at {out.command.a} for v = {v}"
        )


# The one sample of test_state_age: 4.9 m/s, 2.362 m before waypoint b (vh = 5): a = A
# is admissible there, not once the robot has driven on.
GAP_M, SPEED, VH = 2.362, 4.9, 5.0
REJECTS_AT_TRUTH = "accepted what docs/model.md rejects at the true state"


def _exact_at(x: float, v: float, a: float) -> bool:
    values = {"x": x, "y": 0.0, "v": v, "k": 0.0, "a": a, "vl": 0.0, "vh": VH}
    return model_md_ctrl(values | {"A": PARAMS.A, "B": PARAMS.B, "T": PARAMS.T, "eps": PARAMS.eps})


def check_an_aged_state_is_not_taken_as_current() -> None:
    """No decision in force (rule "aged"): a = A proposed 80 ms after the only sample.
    At the sample docs/model.md's monitor accepts it; at the true state then (the rover drove
    on at its speed, one motion the plant allows) it rejects it: so must the engine."""
    rig = Rig(max_state_age_s=0.2)
    rig.state(20.0 - GAP_M, 0.0, v=SPEED)
    assert _exact_at(GAP_M, SPEED, PARAMS.A)  # fine on the sample itself
    rig.advance(80)
    x_true, _, v_true = plant(GAP_M, 0.0, SPEED, 0.0, 0.0, 0.080 + rig.config.actuation_bound_s)
    assert not _exact_at(x_true, v_true, PARAMS.A)  # not at the state it acts on
    out = rig.setpoint(k=0.0, a=PARAMS.A)
    assert out.record.outcome == "rejected", f"{REJECTS_AT_TRUTH}: {out.record.relative}"


def check_the_prediction_follows_the_decision_in_force() -> None:
    """A decision in force (a = 0, accepted), a sample measured under it 5 ms later, and
    20 ms after that sample a = A is proposed (rule "predicted": the sample carried
    along a = 0). docs/model.md accepts a = A at the sample but rejects it at the true state
    the plant has taken the rover to by then: so must the engine."""
    # (Almost) no skew or actuation slack: the decision is in force at the next sample;
    # no allowance for motion beyond the model (it alone would reject here).
    rig = Rig(
        max_clock_skew_s=1e-6,
        actuation_bound_s=0.0,
        model_deviation_mps=0.0,
        model_deviation_mps2=0.0,
    )
    before, _, _ = plant(GAP_M, 0.0, SPEED, 0.0, 0.0, -0.005)  # 5 ms earlier
    rig.state(20.0 - before, 0.0, v=SPEED)
    assert rig.setpoint(k=0.0, a=0.0).record.outcome == "accepted"
    rig.advance(5)
    rig.state(20.0 - GAP_M, 0.0, v=SPEED)
    rig.advance(20)
    x_true, _, v_true = plant(GAP_M, 0.0, SPEED, 0.0, 0.0, 0.020)
    assert _exact_at(GAP_M, SPEED, PARAMS.A) and not _exact_at(x_true, v_true, PARAMS.A)
    out = rig.setpoint(k=0.0, a=PARAMS.A)
    relative = out.record.relative
    assert relative is not None and relative.rule == "predicted", relative
    assert out.record.outcome == "rejected", f"{REJECTS_AT_TRUTH}: {relative}"


def check_the_actuator_stops_after_the_gateway_dies() -> None:
    """Ground truth (ContractActuator): a rover driven by the engine at 2 m/s; then the
    gateway dies (no decision, no watchdog). docs/model.md's T is the longest time between
    decisions, so the actuator may follow the last command for at most T and then
    brakes on its own (at B): it drives at most v T + v^2 / (2 B) after the last
    decision, whatever the engine put in the command."""
    rig = Rig(max_state_age_s=0.1)
    start = rig.mono
    truck = ContractActuator(Pose(0.0, 0.0, 0.0), PARAMS, start_ns=start, start_v=2.0)
    last: Command | None = None
    for step in range(40):  # 0.8 s: a state every 20 ms, a setpoint every other one
        rig.advance(20)
        truck.advance_to(rig.mono)
        truth = truck.truth()
        rig.state(truth.east, truth.north, truth.psi, truth.v)
        if step % 2:
            out = rig.setpoint(k=0.0, a=0.0)
            assert out.command is not None
            truck.receive(out.command)
            last = out.command
    assert last is not None and last.source == "accepted"
    at_death = truck.truth()
    v0 = at_death.v
    truck.advance_to(last.decided_ns + 2 * 10**9)
    after = truck.truth()
    driven = math.hypot(after.east - at_death.east, after.north - at_death.north)
    allowed = v0 * PARAMS.T + v0 * v0 / (2 * PARAMS.B) + 1e-6
    assert driven <= allowed, f"drove {driven:.3f} m after the gateway died (at most {allowed:.3f})"
    assert after.v == 0.0


def check_the_vehicle_turns_as_asked() -> None:
    """In-process MAVLink loop (engine, watchdog, bridge; the ArduPilot emulator; a
    pymavlink offboard client): the client asks a right turn, 0.05 rad/s clockwise at
    1 m/s (MAVLink yaw rates are clockwise-positive, common.xml), which the monitor
    accepts (k = -0.05 keeps the waypoint 6 m ahead on its annulus). The gateway must
    check k < 0 and the true vehicle must turn right (its ENU heading falls), at about
    k times the distance driven."""
    from plans import line_ab
    from roverguard.gateway.engine import Engine
    from roverguard.schemas.config import EngineConfig
    from roverguard.sim.mavlink_vehicle import MavlinkVehicle
    from test_mavlink_bridge import config, start_bridged_gateway, velocity, wait_for

    plan = line_ab("short", 6.0, 5.0)
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, armed=True).start()
    engine = Engine(
        EngineConfig(
            vehicle="r1",
            params=PARAMS,
            max_state_age_s=0.2,
            max_setpoint_age_s=0.2,
            max_clock_skew_s=0.05,
            speed_cap_mps=2.0,
        ),
        plan,
    )
    assert sim.port is not None
    gateway, recorder, bridge, client = start_bridged_gateway(engine, config(sim.port))
    rate_cw = 0.05
    try:
        client.heartbeat()
        assert wait_for(lambda: gateway.latest_state() is not None, timeout=10.0)
        client.stream = lambda: velocity(1.0, yaw_rate=rate_cw)
        assert wait_for(lambda: sim.snapshot()[1] > 0.9, timeout=5.0)
        pose0, _ = sim.snapshot()
        history0 = len(sim.history())
        assert wait_for(lambda: False, timeout=1.5) is False
        pose1, _ = sim.snapshot()
        client.stream = None
        trace = sim.history()[history0 - 1 :] if history0 else sim.history()
    finally:
        client.close()
        gateway.shutdown()
        bridge.close()
        sim.close()
    accepted = [d for d in recorder.snapshot() if d.outcome == "accepted" and d.setpoint]
    assert accepted, "no turn was accepted"
    # What the gateway checked: a right turn (k < 0), k = -rate / v_cmd.
    wrong = [d.setpoint.k for d in accepted if d.setpoint and not d.setpoint.k < 0.0]
    assert not wrong, f"the gateway checked a left turn for a right one: k = {wrong[:3]}"
    # What the vehicle did: its heading fell (clockwise), by about k times the distance.
    distance = sum(
        math.hypot(q[1].east - p[1].east, q[1].north - p[1].north)
        for p, q in itertools.pairwise(trace)
    )
    turned = math.remainder(pose1.psi - pose0.psi, math.tau)
    expected = -rate_cw / 1.0 * distance
    assert turned < 0.0, f"the vehicle turned left ({turned:+.4f} rad) when asked right"
    # (loose: fallbacks on a stalled host steer back toward the waypoint for a while)
    assert 0.5 * abs(expected) <= abs(turned) <= 1.5 * abs(expected), (turned, expected)


CHECKS: dict[str, Callable[[], None]] = {
    "ctrl": check_ctrl_agrees_with_model_md,
    "fallback": check_fallback_is_the_models,
    "aged": check_an_aged_state_is_not_taken_as_current,
    "predicted": check_the_prediction_follows_the_decision_in_force,
    "expiry": check_the_actuator_stops_after_the_gateway_dies,
    "turn": check_the_vehicle_turns_as_asked,
}


# ----------------------------------------------------------------------------- the bugs


def _identity_step(value: Any, _direction: Any = None) -> Any:
    return value


def no_outward_rounding(m: pytest.MonkeyPatch) -> None:
    """arith.up / down return their input, everywhere they are bound; the compiled
    interval evaluators' ``_dn`` / ``_nx`` (math.nextafter bound into their namespace
    by monitor/evaluate.py) too; the vectorised one's np.nextafter."""
    for module in (arith, engine_module, predict):
        for name in ("up", "down"):
            if hasattr(module, name):
                m.setattr(module, name, _identity_step)
    for compiled in (
        monitor.CTRL,
        monitor.PLANT,
        monitor.FEASIBLE,
        monitor.GO_ONLY,
        monitor.J,
        monitor.ANN,
    ):
        namespace = compiled.sound.function.__globals__
        m.setitem(namespace, "_dn", _identity_step)
        m.setitem(namespace, "_nx", _identity_step)
    m.setattr(np, "nextafter", _identity_step)
    m.setattr(monitor, "_NUMPY_CACHE", {})


def fallback_zero(m: pytest.MonkeyPatch) -> None:
    m.setattr(model, "fallback_acceleration", lambda v, B, T: 0.0)
    m.setattr(engine_module, "fallback_acceleration", lambda v, B, T: 0.0)


def aged_box_disabled(m: pytest.MonkeyPatch) -> None:
    def aged_box(
        relative: Any, params: Any, age_s: float, kappa: float, turn_slack: float = 0.0
    ) -> Any:
        return msgspec.structs.replace(relative, age_s=age_s, kappa=kappa)

    m.setattr(engine_module, "aged_box", aged_box)


def prediction_disabled(m: pytest.MonkeyPatch) -> None:
    m.setattr(predict, "advance", lambda box, piece: box)


def state_age_disabled(m: pytest.MonkeyPatch) -> None:
    """Both: the box is never carried to the actuation, by either rule."""
    aged_box_disabled(m)
    prediction_disabled(m)


def _flip(formula: Formula, name: str) -> Formula:
    if isinstance(formula, Cmp):
        if formula.name == name:  # lhs <= rhs becomes rhs <= lhs
            return Cmp(formula.name, formula.op, formula.rhs, formula.lhs)
        return formula
    parts = tuple(_flip(part, name) for part in formula.parts)
    return And(parts) if isinstance(formula, And) else Or(parts)


def go_upper_flipped(m: pytest.MonkeyPatch) -> None:
    """Go.upper's w <= vh reads vh <= w: the monitors compiled from the mutated tree."""

    def mutated(source: Monitor) -> Monitor:
        clauses = tuple(
            dataclasses.replace(c, formula=_flip(c.formula, "Go.upper.w<=vh"))
            if c.name == "Go.upper"
            else c
            for c in source.clauses
        )
        return Monitor(source.name + "-mutant", source.inputs, clauses)

    m.setattr(monitor, "CTRL", monitor._compile(mutated(model.CTRL_MONITOR)))
    m.setattr(monitor, "GO_ONLY", monitor._compile(mutated(model.GO)))


def yaw_sign_in(m: pytest.MonkeyPatch) -> None:
    m.setattr(mavlink_mapping, "yaw_rate_ned_to_ccw", lambda rate: rate)


def yaw_sign_out(m: pytest.MonkeyPatch) -> None:
    m.setattr(mavlink_mapping, "yaw_rate_ccw_to_ned", lambda rate: rate)


def valid_30_T(m: pytest.MonkeyPatch) -> None:
    original = engine_module.Engine._command
    span = round(30 * PARAMS.T * 1e9)

    def _command(self: Any, *args: Any, **kwargs: Any) -> Command:
        command: Command = original(self, *args, **kwargs)
        return msgspec.structs.replace(
            command,
            valid_until_ns=command.decided_ns + span,
            valid_until_wall_ns=command.valid_until_wall_ns - round(PARAMS.T * 1e9) + span,
        )

    m.setattr(engine_module.Engine, "_command", _command)


BUGS: dict[str, tuple[Callable[[pytest.MonkeyPatch], None], str, str]] = {
    # bug: (apply it, the check that catches it, what that check's failure says)
    "no-outward-rounding": (no_outward_rounding, "ctrl", "verdicts differ from docs/model.md"),
    "fallback-a-zero": (fallback_zero, "fallback", "fallback is not docs/model.md's"),
    "aged-box-disabled": (aged_box_disabled, "aged", REJECTS_AT_TRUTH),
    "prediction-disabled": (prediction_disabled, "predicted", REJECTS_AT_TRUTH),
    "state-age-disabled": (state_age_disabled, "aged", REJECTS_AT_TRUTH),
    "go-upper-flipped": (go_upper_flipped, "ctrl", "verdicts differ from docs/model.md"),
    "mavlink-yaw-sign-in": (yaw_sign_in, "turn", "checked a left turn for a right one"),
    "mavlink-yaw-sign-out": (yaw_sign_out, "turn", "the vehicle turned left"),
    "valid-until-30T": (valid_30_T, "expiry", "after the gateway died"),
}


@pytest.fixture(params=sorted(BUGS))
def bug(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """One deliberate bug, applied for the test's duration (undone after it)."""
    apply, _check, _says = BUGS[request.param]
    apply(monkeypatch)
    yield request.param


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("name", sorted(CHECKS))
def test_the_check_passes_on_the_real_code(name: str) -> None:
    CHECKS[name]()


def test_the_check_fails_under_the_bug(bug: str) -> None:
    """The check fails under the bug, and for the reason it exists (its message), not
    an unrelated precondition."""
    _apply, check, says = BUGS[bug]
    with pytest.raises(AssertionError, match=re.escape(says)):
        CHECKS[check]()
