"""Networked simulation nodes over Zenoh: a simulated vehicle and an untrusted controller,
each its own process, with the gateway between them.

    python -m roverguard.sim.zenoh_nodes vehicle    --connect tcp/127.0.0.1:7447 --plan P
    python -m roverguard.sim.zenoh_nodes controller --connect tcp/127.0.0.1:7447 --plan P

The vehicle publishes ``StateSample`` on ``<prefix>/<vehicle>/state`` (sensing, trusted),
consumes ``Command`` on ``<prefix>/<vehicle>/command`` (the actuator side) and publishes
its ground truth on ``sim/<vehicle>/truth`` (every ``--truth-period``) and each command
as its actuators received it on ``sim/<vehicle>/actuated``, for safety checks on ground
truth (the demo; ``roverguard.sim.ground_truth.judge``). Sensing faults for adversarial
tests: ``--stamp-ahead-s`` (the sensor's clock ahead), ``--state-delay-s`` (transport
delay), ``--sensing-gap START DURATION`` (states lost). The controller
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
import sys
import threading
import time
from collections import deque

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import keys, session_config
from roverguard.gateway.plan import load_plan
from roverguard.schemas.messages import Command, StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim.controllers import make_controller
from roverguard.sim.ground_truth import ContractSettings
from roverguard.sim.lifecycle import add_gap_option, stop_on_signals
from roverguard.sim.vehicles import VEHICLE_KINDS, make_vehicle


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


def _params(args: argparse.Namespace) -> ModelParams:
    return ModelParams(A=args.A, B=args.B, T=args.T, eps=args.eps)


def actuated_key(vehicle: str) -> str:
    return f"sim/{vehicle}/actuated"


class Actuated(msgspec.Struct, frozen=True):
    """A command as the vehicle's actuators received it (for ground-truth judges):
    receipt on the host's monotonic clock, and the command."""

    mono_ns: int
    command: Command


