"""Networked simulation nodes over Zenoh: a simulated vehicle and an untrusted controller,
each its own process, with the gateway between them (issue: networked runners).

    python -m roverguard.sim.zenoh_nodes vehicle    --connect tcp/127.0.0.1:7447 --plan P
    python -m roverguard.sim.zenoh_nodes controller --connect tcp/127.0.0.1:7447 --plan P

The vehicle publishes ``StateSample`` on ``<prefix>/<vehicle>/state`` (sensing, trusted),
consumes ``Command`` on ``<prefix>/<vehicle>/command`` (the actuator side) and publishes
its ground truth on ``sim/<vehicle>/truth`` for the demo's safety check. The controller
consumes the state and publishes ``Setpoint`` on ``<prefix>/<vehicle>/setpoint``. Both
use the host's monotonic clock, which the gateway's command deadlines are stated in.

Multicast scouting and gossip are off: the nodes connect only to the given endpoint.

Time scale: ``--time-scale c`` runs the same world c times faster. The model is
invariant under t -> t/c with speeds x c and accelerations x c^2 (distances and
curvatures unchanged), so a run at scale c with T/c, A c^2, B c^2 and the plan's speed
limits x c is the paper's setting, dilated: every guarantee carries over unchanged.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from types import FrameType

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import keys, session_config
from roverguard.gateway.plan import load_plan
from roverguard.schemas.messages import Command, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim.controllers import make_controller
from roverguard.sim.vehicles import make_vehicle


class Truth(msgspec.Struct, frozen=True):
    """Ground truth of the simulated vehicle (not sensing: for the demo's checks)."""

    mono_ns: int
    east: float
    north: float
    psi: float
    v: float
    source: str


def truth_key(vehicle: str) -> str:
    return f"sim/{vehicle}/truth"


def _stop_event() -> threading.Event:
    stop = threading.Event()

    def handler(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _params(args: argparse.Namespace) -> ModelParams:
    return ModelParams(A=args.A, B=args.B, T=args.T, eps=args.eps)


def run_vehicle(args: argparse.Namespace) -> int:
    plan = load_plan(args.plan)
    params = _params(args)
    vehicle = make_vehicle(
        args.kind,
        plan.start_pose,
        params,
        seed=args.seed,
        start_ns=time.monotonic_ns(),
        vehicle_id=args.vehicle,
    )
    names = keys(args.prefix, args.vehicle)
    session = zenoh.open(session_config(mode=args.mode, connect=[args.connect]))
    decoder = msgspec.msgpack.Decoder(Command)
    encoder = msgspec.msgpack.Encoder()
    lock = threading.Lock()
    stop = _stop_event()

    def on_command(sample: zenoh.Sample) -> None:
        try:
            command = decoder.decode(sample.payload.to_bytes())
        except msgspec.DecodeError:
            return  # the actuator side ignores what it cannot read (and brakes on expiry)
        if command.vehicle != args.vehicle:
            return
        with lock:
            vehicle.advance_to(max(vehicle.time_ns, time.monotonic_ns()))
            vehicle.apply(command)

    subscriber = session.declare_subscriber(names["command"], on_command)
    state_pub = session.declare_publisher(names["state"])
    truth_pub = session.declare_publisher(truth_key(args.vehicle))
    period_ns = round(args.sensor_period * 1e9)
    next_ns = time.monotonic_ns()
    seq = 0
    try:
        while not stop.is_set():
            next_ns += period_ns
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                stop.wait(delay)
            with lock:
                vehicle.advance_to(max(vehicle.time_ns, time.monotonic_ns()))
                seq += 1
                sample = vehicle.sense(seq, time.time_ns())
                truth = vehicle.truth()
            state_pub.put(encoder.encode(sample))
            truth_pub.put(
                encoder.encode(
                    Truth(
                        mono_ns=vehicle.time_ns,
                        east=truth.east,
                        north=truth.north,
                        psi=truth.psi,
                        v=truth.v,
                        source=truth.actuation,
                    )
                )
            )
    finally:
        subscriber.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    return 0


def run_controller(args: argparse.Namespace) -> int:
    plan = load_plan(args.plan)
    params = _params(args)
    controller = make_controller(
        args.controller, plan, params, seed=args.seed, vehicle_id=args.vehicle
    )
    names = keys(args.prefix, args.vehicle)
    session = zenoh.open(session_config(mode=args.mode, connect=[args.connect]))
    decoder = msgspec.msgpack.Decoder(StateSample)
    encoder = msgspec.msgpack.Encoder()
    latest: list[StateSample] = []
    lock = threading.Lock()
    stop = _stop_event()

    def on_state(sample: zenoh.Sample) -> None:
        try:
            state = decoder.decode(sample.payload.to_bytes())
        except msgspec.DecodeError:
            return
        with lock:
            latest[:] = [state]

    subscriber = session.declare_subscriber(names["state"], on_state)
    setpoint_pub = session.declare_publisher(names["setpoint"], express=True)
    period_ns = round(args.control_period * 1e9)
    next_ns = time.monotonic_ns()
    try:
        while not stop.is_set():
            next_ns += period_ns
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                stop.wait(delay)
            with lock:
                state = latest[0] if latest else None
            if state is None:
                continue
            controller.observe(state)
            setpoint = controller.propose(state, time.time_ns())
            setpoint_pub.put(encoder.encode(setpoint))
    finally:
        subscriber.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m roverguard.sim.zenoh_nodes", description=__doc__)
    p.add_argument("role", choices=["vehicle", "controller"])
    p.add_argument("--connect", required=True, help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--plan", required=True, help="plan file (already time-scaled if scaling)")
    p.add_argument("--vehicle", default="rover1")
    p.add_argument("--mode", default="client", choices=["client", "peer"], help="Zenoh mode")
    p.add_argument("--prefix", default="roverguard")
    p.add_argument("--kind", default="ideal", choices=["ideal", "bicycle"])
    p.add_argument("--controller", default="PD1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--A", type=float, default=3.5)
    p.add_argument("--B", type=float, default=1.5)
    p.add_argument("--T", type=float, default=0.1)
    p.add_argument("--eps", type=float, default=1.0)
    p.add_argument("--sensor-period", type=float, default=0.02)
    p.add_argument("--control-period", type=float, default=0.05)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return run_vehicle(args) if args.role == "vehicle" else run_controller(args)


if __name__ == "__main__":
    sys.exit(main())
