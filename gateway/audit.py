"""``roverguard audit``: re-verify a decision log after the fact (MODEL.md throughout).

For every log (or every run of a fleet, rotated files grouped by run id):

* Integrity: every file a whole MCAP file (a torn one is named with the
  ``roverguard recover FILE`` command); holes in the sequence numbers and the gap
  records declaring them; the hash chain (``verify_chain``, keyed when a key is given),
  with the first broken link and what follows it.
* Re-verification (MODEL.md "Controller monitor", "Arithmetic"): every decision the
  engine ran the monitor on is recomputed from its recorded inputs (``relative``,
  ``setpoint.k/.a``, ``params``). A decision recorded as accepted that recomputes as
  rejected is an *unsound accept*. Rows whose box has dxy or dv > 0 are checked as boxes,
  as the engine did; point rows get the verdict of the real-valued formula.
* Commands (MODEL.md "Fallback"): the command sent is the accepted setpoint, or the
  fallback the model defines for the recorded state (recomputed: brake at
  ``fallback_acceleration`` with ``steering_curvature`` when it keeps Ann on the box,
  else the last accepted k; ``brake-blind``, ``brake-stale``; ``projected`` must pass
  the controller monitor itself). The fallback of a decision without a monitored
  setpoint needs the plan in force: the attachment is outside the hash chain, so it is
  used only if its sha256 is the one its /plan record (inside the chain) gives and it
  parses as the plan recorded; otherwise a "plan" finding. A fallback that cannot be
  recomputed (no usable plan) was still sent: "unchecked-command", which fails too.
* Timing (MODEL.md "Plant", t <= T): decision intervals longer than T, setpoint and
  state ages, watchdog fallbacks, clocks going backwards or disagreeing.
* Statistics in the shape of the paper's Table II.

Speed: re-verification runs a numpy interval evaluator generated here from the same
expression trees as every other evaluator (:func:`compile_box_numpy`): parameters folded
to constants per parameter set, sign-aware products, points kept as points, in-place
outward rounding, cache-sized chunks. It is a filter: rows it leaves undecided go to the
exact evaluator (points) or the engine's scalar box evaluator (boxes), the robust
predicates pattern of :mod:`roverguard.gateway.evaluate`.
"""

from __future__ import annotations

import glob as _glob
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Generic, TypeVar

import msgspec
import numpy as np
import numpy.typing as npt
from roverguard.gateway.arith import down, fraction_to_float_down, fraction_to_float_up, up
from roverguard.gateway.evaluate import NodeKey, compile_exact, node_key
from roverguard.gateway.expr import Cmp, Const, Formula, Monitor, Op, Or, Term, Var
from roverguard.schemas.audit import (
    FAILING_KINDS,
    STRICT_KINDS,
    AuditReport,
    ChainReport,
    CommandReport,
    FileReport,
    Finding,
    FindingKind,
    GapReport,
    ReverifyReport,
    RunReport,
    Stats,
    Summary,
    TimingReport,
)
from roverguard.schemas.log import (
    CHAIN_KEYED,
    GAP_TOPIC,
    META_CHAIN,
    META_FILE_INDEX,
    META_LOG,
    META_RUN,
    META_RUN_ID,
    GapRecord,
)
from roverguard.schemas.records import PlanRecord, RelativeBox

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

CHUNK_ROWS = 16_384
"""Rows per evaluation chunk: the temporaries of one chunk stay in the CPU cache."""


# =========================================================================== fast filter
#
# Codegen for one monitor, one set of constant inputs (the parameters) and a given split
# of the array inputs into points (lo == hi, one array) and boxes (lo and hi arrays).
# Every array operation rounds its result one ulp outward (np.nextafter, in place), as
# gateway/arith.py explains for scalars; constant subterms are folded at generation time
# to the tightest float interval around their exact rational value. NaN (0 * inf,
# inf - inf from overflowing bounds) propagates through np.minimum/np.maximum to the
# comparisons, where it passes neither the "certainly true" nor the "certainly false"
# test: such rows are undecided and go to the exact or box evaluator.


@dataclass(frozen=True)
class _Interval:
    """A folded constant: the float interval [lo, hi] around an exact value."""

    lo: float
    hi: float
    exact: Fraction | None  # set when the constant is known exactly

    @property
    def point(self) -> bool:
        return self.exact is not None


@dataclass(frozen=True)
class _Arr:
    """An array-valued subterm: variable names of its bounds (equal for a point)."""

    lo: str
    hi: str
    nonneg: bool = False  # lo >= 0 by construction (squares, absolute values)

    @property
    def point(self) -> bool:
        return self.lo == self.hi


_Val = _Interval | _Arr


def _const_of(value: Fraction) -> _Interval:
    f = float(value)
    if Fraction(f) == value:
        return _Interval(f, f, value)
    return _Interval(fraction_to_float_down(value), fraction_to_float_up(value), None)


def _fold(op: str, args: list[_Interval]) -> _Interval:
    """A constant operation on constant intervals, outward rounded (exact when the
    operands are exact and the result is a float)."""
    if all(a.exact is not None for a in args):
        xs = [a.exact for a in args]
        assert all(x is not None for x in xs)
        ex: list[Fraction] = [x for x in xs if x is not None]
        if op == "/" and ex[1] == 0:
            return _Interval(-math.inf, math.inf, None)
        value = {
            "+": lambda: ex[0] + ex[1],
            "-": lambda: ex[0] - ex[1],
            "*": lambda: ex[0] * ex[1],
            "/": lambda: ex[0] / ex[1],
            "neg": lambda: -ex[0],
            "sq": lambda: ex[0] * ex[0],
            "abs": lambda: abs(ex[0]),
            "max": lambda: max(ex[0], ex[1]),
        }[op]()
        return _const_of(value)
    # Inexact constants: interval arithmetic on the bounds, one ulp outward.
    a = args[0]
    b = args[1] if len(args) > 1 else a
    dn, nx = down, up
    if op == "+":
        return _Interval(dn(a.lo + b.lo), nx(a.hi + b.hi), None)
    if op == "-":
        return _Interval(dn(a.lo - b.hi), nx(a.hi - b.lo), None)
    if op == "neg":
        return _Interval(-a.hi, -a.lo, None)
    if op == "abs":
        lo = max(a.lo, -a.hi, 0.0)
        return _Interval(lo, max(-a.lo, a.hi), None)
    if op == "max":
        return _Interval(max(a.lo, b.lo), max(a.hi, b.hi), None)
    if op == "sq":
        m = max(a.lo, -a.hi, 0.0)
        return _Interval(max(0.0, dn(m * m)), nx(max(-a.lo, a.hi) ** 2), None)
    if op == "/":
        if b.lo <= 0.0 <= b.hi:
            return _Interval(-math.inf, math.inf, None)
        quotients = [a.lo / b.lo, a.lo / b.hi, a.hi / b.lo, a.hi / b.hi]
    else:
        quotients = [a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi]
    if any(math.isnan(q) for q in quotients):
        return _Interval(-math.inf, math.inf, None)
    return _Interval(dn(min(quotients)), nx(max(quotients)), None)


