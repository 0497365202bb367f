"""Real MAVLink peers around the gateway (the process ``roverguard gateway`` builds:
service.build with its decision log), on 127.0.0.1 with free ports picked at run time:

- MAVSDK-Python (``pip install mavsdk``, the native binding, v4) as the untrusted
  controller: sim/mavsdk_offboard.py, which never heard of roverguard, connects to the
  gateway's controller link as to a rover (ArduPilot Rover: MAVSDK's offboard is its
  GUIDED), arms, starts offboard, streams velocity setpoints (some far too tight a
  turn), stops offboard, disarms; against a PX4 rover the gateway refuses (PX4 steers
  to the velocity's bearing, adapters/px4_mavlink.py): offboard start is denied;
- MAVProxy (``pip install mavproxy``) as a router between the gateway's vehicle link and
  the vehicle emulator, with a scripted pymavlink offboard client, both links signed.

Each test: the run completes, the log audits clean (roverguard.audit), every
setpoint that violates the monitor was answered by the fallback, and every setpoint the
vehicle got came from the gateway within the model's curvature bound. Every process a
test starts is stopped by the test (by pid, as its ExitStack unwinds).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from gatewaytoml import engine_toml
from mcaputil import logged_decisions
from netutil import stop
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.mavlink_bridge import MavlinkBridge
from roverguard.adapters.mavlink_mapping import profile_speed
from roverguard.audit.run import audit
from roverguard.gateway.service import Service, build
from roverguard.schemas.messages import Command
from roverguard.schemas.records import DecisionRecord
from roverguard.sim.mavlink_vehicle import PX4_HOLD, MavlinkVehicle
from test_mavlink_bridge import CLIENT_SYSID, PARAMS, Client, velocity, wait_for

pytestmark = [pytest.mark.network, pytest.mark.slow]

GATEWAY_SYSID = 240
KEY = bytes(range(7, 39))
VEHICLE_KEY = bytes(range(50, 82))
# State and setpoint ages generous for a loaded 2-core machine (setpoints are stamped at
# receipt; the state comes at 50 Hz).
ENGINE_LIMITS = (
    "max_setpoint_age_s = 0.2\n"
    "max_clock_skew_s = 0.05\n"
    "max_state_age_s = 0.2\n"
    "speed_cap_mps = 2.0\n"
)

PLAN = """
name = "line"
start = "a"
waypoints = [
  { id = "a", east = 0.0, north = 0.0, vl = 0.0, vh = 5.0 },
  { id = "b", east = 100.0, north = 0.0, vl = 0.0, vh = 5.0 },
]
segments = [{ kind = "line", from = "a", to = "b" }]
"""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def write_config(tmp_path: Path, controller: str, vehicle: str, mavlink_extra: str = "") -> Path:
    (tmp_path / "plan.toml").write_text(PLAN)
    config = tmp_path / "gateway.toml"
    config.write_text(
        f"""
plan = "plan.toml"
tick_s = 0.002
{engine_toml(extra=ENGINE_LIMITS, params=PARAMS)}[log]
directory = "{tmp_path / "logs"}"
[mavlink]
controller = "{controller}"
vehicle = "{vehicle}"
max_attitude_age_s = 0.2
{mavlink_extra}
"""
    )
    return config


def bridge_of(service: Service) -> MavlinkBridge:
    return next(a for a in service.adapters if isinstance(a, MavlinkBridge))


def check_log(tmp_path: Path, vehicle: MavlinkVehicle) -> list[DecisionRecord]:
    """The log audits clean; monitor violations got the fallback; the vehicle got only
    the gateway's setpoints, each within the curvature bound |k| eps <= 1."""
    paths = sorted((tmp_path / "logs").glob("*.mcap"))
    assert paths, "no decision log"
    report = audit(paths)
    assert report.exit_code == 0, report
    decisions = logged_decisions(paths)
    setpoints = [d for d in decisions if d.kind == "setpoint" and d.setpoint is not None]
    unsafe = [d for d in setpoints if abs(d.setpoint.k) * PARAMS.eps > 1.0]  # type: ignore[union-attr]
    assert unsafe, "the unsafe setpoints never reached the gateway"
    for d in unsafe:
        assert d.outcome == "rejected" and "monitor" in d.reasons, d
        assert d.command is not None and d.command.source == "fallback"
    accepted = [d for d in setpoints if d.outcome == "accepted"]
    assert accepted, "no setpoint was accepted"
    assert decisions[-1].kind == "shutdown"
    received = vehicle.setpoints()
    assert received
    commands = [(d.decided_mono_ns, d.command) for d in decisions if d.command is not None]
    history = vehicle.history()
    for s in received:
        assert s.name == "SET_POSITION_TARGET_LOCAL_NED" and s.src_system == GATEWAY_SYSID
        assert executes_a_command(s, commands, history), s
    return decisions


