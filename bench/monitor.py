"""Controller-monitor speed: the box check the engine runs, beside the point check, and
the engine's whole ``on_setpoint``; then the evaluators on synthetic inputs.

    python -m bench.monitor [--rounds R] [--synthetic N] [--fallback-n N]

1. The engine's check on the engine's boxes. The boxes come from in-process sim runs
   (bench/simcases.py: four scenarios, the paper's rates and unaligned ones): each
   monitored decision's ``relative`` box -- aged or predicted along the decisions in
   force, as the engine checked it -- and, for a split box, its ``relative_parts``.
   Timed per call, interleaved case by case: ``ctrl_box_check`` (monitor/checks.py,
   the engine's check) on the box, and the point check ``check_ctrl`` at the box's
   centre (what the earlier figure timed). Split parts are timed as the engine runs
   them: every part of the box, one call each.
2. ``Engine.on_setpoint`` on those states: each run replayed into a fresh Engine (the
   same on_state / on_setpoint / on_tick calls at the same clock readings; the replay
   is checked to decide as the run did), every on_setpoint call timed, and the
   decision record's build (``outcome.record``, after the command is out) apart.
3. Synthetic inputs (the earlier figures): naive floats, the sound evaluator, exact
   Fractions and numpy on random and "realistic" point inputs (bench/cases.py), and the
   share of random checks that needed the exact fallback.

Per-call times include the timer (its own cost is printed). Tail percentiles only from
enough samples (p99: n >= 1000, p99.9: n >= 10000; else the max, with n). The machine
stalls for 10-150 ms at a time: medians are robust to it, maxima are not.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from collections.abc import Callable

from roverguard.gateway.engine import Clock, DecisionOutcome, Engine, v_box, xy_boxes
from roverguard.monitor.checks import (
    CTRL,
    check_batch,
    check_ctrl,
    ctrl_box_check,
    exact_fallback_count,
)
from roverguard.monitor.evaluate import compile_exact
from roverguard.monitor.model import CTRL_MONITOR
from roverguard.schemas.messages import Setpoint
from roverguard.schemas.model import ModelParams, RelativeWaypoint
from roverguard.schemas.records import RelativeBox

from bench import simcases, spread
from bench.cases import Columns, random_ctrl_cases, realistic_ctrl_cases

ORDER = CTRL_MONITOR.inputs
Box = tuple[float, float]


def engine_boxes(relative: RelativeBox, k: float, a: float) -> dict[str, Box]:
    """The monitor's input boxes as the engine builds them (Engine._ctrl_boxes): the
    position and speed boxes of the relative state, the decision and the limits exact.
    engine_checks shows that they are the engine's: its verdicts on them are the run's."""
    x_box, y_box = xy_boxes(relative)
    exact = {"k": k, "a": a, "vl": relative.vl, "vh": relative.vh}
    return {"x": x_box, "y": y_box, "v": v_box(relative)} | {
        name: (value, value) for name, value in exact.items()
    }


def timer_cost_ns(n: int = 20000) -> float:
    """The median cost of one perf_counter_ns pair around an empty call."""
    costs = []
    clock = time.perf_counter_ns

    def nothing() -> None:
        pass

    for _ in range(n):
        t0 = clock()
        nothing()
        costs.append(clock() - t0)
    return statistics.median(costs)


def engine_checks(runs: list[simcases.SimRun], rounds: int) -> None:
    """Section 1: box check vs point check on the sim's decision boxes."""
    cases = []
    for record, a in simcases.checked_boxes(runs):
        rel = record.relative
        assert rel is not None and record.setpoint is not None
        k = record.setpoint.k
        params = record.params
        parts = [engine_boxes(p, k, a) for p in record.relative_parts]
        centre = RelativeWaypoint(x=rel.x, y=rel.y, vl=rel.vl, vh=rel.vh)
        cases.append((params, engine_boxes(rel, k, a), parts, rel.v, centre, k, a, record))
    # The engine's check must give the run's verdicts (else the boxes are not its own).
    agree = 0
    for params, whole, parts, _v, _c, _k, _a, record in cases:
        ok = ctrl_box_check(params, whole).ok or (
            bool(parts) and all(ctrl_box_check(params, p).ok for p in parts)
        )
        agree += ok == (record.outcome == "accepted")
    rels = [c[7].relative for c in cases]
    n_split = sum(bool(c[2]) for c in cases)
    print(
        f"\n1. The engine's check on the engine's boxes: {len(cases)} monitored decisions "
        f"of {len(runs)} sim runs ({', '.join(r.label for r in runs)}); "
        f"{sum(c[7].outcome == 'accepted' for c in cases)} accepted; "
        f"{sum(r.rule == 'predicted' for r in rels)} predicted boxes, "
        f"{sum(r.rule == 'aged' for r in rels)} aged; {n_split} split "
        f"({sum(len(c[2]) for c in cases)} parts); box verdicts equal to the run's: "
        f"{agree} of {len(cases)}"
    )
    print(
        "   box half-widths: dxy "
        + spread([r.dxy for r in rels], 1e3, "mm", 2)
        + "; dv "
        + spread([r.dv for r in rels], 1e3, "mm/s", 2)
        + "; state age "
        + spread([r.age_s for r in rels], 1e3, "ms", 1)
    )
    point_ns: list[int] = []
    box_ns: list[int] = []
    part_ns: list[int] = []
    split_ns: list[int] = []  # whole box + every part: one split decision's checks
    clock = time.perf_counter_ns
    for _ in range(rounds):
        for params, whole, parts, v, centre, k, a, _record in cases:
            t0 = clock()
            check_ctrl(params, v, centre, k, a)
            t1 = clock()
            ctrl_box_check(params, whole)
            t2 = clock()
            point_ns.append(t1 - t0)
            box_ns.append(t2 - t1)
            if parts:
                total = t2 - t1
                for part in parts:
                    t3 = clock()
                    ctrl_box_check(params, part)
                    t4 = clock()
                    part_ns.append(t4 - t3)
                    total += t4 - t3
                split_ns.append(total)
    print(
        f"   per call in us, {rounds} rounds interleaved (timer alone: "
        f"{timer_cost_ns() / 1e3:.2f} us):"
    )
    print(f"     point check (check_ctrl at the centre): {spread(point_ns, 1e-3)}")
    print(f"     box check (ctrl_box_check, the engine's): {spread(box_ns, 1e-3)}")
    if part_ns:
        print(f"     one split part (ctrl_box_check):        {spread(part_ns, 1e-3)}")
        print(f"     a split decision (whole + its parts):  {spread(split_ns, 1e-3)}")
    print(
        f"   box / point, medians: x{statistics.median(box_ns) / statistics.median(point_ns):.2f}"
    )