@dataclass
class _Gen:
    points: frozenset[str]
    constants: Mapping[str, float]
    lines: list[str] = field(default_factory=list)
    memo: dict[NodeKey, _Val] = field(default_factory=dict)
    counter: int = 0

    def fresh(self) -> str:
        self.counter += 1
        return f"n{self.counter}"

    def emit(self, line: str) -> None:
        self.lines.append(line)

    def lit(self, value: float) -> str:
        if math.isinf(value):
            return "INF" if value > 0 else "NINF"
        return repr(value)

    # -- rounding of a freshly computed temporary, in place --------------------------
    def down(self, name: str) -> None:
        self.emit(f"nextafter({name}, NINF, out={name})")

    def up(self, name: str) -> None:
        self.emit(f"nextafter({name}, INF, out={name})")

    def rounded_point(self, expr: str, nonneg: bool = False) -> _Arr:
        """[dn(p), nx(p)] around one rounded-to-nearest result p."""
        name = self.fresh()
        self.emit(f"{name}h = {expr}")
        self.emit(f"{name}l = nextafter({name}h, NINF)")
        self.up(f"{name}h")
        if nonneg:
            self.emit(f"maximum({name}l, 0.0, out={name}l)")
        return _Arr(f"{name}l", f"{name}h", nonneg)

    def bounds(self, lo_expr: str, hi_expr: str, nonneg: bool = False) -> _Arr:
        """[dn(lo), nx(hi)] for freshly computed (temporary) bound expressions."""
        name = self.fresh()
        self.emit(f"{name}l = {lo_expr}")
        self.emit(f"{name}h = {hi_expr}")
        self.down(f"{name}l")
        self.up(f"{name}h")
        if nonneg:
            self.emit(f"maximum({name}l, 0.0, out={name}l)")
        return _Arr(f"{name}l", f"{name}h", nonneg)

    def exact_bounds(self, lo_expr: str, hi_expr: str, nonneg: bool = False) -> _Arr:
        """Bounds computed without rounding (negation, abs, max): no widening needed."""
        name = self.fresh()
        if lo_expr == hi_expr:
            self.emit(f"{name} = {lo_expr}")
            return _Arr(name, name, nonneg)
        self.emit(f"{name}l = {lo_expr}")
        self.emit(f"{name}h = {hi_expr}")
        return _Arr(f"{name}l", f"{name}h", nonneg)

    # -- terms -----------------------------------------------------------------------
    def term(self, t: Term) -> _Val:
        key = node_key(t)
        found = self.memo.get(key)
        if found is not None:
            return found
        value = self._term(t)
        self.memo[key] = value
        return value

    def _term(self, t: Term) -> _Val:
        if isinstance(t, Var):
            if t.name in self.constants:
                return _const_of(Fraction(self.constants[t.name]))
            if t.name in self.points:
                return _Arr(f"{t.name}_", f"{t.name}_")
            return _Arr(f"{t.name}_l", f"{t.name}_h")
        if isinstance(t, Const):
            return _const_of(t.value)
        assert isinstance(t, Op)
        args = [self.term(arg) for arg in t.args]
        if all(isinstance(a, _Interval) for a in args):
            return _fold(t.op, [a for a in args if isinstance(a, _Interval)])
        op = t.op
        if op == "neg":
            a = args[0]
            assert isinstance(a, _Arr)
            return self.exact_bounds(f"-{a.hi}", f"-{a.lo}")
        if op == "abs":
            return self._abs(args[0])
        if op == "sq":
            return self._sq(args[0])
        if op == "max":
            return self._max(args[0], args[1])
        if op == "+":
            return self._add(args[0], args[1])
        if op == "-":
            return self._sub(args[0], args[1])
        if op == "*":
            return self._mul(args[0], args[1])
        if op == "/":
            return self._div(args[0], args[1])
        raise AssertionError(op)  # pragma: no cover - OpName is a closed Literal

    def _bnd(self, v: _Val) -> tuple[str, str]:
        if isinstance(v, _Interval):
            return self.lit(v.lo), self.lit(v.hi)
        return v.lo, v.hi

    def _nonneg(self, v: _Val) -> bool:
        return v.lo >= 0.0 if isinstance(v, _Interval) else v.nonneg

    def _is_point(self, v: _Val) -> bool:
        return v.point

    def _add(self, a: _Val, b: _Val) -> _Arr:
        nonneg = self._nonneg(a) and self._nonneg(b)
        if a.point and b.point:
            return self.rounded_point(f"{self._bnd(a)[0]} + {self._bnd(b)[0]}", nonneg)
        (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        return self.bounds(f"{al} + {bl}", f"{ah} + {bh}", nonneg)

    def _sub(self, a: _Val, b: _Val) -> _Arr:
        if a.point and b.point:
            return self.rounded_point(f"{self._bnd(a)[0]} - {self._bnd(b)[0]}")
        (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        return self.bounds(f"{al} - {bh}", f"{ah} - {bl}")

    def _abs(self, a: _Val) -> _Arr:
        assert isinstance(a, _Arr)
        if a.nonneg:
            return a
        if a.point:
            return self.exact_bounds(f"absolute({a.lo})", f"absolute({a.lo})", nonneg=True)
        return self.exact_bounds(
            f"maximum(maximum({a.lo}, -{a.hi}), 0.0)",
            f"maximum(-{a.lo}, {a.hi})",
            nonneg=True,
        )

    def _sq(self, a: _Val) -> _Arr:
        assert isinstance(a, _Arr)
        if a.point:
            return self.rounded_point(f"{a.lo} * {a.lo}", nonneg=True)
        if a.nonneg:
            return self.bounds(f"{a.lo} * {a.lo}", f"{a.hi} * {a.hi}", nonneg=True)
        m = self.exact_bounds(
            f"maximum(maximum({a.lo}, -{a.hi}), 0.0)", f"maximum(-{a.lo}, {a.hi})"
        )
        return self.bounds(f"{m.lo} * {m.lo}", f"{m.hi} * {m.hi}", nonneg=True)

    def _max(self, a: _Val, b: _Val) -> _Arr:
        (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        nonneg = self._nonneg(a) or self._nonneg(b)
        if a.point and b.point:
            return self.exact_bounds(f"maximum({al}, {bl})", f"maximum({al}, {bl})", nonneg)
        return self.exact_bounds(f"maximum({al}, {bl})", f"maximum({ah}, {bh})", nonneg)

    def _mul(self, a: _Val, b: _Val) -> _Val:
        if isinstance(b, _Interval) and not isinstance(a, _Interval):
            a, b = b, a  # constant first
        if isinstance(a, _Interval):
            assert isinstance(b, _Arr)
            if a.exact == 0:
                return _const_of(Fraction(0))  # 0 times any real (bounds are finite reals)
            if a.exact == 1:
                return b  # exact: no rounding
            if a.point:
                c = self.lit(a.lo)
                if b.point:
                    return self.rounded_point(f"{c} * {b.lo}", b.nonneg and a.lo > 0)
                if a.lo > 0:
                    return self.bounds(f"{b.lo} * {c}", f"{b.hi} * {c}", b.nonneg)
                return self.bounds(f"{b.hi} * {c}", f"{b.lo} * {c}")
        if a.point and b.point:
            (al, _), (bl, _) = self._bnd(a), self._bnd(b)
            return self.rounded_point(f"{al} * {bl}", self._nonneg(a) and self._nonneg(b))
        if not a.point and b.point:
            a, b = b, a  # point first
        (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        if a.point:
            first, second = self.fresh(), self.fresh()
            self.emit(f"{first} = {al} * {bl}")
            self.emit(f"{second} = {al} * {bh}")
            return self.bounds(f"minimum({first}, {second})", f"maximum({first}, {second})")
        if self._nonneg(a) and self._nonneg(b):
            return self.bounds(f"{al} * {bl}", f"{ah} * {bh}", nonneg=True)
        if self._nonneg(b):
            a, b = b, a
            (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        if self._nonneg(a):
            # a >= 0: the product is increasing in b, so its extremes are at bl and bh.
            return self.bounds(
                f"minimum({al} * {bl}, {ah} * {bl})", f"maximum({al} * {bh}, {ah} * {bh})"
            )
        p = [self.fresh() for _ in range(4)]
        for name, expr in zip(
            p, (f"{al} * {bl}", f"{al} * {bh}", f"{ah} * {bl}", f"{ah} * {bh}"), strict=True
        ):
            self.emit(f"{name} = {expr}")
        return self.bounds(
            f"minimum(minimum({p[0]}, {p[1]}), minimum({p[2]}, {p[3]}))",
            f"maximum(maximum({p[0]}, {p[1]}), maximum({p[2]}, {p[3]}))",
        )

    def _div(self, a: _Val, b: _Val) -> _Val:
        if isinstance(b, _Interval):
            assert isinstance(a, _Arr)
            if b.lo <= 0.0 <= b.hi:
                return _Interval(-math.inf, math.inf, None)
            if b.point:
                c = self.lit(b.lo)
                if a.point:
                    return self.rounded_point(f"{a.lo} / {c}", a.nonneg and b.lo > 0)
                if b.lo > 0:
                    return self.bounds(f"{a.lo} / {c}", f"{a.hi} / {c}", a.nonneg)
                return self.bounds(f"{a.hi} / {c}", f"{a.lo} / {c}")
        # General quotient; a divisor interval containing 0 gives (-inf, inf).
        (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        p = [self.fresh() for _ in range(4)]
        for name, expr in zip(
            p, (f"{al} / {bl}", f"{al} / {bh}", f"{ah} / {bl}", f"{ah} / {bh}"), strict=True
        ):
            self.emit(f"{name} = {expr}")
        straddles = self.fresh()
        self.emit(f"{straddles} = ({bl} <= 0.0) & ({bh} >= 0.0)")
        out = self.bounds(
            f"minimum(minimum({p[0]}, {p[1]}), minimum({p[2]}, {p[3]}))",
            f"maximum(maximum({p[0]}, {p[1]}), maximum({p[2]}, {p[3]}))",
        )
        self.emit(f"{out.lo} = where({straddles}, NINF, {out.lo})")
        self.emit(f"{out.hi} = where({straddles}, INF, {out.hi})")
        return out

    # -- comparisons and clauses -------------------------------------------------------
    def comparison(self, cmp: Cmp) -> tuple[str, str]:
        """Names of (certainly true, certainly false) for one comparison."""
        lhs, rhs = self.term(cmp.lhs), self.term(cmp.rhs)
        if isinstance(lhs, _Interval) and isinstance(rhs, _Interval):
            if cmp.op == "<=":
                t, f = lhs.hi <= rhs.lo, lhs.lo > rhs.hi
            else:
                t, f = lhs.hi < rhs.lo, lhs.lo >= rhs.hi
            return repr(bool(t)), repr(bool(f))
        (ll, lh), (rl, rh) = self._bnd(lhs), self._bnd(rhs)
        name = self.fresh()
        if cmp.op == "<=":
            self.emit(f"{name}t = {lh} <= {rl}")
            self.emit(f"{name}f = {ll} > {rh}")
        else:
            self.emit(f"{name}t = {lh} < {rl}")
            self.emit(f"{name}f = {ll} >= {rh}")
        return f"{name}t", f"{name}f"

    def formula(self, formula: Formula) -> tuple[str, str]:
        """Kleene logic on (certainly true, certainly false) pairs."""
        if isinstance(formula, Cmp):
            return self.comparison(formula)
        parts = [self.formula(part) for part in formula.parts]
        all_t, any_f = " & ".join(p[0] for p in parts), " | ".join(p[1] for p in parts)
        any_t, all_f = " | ".join(p[0] for p in parts), " & ".join(p[1] for p in parts)
        ts, fs = (any_t, all_f) if isinstance(formula, Or) else (all_t, any_f)
        name = self.fresh()
        self.emit(f"{name}t = {ts}")
        self.emit(f"{name}f = {fs}")
        return f"{name}t", f"{name}f"


@dataclass(frozen=True)
class CompiledBoxNumpy:
    """A monitor compiled for arrays of boxes, with constant inputs folded.

    ``function(lo, hi)``: ``lo[name]`` (and ``hi[name]`` for box inputs) are float64
    arrays of one length; it returns ``(certainly_true, certainly_false)``, bool arrays
    of shape (n_clauses, n). A row is decided when every clause is one or the other.
    ``source`` is the generated code of one chunk, for review.
    """

    monitor: Monitor
    points: frozenset[str]
    constants: tuple[tuple[str, float], ...]
    function: Callable[
        [Mapping[str, FloatArray], Mapping[str, FloatArray]], tuple[BoolArray, BoolArray]
    ]
    source: str


def compile_box_numpy(
    monitor: Monitor, constants: Mapping[str, float], points: Sequence[str] = ()
) -> CompiledBoxNumpy:
    """Generate the vectorised interval filter of ``monitor`` (see the section comment).

    ``constants`` fixes inputs to one value for every row (the parameters A, B, T, eps);
    ``points`` names array inputs given as points (one array; k, a, vl, vh in the log).
    """
    for name, value in constants.items():
        if not math.isfinite(value):
            raise ValueError(f"constant input {name} is not finite: {value!r}")
    gen = _Gen(points=frozenset(points), constants=dict(constants))
    arrays = [name for name in monitor.inputs if name not in constants]
    for name in arrays:
        if name in gen.points:
            gen.emit(f"{name}_ = lo[{name!r}]")
        else:
            gen.emit(f"{name}_l = lo[{name!r}]")
            gen.emit(f"{name}_h = hi[{name!r}]")
    for i, clause in enumerate(monitor.clauses):
        t, f = gen.formula(clause.formula)
        gen.emit(f"out_t[{i}] = {t}")
        gen.emit(f"out_f[{i}] = {f}")
    source = "\n".join(["def chunk(lo, hi, out_t, out_f):", *("    " + line for line in gen.lines)])
    namespace: dict[str, Any] = {
        "nextafter": np.nextafter,
        "maximum": np.maximum,
        "minimum": np.minimum,
        "absolute": np.absolute,
        "where": np.where,
        "INF": math.inf,
        "NINF": -math.inf,
    }
    exec(compile(source, f"<box-numpy {monitor.name}>", "exec"), namespace)
    chunk = namespace["chunk"]
    n_clauses = len(monitor.clauses)

    def evaluate(
        lo: Mapping[str, FloatArray], hi: Mapping[str, FloatArray]
    ) -> tuple[BoolArray, BoolArray]:
        n = len(lo[arrays[0]]) if arrays else 0
        out_t = np.empty((n_clauses, n), dtype=bool)
        out_f = np.empty((n_clauses, n), dtype=bool)
        finite = np.ones(n, dtype=bool)
        for name in arrays:
            finite &= np.isfinite(lo[name])
            if name not in gen.points:
                finite &= np.isfinite(hi[name]) & (lo[name] <= hi[name])
        with np.errstate(all="ignore"):
            for start in range(0, n, CHUNK_ROWS):
                stop = min(n, start + CHUNK_ROWS)
                lo_c = {name: lo[name][start:stop] for name in arrays}
                hi_c = {name: hi[name][start:stop] for name in arrays if name not in gen.points}
                chunk(lo_c, hi_c, out_t[:, start:stop], out_f[:, start:stop])
        if not finite.all():
            # Not a finite box: no certain answer; the exact evaluator refuses it too.
            out_t[:, ~finite] = False
            out_f[:, ~finite] = False
        return out_t, out_f

    return CompiledBoxNumpy(monitor, gen.points, tuple(sorted(constants.items())), evaluate, source)


# =========================================================================== sound verdicts


@dataclass(frozen=True)
class RowVerdicts:
    """``clause_ok[i, j]``: clause i of the monitor holds at row j (on its whole box).
    ``exact_rows``: point rows decided by the exact evaluator; ``box_rows``: box rows
    decided by the engine's scalar box evaluator (unknown there counts as failed)."""

    clause_names: tuple[str, ...]
    clause_ok: BoolArray
    exact_rows: int
    box_rows: int

    @property
    def ok(self) -> BoolArray:
        result: BoolArray = np.all(self.clause_ok, axis=0)
        return result


_BOX_CACHE: dict[tuple[str, tuple[tuple[str, float], ...], frozenset[str]], CompiledBoxNumpy] = {}


def _box_program(
    monitor: Monitor, constants: Mapping[str, float], points: Sequence[str]
) -> CompiledBoxNumpy:
    key = (monitor.name, tuple(sorted(constants.items())), frozenset(points))
    found = _BOX_CACHE.get(key)
    if found is None:
        found = _BOX_CACHE[key] = compile_box_numpy(monitor, constants, points)
    return found


def check_ctrl_rows(
    params: Mapping[str, float],
    lo: Mapping[str, FloatArray],
    hi: Mapping[str, FloatArray],
) -> RowVerdicts:
    """The controller monitor (MODEL.md) on many rows with one parameter set.

    ``lo``/``hi`` give x, y, v as boxes; k, a, vl, vh are points (``lo`` only). Rows
    where ``lo == hi`` for x, y and v are points and get the real-valued verdict (exact
    evaluator where the filter is undecided); other rows are accepted only if the
    formula holds on the whole box (the engine's scalar box evaluator where undecided).
    """
    from roverguard.gateway.model import CTRL_MONITOR
    from roverguard.gateway.monitor import check_ctrl_box
    from roverguard.schemas.model import ModelParams

    program = _box_program(CTRL_MONITOR, params, ("k", "a", "vl", "vh"))
    certain_t, certain_f = program.function(lo, hi)
    clause_ok = certain_t
    undecided = np.flatnonzero(~np.all(certain_t | certain_f, axis=0))
    names = tuple(clause.name for clause in CTRL_MONITOR.clauses)
    exact_rows = box_rows = 0
    if len(undecided):
        exact = _exact_ctrl()
        model = ModelParams(**params)
        for row in undecided:
            values = {name: float(lo[name][row]) for name in ("x", "y", "v", "k", "a", "vl", "vh")}
            highs = {name: float(hi[name][row]) for name in ("x", "y", "v")}
            if not all(math.isfinite(v) for v in (*values.values(), *highs.values())):
                clause_ok[:, row] = False
                continue
            if all(highs[name] == values[name] for name in highs):
                exact_rows += 1
                ordered = [values[n] if n in values else params[n] for n in CTRL_MONITOR.inputs]
                truths, _ = exact(ordered)
                clause_ok[:, row] = truths
            else:
                box_rows += 1
                boxes = {name: (values[name], highs.get(name, values[name])) for name in values}
                verdict = check_ctrl_box(model, boxes)
                clause_ok[:, row] = [name not in verdict.failed for name in names]
    return RowVerdicts(names, clause_ok, exact_rows, box_rows)


_EXACT: list[Any] = []


def _exact_ctrl() -> Any:
    if not _EXACT:
        from roverguard.gateway.model import CTRL_MONITOR

        _EXACT.append(compile_exact(CTRL_MONITOR))
    return _EXACT[0]


def relative_bounds(
    x: FloatArray, y: FloatArray, v: FloatArray, dxy: FloatArray, dv: FloatArray
) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    """The boxes the engine checks, built the same way as ``roverguard.gateway.engine.xy_boxes``/``v_box``:
    x, y widened by dxy and v by dv, each bound one ulp outward; v's lower bound at least
    0; rows with dxy == 0 (dv == 0) keep x, y (v) as points."""
    with np.errstate(all="ignore"):
        x_lo = np.where(dxy == 0.0, x, np.nextafter(x - dxy, -np.inf))
        x_hi = np.where(dxy == 0.0, x, np.nextafter(x + dxy, np.inf))
        y_lo = np.where(dxy == 0.0, y, np.nextafter(y - dxy, -np.inf))
        y_hi = np.where(dxy == 0.0, y, np.nextafter(y + dxy, np.inf))
        v_lo = np.where(dv == 0.0, v, np.maximum(0.0, np.nextafter(v - dv, -np.inf)))
        v_hi = np.where(dv == 0.0, v, np.nextafter(v + dv, np.inf))
    return {"x": x_lo, "y": y_lo, "v": v_lo}, {"x": x_hi, "y": y_hi, "v": v_hi}


# =========================================================================== reading logs

R = TypeVar("R")

DECISION_TOPIC = "/decision"  # roverguard.gateway.runtime.DECISION_TOPIC
STATE_TOPIC = "/state"  # roverguard.gateway.runtime.STATE_TOPIC
PLAN_TOPIC = "/plan"
CLOCK_DISAGREEMENT_S = 0.05
"""Wall and monotonic time between two decisions may differ by this much (NTP slews
stay far below it; a step of the wall clock does not) before it is reported."""
MAX_FINDINGS_PER_KIND = 20
"""Findings listed per kind and run; ``findings_total`` counts all of them."""


class AuditError(Exception):
    """An audit that cannot start (no such file, bad key file): names the file and what."""


# Light views of the records: only the fields the audit reads. msgspec skips the others
# while decoding, which is what makes the decode fast; unknown fields are allowed so
# these views keep reading logs written by newer versions (schemas/records.py rules).
class _Env(msgspec.Struct, Generic[R], frozen=True):
    seq: int
    record: R


class _SeqOnly(msgspec.Struct, frozen=True):
    seq: int


class _Params(msgspec.Struct, frozen=True):
    A: float
    B: float
    T: float
    eps: float


class _Setpoint(msgspec.Struct, frozen=True):
    stamp_ns: int
    waypoint: str
    k: float
    a: float


class _Sample(msgspec.Struct, frozen=True):
    stamp_ns: int
    east: float
    north: float
    psi: float
    v: float
    pos_err: float = 0.0
    v_err: float = 0.0


class _Command(msgspec.Struct, frozen=True):
    source: str
    reason: str
    waypoint: str
    k: float
    a: float


class _Verdict(msgspec.Struct, frozen=True):
    ok: bool
    failed: tuple[str, ...] = ()


class _Decision(msgspec.Struct, frozen=True):
    seq: int
    vehicle: str
    kind: str
    decided_mono_ns: int
    decided_wall_ns: int
    current_waypoint: str
    params: _Params
    outcome: str
    setpoint: _Setpoint | None = None
    state: _Sample | None = None
    state_received_mono_ns: int | None = None
    relative: RelativeBox | None = None
    verdict: _Verdict | None = None
    reasons: tuple[str, ...] = ()
    command: _Command | None = None


class _State(msgspec.Struct, frozen=True):
    received_mono_ns: int
    sample: _Sample
    relative: RelativeBox | None = None
    plant: _Verdict | None = None
    rejected: str | None = None
    advanced_to: str | None = None


_DECODE_DECISION = msgspec.json.Decoder(_Env[_Decision])
_DECODE_STATE = msgspec.json.Decoder(_Env[_State])
_DECODE_GAP = msgspec.json.Decoder(_Env[GapRecord])
_DECODE_PLAN = msgspec.json.Decoder(_Env[PlanRecord])
_DECODE_SEQ = msgspec.json.Decoder(_SeqOnly)


@dataclass
class _FileMeta:
    path: Path
    run_id: str
    file_index: int
    chain: str
    torn: bool
    run_meta: dict[str, str]
    error: str = ""


def _read_meta(path: Path) -> _FileMeta:
    """The file's log metadata, read from the front of the file (works on torn files)."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader
    from roverguard.gateway.decision_log import DecisionLogError, is_torn

    try:
        torn = is_torn(path)
    except DecisionLogError as exc:
        return _FileMeta(path, f"?{path}", 0, "", False, {}, str(exc))
    log_meta: dict[str, str] | None = None
    run_meta: dict[str, str] = {}
    error = ""
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, validate_crcs=False).records:
                if isinstance(record, Metadata):
                    if record.name == META_LOG:
                        log_meta = dict(record.metadata)
                    elif record.name == META_RUN:
                        run_meta = dict(record.metadata)
                    if log_meta is not None and (run_meta or record.name == META_RUN):
                        break
    except Exception as exc:  # a torn or foreign file: report what we have
        error = f"{type(exc).__name__}: {exc}"
    if log_meta is None:
        return _FileMeta(
            path,
            f"?{path}",
            0,
            "",
            torn,
            {},
            error or f"no {META_LOG!r} metadata: not a roverguard log",
        )
    try:
        index = int(log_meta.get(META_FILE_INDEX, "0"))
    except ValueError:
        index = 0
    return _FileMeta(
        path,
        log_meta.get(META_RUN_ID, f"?{path}"),
        index,
        log_meta.get(META_CHAIN, ""),
        torn,
        run_meta,
    )


def expand_paths(paths: Sequence[Path | str]) -> list[Path]:
    """Files, directories (their ``*.mcap``) and globs, in order, without duplicates."""
    from roverguard.gateway.decision_log import log_files

    found: list[Path] = []
    for item in paths:
        path = Path(item)
        if path.is_dir():
            found.extend(log_files(path))
        elif path.exists():
            found.append(path)
        elif any(ch in str(item) for ch in "*?["):
            found.extend(Path(p) for p in sorted(_glob.glob(str(item))))
        else:
            raise AuditError(f"{item}: no such file or directory")
    unique: list[Path] = []
    seen: set[Path] = set()
    for path in found:
        resolved = path.resolve()
        if resolved not in seen:
            seen.add(resolved)
            unique.append(path)
    if not unique:
        raise AuditError(f"{', '.join(str(p) for p in paths)}: no .mcap files found")
    return unique


def group_runs(paths: Sequence[Path]) -> list[list[_FileMeta]]:
    """Files grouped by run id (rotated files of one run), each group in chain order."""
    groups: dict[str, list[_FileMeta]] = {}
    for path in paths:
        meta = _read_meta(path)
        groups.setdefault(meta.run_id, []).append(meta)
    return [sorted(group, key=lambda m: (m.file_index, m.path.name)) for group in groups.values()]


@dataclass
class _Decoded:
    decisions: list[_Decision] = field(default_factory=list)
    states: list[_State] = field(default_factory=list)
    gaps: list[GapRecord] = field(default_factory=list)
    decision_log_seqs: list[int] = field(default_factory=list)  # the envelope seq of each
    plans: list[tuple[int, PlanRecord]] = field(default_factory=list)  # (envelope seq, record)
    seqs: list[int] = field(default_factory=list)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)  # (file, name, data)
    errors: list[tuple[str, str]] = field(default_factory=list)  # (file, message)
    messages_per_file: dict[str, tuple[int, int | None, int | None]] = field(default_factory=dict)


def _decode_files(files: Sequence[_FileMeta]) -> _Decoded:
    """One linear pass over every whole file: decisions, states, gaps, plans, seqs."""
    from mcap.records import Attachment, Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader

    out = _Decoded()
    for meta in files:
        if meta.torn or meta.error:
            continue
        channels: dict[int, str] = {}
        count, first, last = 0, None, None
        try:
            with open(meta.path, "rb") as f:
                for record in StreamReader(f, validate_crcs=False).records:
                    if isinstance(record, Message):
                        topic = channels.get(record.channel_id, "")
                        data = record.data
                        try:
                            if topic == DECISION_TOPIC:
                                env_d = _DECODE_DECISION.decode(data)
                                out.decisions.append(env_d.record)
                                out.decision_log_seqs.append(env_d.seq)
                                seq = env_d.seq
                            elif topic == STATE_TOPIC:
                                env_s = _DECODE_STATE.decode(data)
                                out.states.append(env_s.record)
                                seq = env_s.seq
                            elif topic == GAP_TOPIC:
                                env_g = _DECODE_GAP.decode(data)
                                out.gaps.append(env_g.record)
                                seq = env_g.seq
                            elif topic == PLAN_TOPIC:
                                env_p = _DECODE_PLAN.decode(data)
                                out.plans.append((env_p.seq, env_p.record))
                                seq = env_p.seq
                            else:
                                seq = _DECODE_SEQ.decode(data).seq
                        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                            out.errors.append(
                                (
                                    str(meta.path),
                                    f"record on {topic!r} at log time {record.log_time} does not decode: {exc}",
                                )
                            )
                            continue
                        out.seqs.append(seq)
                        count += 1
                        first = seq if first is None else first
                        last = seq
                    elif isinstance(record, Channel):
                        channels[record.id] = record.topic
                    elif isinstance(record, Attachment):
                        # every file of a run carries the plan: each copy is checked
                        out.attachments.append((str(meta.path), record.name, bytes(record.data)))
                    elif isinstance(record, DataEnd):
                        break
        except Exception as exc:
            out.errors.append((str(meta.path), f"cannot read: {type(exc).__name__}: {exc}"))
        out.messages_per_file[str(meta.path)] = (count, first, last)
    return out


# =========================================================================== one run


@dataclass
class _Findings:
    items: list[Finding] = field(default_factory=list)
    totals: dict[str, int] = field(default_factory=dict)

    def add(self, kind: FindingKind, file: str, message: str, seq: int | None = None) -> None:
        count = self.totals.get(kind, 0)
        self.totals[kind] = count + 1
        if count < MAX_FINDINGS_PER_KIND:
            self.items.append(Finding(kind=kind, file=file, seq=seq, message=message))


@dataclass
class PlotData:
    """What the plot needs from one run (plain arrays; built only with ``--plot``)."""

    title: str
    bands: tuple[Any, ...]
    state_t: FloatArray
    state_east: FloatArray
    state_north: FloatArray
    state_v: FloatArray
    state_vl: FloatArray
    state_vh: FloatArray
    plant_failed_t: FloatArray
    decision_t: FloatArray
    decision_east: FloatArray
    decision_north: FloatArray
    decision_class: npt.NDArray[np.int8]  # 0 accepted, 1 fallback, 2 unsound accept / mismatch
    ctrl_failed_t: FloatArray


def _chain_report(
    files: Sequence[_FileMeta], key: bytes | None, findings: _Findings
) -> ChainReport:
    from roverguard.gateway.decision_log import DecisionLogError, verify_runs

    keyed = any(meta.chain == CHAIN_KEYED for meta in files)
    first = str(files[0].path)
    unusable = [meta for meta in files if meta.torn or meta.error]
    if unusable:
        reason = f"{unusable[0].path}: file is torn or unreadable; chain not checked"
        findings.add("chain", str(unusable[0].path), reason)
        return ChainReport(
            status="unverified", keyed=keyed, key_given=key is not None, reason=reason
        )
    if keyed and key is None:
        reason = "the log's chain is keyed: pass --key-file to verify it"
        findings.add("chain", first, reason)
        return ChainReport(status="unverified", keyed=keyed, key_given=False, reason=reason)
    try:
        broken, ends = verify_runs([meta.path for meta in files], hmac_key=key)
    except DecisionLogError as exc:
        findings.add("chain", first, str(exc))
        return ChainReport(
            status="unverified", keyed=keyed, key_given=key is not None, reason=str(exc)
        )
    if broken is None:
        return ChainReport(
            status="intact",
            keyed=keyed,
            key_given=key is not None,
            closed=all(end.closed for end in ends),
        )
    following, consistent, breaks = _after_break(files, broken.file, broken.position, key)
    message = (
        f"{broken}; {following} records follow, {consistent} of them chain onto their "
        f"stored predecessor"
        + (f", further breaks at seq {', '.join(map(str, breaks))}" if breaks else "")
    )
    if not keyed:
        message += " (unkeyed chain)"
    findings.add("chain", broken.file, message, broken.seq)
    return ChainReport(
        status="broken",
        keyed=keyed,
        key_given=key is not None,
        break_seq=broken.seq,
        break_topic=broken.topic,
        break_file=broken.file,
        break_position=broken.position,
        reason=broken.reason,
        following_records=following,
        following_consistent=consistent,
        following_breaks=breaks,
    )


def _after_break(
    files: Sequence[_FileMeta], file: str, position: int, key: bytes | None
) -> tuple[int, int, list[int]]:
    """What follows the first broken link: records after it, how many chain onto the
    link stored in their predecessor (so an isolated alteration shows as one break),
    and the seqs of the first further breaks."""
    from mcap.records import Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader
    from roverguard.gateway.decision_log import chain_link
    from roverguard.schemas.log import Envelope

    decoder = msgspec.json.Decoder(Envelope[msgspec.Raw])
    secret = key or b""
    started = False
    previous: bytes | None = None
    following = consistent = 0
    breaks: list[int] = []
    for meta in files:
        if not started and str(meta.path) != file:
            continue
        channels: dict[int, str] = {}
        index = -1
        with open(meta.path, "rb") as f:
            for record in StreamReader(f, validate_crcs=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, DataEnd):
                    break
                elif isinstance(record, Message):
                    index += 1
                    if not started:
                        if index < position:
                            continue
                        started = True
                    try:
                        env = decoder.decode(record.data)
                        stored = bytes.fromhex(env.link)
                    except (msgspec.DecodeError, ValueError):
                        previous = None
                        continue
                    if previous is not None:
                        following += 1
                        topic = channels.get(record.channel_id, "")
                        link = chain_link(
                            previous, env.seq, record.log_time, topic, bytes(env.record), secret
                        )
                        if link == stored:
                            consistent += 1
                        elif len(breaks) < 10:
                            breaks.append(env.seq)
                    previous = stored
    return following, consistent, breaks


def _gap_report(files: Sequence[_FileMeta], decoded: _Decoded, findings: _Findings) -> GapReport:
    seqs = np.unique(np.asarray(decoded.seqs, dtype=np.int64))
    holes: list[tuple[int, int]] = []
    if len(seqs):
        if files[0].file_index == 0 and seqs[0] > 0:
            holes.append((0, int(seqs[0]) - 1))
        jumps = np.flatnonzero(np.diff(seqs) > 1)
        holes.extend((int(seqs[j]) + 1, int(seqs[j + 1]) - 1) for j in jumps)
    declared = sorted({tuple(r) for gap in decoded.gaps for r in gap.missing})
    declared_pairs = [(int(a), int(b)) for a, b in declared]

    def covered(hole: tuple[int, int]) -> bool:
        return any(a <= hole[0] and hole[1] <= b for a, b in declared_pairs)

    undeclared = [hole for hole in holes if not covered(hole)]
    first = str(files[0].path)
    for a, b in holes:
        status = "declared by a gap record" if covered((a, b)) else "NOT declared by any gap record"
        findings.add("gap", first, f"seqs {a}..{b} missing ({b - a + 1} records), {status}", a)
    for gap in decoded.gaps:
        if not holes:
            findings.add(
                "gap", first, f"gap record declares {gap.count} dropped records {gap.missing}"
            )
    indexes = [meta.file_index for meta in files]
    expected = set(range(0, max(indexes) + 1))
    for missing in sorted(expected - set(indexes)):
        findings.add(
            "missing-file",
            first,
            f"rotated file {missing} of run {files[0].run_id} is not among the files given",
        )
    return GapReport(
        holes=holes,
        declared=declared_pairs,
        undeclared=undeclared,
        gap_records=len(decoded.gaps),
        missing=sum(b - a + 1 for a, b in holes),
    )


@dataclass
class _Reverified:
    report: ReverifyReport
    monitored: list[int]  # indices into decisions
    ok: BoolArray  # recomputed verdict per monitored row
    unsound: set[int]  # decision indices
    clause_failures: dict[str, int]


def _reverify(decisions: Sequence[_Decision], findings: _Findings, file: str) -> _Reverified:
    """Recompute the controller monitor for every decision the engine checked."""
    from roverguard.gateway.model import CTRL_MONITOR
    from roverguard.gateway.monitor import check_ctrl_box
    from roverguard.schemas.model import ModelParams

    started = time.perf_counter()
    monitored: list[int] = []
    unverifiable: list[int] = []
    for i, d in enumerate(decisions):
        checked = d.relative is not None and d.setpoint is not None
        if d.outcome == "accepted":
            (monitored if checked else unverifiable).append(i)
        elif checked and d.verdict is not None:
            monitored.append(i)
    unsound: set[int] = set()
    for i in unverifiable:
        d = decisions[i]
        unsound.add(i)
        findings.add(
            "unsound-accept",
            file,
            f"decision {d.seq} ({d.kind}) recorded as accepted without the inputs the monitor "
            "needs (relative box and setpoint): it cannot have been checked",
            d.seq,
        )
    n = len(monitored)
    ok = np.zeros(n, dtype=bool)
    names = tuple(clause.name for clause in CTRL_MONITOR.clauses)
    clause_failures = dict.fromkeys(names, 0)
    exact_rows = box_rows = points = mismatches = 0
    by_params: dict[_Params, list[int]] = {}
    for j, i in enumerate(monitored):
        by_params.setdefault(decisions[i].params, []).append(j)
    for params, rows in by_params.items():
        sel = [decisions[monitored[j]] for j in rows]
        rel = [d.relative for d in sel]
        sp = [d.setpoint for d in sel]

        def col(values: list[float]) -> FloatArray:
            return np.fromiter(values, dtype=np.float64, count=len(values))

        x = col([r.x for r in rel if r is not None])
        y = col([r.y for r in rel if r is not None])
        v = col([r.v for r in rel if r is not None])
        dxy = col([r.dxy for r in rel if r is not None])
        dv = col([r.dv for r in rel if r is not None])
        lo, hi = relative_bounds(x, y, v, dxy, dv)
        lo["vl"] = col([r.vl for r in rel if r is not None])
        lo["vh"] = col([r.vh for r in rel if r is not None])
        lo["k"] = col([s.k for s in sp if s is not None])
        lo["a"] = col([s.a for s in sp if s is not None])
        constants = {"A": params.A, "B": params.B, "T": params.T, "eps": params.eps}
        result = check_ctrl_rows(constants, lo, hi)
        exact_rows += result.exact_rows
        box_rows += result.box_rows
        points += int(np.count_nonzero((dxy == 0.0) & (dv == 0.0)))
        row_ok = result.ok
        ok[rows] = row_ok
        for c, name in enumerate(names):
            clause_failures[name] += int(np.count_nonzero(~result.clause_ok[c]))
        recorded = np.fromiter((d.outcome == "accepted" for d in sel), dtype=bool, count=len(sel))
        model = ModelParams(A=params.A, B=params.B, T=params.T, eps=params.eps)
        for j in map(int, np.flatnonzero(recorded & ~row_ok)):
            d = sel[j]
            failed = [name for c, name in enumerate(names) if not result.clause_ok[c, j]]
            unsound.add(monitored[rows[j]])
            findings.add(
                "unsound-accept",
                file,
                f"decision {d.seq}: recorded as accepted, but the controller monitor rejects "
                f"its recorded inputs (failed: {', '.join(failed)}; k={d.setpoint.k if d.setpoint else None}, "
                f"a={d.setpoint.a if d.setpoint else None}, relative={d.relative})",
                d.seq,
            )
        for j in map(int, np.flatnonzero(~recorded & row_ok)):
            d = sel[j]
            r, s = d.relative, d.setpoint
            assert r is not None and s is not None
            if r.dxy > 0.0 or r.dv > 0.0:
                # Our filter may be tighter than the engine's: confirm with its evaluator.
                boxes = {
                    "x": (float(lo["x"][j]), float(hi["x"][j])),
                    "y": (float(lo["y"][j]), float(hi["y"][j])),
                    "v": (float(lo["v"][j]), float(hi["v"][j])),
                    "k": (s.k, s.k),
                    "a": (s.a, s.a),
                    "vl": (r.vl, r.vl),
                    "vh": (r.vh, r.vh),
                }
                if not check_ctrl_box(model, boxes).ok:
                    continue
            mismatches += 1
            findings.add(
                "verdict-mismatch",
                file,
                f"decision {d.seq}: recorded as rejected by the monitor, but its recorded "
                f"inputs pass it (recorded failed: {d.verdict.failed if d.verdict else ()})",
                d.seq,
            )
    report = ReverifyReport(
        checked=n,
        points=points,
        boxes=n - points,
        exact_rows=exact_rows,
        box_rows_rechecked=box_rows,
        unsound_accepts=len(unsound),
        unverifiable_accepts=len(unverifiable),
        rejected_but_admissible=mismatches,
        verify_s=time.perf_counter() - started,
    )
    return _Reverified(report, monitored, ok, unsound, clause_failures)


def _engine_config(run_meta: Mapping[str, str]) -> dict[str, Any]:
    """The engine section of the config the service records in META_RUN, if any."""
    import json

    try:
        config = json.loads(run_meta.get("config", ""))
    except ValueError:
        return {}
    engine = config.get("engine") if isinstance(config, dict) else None
    return engine if isinstance(engine, dict) else {}


def _relative_box(plan: Any, sample: _Sample, waypoint_id: str) -> RelativeBox | None:
    """The relative box the engine builds for a fallback without a monitored setpoint:
    the engine's own ``relative_box`` (frame transform plus its error bound)."""
    from roverguard.gateway.engine import relative_box

    try:
        return relative_box(plan, sample, waypoint_id)
    except KeyError:
        return None


def _decision_box(
    plan: Any, d: _Decision, waypoint_id: str, history: Sequence[tuple[int, float]]
) -> RelativeBox | None:
    """The box the engine checks a decision on: the state's relative box, aged for the
    motion since it was measured (gateway/engine.py ``aged_box``; ``history``: the
    (decided_mono_ns, |k|) of the decisions before this one)."""
    from roverguard.gateway.engine import aged_box, curvature_bound, state_age_ns
    from roverguard.schemas.model import ModelParams

    if d.state is None or d.state_received_mono_ns is None:
        return None
    base = _relative_box(plan, d.state, waypoint_id)
    if base is None:
        return None
    age_ns = state_age_ns(
        d.decided_mono_ns, d.decided_wall_ns, d.state_received_mono_ns, d.state.stamp_ns
    )
    kappa = curvature_bound(history, d.decided_mono_ns - age_ns, d.params.eps)
    p = d.params
    params = ModelParams(A=p.A, B=p.B, T=p.T, eps=p.eps)
    return aged_box(base, params, age_ns / 1e9, kappa)


def _check_setpoint_inputs(
    d: _Decision,
    waypoint: str,
    in_force: _PlanInForce,
    history: Sequence[tuple[int, float]],
    findings: _Findings,
    file: str,
) -> None:
    """A checked setpoint's monitor inputs are the engine's own for the recorded state:
    the waypoint it names is the current one or a successor in the plan in force, and the
    recorded relative box is the one the engine builds from the state, aged for the time
    since its measurement at the curvatures in force since (bit for bit: the same code on
    the same floats). Re-verifying the verdict on the recorded box alone would trust the
    gateway's frame transform and its age bound; this does not. Without the plan (see the
    "plan" findings) there is nothing to recompute against."""
    plan = in_force.plan
    if plan is None:
        return
    allowed = (d.current_waypoint, *_successors(plan, d.current_waypoint))
    if waypoint not in allowed:
        findings.add(
            "input-mismatch",
            file,
            f"decision {d.seq}: checked a setpoint for waypoint {waypoint!r}, which is "
            f"neither the current one {d.current_waypoint!r} nor a successor in plan "
            f"{plan.name!r}",
            d.seq,
        )
        return
    if d.state is None or d.relative is None:
        findings.add(
            "input-mismatch",
            file,
            f"decision {d.seq}: checked without a recorded state and relative box",
            d.seq,
        )
        return
    expected = _decision_box(plan, d, waypoint, history)
    if expected != d.relative:
        findings.add(
            "input-mismatch",
            file,
            f"decision {d.seq}: the monitor was run on the relative box {d.relative}, but "
            f"the recorded state, its age and waypoint {waypoint!r} give {expected}",
            d.seq,
        )


def _successors(plan: Any, waypoint_id: str) -> tuple[str, ...]:
    try:
        successors: tuple[str, ...] = plan.successors(waypoint_id)
    except KeyError:
        return ()
    return successors


def _check_commands(
    decisions: Sequence[_Decision],
    plans: Sequence[_PlanInForce],
    engine_config: Mapping[str, Any],
    findings: _Findings,
    file: str,
) -> tuple[CommandReport, set[int]]:
    """Every command is the accepted setpoint or the fallback of MODEL.md "Fallback".

    ``plans[i]``: the plan in force for ``decisions[i]``. A fallback decided without a
    monitored setpoint needs it (the engine builds the relative box from the state and
    the plan's waypoint); without it the command cannot be recomputed: an
    "unchecked-command" finding, which fails the audit (the command went out all the
    same: ``Gateway._emit`` sends every command before it is logged)."""
    from roverguard.gateway.engine import v_box, xy_boxes
    from roverguard.gateway.model import fallback_acceleration, steering_curvature
    from roverguard.gateway.monitor import check_annulus_box, check_ctrl_box
    from roverguard.schemas.model import ModelParams

    max_state_age = engine_config.get("max_state_age_s")
    max_skew = engine_config.get("max_clock_skew_s")
    last_k = 0.0
    accepted_checked = fallback_checked = unchecked = 0
    by_reason: dict[str, int] = {}
    unchecked_by_cause: dict[str, int] = {}
    bad: set[int] = set()
    accel_cache: dict[tuple[float, float, float], float] = {}

    def mismatch(i: int, d: _Decision, why: str) -> None:
        bad.add(i)
        findings.add("command-mismatch", file, f"decision {d.seq}: {why}", d.seq)

    history: list[tuple[int, float]] = []  # (decided_mono_ns, |k|) of the decisions so far
    for i, d in enumerate(decisions):
        if i > 0:
            previous = decisions[i - 1].command
            if previous is not None:
                history.append((decisions[i - 1].decided_mono_ns, abs(previous.k)))
        cmd = d.command
        if cmd is None:
            mismatch(i, d, "no command was recorded for this decision")
            continue
        if d.setpoint is not None and d.relative is not None:
            _check_setpoint_inputs(d, d.setpoint.waypoint, plans[i], history, findings, file)
        if d.outcome == "accepted":
            accepted_checked += 1
            s = d.setpoint
            if s is None or cmd.source != "accepted" or (cmd.k, cmd.a) != (s.k, s.a):
                mismatch(
                    i,
                    d,
                    f"accepted setpoint k={s.k if s else None}, a={s.a if s else None} but the "
                    f"command sent was {cmd.source} k={cmd.k}, a={cmd.a}",
                )
            if s is not None:
                last_k = s.k
                if d.relative is None:
                    findings.add(
                        "input-mismatch",
                        file,
                        f"decision {d.seq}: accepted without a recorded relative box",
                        d.seq,
                    )
            continue
        by_reason[cmd.reason] = by_reason.get(cmd.reason, 0) + 1
        p = d.params
        candidates: list[tuple[str, float, float]] = []
        if d.state is None:
            candidates.append(("brake-blind", 0.0, -p.B))
        else:
            stale: bool | None = None
            if (
                isinstance(max_state_age, int | float)
                and isinstance(max_skew, int | float)
                and d.state_received_mono_ns is not None
            ):
                # The engine's rule (Engine._state_fresh): received too long ago, or
                # measured (by its own stamp) longer ago than that plus the skew bound.
                stale = (
                    d.decided_mono_ns - d.state_received_mono_ns > max_state_age * 1e9
                    or d.decided_wall_ns - d.state.stamp_ns > (max_state_age + max_skew) * 1e9
                )
            if stale is not False:
                candidates.append(("brake-stale", last_k, -p.B))
            if stale is not True:
                relative = d.relative if d.relative is not None and d.setpoint is not None else None
                in_force = plans[i]
                cause, why = in_force.cause, in_force.why
                if relative is None and in_force.plan is not None:
                    relative = _decision_box(in_force.plan, d, d.current_waypoint, history)
                    cause = "unknown-waypoint"
                    why = (
                        f"waypoint {d.current_waypoint!r} is not in the plan in force "
                        f"({in_force.plan.name!r})"
                    )
                if relative is None:
                    if cmd.source == "fallback" and any(
                        (k, a) == (cmd.k, cmd.a) for _, k, a in candidates
                    ):
                        fallback_checked += 1  # brake-stale, which needs no plan
                        continue
                    unchecked += 1
                    unchecked_by_cause[cause] = unchecked_by_cause.get(cause, 0) + 1
                    findings.add(
                        "unchecked-command",
                        file,
                        f"decision {d.seq}: the {cmd.source} {cmd.reason} command "
                        f"(k={cmd.k!r}, a={cmd.a!r}) went out, but the fallback the model "
                        f"defines cannot be recomputed to check it: {why}",
                        d.seq,
                    )
                    continue
                v_high = relative.v + relative.dv
                cache_key = (v_high, p.B, p.T)
                a = accel_cache.get(cache_key)
                if a is None:
                    a = accel_cache[cache_key] = fallback_acceleration(v_high, p.B, p.T)
                k_star = steering_curvature(relative.x, relative.y)
                x_box, y_box = xy_boxes(relative)
                if relative.x > 0 and check_annulus_box(p.eps, x_box, y_box, k_star).ok:
                    candidates.append(("brake-steer", k_star, a))
                else:
                    candidates.append(("brake-hold", last_k, a))
                s = d.setpoint
                if cmd.reason == "projected" and s is not None and cmd.k == s.k:
                    model = ModelParams(A=p.A, B=p.B, T=p.T, eps=p.eps)
                    boxes = {
                        "x": x_box,
                        "y": y_box,
                        "v": v_box(relative),
                        "k": (cmd.k, cmd.k),
                        "a": (cmd.a, cmd.a),
                        "vl": (relative.vl, relative.vl),
                        "vh": (relative.vh, relative.vh),
                    }
                    if check_ctrl_box(model, boxes).ok:
                        candidates.append(("projected", cmd.k, cmd.a))
        fallback_checked += 1
        if cmd.source != "fallback" or not any((k, a) == (cmd.k, cmd.a) for _, k, a in candidates):
            expected = "; ".join(f"{name} k={k!r}, a={a!r}" for name, k, a in candidates)
            mismatch(
                i,
                d,
                f"rejected, and the command sent ({cmd.source} {cmd.reason} k={cmd.k!r}, "
                f"a={cmd.a!r}) is not the fallback the model defines ({expected})",
            )
    report = CommandReport(
        accepted_checked=accepted_checked,
        fallback_checked=fallback_checked,
        mismatches=len(bad),
        unchecked=unchecked,
        unchecked_by_cause=unchecked_by_cause,
        by_reason=by_reason,
    )
    return report, bad


def _timing(
    decisions: Sequence[_Decision], findings: _Findings, file: str
) -> tuple[TimingReport, float]:
    """Intervals between decisions against T, ages, watchdog, clocks; and the time spent
    under a fallback command (each counted until the next decision, at most T)."""
    if not decisions:
        return TimingReport(), 0.0
    mono = np.fromiter((d.decided_mono_ns for d in decisions), dtype=np.int64, count=len(decisions))
    wall = np.fromiter((d.decided_wall_ns for d in decisions), dtype=np.int64, count=len(decisions))
    t_ns = np.fromiter(
        (round(d.params.T * 1e9) for d in decisions), dtype=np.int64, count=len(decisions)
    )
    dm = np.diff(mono)
    dw = np.diff(wall)
    breaches = np.flatnonzero(dm > t_ns[1:])
    for j in map(int, breaches):
        d = decisions[j + 1]
        findings.add(
            "T-breach",
            file,
            f"decision {d.seq} came {dm[j] / 1e9:.4f} s after decision {decisions[j].seq}, "
            f"more than T = {d.params.T} s (the model assumes a decision at least every T)",
            d.seq,
        )
    for j in map(int, np.flatnonzero(dm < 0)):
        findings.add(
            "clock",
            file,
            f"monotonic clock went backwards before decision {decisions[j + 1].seq}",
            decisions[j + 1].seq,
        )
    for j in map(int, np.flatnonzero(dw < 0)):
        findings.add(
            "clock",
            file,
            f"wall clock went backwards by {-dw[j] / 1e9:.4f} s before decision {decisions[j + 1].seq}",
            decisions[j + 1].seq,
        )
    disagree = np.abs(dw - dm)
    bad = np.flatnonzero(disagree > CLOCK_DISAGREEMENT_S * 1e9)
    for j in map(int, bad):
        findings.add(
            "clock",
            file,
            f"wall and monotonic time disagree by {disagree[j] / 1e9:.4f} s between decisions "
            f"{decisions[j].seq} and {decisions[j + 1].seq}",
            decisions[j + 1].seq,
        )
    setpoint_ages = [
        d.decided_wall_ns - d.setpoint.stamp_ns for d in decisions if d.setpoint is not None
    ]
    state_ages = [
        d.decided_mono_ns - d.state_received_mono_ns
        for d in decisions
        if d.state_received_mono_ns is not None
    ]
    fallback = np.fromiter(
        (d.outcome != "accepted" for d in decisions), dtype=bool, count=len(decisions)
    )
    held = np.minimum(np.append(dm, t_ns[-1]), t_ns).clip(min=0)
    fallback_time = float(held[fallback].sum()) / 1e9
    report = TimingReport(
        T_s=decisions[-1].params.T,
        max_interval_s=float(dm.max()) / 1e9 if len(dm) else 0.0,
        T_breaches=len(breaches),
        max_setpoint_age_s=max(setpoint_ages) / 1e9 if setpoint_ages else None,
        max_state_age_s=max(state_ages) / 1e9 if state_ages else None,
        watchdog_fallbacks=sum(1 for d in decisions if d.kind == "watchdog"),
        mono_backwards=int(np.count_nonzero(dm < 0)),
        wall_backwards=int(np.count_nonzero(dw < 0)),
        clock_disagreements=len(bad),
        max_clock_disagreement_s=float(disagree.max()) / 1e9 if len(disagree) else 0.0,
    )
    return report, fallback_time


def _finish_stats(stats: Stats) -> Stats:
    """Shares from counts (so summed stats get their shares recomputed)."""

    def pct(part: float, whole: float) -> float:
        return min(100.0, 100.0 * part / whole) if whole else 0.0

    return msgspec.structs.replace(
        stats,
        accepted_pct=pct(stats.accepted, stats.decisions),
        ctrl_failures_pct=pct(stats.ctrl_failures, stats.decisions),
        plant_failures_pct=pct(stats.plant_failures, stats.plant_checks),
        fallback_time_pct=pct(stats.fallback_time_s, stats.duration_s),
        average_speed=stats.speed_sum / stats.speed_samples if stats.speed_samples else 0.0,
    )


def _add_stats(a: Stats, b: Stats) -> Stats:
    clauses = dict(a.clause_failures)
    for name, count in b.clause_failures.items():
        clauses[name] = clauses.get(name, 0) + count
    return _finish_stats(
        Stats(
            decisions=a.decisions + b.decisions,
            accepted=a.accepted + b.accepted,
            ctrl_failures=a.ctrl_failures + b.ctrl_failures,
            plant_checks=a.plant_checks + b.plant_checks,
            plant_failures=a.plant_failures + b.plant_failures,
            duration_s=a.duration_s + b.duration_s,
            fallback_time_s=a.fallback_time_s + b.fallback_time_s,
            speed_sum=a.speed_sum + b.speed_sum,
            speed_samples=a.speed_samples + b.speed_samples,
            waypoints_reached=a.waypoints_reached + b.waypoints_reached,
            clause_failures=clauses,
        )
    )


@dataclass(frozen=True)
class _PlanInForce:
    """The plan the engine used for the decisions logged from envelope seq ``from_seq``
    on (up to the next /plan record): ``plan`` when the log holds content that matches
    the /plan record's sha256 and parses, else None and ``why`` says what is missing."""

    from_seq: int
    record: PlanRecord | None
    plan: Any
    why: str = ""
    cause: str = ""  # short key of ``why`` for CommandReport.unchecked_by_cause


def _is_plan_name(name: str, records: Sequence[tuple[int, PlanRecord]]) -> bool:
    return name.rsplit(".", 1)[-1].lower() in ("toml", "json") or any(
        Path(r.source).name == name for _, r in records
    )


def _resolve_plans(decoded: _Decoded, findings: _Findings, first: str) -> list[_PlanInForce]:
    """The plans in force over the run, in log order, each checked against its /plan
    record: the attachment's sha256 must be the one recorded (attachments are outside
    the hash chain; the /plan record is inside it), and it must parse as the plan the
    record describes. Any plan-like attachment that fails this is a "plan" finding and
    is not used; a plan swapped in at run time whose content is not in the log is a
    "plan-unavailable" finding (its decisions' fallbacks cannot be recomputed)."""
    import hashlib

    from roverguard.gateway.plan import PlanError, plan_from_bytes

    records = sorted(decoded.plans, key=lambda p: p[0])
    recorded = {r.sha256: (seq, r) for seq, r in reversed(records)}  # first record per hash
    parsed: dict[str, Any] = {}  # sha256 -> Plan, for content matching a record
    failed: dict[str, str] = {}  # sha256 -> why its attachment is unusable
    altered: set[str] = set()  # attachment names whose content differs from the record
    for file, name, data in decoded.attachments:
        if not _is_plan_name(name, records):
            continue  # not a plan (the gateway attaches only its plan)
        digest = hashlib.sha256(data).hexdigest()
        if not records:
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} (sha256 {digest}) is not vouched for: the "
                "log has no /plan record to check it against; the audit does not use it",
            )
            continue
        if digest not in recorded:
            altered.add(name)
            named = [(seq, r) for seq, r in records if Path(r.source).name == name]
            seq, expected = (named or records)[0]
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} does not match the /plan record at seq "
                f"{seq} (plan {expected.name!r} from {expected.source}): its sha256 is "
                f"{digest}, the record says {expected.sha256}; the attachment was altered "
                "after the gateway used it, and the audit does not use it",
                seq,
            )
            continue
        if digest in parsed or digest in failed:
            continue
        seq, record = recorded[digest]
        suffix = name.rsplit(".", 1)[-1].lower()
        try:
            if suffix not in ("toml", "json"):
                raise PlanError(f"unknown file type {suffix!r} (not .toml or .json)")
            plan = plan_from_bytes(data, "toml" if suffix == "toml" else "json", name)
        except PlanError as exc:
            failed[digest] = f"its attachment {name!r} does not parse"
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} matches the /plan record at seq {seq} "
                f"(sha256 {digest}) but does not parse: {exc}",
                seq,
            )
            continue
        described = (plan.name, plan.start_id, len(plan.waypoints), plan.segment_count)
        expected_d = (record.name, record.start, record.waypoints, record.segments)
        if described != expected_d:
            failed[digest] = f"its attachment {name!r} is not the plan the record describes"
            findings.add(
                "plan",
                file,
                f"{file}: plan attachment {name!r} parses as (name, start, waypoints, "
                f"segments) = {described}, the /plan record at seq {seq} says {expected_d}",
                seq,
            )
            continue
        parsed[digest] = plan

    if not records:
        why = "the log has no /plan record: the plan in force is unknown"
        return [_PlanInForce(-1, None, None, why, "no-plan-record")]
    in_force = [
        _PlanInForce(-1, None, None, "it precedes the log's first /plan record", "no-plan-record")
    ]
    for i, (seq, record) in enumerate(records):
        what = f"the plan of the /plan record at seq {seq} ({record.name!r} from {record.source})"
        content = parsed.get(record.sha256)
        if content is None and record.content is not None:
            content = _plan_from_record(record, seq, findings, first)
            if content is None:
                why = f"{what}: its recorded content is not the plan the record describes"
                in_force.append(_PlanInForce(seq, record, None, why, "plan-unusable"))
                continue
        if content is not None:
            in_force.append(_PlanInForce(seq, record, content))
        elif record.sha256 in failed:
            in_force.append(
                _PlanInForce(seq, record, None, f"{what}: {failed[record.sha256]}", "plan-unusable")
            )
        elif Path(record.source).name in altered:
            in_force.append(
                _PlanInForce(
                    seq, record, None, f"{what}: its attachment was altered", "plan-altered"
                )
            )
        elif i == 0:
            # the gateway attaches the plan it starts with to every file
            why = f"{what}: it is not attached to the log"
            findings.add("plan", first, f"{why} (sha256 {record.sha256})", seq)
            in_force.append(_PlanInForce(seq, record, None, why, "plan-missing"))
        else:
            why = (
                f"{what}: swapped in at run time; the log holds only its sha256 "
                f"{record.sha256}, not its content"
            )
            in_force.append(_PlanInForce(seq, record, None, why, "plan-swapped"))
    return in_force


