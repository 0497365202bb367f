"""A Zenoh peer process for tests/test_gateway_process.py: the controller and the
actuator side of a gateway on one session, as a process a test can kill -9.

    python tests/zenoh_peer.py --listen tcp/127.0.0.1:P   (a router the gateway joins)
    python tests/zenoh_peer.py --connect tcp/127.0.0.1:P  (a client of a gateway router)

Publishes a state (straight east at 2 m/s) and a setpoint (a = 0.1) every 20 ms, takes
the gateway's commands, prints "commands N" on stdout every 0.1 s and "fallback REASON"
for every fallback command it receives."""

from __future__ import annotations

import argparse
import sys
import time

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.schemas.messages import Command, Setpoint, StateSample


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--listen", default="")
    parser.add_argument("--connect", default="")
    parser.add_argument("--vehicle", default="rover1")
    parser.add_argument("--waypoint", default="s_mid")
    args = parser.parse_args()
    if args.listen:
        conf = session_config(mode="router", listen=[args.listen])
    else:
        conf = session_config(mode="client", connect=[args.connect])
    session = zenoh.open(conf)
    prefix = f"roverguard/{args.vehicle}"
    state_pub = session.declare_publisher(f"{prefix}/state")
    setpoint_pub = session.declare_publisher(f"{prefix}/setpoint")
    received = [0]
    decode = msgspec.msgpack.Decoder(Command).decode

    def on_command(sample: zenoh.Sample) -> None:
        received[0] += 1
        command = decode(sample.payload.to_bytes())
        if command.source == "fallback":
            print(f"fallback {command.reason}", flush=True)

    session.declare_subscriber(f"{prefix}/command", on_command)
    enc = msgspec.msgpack.Encoder()
    east, seq, last_print = 30.0, 0, 0.0
    while True:
        seq += 1
        east += 0.04
        now = time.time_ns()
        state_pub.put(
            enc.encode(
                StateSample(
                    vehicle=args.vehicle,
                    seq=seq,
                    stamp_ns=now,
                    east=east,
                    north=0.0,
                    psi=0.0,
                    v=2.0,
                )
            )
        )
        seq += 1
        setpoint_pub.put(
            enc.encode(
                Setpoint(
                    vehicle=args.vehicle,
                    seq=seq,
                    stamp_ns=time.time_ns(),
                    waypoint=args.waypoint,
                    k=0.0,
                    a=0.1,
                )
            )
        )
        if time.monotonic() - last_print >= 0.1:
            last_print = time.monotonic()
            print(f"commands {received[0]}", flush=True)
        time.sleep(0.02)


if __name__ == "__main__":
    sys.exit(main())
