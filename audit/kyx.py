"""The audit's controller monitor, read from KeYmaera X's own ModelPlex output.

The audit must not share the audited code's mistakes, so its monitor is not
:mod:`roverguard.monitor.model`'s transcription of docs/model.md: it is the controller monitor
KeYmaera X derived from the verified model (``data/ctrl_monitor.kyx.txt``, a copy of
``/work/shared/modelplex/ctrl_monitor.kyx.txt``; docs/model.md "Controller monitor"), parsed
here by a parser of its own and rewritten into the gateway's frame and SI units as the
ModelPlex README says to read it:

* heading +y in the .kyx frame: its ``xgpost`` is our y, its ``ygpost`` our x;
* scaled units: distances and speeds in dm and dm/s (x10), time in ds (x10), k in
  1/(100 m) (x100), A and B in dm/s^2 (x10), eps in m (x1).

Each scaled variable is replaced by the product of its scale and our variable (``xgpost``
by ``10 * y``), so the evaluators round the scaling like every other product: nothing is
converted to scaled floats beforehand. ``vpost = v`` and ``tpost = 0`` are bookkeeping
(they hold by construction) and are dropped. The top-level conjuncts are grouped into the
clauses docs/model.md names (Ann, x>0, limits, Go.range, Go.brake, Go.upper, Go.lower, v>=0)
by the variables they mention, so findings say which condition failed.

Trees are plain tuples: ``("num", Fraction)``, ``("var", name)``, ``("+" | "-" | "*" |
"/", a, b)``, ``("neg", a)``, ``("abs", a)``, ``("cmp", "<" | "<=", lhs, rhs)`` (``>``
and ``>=`` are turned around), ``("and", ...)``, ``("or", ...)``. Syntax: ``|`` binds
weakest, then ``&``, then ``!``; ``&`` binds tighter than ``|`` (KeYmaera X).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from functools import cache
from pathlib import Path
from typing import Any

Node = tuple[Any, ...]

KYX_FILE = Path(__file__).parent / "data" / "ctrl_monitor.kyx.txt"
"""The controller monitor KeYmaera X derives (ModelPlex), as shipped with the package."""

_TOKEN = re.compile(
    r"\s*(?:(?P<num>\d+(?:\.\d+)?)|(?P<name>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<op><=|>=|!=|<|>|=|&|\||!|\+|-|\*|/|\^|\(|\)|,))"
)
_COMMENT = re.compile(r"/\*.*?\*/", re.DOTALL)
_COMPARISONS = ("<=", ">=", "!=", "<", ">", "=")

# .kyx symbol -> (scale, our symbol) (modelplex/README.md: axes swapped, scaled units).
_SCALED: dict[str, tuple[int, str]] = {
    "xgpost": (10, "y"),
    "ygpost": (10, "x"),
    "kpost": (100, "k"),
    "apost": (10, "a"),
    "vlpost": (10, "vl"),
    "vhpost": (10, "vh"),
    "v": (10, "v"),
    "A": (10, "A"),
    "B": (10, "B"),
    "T": (10, "T"),
    "eps": (1, "eps"),
}
_BOOKKEEPING = frozenset({"vpost", "tpost"})

INPUTS = ("x", "y", "v", "k", "a", "vl", "vh")
"""The row inputs of the monitor (the parameters A, B, T, eps are constants per run)."""
PARAMETERS = ("A", "B", "T", "eps")


class KyxError(ValueError):
    """The text is not a formula of the supported fragment, or not the expected monitor."""


def _tokens(text: str) -> list[tuple[str, str]]:
    tokens: list[tuple[str, str]] = []
    text = _COMMENT.sub(" ", text).rstrip()
    pos = 0
    while pos < len(text):
        match = _TOKEN.match(text, pos)
        if match is None or match.end() == pos:
            raise KyxError(f"unexpected character at {pos}: {text[pos : pos + 20]!r}")
        kind = match.lastgroup
        assert kind is not None
        tokens.append((kind, match.group(kind)))
        pos = match.end()
    return tokens


class _Parser:
    """Recursive descent: formula (|) > conjunction (&) > negation (!) > atom; terms
    + - > * / > unary minus > ^ > primary."""

    def __init__(self, tokens: list[tuple[str, str]]) -> None:
        self.tokens = tokens
        self.pos = 0

    def peek(self) -> str | None:
        return self.tokens[self.pos][1] if self.pos < len(self.tokens) else None

    def take(self, expected: str | None = None) -> tuple[str, str]:
        if self.pos >= len(self.tokens):
            raise KyxError(f"unexpected end of input, expected {expected or 'more'}")
        token = self.tokens[self.pos]
        if expected is not None and token[1] != expected:
            raise KyxError(f"expected {expected!r} at token {self.pos}, got {token[1]!r}")
        self.pos += 1
        return token

    def _joined(self, symbol: str, tag: str, operand: Callable[[], Node]) -> Node:
        """``operand (symbol operand)*``: the operand alone, else ``(tag, *operands)``."""
        parts = [operand()]
        while self.peek() == symbol:
            self.take(symbol)
            parts.append(operand())
        return parts[0] if len(parts) == 1 else (tag, *parts)

    def _left_associative(self, symbols: tuple[str, str], operand: Callable[[], Node]) -> Node:
        """``operand (op operand)*`` for ``op`` in ``symbols``, grouped from the left."""
        node = operand()
        while self.peek() in symbols:
            op = self.take()[1]
            node = (op, node, operand())
        return node

    def formula(self) -> Node:
        return self._joined("|", "or", self.conjunction)

    def conjunction(self) -> Node:
        return self._joined("&", "and", self.negation)

    def _prefixed(self, symbol: str, tag: str, otherwise: Callable[[], Node]) -> Node:
        """``symbol`` applied to what follows (``(tag, operand)``, nesting), else ``otherwise``."""
        if self.peek() == symbol:
            self.take(symbol)
            return (tag, self._prefixed(symbol, tag, otherwise))
        return otherwise()

    def negation(self) -> Node:
        return self._prefixed("!", "not", self.atom)

    def atom(self) -> Node:
        # A "(" may open a term (of a comparison) or a formula: try the comparison first.
        start = self.pos
        try:
            lhs = self.term()
            if self.peek() in _COMPARISONS:
                op = self.take()[1]
                return ("cmp", op, lhs, self.term())
        except KyxError:
            pass
        self.pos = start
        if self.peek() == "(":
            self.take("(")
            inner = self.formula()
            self.take(")")
            return inner
        raise KyxError(f"expected a comparison or '(' at token {self.pos}")

    def term(self) -> Node:
        return self._left_associative(("+", "-"), self.product)

    def product(self) -> Node:
        return self._left_associative(("*", "/"), self.unary)

    def unary(self) -> Node:
        return self._prefixed("-", "neg", self.power)

    def power(self) -> Node:
        base = self.primary()
        if self.peek() == "^":
            self.take("^")
            exponent = self.unary()
            if exponent != ("num", Fraction(2)):
                raise KyxError("only squares (^2) are supported")
            return ("*", base, base)
        return base

    def primary(self) -> Node:
        kind, text = self.take()
        if kind == "num":
            return ("num", Fraction(text))
        if kind == "name":
            if self.peek() == "(":
                self.take("(")
                if text == "abs":
                    inner = self.term()
                    self.take(")")
                    return ("abs", inner)
                self.take(")")  # a constant, written name()
                return ("var", text)
            return ("var", text)
        if text == "(":
            inner = self.term()
            self.take(")")
            return inner
        raise KyxError(f"unexpected token {text!r} at {self.pos - 1}")


def parse(text: str) -> Node:
    """The formula's tree (KeYmaera X symbols, comparisons as written)."""
    parser = _Parser(_tokens(text))
    tree = parser.formula()
    if parser.pos != len(parser.tokens):
        raise KyxError(f"trailing input at token {parser.pos}: {parser.peek()!r}")
    return tree