def engine_calls(runs: list[simcases.SimRun], rounds: int) -> None:
    """Section 2: Engine.on_setpoint replayed on the sim's states."""
    by_kind: dict[str, list[int]] = defaultdict(list)
    record_ns: list[int] = []
    compared = identical = 0
    clock = time.perf_counter_ns

    def timed(engine: Engine, setpoint: Setpoint, now: Clock) -> DecisionOutcome:
        t0 = clock()
        outcome = engine.on_setpoint(setpoint, now)
        t1 = clock()
        record = outcome.record  # built after the command is out (runtime.py)
        t2 = clock()
        kind = (
            "accepted, split box"
            if record.relative_parts
            else (
                record.outcome
                if record.outcome == "accepted"
                else ("rejected by the monitor" if "monitor" in record.reasons else "screened")
            )
        )
        by_kind[kind].append(t1 - t0)
        by_kind["all"].append(t1 - t0)
        record_ns.append(t2 - t1)
        return outcome

    for _ in range(rounds):
        for run in runs:
            engine = Engine(run.engine_config(), run.plan())
            c, i = simcases.replay(run, engine, timed)
            compared += c
            identical += i
    print(
        f"\n2. Engine.on_setpoint on the sim's states ({rounds} replays of the runs; "
        f"decisions identical to the runs': {identical} of {compared}), per call in us:"
    )
    for kind in ("all", "accepted", "rejected by the monitor", "screened", "accepted, split box"):
        if by_kind.get(kind):
            print(f"     {kind:26} {spread(by_kind[kind], 1e-3)}")
    print(f"     {'+ the record (after send)':26} {spread(record_ns, 1e-3)}")


