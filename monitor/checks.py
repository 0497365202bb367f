"""The runtime monitors: sound verdicts for controller decisions and sensed states.

docs/model.md, "Controller monitor", "Plant monitor", "Loop invariant J". The formulas are in
:mod:`roverguard.monitor.model`; this module runs them through the sound evaluator of
:mod:`roverguard.monitor.evaluate` and turns the clause states into a
:class:`~roverguard.schemas.model.Verdict`.

Point inputs (plain floats) get the verdict of the real-valued formula: the interval
filter decides almost every comparison and the exact evaluator decides the rest. Box
inputs (``(lo, hi)`` per input, e.g. a sensed state with its error bound) are accepted
only if every point of the box satisfies the formula.
"""

from __future__ import annotations

import math
import operator
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from roverguard.monitor.arith import TRUE_I, UNKNOWN_I
from roverguard.monitor.evaluate import (
    CompiledExact,
    CompiledFloat,
    CompiledMonitor,
    compile_exact,
    compile_float,
    compile_interval,
)
from roverguard.monitor.evaluate_numpy import CompiledNumpy, compile_numpy
from roverguard.monitor.expr import Monitor
from roverguard.monitor.model import (
    ANNULUS,
    ANNULUS_DRIFT,
    CTRL_MONITOR,
    FEAS,
    GO,
    INVARIANT,
    PLANT_MONITOR,
)
from roverguard.schemas.model import ModelParams, RelativeWaypoint, Verdict

Box = tuple[float, float]

_ACCEPTED = Verdict(ok=True)


@dataclass(frozen=True)
class _Compiled:
    sound: CompiledMonitor
    naive: CompiledFloat
    clause_names: tuple[str, ...]
    comparison_names: tuple[str, ...]
    inputs: tuple[str, ...]
    all_true: tuple[int, ...]  # the clause states of an accepted verdict


def _compile(monitor: Monitor) -> _Compiled:
    sound = compile_interval(monitor)
    return _Compiled(
        sound=sound,
        naive=compile_float(monitor),
        clause_names=tuple(clause.name for clause in monitor.clauses),
        comparison_names=tuple(cmp.name for cmp in sound.comparisons),
        inputs=tuple(monitor.inputs),
        all_true=tuple(TRUE_I for _ in monitor.clauses),
    )


CTRL = _compile(CTRL_MONITOR)
PLANT = _compile(PLANT_MONITOR)
FEASIBLE = _compile(FEAS)
GO_ONLY = _compile(GO)
J = _compile(INVARIANT)
ANN = _compile(ANNULUS)
ANN_DRIFT = _compile(ANNULUS_DRIFT)


def exact_fallback_count() -> int:
    """How many comparisons the exact evaluator has decided in this process."""
    return sum(c.sound.exact_calls[0] for c in (CTRL, PLANT, FEASIBLE, GO_ONLY, J, ANN, ANN_DRIFT))


def _verdict(
    compiled: _Compiled, clauses: tuple[int, ...], margins_of: tuple[float, ...] | None
) -> Verdict:
    margins = None if margins_of is None else _margin_dict(compiled, margins_of)
    if margins is None and all(state == TRUE_I for state in clauses):
        return _ACCEPTED
    failed = tuple(
        name for name, state in zip(compiled.clause_names, clauses, strict=True) if state != TRUE_I
    )
    undecided = tuple(
        name
        for name, state in zip(compiled.clause_names, clauses, strict=True)
        if state == UNKNOWN_I
    )
    return Verdict(ok=not failed, failed=failed, undecided=undecided, margins=margins)


def _point_bounds(values: tuple[float, ...]) -> list[float]:
    bounds: list[float] = []
    for value in values:
        bounds.append(value)
        bounds.append(value)
    return bounds


def evaluate_points(
    compiled: _Compiled, values: tuple[float, ...], *, margins: bool = False
) -> Verdict:
    """Verdict of ``compiled`` at a point; ``values`` in the monitor's input order."""
    clauses, _states = compiled.sound.function(*_point_bounds(values))
    margin_values = compiled.naive.function(*values)[2] if margins else None
    return _verdict(compiled, clauses, margin_values)


def evaluate_boxes(
    compiled: _Compiled, boxes: tuple[Box, ...], *, margins: bool = False
) -> Verdict:
    """Verdict of ``compiled`` over a box: accepted only if every point satisfies it."""
    bounds: list[float] = []
    for lo, hi in boxes:
        bounds.append(lo)
        bounds.append(hi)
    return _evaluate_bounds(compiled, bounds, margins)


