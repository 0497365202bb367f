"""The MAVLink bridge's own cost per setpoint and per state, in-process (no sockets).

    python -m bench.mavlink_path [--calls 20000] [--batches 15]

Drives ``MavlinkBridge`` of whichever ``roverguard`` is on the path (run it with two
trees' PYTHONPATHs in turn, interleaved, to compare versions; ``--compare OLD_TREE``
does so: it re-runs itself under the shadow tree given by ``--new-tree`` and the old
one, alternating, and prints paired medians) on fake links: the vehicle link keeps
nothing, the gateway port answers a setpoint at once with a command prepared
beforehand (its ``send_command``), so what is timed is the adapter alone:

* ``send_command``: one accepted command in force, the sensed speed known;
* ``controller_setpoint``: ``_on_controller_message`` on a parsed
  SET_POSITION_TARGET_LOCAL_NED (route, map, Setpoint, the port, the command out);
* ``read_setpoint``: the same from the datagram (``_read``: pymavlink's parser, CRC);
* ``vehicle_attitude`` / ``vehicle_position``: ``_on_vehicle_message`` on an ATTITUDE
  and the LOCAL_POSITION_NED paired with it (relay to the controller, the re-send of
  the command in force, the state to the port) -- after a TIMESYNC round trip where
  the bridge has one.

Per batch the median of ``--calls`` calls (perf_counter_ns); the figure is the median
over batches (us). Figures compare only side by side, on the same machine, interleaved.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MS = 1_000_000


class NullLink:
    """A link that drops what is written to it; ``recv`` returns the queued datagram."""

    fd = None
    first_byte = False

    def __init__(self) -> None:
        self.datagram = b""
        self.mav: Any = None

    def write(self, buf: bytes) -> None:
        return None

    def recv(self) -> bytes:
        return self.datagram

    def close(self) -> None:
        return None


def _command(bridge: Any, now: int, setpoint_seq: int | None) -> Any:
    from roverguard.schemas.messages import Command

    fields = {
        "vehicle": "r1",
        "seq": 1,
        "decision_seq": 1,
        "source": "accepted",
        "reason": "ok",
        "waypoint": "b",
        "k": 0.05,
        "a": 0.1,
        "v_target": 2.01,
        "decided_ns": now,
        "valid_until_ns": now + 10**15,
        "valid_until_wall_ns": now + 10**15,
        "setpoint_seq": setpoint_seq,
        "v_basis": 2.0,
    }
    return Command(**{k: v for k, v in fields.items() if k in Command.__struct_fields__})


class AnsweringPort:
    """A gateway port that answers each setpoint with a prepared command at once."""

    def __init__(self, bridge: Any) -> None:
        from roverguard.schemas.messages import StateSample

        self.bridge = bridge
        self.state = StateSample(
            vehicle="r1", seq=1, stamp_ns=time.time_ns(), east=0, north=0, psi=0, v=2.0
        )
        self.commands: dict[int, Any] = {}
        self.setpoints = 0
        self.states = 0
        self.malformed: list[str] = []

    def on_setpoint(self, setpoint: Any, *, transport: str, raw: bytes | None = None) -> None:
        self.setpoints += 1
        command = self.commands.get(setpoint.seq)
        if command is None:
            command = _command(self.bridge, time.monotonic_ns(), setpoint.seq)
        self.bridge.send_command(command)

    def on_malformed_setpoint(
        self, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        self.malformed.append(error)

    def on_rejected_input(
        self, channel: str, error: str, *, transport: str, raw: bytes | None = None
    ) -> None:
        self.malformed.append(error)

    def on_state(self, sample: Any, *, transport: str) -> None:
        self.states += 1

    def latest_state(self) -> Any:
        return self.state

    def current_waypoint(self) -> str:
        return "b"


def _bridge() -> tuple[Any, AnsweringPort, NullLink, NullLink]:
    from roverguard.adapters.mavlink_bridge import MavlinkBridge, _Writer
    from roverguard.schemas.config import EngineConfig
    from roverguard.schemas.mavlink import MavlinkConfig
    from roverguard.schemas.model import ModelParams

    params = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
    cfg = MavlinkConfig(
        controller="udpin:127.0.0.1:0", vehicle="udpout:127.0.0.1:9", vehicle_system_id=1
    )
    engine_fields = {"vehicle": "r1", "params": params, "speed_cap_mps": cfg.wp_speed}
    engine = EngineConfig(
        **{k: v for k, v in engine_fields.items() if k in EngineConfig.__struct_fields__}
    )
    bridge = MavlinkBridge(cfg, engine)
    vehicle, controller = NullLink(), NullLink()
    controller.mav = mavlink2.MAVLink(None)
    bridge._vehicle = vehicle
    bridge._controller = controller
    bridge._gateway_mav = mavlink2.MAVLink(_Writer(vehicle), srcSystem=240, srcComponent=191)
    port = AnsweringPort(bridge)
    bridge._port = port
    return bridge, port, vehicle, controller


def _parsed(msg: Any, system: int, component: int) -> tuple[bytes, Any]:
    buf = bytes(msg.pack(mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)))
    parsed = mavlink2.MAVLink(None).parse_buffer(buf)
    assert parsed
    return buf, parsed[0]


GAP_S = 0.0
"""``--gap-us``: sleep between calls, as a 1 kHz stream does (the machine's other work
then runs between them, and each call starts with colder caches, as in a gateway)."""


def _median_us(fn: Callable[[], object], calls: int) -> float:
    clock = time.perf_counter_ns
    times = []
    gap = GAP_S
    for _ in range(calls):
        if gap:
            time.sleep(gap)
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times) / 1e3


def measure(calls: int, batches: int) -> dict[str, float]:
    bridge, port, vehicle, controller = _bridge()
    now = time.monotonic_ns()
    # Vehicle time, where the bridge has it: one TIMESYNC round trip answered at once.
    if hasattr(bridge, "_clock") and hasattr(bridge, "_send_timesync"):
        sent: list[bytes] = []
        vehicle.write = sent.append  # type: ignore[method-assign]
        bridge._send_timesync(now)
        vehicle.write = NullLink.write.__get__(vehicle)  # type: ignore[method-assign]
        request = mavlink2.MAVLink(None).parse_buffer(b"".join(sent))[0]
        boot_ns = time.monotonic_ns() - 5_000_000_000
        _, answer = _parsed(mavlink2.MAVLink_timesync_message(boot_ns, request.ts1), 1, 1)
        bridge._on_vehicle_message(answer)
    # The ArduPilot profile's HEARTBEAT and parameters (as bench.gateway's vehicle
    # answers them), where the bridge has a profile.
    if hasattr(bridge, "_profile"):
        heartbeat = mavlink2.MAVLink_heartbeat_message(10, 3, 129, 15, 4, 3)
        bridge._on_vehicle_message(_parsed(heartbeat, 1, 1)[1])
        values = {
            "WP_SPEED": bridge.config.wp_speed,
            "ATC_STR_RAT_MAX": 0.0,
            "ATC_STR_ACC_MAX": 0.0,
            "ATC_TURN_MAX_G": 10.0,
            "ATC_ACCEL_MAX": 0.0,
            "ATC_DECEL_MAX": 0.0,
        }
        for name, value in values.items():
            reply = mavlink2.MAVLink_param_value_message(name.encode(), value, 9, 6, 65535)
            bridge._on_vehicle_message(_parsed(reply, 1, 1)[1])
        if bridge._profile.refusal is not None:
            raise SystemExit(f"profile refuses: {bridge._profile.refusal}")
    bridge._v_sensed = 2.0
    bridge._v_sensed_ns = now
    command = _command(bridge, now, None)
    # The port's answers, made beforehand (what is timed is the bridge, not the harness).
    port.commands = {seq: _command(bridge, now, seq) for seq in range(1, 2 * calls * batches + 2)}
    setpoint_msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        12345, 1, 1, 8, 1479, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, -0.1
    )
    datagram, parsed_setpoint = _parsed(setpoint_msg, 255, 190)

    def send() -> None:
        bridge.send_command(command)

    def on_controller() -> None:
        bridge._on_controller_message(parsed_setpoint)

    def read_setpoint() -> None:
        controller.datagram = datagram
        for msg in bridge._read(controller, bridge._controller_counters) or ():
            bridge._on_controller_message(msg)
        controller.datagram = b""  # nothing waiting when a state asks (its burst)

    boot0_ns = time.monotonic_ns() - 5_000_000_000  # the fake vehicle's boot (as above)
    last_ms = [0]

    def attitude_then_position() -> tuple[Any, Any]:
        """A new pair measured 1 ms ago (waits for the vehicle's next ms: the bridge
        pairs by time_boot_ms and rejects a state stamped in the future)."""
        while (time.monotonic_ns() - boot0_ns) // MS - 1 <= last_ms[0]:
            time.sleep(0.0002)
        last_ms[0] = boot_ms = (time.monotonic_ns() - boot0_ns) // MS - 1
        _, att = _parsed(mavlink2.MAVLink_attitude_message(boot_ms, 0, 0, 1.5, 0, 0, 0), 1, 1)
        position = mavlink2.MAVLink_local_position_ned_message(boot_ms, 1.0, 2.0, 0, 0.1, 2.0, 0)
        _, pos = _parsed(position, 1, 1)
        return att, pos

    results: dict[str, list[float]] = {
        "send_command": [],
        "controller_setpoint": [],
        "read_setpoint": [],
        "vehicle_attitude": [],
        "vehicle_position": [],
    }
    clock = time.perf_counter_ns
    for _ in range(batches):
        results["send_command"].append(_median_us(send, calls))
        results["controller_setpoint"].append(_median_us(on_controller, calls))
        results["read_setpoint"].append(_median_us(read_setpoint, calls))
        att_times, pos_times = [], []
        for _ in range(max(1, calls // 4)):
            att, pos = attitude_then_position()
            if GAP_S:
                time.sleep(GAP_S)
            t0 = clock()
            bridge._on_vehicle_message(att)
            t1 = clock()
            bridge._on_vehicle_message(pos)
            t2 = clock()
            att_times.append(t1 - t0)
            pos_times.append(t2 - t1)
        results["vehicle_attitude"].append(statistics.median(att_times) / 1e3)
        results["vehicle_position"].append(statistics.median(pos_times) / 1e3)
    if port.malformed:
        raise SystemExit(f"unexpected malformed/rejected: {port.malformed[:3]}")
    if port.states == 0 and hasattr(bridge, "_clock"):
        raise SystemExit("no state reached the port")
    return {name: statistics.median(values) for name, values in results.items()}


def compare(
    new_tree: str, old_tree: str, rounds: int, calls: int, batches: int, gap_us: float
) -> None:
    """Alternate runs of this module under the two trees; paired medians."""
    runs: dict[str, list[dict[str, float]]] = {"new": [], "old": []}
    for i in range(rounds):
        order = [("new", new_tree), ("old", old_tree)]
        if i % 2:
            order.reverse()
        for label, tree in order:
            env = dict(os.environ, PYTHONPATH=f"{tree}:{os.getcwd()}")
            out = subprocess.run(
                [sys.executable, "-m", "bench.mavlink_path", "--calls", str(calls),
                 "--batches", str(batches), "--gap-us", str(gap_us), "--json"],
                env=env, check=True, capture_output=True, text=True,
            ).stdout  # fmt: skip
            runs[label].append(json.loads(out))
    names = list(runs["new"][0])
    print(f"{'us (median)':22} {'old':>8} {'new':>8} {'new/old':>8}")
    for name in names:
        if name not in runs["old"][0]:
            continue
        old = statistics.median(r[name] for r in runs["old"])
        new = statistics.median(r[name] for r in runs["new"])
        ratios = statistics.median(
            n[name] / o[name] for n, o in zip(runs["new"], runs["old"], strict=True)
        )
        print(f"{name:22} {old:8.2f} {new:8.2f} {ratios:8.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--batches", type=int, default=7)
    parser.add_argument("--json", action="store_true", help="one JSON object of medians")
    parser.add_argument("--compare", metavar="OLD_TREE", help="alternate with this tree")
    parser.add_argument(
        "--new-tree", default=None, help="the tree to compare (default: PYTHONPATH's first)"
    )
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--gap-us", type=float, default=0.0, help="sleep between calls")
    args = parser.parse_args()
    global GAP_S
    GAP_S = args.gap_us / 1e6
    if args.compare:
        new_tree = args.new_tree or os.environ.get("PYTHONPATH", "").split(":")[0]
        compare(new_tree, args.compare, args.rounds, args.calls, args.batches, args.gap_us)
        return
    medians = measure(args.calls, args.batches)
    if args.json:
        print(json.dumps(medians))
        return
    for name, value in medians.items():
        print(f"{name:22} {value:8.2f} us")


if __name__ == "__main__":
    main()
