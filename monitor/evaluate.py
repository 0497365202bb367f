"""Evaluators of the model's expression trees (docs/model.md, "Arithmetic" and
"How roverguard evaluates it"): exact rationals, sound intervals with an exact
fallback, and naive floats. The numpy batch evaluator is in ``evaluate_numpy``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import TYPE_CHECKING, Any

from roverguard.monitor.arith import FALSE_I, INF, NINF, TRUE_I, UNKNOWN_I
from roverguard.monitor.expr import And, Cmp, Const, Formula, Monitor, Op, Term, Var, variables

if TYPE_CHECKING:
    pass


# -- exact ------------------------------------------------------------------------------

ExactEnv = dict[str, Fraction]
NodeKey = tuple[Any, ...]


def node_key(term: Term) -> NodeKey:
    """A structural key: equal subterms built separately share one evaluation."""
    if isinstance(term, Var):
        return ("var", term.name)
    if isinstance(term, Const):
        return ("const", term.value)
    assert isinstance(term, Op)
    return (term.op, *(node_key(arg) for arg in term.args))


def exact_term(term: Term, env: ExactEnv, memo: dict[NodeKey, Fraction] | None = None) -> Fraction:
    """The term's exact rational value for the exact inputs ``env``."""
    if memo is None:
        memo = {}
    key = node_key(term)
    found = memo.get(key)
    if found is not None:
        return found
    if isinstance(term, Var):
        value = env[term.name]
    elif isinstance(term, Const):
        value = term.value
    else:
        assert isinstance(term, Op)
        args = [exact_term(arg, env, memo) for arg in term.args]
        op = term.op
        if op == "+":
            value = args[0] + args[1]
        elif op == "-":
            value = args[0] - args[1]
        elif op == "*":
            value = args[0] * args[1]
        elif op == "/":
            value = args[0] / args[1]
        elif op == "neg":
            value = -args[0]
        elif op == "sq":
            value = args[0] * args[0]
        elif op == "abs":
            value = abs(args[0])
        elif op == "max":
            value = max(args[0], args[1])
        else:  # pragma: no cover - OpName is a closed Literal
            raise AssertionError(op)
    memo[key] = value
    return value


def exact_env(values: dict[str, float]) -> ExactEnv:
    """Floats to the rationals they denote, exactly; non-finite input is an error."""
    env: ExactEnv = {}
    for name, value in values.items():
        if not math.isfinite(value):
            raise ValueError(f"input {name} is not a finite number: {value!r}")
        env[name] = Fraction(value)
    return env


# -- code generation shared by the compiled evaluators ----------------------------------


@dataclass
class _Program:
    """Straight-line code for a monitor: one local (or lo/hi pair) per distinct subterm."""

    monitor: Monitor
    lines: list[str] = field(default_factory=list)
    names: dict[NodeKey, str] = field(default_factory=dict)
    comparisons: list[Cmp] = field(default_factory=list)
    counter: int = 0

    def fresh(self) -> str:
        self.counter += 1
        return f"n{self.counter}"


def _formula_code(formula: Formula, cmp_index: dict[int, int]) -> str:
    """Kleene logic on 0/1/2 truth values: and is min, or is max."""
    if isinstance(formula, Cmp):
        return f"s{cmp_index[id(formula)]}"
    inner = ", ".join(_formula_code(part, cmp_index) for part in formula.parts)
    return f"min({inner})" if isinstance(formula, And) else f"max({inner})"


def _collect(monitor: Monitor) -> tuple[list[Cmp], dict[int, int]]:
    cmps: list[Cmp] = []
    index: dict[int, int] = {}

    def walk(formula: Formula) -> None:
        if isinstance(formula, Cmp):
            index[id(formula)] = len(cmps)
            cmps.append(formula)
        else:
            for part in formula.parts:
                walk(part)

    for clause in monitor.clauses:
        walk(clause.formula)
    return cmps, index


def interval_tests(op: str, ll: str, lh: str, rl: str, rh: str) -> tuple[str, str]:
    """The tests that make a comparison of [ll, lh] with [rl, rh] certainly true and
    certainly false (op "<=" or "<"); neither holds: unknown."""
    if op == "<=":
        return f"{lh} <= {rl}", f"{ll} > {rh}"
    return f"{lh} < {rl}", f"{ll} >= {rh}"


