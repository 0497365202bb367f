"""A ground station through the gateway (issue 14, 6): MAVProxy (``pip install
mavproxy``) connects to the gateway's controller link, the ArduPilot emulator behind it,
and an operator types ``velocity``, ``param set``, ``mode`` and ``rc``. Each gets an
answer, not silence: the velocity is checked and accepted, the blocked parameter write
is answered with the parameter's current value, the blocked mode change with
COMMAND_ACK DENIED, and the ground station is told what was blocked (STATUSTEXT). None
of the blocked traffic reaches the vehicle or counts as a malformed setpoint (no
fallback for what cannot move the vehicle). The test stops every process it starts."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest
from roverguard.gateway.service import build
from roverguard.sim.mavlink_vehicle import MavlinkVehicle
from test_mavlink_bridge import PARAMS, wait_for
from test_mavlink_peers import bridge_of, mavproxy_command, stop, write_config

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_mavproxy_session_gets_answers(tmp_path: Path) -> None:
    mavproxy = mavproxy_command()
    sim = MavlinkVehicle("udpin:127.0.0.1:0", params=PARAMS, armed=True).start()
    service = build(write_config(tmp_path, "udpin:127.0.0.1:0", f"udpout:127.0.0.1:{sim.port}"))
    output = tmp_path / "mavproxy.out"
    log = output.open("w")
    proc: subprocess.Popen[Any] | None = None

    def said(text: str) -> bool:
        return text in output.read_text()

    def type_in(command: str, answer: str) -> None:
        assert proc is not None and proc.stdin is not None
        proc.stdin.write(command + "\n")
        proc.stdin.flush()
        assert wait_for(lambda: said(answer), timeout=20.0), (command, output.read_text()[-3000:])

    try:
        service.start()
        bridge = bridge_of(service)
        assert wait_for(lambda: service.gateway.latest_state() is not None, timeout=20.0)
        # MAVProxy on a pipe as its console (its line input reads stdin), no state files.
        proc = subprocess.Popen(
            [
                *mavproxy,
                f"--master=udpout:127.0.0.1:{bridge.controller_port}",
                "--no-state",
                "--default-modules=param,mode,rc,cmdlong,ftp",
                "--source-system=255",
            ],
            stdin=subprocess.PIPE,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
            text=True,
        )
        # It found the vehicle through the gateway and fetched the parameters (its FTP
        # attempt is blocked, answered with a NAK, and it falls back to PARAM_REQUEST_LIST).
        assert wait_for(lambda: said("Received 10 parameters"), timeout=40.0), output.read_text()
        assert said("AP: roverguard: blocked FILE_TRANSFER_PROTOCOL")
        # velocity 1 0 0: BODY_NED, type mask 4039 (velocity only, force flag set):
        # mapped and accepted, not rejected as an acceleration target.
        engine = service.gateway.engine
        accepted = engine.counters.accepted
        type_in("velocity 1 0 0", "x:1.000000")
        # The run's first setpoint is checked with no decision in force yet (any curvature
        # up to 1/eps since the state was measured): with the waypoint 100 m ahead that
        # box can miss the band by the state's age alone. The next one, with the first
        # fallback in force, is checked on the curvature actually commanded.
        if not wait_for(lambda: engine.counters.accepted > accepted, timeout=5.0):
            assert engine.counters.rejected.get("monitor", 0) >= 1, engine.counters
            type_in("velocity 1 0 0", "x:1.000000")
        assert wait_for(lambda: engine.counters.accepted > accepted, timeout=10.0), (
            engine.counters,
            output.read_text()[-2000:],
        )
        assert engine.counters.malformed == 0  # mapped, not refused as an acceleration target
        # param set: blocked, answered with the current value (MAVProxy says so).
        type_in("param set WP_SPEED 5", "Failed to set WP_SPEED to 5 (invalid returned value 2.0)")
        assert sim.rover.WP_SPEED == 2.0
        # mode AUTO: blocked (it would drive unchecked), DENIED; GUIDED is allowed.
        type_in("mode AUTO", "DO_SET_MODE: DENIED")
        assert sim.mode == 15
        type_in("rc 3 1600", "AP: roverguard: blocked RC_CHANNELS_OVERRIDE")
        type_in("mode GUIDED", "DO_SET_MODE: ACCEPTED")
        status = bridge.status().controller
        assert status.blocked >= 4 and status.statustexts >= 4, status
        # Nothing blocked reached the vehicle; nothing of it counted as malformed.
        assert not {"RC_CHANNELS_OVERRIDE", "PARAM_SET", "FILE_TRANSFER_PROTOCOL"} & set(
            sim.received_types
        )
        gateway = service.gateway.status()
        assert gateway.malformed == 0 and gateway.rejected_inputs >= 4, gateway
        assert said("AP: roverguard: fallback")  # the watchdog's, once the velocity expired
    finally:
        if proc is not None:
            if proc.stdin is not None:
                proc.stdin.close()
            stop(proc)
        service.close()
        sim.close()
        log.close()
