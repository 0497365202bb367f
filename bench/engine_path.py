"""The gateway's per-setpoint work in process, as bench.gateway drives it, without sockets.

    python -m bench.engine_path [--setpoints N] [--rounds R] [--alt-tree DIR] [--profile]
                                [--steering curvature|yaw-rate]

The gateway of this tree (and, with ``--alt-tree DIR``, the one in DIR/roverguard, each
in its own child process, interleaved round by round) is built from the same config as
bench/gateway.py writes (its log process on), its clock replaced by a simulated one: a
setpoint every 1 ms (received 0.2 ms after its stamp, as on the loopback), a state sample
every 10 ms (received 0.3 ms after it was measured) -- the rover driving the first
straight of sim/worlds/rect.toml at 2 m/s, a = 0.1 m/s^2, as bench.gateway sends.
A sink encodes each command (msgpack, as the Zenoh bridge does). Per setpoint, timed
apart (medians): decoding the setpoint (msgpack), ``Engine.on_setpoint``, from before the
decoding to the command encoded in the sink (``to_send``: the latency path), and the
whole ``Gateway.on_setpoint`` (engine, command sent, record built and handed to the
log, the setpoint's record); the process's CPU over the run (the log process's own
work not included) and its garbage collections. ``--profile``: cProfile of one run of
this tree instead. ``--steering yaw-rate``: this tree's engine steers as the MAVLink
bridge makes it (``[engine] steering``; the code before issue 12 had only curvature
steering, so an alt tree keeps its default).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench import PARAMS_TOML

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "sim" / "worlds" / "rect.toml"


def child(setpoints: int, profile: bool, steering: str = "") -> dict[str, Any]:
    """One run in this process (the roverguard on sys.path); per-setpoint times, ns."""
    import msgspec
    from roverguard.gateway.engine import Clock
    from roverguard.gateway.service import build
    from roverguard.schemas.messages import Command, Setpoint, StateSample

    directory = Path(tempfile.mkdtemp(prefix="engine-path-"))
    config = directory / "gateway.toml"
    config.write_text(
        f"""
plan = "{PLAN}"
[engine]
vehicle = "rover1"
{f'steering = "{steering}"' if steering else ""}
{PARAMS_TOML}
[log]
enabled = true
process = true
directory = "{directory / "logs"}"
[zenoh]
listen = ["tcp/127.0.0.1:1"]
"""
    )
    service = build(config)
    gateway = service.gateway
    engine = gateway.engine
    clock = [time.monotonic_ns(), time.time_ns()]

    def now() -> Clock:
        return Clock(clock[0], clock[1])

    gateway._clock = now  # type: ignore[method-assign]
    encoder = msgspec.msgpack.Encoder()
    commands: list[int] = []
    command_at: list[int] = [0]

    class Sink:
        def send_command(self, command: Command) -> None:
            commands.append(len(encoder.encode(command)))
            command_at[0] = time.perf_counter_ns()

        def send_decision(self, record: Any) -> None:
            pass

    gateway.attach(Sink())
    decoder = msgspec.msgpack.Decoder(Setpoint)
    inner: list[int] = []
    engine_on_setpoint = engine.on_setpoint

    def timed(setpoint: Setpoint, at: Clock) -> Any:
        t0 = time.perf_counter_ns()
        outcome = engine_on_setpoint(setpoint, at)
        inner.append(time.perf_counter_ns() - t0)
        return outcome

    engine.on_setpoint = timed  # type: ignore[method-assign]
    decode_ns: list[int] = []
    total_ns: list[int] = []
    to_send_ns: list[int] = []
    rejected = 0
    t_start = clock[1]
    profiler = None
    if profile:
        import cProfile

        profiler = cProfile.Profile()
    import gc

    collections = [0, 0, 0]
    gc_ns = [0, 0, 0]
    started = [0]

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            started[0] = time.perf_counter_ns()
        else:
            collections[info["generation"]] += 1
            gc_ns[info["generation"]] += time.perf_counter_ns() - started[0]

    gc.callbacks.append(on_gc)
    cpu0 = time.process_time_ns()
    for i in range(setpoints + 200):
        if i == 200:  # warm-up done
            inner.clear()
            decode_ns.clear()
            total_ns.clear()
            to_send_ns.clear()
            commands.clear()
            collections[:] = [0, 0, 0]
            gc_ns[:] = [0, 0, 0]
            cpu0 = time.process_time_ns()
            if profiler is not None:
                profiler.enable()
        if i % 10 == 0:
            t = (clock[1] - t_start) / 1e9
            sample = StateSample(
                vehicle="rover1",
                seq=i // 10 + 1,
                stamp_ns=clock[1] - 300_000,
                east=30.0 + (2.0 * t) % 70.0,
                north=0.0,
                psi=0.0,
                v=2.0,
            )
            gateway.on_state(sample, transport="zenoh")
        raw = encoder.encode(
            Setpoint(
                vehicle="rover1",
                seq=i + 1,
                stamp_ns=clock[1] - 200_000,
                waypoint="s_mid",
                k=(i + 1) * 2.0**-40,
                a=0.1,
            )
        )
        t0 = time.perf_counter_ns()
        setpoint = decoder.decode(raw)
        t1 = time.perf_counter_ns()
        gateway.on_setpoint(setpoint, transport="zenoh", raw=raw)
        t2 = time.perf_counter_ns()
        decode_ns.append(t1 - t0)
        total_ns.append(t2 - t1)
        to_send_ns.append(command_at[0] - t0)
        clock[0] += 1_000_000
        clock[1] += 1_000_000
    cpu = time.process_time_ns() - cpu0
    gc.callbacks.remove(on_gc)
    if profiler is not None:
        profiler.disable()
        import pstats

        pstats.Stats(profiler).sort_stats("tottime").print_stats(35)
    status = engine.status()
    rejected = status.decisions - status.accepted
    gateway.shutdown()
    return {
        "engine": statistics.median(inner),
        "gateway": statistics.median(total_ns),
        "to_send": statistics.median(to_send_ns),
        "decode": statistics.median(decode_ns),
        "cpu_per_setpoint": cpu / setpoints,
        "rejected": rejected,
        "commands": len(commands),
        "reasons": dict(engine.counters.rejected),
        "plant_failures": engine.counters.plant_failures,
        "gc_collections": collections,
        "gc_ms": [round(ns / 1e6, 2) for ns in gc_ns],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setpoints", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--alt-tree", type=Path)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--steering", choices=["curvature", "yaw-rate"], default="")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child or args.profile:
        result = child(args.setpoints, args.profile, args.steering)
        print(json.dumps(result))
        return 0
    trees: dict[str, str | None] = {"this": None}
    if args.alt_tree is not None:
        trees["alt"] = str(args.alt_tree)
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
    for round_no in range(args.rounds):
        order = list(trees.items())
        if round_no % 2:
            order.reverse()
        for name, tree in order:
            env = dict(os.environ)
            if tree is not None:
                env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
            out = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "bench.engine_path",
                    "--child",
                    "--setpoints",
                    str(args.setpoints),
                    *(["--steering", args.steering] if tree is None and args.steering else []),
                ],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            runs[name].append(json.loads(out.strip().splitlines()[-1]))
            print(name, round_no, runs[name][-1], flush=True)
    print("medians over rounds, us per setpoint:")
    for name, results in runs.items():
        line = "  ".join(
            f"{key} {statistics.median(r[key] for r in results) / 1e3:7.1f}"
            for key in ("engine", "to_send", "gateway", "decode", "cpu_per_setpoint")
        )
        print(f"{name:5} {line}  rejected {[r['rejected'] for r in results]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
