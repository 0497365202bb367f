"""A small recursive-descent parser for KeYmaera X arithmetic formulas, evaluated exactly.

Only what ModelPlex monitors use: ``|`` (lowest), ``&``, ``!``, comparisons ``< <= = != >=
>``, terms with ``+ -`` (left associative), ``* /`` (left associative), unary minus,
``^`` (right associative, binds tighter than unary minus: ``-x^2`` is ``-(x^2)``),
parentheses, ``/* comments */``, ``abs(...)``, ``min(...)``, ``max(...)``, numbers, variables and constants
written ``name()``. Precedence is KeYmaera X's: ``&`` binds tighter than ``|``.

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

_TOKEN = re.compile(
    r"\s*(?:(?P<num>\d+(?:\.\d+)?)|(?P<name>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<op><=|>=|!=|<|>|=|&|\||!|\+|-|\*|/|\^|\(|\)|,))"
)
_COMMENT = re.compile(r"/\*.*?\*/", re.DOTALL)
_COMPARISONS = ("<=", ">=", "!=", "<", ">", "=")
_FUNCTIONS = ("abs", "min", "max")
_JUNCTOR = {"&": "and", "|": "or"}


class KyxSyntaxError(ValueError):
    """The text is not a formula of the supported fragment."""


def tokenize(text: str) -> list[tuple[str, str]]:
    """(kind, text) pairs: kind is ``num``, ``name`` or ``op``."""
    tokens: list[tuple[str, str]] = []
    pos = 0
    text = _COMMENT.sub(" ", text).rstrip()
    while pos < len(text):
        match = _TOKEN.match(text, pos)
        if match is None or match.end() == pos:
            raise KyxSyntaxError(f"unexpected character at {pos}: {text[pos : pos + 20]!r}")
        kind = match.lastgroup
        assert kind is not None
        tokens.append((kind, match.group(kind)))
        pos = match.end()
    return tokens


class _Parser:
    def __init__(self, tokens: list[tuple[str, str]], *, or_binds_tighter: bool = False) -> None:
        self.tokens = tokens
        self.pos = 0
        # The wrong precedence, only to show that the agreement test would notice it.
        self.outer, self.inner = ("&", "|") if or_binds_tighter else ("|", "&")

    def peek(self) -> str | None:
        return self.tokens[self.pos][1] if self.pos < len(self.tokens) else None

    def take(self, expected: str | None = None) -> tuple[str, str]:
        if self.pos >= len(self.tokens):
            raise KyxSyntaxError(f"unexpected end of input, expected {expected or 'more'}")
        token = self.tokens[self.pos]
        if expected is not None and token[1] != expected:
            raise KyxSyntaxError(f"expected {expected!r} at token {self.pos}, got {token[1]!r}")
        self.pos += 1
        return token

    # formulas: or < and < not < atom
    def formula(self) -> Node:
        parts = [self.conjunction()]
        while self.peek() == self.outer:
            self.take(self.outer)
            parts.append(self.conjunction())
        return parts[0] if len(parts) == 1 else (_JUNCTOR[self.outer], *parts)

    def conjunction(self) -> Node:
        parts = [self.negation()]
        while self.peek() == self.inner:
            self.take(self.inner)
            parts.append(self.negation())
        return parts[0] if len(parts) == 1 else (_JUNCTOR[self.inner], *parts)

    def negation(self) -> Node:
        if self.peek() == "!":
            self.take("!")
            return ("not", self.negation())
        return self.atom()

    def atom(self) -> Node:
        # A "(" may open a term (of a comparison) or a formula: try the comparison first.
        start = self.pos
        try:
            lhs = self.term()
            op = self.peek()
            if op in _COMPARISONS:
                self.take()
                return ("cmp", op, lhs, self.term())
        except KyxSyntaxError:
            pass
        self.pos = start
        if self.peek() == "(":
            self.take("(")
            inner = self.formula()
            self.take(")")
            return inner
        raise KyxSyntaxError(f"expected a comparison or '(' at token {self.pos}")

    # terms: + - < * / < unary minus < ^ < primary
    def term(self) -> Node:
        node = self.product()
        while self.peek() in ("+", "-"):
            op = self.take()[1]
            node = (op, node, self.product())
        return node

    def product(self) -> Node:
        node = self.unary()
        while self.peek() in ("*", "/"):
            op = self.take()[1]
            node = (op, node, self.unary())
        return node

    def unary(self) -> Node:
        if self.peek() == "-":
            self.take("-")
            return ("neg", self.unary())
        return self.power()

    def power(self) -> Node:
        base = self.primary()
        if self.peek() == "^":
            self.take("^")
            return ("^", base, self.unary())
        return base

    def primary(self) -> Node:
        kind, text = self.take()
        if kind == "num":
            return ("num", Fraction(text))
        if kind == "name":
            if self.peek() == "(":
                self.take("(")
                if text in _FUNCTIONS:
                    args = [self.term()]
                    while self.peek() == ",":
                        self.take(",")
                        args.append(self.term())
                    self.take(")")
                    if (text == "abs") != (len(args) == 1):
                        raise KyxSyntaxError(f"wrong arity for {text}")
                    return ("call", text, *args)
                self.take(")")
                return ("const", text)
            return ("var", text)
        if text == "(":
            inner = self.term()
            self.take(")")
            return inner
        raise KyxSyntaxError(f"unexpected token {text!r} at {self.pos - 1}")


def parse(text: str, *, or_binds_tighter: bool = False) -> Node:
    """The formula's syntax tree; the whole text must be one formula.

    ``or_binds_tighter`` swaps the precedence of ``&`` and ``|`` (wrong for KeYmaera X;
    exists so a test can show that the precedence matters)."""
    parser = _Parser(tokenize(text), or_binds_tighter=or_binds_tighter)
    tree = parser.formula()
    if parser.pos != len(parser.tokens):
        raise KyxSyntaxError(f"trailing input at token {parser.pos}: {parser.peek()!r}")
    return tree


def symbols(tree: Node) -> tuple[set[str], set[str]]:
    """(variables, constants) occurring in the tree."""
    variables: set[str] = set()
    constants: set[str] = set()

    def walk(node: Node) -> None:
        if node[0] == "var":
            variables.add(node[1])
        elif node[0] == "const":
            constants.add(node[1])
        else:
            for child in node[1:]:
                if isinstance(child, tuple):
                    walk(child)

    walk(tree)
    return variables, constants


def _code(node: Node, names: dict[str, str]) -> str:
    kind = node[0]
    if kind == "num":
        value: Fraction = node[1]
        return (
            str(value.numerator)
            if value.denominator == 1
            else f"_F({value.numerator}, {value.denominator})"
        )
    if kind in ("var", "const"):
        return names[node[1]]
    if kind in ("+", "-", "*"):
        return f"({_code(node[1], names)} {kind} {_code(node[2], names)})"
    if kind == "/":  # int / int would be a float: divide as Fractions
        return f"(_F({_code(node[1], names)}) / {_code(node[2], names)})"
    if kind == "^":
        return f"({_code(node[1], names)} ** {_code(node[2], names)})"
    if kind == "neg":
        return f"(-{_code(node[1], names)})"
    if kind == "call":
        return f"{node[1]}({', '.join(_code(arg, names) for arg in node[2:])})"
    if kind == "cmp":
        op = {"=": "==", "<=": "<=", ">=": ">=", "<": "<", ">": ">", "!=": "!="}[node[1]]
        return f"({_code(node[2], names)} {op} {_code(node[3], names)})"
    if kind in ("and", "or"):
        return "(" + f" {kind} ".join(_code(part, names) for part in node[1:]) + ")"
    if kind == "not":
        return f"(not {_code(node[1], names)})"
    raise AssertionError(kind)


def compile_formula(tree: Node) -> tuple[Callable[..., bool], tuple[str, ...]]:
    """A function of the tree's symbols (sorted; constants without ``()``) and that order."""
    variables, constants = symbols(tree)
    order = tuple(sorted(variables | constants))
    names = {symbol: f"s_{symbol}" for symbol in order}
    params = ", ".join(names[symbol] for symbol in order)
    source = f"def formula({params}):\n    return {_code(tree, names)}\n"
    namespace: dict[str, Any] = {"_F": Fraction}
    exec(compile(source, "<kyx formula>", "exec"), namespace)
    return namespace["formula"], order