def _plan_from_record(record: PlanRecord, seq: int, findings: _Findings, first: str) -> Any:
    """The plan a /plan record carries (one swapped in at run time), if its content is
    the plan the record describes (sha256, name, counts); else a "plan" finding, None."""
    import hashlib

    from roverguard.gateway.plan import PlanError, plan_from_bytes

    assert record.content is not None
    data = record.content.encode("utf-8")
    digest = hashlib.sha256(data).hexdigest()
    where = f"the /plan record at seq {seq} ({record.name!r} from {record.source})"
    if digest != record.sha256:
        findings.add(
            "plan", first, f"{where}: its content has sha256 {digest}, it says {record.sha256}", seq
        )
        return None
    try:
        plan = plan_from_bytes(data, "json", record.source)
    except PlanError as exc:
        findings.add("plan", first, f"{where}: its content does not parse: {exc}", seq)
        return None
    described = (plan.name, plan.start_id, len(plan.waypoints), plan.segment_count)
    expected = (record.name, record.start, record.waypoints, record.segments)
    if described != expected:
        findings.add(
            "plan", first, f"{where}: its content parses as {described}, it says {expected}", seq
        )
        return None
    return plan


def _plans_of(in_force: Sequence[_PlanInForce], log_seqs: Sequence[int]) -> list[_PlanInForce]:
    """The plan in force for each decision (by envelope seq)."""
    import bisect

    starts = [p.from_seq for p in in_force]
    return [in_force[max(0, bisect.bisect_left(starts, seq) - 1)] for seq in log_seqs]


