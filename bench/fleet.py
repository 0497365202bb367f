"""A fleet on one Zenoh network, measured: N sidecar gateways through one router.

    python -m bench.fleet [--rovers 1,8,16,32] [--rate 50] [--duration 10] [--rounds 1]
                          [--per-driver 8] [--markdown docs/fleet.md-table.md]

Per fleet size N: a Zenoh router (``roverguard fleet router``, a Zenoh session in router
mode, its own process) on ``tcp/127.0.0.1:<free port>``; N gateway processes
(``roverguard gateway``, ``[zenoh] mode = "client"`` connected to the router, logging
to MCAP through their log processes, publishing their status every second); and
ceil(N / per-driver) driver processes, each the untrusted controller and the sensing
and actuator sides of up to ``per-driver`` rovers: per rover a ``StateSample`` and a
``Setpoint`` at ``rate`` Hz each (absolute deadlines, the rovers' phases spread over
the period), and the rover's ``command`` subscribed. Everything goes through the
router both ways: driver -> router -> gateway -> router -> driver. Multicast scouting
and gossip are off everywhere.

Decision latency per rover = receipt of the command answering a setpoint
(``Command.setpoint_seq``) - the setpoint's send time, both on this host's monotonic
clock, in the driver process. A drop = a setpoint with no answer within the grace time
(1 s after the last send). The states drive the first straight of sim/worlds/rect.toml
at 2 m/s (as in bench/gateway.py), so the monitor accepts the setpoints.

CPU: utime+stime from /proc over the measured window (after every rover answered,
until the grace time ended), per process: each gateway with its log process (its child),
the router, the drivers. Shown as % of one core (CPU seconds / wall seconds x 100).
The figures per N: CPU per rover (median over rovers), router CPU, the drivers' CPU,
the machine's load average before the run, latency per rover (median over rovers of
each rover's p50, p99 where n >= 1000, and the worst rover's max), the median p50 as a
ratio to the 1-rover figure of the same invocation, drops (setpoints, and log records
the gateways dropped, from their statuses).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import multiprocessing
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh
from roverguard.adapters.zenoh_bridge import keys, session_config
from roverguard.adapters.zenoh_fleet import FleetWatcher
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.sim.ports import free_port

from bench import GATEWAY_CMD, PARAMS_TOML, percentiles
from bench.gateway import PLAN, TreeUsage, set_timer_slack, stop_process

PREFIX = "roverguard"
GRACE_S = 1.0
SPIN_NS = 80_000


def machine_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs since boot, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    return sum(fields) - idle, sum(fields)


def vehicle_name(i: int) -> str:
    return f"rover{i + 1:02d}"


def gateway_config(directory: Path, vehicle: str, endpoint: str) -> Path:
    config = directory / f"{vehicle}.toml"
    config.write_text(
        f"""