WINDOW_NS = 300_000_000  # how long before its receipt a frame may have been sent
LEAD_NS = 10_000_000  # MavlinkConfig.command_lead_s's default
WP_SPEED = 2.0


def executes_a_command(
    s: Any, commands: list[tuple[int, Command]], history: list[tuple[int, Any, float, float]]
) -> bool:
    """Whether the setpoint ``s`` the vehicle got is a command in force as executed: the
    stop after one expired (speed 0, yaw rate 0), or its profile's speed at the send
    time plus the lead (capped at WP_SPEED) with the yaw rate -k v, v the vehicle's
    true speed shortly before (the bridge's last reading): direction and magnitude of
    the turn against what the gateway decided, not only |yaw rate|."""
    t = s.received_mono_ns
    vx, rate = s.fields["vx"], s.fields["yaw_rate"]
    speeds = [v for when, _, v, _ in history if t - WINDOW_NS <= when <= t]
    if not speeds:
        return False
    v_low, v_high = min(speeds), max(speeds)
    candidates = [c for decided, c in commands if t - WINDOW_NS <= decided <= t]
    if vx == 0.0 and rate == 0.0:
        return True  # a stop: the expired command's, or a profile at 0 with no speed
    for c in candidates:
        low = min(profile_speed(c, c.decided_ns + LEAD_NS, PARAMS.T), WP_SPEED)
        high = min(profile_speed(c, t + LEAD_NS, PARAMS.T), WP_SPEED)
        low, high = min(low, high), max(low, high)
        if not low - 1e-5 <= vx <= high + 1e-5:
            continue
        # MAVLink yaw rates are clockwise: k > 0 (left) is a negative rate.
        expected = sorted((-c.k * v_low, -c.k * v_high))
        if expected[0] - 1e-5 <= rate <= expected[1] + 1e-5:
            return True
    return False


# -- MAVSDK as the untrusted controller -------------------------------------------------
def mavsdk_v4() -> None:
    mavsdk = pytest.importorskip("mavsdk", reason="mavsdk is not installed (pip install mavsdk)")
    major = int(str(getattr(mavsdk, "__version__", "0")).split(".")[0] or 0)
    if major < 4:
        pytest.skip(f"mavsdk {mavsdk.__version__}: sim/mavsdk_offboard.py needs the v4 binding")


ARDUPILOT_HOLD = 4


@pytest.fixture
def px4_vehicle() -> Iterator[MavlinkVehicle]:
    """The vehicle MAVSDK drives through the gateway: ArduPilot Rover in HOLD (a PX4
    rover is refused over MAVLink: test_mavsdk_offboard_on_px4_is_refused)."""
    sim = MavlinkVehicle(
        "udpin:127.0.0.1:0", params=PARAMS, autopilot="ardupilot", mode=ARDUPILOT_HOLD
    ).start()
    try:
        yield sim
    finally:
        sim.close()


def mavsdk_offboard_argv(port: int) -> list[str]:
    """The MAVSDK offboard script, listening on udp 127.0.0.1:port, giving up after 15 s."""
    return [
        sys.executable,
        "-m",
        "roverguard.sim.mavsdk_offboard",
        "--connect",
        f"udpin://127.0.0.1:{port}",
        "--timeout",
        "15",
    ]