def _evaluate_bounds(compiled: _Compiled, bounds: list[float], margins: bool) -> Verdict:
    """``bounds`` = lo, hi of every input in order; any empty or NaN box proves nothing
    (every clause failed)."""
    if not all(map(operator.le, bounds[0::2], bounds[1::2])):  # lo <= hi is false for NaN
        names = compiled.clause_names
        return Verdict(ok=False, failed=names, undecided=names)
    clauses, _states = compiled.sound.function(*bounds)
    if not margins and clauses == compiled.all_true:
        return _ACCEPTED
    margin_values = _margins_at_centre(compiled, bounds) if margins else None
    return _verdict(compiled, clauses, margin_values)


def _margin_dict(compiled: _Compiled, values: tuple[float, ...]) -> dict[str, float]:
    """Margins by comparison name, as JSON can carry them: an infinite margin (extreme
    but finite inputs) as the largest float of its sign, a NaN one left out (JSON has no
    NaN: msgspec would write null, which the record's float type cannot read back)."""
    # Every margin finite (their sum is then finite, or it overflowed: the loop below
    # decides then): each is its own value, clamping changes none.
    if math.isfinite(sum(values)):
        return dict(zip(compiled.comparison_names, values, strict=True))
    margins: dict[str, float] = {}
    for name, value in zip(compiled.comparison_names, values, strict=True):
        if value != value:
            continue
        margins[name] = max(-sys.float_info.max, min(sys.float_info.max, value))
    return margins


def _margins_at_centre(compiled: _Compiled, bounds: list[float]) -> tuple[float, ...]:
    mids = [(bounds[i] + bounds[i + 1]) / 2 for i in range(0, len(bounds), 2)]
    margins: tuple[float, ...] = compiled.naive.function(*mids)[2]
    return margins


def with_margins(compiled: _Compiled, bounds: list[float], verdict: Verdict) -> Verdict:
    """``verdict`` (computed without margins on ``bounds``) with every comparison's
    margin at the box's centre: what the decision record reports. The engine adds them
    after the command is out (gateway/engine.py, ``DecisionOutcome``)."""
    margins = _margin_dict(compiled, _margins_at_centre(compiled, bounds))
    return Verdict(
        ok=verdict.ok, failed=verdict.failed, undecided=verdict.undecided, margins=margins
    )


def check_ctrl(
    params: ModelParams,
    v: float,
    waypoint: RelativeWaypoint,
    k: float,
    a: float,
    *,
    margins: bool = False,
) -> Verdict:
    """Controller monitor, Feas and Go at the sensed speed v (docs/model.md)."""
    fn = CTRL.sound.function
    x, y, vl, vh = waypoint.x, waypoint.y, waypoint.vl, waypoint.vh
    A, B, T, eps = params.A, params.B, params.T, params.eps
    clauses, _ = fn(x, x, y, y, v, v, k, k, a, a, vl, vl, vh, vh, A, A, B, B, T, T, eps, eps)
    if not margins and clauses == CTRL.all_true:
        return _ACCEPTED
    values = (x, y, v, k, a, vl, vh, A, B, T, eps)
    margin_values = CTRL.naive.function(*values)[2] if margins else None
    return _verdict(CTRL, clauses, margin_values)


def _point_inputs(
    compiled: _Compiled, params: ModelParams, waypoint: RelativeWaypoint, **state: float
) -> tuple[float, ...]:
    """The inputs of ``compiled`` in its order: the waypoint's x, y, vl, vh, the
    parameters, and ``state`` (v, k, a, t as the monitor needs them)."""
    known = {
        "x": waypoint.x,
        "y": waypoint.y,
        "vl": waypoint.vl,
        "vh": waypoint.vh,
        "A": params.A,
        "B": params.B,
        "T": params.T,
        "eps": params.eps,
        **state,
    }
    return tuple(known[name] for name in compiled.inputs)


def check_plant(
    params: ModelParams,
    v: float,
    waypoint: RelativeWaypoint,
    k: float,
    a: float,
    t: float,
    *,
    margins: bool = False,
) -> Verdict:
    """Plant monitor PM: the sensed state against the decision in force, t after it."""
    values = _point_inputs(PLANT, params, waypoint, v=v, k=k, a=a, t=t)
    return evaluate_points(PLANT, values, margins=margins)


def check_feasible(params: ModelParams, waypoint: RelativeWaypoint, k: float) -> Verdict:
    """Feas alone (a-independent): Ann, x > 0 and the speed window."""
    return evaluate_points(FEASIBLE, _point_inputs(FEASIBLE, params, waypoint, v=0.0, k=k, a=0.0))


def check_go(
    params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float, a: float
) -> Verdict:
    """Go alone: the conditions on the acceleration (.kyx admissibleAcc)."""
    return evaluate_points(GO_ONLY, _point_inputs(GO_ONLY, params, waypoint, v=v, k=k, a=a))