def _report_unavailable(
    in_force: Sequence[_PlanInForce],
    plans: Sequence[_PlanInForce],
    decisions: Sequence[_Decision],
    findings: _Findings,
    first: str,
) -> None:
    """One finding per swapped-in plan the audit cannot read, with its decisions."""
    for entry in in_force:
        if entry.cause != "plan-swapped":
            continue
        under = [d.seq for d, p in zip(decisions, plans, strict=True) if p is entry]
        span = f"decisions {under[0]} to {under[-1]}" if under else "no decisions"
        findings.add(
            "plan-unavailable",
            first,
            f"{entry.why}: {len(under)} decision(s) ran under it ({span}); their fallbacks "
            "that need the plan cannot be recomputed (unchecked-command)",
            entry.from_seq,
        )


def audit_run(
    files: Sequence[_FileMeta],
    key: bytes | None = None,
    *,
    strict: bool = False,
    plot: Path | None = None,
) -> RunReport:
    """Audit one run (its files in chain order); see the module docstring."""
    findings = _Findings()
    first = str(files[0].path)
    for meta in files:
        if meta.torn:
            findings.add(
                "torn",
                str(meta.path),
                f"{meta.path}: log file is torn (no summary; the writer was killed or crashed); "
                f"run `roverguard recover {meta.path}` and audit the recovered file",
            )
        elif meta.error:
            findings.add("unreadable", str(meta.path), f"{meta.path}: {meta.error}")
    started = time.perf_counter()
    decoded = _decode_files(files)
    decode_s = time.perf_counter() - started
    for file, message in decoded.errors:
        findings.add("unreadable", file, f"{file}: {message}")
    order = sorted(range(len(decoded.decisions)), key=lambda i: decoded.decisions[i].seq)
    decisions = [decoded.decisions[i] for i in order]
    log_seqs = [decoded.decision_log_seqs[i] for i in order]
    chain = _chain_report(files, key, findings)
    gaps = _gap_report(files, decoded, findings)
    reverified = _reverify(decisions, findings, first)
    reverify = msgspec.structs.replace(reverified.report, decode_s=decode_s)
    in_force = _resolve_plans(decoded, findings, first)
    plans = _plans_of(in_force, log_seqs)
    _report_unavailable(in_force, plans, decisions, findings, first)
    engine_config = _engine_config(files[0].run_meta)
    commands, bad_commands = _check_commands(decisions, plans, engine_config, findings, first)
    timing, fallback_time = _timing(decisions, findings, first)

    states = decoded.states
    used = [s for s in states if s.rejected is None]
    times = [d.decided_mono_ns for d in decisions] + [s.received_mono_ns for s in states]
    stats = _finish_stats(
        Stats(
            decisions=len(decisions),
            accepted=sum(1 for d in decisions if d.outcome == "accepted"),
            ctrl_failures=int(np.count_nonzero(~reverified.ok)),
            plant_checks=sum(1 for s in states if s.plant is not None),
            plant_failures=sum(1 for s in states if s.plant is not None and not s.plant.ok),
            duration_s=(max(times) - min(times)) / 1e9 if times else 0.0,
            fallback_time_s=fallback_time,
            speed_sum=float(sum(s.sample.v for s in used)),
            speed_samples=len(used),
            waypoints_reached=sum(1 for s in states if s.advanced_to is not None),
            clause_failures={k: v for k, v in reverified.clause_failures.items() if v},
        )
    )
    vehicle = (
        decisions[0].vehicle
        if decisions
        else str(_engine_config(files[0].run_meta).get("vehicle", "?"))
    )
    failing = set(FAILING_KINDS) | (set(STRICT_KINDS) if strict else set())
    ok = not any(kind in failing for kind in findings.totals)
    plot_name: str | None = None
    if plot is not None:
        from roverguard.gateway.audit_plot import plot_run

        plan = next((p.plan for p in in_force if p.plan is not None), None)
        data = _plot_data(files[0], vehicle, plan, decisions, states, reverified, bad_commands)
        try:
            plot_run(data, plot)
        except (OSError, RuntimeError) as exc:  # checked up front; this is a race or a full disk
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise AuditError(f"{plot}: cannot write the plot: {why}") from None
        plot_name = str(plot)
    files_report = []
    for meta in files:
        count, first_seq, last_seq = decoded.messages_per_file.get(str(meta.path), (0, None, None))
        files_report.append(
            FileReport(
                path=str(meta.path),
                run_id=meta.run_id,
                file_index=meta.file_index,
                torn=meta.torn,
                recover_command=f"roverguard recover {meta.path}" if meta.torn else None,
                messages=count,
                first_seq=first_seq,
                last_seq=last_seq,
            )
        )
    return RunReport(
        run_id=files[0].run_id,
        vehicle=vehicle,
        files=files_report,
        chain=chain,
        gaps=gaps,
        reverify=reverify,
        commands=commands,
        timing=timing,
        stats=stats,
        findings=findings.items,
        findings_total=findings.totals,
        plot=plot_name,
        ok=ok,
    )