plan = "{PLAN}"
status_interval_s = 1.0
[engine]
vehicle = "{vehicle}"
{PARAMS_TOML}
[log]
directory = "{directory / "logs"}"
stem = "{vehicle}"
[zenoh]
mode = "client"
connect = ["{endpoint}"]
prefix = "{PREFIX}"
status_period_s = 1.0
"""
    )
    return config


def wait_listening(port: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.5):
            return
        time.sleep(0.05)
    raise RuntimeError(f"the router did not listen on 127.0.0.1:{port}")


# -- the driver processes -------------------------------------------------------------
class DriverResult(msgspec.Struct):
    """What one driver measured, per vehicle: latencies (us), sent, rejected, late."""

    latencies_us: dict[str, list[float]]
    sent: dict[str, int]
    rejected: dict[str, int]
    late: int
    error: str = ""


def drive(
    endpoint: str,
    vehicles: list[str],
    rate: float,
    duration_s: float,
    ready: Any,
    go: Any,
    results: Any,
) -> None:
    """A driver process: prime every vehicle, report ready, wait for go, drive
    ``duration_s`` at ``rate``, wait the grace time, put a DriverResult."""
    try:
        set_timer_slack()
        session = zenoh.open(session_config(mode="client", connect=[endpoint]))
        enc = msgspec.msgpack.Encoder()
        dec = msgspec.msgpack.Decoder(Command)
        received: dict[str, list[tuple[int, bytes]]] = {v: [] for v in vehicles}
        pubs: dict[str, tuple[Any, Any]] = {}
        subs = []
        for vehicle in vehicles:
            names = keys(PREFIX, vehicle)
            pubs[vehicle] = (
                session.declare_publisher(names["state"]),
                session.declare_publisher(names["setpoint"]),
            )
            box = received[vehicle]

            def on_command(sample: zenoh.Sample, box: list[tuple[int, bytes]] = box) -> None:
                box.append((time.monotonic_ns(), sample.payload.to_bytes()))

            subs.append(session.declare_subscriber(names["command"], on_command))
        t0 = time.monotonic()
        seqs = dict.fromkeys(vehicles, 0)
        state_seqs = dict.fromkeys(vehicles, 0)

        def send(vehicle: str) -> tuple[int, int]:
            t = time.monotonic() - t0
            state_seqs[vehicle] += 1
            state_pub, setpoint_pub = pubs[vehicle]
            state_pub.put(
                enc.encode(
                    StateSample(
                        vehicle=vehicle,
                        seq=state_seqs[vehicle],
                        stamp_ns=time.time_ns(),
                        east=30.0 + (2.0 * t) % 70.0,
                        north=0.0,
                        psi=0.0,
                        v=2.0,
                    )
                )
            )
            seqs[vehicle] += 1
            data = enc.encode(
                Setpoint(
                    vehicle=vehicle,
                    seq=seqs[vehicle],
                    stamp_ns=time.time_ns(),
                    waypoint="s_mid",
                    k=0.0,
                    a=0.1,
                )
            )
            sent_ns = time.monotonic_ns()
            setpoint_pub.put(data)
            return seqs[vehicle], sent_ns

        # Prime: until every vehicle answered a setpoint (sessions matched, gateways up).
        waiting = set(vehicles)
        prime_end = time.monotonic() + 120.0
        while waiting and time.monotonic() < prime_end:
            for vehicle in list(waiting):
                send(vehicle)
            time.sleep(1.0 / rate)
            for vehicle in list(waiting):
                if received[vehicle]:
                    waiting.discard(vehicle)
        if waiting:
            raise RuntimeError(f"no answer from {sorted(waiting)} within 120 s")
        ready.put(len(vehicles))
        go.wait()
        for box in received.values():
            box.clear()
        period_ns = 1e9 / rate
        count = max(1, round(duration_s * rate))
        sends: dict[str, dict[int, int]] = {v: {} for v in vehicles}
        start = time.monotonic_ns() + 2_000_000
        schedule = sorted(
            (start + round(j * period_ns + i * period_ns / len(vehicles)), i)
            for j in range(count)
            for i in range(len(vehicles))
        )
        late = 0
        clock, sleep = time.monotonic_ns, time.sleep
        for deadline, i in schedule:
            now = clock()
            if deadline - now > SPIN_NS:
                sleep((deadline - now - SPIN_NS) / 1e9)
            while clock() < deadline:
                pass
            if clock() - deadline > period_ns:
                late += 1
            seq, sent_ns = send(vehicles[i])
            sends[vehicles[i]][seq] = sent_ns
        time.sleep(GRACE_S)
        latencies: dict[str, list[float]] = {}
        rejected: dict[str, int] = {}
        for vehicle in vehicles:
            lat: list[float] = []
            rej = 0
            seen: set[int] = set()
            for t, raw in received[vehicle]:
                command = dec.decode(raw)
                seq = command.setpoint_seq
                if seq is None or seq in seen or seq not in sends[vehicle]:
                    continue
                seen.add(seq)
                lat.append((t - sends[vehicle][seq]) / 1e3)
                rej += command.source != "accepted"
            latencies[vehicle] = lat
            rejected[vehicle] = rej
        sent = {v: len(sends[v]) for v in vehicles}
        for sub in subs:
            sub.undeclare()
        session.close()  # type: ignore[no-untyped-call]
        results.put(msgspec.msgpack.encode(DriverResult(latencies, sent, rejected, late)))
    except Exception as error:  # reported, not hung on
        ready.put(-1)
        results.put(msgspec.msgpack.encode(DriverResult({}, {}, {}, 0, repr(error))))


# -- one fleet size -------------------------------------------------------------------
@dataclass
class FleetRun:
    rovers: int
    duration_s: float
    load_before: tuple[float, float, float]
    cpu_per_rover_pct: list[float] = field(default_factory=list)  # gateway + log, each rover
    router_pct: float = 0.0
    drivers_pct: float = 0.0
    p50_us: list[float] = field(default_factory=list)  # each rover's p50
    p90_us: list[float] = field(default_factory=list)  # each rover's p90
    p99_us: list[float] = field(default_factory=list)  # each rover's p99 (n >= 1000)
    max_us: float = 0.0
    sent: int = 0
    answered: int = 0
    rejected: int = 0
    late: int = 0
    log_dropped: int | None = None
    wall_s: float = 0.0
    machine_busy_pct: float = 0.0  # every process on the host, % of all its CPUs

    @property
    def drops(self) -> int:
        return self.sent - self.answered


def run_fleet_size(
    rovers: int, rate: float, duration_s: float, per_driver: int, work: Path
) -> FleetRun:
    load = os.getloadavg()
    directory = work / f"n{rovers}-{time.monotonic_ns()}"
    directory.mkdir(parents=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    python = sys.executable
    router = subprocess.Popen(
        [python, "-m", "roverguard.gateway.cli", "fleet", "router", "--listen", endpoint],
        stderr=(directory / "router.stderr").open("wb"),
    )
    gateways: list[subprocess.Popen[bytes]] = []
    drivers: list[Any] = []
    ctx = multiprocessing.get_context("spawn")
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    vehicles = [vehicle_name(i) for i in range(rovers)]
    run = FleetRun(rovers, duration_s, load)
    try:
        wait_listening(port)
        for vehicle in vehicles:
            config = gateway_config(directory, vehicle, endpoint)
            gateways.append(
                subprocess.Popen(
                    [*GATEWAY_CMD, "--config", str(config), "--quiet"],
                    stdout=subprocess.DEVNULL,
                    stderr=(directory / f"{vehicle}.stderr").open("wb"),
                )
            )
        groups = [vehicles[i : i + per_driver] for i in range(0, rovers, per_driver)]
        for group in groups:
            process = ctx.Process(
                target=drive, args=(endpoint, group, rate, duration_s, ready, go, results)
            )
            process.start()
            drivers.append(process)
        for _ in groups:
            if ready.get(timeout=300) < 0:
                break
        usages = [TreeUsage(p.pid) for p in gateways]
        router_usage = TreeUsage(router.pid)
        driver_usages = [TreeUsage(p.pid) for p in drivers]
        started = time.monotonic()
        busy0, total0 = machine_ticks()
        go.set()
        got = [msgspec.msgpack.decode(results.get(timeout=300), type=DriverResult) for _ in groups]
        run.wall_s = time.monotonic() - started
        busy1, total1 = machine_ticks()
        run.machine_busy_pct = 100.0 * (busy1 - busy0) / max(1, total1 - total0)
        for result in got:
            if result.error:
                raise RuntimeError(f"a driver failed: {result.error}")
        for usage in usages:
            cpu, _ = usage.finish()
            run.cpu_per_rover_pct.append(100.0 * sum(cpu.values()) / run.wall_s)
        run.router_pct = 100.0 * sum(router_usage.finish()[0].values()) / run.wall_s
        run.drivers_pct = sum(
            100.0 * sum(u.finish()[0].values()) / run.wall_s for u in driver_usages
        )
        all_lat: list[float] = []
        for result in got:
            run.late += result.late
            for vehicle, lat in result.latencies_us.items():
                run.sent += result.sent[vehicle]
                run.answered += len(lat)
                run.rejected += result.rejected[vehicle]
                if lat:
                    pcts = percentiles(lat)
                    run.p50_us.append(pcts["p50"])
                    if "p90" in pcts:
                        run.p90_us.append(pcts["p90"])
                    if "p99" in pcts:
                        run.p99_us.append(pcts["p99"])
                    all_lat += lat
        run.max_us = float(np.max(all_lat)) if all_lat else math.nan
        run.log_dropped = _log_dropped(endpoint, rovers)
    finally:
        for process in drivers:
            process.join(timeout=30)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5)
        for gateway in gateways:
            with contextlib.suppress(OSError):
                gateway.terminate()  # all at once: they stop in parallel
        for gateway in gateways:
            stop_process(gateway)
        stop_process(router)
    return run


def _log_dropped(endpoint: str, rovers: int) -> int | None:
    """The log records the gateways dropped, summed over their status queryables."""
    session = zenoh.open(session_config(mode="client", connect=[endpoint]))
    try:
        watcher = FleetWatcher(session, prefix=PREFIX)
        watcher.query(timeout_s=5.0)
        watcher.wait_for(rovers, 5.0)
        entries = watcher.snapshot()
        watcher.close()
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if len(entries) < rovers:
        return None
    return sum(e.status.log_dropped for e in entries)


# -- report ---------------------------------------------------------------------------
def median(values: list[float]) -> float:
    return statistics.median(values) if values else math.nan


def us(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.0f}"


HEADER = (
    "| rovers | CPU/rover % | router % | drivers % | p50 us | vs 1 rover | "
    "p90 us | p99 us | max us | setpoints | drops | log drops | load before | host busy % |"
)


def table(runs: list[FleetRun]) -> list[str]:
    base = next((median(r.p50_us) for r in runs if r.rovers == 1), math.nan)
    lines = [HEADER, HEADER_RULE]
    for r in runs:
        p50 = median(r.p50_us)
        lines.append(
            f"| {r.rovers} | {median(r.cpu_per_rover_pct):.1f} | {r.router_pct:.1f} | "
            f"{r.drivers_pct:.1f} | {us(p50)} | {p50 / base:.2f}x | {us(median(r.p90_us))} | "
            f"{us(median(r.p99_us))} | {us(r.max_us)} | {r.sent} | {r.drops} | "
            f"{'-' if r.log_dropped is None else r.log_dropped} | "
            f"{r.load_before[0]:.1f} | {r.machine_busy_pct:.0f} |"
        )
    return lines


HEADER_RULE = "|" + "---:|" * 14


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__)
    p.add_argument("--rovers", default="1,8,16,32", help="fleet sizes, comma-separated")
    p.add_argument(
        "--rate", type=float, default=50.0, help="setpoints (and states) per s per rover"
    )
    p.add_argument("--duration", type=float, default=20.0, help="seconds measured per size")
    p.add_argument("--per-driver", type=int, default=8, help="rovers per driver process")
    p.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    sizes = [int(x) for x in args.rovers.split(",") if x.strip()]
    if not sizes or min(sizes) < 1:
        p.error(f"--rovers {args.rovers}: positive integers, comma-separated")
    runs: list[FleetRun] = []
    print(f"bench.fleet: {os.cpu_count()} CPUs, load average {os.getloadavg()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as work:
        for n in sizes:
            run = run_fleet_size(n, args.rate, args.duration, args.per_driver, Path(work))
            runs.append(run)
            print(
                f"{n:3d} rovers: CPU/rover {median(run.cpu_per_rover_pct):.1f}% "
                f"(min {min(run.cpu_per_rover_pct):.1f}, max {max(run.cpu_per_rover_pct):.1f}), "
                f"router {run.router_pct:.1f}%, drivers {run.drivers_pct:.1f}%, "
                f"p50 {us(median(run.p50_us))} us, p90 {us(median(run.p90_us))} us, "
                f"p99 {us(median(run.p99_us))} us, max {us(run.max_us)} us, sent {run.sent}, drops {run.drops}, "
                f"rejected {run.rejected}, late sends {run.late}, log drops {run.log_dropped}, "
                f"load before {run.load_before[0]:.2f}, host busy {run.machine_busy_pct:.0f}%",
                flush=True,
            )
    lines = table(runs)
    print("\n".join(lines))
    if args.markdown is not None:
        args.markdown.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