def variables(node: Node) -> frozenset[str]:
    """The symbols a tree mentions."""
    if node[0] == "var":
        return frozenset({node[1]})
    found: frozenset[str] = frozenset()
    for child in node[1:]:
        if isinstance(child, tuple):
            found |= variables(child)
    return found


def _ours(node: Node) -> Node:
    """The tree in our frame and units: scaled .kyx symbols replaced by scale * ours;
    ``>``/``>=`` turned around into ``<``/``<=``."""
    kind = node[0]
    if kind == "num":
        return node
    if kind == "var":
        if node[1] not in _SCALED:
            raise KyxError(f"unexpected symbol {node[1]!r} in the controller monitor")
        scale, name = _SCALED[node[1]]
        ours: Node = ("var", name)
        return ours if scale == 1 else ("*", ("num", Fraction(scale)), ours)
    if kind == "cmp":
        op, lhs, rhs = node[1], _ours(node[2]), _ours(node[3])
        if op in (">", ">="):
            return ("cmp", "<" if op == ">" else "<=", rhs, lhs)
        if op in ("<", "<="):
            return ("cmp", op, lhs, rhs)
        raise KyxError(f"comparison {op!r} outside the bookkeeping conjuncts")
    if kind in ("and", "or"):
        return (kind, *(_ours(part) for part in node[1:]))
    if kind in ("neg", "abs"):
        return (kind, _ours(node[1]))
    if kind in ("+", "-", "*", "/"):
        return (kind, _ours(node[1]), _ours(node[2]))
    raise KyxError(f"unsupported node {kind!r}")