# -- 3. synthetic inputs (the earlier figures) -------------------------------------------
def _rows(cols: Columns) -> list[tuple[float, ...]]:
    return [tuple(float(cols[name][i]) for name in ORDER) for i in range(len(cols["x"]))]


def _time_per_call(
    fn: Callable[[tuple[float, ...]], object], rows: list[tuple[float, ...]]
) -> float:
    start = time.perf_counter_ns()
    for row in rows:
        fn(row)
    return (time.perf_counter_ns() - start) / len(rows)


def synthetic(n: int, rounds: int, fallback_n: int) -> None:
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
        "sound point (interval+exact)": sound_prebuilt,
        "sound point, structs per check": sound,
        "exact Fractions": lambda row: exact(row),
    }
    print("\n3. Synthetic point inputs (bench/cases.py; the earlier figures)")
    for label, make in (("realistic", realistic_ctrl_cases), ("random", random_ctrl_cases)):
        rows = _rows(make(n))
        exact_rows = rows[: max(1, n // 10)]
        per_round: dict[str, list[float]] = {name: [] for name in evaluators}
        per_round["numpy batch (sound)"] = []
        cols = make(n)
        for _ in range(rounds):
            for name, fn in evaluators.items():
                sample = exact_rows if name.startswith("exact") else rows
                per_round[name].append(_time_per_call(fn, sample))
            start = time.perf_counter_ns()
            check_batch(CTRL, cols)
            per_round["numpy batch (sound)"].append((time.perf_counter_ns() - start) / n)
        print(f"\n{label} inputs ({n} checks x {rounds} rounds, interleaved)")
        print(f"{'evaluator':34} {'median ns/check':>16} {'checks/s':>12}")
        for name, times in per_round.items():
            med = statistics.median(times)
            print(f"{name:34} {med:16.0f} {1e9 / med:12.0f}")

    if fallback_n <= 0:
        return
    # Share of random checks that needed the exact fallback (sound scalar evaluator).
    cols = random_ctrl_cases(fallback_n, seed=7)
    before = exact_fallback_count()
    accepted = 0
    for row in _rows(cols):
        accepted += bool(sound_prebuilt(row).ok)  # type: ignore[attr-defined]
    fallbacks = exact_fallback_count() - before
    print(
        f"\nexact fallback: {fallbacks} comparisons in {fallback_n} random checks "
        f"({fallbacks / fallback_n:.2e} per check); accepted {accepted}"
    )
    batch = check_batch(CTRL, cols)
    print(
        f"numpy batch on the same checks: {batch.exact_rows} rows decided exactly; "
        f"accepted {int(batch.ok.sum())}"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds over the sim cases")
    parser.add_argument(
        "--synthetic", type=int, default=20000, help="synthetic checks per evaluator (0: skip)"
    )
    parser.add_argument("--synthetic-rounds", type=int, default=7)
    parser.add_argument(
        "--fallback-n", type=int, default=1_000_000, help="random checks for the fallback share"
    )
    args = parser.parse_args(argv)
    runs = simcases.collect_all_timed()
    engine_checks(runs, args.rounds)
    engine_calls(runs, args.rounds)
    if args.synthetic > 0:
        synthetic(args.synthetic, args.synthetic_rounds, args.fallback_n)


if __name__ == "__main__":
    main()
