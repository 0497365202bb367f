"""The engine's shortcuts decide exactly as the plain computations they replace.

Each shortcut (gateway/engine.py, monitor/checks.py) is compared, on random inputs
that include the awkward cases (equal and unordered decision times, signed zeros,
expired decisions, non-finite margins), with a plain reference written here: the
per-stretch ``_hull`` over every decision for ``_pieces`` (which walks runs of one
motion), a fresh ``_predict`` for the memo of
``_predicted``, the clamping loop for ``_margin_dict``, the rational test alone for
``_passed_through``.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
import random
import sys
from fractions import Fraction
from typing import Any

import msgspec
import pytest
from roverguard.gateway.engine import (
    Clock,
    Engine,
    _both_far,
    _hull_walk,
    _InForce,
    _Sensed,
    curvature_bound,
    yaw_rate_speed_errors,
)
from roverguard.monitor import checks as monitor
from roverguard.monitor.predict import Piece, merge_stretches
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.schemas.plan import Waypoint
from roverguard.schemas.records import RelativeBox
from test_predict import MONO0, MS, PARAMS, PLAN, WALL0


def engine_config() -> EngineConfig:
    return EngineConfig(vehicle="rover1", params=PARAMS)


def reference_pieces(
    engine: Any, window: list[_InForce], times: list[int], t0: int, t1: int
) -> list[Piece] | None:
    """``Engine._pieces`` as it was: ``_hull`` called on every stretch."""
    act = engine._actuation_ns
    switches = {p for decided in times for p in (decided, decided + act) if t0 < p < t1}
    points = sorted({t0, t1} | switches)
    merged = merge_stretches(
        (end - begin, Engine._hull(engine, window, times, begin, end))
        for begin, end in itertools.pairwise(points)
        if end > begin
    )
    return None if merged is None else [Piece(ns / 1e9, ns / 1e9, *hull) for ns, hull in merged]


class _Times:
    """What ``_pieces`` and ``_hull`` read of the engine."""

    _runs = Engine._runs

    def __init__(self, act: int, period: int) -> None:
        self._actuation_ns = act
        self._T_ns = period
        self._runs_memo = None


def _random_times(rng: random.Random, count: int, steps: list[int]) -> tuple[_Times, list[int]]:
    """An actuation bound and a period (awkward ones included) and ``count`` decision
    times in order, each ``steps`` apart (equal times too)."""
    times_of = _Times(rng.choice([0, 1, 3, 5 * MS]), rng.choice([7, 50, 100 * MS]))
    start = rng.randint(0, 20)
    times = list(itertools.accumulate((rng.choice(steps) for _ in range(count)), initial=start))
    return times_of, times[1:]


def _exact(pieces: list[Piece] | None) -> list[tuple[str, ...]] | None:
    return None if pieces is None else [tuple(map(repr, p)) for p in pieces]


def test_hull_by_slices_equals_the_walk() -> None:
    """``Engine._hull`` on ordered windows of 8 or more decisions answers by slices; the
    per-decision walk (``_hull_walk``) is the reference."""
    rng = random.Random(21)
    found = {"none": 0, "some": 0}
    for _ in range(3000):
        times_of, times = _random_times(rng, rng.randint(9, 40), [0, 1, 2, MS, MS, 4 * MS, 60 * MS])
        values = [0.0, -0.0, 1.0, -1.5, 0.25, 2.0**-40]
        window = [
            _InForce(
                i,
                "w",
                rng.choice(values),
                rng.choice(values),
                at,
                False,
                math.inf,
                rng.choice([0.0, 0.5, 2.0**-30]),
            )
            for i, at in enumerate(times)
        ]
        t0 = rng.randint(times[0] - 5, times[-1] + 10)
        t1 = t0 + rng.choice([0, 1, 2, MS, 10 * MS, 100 * MS])
        newest = bisect.bisect_right(times, t1) - 1
        act, period = times_of._actuation_ns, times_of._T_ns
        expected = _hull_walk(times, times, window, newest, t0, t1, act, period)
        got = Engine._hull(times_of, window, times, t0, t1)  # type: ignore[arg-type]
        exact = None if got is None else tuple(map(repr, got))
        assert exact == (None if expected is None else tuple(map(repr, expected))), (t0, t1)
        found["none" if expected is None else "some"] += 1
    assert min(found.values()) > 300


def _numbered(window: list[_InForce], times_of: _Times) -> list[_InForce]:
    """The window with its runs numbered as ``Engine._command`` numbers them (the same
    motion, made within T less the actuation bound of the one before)."""
    reach = times_of._T_ns - times_of._actuation_ns
    numbered: list[_InForce] = []
    for i, decision in enumerate(window):
        run = i + 1
        if numbered:
            previous = numbered[-1]
            same = (repr(previous.k), repr(previous.a), previous.turn_rate_error) == (
                repr(decision.k),
                repr(decision.a),
                decision.turn_rate_error,
            )
            if same and decision.decided_mono_ns <= previous.decided_mono_ns + reach:
                run = previous.run
        numbered.append(dataclasses.replace(decision, run=run))
    return numbered


def test_pieces_equal_the_per_stretch_hulls() -> None:
    rng = random.Random(12)
    found = {"none": 0, "some": 0}
    for _ in range(3000):
        times_of, times = _random_times(rng, rng.randint(0, 12), [0, 1, 2, 3, MS, 4 * MS, 60 * MS])
        if rng.random() < 0.1:
            rng.shuffle(times)
        values = [0.0, -0.0, 1.0, -1.5, 0.25, 2.0**-40]
        window: list[_InForce] = []
        for i, at in enumerate(times):
            if window and rng.random() < 0.6:  # runs of one motion (a re-sent brake)
                same = window[-1]
                window.append(
                    _InForce(i, "w", same.k, same.a, at, False, math.inf, same.turn_rate_error)
                )
                continue
            window.append(
                _InForce(
                    i,
                    "w",
                    rng.choice(values),
                    rng.choice(values),
                    at,
                    turn_rate_error=rng.choice([0.0, 0.0, 0.5, 2.0**-30]),
                )
            )
        t0 = rng.randint(-5, (times[-1] if times else 10) + 10)
        t1 = t0 + rng.choice([0, 1, 2, 5, MS, 10 * MS, 100 * MS])
        expected = reference_pieces(times_of, window, times, t0, t1)
        got = Engine._pieces(times_of, window, times, t0, t1)  # type: ignore[arg-type]
        assert _exact(got) == _exact(expected), (times, t0, t1)
        numbered = _numbered(window, times_of)
        got = Engine._pieces(times_of, numbered, times, t0, t1)  # type: ignore[arg-type]
        assert _exact(got) == _exact(expected), ("numbered", times, t0, t1)
        found["none" if expected is None else "some"] += 1
    assert min(found.values()) > 300  # both outcomes were exercised


def _engine_with_history(
    rng: random.Random,
    stall_ms: int,
    config: EngineConfig | None = None,
    accels: tuple[float, ...] = (0.1,),
) -> tuple[Engine, Clock]:
    """An engine after a drive at 1 kHz with states at 100 Hz, then ``stall_ms`` with
    no state (its decisions fall back once the state is stale)."""

    engine = Engine(config or engine_config(), PLAN)
    mono, wall, seq = MONO0, WALL0, 0
    for cycle in range(12):
        sample = StateSample(
            vehicle="rover1",
            seq=cycle + 1,
            stamp_ns=wall - 300_000,
            east=20.0 + 0.02 * cycle,
            north=0.0,
            psi=0.0,
            v=2.0,
        )
        engine.on_state(sample, Clock(mono, wall))
        for _ in range(10 + (stall_ms if cycle == 11 else 0)):
            seq += 1
            k = rng.choice([0.0, seq * 2.0**-40, 0.01, -0.01])
            a = rng.choice(accels)
            setpoint = Setpoint(
                vehicle="rover1", seq=seq, stamp_ns=wall - 200_000, waypoint="b", k=k, a=a
            )
            assert engine.on_setpoint(setpoint, Clock(mono, wall)).record.seq > 0
            mono += MS
            wall += MS
    return engine, Clock(mono, wall)


@pytest.mark.parametrize("stall_ms", [0, 30, 70])
def test_the_prediction_memo_answers_as_a_fresh_prediction(stall_ms: int) -> None:
    engine, now = _engine_with_history(random.Random(stall_ms), stall_ms)
    sensed = engine._sensed
    assert sensed is not None
    base = engine._relative(sensed.sample, engine.current_waypoint)
    for split in [(1, 1), (2, 1), (1, 2), (4, 2), (1, 1)]:
        assert engine._predicted(sensed, base, now, split) == engine._predict(
            sensed, base, now, split
        )
    # A new decision, a later clock, a departed sample: not the remembered answer.
    before = engine._predicted(sensed, base, now)
    later = Clock(now.mono_ns + MS, now.wall_ns + MS)
    assert engine._predicted(sensed, base, later) == engine._predict(sensed, base, later)
    engine._command(now, "fallback", "brake-stale", "b", 0.5, -1.5, 2.0)
    assert engine._predicted(sensed, base, now) == engine._predict(sensed, base, now)
    departed = _Sensed(sensed.sample, sensed.received, departed=True)
    assert engine._predicted(departed, base, now) is None
    assert before is not None  # the decisions in force hold the prediction


def test_margin_dict_equals_the_clamping_loop() -> None:
    rng = random.Random(3)
    names = monitor.CTRL.comparison_names
    specials = [math.inf, -math.inf, math.nan, sys.float_info.max, -0.0, 0.0, 1e308]
    for _ in range(2000):
        values = tuple(
            rng.choice(specials) if rng.random() < 0.05 else rng.uniform(-1e3, 1e3) for _ in names
        )
        expected: dict[str, float] = {}
        for name, value in zip(names, values, strict=True):
            if value != value:
                continue
            expected[name] = max(-sys.float_info.max, min(sys.float_info.max, value))
        got = monitor._margin_dict(monitor.CTRL, values)
        assert list(got) == list(expected)
        assert [repr(v) for v in got.values()] == [repr(v) for v in expected.values()]


def _passed_through_exactly(
    engine: Engine, wp: Waypoint, previous: _Sensed, sample: StateSample, now: Clock
) -> bool:
    """``_passed_through`` without its float screen: the rational test alone."""
    before = previous.sample
    dt_ns = sample.stamp_ns - before.stamp_ns + before.stamp_err_ns + sample.stamp_err_ns
    if dt_ns <= 0:
        return False
    dt = Fraction(dt_ns, 10**9)
    eps = engine.params.eps
    length = (Fraction(before.v) + Fraction(before.v_err)) * dt + Fraction(
        engine.params.A
    ) * dt * dt / 2
    if _both_far(wp, before, sample, float(length) + eps):
        return False
    return Engine._passed_through(engine, wp, previous, sample, now)


def test_passed_through_screens_only_what_the_exact_test_rejects() -> None:
    rng = random.Random(5)
    engine = Engine(engine_config(), PLAN)
    wp = PLAN.waypoint("b")
    now = Clock(MONO0, WALL0)
    outcomes = {True: 0, False: 0}
    for _ in range(3000):
        dt_ns = rng.choice([1, 1000, 10 * MS, 100 * MS, 10**9])
        v = rng.choice([0.0, 1e-300, 0.5, 2.0, 30.0])
        east = wp.east - rng.uniform(-3.0, 3.0) * rng.choice([1.0, 0.5, 10.0])
        north = rng.uniform(-1.5, 1.5)  # a straight drive at this offset from the waypoint
        before = StateSample(
            vehicle="rover1", seq=1, stamp_ns=WALL0 - dt_ns, east=east, north=north, psi=0.0, v=v
        )
        after = StateSample(
            vehicle="rover1",
            seq=2,
            stamp_ns=WALL0,
            east=east + v * dt_ns / 1e9 * rng.uniform(0.0, 1.2),
            north=north + rng.choice([0.0, 0.0, rng.uniform(-0.5, 0.5)]),
            psi=0.0,
            v=v,
        )
        previous = _Sensed(before, Clock(MONO0 - dt_ns, WALL0 - dt_ns))
        expected = _passed_through_exactly(engine, wp, previous, after, now)
        assert engine._passed_through(wp, previous, after, now) == expected
        outcomes[expected] += 1
    assert min(outcomes.values()) > 50  # both outcomes were exercised


def test_the_window_and_yaw_rate_memos_answer_as_fresh_computations() -> None:
    engine, now = _engine_with_history(random.Random(9), 20)
    engine._yaw_rate = True  # as EngineConfig(steering="yaw-rate") sets it
    engine._extremes_memo = None  # read as a curvature engine's
    for since in (now.mono_ns - 30 * MS, now.mono_ns - 5 * MS, now.mono_ns - 30 * MS):
        window, times = engine._window(since)
        engine._window_memo = None
        assert (window, times) == engine._window(since)
        engine._window_memo = None
        engine._decisions_out_of_order = 1  # the walk a clock that went back falls back to
        assert (window, times) == engine._window(since)
        engine._decisions_out_of_order = 0
    for since in range(now.mono_ns - 40 * MS, now.mono_ns + MS, MS // 3):  # bisect vs walk
        engine._window_memo = None
        bisected = engine._window(since)
        engine._window_memo = None
        engine._decisions_out_of_order = 1
        assert bisected == engine._window(since)
        engine._decisions_out_of_order = 0

    def fresh(a: float) -> tuple[float, float]:
        return yaw_rate_speed_errors(a, engine._yaw_rate_inputs_now(a, now))

    for a in (0.1, -1.5, 0.1):
        assert engine._yaw_rate_errors(a, now) == fresh(a)
    before = engine._yaw_rate_errors(0.1, now)
    engine._command(now, "fallback", "brake-stale", "b", 0.5, 0.1, 2.0)  # a new decision
    assert engine._yaw_rate_errors(0.1, now) == fresh(0.1)
    assert engine._window(now.mono_ns - 5 * MS)[0][-1].k == 0.5
    assert before[1] < before[0]  # the mean over a hold is below the largest (a != 0)


def test_a_proposal_that_fails_where_the_rover_may_be_fails_every_split() -> None:
    """``_fails_where_it_may_be`` skips the split check (milliseconds) only when that
    check could not accept: every split it would try has a part that fails."""
    rng = random.Random(17)
    found = {"skipped": 0, "split": 0, "steers": 0, "holds": 0}
    for trial in range(40):
        engine, now = _engine_with_history(random.Random(trial), rng.choice([0, 5, 20, 40]))
        sensed = engine._sensed
        assert sensed is not None
        target = engine.current_waypoint
        relative = engine._decision_relative(sensed, target, now)
        if relative.rule != "predicted":
            continue
        for _ in range(25):
            k = rng.choice([0.0, rng.uniform(-0.05, 0.05), rng.uniform(-0.6, 0.6)])
            a = rng.uniform(-engine.params.B, engine.params.A)
            if engine._fails_where_it_may_be(sensed, target, now, k, a):
                found["skipped"] += 1
                assert engine._split_check(sensed, target, now, k, a) is None, (trial, k, a)
            else:
                found["split"] += 1
            # The fallback's steering: the same shortcut (Ann where the rover may be)
            # never changes whether it steers, nor the parts it steers on.
            quick = engine._steering_keeps_ann(relative, k, sensed, target, now, a)
            may_be = engine._may_be
            engine._may_be = lambda *args: None  # type: ignore[method-assign]
            slow = engine._steering_keeps_ann(relative, k, sensed, target, now, a)
            engine._may_be = may_be  # type: ignore[method-assign]
            assert quick == slow, (trial, k, a)
            found["steers" if slow is not None else "holds"] += 1
    assert min(found.values()) > 20, found


def test_the_curvature_since_a_time_equals_the_walk_over_the_history() -> None:
    """``Engine._curvature_since`` (bisection over the decisions' times) answers as
    ``curvature_bound`` walking the (time, |k|) history, in order or not."""
    for trial, stall_ms in enumerate([0, 5, 30, 70, 0, 30]):
        engine, now = _engine_with_history(random.Random(trial), stall_ms)
        assert list(engine._k_abs) == [abs(d.k) for d in engine._decisions]
        for since in range(now.mono_ns - 200 * MS, now.mono_ns + 2 * MS, MS // 4):
            expected = curvature_bound(engine._k_history, since, engine.params.eps)
            assert repr(engine._curvature_since(since)) == repr(expected), (trial, since)
            engine._decisions_out_of_order = 1
            assert repr(engine._curvature_since(since)) == repr(expected)
            engine._decisions_out_of_order = 0


def test_the_newest_decisions_read_from_the_right_answer_as_the_window() -> None:
    """The accepted path reads the extremes of a, |k| and the turn-rate error over the
    newest decisions from the right of the engine's deques (``_extremes_since``,
    remembered per first decision); it
    answers as ``_window``'s list (and as the walk a clock that went back falls back
    to): the count, the yaw-rate inputs and the aged box, exactly."""
    config = EngineConfig(vehicle="rover1", params=PARAMS, steering="yaw-rate")
    for trial, stall_ms in enumerate([0, 5, 30, 0, 70]):
        engine, now = _engine_with_history(
            random.Random(trial), stall_ms, config, accels=(0.1, 0.3, -0.2, 0.0)
        )
        sensed = engine._sensed
        assert sensed is not None
        assert list(engine._accels) == [d.a for d in engine._decisions]
        assert list(engine._turn_rate_errors) == [d.turn_rate_error for d in engine._decisions]
        assert any(engine._turn_rate_errors)  # the yaw-rate errors were exercised
        act = engine._actuation_ns
        sinces = list(range(now.mono_ns - 200 * MS, now.mono_ns + 2 * MS, MS // 4))
        for since in sinces + sinces[::-1]:  # the memo asked in both orders
            engine._window_memo = None
            window, _ = engine._window(since)
            start, k_max, rate_max, a_max, a_min = engine._extremes_since(since - act)
            assert (start >= 0) == (window[0].decided_mono_ns + act <= since)
            assert k_max == max(abs(d.k) for d in window)
            assert rate_max == max(d.turn_rate_error for d in window)
            assert (a_max, a_min) == (max(d.a for d in window), min(d.a for d in window))
            engine._extremes_memo = None
            assert engine._extremes_since(since - act) == (start, k_max, rate_max, a_max, a_min)
        # Decisions made after the memo: folded in (one at a time, as the accepted path
        # asks) and answered as the window then.
        since = now.mono_ns - 20 * MS
        at = now
        for k, a in [(0.3, -1.0), (-0.4, 2.5), (0.0, 0.0), (0.05, 3.0)]:
            engine._extremes_since(since - act)  # remembered before the decision
            remembered = engine._extremes_memo
            at = Clock(at.mono_ns + MS, at.wall_ns + MS)
            engine._command(at, "accepted", "accepted", "b", k, a, 2.0)
            # (the decision's own inputs asked elsewhere meanwhile: as if they had not)
            engine._extremes_memo = remembered
            window, _ = engine._window(since)
            assert engine._extremes_since(since - act)[1:] == (
                max(abs(d.k) for d in window),
                max(d.turn_rate_error for d in window),
                max(d.a for d in window),
                min(d.a for d in window),
            )
        for step in range(-3 * MS, 40 * MS, MS // 3):
            at = Clock(now.mono_ns + step, now.wall_ns + step)
            for a in (0.1, -1.5, 0.3):
                from_the_right = engine._yaw_rate_inputs_now(a, at)
                aged = engine._aged_relative(sensed, "b", at)
                engine._window_memo = None
                engine._decisions_out_of_order = 1
                assert engine._yaw_rate_inputs_now(a, at) == from_the_right, (trial, step, a)
                assert engine._aged_relative(sensed, "b", at) == aged, (trial, step)
                engine._decisions_out_of_order = 0


def test_the_speed_errors_in_one_pass_equal_the_two_separate_sums() -> None:
    """``yaw_rate_speed_errors`` (both in one pass, nextafter inlined) rounds exactly as
    the separate sums did: each term rounded up, then their sum in the same order."""
    from roverguard.gateway.engine import YawRateInputs
    from roverguard.monitor.arith import up

    def separate(a: float, inputs: YawRateInputs, mean: bool) -> float:
        held = up(abs(a) * inputs.hold_s)
        if mean:
            held = up(0.5 * held)
        stale = up(inputs.a_change * inputs.age_s)
        stamp = up(abs(a) * inputs.stamp_err_s)
        return up(up(up(inputs.v_err + stale) + stamp) + held)

    rng = random.Random(3)
    special = [0.0, -0.0, 5e-324, 1e-300, 1.0, 3.5, 1e300]
    for _ in range(20_000):
        a = rng.choice([rng.uniform(-5, 5), rng.choice(special), -rng.choice(special)])
        inputs = YawRateInputs(
            *(
                rng.choice([rng.uniform(0, 2), rng.expovariate(10.0), rng.choice(special)])
                for _ in range(5)
            )
        )
        assert yaw_rate_speed_errors(a, inputs) == (
            separate(a, inputs, False),
            separate(a, inputs, True),
        ), (a, inputs)


def test_the_ctrl_check_by_position_equals_the_check_from_the_boxes() -> None:
    """``Engine._ctrl_check`` (bounds laid out by position) decides, and later reports
    margins, exactly as ``ctrl_box_check`` on ``_ctrl_boxes``: accepted, rejected, NaN."""
    engine = Engine(engine_config(), PLAN)
    rng = random.Random(5)
    seen = {True: 0, False: 0}
    for _ in range(3000):
        relative = RelativeBox(
            x=rng.uniform(-30, 30),
            y=rng.choice([rng.uniform(-5, 5), 0.0, -0.0, math.nan]),
            vl=0.0,
            vh=rng.uniform(1, 10),
            v=rng.uniform(0, 8),
            dxy=rng.choice([0.0, rng.expovariate(20.0), rng.expovariate(1.0)]),
            dv=rng.choice([0.0, rng.expovariate(20.0)]),
        )
        k, a = rng.choice([0.0, rng.uniform(-0.5, 0.5)]), rng.uniform(-2, 4)
        if rng.random() < 0.1:  # the boxes that prove nothing: NaN, empty, infinite
            odd = rng.choice([math.nan, math.inf, -1.0])
            field = rng.choice(["dxy", "dv", "k", "a"])
            if field in ("k", "a"):
                k, a = (odd, a) if field == "k" else (k, odd)
            else:
                relative = msgspec.structs.replace(relative, **{field: odd})
        by_position = engine._ctrl_check(relative, k, a)
        from_boxes = monitor.ctrl_box_check(engine.params, engine._ctrl_boxes(relative, k, a))
        assert by_position.verdict == from_boxes.verdict
        assert repr(by_position.bounds) == repr(from_boxes.bounds)
        assert repr(by_position.with_margins()) == repr(from_boxes.with_margins())
        seen[by_position.ok] += 1
    assert min(seen.values()) > 200, seen