def _plot_data(
    meta: _FileMeta,
    vehicle: str,
    plan: Any,
    decisions: Sequence[_Decision],
    states: Sequence[_State],
    reverified: _Reverified,
    bad_commands: set[int],
) -> PlotData:
    from roverguard.gateway.plan import segment_bands

    eps = decisions[0].params.eps if decisions else 1.0
    bands = segment_bands(plan, eps) if plan is not None else ()
    t0 = min([d.decided_mono_ns for d in decisions] + [s.received_mono_ns for s in states] or [0])
    used = [s for s in states if s.rejected is None]
    with_state = [(i, d) for i, d in enumerate(decisions) if d.state is not None]
    classes = [
        2
        if (i in reverified.unsound or i in bad_commands)
        else (0 if d.outcome == "accepted" else 1)
        for i, d in with_state
    ]
    failed_rows = [reverified.monitored[int(j)] for j in np.flatnonzero(~reverified.ok)]

    def arr(values: Sequence[float]) -> FloatArray:
        return np.asarray(values, dtype=np.float64)

    return PlotData(
        title=f"{vehicle} run {meta.run_id[:12]} ({meta.path.name})",
        bands=tuple(bands),
        state_t=arr([(s.received_mono_ns - t0) / 1e9 for s in used]),
        state_east=arr([s.sample.east for s in used]),
        state_north=arr([s.sample.north for s in used]),
        state_v=arr([s.sample.v for s in used]),
        state_vl=arr([s.relative.vl if s.relative else math.nan for s in used]),
        state_vh=arr([s.relative.vh if s.relative else math.nan for s in used]),
        plant_failed_t=arr(
            [
                (s.received_mono_ns - t0) / 1e9
                for s in states
                if s.plant is not None and not s.plant.ok
            ]
        ),
        decision_t=arr([(d.decided_mono_ns - t0) / 1e9 for _, d in with_state]),
        decision_east=arr([d.state.east for _, d in with_state if d.state is not None]),
        decision_north=arr([d.state.north for _, d in with_state if d.state is not None]),
        decision_class=np.asarray(classes, dtype=np.int8),
        ctrl_failed_t=arr([(decisions[i].decided_mono_ns - t0) / 1e9 for i in failed_rows]),
    )