def _compiled(source: str, kind: str, monitor: Monitor, namespace: dict[str, Any]) -> Any:
    """The function ``evaluate`` that ``source`` defines, compiled in ``namespace``."""
    exec(compile(source, f"<{kind} {monitor.name}>", "exec"), namespace)
    return namespace["evaluate"]


def _boolean_point_function(
    monitor: Monitor,
    cmps: Sequence[Cmp],
    index: dict[int, int],
    body: list[str],
    extra_return: str,
    kind: str,
    namespace: dict[str, Any],
) -> tuple[str, Any]:
    """The source and function ``evaluate(<input>_ ...)`` of a point evaluator whose
    comparisons ``s<i>`` are booleans: it returns the clause truths, the comparison
    results and ``extra_return`` (the float evaluator's margins)."""
    clause_codes = [
        _formula_code(clause.formula, index).replace("min(", "_all(").replace("max(", "_any(")
        for clause in monitor.clauses
    ]
    states = ", ".join(f"s{i}" for i in range(len(cmps)))
    body = [*body, f"return ({', '.join(clause_codes)},), ({states},),{extra_return}"]
    params = ", ".join(f"{name}_" for name in monitor.inputs)
    source = "\n".join([f"def evaluate({params}):"] + ["    " + line for line in body])
    namespace = {**namespace, "_all": lambda *p: all(p), "_any": lambda *p: any(p)}
    return source, _compiled(source, kind, monitor, namespace)


# -- interval code ----------------------------------------------------------------------

_MUL = """\
if {al} >= 0.0:
    if {bl} >= 0.0: {l} = {al} * {bl}; {h} = {ah} * {bh}
    elif {bh} <= 0.0: {l} = {ah} * {bl}; {h} = {al} * {bh}
    else: {l} = {ah} * {bl}; {h} = {ah} * {bh}
elif {ah} <= 0.0:
    if {bl} >= 0.0: {l} = {al} * {bh}; {h} = {ah} * {bl}
    elif {bh} <= 0.0: {l} = {ah} * {bh}; {h} = {al} * {bl}
    else: {l} = {al} * {bh}; {h} = {al} * {bl}
else:
    if {bl} >= 0.0: {l} = {al} * {bh}; {h} = {ah} * {bh}
    elif {bh} <= 0.0: {l} = {ah} * {bl}; {h} = {al} * {bl}
    else:
        {l} = {al} * {bh}; {h} = {al} * {bl}
        _p = {ah} * {bl}
        if _p < {l}: {l} = _p
        _p = {ah} * {bh}
        if _p > {h}: {h} = _p
if {l} != {l}: {l} = NINF
else: {l} = _dn({l}, NINF)
if {h} != {h}: {h} = INF
else: {h} = _nx({h}, INF)"""

_MUL_CONST_POS = """\
{l} = _dn({al} * {c}, NINF); {h} = _nx({ah} * {c}, INF)"""

_DIV = """\
if {bl} > 0.0:
    if {al} >= 0.0: {l} = {al} / {bh}; {h} = {ah} / {bl}
    elif {ah} <= 0.0: {l} = {al} / {bl}; {h} = {ah} / {bh}
    else: {l} = {al} / {bl}; {h} = {ah} / {bl}
    {l} = _dn({l}, NINF); {h} = _nx({h}, INF)
elif {bh} < 0.0:
    if {al} >= 0.0: {l} = {ah} / {bh}; {h} = {al} / {bl}
    elif {ah} <= 0.0: {l} = {ah} / {bl}; {h} = {al} / {bh}
    else: {l} = {ah} / {bh}; {h} = {al} / {bh}
    {l} = _dn({l}, NINF); {h} = _nx({h}, INF)
else:
    {l} = NINF; {h} = INF"""

_SQ = """\
if {al} >= 0.0: {l} = _dn({al} * {al}, NINF); {h} = _nx({ah} * {ah}, INF)
elif {ah} <= 0.0: {l} = _dn({ah} * {ah}, NINF); {h} = _nx({al} * {al}, INF)
else:
    {l} = 0.0; {h} = {al} * {al}
    _p = {ah} * {ah}
    if _p > {h}: {h} = _p
    {h} = _nx({h}, INF)
if {l} < 0.0: {l} = 0.0"""

