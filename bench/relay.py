"""A plain relay: the gateway's transport path without the gateway (bench/gateway.py's (b)).

    python -m bench.relay --listen tcp/127.0.0.1:PORT [--vehicle rover1] [--prefix roverguard]
    python -m bench.relay --mavlink-in udpin:127.0.0.1:P --mavlink-out udpout:127.0.0.1:Q

Subscribes ``<prefix>/<vehicle>/setpoint``, decodes each msgpack ``Setpoint`` and
republishes it, unchecked, as a ``Command`` (``setpoint_seq`` = the setpoint's seq) on
``<prefix>/<vehicle>/command`` -- express, REAL_TIME, congestion BLOCK, exactly as the
gateway's Zenoh bridge publishes. Same libraries (zenoh, msgspec), same process shape
(a separate process, callbacks on Zenoh's threads, one lock around the hand-off), but no
engine, no monitor and no log. Prints ``ready`` on stdout once declared; SIGTERM or
SIGINT stops it cleanly.

MAVLink mode (``--mavlink-in`` / ``--mavlink-out``): two pymavlink connections, as the
gateway's MAVLink bridge opens them (ardupilotmega dialect, MAVLink 2), one receive
thread each on ``recv_match(blocking=True, timeout=0.05)``: every
SET_POSITION_TARGET_LOCAL_NED read on the in link is written to the out link unchanged
(its frame bytes as received), nothing checked, anything else dropped; everything read
on the out link (the vehicle's heartbeats and state) is written back to the in link, as
the gateway relays the vehicle's traffic to its controller -- the same transport work
in both directions, without the gateway.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import keys, session_config
from roverguard.schemas.messages import Command, Setpoint

VALID_NS = 100_000_000  # commands valid for T = 0.1 s, as the gateway's


class Relay:
    """Setpoint in, Command out, nothing checked."""

    def __init__(self, session: zenoh.Session, prefix: str, vehicle: str) -> None:
        self.vehicle = vehicle
        self.keys = keys(prefix, vehicle)
        self._decoder = msgspec.msgpack.Decoder(Setpoint)
        self._encoder = msgspec.msgpack.Encoder()
        self._lock = threading.Lock()
        self._seq = 0
        self.relayed = 0
        self.malformed = 0
        self._pub: Any = session.declare_publisher(
            self.keys["command"],
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._sub: Any = session.declare_subscriber(self.keys["setpoint"], self._on_setpoint)

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            setpoint = self._decoder.decode(raw)
        except (msgspec.ValidationError, msgspec.DecodeError):
            self.malformed += 1
            return
        with self._lock:
            self._seq += 1
            mono = time.monotonic_ns()
            command = Command(
                vehicle=setpoint.vehicle,
                seq=self._seq,
                decision_seq=self._seq,
                source="accepted",
                reason="relayed",
                waypoint=setpoint.waypoint,
                k=setpoint.k,
                a=setpoint.a,
                v_target=0.0,
                decided_ns=mono,
                valid_until_ns=mono + VALID_NS,
                valid_until_wall_ns=time.time_ns() + VALID_NS,
                setpoint_seq=setpoint.seq,
            )
            self._pub.put(self._encoder.encode(command))
            self.relayed += 1

    def close(self) -> None:
        for entity in (self._sub, self._pub):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()


class MavlinkRelay:
    """SET_POSITION_TARGET_LOCAL_NED in on one pymavlink link, out unchanged on the other."""

    def __init__(self, link_in: str, link_out: str) -> None:
        from roverguard.adapters.mavlink_bridge import open_link

        self.link_in = open_link(link_in, source_system=240, source_component=191)
        self.link_out = open_link(link_out, source_system=240, source_component=191)
        self.relayed = 0
        self.dropped = 0
        self.relayed_back = 0
        self._in_lock = threading.Lock()  # link_in is written by the back thread
        self._out_lock = threading.Lock()

    def run(self, stop: threading.Event) -> None:
        back = threading.Thread(target=self._run_back, args=(stop,), daemon=True)
        back.start()
        link_in, link_out = self.link_in, self.link_out
        try:
            while not stop.is_set():
                try:
                    msg = link_in.recv_match(blocking=True, timeout=0.05)
                except (OSError, ValueError):
                    if stop.is_set():
                        break
                    raise
                if msg is None:
                    continue
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    with self._out_lock:
                        link_out.write(msg.get_msgbuf())
                    self.relayed += 1
                else:
                    self.dropped += 1
        finally:
            stop.set()
            back.join(timeout=2.0)

    def _run_back(self, stop: threading.Event) -> None:
        link_in, link_out = self.link_in, self.link_out
        while not stop.is_set():
            try:
                msg = link_out.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                return
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            with self._in_lock:
                link_in.write(msg.get_msgbuf())
            self.relayed_back += 1

    def close(self) -> None:
        for link in (self.link_in, self.link_out):
            with contextlib.suppress(OSError):
                link.close()


def main_mavlink(link_in: str, link_out: str, stop: threading.Event) -> int:
    relay = MavlinkRelay(link_in, link_out)
    print("ready", flush=True)
    try:
        relay.run(stop)
    finally:
        relay.close()
    print(
        f"relayed {relay.relayed} dropped {relay.dropped} relayed back {relay.relayed_back}",
        file=sys.stderr,
        flush=True,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mavlink-in", help="MAVLink mode: pymavlink connection to read")
    parser.add_argument("--mavlink-out", help="MAVLink mode: pymavlink connection to write")
    parser.add_argument("--listen", action="append", default=[], help="endpoint to listen on")
    parser.add_argument("--connect", action="append", default=[], help="endpoint to connect to")
    parser.add_argument("--mode", default="peer", choices=["peer", "client"])
    parser.add_argument("--vehicle", default="rover1")
    parser.add_argument("--prefix", default="roverguard")
    args = parser.parse_args(argv)

    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if args.mavlink_in or args.mavlink_out:
        if not (args.mavlink_in and args.mavlink_out):
            parser.error("MAVLink mode needs both --mavlink-in and --mavlink-out")
        return main_mavlink(args.mavlink_in, args.mavlink_out, stop)
    session = zenoh.open(session_config(mode=args.mode, connect=args.connect, listen=args.listen))
    relay = Relay(session, args.prefix, args.vehicle)
    print("ready", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        relay.close()
        session.close()  # type: ignore[no-untyped-call]
    print(f"relayed {relay.relayed} malformed {relay.malformed}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
