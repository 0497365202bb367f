"""Sound evaluation of the audit's monitor (audit_kyx) on many rows of boxes.

Two evaluators, neither shared with the engine (docs/model.md "Arithmetic"):

* a numpy interval filter, generated per parameter set (:func:`compile_rows`): every
  array operation rounds its result one ulp outward (``np.nextafter`` in place),
  constant subterms are folded to the tightest float interval around their exact
  rational value, products are sign-aware, points stay points. NaN (0 * inf, inf - inf
  from overflowing bounds) passes neither "certainly true" nor "certainly false": such
  rows are undecided. It decides almost every row.
* for the rows it leaves undecided, exact rational interval arithmetic
  (``fractions.Fraction``, no rounding at all) on the box, bisected along x, y and v up
  to a budget (:func:`decide_box`): a clause holds if it holds on every piece, fails if
  it certainly fails on some piece (a point of the box where it is false), and is
  otherwise *undecided*, which the audit reports as such, never as a pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np
import numpy.typing as npt
from roverguard.audit.kyx import INPUTS, KyxMonitor, Node

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

CHUNK_ROWS = 16_384
"""Rows per evaluation chunk: the temporaries of one chunk stay in the CPU cache."""
BOX_INPUTS = ("x", "y", "v")
"""Inputs given as boxes (the state); the others (k, a, vl, vh) are points."""
POINT_INPUTS = ("k", "a", "vl", "vh")


def _down(value: float) -> float:
    return math.nextafter(value, -math.inf)


def _up(value: float) -> float:
    return math.nextafter(value, math.inf)


def fraction_down(value: Fraction) -> float:
    """The largest float <= value."""
    f = float(value)
    return _down(f) if Fraction(f) > value else f


def fraction_up(value: Fraction) -> float:
    """The smallest float >= value."""
    f = float(value)
    return _up(f) if Fraction(f) < value else f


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
    return _Interval(fraction_down(value), fraction_up(value), None)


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
    dn, nx = _down, _up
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
    memo: dict[Node, _Val] = field(default_factory=dict)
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

    def _pair(self, name: str, nonneg: bool) -> _Arr:
        """The temporaries ``<name>l``, ``<name>h`` as bounds; a nonnegative quantity's
        lower bound is floored at 0 (rounding down must not make it negative)."""
        if nonneg:
            self.emit(f"maximum({name}l, 0.0, out={name}l)")
        return _Arr(f"{name}l", f"{name}h", nonneg)

    def rounded_point(self, expr: str, nonneg: bool = False, zero_exact: str = "") -> _Arr:
        """[dn(p), nx(p)] around one rounded-to-nearest result p. ``zero_exact``: a
        condition under which p is exact (a sum that rounds to 0 is exactly 0; a product
        with a zero factor is 0): then [p, p], so that 0 <= 10 vl decides at vl = 0."""
        name = self.fresh()
        self.emit(f"{name}h = {expr}")
        self.emit(f"{name}l = nextafter({name}h, NINF)")
        if zero_exact:
            self.emit(f"{name}z = {zero_exact.format(p=name + 'h')}")
            self.emit(f"{name}l = where({name}z, {name}h, {name}l)")
            self.emit(f"{name}h = where({name}z, {name}h, nextafter({name}h, INF))")
        else:
            self.up(f"{name}h")
        return self._pair(name, nonneg)

    def bounds(self, lo_expr: str, hi_expr: str, nonneg: bool = False) -> _Arr:
        """[dn(lo), nx(hi)] for freshly computed (temporary) bound expressions."""
        name = self.fresh()
        self.emit(f"{name}l = {lo_expr}")
        self.emit(f"{name}h = {hi_expr}")
        self.down(f"{name}l")
        self.up(f"{name}h")
        return self._pair(name, nonneg)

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
    def term(self, t: Node) -> _Val:
        found = self.memo.get(t)
        if found is not None:
            return found
        value = self._term(t)
        self.memo[t] = value
        return value

    def _term(self, t: Node) -> _Val:
        kind = t[0]
        if kind == "var":
            name = t[1]
            if name in self.constants:
                return _const_of(Fraction(self.constants[name]))
            if name in self.points:
                return _Arr(f"{name}_", f"{name}_")
            return _Arr(f"{name}_l", f"{name}_h")
        if kind == "num":
            value: Fraction = t[1]
            return _const_of(value)
        if kind == "*":
            return self._product(t)
        args = [self.term(arg) for arg in t[1:]]
        if all(isinstance(a, _Interval) for a in args):
            return _fold(kind, [a for a in args if isinstance(a, _Interval)])
        op = kind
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
            if t[1] == t[2]:
                return self._sq(args[0])  # a square, not a product of two boxes
            return self._mul(args[0], args[1])
        if op == "/":
            return self._div(args[0], args[1])
        raise AssertionError(op)  # pragma: no cover - the trees of audit_kyx only

    def _product(self, t: Node) -> _Val:
        """A product, re-associated exactly: its constant factors (numbers and the
        parameters) multiplied first, in exact rationals where they are exact, then the
        array factors (equal ones as squares), then one multiplication by the constant.
        The real value is the same; there are fewer roundings (tighter) and fewer array
        operations (faster): the .kyx monitor scales almost every term by 10 or 100."""
        if t[1] == t[2]:
            base = self.term(t[1])
            return _fold("*", [base, base]) if isinstance(base, _Interval) else self._sq(base)
        factors: list[Node] = []

        def flatten(node: Node) -> None:
            if node[0] == "*" and node[1] != node[2]:
                flatten(node[1])
                flatten(node[2])
            else:
                factors.append(node)

        flatten(t)
        constant = _const_of(Fraction(1))
        arrays: list[Node] = []
        for factor in factors:
            value = self.term(factor)
            if isinstance(value, _Interval):
                constant = _fold("*", [constant, value])
            else:
                arrays.append(factor)
        if not arrays:
            return constant
        values: list[_Val] = []
        remaining = list(arrays)
        while remaining:
            node = remaining.pop(0)
            if node in remaining:  # x * ... * x: a square, not a product of two boxes
                remaining.remove(node)
                values.append(self._sq(self.term(node)))
            else:
                values.append(self.term(node))
        result = values[0]
        for value in values[1:]:
            result = self._mul(result, value)
        if constant.exact == 1:
            return result
        return self._mul(constant, result)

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
            return self.rounded_point(
                f"{self._bnd(a)[0]} + {self._bnd(b)[0]}", nonneg, zero_exact="{p} == 0.0"
            )
        (al, ah), (bl, bh) = self._bnd(a), self._bnd(b)
        return self.bounds(f"{al} + {bl}", f"{ah} + {bh}", nonneg)

    def _sub(self, a: _Val, b: _Val) -> _Arr:
        if a.point and b.point:
            return self.rounded_point(
                f"{self._bnd(a)[0]} - {self._bnd(b)[0]}", zero_exact="{p} == 0.0"
            )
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
            return self.rounded_point(f"{a.lo} * {a.lo}", nonneg=True, zero_exact=f"{a.lo} == 0.0")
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

    def _by_constant(self, a: _Arr, op: str, constant: float) -> _Arr:
        """``a * constant`` or ``a / constant`` (``op``) for a nonzero constant: monotone
        in ``a``, increasing for a positive constant, so each bound is one rounded
        operation on one bound of ``a`` (a product or quotient of a zero is exactly 0)."""
        c = self.lit(constant)
        if a.point:
            return self.rounded_point(
                f"{a.lo} {op} {c}", a.nonneg and constant > 0, zero_exact=f"{a.lo} == 0.0"
            )
        if constant > 0:
            return self.bounds(f"{a.lo} {op} {c}", f"{a.hi} {op} {c}", a.nonneg)
        return self.bounds(f"{a.hi} {op} {c}", f"{a.lo} {op} {c}")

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
                return self._by_constant(b, "*", a.lo)
        if a.point and b.point:
            (al, _), (bl, _) = self._bnd(a), self._bnd(b)
            return self.rounded_point(
                f"{al} * {bl}",
                self._nonneg(a) and self._nonneg(b),
                zero_exact=f"({al} == 0.0) | ({bl} == 0.0)",
            )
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
                return self._by_constant(a, "/", b.lo)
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
    def comparison(self, cmp: Node) -> tuple[str, str]:
        """Names of (certainly true, certainly false) for one comparison."""
        op = cmp[1]
        lhs, rhs = self.term(cmp[2]), self.term(cmp[3])
        if isinstance(lhs, _Interval) and isinstance(rhs, _Interval):
            if op == "<=":
                t, f = lhs.hi <= rhs.lo, lhs.lo > rhs.hi
            else:
                t, f = lhs.hi < rhs.lo, lhs.lo >= rhs.hi
            return repr(bool(t)), repr(bool(f))
        (ll, lh), (rl, rh) = self._bnd(lhs), self._bnd(rhs)
        name = self.fresh()
        if op == "<=":
            self.emit(f"{name}t = {lh} <= {rl}")
            self.emit(f"{name}f = {ll} > {rh}")
        else:
            self.emit(f"{name}t = {lh} < {rl}")
            self.emit(f"{name}f = {ll} >= {rh}")
        return f"{name}t", f"{name}f"

    def formula(self, formula: Node) -> tuple[str, str]:
        """Kleene logic on (certainly true, certainly false) pairs."""
        if formula[0] == "cmp":
            return self.comparison(formula)
        parts = [self.formula(part) for part in formula[1:]]
        all_t, any_f = " & ".join(p[0] for p in parts), " | ".join(p[1] for p in parts)
        any_t, all_f = " | ".join(p[0] for p in parts), " & ".join(p[1] for p in parts)
        ts, fs = (any_t, all_f) if formula[0] == "or" else (all_t, any_f)
        name = self.fresh()
        self.emit(f"{name}t = {ts}")
        self.emit(f"{name}f = {fs}")
        return f"{name}t", f"{name}f"


@dataclass(frozen=True)
class CompiledRows:
    """A monitor compiled for arrays of boxes, with the parameters folded in.

    ``function(lo, hi)``: ``lo[name]`` (and ``hi[name]`` for ``BOX_INPUTS``) are float64
    arrays of one length; it returns ``(certainly_true, certainly_false)``, bool arrays
    of shape (n_clauses, n). ``source`` is the generated code of one chunk, for review.
    """

    clause_names: tuple[str, ...]
    constants: tuple[tuple[str, float], ...]
    function: Callable[
        [Mapping[str, FloatArray], Mapping[str, FloatArray]], tuple[BoolArray, BoolArray]
    ]
    source: str


def compile_rows(
    clauses: Sequence[tuple[str, Node]],
    constants: Mapping[str, float],
    points: Sequence[str] = POINT_INPUTS,
) -> CompiledRows:
    """Generate the vectorised interval filter of ``clauses`` (see the module docstring):
    ``constants`` fixes the parameters for every row; ``points`` names the inputs given
    as points (one array)."""
    for name, value in constants.items():
        if not math.isfinite(value):
            raise ValueError(f"constant input {name} is not finite: {value!r}")
    gen = _Gen(points=frozenset(points), constants=dict(constants))
    used: set[str] = set()
    for _, formula in clauses:
        used |= _names(formula)
    arrays = [name for name in INPUTS if name in used and name not in constants]
    for name in arrays:
        if name in gen.points:
            gen.emit(f"{name}_ = lo[{name!r}]")
        else:
            gen.emit(f"{name}_l = lo[{name!r}]")
            gen.emit(f"{name}_h = hi[{name!r}]")
    for i, (_, formula) in enumerate(clauses):
        t, f = gen.formula(formula)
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
    exec(compile(source, "<audit rows>", "exec"), namespace)
    chunk = namespace["chunk"]
    n_clauses = len(clauses)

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
            # Not a finite box: no certain answer.
            out_t[:, ~finite] = False
            out_f[:, ~finite] = False
        return out_t, out_f

    return CompiledRows(
        tuple(name for name, _ in clauses), tuple(sorted(constants.items())), evaluate, source
    )


def _names(node: Node) -> set[str]:
    if node[0] == "var":
        return {node[1]}
    found: set[str] = set()
    for child in node[1:]:
        if isinstance(child, tuple):
            found |= _names(child)
    return found


# =========================================================================== exact boxes

Range = tuple[Fraction, Fraction]


def _exact_term(node: Node, env: Mapping[str, Range], memo: dict[Node, Range]) -> Range:
    """The exact range of interval arithmetic over rationals (an enclosure of the term's
    values on the box; no rounding)."""
    found = memo.get(node)
    if found is not None:
        return found
    kind = node[0]
    result: Range
    if kind == "num":
        result = (node[1], node[1])
    elif kind == "var":
        result = env[node[1]]
    elif kind == "neg":
        lo, hi = _exact_term(node[1], env, memo)
        result = (-hi, -lo)
    elif kind == "abs":
        lo, hi = _exact_term(node[1], env, memo)
        result = (max(lo, -hi, Fraction(0)), max(-lo, hi))
    else:
        alo, ahi = _exact_term(node[1], env, memo)
        blo, bhi = _exact_term(node[2], env, memo)
        if kind == "+":
            result = (alo + blo, ahi + bhi)
        elif kind == "-":
            result = (alo - bhi, ahi - blo)
        elif kind == "*":
            if node[1] == node[2]:  # a square
                m = max(alo, -ahi, Fraction(0))
                result = (m * m, max(alo * alo, ahi * ahi))
            else:
                products = (alo * blo, alo * bhi, ahi * blo, ahi * bhi)
                result = (min(products), max(products))
        elif kind == "/":
            if blo <= 0 <= bhi:
                raise ZeroDivisionError("divisor range contains 0")
            quotients = (alo / blo, alo / bhi, ahi / blo, ahi / bhi)
            result = (min(quotients), max(quotients))
        else:
            raise AssertionError(kind)
    memo[node] = result
    return result


def _exact_truth(node: Node, env: Mapping[str, Range], memo: dict[Node, Range]) -> bool | None:
    """Kleene truth of a formula on the whole box: True, False, or None (unknown)."""
    kind = node[0]
    if kind == "cmp":
        try:
            llo, lhi = _exact_term(node[2], env, memo)
            rlo, rhi = _exact_term(node[3], env, memo)
        except ZeroDivisionError:
            return None
        if node[1] == "<=":
            return True if lhi <= rlo else (False if llo > rhi else None)
        return True if lhi < rlo else (False if llo >= rhi else None)
    truths = [_exact_truth(part, env, memo) for part in node[1:]]
    if kind == "and":
        return False if False in truths else (None if None in truths else True)
    if kind == "or":
        return True if True in truths else (None if None in truths else False)
    raise AssertionError(kind)


BISECTION_BUDGET = 256
"""Box pieces one undecided clause of one row may be evaluated on, exactly, before the
audit says it cannot decide it."""


def decide_box(
    formula: Node, env: Mapping[str, Range], budget: int = BISECTION_BUDGET
) -> bool | None:
    """Does ``formula`` hold on every point of the box ``env``? True, False (it certainly
    fails on a piece of the box, so at some point of it), or None: undecided within the
    budget. Exact rational interval arithmetic, bisecting the widest of x, y, v."""
    pending: list[dict[str, Range]] = [dict(env)]
    evaluated = 0
    while pending:
        if evaluated >= budget:
            return None
        box = pending.pop()
        evaluated += 1
        truth = _exact_truth(formula, box, {})
        if truth is False:
            return False
        if truth is True:
            continue
        widths = [(box[name][1] - box[name][0], name) for name in BOX_INPUTS if name in box]
        width, name = max(widths)
        if width == 0:
            return None  # a point and still unknown (a division by 0): cannot decide
        lo, hi = box[name]
        middle = (lo + hi) / 2
        pending.append({**box, name: (lo, middle)})
        pending.append({**box, name: (middle, hi)})
    return True


@dataclass(frozen=True)
class RowVerdicts:
    """Per clause and row: ``holds`` (on the whole box), ``fails`` (somewhere in it);
    neither: undecided. ``exact_rows``: rows the filter left to the exact evaluator,
    ``box_rows`` those of them that are boxes (not points)."""

    clause_names: tuple[str, ...]
    holds: BoolArray
    fails: BoolArray
    exact_rows: int
    box_rows: int = 0

    @property
    def ok(self) -> BoolArray:
        """The monitor holds on the row's whole box."""
        result: BoolArray = np.all(self.holds, axis=0)
        return result

    @property
    def undecided(self) -> BoolArray:
        """Some clause is neither shown to hold nor to fail, and none fails."""
        open_: BoolArray = np.any(~(self.holds | self.fails), axis=0) & ~np.any(self.fails, axis=0)
        return open_


