"""The runtime monitors: sound verdicts for controller decisions and sensed states.

MODEL.md, "Controller monitor", "Plant monitor", "Loop invariant J". The formulas are in
:mod:`roverguard.gateway.model`; this module runs them through the sound evaluator of
:mod:`roverguard.gateway.evaluate` and turns the clause states into a
:class:`~roverguard.schemas.model.Verdict`.

Point inputs (plain floats) get the verdict of the real-valued formula: the interval
filter decides almost every comparison and the exact evaluator decides the rest. Box
inputs (``(lo, hi)`` per input, e.g. a sensed state with its error bound) are accepted
only if every point of the box satisfies the formula.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from roverguard.gateway.arith import TRUE_I, UNKNOWN_I
from roverguard.gateway.evaluate import (
    CompiledExact,
    CompiledFloat,
    CompiledMonitor,
    CompiledNumpy,
    compile_exact,
    compile_float,
    compile_interval,
    compile_numpy,
)
from roverguard.gateway.expr import Monitor
from roverguard.gateway.model import ANNULUS, CTRL_MONITOR, FEAS, GO, INVARIANT, PLANT_MONITOR
from roverguard.schemas.model import ModelParams, RelativeWaypoint, Verdict

Box = tuple[float, float]

_ACCEPTED = Verdict(ok=True)


@dataclass(frozen=True)
class _Compiled:
    sound: CompiledMonitor
    naive: CompiledFloat
    clause_names: tuple[str, ...]
    comparison_names: tuple[str, ...]


def _compile(monitor: Monitor) -> _Compiled:
    sound = compile_interval(monitor)
    return _Compiled(
        sound=sound,
        naive=compile_float(monitor),
        clause_names=tuple(clause.name for clause in monitor.clauses),
        comparison_names=tuple(cmp.name for cmp in sound.comparisons),
    )


CTRL = _compile(CTRL_MONITOR)
PLANT = _compile(PLANT_MONITOR)
FEASIBLE = _compile(FEAS)
GO_ONLY = _compile(GO)
J = _compile(INVARIANT)
ANN = _compile(ANNULUS)


def exact_fallback_count() -> int:
    """How many comparisons the exact evaluator has decided in this process."""
    return sum(c.sound.exact_calls[0] for c in (CTRL, PLANT, FEASIBLE, GO_ONLY, J, ANN))


def _verdict(
    compiled: _Compiled, clauses: tuple[int, ...], margins_of: tuple[float, ...] | None
) -> Verdict:
    margins = (
        None
        if margins_of is None
        else dict(zip(compiled.comparison_names, margins_of, strict=True))
    )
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
        if not lo <= hi or math.isnan(lo) or math.isnan(hi):
            # A box that overflowed or is empty proves nothing: every clause failed.
            names = compiled.clause_names
            return Verdict(ok=False, failed=names, undecided=names)
        bounds.extend((lo, hi))
    clauses, _states = compiled.sound.function(*bounds)
    mids = tuple((lo + hi) / 2 for lo, hi in boxes)
    margin_values = compiled.naive.function(*mids)[2] if margins else None
    return _verdict(compiled, clauses, margin_values)


def check_ctrl(
    params: ModelParams,
    v: float,
    waypoint: RelativeWaypoint,
    k: float,
    a: float,
    *,
    margins: bool = False,
) -> Verdict:
    """Controller monitor, Feas and Go at the sensed speed v (MODEL.md)."""
    fn = CTRL.sound.function
    x, y, vl, vh = waypoint.x, waypoint.y, waypoint.vl, waypoint.vh
    A, B, T, eps = params.A, params.B, params.T, params.eps
    clauses, _ = fn(x, x, y, y, v, v, k, k, a, a, vl, vl, vh, vh, A, A, B, B, T, T, eps, eps)
    if not margins and clauses == _ALL_TRUE_CTRL:
        return _ACCEPTED
    values = (x, y, v, k, a, vl, vh, A, B, T, eps)
    margin_values = CTRL.naive.function(*values)[2] if margins else None
    return _verdict(CTRL, clauses, margin_values)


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
    values = (
        waypoint.x,
        waypoint.y,
        v,
        k,
        a,
        waypoint.vl,
        waypoint.vh,
        params.A,
        params.B,
        params.T,
        params.eps,
        t,
    )
    return evaluate_points(PLANT, values, margins=margins)


def check_feasible(params: ModelParams, waypoint: RelativeWaypoint, k: float) -> Verdict:
    """Feas alone (a-independent): Ann, x > 0 and the speed window."""
    values = (
        waypoint.x,
        waypoint.y,
        0.0,
        k,
        0.0,
        waypoint.vl,
        waypoint.vh,
        params.A,
        params.B,
        params.T,
        params.eps,
    )
    return evaluate_points(FEASIBLE, values)


def check_go(
    params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float, a: float
) -> Verdict:
    """Go alone: the conditions on the acceleration (.kyx admissibleAcc)."""
    values = (
        waypoint.x,
        waypoint.y,
        v,
        k,
        a,
        waypoint.vl,
        waypoint.vh,
        params.A,
        params.B,
        params.T,
        params.eps,
    )
    return evaluate_points(GO_ONLY, values)


def check_invariant(params: ModelParams, v: float, waypoint: RelativeWaypoint, k: float) -> Verdict:
    """Loop invariant J (MODEL.md): holds before every decision of a safe run."""
    values = (
        waypoint.x,
        waypoint.y,
        v,
        k,
        waypoint.vl,
        waypoint.vh,
        params.A,
        params.B,
        params.T,
        params.eps,
    )
    return evaluate_points(J, values)


def check_annulus_box(eps: float, x: Box, y: Box, k: float) -> Verdict:
    """Ann over a box of waypoint positions: does curvature k keep every point on it?"""
    return evaluate_boxes(ANN, (x, y, (k, k), (eps, eps)))


def check_ctrl_box(
    params: ModelParams, boxes: Mapping[str, Box], *, margins: bool = False
) -> Verdict:
    """Controller monitor over boxes: ``boxes`` maps x, y, v, k, a, vl, vh to ``(lo, hi)``;
    parameters are points. Accepted only if the formula holds on the whole box."""
    return evaluate_boxes(CTRL, _boxes_in_order(CTRL_MONITOR, params, boxes), margins=margins)


def check_plant_box(
    params: ModelParams, boxes: Mapping[str, Box], *, margins: bool = False
) -> Verdict:
    """Plant monitor over boxes (x, y, v, k, a, vl, vh, t)."""
    return evaluate_boxes(PLANT, _boxes_in_order(PLANT_MONITOR, params, boxes), margins=margins)


def _boxes_in_order(
    monitor: Monitor, params: ModelParams, boxes: Mapping[str, Box]
) -> tuple[Box, ...]:
    fixed = {"A": params.A, "B": params.B, "T": params.T, "eps": params.eps}
    ordered: list[Box] = []
    for name in monitor.inputs:
        if name in fixed:
            ordered.append((fixed[name], fixed[name]))
        elif name in boxes:
            ordered.append(boxes[name])
        else:
            raise KeyError(f"box input {name!r} missing")
    return tuple(ordered)


_ALL_TRUE_CTRL = tuple(TRUE_I for _ in CTRL_MONITOR.clauses)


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