def check_invariant(params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float) -> Verdict:
    """Loop invariant J (docs/model.md): holds before every decision of a safe run."""
    return evaluate_points(J, _point_inputs(J, params, waypoint, v=v, k=k))


def check_annulus_box(eps: float, x: Box, y: Box, k: float) -> Verdict:
    """Ann over a box of waypoint positions: does curvature k keep every point on it?"""
    return evaluate_boxes(ANN, (x, y, (k, k), (eps, eps)))


SCREEN_SLACK = 1e-9
"""The float screen's relative slack: far above the ~10 roundings (2^-53 each) of its
few operations, so a screen that passes is a real-valued pass."""


def annulus_drift_screen(
    eps: float, x: float, y: float, half_width: float, k: float, drift: float
) -> bool:
    """A float filter in front of ANNULUS_DRIFT's sound evaluation (true only when the
    real-valued clause holds on the whole box; false decides nothing). With the box
    centre c = (x, y) and half-width r, g(c + d) = g(c) + dx k (2 cx + dx) / 2 + dy (k (2
    cy + dy) / 2 - 1) (model.py ``on_annulus_with_drift``), so |g| <= |g(c)| + r (|k|
    (|cx| + r) + |k cy - 1|) on the box; the sum is checked against eps less a relative
    ``SCREEN_SLACK`` of every magnitude involved (and 1e-300 for underflow); isAnnulus
    |k| eps <= 1 by the float product (exactly where it rounds to 1). A non-finite value
    compares false."""
    if not (half_width >= 0.0 and drift >= 0.0):
        return False
    ak = abs(k)
    product = ak * eps
    if not product <= 1.0:  # below 1 as a float is below 1 as a real; NaN compares false
        return False
    if product == 1.0 and Fraction(ak) * Fraction(eps) > 1:  # |k| eps = 1: decide exactly
        return False
    squares = x * x + y * y
    g = k * (squares - eps * eps) / 2 - y
    slope = half_width * (ak * (abs(x) + half_width) + abs(k * y - 1.0))
    size = ak * (squares + eps * eps) / 2 + (ak + 1.0) * abs(y) + 1.0 + slope + drift
    return abs(g) + slope + drift + size * SCREEN_SLACK + 1e-300 < eps


def check_annulus_drift_box(
    eps: float, x: float, y: float, half_width: float, k: float, drift: float
) -> Verdict:
    """Ann with the band narrowed by ``drift`` (model.py ANNULUS_DRIFT) over the box of
    waypoints within ``half_width`` of (x, y) in the max norm: does a yaw-rate actuator
    steering k keep every point on it on the annulus for the cycle?"""
    if annulus_drift_screen(eps, x, y, half_width, k, drift):
        return _ACCEPTED
    offset = (-half_width, half_width)
    return evaluate_boxes(
        ANN_DRIFT, ((x, x), (y, y), offset, offset, (k, k), (drift, drift), (eps, eps))
    )


def check_ctrl_box(
    params: ModelParams, boxes: Mapping[str, Box], *, margins: bool = False
) -> Verdict:
    """Controller monitor over boxes: ``boxes`` maps x, y, v, k, a, vl, vh to ``(lo, hi)``;
    parameters are points. Accepted only if the formula holds on the whole box."""
    return _evaluate_bounds(CTRL, box_bounds(CTRL, params, boxes), margins)


def check_plant_box(
    params: ModelParams, boxes: Mapping[str, Box], *, margins: bool = False
) -> Verdict:
    """Plant monitor over boxes (x, y, v, k, a, vl, vh, t)."""
    return _evaluate_bounds(PLANT, box_bounds(PLANT, params, boxes), margins)


class BoxCheck(NamedTuple):  # a NamedTuple: cheaper to build than a frozen dataclass
    """A box verdict, with the comparisons' margins left for later: the engine sends its
    command first and asks for them when it writes the record (gateway/engine.py)."""

    verdict: Verdict  # without margins
    compiled: _Compiled
    bounds: list[float]

    @property
    def ok(self) -> bool:
        return self.verdict.ok

    def with_margins(self) -> Verdict:
        return with_margins(self.compiled, self.bounds, self.verdict)


def ctrl_box_check(params: ModelParams, boxes: Mapping[str, Box]) -> BoxCheck:
    """``check_ctrl_box`` with the margins computed on demand (``BoxCheck``)."""
    bounds = box_bounds(CTRL, params, boxes)
    return BoxCheck(_evaluate_bounds(CTRL, bounds, False), CTRL, bounds)


