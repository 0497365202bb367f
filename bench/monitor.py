"""Controller-monitor speed: naive floats, the sound evaluator, exact Fractions, numpy.

    python -m bench.monitor [--n N]

Prints checks per second and the median time per check for each evaluator, and the
share of checks that needed the exact fallback, on random and on realistic inputs.
Timings are taken interleaved in rounds (the machine stalls for 10-150 ms at a time),
and the medians are over rounds: only figures taken side by side compare.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

from roverguard.gateway.evaluate import compile_exact
from roverguard.gateway.model import CTRL_MONITOR
from roverguard.gateway.monitor import CTRL, check_batch, check_ctrl, exact_fallback_count
from roverguard.schemas.model import ModelParams, RelativeWaypoint

from bench.cases import Columns, random_ctrl_cases, realistic_ctrl_cases

ORDER = CTRL_MONITOR.inputs


def _rows(cols: Columns) -> list[tuple[float, ...]]:
    return [tuple(float(cols[name][i]) for name in ORDER) for i in range(len(cols["x"]))]


def _time_per_call(
    fn: Callable[[tuple[float, ...]], object], rows: list[tuple[float, ...]]
) -> float:
    start = time.perf_counter_ns()
    for row in rows:
        fn(row)
    return (time.perf_counter_ns() - start) / len(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=20000, help="checks per evaluator per round")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument(
        "--fallback-n", type=int, default=1_000_000, help="random checks for the fallback share"
    )
    args = parser.parse_args()

    naive = CTRL.naive.function
    exact = compile_exact(CTRL_MONITOR)

    def sound(row: tuple[float, ...]) -> object:
        x, y, v, k, a, vl, vh, A, B, T, eps = row
        return check_ctrl(
            ModelParams(A=A, B=B, T=T, eps=eps), v, RelativeWaypoint(x=x, y=y, vl=vl, vh=vh), k, a
        )

    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)

    def sound_prebuilt(row: tuple[float, ...]) -> object:
        x, y, v, k, a, vl, vh = row[:7]
        return check_ctrl(params, v, RelativeWaypoint(x=x, y=y, vl=vl, vh=vh), k, a)

    evaluators: dict[str, Callable[[tuple[float, ...]], object]] = {
        "naive float (unsound)": lambda row: naive(*row),
        "sound (interval+exact)": sound_prebuilt,
        "sound, structs built per check": sound,
        "exact Fractions": lambda row: exact(row),
    }
    for label, make in (("realistic", realistic_ctrl_cases), ("random", random_ctrl_cases)):
        rows = _rows(make(args.n))
        exact_rows = rows[: max(1, args.n // 10)]
        per_round: dict[str, list[float]] = {name: [] for name in evaluators}
        per_round["numpy batch (sound)"] = []
        cols = make(args.n)
        for _ in range(args.rounds):
            for name, fn in evaluators.items():
                sample = exact_rows if name.startswith("exact") else rows
                per_round[name].append(_time_per_call(fn, sample))
            start = time.perf_counter_ns()
            check_batch(CTRL, cols)
            per_round["numpy batch (sound)"].append((time.perf_counter_ns() - start) / args.n)
        print(f"\n{label} inputs ({args.n} checks x {args.rounds} rounds, interleaved)")
        print(f"{'evaluator':34} {'median ns/check':>16} {'checks/s':>12}")
        for name, times in per_round.items():
            med = statistics.median(times)
            print(f"{name:34} {med:16.0f} {1e9 / med:12.0f}")

    # The median of single checks, each timed on its own (includes ~50 ns of timer).
    for label, make in (("realistic", realistic_ctrl_cases), ("random", random_ctrl_cases)):
        singles: list[int] = []
        for row in _rows(make(args.n, seed=11)):
            start = time.perf_counter_ns()
            sound_prebuilt(row)
            singles.append(time.perf_counter_ns() - start)
        singles.sort()
        print(
            f"sound evaluator, {label} inputs, each check timed alone: median "
            f"{statistics.median(singles) / 1000:.2f} us, p90 {singles[len(singles) * 9 // 10] / 1000:.2f} us"
        )

    # Share of random checks that needed the exact fallback (sound scalar evaluator).
    cols = random_ctrl_cases(args.fallback_n, seed=7)
    before = exact_fallback_count()
    accepted = 0
    for row in _rows(cols):
        accepted += bool(sound_prebuilt(row).ok)  # type: ignore[attr-defined]
    fallbacks = exact_fallback_count() - before
    print(
        f"\nexact fallback: {fallbacks} comparisons in {args.fallback_n} random checks "
        f"({fallbacks / args.fallback_n:.2e} per check); accepted {accepted}"
    )
    batch = check_batch(CTRL, cols)
    print(
        f"numpy batch on the same checks: {batch.exact_rows} rows decided exactly; accepted {int(batch.ok.sum())}"
    )


if __name__ == "__main__":
    main()
