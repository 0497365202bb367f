"""The box a decision is checked on holds the state the rover is in when the decision
takes effect (monitor/predict.py, gateway/engine.py ``_predicted``).

An independent truth: the model's plant (docs/model.md "Plant", closed-form arcs, braking
stopping at v = 0) executing the engine's own commands, each taking effect after a
random delay within the actuation bound; states measured from it at random times,
stamped by a sensor clock off by up to the skew bound, delivered after a random
transport delay. At every decision, the true relative waypoint and speed at several
times within the actuation window must lie in the box the engine checked (or, when it
split the box, in one of its parts).
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from dataclasses import dataclass

from hypothesis import given, settings
from hypothesis import strategies as st
from plans import line_ab
from roverguard.gateway.engine import Clock, Engine
from roverguard.monitor.predict import merge_stretches
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import RelativeBox

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
MS = 1_000_000
MONO0 = 10_000 * MS
WALL0 = 1_800_000_000 * 10**9
PLAN = line_ab("long", 400.0, 30.0)


@dataclass
class Truth:
    """The plant of docs/model.md, in the world frame: pose, speed, the (k, a) in force."""

    east: float
    north: float
    psi: float
    v: float
    k: float = 0.0
    a: float = 0.0

    def measured(self, seq: int, stamp_ns: int) -> StateSample:
        """What an exact sensor reports now: the pose and the speed, stamped ``stamp_ns``."""
        pose = {name: getattr(self, name) for name in ("east", "north", "psi", "v")}
        return StateSample(vehicle="r1", seq=seq, stamp_ns=stamp_ns, **pose)

    def advance(self, dt: float) -> None:
        v, a, k = self.v, self.a, self.k
        if a < 0.0 and v + a * dt < 0.0:
            s = v * v / (-2.0 * a)
            self.v = 0.0
        else:
            s = v * dt + 0.5 * a * dt * dt
            self.v = v + a * dt
        if k == 0.0:
            self.east += s * math.cos(self.psi)
            self.north += s * math.sin(self.psi)
        else:
            th = k * s
            self.east += (math.sin(self.psi + th) - math.sin(self.psi)) / k
            self.north += (math.cos(self.psi) - math.cos(self.psi + th)) / k
            self.psi += th

    def relative(self, east: float, north: float) -> tuple[float, float]:
        de, dn = east - self.east, north - self.north
        c, s = math.cos(self.psi), math.sin(self.psi)
        return c * de + s * dn, -s * de + c * dn


def _holds(box: RelativeBox, x: float, y: float, v: float, tol: float = 1e-9) -> bool:
    return (
        abs(box.x - x) <= box.dxy + tol
        and abs(box.y - y) <= box.dxy + tol
        and box.v - box.dv - tol <= v <= box.v + box.dv + tol
    )


def run_case(seed: int, skew_ms: float, act_ms: float, steps: int = 60) -> tuple[int, int]:
    """(decisions checked on a predicted box, of those whose box held the truth)."""
    rng = random.Random(seed)
    config = EngineConfig(
        vehicle="r1",
        params=PARAMS,
        max_clock_skew_s=skew_ms / 1e3,
        actuation_bound_s=act_ms / 1e3,
        watchdog_guard_s=max(0.01, act_ms / 1e3),
        max_state_age_s=0.08,
        model_deviation_mps=0.0,  # the truth is the model itself: no allowance needed
        model_deviation_mps2=0.0,
    )
    engine = Engine(config, PLAN)
    truth = Truth(
        east=0.0,
        north=rng.uniform(-0.3, 0.3),
        psi=rng.uniform(-0.05, 0.05),
        v=rng.uniform(0.0, 15.0),
    )
    t_ns = 0  # truth time since MONO0
    pending: list[tuple[int, Command]] = []  # (effect time, command)
    sensor_offset_ns = round(rng.uniform(-skew_ms, skew_ms) * MS)
    deliveries: list[tuple[int, StateSample]] = []
    checked = held = 0
    seq = 0
    wp = PLAN.waypoint("b")

    applied_seq = [0]

    def take_effect(due: list[tuple[int, Command]], state: Truth, newest: list[int]) -> None:
        # The actuator applies a command only if it is newer than the one it holds (the
        # contract: commands carry seq; a late, older one never replaces a newer one).
        for _, command in sorted(due, key=lambda p: p[0]):
            if command.seq > newest[0]:
                state.k, state.a = command.k, command.a
                newest[0] = command.seq

    def step_truth_to(target_ns: int) -> None:
        nonlocal t_ns
        while t_ns < target_ns:
            due = [p for p in pending if p[0] <= t_ns]
            take_effect(due, truth, applied_seq)
            for p in due:
                pending.remove(p)
            nxt = min([p[0] for p in pending if p[0] > t_ns] + [target_ns])
            truth.advance((nxt - t_ns) / 1e9)
            t_ns = nxt
        due = [p for p in pending if p[0] <= t_ns]
        take_effect(due, truth, applied_seq)
        for p in due:
            pending.remove(p)

    def clock(at_ns: int) -> Clock:
        return Clock(MONO0 + at_ns, WALL0 + at_ns)

    def issue(command: Command | None, at_ns: int) -> None:
        if command is not None:
            pending.append((at_ns + round(rng.uniform(0.0, act_ms) * MS), command))

    for _ in range(steps):
        now_ns = t_ns + round(rng.uniform(2.0, 30.0) * MS)
        # A state measured now-ish, delivered after a transport delay.
        measured = now_ns - round(rng.uniform(0.0, 10.0) * MS)
        if measured > t_ns:
            step_truth_to(measured)
            seq += 1
            sample = truth.measured(seq, WALL0 + measured + sensor_offset_ns)
            deliveries.append((measured + round(rng.uniform(0.0, 8.0) * MS), sample))
        step_truth_to(now_ns)
        for due in sorted([d for d in deliveries if d[0] <= now_ns], key=lambda d: d[0]):
            out = engine.on_state(due[1], clock(now_ns))
            deliveries.remove(due)
            if out.decision is not None:
                issue(out.decision.command, now_ns)
        tick = engine.on_tick(clock(now_ns))
        if tick is not None:
            issue(tick.command, now_ns)
        seq += 1
        setpoint = Setpoint(
            vehicle="r1",
            seq=seq,
            stamp_ns=WALL0 + now_ns - MS,
            waypoint=engine.current_waypoint,
            k=rng.choice([0.0, rng.uniform(-0.01, 0.01), rng.uniform(-0.2, 0.2)]),
            a=rng.uniform(-PARAMS.B, PARAMS.A),
        )
        outcome = engine.on_setpoint(setpoint, clock(now_ns))
        record = outcome.record
        boxes = record.relative_parts or ((record.relative,) if record.relative else ())
        if boxes and boxes[0].rule == "predicted":
            checked += 1
            ok = True
            # The truth over the actuation window, under the commands in force then
            # (the new one not yet: it may take effect at any time in the window).
            for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
                end = now_ns + round(frac * act_ms * MS)
                probe = Truth(**truth.__dict__)
                newest = [applied_seq[0]]
                at = now_ns
                for when, command in sorted(pending, key=lambda p: p[0]):
                    if when > end:
                        break
                    probe.advance((when - at) / 1e9)
                    take_effect([(when, command)], probe, newest)
                    at = when
                probe.advance((end - at) / 1e9)
                x, y = probe.relative(wp.east, wp.north)
                if not any(_holds(box, x, y, probe.v) for box in boxes):
                    ok = False
            held += ok
        issue(outcome.command, now_ns)
    return checked, held


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    skew_ms=st.sampled_from([0.0, 1.0, 5.0, 20.0]),
    act_ms=st.sampled_from([0.0, 1.0, 5.0]),
)
def test_the_predicted_box_holds_the_true_state_at_actuation(
    seed: int, skew_ms: float, act_ms: float
) -> None:
    checked, held = run_case(seed, skew_ms, act_ms)
    assert held == checked, f"{checked - held} of {checked} predicted boxes missed the truth"


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    skew_ms=st.sampled_from([0.0, 5.0, 20.0]),
    act_ms=st.sampled_from([1.0, 5.0]),
)
def test_the_coarse_prediction_holds_the_true_state_too(
    seed: int, skew_ms: float, act_ms: float
) -> None:
    """With every stretch one piece of its decisions' hull (``Engine._stretch``, as past
    MAX_EXACT_RUNS motions), the boxes are wider and still hold the truth."""
    import roverguard.gateway.engine as engine_module

    original = engine_module.MAX_EXACT_RUNS
    engine_module.MAX_EXACT_RUNS = 0
    try:
        checked, held = run_case(seed, skew_ms, act_ms)
    finally:
        engine_module.MAX_EXACT_RUNS = original
    assert held == checked, f"{checked - held} of {checked} coarse boxes missed the truth"


def test_the_coarse_prediction_is_used() -> None:
    """The coarse stretches do produce predicted boxes (the property above is not
    vacuous)."""
    import roverguard.gateway.engine as engine_module

    original = engine_module.MAX_EXACT_RUNS
    engine_module.MAX_EXACT_RUNS = 0
    try:
        assert sum(run_case(seed, 5.0, 5.0)[0] for seed in range(5)) > 20
    finally:
        engine_module.MAX_EXACT_RUNS = original


def test_the_truth_check_can_fail() -> None:
    """The same harness with the box narrowed (the engine's deviation bound dropped):
    it must find boxes that miss the truth, or the property above says nothing."""
    import roverguard.monitor.predict as predict

    original = predict.advance

    def narrowed(box: predict.Enclosure, piece: predict.Piece) -> predict.Enclosure:
        out = original(box, piece)
        return out._replace(r=box.r)  # keep the width: drop the motion's uncertainty

    predict.advance = narrowed  # type: ignore[assignment]
    import roverguard.gateway.engine as engine_module

    engine_module.advance_all = lambda box, pieces: _fold(narrowed, box, pieces)  # type: ignore[assignment]
    try:
        missed = 0
        for seed in range(40):
            checked, held = run_case(seed, 20.0, 5.0)
            missed += checked - held
        assert missed > 0
    finally:
        predict.advance = original  # type: ignore[assignment]
        engine_module.advance_all = predict.advance_all  # type: ignore[assignment]


def _fold(step, box, pieces):  # type: ignore[no-untyped-def]
    for piece in pieces:
        box = step(box, piece)
    return box


def test_merge_stretches_sums_runs_of_one_hull_and_stops_at_a_missing_one() -> None:
    h1, h2 = (0.0, 0.5, -1.5, 0.1, 0.0), (0.5, 0.5, 0.1, 0.1, 0.0)
    assert merge_stretches([(1, h1), (2, h1), (3, h2), (4, h1)]) == [(3, h1), (3, h2), (4, h1)]
    assert merge_stretches([]) == []
    read: list[int] = []

    def stretches() -> Iterator[tuple[float, tuple[float, ...] | None]]:
        for ns, hull in [(1, h1), (2, None), (3, h2)]:
            read.append(ns)
            yield ns, hull

    assert merge_stretches(stretches()) is None
    assert read == [1, 2]  # nothing read past the stretch without a hull
    # Equal hulls merge (0.0 == -0.0) and keep the later one's values, as they always did.
    (merged,) = merge_stretches([(1, (0.0,)), (1, (-0.0,))]) or [None]
    assert merged is not None and merged[0] == 2 and repr(merged[1][0]) == "-0.0"
