"""Audit speed: decisions re-verified per second, decode and verify measured apart.

    python -m bench.audit [--rows N] [--steps S]

verify: the controller monitor recomputed on N engine-shaped rows (x, y, v boxes of the
frame-rounding width; k, a, vl, vh points) with ``check_ctrl_rows`` -- the vectorised
filter plus the exact / box evaluator for rows it leaves undecided (counted) -- next to
``check_batch`` (points) for comparison. decode: a log of S steps at 50 Hz written by the
real engine and writer, read back by the audit's decoder (MCAP + msgspec), then the
whole audit of that log (chain, re-verification, commands, timing) end to end.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from roverguard.gateway.audit import (
    _decode_files,
    audit,
    check_ctrl_rows,
    group_runs,
    relative_bounds,
)
from roverguard.gateway.monitor import CTRL, check_batch

from bench.cases import realistic_ctrl_cases

PARAMS = {"A": 3.5, "B": 1.5, "T": 0.1, "eps": 1.0}


def _median_time(fn: object, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--steps", type=int, default=15_000, help="50 Hz steps of the log")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    cols = realistic_ctrl_cases(args.rows)
    dxy = (np.abs(cols["x"]) + np.abs(cols["y"])) * 2.0**-48 + 2.2250738585072014e-308
    lo, hi = relative_bounds(cols["x"], cols["y"], cols["v"], dxy, np.zeros(args.rows))
    lo.update(k=cols["k"], a=cols["a"], vl=cols["vl"], vh=cols["vh"])
    result = check_ctrl_rows(PARAMS, lo, hi)
    t_box = _median_time(lambda: check_ctrl_rows(PARAMS, lo, hi), args.rounds)
    t_pts = _median_time(lambda: check_ctrl_rows(PARAMS, cols, cols), args.rounds)
    t_ref = _median_time(lambda: check_batch(CTRL, cols), max(1, args.rounds // 2))
    print(f"verify, {args.rows} rows, median of {args.rounds} rounds (2-core machine):")
    print(
        f"  boxes (engine records):  {args.rows / t_box:12,.0f} decisions/s  "
        f"(undecided -> exact {result.exact_rows}, -> box evaluator {result.box_rows}; "
        f"accepted {int(result.ok.sum())})"
    )
    print(f"  points:                  {args.rows / t_pts:12,.0f} decisions/s")
    print(f"  check_batch (points):    {args.rows / t_ref:12,.0f} decisions/s (reference)")

    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from test_audit import simulate  # the deterministic engine-driven log generator

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        paths = simulate(Path(tmp) / "log", steps=args.steps)
        made = time.perf_counter() - start
        size = sum(p.stat().st_size for p in paths)
        (files,) = group_runs(paths)
        start = time.perf_counter()
        decoded = _decode_files(files)
        t_decode = time.perf_counter() - start
        n_dec = len(decoded.decisions)
        n_msg = len(decoded.seqs)
        start = time.perf_counter()
        report = audit(paths)
        t_all = time.perf_counter() - start
    run = report.runs[0]
    print(
        f"\nlog: {args.steps} steps at 50 Hz ({args.steps / 50:.0f} s), {n_dec} decisions, "
        f"{n_msg} messages, {size / 1e6:.1f} MB (generated in {made:.1f} s)"
    )
    print(
        f"  decode (MCAP + msgspec): {t_decode:.3f} s = {n_dec / t_decode:,.0f} decisions/s, "
        f"{n_msg / t_decode:,.0f} messages/s"
    )
    print(
        f"  whole audit: {t_all:.3f} s (decode {run.reverify.decode_s:.3f} s, re-verify "
        f"{run.reverify.verify_s:.3f} s incl. building columns); exit {report.exit_code}"
    )
    hour = 180_000 / n_dec
    print(f"  an hour at 50 Hz would take about {t_all * hour:.1f} s")


if __name__ == "__main__":
    main()
