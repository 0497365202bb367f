"""Tests written to kill mutants of expr.py, admissible.py and the engine's rules
(bench/mutation/README.md). Each states its expected value independently: a string
written by hand, an interval computed by hand, the rule as the module docstring states it.
"""

from __future__ import annotations

import pytest
from roverguard.gateway.admissible import Budget, BudgetExhausted, intersect, nearest_in
from roverguard.gateway.expr import (
    Clause,
    Monitor,
    Var,
    absolute,
    all_of,
    any_of,
    comparisons,
    maximum,
    monitor_comparisons,
    render,
    render_formula,
    sq,
    variables,
)

x, y = Var("x"), Var("y")


# -- gateway/expr.py: infix rendering ------------------------------------------------------
@pytest.mark.parametrize(
    ("term", "text"),
    [
        (-x, "-(x)"),
        (sq(x), "(x)^2"),
        (sq(x - y), "((x - y))^2"),
        (absolute(x - y), "|(x - y)|"),
        (maximum(absolute(x), y), "max(|x|, y)"),
        (x * 2 + y / 3, "((x * 2) + (y / 3))"),
        (-(sq(y)), "-((y)^2)"),
    ],
)
def test_render_writes_each_node_in_infix(term: object, text: str) -> None:
    assert render(term) == text  # type: ignore[arg-type]


def test_render_formula_joins_and_or() -> None:
    formula = any_of(all_of(x.le(1, "a"), y.lt(x, "b")), sq(x).ge(y, "c"))
    assert render_formula(formula) == "((x <= 1 and y < x) or y <= (x)^2)"


# -- gateway/admissible.py: intervals ------------------------------------------------------
@pytest.mark.parametrize(
    ("intervals", "a", "expected"),
    [
        ([(0.0, 1.0), (5.0, 6.0)], 4.5, (5.0, (5.0, 6.0))),  # the later interval is nearer
        ([(0.0, 1.0), (5.0, 6.0)], 1.5, (1.0, (0.0, 1.0))),
        ([(0.0, 1.0), (5.0, 6.0)], 5.5, (5.5, (5.0, 6.0))),  # inside: a itself
        ([(-3.0, -2.0), (-1.0, 0.0), (2.0, 3.0)], 1.25, (2.0, (2.0, 3.0))),
        ([], 1.0, None),
    ],
)
def test_nearest_in_is_the_nearest_value(
    intervals: list[tuple[float, float]], a: float, expected: object
) -> None:
    assert nearest_in(intervals, a) == expected


def test_nearest_in_of_a_non_finite_a_is_a_lower_end() -> None:
    assert nearest_in([(1.0, 2.0), (3.0, 4.0)], float("nan")) == (1.0, (1.0, 2.0))


@pytest.mark.parametrize(
    ("first", "second", "common"),
    [
        ([(0.0, 2.0), (4.0, 6.0)], [(1.0, 5.0)], ((1.0, 2.0), (4.0, 5.0))),
        ([(1.0, 5.0)], [(0.0, 2.0), (4.0, 6.0)], ((1.0, 2.0), (4.0, 5.0))),
        ([(0.0, 2.0)], [(2.0, 3.0)], ((2.0, 2.0),)),  # closed: a touching end is common
        ([(0.0, 1.0)], [(1.5, 3.0)], ()),
        ([(0.0, 1.0), (2.0, 3.0), (4.0, 5.0)], [(0.5, 4.5)], ((0.5, 1.0), (2.0, 3.0), (4.0, 4.5))),
    ],
)
def test_intersect_is_the_common_part(
    first: list[tuple[float, float]], second: list[tuple[float, float]], common: object
) -> None:
    assert intersect(first, second) == common


def test_comparisons_lists_every_comparison_left_to_right() -> None:
    first, second, third = x.le(1, "a"), y.lt(x, "b"), sq(x).ge(y, "c")
    formula = any_of(all_of(first, second), third)
    assert [c.name for c in comparisons(formula)] == ["a", "b", "c"]
    assert comparisons(formula)[0] is first
    monitor = Monitor(
        name="m",
        inputs=("x", "y"),
        clauses=(Clause("one", formula, ""), Clause("two", x.gt(y, "d"), "")),
    )
    assert [c.name for c in monitor_comparisons(monitor)] == ["a", "b", "c", "d"]


def test_variables_of_a_term() -> None:
    assert variables(maximum(absolute(x - 2), sq(y) / 3)) == {"x", "y"}
    assert variables(sq(x) * 4) == {"x"}


@pytest.mark.parametrize("evaluations", [0, 1, 3])
def test_a_budget_allows_exactly_its_evaluations(evaluations: int) -> None:
    budget = Budget(evaluations)
    for _ in range(evaluations):
        budget.spend()
    with pytest.raises(BudgetExhausted):
        budget.spend()