_ABS = """\
if {al} >= 0.0: {l} = {al}; {h} = {ah}
elif {ah} <= 0.0: {l} = -{ah}; {h} = -{al}
else:
    {l} = 0.0; {h} = -{al}
    if {ah} > {h}: {h} = {ah}"""


def _interval_term(prog: _Program, term: Term) -> tuple[str, str]:
    key = node_key(term)
    found = prog.names.get(key)
    if found is not None:
        return f"{found}l", f"{found}h"
    if isinstance(term, Var):
        name = f"{term.name}_"
        prog.names[key] = name
        return f"{name}l", f"{name}h"
    name = prog.fresh()
    l, h = f"{name}l", f"{name}h"
    if isinstance(term, Const):
        value = float(term.value)
        if Fraction(value) != term.value:  # pragma: no cover - the model uses small integers
            raise AssertionError(f"constant {term.value} is not a float")
        prog.lines.append(f"{l} = {h} = {value!r}")
    else:
        assert isinstance(term, Op)
        args = [_interval_term(prog, arg) for arg in term.args]
        (al, ah) = args[0]
        (bl, bh) = args[1] if len(args) > 1 else ("", "")
        fmt = {"l": l, "h": h, "al": al, "ah": ah, "bl": bl, "bh": bh}
        op = term.op
        if op == "+":
            prog.lines.append(f"{l} = _dn({al} + {bl}, NINF); {h} = _nx({ah} + {bh}, INF)")
            # Adding an exact zero is exact: no step outward (a rover at rest under
            # a = 0 has w = v + 0 tau = v, certainly >= 0 on a speed box from 0).
            prog.lines.append(f"if {bl} == 0.0 and {bh} == 0.0: {l} = {al}; {h} = {ah}")
            prog.lines.append(f"elif {al} == 0.0 and {ah} == 0.0: {l} = {bl}; {h} = {bh}")
        elif op == "-":
            prog.lines.append(f"{l} = _dn({al} - {bh}, NINF); {h} = _nx({ah} - {bl}, INF)")
        elif op == "*":
            const = _positive_const(term.args[1]) or _positive_const(term.args[0])
            if const is not None:
                other = args[0] if _positive_const(term.args[1]) else args[1]
                prog.lines.append(
                    _MUL_CONST_POS.format(l=l, h=h, al=other[0], ah=other[1], c=repr(const))
                )
            else:
                prog.lines.append(_MUL.format(**fmt))
            # A factor that is exactly zero makes the real product exactly zero.
            prog.lines.append(
                f"if ({al} == 0.0 and {ah} == 0.0) or ({bl} == 0.0 and {bh} == 0.0):"
                f" {l} = 0.0; {h} = 0.0"
            )
        elif op == "/":
            const = _positive_const(term.args[1])
            if const is not None:
                prog.lines.append(
                    f"{l} = _dn({al} / {const!r}, NINF); {h} = _nx({ah} / {const!r}, INF)"
                )
            else:
                prog.lines.append(_DIV.format(**fmt))
        elif op == "neg":
            prog.lines.append(f"{l} = -{ah}; {h} = -{al}")
        elif op == "sq":
            prog.lines.append(_SQ.format(**fmt))
        elif op == "abs":
            prog.lines.append(_ABS.format(**fmt))
        elif op == "max":
            prog.lines.append(
                f"{l} = {al} if {al} > {bl} else {bl}; {h} = {ah} if {ah} > {bh} else {bh}"
            )
        else:  # pragma: no cover
            raise AssertionError(op)
    prog.names[key] = name
    return l, h


def _positive_const(term: Term) -> float | None:
    if isinstance(term, Const) and term.value > 0:
        return float(term.value)
    return None


ExactResolver = Callable[[int, tuple[float, ...]], int]


@dataclass(frozen=True)
class CompiledMonitor:
    """A monitor compiled to an interval function.

    ``function(*bounds)`` takes ``lo, hi`` per input in ``monitor.inputs`` order and
    returns ``(clause_states, comparison_states)`` as 0/1/2 (FALSE/UNKNOWN/TRUE)
    tuples. ``source`` is the generated code, for review.
    """

    monitor: Monitor
    comparisons: tuple[Cmp, ...]
    function: Callable[..., tuple[tuple[int, ...], tuple[int, ...]]]
    source: str
    exact_calls: list[int]


