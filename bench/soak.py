"""Soak: the gateway for minutes at 50 Hz with logging and the simulated vehicle.

    python -m bench.soak [--minutes 10] [--world rect]

The gateway (its own process, Zenoh router on a free 127.0.0.1 port, logging on), the
simulated vehicle and a PD1 controller (each its own process) run for ``--minutes``.
This process samples the RSS and open file count of the gateway and of its log process
(which holds the MCAP writer and the log files) every ``--sample`` seconds. Decision
latency = the decision's time minus the setpoint's own stamp (both on this host's wall
clock), read from the gateway's log.

Prints one row per minute: RSS and open files of both processes, decisions, latency
p50/p90/p99/max; then the first and last minute side by side (differences and ratios). A flat RSS and file count
and stable percentiles are the pass criteria; they are printed, not asserted.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from roverguard.decisionlog.reading import log_files, open_log
from roverguard.schemas.records import DecisionRecord
from roverguard.sim.ports import free_port
from roverguard.sim.worlds import world_path

from bench import PARAMS_TOML, children


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def open_files(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--world", default="rect")
    parser.add_argument("--sample", type=float, default=5.0, help="seconds between RSS samples")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="roverguard-soak-"))
    port = free_port()
    plan = world_path(args.world)
    config = work / "gateway.toml"
    config.write_text(
        f"""
plan = "{plan}"
[engine]
vehicle = "rover1"
{PARAMS_TOML}
[log]
directory = "{work / "logs"}"
rotate_mib = 64
[zenoh]
mode = "router"
listen = ["tcp/127.0.0.1:{port}"]
"""
    )
    endpoint = f"tcp/127.0.0.1:{port}"
    gateway = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "roverguard.gateway.cli",
            "gateway",
            "--config",
            str(config),
            "--quiet",
        ],
        stderr=subprocess.DEVNULL,
    )
    time.sleep(1.5)
    node = [sys.executable, "-m", "roverguard.sim.zenoh_nodes"]
    common = ["--connect", endpoint, "--plan", str(plan), "--vehicle", "rover1"]
    vehicle = subprocess.Popen(
        [*node, "vehicle", *common, "--kind", "ideal"], stderr=subprocess.DEVNULL
    )
    controller = subprocess.Popen(
        [*node, "controller", *common, "--controller", "PD1", "--control-period", "0.02"],
        stderr=subprocess.DEVNULL,
    )
    started = time.monotonic()
    started_wall = time.time_ns()
    samples: list[tuple[float, int, int, int, int]] = []
    try:
        (log_pid,) = children(gateway.pid)  # the decision log process ([log] process)
        end = started + args.minutes * 60
        while time.monotonic() < end:
            time.sleep(args.sample)
            samples.append(
                (
                    time.monotonic() - started,
                    rss_kib(gateway.pid),
                    open_files(gateway.pid),
                    rss_kib(log_pid),
                    open_files(log_pid),
                )
            )
            if gateway.poll() is not None:
                raise SystemExit("the gateway exited during the soak")
    finally:
        for process in (controller, vehicle, gateway):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in (controller, vehicle, gateway):
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

    # Decision latency from the gateway's own log: decision time minus the setpoint's
    # stamp (controller send time), both on this host's wall clock.
    latencies: list[tuple[float, float]] = []
    for path in log_files(work / "logs"):
        for entry in open_log(path, {"/decision": DecisionRecord}):
            record = entry.envelope.record
            if entry.kind == "/decision" and record.setpoint is not None:
                elapsed = (record.decided_wall_ns - started_wall) / 1e9
                latency = (record.decided_wall_ns - record.setpoint.stamp_ns) / 1000
                latencies.append((elapsed, latency))
    minutes = max(1, int(args.minutes + 0.999))
    print(f"soak: {args.minutes:g} min, world {args.world}, 50 Hz setpoints, logging on ({work})")
    print(
        f"{'minute':>6} {'RSS MiB':>8} {'files':>6} {'log RSS':>8} {'files':>6} "
        f"{'decisions':>9} {'p50 us':>8} {'p90 us':>8} {'p99 us':>8} {'max us':>9}"
    )
    rows = []
    for minute in range(minutes):
        lat = [lt for t, lt in latencies if minute * 60 <= t < (minute + 1) * 60]
        mem = [sample[1:] for sample in samples if minute * 60 <= sample[0] < (minute + 1) * 60]
        if not lat or not mem:
            continue
        row = (
            minute + 1,
            statistics.median(m[0] for m in mem) / 1024,
            max(m[1] for m in mem),
            statistics.median(m[2] for m in mem) / 1024,
            max(m[3] for m in mem),
            len(lat),
            percentile(lat, 0.5),
            percentile(lat, 0.9),
            percentile(lat, 0.99),
            max(lat),
        )
        rows.append(row)
        print(
            f"{row[0]:6d} {row[1]:8.1f} {row[2]:6d} {row[3]:8.1f} {row[4]:6d} {row[5]:9d} "
            f"{row[6]:8.0f} {row[7]:8.0f} {row[8]:8.0f} {row[9]:9.0f}"
        )
    if len(rows) >= 2:
        first, last = rows[0], rows[-1]
        print(
            f"first vs last minute: gateway RSS {last[1] - first[1]:+.1f} MiB, files "
            f"{last[2] - first[2]:+d}; log process RSS {last[3] - first[3]:+.1f} MiB, files "
            f"{last[4] - first[4]:+d}; p50 {last[6] / first[6]:.2f}x, p90 "
            f"{last[7] / first[7]:.2f}x, p99 {last[8] / first[8]:.2f}x"
        )


if __name__ == "__main__":
    main()