def _in_gap(args: argparse.Namespace, first_command_ns: int | None, now_ns: int) -> bool:
    """Whether sensing is lost now (``--sensing-gap START DURATION``, seconds after the
    first command)."""
    if args.sensing_gap is None or first_command_ns is None:
        return False
    start_s: float = args.sensing_gap[0]
    duration_s: float = args.sensing_gap[1]
    since_s = (now_ns - first_command_ns) / 1e9
    return start_s <= since_s < start_s + duration_s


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
        contract=ContractSettings(follow=args.contract_follow),
    )
    names = keys(args.prefix, args.vehicle)
    session = zenoh.open(session_config(mode=args.mode, connect=args.connect))
    decoder = msgspec.msgpack.Decoder(Command)
    encoder = msgspec.msgpack.Encoder()
    lock = threading.Lock()
    stop = stop_on_signals()
    first_command_ns: list[int] = []
    actuated: list[Actuated] = []

    def on_command(sample: zenoh.Sample) -> None:
        try:
            command = decoder.decode(sample.payload.to_bytes())
        except msgspec.DecodeError:
            return  # the actuator side ignores what it cannot read (and brakes on expiry)
        if command.vehicle != args.vehicle:
            return
        with lock:
            now = max(vehicle.time_ns, time.monotonic_ns())
            vehicle.advance_to(now)
            vehicle.apply(command)
            if not first_command_ns:
                first_command_ns.append(now)
            actuated.append(Actuated(now, command))

    subscriber = session.declare_subscriber(names["command"], on_command)
    state_pub = session.declare_publisher(names["state"])
    truth_pub = session.declare_publisher(truth_key(args.vehicle))
    actuated_pub = session.declare_publisher(actuated_key(args.vehicle))
    period_ns = round(args.sensor_period * 1e9)
    truth_every_ns = round((args.truth_period or args.sensor_period) * 1e9)
    stamp_ahead_ns = round(args.stamp_ahead_s * 1e9)
    delay_ns = round(args.state_delay_s * 1e9)
    delayed: deque[tuple[int, bytes]] = deque()  # (send at, state) in transport
    next_sense = next_truth = time.monotonic_ns()
    seq = 0
    try:
        while not stop.is_set():
            wake = min(next_sense, next_truth, delayed[0][0] if delayed else next_sense)
            delay = (wake - time.monotonic_ns()) / 1e9
            if delay > 0:
                stop.wait(delay)
            now = time.monotonic_ns()
            outgoing: list[bytes] = []
            with lock:
                vehicle.advance_to(max(vehicle.time_ns, now))
                if now >= next_sense:
                    next_sense += period_ns
                    if not _in_gap(args, first_command_ns[0] if first_command_ns else None, now):
                        seq += 1
                        sample = vehicle.sense(seq, time.time_ns() + stamp_ahead_ns)
                        delayed.append((now + delay_ns, encoder.encode(sample)))
                truth = vehicle.truth() if now >= next_truth else None
                if truth is not None:
                    next_truth += truth_every_ns
                received, actuated[:] = list(actuated), []
            while delayed and delayed[0][0] <= now:
                outgoing.append(delayed.popleft()[1])
            for payload in outgoing:
                state_pub.put(payload)
            for item in received:
                actuated_pub.put(encoder.encode(item))
            if truth is not None:
                truth_pub.put(
                    encoder.encode(
                        Truth(
                            mono_ns=truth.time_ns,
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
    session = zenoh.open(session_config(mode=args.mode, connect=args.connect))
    decoder = msgspec.msgpack.Decoder(StateSample)
    encoder = msgspec.msgpack.Encoder()
    latest: list[StateSample] = []
    lock = threading.Lock()
    stop = stop_on_signals()

    def on_state(sample: zenoh.Sample) -> None:
        try:
            state = decoder.decode(sample.payload.to_bytes())
        except msgspec.DecodeError:
            return
        with lock:
            latest[:] = [state]

    subscriber = session.declare_subscriber(args.state_key or names["state"], on_state)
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
    p.add_argument(
        "--connect",
        required=True,
        action="append",
        help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447 (repeat with --mode peer for several)",
    )
    p.add_argument(
        "--state-key",
        default=None,
        help="controller: read the state here instead of <prefix>/<vehicle>/state (the "
        "PX4 emulator's simulated sensing, sim/<vehicle>/sensed)",
    )
    p.add_argument("--plan", required=True, help="plan file (already time-scaled if scaling)")
    p.add_argument("--vehicle", default="rover1")
    p.add_argument("--mode", default="client", choices=["client", "peer"], help="Zenoh mode")
    p.add_argument("--prefix", default="roverguard")
    p.add_argument("--kind", default="ideal", choices=list(VEHICLE_KINDS))
    p.add_argument(
        "--contract-follow",
        default="profile",
        choices=["profile", "acceleration"],
        help="kind contract: the command's speed profile (the contract) or its a applied "
        "to the vehicle's own speed",
    )
    p.add_argument("--controller", default="PD1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--A", type=float, default=3.5)
    p.add_argument("--B", type=float, default=1.5)
    p.add_argument("--T", type=float, default=0.1)
    p.add_argument("--eps", type=float, default=1.0)
    p.add_argument("--sensor-period", type=float, default=0.02)
    p.add_argument("--control-period", type=float, default=0.05)
    # Ground truth and sensing faults (tests/test_e2e_adversarial.py).
    p.add_argument(
        "--truth-period", type=float, default=None, help="truth every S s (default: sensor period)"
    )
    p.add_argument(
        "--stamp-ahead-s", type=float, default=0.0, help="the sensor clock runs this far ahead"
    )
    p.add_argument(
        "--state-delay-s", type=float, default=0.0, help="states are published this late"
    )
    add_gap_option(
        p, "--sensing-gap", "no states for DURATION s from START s after the first command"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return run_vehicle(args) if args.role == "vehicle" else run_controller(args)


if __name__ == "__main__":
    sys.exit(main())
