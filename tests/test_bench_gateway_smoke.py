"""bench/gateway.py runs end to end with tiny counts, over Zenoh and over MAVLink: the
gateway and relay processes start, every setup answers every setpoint, both processes
stop cleanly. Correctness only: no timing is asserted."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.gateway import SETUPS, Run, run_benchmark, run_mavlink_benchmark  # noqa: E402

pytestmark = pytest.mark.network

# One round of 0.3 s at 200/s (60 setpoints) and one sweep step of 0.3 s at 500/s (150).
TINY_COUNTS: dict[str, Any] = {
    "rates": [200.0],
    "rounds": 1,
    "duration": 0.3,
    "min_samples": 0,
    "sweep_rates": [500.0],
    "sweep_duration": 0.3,
}


def test_bench_gateway_smoke(tmp_path: Path) -> None:
    lines: list[str] = []
    report = run_benchmark(
        **TINY_COUNTS,
        out=lines.append,
        keep=tmp_path,
    )
    text = "\n".join(lines)
    assert sorted(r.setup for r in report.runs) == sorted(SETUPS)
    for run in report.runs:
        assert run.sent == 60
        assert run.drops == 0, text
        assert run.received == run.sent
        assert "p50" in run.pcts_us and run.max_us >= run.pcts_us["p50"]
    gateway = _measured_gateway(report.runs)
    assert gateway.log_dropped == 0
    assert [s.rate for s in report.steps] == [500.0]
    assert report.steps[0].run.sent == 150
    assert report.exit_codes == {"gateway": 0, "relay": 0}
    assert report.gap_records == 0
    assert list((tmp_path / "logs").glob("*.mcap"))
    for heading in ("Summary: medians over rounds", "Gateway vs relay", "Rate sweep"):
        assert heading in text


def test_bench_gateway_smoke_mavlink(tmp_path: Path) -> None:
    lines: list[str] = []
    report = run_mavlink_benchmark(
        **TINY_COUNTS,
        out=lines.append,
        keep=tmp_path,
        capacity_count=500,
    )
    text = "\n".join(lines)
    assert sorted(r.setup for r in report.runs) == sorted(SETUPS)
    for run in report.runs:
        assert run.sent == 60
        assert run.drops == 0, text
        assert run.rejected == 0, text  # the setpoints are ones the monitor accepts
        assert run.received == run.sent
        assert "p50" in run.pcts_us and run.max_us >= run.pcts_us["p50"]
    gateway = _measured_gateway(report.runs)
    # The gateway's log counters per run, from its structured status lines.
    assert gateway.log_dropped == 0 and gateway.log_lag is not None
    assert [s.rate for s in report.steps] == [500.0]
    assert report.steps[0].run.sent == 150 and report.steps[0].run.drops == 0, text
    assert report.steps[0].run.log_dropped == 0 and report.steps[0].lossless, text
    assert report.capacity is not None and report.capacity.received == 500, text
    assert report.exit_codes == {"gateway": 0, "relay": 0}
    assert report.gateway_final is not None and report.gateway_final["log_dropped"] == 0
    assert report.gap_records == 0
    assert list((tmp_path / "logs").glob("*.mcap"))
    for heading in ("Summary: medians over rounds", "Gateway vs relay", "Direct path flat out"):
        assert heading in text
    assert "Rate sweep" in text


def _measured_gateway(runs: list[Run]) -> Run:
    """The gateway's run, once it and the relay's each have their CPU time and peak RSS
    measured with every process counted."""
    gateway = next(r for r in runs if r.setup == "gateway")
    relay = next(r for r in runs if r.setup == "relay")
    assert gateway.cpu_s is not None and relay.cpu_s is not None
    assert gateway.peak_rss_mib and relay.peak_rss_mib
    _assert_every_process_counted(gateway, relay)
    return gateway


def _assert_every_process_counted(gateway: Run, relay: Run) -> None:
    """The gateway's CPU and RSS include its log process (a child), reported apart and
    summed; the relay is one process; 60 samples give no tail percentile."""
    assert set(gateway.cpu_by_process) == {"main", "log"}, gateway.cpu_by_process
    assert set(gateway.rss_by_process) == {"main", "log"}
    assert gateway.cpu_s == sum(gateway.cpu_by_process.values())
    assert gateway.peak_rss_mib == sum(gateway.rss_by_process.values())
    assert gateway.rss_by_process["log"] > 0.0
    assert set(relay.cpu_by_process) == {"main"}
    for run in (gateway, relay):
        assert "p99" not in run.pcts_us and "p99.9" not in run.pcts_us


def test_percentiles_only_from_enough_samples() -> None:
    import numpy as np

    from bench.gateway import percentiles

    assert set(percentiles(np.arange(999.0))) == {"p50", "p90"}
    assert set(percentiles(np.arange(1000.0))) == {"p50", "p90", "p99"}
    assert set(percentiles(np.arange(10000.0))) == {"p50", "p90", "p99", "p99.9"}
    assert percentiles(np.arange(0.0)) == {}


def test_targets_report_medians_and_spread_over_rounds() -> None:
    from bench.gateway import targets

    def run(setup: str, round_no: int, p50: float, p99: float, drops: int = 0) -> Run:
        return Run(
            setup=setup,
            rate=1000.0,
            round=round_no,
            sent=100,
            received=100 - drops,
            drops=drops,
            rejected=0,
            late=0,
            achieved_hz=1000.0,
            pcts_us={"p50": p50, "p99": p99},
        )

    runs = [
        run("gateway", 1, 180.0, 300.0),
        run("relay", 1, 100.0, 250.0),  # +80, x1.20
        run("gateway", 2, 260.0, 500.0),
        run("relay", 2, 110.0, 250.0),  # +150, x2.00
        run("gateway", 3, 190.0, 330.0, drops=1),
        run("relay", 3, 100.0, 200.0),  # +90, x1.65
    ]
    lines = targets(runs)
    assert "= +90 us (target <= +100 us): met  [rounds: +80 to +150 us, 2 of 3 within]" in lines[2]
    assert "= x1.65 (target <= x1.5): MISSED  [rounds: x1.20 to x2.00, 1 of 3 within]" in lines[3]
    assert lines[4].endswith("drops = 1 (target 0): MISSED")
    assert targets([run("gateway", 1, 1.0, 1.0)]) == []  # no relay in the round: nothing to say
