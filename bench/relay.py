"""A plain relay: the gateway's transport path without the gateway (bench/gateway.py's (b)).

    python -m bench.relay --listen tcp/127.0.0.1:PORT [--vehicle rover1] [--prefix roverguard]
    python -m bench.relay --mavlink-in udpin:127.0.0.1:P --mavlink-out udpout:127.0.0.1:Q

The gateway's own Zenoh bridge (adapters/zenoh_bridge.py ``ZenohBridge``: its session
config -- scouting off, the command queue's depth and drop wait -- its subscriptions,
decode and size checks, its command publisher -- express, REAL_TIME, congestion DROP --
and its codec) with a port that republishes each ``Setpoint``, unchecked, as a
``Command`` (``setpoint_seq`` = the setpoint's seq) through the bridge's
``send_command``, under one lock as the gateway sends under its decision lock. So the
relay publishes exactly as the gateway does, by construction, and receives what it
receives (states too); what it lacks is the engine, the monitor and the log. Prints
``ready`` on stdout once declared; SIGTERM or SIGINT stops it cleanly.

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
from collections.abc import Iterator
from types import FrameType
from typing import Any

from roverguard.adapters.zenoh_bridge import ZenohBridge
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.schemas.zenoh import ZenohConfig

VALID_NS = 100_000_000  # commands valid for T = 0.1 s, as the gateway's


class Relay:
    """Setpoint in, Command out, nothing checked: the gateway's port (adapters/base.py
    ``GatewayPort``) on the gateway's Zenoh bridge, without the engine."""

    def __init__(self, config: ZenohConfig, vehicle: str) -> None:
        self.vehicle = vehicle
        self._lock = threading.Lock()
        self._seq = 0
        self.relayed = 0
        self.malformed = 0
        self.states = 0
        self._latest: StateSample | None = None
        self.bridge = ZenohBridge(config, vehicle)
        self.bridge.start(self)

    # -- GatewayPort ------------------------------------------------------------------
    def on_setpoint(self, setpoint: Setpoint, *, transport: str, raw: bytes | None = None) -> None:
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
            self.bridge.send_command(command)
            self.relayed += 1

    def on_malformed_setpoint(
        self, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        self.malformed += 1

    def on_state(self, sample: StateSample, *, transport: str) -> None:
        with self._lock:
            self._latest = sample
            self.states += 1

    def on_rejected_input(
        self, channel: str, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        self.malformed += 1

    def latest_state(self) -> StateSample | None:
        return self._latest

    def current_waypoint(self) -> str:
        return ""

    def status(self) -> Status:
        relayed = self.relayed  # every setpoint passes: each is a decision, accepted
        return Status(
            vehicle=self.vehicle, healthy=True, state="relay", decisions=relayed,
            accepted=relayed, fallbacks=0, rejected_setpoints=0, malformed=self.malformed,
            plant_failures=0, current_waypoint="", waypoints_reached=0, config_hash="",
        )  # fmt: skip

    def close(self) -> None:
        self.bridge.close()


def _frames(link: Any, stop: threading.Event, *, quiet_errors: bool) -> Iterator[Any]:
    """The frames ``link`` receives until ``stop`` is set. A link error ends them once
    ``stop`` is set (the link was closed under the reader) or if ``quiet_errors``;
    otherwise it is raised."""
    while not stop.is_set():
        try:
            msg = link.recv_match(blocking=True, timeout=0.05)
        except (OSError, ValueError):
            if stop.is_set() or quiet_errors:
                return
            raise
        if msg is not None:
            yield msg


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
        try:
            for msg in _frames(self.link_in, stop, quiet_errors=False):
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    with self._out_lock:
                        self.link_out.write(msg.get_msgbuf())
                    self.relayed += 1
                else:
                    self.dropped += 1
        finally:
            stop.set()
            back.join(timeout=2.0)

    def _run_back(self, stop: threading.Event) -> None:
        for msg in _frames(self.link_out, stop, quiet_errors=True):
            if msg.get_type() == "BAD_DATA":
                continue
            with self._in_lock:
                self.link_in.write(msg.get_msgbuf())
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
    config = ZenohConfig(
        mode=args.mode, connect=args.connect, listen=args.listen, prefix=args.prefix
    )
    relay = Relay(config, args.vehicle)
    print("ready", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        relay.close()
    print(
        f"relayed {relay.relayed} malformed {relay.malformed} states {relay.states}",
        file=sys.stderr,
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
