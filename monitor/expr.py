"""Expression trees: the one representation of the model's formulas.

Every formula of docs/model.md is built once, in :mod:`roverguard.monitor.model`, out of the
nodes below. The evaluators in :mod:`roverguard.monitor.evaluate` (exact rationals,
outward-rounded intervals, numpy batches, and the unsound naive floats kept for the
benchmark) all compile these same trees, so no evaluator can drift from the model.

Terms are real-valued (``Var``, ``Const``, arithmetic, ``abs``, ``max``); formulas are
comparisons of terms (``Cmp``) combined with ``All`` (and) and ``Any`` (or). Every
comparison carries a stable name, so a verdict can say which inequality failed and how
far it was from its boundary.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal, Union

TermLike = Union["Term", int]


def _term(value: TermLike) -> Term:
    if isinstance(value, Term):
        return value
    return Const(Fraction(value))


def _operator(op: OpName, *, reflected: bool = False) -> Callable[[Term, TermLike], Term]:
    """The method that builds ``Op(op, (term, other))``, or ``(other, term)`` reflected."""

    def build(self: Term, other: TermLike) -> Term:
        return Op(op, (_term(other), self) if reflected else (self, _term(other)))

    return build


class Term:
    """A real-valued expression. Operators build new nodes; nothing is evaluated here."""

    __slots__ = ()

    # ``term OP other`` and ``other OP term`` (an int on the left), in that order.
    __add__ = _operator("+")
    __radd__ = _operator("+", reflected=True)
    __sub__ = _operator("-")
    __rsub__ = _operator("-", reflected=True)
    __mul__ = _operator("*")
    __rmul__ = _operator("*", reflected=True)
    __truediv__ = _operator("/")

    def __neg__(self) -> Term:
        return Op("neg", (self,))

    # Comparisons build formulas; the name is attached by ``named``.
    def le(self, other: TermLike, name: str) -> Cmp:
        return Cmp(name, "<=", self, _term(other))

    def lt(self, other: TermLike, name: str) -> Cmp:
        return Cmp(name, "<", self, _term(other))

    def ge(self, other: TermLike, name: str) -> Cmp:
        return Cmp(name, "<=", _term(other), self)

    def gt(self, other: TermLike, name: str) -> Cmp:
        return Cmp(name, "<", _term(other), self)


@dataclass(frozen=True, eq=False, slots=True)
class Var(Term):
    """An input of the monitor, named as in docs/model.md (``x``, ``v``, ``A`` ...)."""

    name: str


@dataclass(frozen=True, eq=False, slots=True)
class Const(Term):
    """An exact rational constant (only small integers occur in the model)."""

    value: Fraction


OpName = Literal["+", "-", "*", "/", "neg", "sq", "abs", "max"]


@dataclass(frozen=True, eq=False, slots=True)
class Op(Term):
    """An arithmetic node. ``sq`` is squaring (tighter intervals than ``x*x``)."""

    op: OpName
    args: tuple[Term, ...]


def sq(term: Term) -> Term:
    return Op("sq", (term,))


def absolute(term: Term) -> Term:
    return Op("abs", (term,))


def maximum(a: Term, b: Term) -> Term:
    return Op("max", (a, b))


CmpOp = Literal["<=", "<"]


@dataclass(frozen=True, eq=False, slots=True)
class Cmp:
    """``lhs <= rhs`` or ``lhs < rhs``; its margin is ``rhs - lhs`` (>0 means it holds)."""

    name: str
    op: CmpOp
    lhs: Term
    rhs: Term


@dataclass(frozen=True, eq=False, slots=True)
class And:
    """Conjunction."""

    parts: tuple[Formula, ...]


@dataclass(frozen=True, eq=False, slots=True)
class Or:
    """Disjunction."""

    parts: tuple[Formula, ...]


Formula = Cmp | And | Or


def all_of(*parts: Formula) -> And:
    return And(parts)


def any_of(*parts: Formula) -> Or:
    return Or(parts)


@dataclass(frozen=True, eq=False, slots=True)
class Clause:
    """A named top-level conjunct of a monitor: the unit a verdict reports as failed."""

    name: str
    formula: Formula
    doc: str


@dataclass(frozen=True, eq=False, slots=True)
class Monitor:
    """A monitor: the conjunction of its clauses, over the named inputs."""

    name: str
    inputs: tuple[str, ...]
    clauses: tuple[Clause, ...]


def comparisons(formula: Formula) -> list[Cmp]:
    """Every comparison of a formula, left to right."""
    if isinstance(formula, Cmp):
        return [formula]
    found: list[Cmp] = []
    for part in formula.parts:
        found.extend(comparisons(part))
    return found


def monitor_comparisons(monitor: Monitor) -> list[Cmp]:
    found: list[Cmp] = []
    for clause in monitor.clauses:
        found.extend(comparisons(clause.formula))
    return found


def variables(term: Term) -> set[str]:
    if isinstance(term, Var):
        return {term.name}
    if isinstance(term, Const):
        return set()
    assert isinstance(term, Op)
    found: set[str] = set()
    for arg in term.args:
        found |= variables(arg)
    return found


def render(term: Term) -> str:
    """The term in infix notation, for documentation and error messages."""
    if isinstance(term, Var):
        return term.name
    if isinstance(term, Const):
        return str(term.value)
    assert isinstance(term, Op)
    args = [render(a) for a in term.args]
    if term.op == "neg":
        return f"-({args[0]})"
    if term.op == "sq":
        return f"({args[0]})^2"
    if term.op == "abs":
        return f"|{args[0]}|"
    if term.op == "max":
        return f"max({args[0]}, {args[1]})"
    return f"({args[0]} {term.op} {args[1]})"


def render_formula(formula: Formula) -> str:
    if isinstance(formula, Cmp):
        return f"{render(formula.lhs)} {formula.op} {render(formula.rhs)}"
    joiner = " and " if isinstance(formula, And) else " or "
    return "(" + joiner.join(render_formula(p) for p in formula.parts) + ")"
