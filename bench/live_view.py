"""Decision latency with the live view on and off, side by side (issue 15).

Run: ``cd /work/main && /work/venv/bin/python -m bench.live_view [--blocks N] [--seconds S]
[--rate HZ]``

One in-process gateway (the real engine on Rect, the paper's constants, the decision
log in its own process with the Foxglove scene, as ``roverguard gateway`` runs it)
driven by a closed-loop plant at ``--rate`` Hz: each period a state, then a setpoint
steering to the current waypoint. The latency of a decision is the wall time of
``Gateway.on_setpoint`` (the lock, the engine, the sends, the log's encode and the
live view's ``offer``): what a setpoint waits for its command.

Blocks alternate "off" (no view) and "on" (a ``LiveView`` on a free port with a
Foxglove WebSocket client in another process subscribed to every channel, so the
view really builds and sends the scene); the view starts before and stops after its
block, outside the timing. Medians and p99 per arm over all blocks, and the ratio
on/off, with what the view published, dropped and the client received.
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from roverguard.decisionlog.process import DecisionLogProcess
from roverguard.gateway.engine import Engine
from roverguard.gateway.live_view import LiveView
from roverguard.gateway.plan import load_plan
from roverguard.gateway.runtime import Gateway
from roverguard.monitor.frames import relative_waypoint
from roverguard.monitor.model import steering_curvature
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.log import SceneSource
from roverguard.schemas.messages import Setpoint, StateSample
from roverguard.sim.ports import free_port
from roverguard.sim.runner import PAPER_PARAMS
from roverguard.sim.worlds import world_path

VEHICLE = "bench1"

CLIENT = textwrap.dedent(
    """
    import json, struct, sys, time
    from websockets.sync.client import connect
    port = int(sys.argv[1])
    deadline = time.monotonic() + 20
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}",
                         subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    received = 0
    subscribed = set()
    print("connected", flush=True)
    with ws:
        while True:
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:
                break
            if isinstance(frame, str):
                message = json.loads(frame)
                new = []
                if message["op"] == "advertise":
                    new = [c["id"] for c in message["channels"] if c["id"] not in subscribed]
                elif message["op"] == "status" and "Unknown channel" in message["message"]:
                    # advertised a moment before it takes subscriptions: again
                    time.sleep(0.05)
                    new = [int(message["message"].rsplit(":", 1)[1])]
                if new:
                    subscribed.update(new)
                    ws.send(json.dumps({"op": "subscribe",
                        "subscriptions": [{"id": c, "channelId": c} for c in new]}))
            else:
                received += 1
    print(received, flush=True)
    """
)


def percentile(values: list[float], share: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(share * len(ordered)))]


class Rover:
    """The plant (docs/model.md "Plant", closed form) under the command in force."""

    def __init__(self) -> None:
        self.east, self.north, self.psi, self.v = 30.0, 0.0, 0.0, 0.0
        self.seq = 0

    def step(self, k: float, a: float, dt: float) -> None:
        v = self.v
        s = max(0.0, v * dt + a * dt * dt / 2) if v + a * dt >= 0 else v * v / (2 * -a)
        th = k * s
        if k == 0.0:
            self.east += s * math.cos(self.psi)
            self.north += s * math.sin(self.psi)
        else:
            self.east += (math.sin(self.psi + th) - math.sin(self.psi)) / k
            self.north += (math.cos(self.psi) - math.cos(self.psi + th)) / k
        self.psi += th
        self.v = max(0.0, v + a * dt)


def drive(gateway: Gateway, rover: Rover, seconds: float, rate: float) -> list[float]:
    """Paced state + setpoint pairs; the setpoints' latencies, us."""
    engine = gateway.engine
    period = 1.0 / rate
    latencies: list[float] = []
    next_at = time.perf_counter()
    end = next_at + seconds
    while next_at < end:
        rover.seq += 1
        gateway.on_state(
            StateSample(
                vehicle=VEHICLE,
                seq=rover.seq,
                stamp_ns=time.time_ns(),
                east=rover.east,
                north=rover.north,
                psi=rover.psi,
                v=rover.v,
            ),
            transport="bench",
        )
        wp = engine.plan.waypoint(engine.current_waypoint)
        x, y = relative_waypoint(rover.east, rover.north, rover.psi, wp.east, wp.north)
        target = (wp.vl + wp.vh) / 2
        a = 1.5 if rover.v < target - 0.5 else (-1.0 if rover.v > target + 0.5 else 0.0)
        setpoint = Setpoint(
            vehicle=VEHICLE,
            seq=rover.seq,
            stamp_ns=time.time_ns(),
            waypoint=engine.current_waypoint,
            k=steering_curvature(x, y),
            a=a,
        )
        started = time.perf_counter_ns()
        gateway.on_setpoint(setpoint, transport="bench")
        latencies.append((time.perf_counter_ns() - started) / 1e3)
        in_force = engine._in_force
        if in_force is not None:
            rover.step(in_force.k, in_force.a, period)
        next_at += period
        delay = next_at - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=6, help="blocks per arm")
    parser.add_argument("--seconds", type=float, default=3.0, help="seconds per block")
    parser.add_argument("--rate", type=float, default=100.0, help="setpoints per second")
    args = parser.parse_args()

    plan_path = world_path("rect")
    plan = load_plan(plan_path)
    # T long enough that the watchdog stays quiet between paced setpoints
    config = EngineConfig(vehicle=VEHICLE, params=PAPER_PARAMS, max_state_age_s=0.05)
    engine = Engine(config, plan)
    with tempfile.TemporaryDirectory() as tmp:
        log = DecisionLogProcess(
            Path(tmp),
            stem=VEHICLE,
            attachments=[(plan_path.name, plan_path.read_bytes())],
            metadata={"config": "{}"},
            scene=SceneSource(
                vehicle=VEHICLE, eps=PAPER_PARAMS.eps, plan_attachment=plan_path.name
            ),
        )
        gateway = Gateway(engine, log=log)
        gateway.start_watchdog()
        rover = Rover()
        drive(gateway, rover, 1.0, args.rate)  # warm-up, not counted
        arms: dict[str, list[float]] = {"off": [], "on": []}
        published = dropped = received = 0
        for block in range(2 * args.blocks):
            arm = "on" if block % 2 else "off"
            if arm == "off":
                arms["off"] += drive(gateway, rover, args.seconds, args.rate)
                continue
            port = free_port()
            view = LiveView(port, "127.0.0.1", name="bench")
            client = subprocess.Popen(
                [sys.executable, "-c", CLIENT, str(port)], stdout=subprocess.PIPE, text=True
            )
            assert client.stdout is not None
            client.stdout.readline()  # connected
            feed = view.attach(gateway)
            time.sleep(0.3)  # subscribed
            before = view.published
            arms["on"] += drive(gateway, rover, args.seconds, args.rate)
            gateway.live = None
            time.sleep(0.1)
            published += view.published - before
            dropped += feed.dropped
            view.close()
            out, _ = client.communicate(timeout=10)
            received += int(out.split()[-1])
        gateway.shutdown()
    off, on = arms["off"], arms["on"]
    print(
        f"bench.live_view: {args.blocks} blocks per arm, {args.seconds:g} s each, "
        f"{args.rate:g} setpoints/s, interleaved; Gateway.on_setpoint latency, us"
    )
    print(f"{'arm':5} {'n':>6} {'median':>8} {'p90':>8} {'p99':>8} {'max':>9}")
    for name, values in (("off", off), ("on", on)):
        print(
            f"{name:5} {len(values):6d} {statistics.median(values):8.1f} "
            f"{percentile(values, 0.9):8.1f} {percentile(values, 0.99):8.1f} {max(values):9.1f}"
        )
    print(
        f"ratio on/off: median {statistics.median(on) / statistics.median(off):.2f}, "
        f"p99 {percentile(on, 0.99) / percentile(off, 0.99):.2f}"
    )
    print(
        f"live view: {published} records published, {dropped} dropped; the client "
        f"received {received} messages"
    )
    print(f"decisions: {engine.status().decisions}, fallbacks {engine.status().fallbacks}")


if __name__ == "__main__":
    main()