def _conjuncts(node: Node) -> list[Node]:
    if node[0] == "and":
        return [part for child in node[1:] for part in _conjuncts(child)]
    return [node]


def _clause_of(conjunct: Node) -> str:
    """docs/model.md's name for a top-level conjunct of the monitor, from what it mentions."""
    names = variables(conjunct)
    rows = names - set(PARAMETERS)
    if conjunct[0] == "or":
        if "vhpost" in rows:
            return "Go.upper"
        if "vlpost" in rows:
            return "Go.lower"
    elif rows == {"ygpost"}:
        return "x>0"
    elif "kpost" in rows and rows <= {"kpost", "xgpost", "ygpost"}:
        return "Ann"
    elif rows and rows <= {"vlpost", "vhpost"}:
        return "limits"
    elif rows == {"apost"}:
        return "Go.range"
    elif rows == {"v", "apost"}:
        return "Go.brake"
    elif rows == {"v"}:
        return "v>=0"
    elif not rows:
        return "T>=0"
    raise KyxError(f"a conjunct of the controller monitor that names no clause: {conjunct}")


CLAUSE_ORDER = ("Ann", "x>0", "limits", "Go.range", "Go.brake", "Go.upper", "Go.lower", "v>=0")


@dataclass(frozen=True)
class KyxMonitor:
    """The controller monitor as named clauses over ``INPUTS`` and ``PARAMETERS``, each
    a conjunction of the .kyx conjuncts with that name (in our units, see the module
    docstring). ``sha256``: of the file it was read from, for the report."""

    clauses: tuple[tuple[str, Node], ...]
    sha256: str

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.clauses)

    def clause(self, name: str) -> Node:
        return next(formula for clause_name, formula in self.clauses if clause_name == name)


def monitor_from_text(text: str) -> KyxMonitor:
    """Parse a ModelPlex controller monitor and group it into docs/model.md's clauses."""
    grouped: dict[str, list[Node]] = {}
    for conjunct in _conjuncts(parse(text)):
        if variables(conjunct) & _BOOKKEEPING:
            continue  # vpost = v, tpost = 0: hold by construction
        grouped.setdefault(_clause_of(conjunct), []).append(_ours(conjunct))
    # T >= 0 holds for every configuration (T > 0 is validated): it is folded in Go.range
    # so that a parameter set violating it still fails a named clause.
    if "T>=0" in grouped:
        grouped.setdefault("Go.range", []).extend(grouped.pop("T>=0"))
    missing = set(CLAUSE_ORDER) - set(grouped)
    if missing:
        raise KyxError(f"the controller monitor has no conjunct for {sorted(missing)}")
    clauses = tuple(
        (name, parts[0] if len(parts) == 1 else ("and", *parts))
        for name in CLAUSE_ORDER
        for parts in [grouped[name]]
    )
    return KyxMonitor(clauses, hashlib.sha256(text.encode()).hexdigest())


@cache
def ctrl_monitor() -> KyxMonitor:
    """The packaged ModelPlex controller monitor (read once per process)."""
    return monitor_from_text(KYX_FILE.read_text())