# =========================================================================== fleets, CLI


def _audit_group(
    args: tuple[list[_FileMeta], bytes | None, bool, Path | None],
) -> RunReport:
    files, key, strict, plot = args
    return audit_run(files, key, strict=strict, plot=plot)


def _summary(vehicle: str, runs: Sequence[RunReport]) -> Summary:
    stats = Stats()
    totals: dict[str, int] = {}
    for run in runs:
        stats = _add_stats(stats, run.stats)
        for kind, count in run.findings_total.items():
            totals[kind] = totals.get(kind, 0) + count
    return Summary(
        vehicle=vehicle,
        runs=len(runs),
        stats=stats,
        findings_total=totals,
        ok=all(r.ok for r in runs),
    )


def check_plot_target(path: Path) -> None:
    """Raise :class:`AuditError` unless a picture can be written at ``path``: matplotlib
    is installed, the directory exists, the path is not a directory and can be opened for
    writing (checked by opening it; a file that did not exist is removed again)."""
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise AuditError(f"--plot {path}: needs matplotlib: pip install 'roverguard[plot]'")
    if path.is_dir():
        raise AuditError(f"--plot {path}: is a directory, not a file")
    if not path.parent.is_dir():
        raise AuditError(f"--plot {path}: directory {path.parent} does not exist")
    existed = path.exists()
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        raise AuditError(f"--plot {path}: cannot write: {exc.strerror or exc}") from None
    if not existed:
        path.unlink(missing_ok=True)


