"""The gateway drives a flight controller on a serial line and reconnects after the line
drops (issue 14, 3): the ArduPilot emulator (sim/mavlink_vehicle.py) on one
pseudo-terminal, the gateway on another, a relay thread copying bytes between their
masters as the cable would. The gateway's device is a symbolic link, as udev's
/dev/serial/by-id/... names are: dropping the line closes the gateway's pty (its reads
fail, as a USB device unplugged), restoring it makes a new pty and points the link at it
(the device plugged back in). A TCP link whose peer closes is lost and reopened the same
way (the emulator rebooting). Every thread and process a test starts, it stops."""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
import tty
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from roverguard.adapters.mavlink_bridge import MavlinkBridge
from roverguard.gateway.service import build
from roverguard.sim.mavlink_vehicle import MavlinkVehicle
from test_mavlink_bridge import PARAMS, Client, velocity, wait_for
from test_mavlink_peers import bridge_of, write_config

pytestmark = pytest.mark.network


class PtyPair:
    """One pseudo-terminal in raw mode; ``path`` is the slave's device."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class SerialCable:
    """The line between the flight controller's pty and the gateway's: a thread copies
    bytes between the two masters. ``drop`` closes the gateway's pty (its reads fail),
    ``restore`` makes a new one and points ``device`` (a symbolic link) at it."""

    def __init__(self, device: Path) -> None:
        self.device = device
        self.vehicle = PtyPair()
        self.gateway: PtyPair | None = None
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.restore()
        self.thread = threading.Thread(target=self._copy, name="serial-cable", daemon=True)
        self.thread.start()

    def restore(self) -> None:
        pair = PtyPair()
        tmp = self.device.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(pair.path)
        tmp.replace(self.device)
        with self.lock:
            self.gateway = pair

    def drop(self) -> None:
        with self.lock:
            pair, self.gateway = self.gateway, None
        if pair is not None:
            pair.close()

    def _copy(self) -> None:
        while not self.stop.is_set():
            with self.lock:
                gateway = self.gateway
            fds = [self.vehicle.master] + ([gateway.master] if gateway else [])
            try:
                ready, _, _ = select.select(fds, [], [], 0.02)
            except (OSError, ValueError):
                continue  # the gateway's pty closed under us: look again
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if fd != self.vehicle.master:
                    other = self.vehicle.master
                elif gateway is not None:
                    other = gateway.master
                else:
                    continue  # the line is down: the vehicle's bytes go nowhere
                with contextlib.suppress(OSError):
                    os.write(other, data)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)
        self.drop()
        self.vehicle.close()


def sent_after(sim: MavlinkVehicle, since_ns: int) -> list[Any]:
    return [s for s in sim.setpoints() if s.received_mono_ns >= since_ns]


def test_serial_line_dropped_and_restored(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="roverguard.mavlink")
    device = tmp_path / "ttyFC"
    cable = SerialCable(device)
    sim = MavlinkVehicle(cable.vehicle.path, params=PARAMS, armed=True).start()
    config = write_config(
        tmp_path,
        "udpin:127.0.0.1:0",
        str(device),
        "baud = 921600\nvehicle_silence_s = 1.0\nreconnect_period_s = 0.2\n",
    )
    service = build(config)
    client: Client | None = None
    try:
        service.start()
        bridge = bridge_of(service)
        assert bridge.controller_port is not None
        client = Client(bridge.controller_port)
        client.heartbeat()
        client.stream = lambda: velocity(1.0)
        # Guarded driving over the serial line.
        assert wait_for(lambda: sim.snapshot()[1] > 0.8, timeout=20.0), bridge.status()
        assert bridge.status().vehicle_link == "up"
        # The cable is pulled: the link is lost and said so; the gateway brakes.
        fallbacks = service.gateway.status().fallbacks
        cable.drop()
        assert wait_for(lambda: bridge.status().vehicle_link == "lost", timeout=10.0)
        status = bridge.status()
        assert status.vehicle.link_losses == 1, status
        assert any("lost" in note and "brakes" in note for note in status.notes), status.notes
        assert wait_for(lambda: service.gateway.status().fallbacks > fallbacks + 3, timeout=10.0)
        time.sleep(0.5)  # reconnection attempts fail while the device is gone
        assert bridge.status().vehicle_link == "lost"
        # Plugged back in: reopened, stops until a decision on a new state, then guarded
        # driving again.
        restored_ns = time.monotonic_ns()
        cable.restore()
        assert wait_for(lambda: bridge.status().vehicle.reconnects >= 1, timeout=10.0)
        assert wait_for(lambda: bridge.status().vehicle_link == "up", timeout=20.0), bridge.status()
        # Guarded driving again: accepted setpoints reach the vehicle.
        assert wait_for(
            lambda: any(s.fields["vx"] > 0.5 for s in sent_after(sim, restored_ns)), timeout=20.0
        ), bridge.status()
        after = sent_after(sim, restored_ns)
        # What reached the vehicle first on the new line was a stop, not the old command.
        first = after[0].fields
        assert first["vx"] == 0.0 and first["yaw_rate"] == 0.0, first
        assert bridge.status().vehicle.resume_stops > 0
        messages = [r.getMessage() for r in caplog.records]
        assert any("lost" in m for m in messages), messages
        assert any("reopened" in m for m in messages), messages
        assert any("guarding resumes" in m for m in messages), messages
    finally:
        if client is not None:
            client.close()
        service.close()
        sim.close()
        cable.close()


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def test_tcp_link_reconnects_after_the_autopilot_reboots(tmp_path: Path) -> None:
    port = free_tcp_port()
    sim = MavlinkVehicle(f"tcpin:127.0.0.1:{port}", params=PARAMS, armed=True).start()
    config = write_config(
        tmp_path,
        "udpin:127.0.0.1:0",
        f"tcp:127.0.0.1:{port}",
        "vehicle_silence_s = 1.0\nreconnect_period_s = 0.2\n",
    )
    service = build(config)
    client: Client | None = None
    rebooted: MavlinkVehicle | None = None
    try:
        service.start()
        bridge: MavlinkBridge = bridge_of(service)
        assert bridge.controller_port is not None
        client = Client(bridge.controller_port)
        client.heartbeat()
        client.stream = lambda: velocity(1.0)
        assert wait_for(lambda: sim.snapshot()[1] > 0.8, timeout=20.0), bridge.status()
        sim.close()  # the autopilot reboots: its TCP server goes away
        assert wait_for(lambda: bridge.status().vehicle_link == "lost", timeout=10.0)
        rebooted = MavlinkVehicle(f"tcpin:127.0.0.1:{port}", params=PARAMS, armed=True).start()
        assert wait_for(lambda: bridge.status().vehicle_link == "up", timeout=20.0), bridge.status()
        assert wait_for(
            lambda: any(s.fields["vx"] > 0.5 for s in rebooted.setpoints()), timeout=20.0
        ), bridge.status()
        first = rebooted.setpoints()[0].fields
        assert first["vx"] == 0.0 and first["yaw_rate"] == 0.0, first
        assert bridge.status().vehicle.reconnects >= 1
    finally:
        if client is not None:
            client.close()
        service.close()
        sim.close()
        if rebooted is not None:
            rebooted.close()