_PROGRAMS: dict[tuple[str, tuple[tuple[str, float], ...]], CompiledRows] = {}


def check_rows(
    monitor: KyxMonitor,
    params: Mapping[str, float],
    lo: Mapping[str, FloatArray],
    hi: Mapping[str, FloatArray],
    clauses: Sequence[str] | None = None,
) -> RowVerdicts:
    """The monitor's ``clauses`` (all by default) on many rows of one parameter set:
    x, y, v boxes from ``lo``/``hi``, k, a, vl, vh points (``lo``). The filter first;
    each clause of a row it leaves undecided goes to :func:`decide_box`."""
    chosen = [(name, monitor.clause(name)) for name in (clauses or monitor.names)]
    key = (
        monitor.sha256 + "|" + ",".join(name for name, _ in chosen),
        tuple(sorted(params.items())),
    )
    program = _PROGRAMS.get(key)
    if program is None:
        program = _PROGRAMS[key] = compile_rows(chosen, params)
    holds, fails = program.function(lo, hi)
    undecided = ~(holds | fails)
    rows = np.flatnonzero(np.any(undecided, axis=0))
    exact_params = {name: (Fraction(value), Fraction(value)) for name, value in params.items()}
    box_rows = 0
    for row in map(int, rows):
        env: dict[str, Range] = dict(exact_params)
        usable = True
        for name in INPUTS:
            if name not in lo:
                continue
            low = float(lo[name][row])
            high = float(hi[name][row]) if name in BOX_INPUTS and name in hi else low
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                usable = False
                break
            env[name] = (Fraction(low), Fraction(high))
        box_rows += any(env[name][0] != env[name][1] for name in BOX_INPUTS if name in env)
        for c, (_, formula) in enumerate(chosen):
            if not undecided[c, row]:
                continue
            truth = decide_box(formula, env) if usable else None
            holds[c, row] = truth is True
            fails[c, row] = truth is False
    return RowVerdicts(tuple(name for name, _ in chosen), holds, fails, len(rows), box_rows)