def audit(
    paths: Sequence[Path | str],
    *,
    key: bytes | None = None,
    strict: bool = False,
    plot: Path | None = None,
    workers: int = 2,
) -> AuditReport:
    """Audit files, directories or globs of logs; runs in parallel processes when
    there are several. With ``plot``, one picture per run (``out.png``, or
    ``out-<run>.png`` when there are several runs), every target checked writable before
    the audit runs (:func:`check_plot_target`)."""
    groups = group_runs(expand_paths(paths))
    jobs: list[tuple[list[_FileMeta], bytes | None, bool, Path | None]] = []
    for files in groups:
        target: Path | None = None
        if plot is not None:
            target = plot
            if len(groups) > 1:
                target = plot.with_name(f"{plot.stem}-{files[0].run_id[:12]}{plot.suffix}")
        if target is not None:
            check_plot_target(target)
        jobs.append((files, key, strict, target))
    if len(jobs) > 1 and workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            runs = list(pool.map(_audit_group, jobs))
    else:
        runs = [_audit_group(job) for job in jobs]
    by_vehicle: dict[str, list[RunReport]] = {}
    for run in runs:
        by_vehicle.setdefault(run.vehicle, []).append(run)
    vehicles = [_summary(vehicle, rs) for vehicle, rs in sorted(by_vehicle.items())]
    total = _summary("*", runs)
    return AuditReport(
        strict=strict, runs=runs, vehicles=vehicles, total=total, exit_code=0 if total.ok else 1
    )


