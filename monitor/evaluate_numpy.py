"""The interval evaluator over numpy arrays, for audits of whole logs; rows it
cannot decide are re-decided exactly one by one (docs/model.md "Arithmetic").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from roverguard.monitor.arith import FALSE_I, TRUE_I, UNKNOWN_I
from roverguard.monitor.expr import And, Cmp, Const, Formula, Monitor, Op, Term, Var

if TYPE_CHECKING:
    import numpy.typing as npt
from roverguard.monitor.evaluate import _collect, _Program, interval_tests, node_key


@dataclass(frozen=True)
class CompiledNumpy:
    """The interval evaluator over arrays. ``function(columns)`` takes a dict of float64
    arrays (lo == hi: points) per input and returns ``(clause_states, comparison_states)``
    as int8 arrays of shape (n_clauses, n) and (n_comparisons, n), before exact
    resolution; :func:`roverguard.monitor.checks.check_batch` resolves the unknowns."""

    monitor: Monitor
    comparisons: tuple[Cmp, ...]
    function: Callable[[dict[str, npt.NDArray[Any]]], tuple[Any, Any]]
    source: str


_OP_LINES: dict[str, str] = {
    # Each node's [lo, hi] from its arguments' (a, b), every bound rounded outward.
    "+": "{l} = dn({al} + {bl}); {h} = nx({ah} + {bh})",
    "-": "{l} = dn({al} - {bh}); {h} = nx({ah} - {bl})",
    "*": "{l}, {h} = mul({al}, {ah}, {bl}, {bh})",
    "/": "{l}, {h} = div({al}, {ah}, {bl}, {bh})",
    "neg": "{l} = -{ah}; {h} = -{al}",
    "sq": "{l}, {h} = square({al}, {ah})",
    "abs": "{l}, {h} = absolute({al}, {ah})",
    "max": "{l} = np.maximum({al}, {bl}); {h} = np.maximum({ah}, {bh})",
}


def compile_numpy(monitor: Monitor) -> CompiledNumpy:
    import numpy as np

    prog = _Program(monitor)
    cmps, _index = _collect(monitor)

    def term(t: Term) -> tuple[str, str]:
        key = node_key(t)
        found = prog.names.get(key)
        if found is not None:
            return f"{found}l", f"{found}h"
        if isinstance(t, Var):
            prog.lines.append(f"{t.name}_l = {t.name}_h = cols[{t.name!r}]")
            prog.names[key] = f"{t.name}_"
            return f"{t.name}_l", f"{t.name}_h"
        name = prog.fresh()
        l, h = f"{name}l", f"{name}h"
        if isinstance(t, Const):
            prog.lines.append(f"{l} = {h} = {float(t.value)!r}")
        else:
            assert isinstance(t, Op)
            args = [term(arg) for arg in t.args]
            (al, ah) = args[0]
            (bl, bh) = args[1] if len(args) > 1 else ("", "")
            template = _OP_LINES.get(t.op)
            if template is None:  # pragma: no cover
                raise AssertionError(t.op)
            prog.lines.append(template.format(l=l, h=h, al=al, ah=ah, bl=bl, bh=bh))
        prog.names[key] = name
        return l, h

    lines: list[str] = []
    for i, cmp in enumerate(cmps):
        true_test, false_test = interval_tests(cmp.op, *term(cmp.lhs), *term(cmp.rhs))
        prog.lines.append(
            f"s{i} = np.where({true_test}, {TRUE_I}, np.where({false_test}, {FALSE_I}, {UNKNOWN_I}))"
            ".astype(np.int8)"
        )
    lines.extend(prog.lines)
    lines.append(f"return np.stack([{', '.join(f's{i}' for i in range(len(cmps)))}])")
    source = "\n".join(
        ["def evaluate(cols):"] + ["    " + line for line in "\n".join(lines).split("\n")]
    )
    namespace: dict[str, Any] = {"np": np, **_numpy_ops()}
    exec(compile(source, f"<numpy {monitor.name}>", "exec"), namespace)
    raw = namespace["evaluate"]
    clause_parts = [_clause_reducer(clause.formula, _index) for clause in monitor.clauses]

    def evaluate(cols: dict[str, Any]) -> tuple[Any, Any]:
        states = raw(cols)
        clauses = np.stack([reduce(states) for reduce in clause_parts])
        return clauses, states

    return CompiledNumpy(monitor, tuple(cmps), evaluate, source)


def _clause_reducer(formula: Formula, index: dict[int, int]) -> Callable[[Any], Any]:
    import numpy as np

    if isinstance(formula, Cmp):
        i = index[id(formula)]
        return lambda states: states[i]
    parts = [_clause_reducer(part, index) for part in formula.parts]
    combine = np.minimum if isinstance(formula, And) else np.maximum

    def reduce(states: Any) -> Any:
        result = parts[0](states)
        for part in parts[1:]:
            result = combine(result, part(states))
        return result

    return reduce


def _numpy_ops() -> dict[str, Callable[..., Any]]:
    import numpy as np

    def dn(value: Any) -> Any:
        return np.nextafter(value, -np.inf)

    def nx(value: Any) -> Any:
        return np.nextafter(value, np.inf)

    def mul(al: Any, ah: Any, bl: Any, bh: Any) -> Any:
        with np.errstate(invalid="ignore", over="ignore"):
            p = np.stack(np.broadcast_arrays(al * bl, al * bh, ah * bl, ah * bh))
        nan = np.isnan(p)
        lo = np.where(nan, -np.inf, p).min(axis=0)
        hi = np.where(nan, np.inf, p).max(axis=0)
        return dn(lo), nx(hi)

    def div(al: Any, ah: Any, bl: Any, bh: Any) -> Any:
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            p = np.stack(np.broadcast_arrays(al / bl, al / bh, ah / bl, ah / bh))
        nan = np.isnan(p)
        lo = np.where(nan, -np.inf, p).min(axis=0)
        hi = np.where(nan, np.inf, p).max(axis=0)
        straddles = (np.asarray(bl) <= 0.0) & (np.asarray(bh) >= 0.0)
        return np.where(straddles, -np.inf, dn(lo)), np.where(straddles, np.inf, nx(hi))

    def square(al: Any, ah: Any) -> Any:
        with np.errstate(over="ignore"):
            l2, h2 = al * al, ah * ah
        lo = np.where(al >= 0.0, l2, np.where(ah <= 0.0, h2, 0.0))
        hi = np.maximum(l2, h2)
        return np.maximum(dn(lo), 0.0), nx(hi)

    def absolute(al: Any, ah: Any) -> Any:
        lo = np.where(al >= 0.0, al, np.where(ah <= 0.0, -ah, 0.0))
        hi = np.maximum(np.abs(al), np.abs(ah))
        return lo, hi

    return {"dn": dn, "nx": nx, "mul": mul, "div": div, "square": square, "absolute": absolute}


# -- exact, compiled ----------------------------------------------------------------------