def compile_interval(monitor: Monitor) -> CompiledMonitor:
    """Generate the sound evaluator of ``monitor`` (filter, then exact where unknown)."""
    prog = _Program(monitor)
    cmps, index = _collect(monitor)
    prog.comparisons = cmps
    # The inputs are passed on to the exact resolver only in the rare unknown case.
    bounds_tuple = "(" + "".join(f"{name}_l, {name}_h, " for name in monitor.inputs) + ")"
    for i, cmp in enumerate(cmps):
        true_test, false_test = interval_tests(
            cmp.op, *_interval_term(prog, cmp.lhs), *_interval_term(prog, cmp.rhs)
        )
        # NaN never passes either test, so it reaches the exact evaluator (points) or
        # stays unknown (boxes): it cannot produce a certain answer.
        prog.lines.append(
            f"s{i} = {TRUE_I} if {true_test} else ({FALSE_I} if {false_test} else "
            f"_resolve_at({i}, {bounds_tuple}))"
        )
    clause_codes = [_formula_code(clause.formula, index) for clause in monitor.clauses]
    states = ", ".join(f"s{i}" for i in range(len(cmps)))
    params = ", ".join(f"{name}_l, {name}_h" for name in monitor.inputs)
    body = "\n".join(prog.lines).split("\n")
    body.append(f"return ({', '.join(clause_codes)},), ({states},)")
    source = "\n".join([f"def evaluate({params}):"] + ["    " + line for line in body])
    exact_calls = [0]
    resolver = _make_resolver(monitor, cmps, exact_calls)
    namespace: dict[str, Any] = {
        "_dn": math.nextafter,
        "_nx": math.nextafter,
        "INF": INF,
        "NINF": NINF,
        "_resolve_at": resolver,
    }
    exec(compile(source, f"<interval {monitor.name}>", "exec"), namespace)
    return CompiledMonitor(monitor, tuple(cmps), namespace["evaluate"], source, exact_calls)


def _make_resolver(monitor: Monitor, cmps: Sequence[Cmp], counter: list[int]) -> ExactResolver:
    names = monitor.inputs
    # Each comparison is decided exactly when the inputs *it* reads are points, even if
    # other inputs of the monitor are boxes: its truth then holds on the whole box.
    uses = [
        tuple(j for j, name in enumerate(names) if name in variables(cmp.lhs) | variables(cmp.rhs))
        for cmp in cmps
    ]
    exact_program: list[CompiledExact] = []  # compiled on first use: rarely needed

    def resolve(index: int, bounds: tuple[float, ...]) -> int:
        for j in uses[index]:
            lo, hi = bounds[2 * j], bounds[2 * j + 1]
            if lo != hi or not math.isfinite(lo):
                return UNKNOWN_I  # a box the comparison depends on: unknown stays
        # Inputs the comparison does not read may be boxes: any point of them will do.
        values = [Fraction(_any_point(bounds[2 * j], bounds[2 * j + 1])) for j in range(len(names))]
        if not exact_program:
            exact_program.append(compile_exact(monitor))
        counter[0] += 1
        _clauses, truths = exact_program[0].function(*values)
        return TRUE_I if truths[index] else FALSE_I

    return resolve


def _any_point(lo: float, hi: float) -> float:
    """A finite point of [lo, hi] (inputs the resolved comparison does not read)."""
    for value in (lo, hi, 0.0):
        if math.isfinite(value) and lo <= value <= hi:
            return value
    return 0.0


def _plain_op(op: str, args: list[str], *, divide: str, maximum: str) -> str:
    """The expression of one operation over named arguments in a number type's own
    arithmetic (the float and the exact generators; the interval one rounds outward
    itself): ``divide`` and ``maximum`` are format strings over the arguments."""
    if op in ("+", "-", "*"):
        return f"{args[0]} {op} {args[1]}"
    if op == "/":
        return divide.format(*args)
    if op == "neg":
        return f"-{args[0]}"
    if op == "sq":
        return f"{args[0]} * {args[0]}"
    if op == "abs":
        return f"abs({args[0]})"
    if op == "max":
        return maximum.format(*args)
    raise AssertionError(op)  # pragma: no cover