def test_mavsdk_offboard_through_the_gateway(tmp_path: Path, px4_vehicle: MavlinkVehicle) -> None:
    mavsdk_v4()
    assert px4_vehicle.port is not None
    port = free_udp_port()
    # MAVSDK listens (udpin, as for PX4 SITL on 14540); the gateway sends to it.
    with contextlib.ExitStack() as cleanup:
        service = build(
            write_config(
                tmp_path, f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{px4_vehicle.port}"
            )
        )
        cleanup.callback(service.close)
        stdout = cleanup.enter_context((tmp_path / "mavsdk.out").open("w"))
        stderr = cleanup.enter_context((tmp_path / "mavsdk.err").open("w"))
        service.start()
        proc = subprocess.Popen(mavsdk_offboard_argv(port), stdout=stdout, stderr=stderr)
        cleanup.callback(stop, proc)
        try:
            code = proc.wait(timeout=45.0)
        except subprocess.TimeoutExpired:
            code = None
        events = [json.loads(line) for line in (tmp_path / "mavsdk.out").read_text().splitlines()]
        diagnostics = f"{events}\n{(tmp_path / 'mavsdk.err').read_text()[-3000:]}"
        assert code == 0, diagnostics
        names = [e["event"] for e in events]
        for step in ("connected", "position", "armed", "offboard_started", "offboard_stopped"):
            assert step in names, diagnostics
        # The vehicle followed: armed, was in GUIDED, moved east, is back in HOLD.
        assert px4_vehicle.mode == ARDUPILOT_HOLD
        assert px4_vehicle.snapshot()[0].east > 0.5
        assert any(s.used for s in px4_vehicle.setpoints())
        status = bridge_of(service).status()
        assert status.controller.mapped > 50 and status.controller.blocked == 0, status
        assert status.vehicle.relayed > 100
    decisions = check_log(tmp_path, px4_vehicle)
    # MAVSDK's own requests (AUTOPILOT_VERSION, HOME_POSITION, message intervals, the
    # mode changes) went through untouched: nothing it sent was blocked.
    assert not [d for d in decisions if d.kind == "malformed"]