def audit_command(
    paths: Sequence[Path | str], json_out: bool, strict: bool, plot: Path | None, key: bytes | None
) -> int:
    """``roverguard audit FILE_OR_DIR... [--json] [--strict] [--plot out.png]
    [--key-file K]``: print the report (rich, or JSON) and return the exit code:
    0 clean; 1 on an unsound accept, a command that is neither setpoint nor fallback, a
    fallback sent that cannot be recomputed (unchecked-command), a plan attachment that
    does not match its /plan record or does not parse, a broken or unverifiable chain, a
    gap, a missing or torn file (and with ``--strict`` any breach of T); 2 if the audit
    cannot start (no such file, a --plot path that cannot be written)."""
    import sys

    try:
        report = audit(paths, key=key, strict=strict, plot=plot)
    except AuditError as exc:
        print(f"roverguard audit: {exc}", file=sys.stderr)
        return 2
    if json_out:
        sys.stdout.write(msgspec.json.encode(report).decode() + "\n")
    else:
        print_report(report)
    return report.exit_code


_CLOSED_TEXT: dict[bool | None, str] = {
    True: ", closed",
    False: ", not closed (the gateway crashed or was killed, or the log was cut at either end)",
    None: "",
}


def print_report(report: AuditReport) -> None:
    """The human report (rich): one block per run, then per vehicle and the total."""
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False)
    for run in report.runs:
        mark = "[green]PASS[/]" if run.ok else "[bold red]FAIL[/]"
        console.rule(f"{mark} {run.vehicle} run {run.run_id} ({len(run.files)} file(s))")
        c, g, r, m, t = run.chain, run.gaps, run.reverify, run.commands, run.timing
        console.print(
            f"chain: {c.status}{' (keyed)' if c.keyed else ''}"
            + _CLOSED_TEXT[c.closed]
            + (
                f" - first break at seq {c.break_seq} in {c.break_file}: {c.reason}"
                if c.status == "broken"
                else ""
            )
            + (f" - {c.reason}" if c.status == "unverified" else "")
        )
        console.print(
            f"gaps: {g.missing} seqs missing in {len(g.holes)} hole(s), {g.gap_records} gap record(s)"
        )
        console.print(
            f"re-verified {r.checked} decisions ({r.boxes} boxes, {r.points} points; "
            f"{r.exact_rows} exact, {r.box_rows_rechecked} box re-checks): "
            f"[{'red' if r.unsound_accepts else 'green'}]{r.unsound_accepts} unsound accepts[/], "
            f"{r.rejected_but_admissible} rejected-but-admissible; decode {r.decode_s:.3f} s, "
            f"verify {r.verify_s:.3f} s"
        )
        console.print(
            f"commands: {m.accepted_checked} accepted, {m.fallback_checked} fallbacks checked, "
            f"[{'red' if m.mismatches else 'green'}]{m.mismatches} mismatches[/], "
            f"[{'red' if m.unchecked else 'green'}]{m.unchecked} unchecked[/]"
            + (
                " ("
                + ", ".join(f"{n} {cause}" for cause, n in sorted(m.unchecked_by_cause.items()))
                + ")"
                if m.unchecked_by_cause
                else ""
            )
        )
        console.print(
            f"timing: T = {t.T_s} s, max interval {t.max_interval_s:.4f} s, {t.T_breaches} breaches of T, "
            f"{t.watchdog_fallbacks} watchdog fallbacks, clocks: {t.mono_backwards} mono / "
            f"{t.wall_backwards} wall backwards, {t.clock_disagreements} disagreements"
        )
        for finding in run.findings:
            failing = finding.kind in FAILING_KINDS or (
                report.strict and finding.kind in STRICT_KINDS
            )
            style = "red" if failing else "yellow"
            console.print(f"  [{style}]{finding.kind}[/] {finding.message}")
        more = sum(run.findings_total.values()) - len(run.findings)
        if more > 0:
            console.print(f"  ... and {more} more findings ({run.findings_total})")
        if run.plot:
            console.print(f"plot: {run.plot}")
    table = Table(title="Table II: per vehicle and total")
    for column in (
        "vehicle",
        "runs",
        "decisions",
        "accepted %",
        "ctrl fail %",
        "plant fail %",
        "fallback time s",
        "avg speed m/s",
        "waypoints",
        "result",
    ):
        table.add_column(column)
    for summary in [*report.vehicles, report.total]:
        s = summary.stats
        table.add_row(
            "total" if summary.vehicle == "*" else summary.vehicle,
            str(summary.runs),
            str(s.decisions),
            f"{s.accepted_pct:.1f}",
            f"{s.ctrl_failures_pct:.2f}",
            f"{s.plant_failures_pct:.2f}",
            f"{s.fallback_time_s:.2f}",
            f"{s.average_speed:.2f}",
            str(s.waypoints_reached),
            "PASS" if summary.ok else "FAIL",
        )
    console.print(table)
    clauses = report.total.stats.clause_failures
    if clauses:
        console.print(
            "failures per clause: " + ", ".join(f"{k} {v}" for k, v in sorted(clauses.items()))
        )


def summary_lines(paths: Sequence[Path | str], key: bytes | None = None) -> list[str]:
    """A few lines of audit verdict for other commands (``roverguard demo``): per vehicle
    Table II figures and PASS/FAIL, then the total with its failing findings."""
    if not paths:
        return ["audit: no logs"]
    try:
        report = audit(paths, key=key)
    except AuditError as exc:
        return [f"audit: {exc}"]
    lines = []
    for summary in [*report.vehicles, report.total]:
        s = summary.stats
        name = "total" if summary.vehicle == "*" else summary.vehicle
        failing = {k: v for k, v in summary.findings_total.items() if k in FAILING_KINDS}
        lines.append(
            f"audit {name}: {'PASS' if summary.ok else 'FAIL'} - {s.decisions} decisions, "
            f"accepted {s.accepted_pct:.1f}%, ctrl fail {s.ctrl_failures_pct:.2f}%, plant fail "
            f"{s.plant_failures_pct:.2f}%, fallback {s.fallback_time_s:.1f} s, avg speed "
            f"{s.average_speed:.2f} m/s, {s.waypoints_reached} waypoints"
            + (f"; {failing}" if failing else "")
        )
    return lines