def ctrl_point_box_check(
    params: ModelParams,
    x: Box,
    y: Box,
    v: Box,
    k: float,
    a: float,
    vl: float,
    vh: float,
) -> BoxCheck:
    """``ctrl_box_check`` with k, a, vl and vh points, the bounds laid out by position
    (CTRL's input order, checked at import) instead of from a mapping: the accepted
    path's check."""
    A, B, T, eps = params.A, params.B, params.T, params.eps
    x_lo, x_hi = x
    y_lo, y_hi = y
    v_lo, v_hi = v
    bounds = [
        x_lo, x_hi, y_lo, y_hi, v_lo, v_hi, k, k, a, a, vl, vl, vh, vh, A, A, B, B, T, T, eps, eps
    ]  # fmt: skip
    # _evaluate_bounds' lo <= hi test of every input, written out (false for NaN).
    if not (
        x_lo <= x_hi and y_lo <= y_hi and v_lo <= v_hi and k <= k and a <= a and vl <= vl
        and vh <= vh and A <= A and B <= B and T <= T and eps <= eps
    ):  # fmt: skip
        return BoxCheck(_evaluate_bounds(CTRL, bounds, False), CTRL, bounds)
    clauses, _states = CTRL.sound.function(*bounds)
    verdict = _ACCEPTED if clauses == CTRL.all_true else _verdict(CTRL, clauses, None)
    return BoxCheck(verdict, CTRL, bounds)


if CTRL.inputs != ("x", "y", "v", "k", "a", "vl", "vh", "A", "B", "T", "eps"):
    raise ImportError(f"ctrl_point_box_check lays out CTRL's inputs as they were: {CTRL.inputs}")


def box_bounds(compiled: _Compiled, params: ModelParams, boxes: Mapping[str, Box]) -> list[float]:
    """lo, hi of every input of ``compiled`` in its order: parameters as points, the
    rest from ``boxes`` (a missing one is a KeyError naming it)."""
    bounds: list[float] = []
    append = bounds.append
    get = boxes.get
    for name in compiled.inputs:
        if name in _PARAMETERS:
            value = getattr(params, name)
            append(value)
            append(value)
        else:
            box = get(name)
            if box is None:
                raise KeyError(f"box input {name!r} missing")
            append(box[0])
            append(box[1])
    return bounds


_PARAMETERS = frozenset(("A", "B", "T", "eps"))


def check_batch(compiled: _Compiled, columns: Mapping[str, npt.NDArray[np.float64]]) -> BatchResult:
    """Clause truths for many points at once (numpy intervals, exact where unknown).

    ``columns`` maps every input of the monitor to a float64 array (all of one length).
    Rows whose interval verdict is unknown in any comparison are re-decided with the
    exact evaluator, so the result equals the real-valued formula row by row.
    """
    numpy_monitor = _numpy_compiled(compiled)
    cols = {
        name: np.asarray(columns[name], dtype=np.float64) for name in compiled.sound.monitor.inputs
    }
    n = len(next(iter(cols.values()))) if cols else 0
    finite = np.ones(n, dtype=bool)
    for values in cols.values():
        finite &= np.isfinite(values)
    clauses, _states = numpy_monitor.function(cols)
    clause_ok = clauses == TRUE_I
    undecided = np.flatnonzero(np.any(clauses == UNKNOWN_I, axis=0) & finite)
    exact = _exact_compiled(compiled)
    names = compiled.sound.monitor.inputs
    for row in undecided:
        truths, _ = exact([float(cols[name][row]) for name in names])
        clause_ok[:, row] = truths
    clause_ok[:, ~finite] = False
    return BatchResult(
        clause_names=compiled.clause_names, clause_ok=clause_ok, exact_rows=len(undecided)
    )


@dataclass(frozen=True)
class BatchResult:
    """``clause_ok[i, j]``: clause i holds at row j. ``exact_rows``: rows decided exactly."""

    clause_names: tuple[str, ...]
    clause_ok: npt.NDArray[np.bool_]
    exact_rows: int

    @property
    def ok(self) -> npt.NDArray[np.bool_]:
        result: npt.NDArray[np.bool_] = np.all(self.clause_ok, axis=0)
        return result


_NUMPY_CACHE: dict[str, CompiledNumpy] = {}
_EXACT_CACHE: dict[str, CompiledExact] = {}


def _numpy_compiled(compiled: _Compiled) -> CompiledNumpy:
    name = compiled.sound.monitor.name
    if name not in _NUMPY_CACHE:
        _NUMPY_CACHE[name] = compile_numpy(compiled.sound.monitor)
    return _NUMPY_CACHE[name]


def _exact_compiled(compiled: _Compiled) -> CompiledExact:
    name = compiled.sound.monitor.name
    if name not in _EXACT_CACHE:
        _EXACT_CACHE[name] = compile_exact(compiled.sound.monitor)
    return _EXACT_CACHE[name]