def test_mavsdk_offboard_on_px4_is_refused(tmp_path: Path) -> None:
    """MAVSDK against a PX4 rover through the gateway: offboard start is denied, the
    rover stays in HOLD and never moves, and the decision log says why."""
    mavsdk_v4()
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, autopilot="px4", mode=PX4_HOLD).start()
    assert sim.port is not None
    port = free_udp_port()
    with contextlib.ExitStack() as cleanup:
        cleanup.callback(sim.close)
        service = build(
            write_config(tmp_path, f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{sim.port}")
        )
        cleanup.callback(service.close)
        service.start()
        proc = subprocess.Popen(
            mavsdk_offboard_argv(port), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
        )
        cleanup.callback(stop, proc)
        out, _ = proc.communicate(timeout=45.0)
        events = [json.loads(line) for line in out.splitlines()]
        assert proc.returncode == 1, events
        assert "COMMAND_DENIED" in events[-1].get("error", ""), events
        assert sim.mode == PX4_HOLD and sim.snapshot()[1] == 0.0
        assert any("bearing" in note for note in bridge_of(service).status().notes)
    decisions = logged_decisions(sorted((tmp_path / "logs").glob("*.mcap")))
    assert all(d.outcome != "accepted" for d in decisions)


# -- MAVProxy as a router on the vehicle side --------------------------------------------
def mavproxy_command() -> list[str]:
    pytest.importorskip("MAVProxy", reason="MAVProxy is not installed (pip install mavproxy)")
    return [sys.executable, "-m", "MAVProxy.mavproxy"]


def test_mavproxy_router_between_gateway_and_vehicle(tmp_path: Path) -> None:
    mavproxy = mavproxy_command()
    # The emulator holds a guided target 3 s, as ArduPilot: the stop below is the
    # gateway's (the watchdog's braking re-sent as its profile, the bridge's own stop).
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, signing_key=VEHICLE_KEY).start()
    assert sim.port is not None
    router_port = free_udp_port()
    for name, key in (("controller.key", KEY), ("vehicle.key", VEHICLE_KEY)):
        (tmp_path / name).write_bytes(key.hex().encode())
        (tmp_path / name).chmod(0o600)
    config = write_config(
        tmp_path,
        "udpin:127.0.0.1:0",
        f"udpout:127.0.0.1:{router_port}",
        f'controller_signing_key_file = "{tmp_path / "controller.key"}"\n'
        f'vehicle_signing_key_file = "{tmp_path / "vehicle.key"}"\n'
        f"controller_system_ids = [{CLIENT_SYSID}]\n",
    )
    with contextlib.ExitStack() as cleanup:
        cleanup.callback(sim.close)
        service = build(config)
        cleanup.callback(service.close)
        log = cleanup.enter_context((tmp_path / "mavproxy.log").open("w"))
        # MAVProxy: master = the vehicle, out = the gateway's vehicle link (which sends
        # first). Headless: --daemon, no state files, no extra modules.
        proc = subprocess.Popen(
            [
                *mavproxy,
                f"--master=udpout:127.0.0.1:{sim.port}",
                f"--out=udpin:127.0.0.1:{router_port}",
                "--daemon",
                "--no-state",
                "--nowait",
                "--default-modules=link",
                "--source-system=250",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=tmp_path,
        )
        cleanup.callback(stop, proc)
        service.start()
        bridge = bridge_of(service)
        assert bridge.controller_port is not None
        client = Client(bridge.controller_port)
        cleanup.callback(client.close)
        client.link.setup_signing(KEY, sign_outgoing=True, link_id=4)
        client.heartbeat()
        # Through MAVProxy: the vehicle's signed frames reach the gateway, which learns
        # the vehicle and its state; they reach the client re-signed.
        assert wait_for(lambda: service.gateway.latest_state() is not None, timeout=25.0), (
            (tmp_path / "mavproxy.log").read_text()[-3000:],
            bridge.status(),
        )
        assert wait_for(lambda: bool(client.messages("HEARTBEAT")), timeout=5.0)
        assert all(m.get_signed() for m in client.messages("HEARTBEAT"))
        client.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert wait_for(lambda: sim.armed, timeout=5.0)
        assert wait_for(lambda: any(a.command == 400 for a in client.messages("COMMAND_ACK")))
        # Safe, too tight a turn (k = -2 1/m), safe again, then silence.
        client.stream = lambda: velocity(1.0)
        assert wait_for(lambda: sim.snapshot()[1] > 0.9, timeout=5.0)
        client.stream = lambda: velocity(1.0, yaw_rate=2.0)
        time.sleep(0.6)
        client.stream = lambda: velocity(1.0)
        time.sleep(0.6)
        client.stream = None
        assert wait_for(lambda: sim.snapshot()[1] < 1e-3, timeout=5.0)  # braked to a stop
        status = bridge.status()
        assert status.controller.mapped > 40 and status.controller.unsigned == 0, status
        assert status.vehicle.bad_signature == 0 and status.vehicle.states > 50, status
        # Every setpoint reached the vehicle signed with the vehicle key.
        assert all(s.signed for s in sim.setpoints())
    decisions = check_log(tmp_path, sim)
    # The turn's direction as the controller sent it: yaw_rate = +2 rad/s is clockwise in
    # MAVLink (common.xml), a right turn, so the gateway checked k = -2 / 1 m/s (k > 0
    # turns left, docs/model.md), not +2 (a sign flipped on the way in, issue 13).
    tight = [d.setpoint.k for d in decisions if d.setpoint and abs(d.setpoint.k) * PARAMS.eps > 1]
    assert tight and all(k == pytest.approx(-2.0, rel=0.05) for k in tight), tight[:5]
