"""The gateway as a process: SIGTERM shuts down cleanly; kill -9 of the gateway and its
log process, then recover, loses at most the last second of records; kill -9 of the
gateway alone leaves a complete log (its log process finishes the file and exits)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from netutil import free_port, wait_for
from roverguard.gateway.decision_log import is_torn, open_log, recover, verify_chain, verify_runs
from roverguard.schemas.messages import Command
from roverguard.schemas.records import DecisionRecord
from test_zenoh_gateway import Client, write_config

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench import alive, children  # noqa: E402

pytestmark = [pytest.mark.network, pytest.mark.slow]


def start_gateway(config: Path) -> subprocess.Popen[bytes]:
    # A session of its own, so a test can kill the gateway and its log process together.
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "roverguard.gateway.cli",
            "gateway",
            "--config",
            str(config),
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def drive(client: Client, seconds: float) -> None:
    east = 30.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        east += 0.04
        client.state(east)
        client.setpoint(a=0.1)
        time.sleep(0.02)


def test_sigterm_sends_fallback_and_closes_the_log(tmp_path: Path) -> None:
    port = free_port()
    config = write_config(tmp_path, port)
    config.write_text("status_interval_s = 0.2\n" + config.read_text())
    proc = start_gateway(config)
    client = None
    try:
        client = Client(port)
        assert wait_for(
            lambda: (client.state(30.0), client.setpoint(), bool(client.commands))[2], timeout=15
        )
        drive(client, 0.5)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=15)
        assert proc.returncode == 0
        assert wait_for(lambda: client.commands[-1][1].reason != "accepted", timeout=2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if client is not None:
            client.close()
    # Not a console: a structured status line every interval while it runs (journald),
    # with the transports' own counters, and a last one at exit.
    lines = [json.loads(line) for line in stderr.decode().splitlines()]
    running = [line for line in lines if line["msg"] == "status"]
    assert running and all(line["decisions"] >= 0 and "rate" in line for line in running)
    assert running[-1]["transports"]["zenoh"]["setpoints"] > 0
    stopped = lines[-1]
    assert stopped["msg"] == "stopped" and stopped["sink_errors"] == 0
    assert stopped["transports"]["zenoh"]["commands"] == stopped["decisions"]
    log = next((tmp_path / "logs").glob("*.mcap"))
    with log.open("rb") as stream:
        make_reader(stream).get_summary()  # a finished, valid MCAP
    decisions = [
        e.envelope.record
        for e in open_log(log, {"/decision": DecisionRecord})
        if e.topic == "/decision"
    ]
    assert decisions[-1].kind == "shutdown"
    assert verify_chain(log) is None
    (end,) = verify_runs(log)[1]
    assert end.closed  # SIGTERM closes the run: its end record is last


def drive_then_kill(
    tmp_path: Path, seconds: float, *, whole_group: bool
) -> tuple[int, list[tuple[int, Command]]]:
    """Run a gateway, drive it for ``seconds``, then SIGKILL the gateway and its log
    process (``whole_group``, as systemd does) or the gateway alone, whose log process
    must then finish and exit by itself. Returns the kill time and the commands seen."""
    port = free_port()
    proc = start_gateway(write_config(tmp_path, port))
    client = None
    log_pids: list[int] = []
    try:
        client = Client(port)
        assert wait_for(
            lambda: (client.state(30.0), client.setpoint(), bool(client.commands))[2], timeout=15
        )
        log_pids = children(proc.pid)
        assert len(log_pids) == 1, f"expected one log process, found {log_pids}"
        drive(client, seconds)
        killed_at = time.monotonic_ns()
        if whole_group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        with client.lock:
            seen = [(t, c) for t, c in client.commands]
        # An orphaned log process reads to the end of its pipe, finishes, and exits.
        assert wait_for(lambda: not alive(log_pids[0]), timeout=20)
    finally:
        for pid in [*log_pids, proc.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait()
        if client is not None:
            client.close()
    return killed_at, seen


def logged_decisions(log: Path) -> set[int]:
    return {
        e.envelope.record.seq
        for e in open_log(log, {"/decision": DecisionRecord})
        if e.topic == "/decision"
    }


def test_kill_9_then_recover(tmp_path: Path) -> None:
    killed_at, seen = drive_then_kill(tmp_path, 2.5, whole_group=True)
    torn = next((tmp_path / "logs").glob("*.mcap"))
    assert is_torn(torn)
    out = tmp_path / "recovered.mcap"
    report = recover(torn, out)
    assert report.records > 0
    with out.open("rb") as stream:
        make_reader(stream).get_summary()
    assert verify_chain(out) is None
    assert [end.closed for end in verify_runs(out)[1]] == [False]  # killed: not closed
    logged = logged_decisions(out)
    older = [c for t, c in seen if killed_at - t > 1_000_000_000]
    assert len(older) > 30
    missing = [c.decision_seq for c in older if c.decision_seq not in logged]
    assert not missing, f"decisions older than 1 s lost: {missing[:10]}"
    # The CLI command the torn-file error names works too.
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "roverguard.gateway.cli",
            "recover",
            str(torn),
            "-o",
            str(tmp_path / "cli.mcap"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    assert "recovered" in result.stdout


def test_kill_9_of_the_gateway_alone_leaves_a_complete_log(tmp_path: Path) -> None:
    killed_at, seen = drive_then_kill(tmp_path, 1.0, whole_group=False)
    log = next((tmp_path / "logs").glob("*.mcap"))
    assert not is_torn(log)
    with log.open("rb") as stream:
        make_reader(stream).get_summary()
    assert verify_chain(log) is None
    # The orphaned log process finished its file, but the gateway never closed the run.
    assert [end.closed for end in verify_runs(log)[1]] == [False]
    logged = logged_decisions(log)
    # Only the batch not yet handed to the log process (5 ms) can be missing.
    older = [c for t, c in seen if killed_at - t > 100_000_000]
    assert len(older) > 20
    missing = [c.decision_seq for c in older if c.decision_seq not in logged]
    assert not missing, f"decisions older than 0.1 s lost: {missing[:10]}"
