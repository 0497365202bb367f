"""Benchmark the decision log: caller cost of write() and sustained records per second.

Run: ``cd /work/main && /work/venv/bin/python -m bench.log_writer [--seconds S]``

1. Caller cost: write() timed with perf_counter_ns at a paced 1 kHz (the gateway's
   rate), median and p99, while the writer thread runs.
2. Drain throughput: a burst into a queue big enough to hold it, timed until close();
   this is the writer thread's ceiling (encode + chain + MCAP + zstd).
3. Sustained without drops: paced at 80 % of that ceiling with the default queue, for
   a few seconds; reports drops (must be 0).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import msgspec
from roverguard.decisionlog.writer import DecisionLogWriter


class Decision(msgspec.Struct, frozen=True):
    """Decision-sized record: 25 floats, a dict of 12 floats, a list of strings."""

    t: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    v_cmd: float
    w_cmd: float
    v_out: float
    w_out: float
    a_min: float
    a_max: float
    b_min: float
    b_max: float
    r_min: float
    r_max: float
    margin: float
    dist_goal: float
    dist_obst: float
    eps: float
    latency: float
    age: float
    vl: float
    vh: float
    score: float
    terms: dict[str, float]
    clauses: list[str]


def decision(i: int) -> Decision:
    f = i * 1e-3
    return Decision(
        *(f + k * 0.125 for k in range(25)),
        terms={f"term_{k}": f * k + 0.1 for k in range(12)},
        clauses=["(1) admissible_acc", "(3) controllable_speed_goal", "on_annulus"],
    )


def caller_cost(directory: Path, seconds: float, rate_hz: float) -> list[int]:
    """write() durations in ns at a paced rate."""
    records = [decision(i) for i in range(int(seconds * rate_hz))]
    costs: list[int] = []
    with DecisionLogWriter(directory, stem="cost") as log:
        log.register("/decision", Decision)
        start = time.monotonic()
        for i, record in enumerate(records):
            now_ns = time.time_ns()
            t0 = time.perf_counter_ns()
            log.write("/decision", record, now_ns)
            costs.append(time.perf_counter_ns() - t0)
            time.sleep(max(0.0, start + (i + 1) / rate_hz - time.monotonic()))
    return costs


def drain_throughput(directory: Path, count: int) -> float:
    records = [decision(i) for i in range(count)]
    log = DecisionLogWriter(directory, stem="burst", queue_limit=count + 1)
    log.register("/decision", Decision)
    t0 = time.perf_counter()
    for record in records:
        log.write("/decision", record, 0)
    counters = log.close()
    elapsed = time.perf_counter() - t0
    assert counters.dropped == 0 and counters.written == count
    return count / elapsed


def sustained(directory: Path, rate_hz: float, seconds: float) -> tuple[int, int, int]:
    """(written, dropped, bytes) at a paced rate with the default queue."""
    records = [decision(i) for i in range(1000)]
    log = DecisionLogWriter(directory, stem="sustained")
    log.register("/decision", Decision)
    batch = max(1, int(rate_hz / 1000))  # pace in 1 ms slots
    start = time.monotonic()
    n = 0
    while time.monotonic() - start < seconds:
        for _ in range(batch):
            log.write("/decision", records[n % 1000], time.time_ns())
            n += 1
        time.sleep(max(0.0, start + n / rate_hz - time.monotonic()))
    counters = log.close()
    return counters.written, counters.dropped, counters.bytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    size = len(msgspec.json.encode(decision(1)))
    print(f"record: {size} bytes of JSON (+~100 bytes envelope)")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        costs = sorted(caller_cost(root, args.seconds, 1000.0))
        p99 = costs[int(len(costs) * 0.99)]
        print(
            f"write() caller cost at 1 kHz: median {statistics.median(costs) / 1e3:.2f} us, "
            f"p99 {p99 / 1e3:.2f} us, max {costs[-1] / 1e3:.1f} us (n={len(costs)})"
        )
        ceiling = drain_throughput(root, 50_000)
        print(f"writer thread drain throughput: {ceiling:,.0f} records/s")
        rate = 0.8 * ceiling
        written, dropped, nbytes = sustained(root, rate, args.seconds)
        print(
            f"sustained at {rate:,.0f} records/s for {args.seconds:.0f} s: written {written:,}, "
            f"dropped {dropped}, {nbytes / max(written, 1):.0f} bytes/record on disk"
        )


if __name__ == "__main__":
    main()