# -- naive floats -------------------------------------------------------------------------


def _float_term(prog: _Program, term: Term) -> str:
    key = node_key(term)
    found = prog.names.get(key)
    if found is not None:
        return found
    if isinstance(term, Var):
        prog.names[key] = term.name + "_"
        return term.name + "_"
    name = prog.fresh()
    if isinstance(term, Const):
        prog.lines.append(f"{name} = {float(term.value)!r}")
    else:
        assert isinstance(term, Op)
        args = [_float_term(prog, arg) for arg in term.args]
        # Round to nearest; x / 0 is NaN rather than an exception (margins only).
        expr = _plain_op(
            term.op,
            args,
            divide="({0} / {1} if {1} != 0.0 else math.nan)",
            maximum="{0} if {0} > {1} else {1}",
        )
        prog.lines.append(f"{name} = {expr}")
    prog.names[key] = name
    return name


@dataclass(frozen=True)
class CompiledFloat:
    """The monitor in round-to-nearest floats: ``function(*values)`` returns
    ``(clause_ok, comparison_ok, margins)``; margins are ``rhs - lhs`` per comparison."""

    monitor: Monitor
    comparisons: tuple[Cmp, ...]
    function: Callable[..., tuple[tuple[bool, ...], tuple[bool, ...], tuple[float, ...]]]
    source: str


def compile_float(monitor: Monitor) -> CompiledFloat:
    """Generate the naive float evaluator: UNSOUND, for margins and benchmarks only."""
    prog = _Program(monitor)
    cmps, index = _collect(monitor)
    body: list[str] = []
    margins: list[str] = []
    for i, cmp in enumerate(cmps):
        lhs = _float_term(prog, cmp.lhs)
        rhs = _float_term(prog, cmp.rhs)
        prog.lines.append(f"s{i} = {lhs} {cmp.op} {rhs}")
        margins.append(f"{rhs} - {lhs}")
    body.extend(prog.lines)
    source, function = _boolean_point_function(
        monitor, cmps, index, body, f" ({', '.join(margins)},)", "float", {"math": math}
    )
    return CompiledFloat(monitor, tuple(cmps), function, source)


# -- numpy batches ----------------------------------------------------------------------


@dataclass(frozen=True)
class CompiledExact:
    """The monitor over rationals, as straight-line code: ``function(*fractions)``
    returns ``(clause_truths, comparison_truths)`` as bools. Same result as
    :func:`exact_formula` per clause, without walking the tree per call."""

    monitor: Monitor
    comparisons: tuple[Cmp, ...]
    function: Callable[..., tuple[tuple[bool, ...], tuple[bool, ...]]]
    source: str

    def __call__(self, values: Sequence[float]) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
        """Evaluate at float inputs (monitor input order), each converted exactly."""
        return self.function(*(Fraction(value) for value in values))


def compile_exact(monitor: Monitor) -> CompiledExact:
    prog = _Program(monitor)
    cmps, index = _collect(monitor)

    def term(t: Term) -> str:
        key = node_key(t)
        found = prog.names.get(key)
        if found is not None:
            return found
        if isinstance(t, Var):
            prog.names[key] = f"{t.name}_"
            return f"{t.name}_"
        name = prog.fresh()
        if isinstance(t, Const):
            prog.lines.append(f"{name} = _F({t.value.numerator}, {t.value.denominator})")
        else:
            assert isinstance(t, Op)
            args = [term(arg) for arg in t.args]
            expr = _plain_op(t.op, args, divide="{0} / {1}", maximum="max({0}, {1})")
            prog.lines.append(f"{name} = {expr}")
        prog.names[key] = name
        return name

    for i, cmp in enumerate(cmps):
        lhs, rhs = term(cmp.lhs), term(cmp.rhs)
        prog.lines.append(f"s{i} = {lhs} {cmp.op} {rhs}")
    source, function = _boolean_point_function(
        monitor, cmps, index, list(prog.lines), "", "exact", {"_F": Fraction}
    )
    return CompiledExact(monitor, tuple(cmps), function, source)
