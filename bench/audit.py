"""Audit speed on realistic records: re-verification alone, and the audit end to end.

    python -m bench.audit [--rows N] [--rounds R] [--synthetic-steps S]

Realistic records come from in-process sim runs (bench/simcases.py: the shipped plans
rect, turns and clover, four controllers, the paper's rates and unaligned ones):

1. verify: the controller monitor recomputed with ``check_ctrl_rows`` (the audit's
   vectorised filter plus the exact / box evaluator for rows it leaves undecided,
   counted) on the boxes the engine checked -- each monitored decision's ``relative``
   box (aged or predicted: centimetres to metres wide, not frame-rounding wide), or the
   parts of a split box -- with the decisions' own k, a, vl, vh; the rows repeated up
   to N for a throughput figure. Beside it, the earlier synthetic figure: realistic
   point inputs (bench/cases.py) with frame-rounding-wide boxes, and as points.
2. end to end: each sim run replayed through a Gateway with its decision log
   (bench/simcases.write_log: the MCAP the gateway writes, config and plan attached),
   then the audit's decoder (MCAP + msgspec) and the whole ``audit`` (chain, gaps,
   re-verification, commands, timing) on those files, per run and in total. The
   audit's verdict is printed with its findings' counts: a figure for a log it fails
   is a figure for work that ended in findings.
3. The earlier end-to-end figure: tests/test_audit.py's synthetic 50 Hz log of S steps
   (``--synthetic-steps 0`` to skip).

Times are medians of R rounds (the machine stalls for 10-150 ms at a time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from roverguard.audit.reading import _decode_files, group_runs
from roverguard.audit.reverify import check_ctrl_rows, relative_bounds
from roverguard.audit.run import audit
from roverguard.monitor.checks import CTRL, check_batch

from bench import simcases
from bench.cases import realistic_ctrl_cases

PARAMS = {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0}  # the paper's: the sim runs' too


def _median_time(fn: Callable[[], object], rounds: int) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def sim_rows(runs: list[simcases.SimRun]) -> dict[str, np.ndarray]:
    """One row per box the engine checked: x, y, v, dxy, dv and the decision's k, a,
    vl, vh; a split decision gives its parts."""
    cols: dict[str, list[float]] = {n: [] for n in ("x", "y", "v", "dxy", "dv", "k", "a")}
    cols.update(vl=[], vh=[], accepted=[])
    for record, a in simcases.checked_boxes(runs):
        assert record.relative is not None and record.setpoint is not None
        for box in record.relative_parts or (record.relative,):
            for name in ("x", "y", "v", "dxy", "dv", "vl", "vh"):
                cols[name].append(getattr(box, name))
            cols["k"].append(record.setpoint.k)
            cols["a"].append(a)
            cols["accepted"].append(record.outcome == "accepted")
    return {name: np.asarray(values) for name, values in cols.items()}


def verify_section(runs: list[simcases.SimRun], n: int, rounds: int) -> None:
    rows = sim_rows(runs)
    base = len(rows["x"])
    reps = max(1, -(-n // base))
    tiled = {name: np.tile(values, reps)[:n] for name, values in rows.items()}
    lo, hi = relative_bounds(tiled["x"], tiled["y"], tiled["v"], tiled["dxy"], tiled["dv"])
    lo.update(k=tiled["k"], a=tiled["a"], vl=tiled["vl"], vh=tiled["vh"])
    once = check_ctrl_rows(PARAMS, *_bounds(rows))
    agree = int(np.sum(once.ok == rows["accepted"].astype(bool)))
    result = check_ctrl_rows(PARAMS, lo, hi)
    t_sim = _median_time(lambda: check_ctrl_rows(PARAMS, lo, hi), rounds)
    print(
        f"1. verify (check_ctrl_rows), median of {rounds} rounds; rows = boxes the engine "
        f"checked in {len(runs)} sim runs ({base} distinct, repeated to {n}):"
    )
    print(
        f"  sim boxes (dxy median {np.median(rows['dxy']) * 1e3:.1f} mm, p90 "
        f"{np.percentile(rows['dxy'], 90) * 1e3:.1f} mm, max {rows['dxy'].max():.2f} m): "
        f"{n / t_sim:12,.0f} rows/s  (undecided -> exact {result.exact_rows}, -> box "
        f"evaluator {result.box_rows} of {n}; verdicts equal to the engine's on the "
        f"{base} distinct rows: {agree})"
    )
    # The earlier synthetic figure: frame-rounding-wide boxes, and points.
    cols = realistic_ctrl_cases(n)
    dxy = (np.abs(cols["x"]) + np.abs(cols["y"])) * 2.0**-48 + 2.2250738585072014e-308
    slo, shi = relative_bounds(cols["x"], cols["y"], cols["v"], dxy, np.zeros(n))
    slo.update(k=cols["k"], a=cols["a"], vl=cols["vl"], vh=cols["vh"])
    synthetic = check_ctrl_rows(PARAMS, slo, shi)
    t_box = _median_time(lambda: check_ctrl_rows(PARAMS, slo, shi), rounds)
    t_pts = _median_time(lambda: check_ctrl_rows(PARAMS, cols, cols), rounds)
    t_ref = _median_time(lambda: check_batch(CTRL, cols), max(1, rounds // 2))
    print(
        f"  synthetic, rounding-wide boxes (earlier figure): {n / t_box:12,.0f} rows/s  "
        f"(undecided -> exact {synthetic.exact_rows}, -> box evaluator {synthetic.box_rows})"
    )
    print(f"  synthetic points:                                {n / t_pts:12,.0f} rows/s")
    print(f"  check_batch (points, reference):                 {n / t_ref:12,.0f} rows/s")


def _bounds(rows: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    lo, hi = relative_bounds(rows["x"], rows["y"], rows["v"], rows["dxy"], rows["dv"])
    lo.update(k=rows["k"], a=rows["a"], vl=rows["vl"], vh=rows["vh"])
    return lo, hi


def end_to_end(runs: list[simcases.SimRun], rounds: int) -> None:
    print(
        f"\n2. end to end on the sim runs' decision logs (written through a Gateway), "
        f"median of {rounds} rounds:"
    )
    total_dec = 0
    total_decode = total_audit = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i, run in enumerate(runs):
            directory = Path(tmp) / f"run{i}"
            start = time.perf_counter()
            paths, accepted, accepted_run = simcases.write_log(run, directory)
            made = time.perf_counter() - start
            size = sum(p.stat().st_size for p in paths)
            (files,) = group_runs(paths)
            decoded = _decode_files(files)
            n_dec, n_msg = len(decoded.decisions), len(decoded.seqs)
            t_decode = _median_time(lambda files=files: _decode_files(files), rounds)
            report = audit(paths)
            t_audit = _median_time(lambda paths=paths: audit(paths), rounds)
            rep = report.runs[0]
            findings = ", ".join(f"{k} {v}" for k, v in sorted(rep.findings_total.items()))
            print(
                f"  {run.label}: {n_dec} decisions, {n_msg} messages, {size / 1e6:.1f} MB "
                f"(written in {made:.1f} s; replay accepted {accepted} = run {accepted_run}: "
                f"{accepted == accepted_run})"
            )
            print(
                f"    decode {t_decode:.3f} s = {n_dec / t_decode:,.0f} decisions/s, "
                f"{n_msg / t_decode:,.0f} messages/s; whole audit {t_audit:.3f} s = "
                f"{n_dec / t_audit:,.0f} decisions/s (its own split: decode "
                f"{rep.reverify.decode_s:.3f} s, re-verify {rep.reverify.verify_s:.3f} s)"
            )
            print(
                f"    audit verdict: exit {report.exit_code}; re-verified {rep.reverify.checked} "
                f"({rep.reverify.boxes} boxes, {rep.reverify.box_rows_rechecked} box "
                f"re-checks, {rep.reverify.exact_rows} exact); findings: {findings or 'none'}"
            )
            total_dec += n_dec
            total_decode += t_decode
            total_audit += t_audit
    print(
        f"  all runs: {total_dec} decisions, decode {total_dec / total_decode:,.0f} "
        f"decisions/s, whole audit {total_dec / total_audit:,.0f} decisions/s; an hour at "
        f"50 Hz (180,000 decisions) would take about {180_000 / total_dec * total_audit:.1f} s"
    )


def synthetic_end_to_end(steps: int, rounds: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from test_audit import simulate  # the deterministic engine-driven log generator

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        paths = simulate(Path(tmp) / "log", steps=steps)
        made = time.perf_counter() - start
        size = sum(p.stat().st_size for p in paths)
        (files,) = group_runs(paths)
        decoded = _decode_files(files)
        n_dec, n_msg = len(decoded.decisions), len(decoded.seqs)
        t_decode = _median_time(lambda: _decode_files(files), rounds)
        report = audit(paths)
        t_all = _median_time(lambda: audit(paths), rounds)
    run = report.runs[0]
    print(
        f"\n3. the earlier synthetic log (tests/test_audit.py simulate): {steps} steps at "
        f"50 Hz, {n_dec} decisions, {n_msg} messages, {size / 1e6:.1f} MB (generated in "
        f"{made:.1f} s)"
    )
    print(
        f"  decode {t_decode:.3f} s = {n_dec / t_decode:,.0f} decisions/s; whole audit "
        f"{t_all:.3f} s = {n_dec / t_all:,.0f} decisions/s (decode {run.reverify.decode_s:.3f}"
        f" s, re-verify {run.reverify.verify_s:.3f} s); exit {report.exit_code}"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--synthetic-steps", type=int, default=15_000, help="the earlier synthetic log (0: skip)"
    )
    args = parser.parse_args(argv)
    runs = simcases.collect_all_timed()
    print()
    verify_section(runs, args.rows, args.rounds)
    end_to_end(runs, args.rounds)
    if args.synthetic_steps > 0:
        synthetic_end_to_end(args.synthetic_steps, args.rounds)


if __name__ == "__main__":
    main()
