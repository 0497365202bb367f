"""An independent reader of KeYmaera X arithmetic formulas, evaluated exactly.

Only what ModelPlex monitors use: ``|`` (lowest), ``&``, ``!``, comparisons ``< <= = != >=
>``, terms with ``+ -`` (left associative), ``* /`` (left associative), unary minus,
``^`` (right associative, binds tighter than unary minus: ``-x^2`` is ``-(x^2)``),
parentheses, ``/* comments */``, ``abs(...)``, ``min(...)``, ``max(...)``, numbers, variables and constants
written ``name()``. Precedence is KeYmaera X's: ``&`` binds tighter than ``|``.

It is written on purpose unlike the audit's reader (``audit/kyx.py``, a recursive descent
with one method a precedence level), so that the two cannot share a slip: here one
precedence-climbing loop reads formulas and terms alike from a table of binding powers,
and a separate pass checks the sorts (a comparison joins two terms, a junctor two
formulas), which is where ``1 < (2 | 3)`` is refused.

The parse is a tree of tuples; :func:`compile_formula` turns it into a Python function of
the formula's symbols (constants named without ``()``) that evaluates it exactly when
given ``Fraction``/``int`` arguments (``and``/``or`` short-circuit, which changes no
truth value because every term is total except division by zero).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from fractions import Fraction
from typing import Any

Node = tuple[Any, ...]

_LEXEME = re.compile(
    r"(?P<num>\d+(?:\.\d+)?)|(?P<name>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<op><=|>=|!=|[<>=&|!+\-*/^(),])|(?P<space>\s+)|(?P<bad>.)",
    re.DOTALL,
)
_COMMENT = re.compile(r"/\*.*?\*/", re.DOTALL)

# Binding powers of the infix operators, (left, right), from the loosest level up. A right
# power above the left makes an operator left associative, one below it right associative.
_TERM, _FORMULA = "term", "formula"
_COMPARISONS = ("<", "<=", "=", "!=", ">=", ">")
_LEVELS = (("|",), ("&",), _COMPARISONS, ("+", "-"), ("*", "/"))
_INFIX = {op: (10 * rank, 10 * rank + 1) for rank, ops in enumerate(_LEVELS, 1) for op in ops}
_INFIX["^"] = (70, 60)  # the exponent is read like a negated operand: x^-1, x^2^3 = x^(2^3)
# Prefix operators: the node they make and the binding power of their operand (``!`` takes
# a comparison but not a conjunction, ``-`` a power but not a product).
_PREFIX: dict[str, tuple[str, int]] = {"!": ("not", 30), "-": ("neg", 60)}
_JUNCTOR = {"&": "and", "|": "or"}
_ARITY = {"abs": (1, 1), "min": (2, 99), "max": (2, 99)}


class KyxSyntaxError(ValueError):
    """The text is not a formula of the supported fragment."""


def tokenize(text: str) -> list[tuple[str, str]]:
    """(kind, text) pairs: kind is ``num``, ``name`` or ``op``."""
    tokens: list[tuple[str, str]] = []
    for found in _LEXEME.finditer(_COMMENT.sub(" ", text)):
        kind = found.lastgroup
        if kind == "bad":
            rest = found.string[found.start() : found.start() + 20]
            raise KyxSyntaxError(f"unexpected character at {found.start()}: {rest!r}")
        if kind != "space":
            assert kind is not None
            tokens.append((kind, found.group()))
    return tokens


class _Reader:
    """Precedence climbing over a token list; the tree carries no sorts yet."""

    def __init__(self, tokens: list[tuple[str, str]], infix: dict[str, tuple[int, int]]):
        self.tokens = tokens
        self.at = 0
        self.infix = infix

    def _next_text(self) -> str | None:
        return self.tokens[self.at][1] if self.at < len(self.tokens) else None

    def _advance(self, wanted: str | None = None) -> tuple[str, str]:
        if self.at == len(self.tokens):
            raise KyxSyntaxError(f"unexpected end of input, expected {wanted or 'more'}")
        kind, text = self.tokens[self.at]
        if wanted is not None and text != wanted:
            raise KyxSyntaxError(f"expected {wanted!r} at token {self.at}, got {text!r}")
        self.at += 1
        return kind, text

    def expression(self, min_power: int = 0) -> Node:
        left = self._leading()
        while (op := self._next_text()) in self.infix:
            left_power, right_power = self.infix[op]
            if left_power < min_power:
                break
            self._advance()
            right = self.expression(right_power)
            if op in _JUNCTOR:
                left = (_JUNCTOR[op], left, right)
            elif op in _COMPARISONS:
                left = ("cmp", op, left, right)
            else:
                left = (op, left, right)
        return left

    def _leading(self) -> Node:
        kind, text = self._advance()
        if text in _PREFIX:
            node_kind, power = _PREFIX[text]
            return (node_kind, self.expression(power))
        if text == "(":
            inside = self.expression()
            self._advance(")")
            return ("group", inside)
        if kind == "name":
            return self._named(text)
        if kind == "num":
            return ("num", Fraction(text))
        raise KyxSyntaxError(f"unexpected token {text!r} at {self.at - 1}")

    def _named(self, name: str) -> Node:
        if self._next_text() != "(":
            return ("var", name)
        self._advance("(")
        if name not in _ARITY:
            self._advance(")")
            return ("const", name)
        args = [self.expression()]
        while self._next_text() == ",":
            self._advance(",")
            args.append(self.expression())
        self._advance(")")
        fewest, most = _ARITY[name]
        if not fewest <= len(args) <= most:
            raise KyxSyntaxError(f"wrong arity for {name}: {len(args)} arguments")
        return ("call", name, *args)


def _checked(node: Node, want: str) -> Node:
    """The tree with groups dissolved, after checking that it has sort ``want``."""
    kind = node[0]
    if kind == "group":
        return _checked(node[1], want)
    if kind in ("num", "var", "const"):
        have, children, sort = _TERM, (), _TERM
    elif kind == "call":
        have, children, sort = _TERM, node[2:], _TERM
    elif kind == "cmp":
        have, children, sort = _FORMULA, node[2:], _TERM
    elif kind in ("and", "or", "not"):
        have, children, sort = _FORMULA, node[1:], _FORMULA
    else:  # arithmetic: + - * / ^ neg
        have, children, sort = _TERM, node[1:], _TERM
    if have != want:
        raise KyxSyntaxError(f"a {have} stands where a {want} belongs: {kind!r}")
    head = node[: len(node) - len(children)]
    return (*head, *(_checked(child, sort) for child in children))


def parse(text: str, *, or_binds_tighter: bool = False) -> Node:
    """The formula's syntax tree; the whole text must be one formula.

    ``or_binds_tighter`` swaps the precedence of ``&`` and ``|`` (wrong for KeYmaera X;
    exists so a test can show that the precedence matters)."""
    infix = dict(_INFIX)
    if or_binds_tighter:
        infix["&"], infix["|"] = _INFIX["|"], _INFIX["&"]
    reader = _Reader(tokenize(text), infix)
    tree = reader.expression()
    if reader.at != len(reader.tokens):
        raise KyxSyntaxError(f"trailing input at token {reader.at}: {reader._next_text()!r}")
    return _checked(tree, _FORMULA)


def _leaves(tree: Node) -> list[Node]:
    stack, found = [tree], []
    while stack:
        node = stack.pop()
        if node[0] in ("var", "const"):
            found.append(node)
        stack.extend(child for child in node[1:] if isinstance(child, tuple))
    return found


def symbols(tree: Node) -> tuple[set[str], set[str]]:
    """(variables, constants) occurring in the tree."""
    leaves = _leaves(tree)
    return (
        {name for kind, name in leaves if kind == "var"},
        {name for kind, name in leaves if kind == "const"},
    )


# How each node kind is written in Python: (before, between the children, after). Division
# wraps its left side in Fraction because int / int would be a float.
_PYTHON: dict[str, tuple[str, str, str]] = {
    "+": ("(", " + ", ")"),
    "-": ("(", " - ", ")"),
    "*": ("(", " * ", ")"),
    "/": ("(_F(", ") / ", ")"),
    "^": ("(", " ** ", ")"),
    "neg": ("(-", "", ")"),
    "and": ("(", " and ", ")"),
    "or": ("(", " or ", ")"),
    "not": ("(not ", "", ")"),
}
_PY_COMPARISON = {"=": "==", "!=": "!=", "<": "<", "<=": "<=", ">": ">", ">=": ">="}


def _python(node: Node, names: dict[str, str]) -> str:
    kind = node[0]
    if kind == "num":
        value: Fraction = node[1]
        return (
            str(value) if value.denominator == 1 else f"_F({value.numerator}, {value.denominator})"
        )
    if kind in ("var", "const"):
        return names[node[1]]
    if kind == "cmp":
        before, between, after, children = "(", f" {_PY_COMPARISON[node[1]]} ", ")", node[2:]
    elif kind == "call":
        before, between, after, children = f"{node[1]}(", ", ", ")", node[2:]
    else:
        (before, between, after), children = _PYTHON[kind], node[1:]
    return before + between.join(_python(child, names) for child in children) + after


def compile_formula(tree: Node) -> tuple[Callable[..., bool], tuple[str, ...]]:
    """A function of the tree's symbols (sorted; constants without ``()``) and that order."""
    variables, constants = symbols(tree)
    order = tuple(sorted(variables | constants))
    names = {symbol: f"s_{symbol}" for symbol in order}
    source = f"def formula({', '.join(names.values())}):\n    return {_python(tree, names)}\n"
    namespace: dict[str, Any] = {"_F": Fraction}
    exec(compile(source, "<kyx formula>", "exec"), namespace)
    function: Callable[..., bool] = namespace["formula"]
    return function, order
