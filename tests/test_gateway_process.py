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
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from netutil import free_port, gateway_argv, wait_for
from roverguard.decisionlog.reading import is_torn, open_log, verify_chain, verify_runs
from roverguard.decisionlog.recover import recover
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
        gateway_argv(config),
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
        if e.kind == "/decision"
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
        if e.kind == "/decision"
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


# -- shutdown never hangs (issue 13, Deliver 5) ------------------------------------------
PEER = Path(__file__).resolve().parent / "zenoh_peer.py"
SHUTDOWN_TIMEOUT_S = 2.0  # [shutdown_timeout_s] for these runs (default 5 s)


class Peer:
    """tests/zenoh_peer.py as a process (controller and actuator on one session): its
    stdout read on a thread, so a test can wait for its commands."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(PEER), *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.strip())

    def commands(self) -> int:
        counts = [int(line.split()[1]) for line in list(self.lines) if line.startswith("commands")]
        return counts[-1] if counts else 0

    def fallbacks(self) -> list[str]:
        return [line.split()[1] for line in list(self.lines) if line.startswith("fallback")]

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)


def shutdown_config(tmp_path: Path, port: int, mode: str) -> Path:
    """The gateway joins the peer's network (``join``: the peer is the router it
    connects to) or hosts it (``host``: the gateway is the router, the peer a client)."""
    zenoh_section = (
        f'mode = "peer"\nconnect = ["tcp/127.0.0.1:{port}"]'
        if mode == "join"
        else f'mode = "router"\nlisten = ["tcp/127.0.0.1:{port}"]'
    )
    config = tmp_path / "gateway.toml"
    config.write_text(
        write_config(tmp_path, port)
        .read_text()
        .replace("[engine]", f"shutdown_timeout_s = {SHUTDOWN_TIMEOUT_S}\n[engine]", 1)
        .split("[zenoh]")[0]
        + "[zenoh]\n"
        + zenoh_section
        + "\n"
    )
    return config


def gateway_with_peer(tmp_path: Path, mode: str) -> tuple[subprocess.Popen[bytes], Peer]:
    port = free_port()
    config = shutdown_config(tmp_path, port, mode)
    endpoint = f"tcp/127.0.0.1:{port}"
    peer = proc = None
    try:
        if mode == "join":
            peer = Peer("--listen", endpoint)
            time.sleep(0.5)  # the peer listens before the gateway connects
            proc = start_gateway(config)
        else:
            proc = start_gateway(config)
            assert wait_for(lambda: _listening(port), timeout=15)
            peer = Peer("--connect", endpoint)
        assert wait_for(lambda: peer.commands() > 20, timeout=20), peer.lines[-5:]
    except BaseException:
        if peer is not None:
            peer.kill()
        if proc is not None:
            _kill_group(proc)
        raise
    return proc, peer


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)


@pytest.mark.parametrize(
    ("mode", "kill_after_s"),
    [
        ("join", -0.05),  # the peer is gone before the signal
        ("join", 0.0),  # with it
        ("join", 0.01),  # while the fallback goes out
        ("join", 0.08),  # while the log closes
        ("host", 0.0),
        ("host", 0.02),
    ],
)
def test_sigterm_while_the_zenoh_peer_dies_exits_in_time(
    tmp_path: Path, mode: str, kill_after_s: float
) -> None:
    """SIGTERM while the gateway's Zenoh peer is killed (kill -9) just before, with or
    during shutdown: the process exits within its shutdown deadline plus 1 s, and
    cleanly (0) when nothing but the peer was lost."""
    proc, peer = gateway_with_peer(tmp_path, mode)
    try:
        if kill_after_s < 0:
            peer.kill()
            time.sleep(-kill_after_s)
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        if kill_after_s >= 0:
            time.sleep(kill_after_s)
            peer.kill()
        try:
            proc.wait(timeout=SHUTDOWN_TIMEOUT_S + 1.0)
        except subprocess.TimeoutExpired:
            pytest.fail(f"no exit within {SHUTDOWN_TIMEOUT_S + 1.0} s of SIGTERM ({mode})")
        took = time.monotonic() - signalled
        assert proc.returncode in (0, 3), proc.returncode
        assert took <= SHUTDOWN_TIMEOUT_S + 1.0
    finally:
        peer.kill()
        if proc.poll() is None:
            _kill_group(proc)


def test_a_shutdown_that_hangs_is_cut_at_the_deadline(tmp_path: Path) -> None:
    """The log process stops reading (SIGSTOP: a disk that blocks) as SIGTERM arrives:
    closing the log would wait for it (30 s). The gateway sends the fallback, exits with
    code 3 within the deadline plus 1 s, and the log process, once it runs again, reads
    its pipe to the end and finishes the file itself: the shutdown record is in it."""
    proc, peer = gateway_with_peer(tmp_path, "host")
    log_pids = children(proc.pid)
    try:
        assert len(log_pids) == 1, log_pids
        os.kill(log_pids[0], signal.SIGSTOP)
        before = len(peer.fallbacks())
        signalled = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=SHUTDOWN_TIMEOUT_S + 1.0)
        except subprocess.TimeoutExpired:
            pytest.fail(f"no exit within {SHUTDOWN_TIMEOUT_S + 1.0} s of SIGTERM")
        took = time.monotonic() - signalled
        assert proc.returncode == 3, proc.returncode
        assert SHUTDOWN_TIMEOUT_S - 0.1 <= took <= SHUTDOWN_TIMEOUT_S + 1.0
        # The shutdown's fallback reached the peer (a brake: reason brake-steer / -hold).
        assert wait_for(lambda: len(peer.fallbacks()) > before, timeout=2.0), peer.lines[-5:]
        os.kill(log_pids[0], signal.SIGCONT)
        assert wait_for(lambda: not alive(log_pids[0]), timeout=20)
        # (stderr only now: the log process holds the pipe open until it exits)
        assert proc.stderr is not None
        assert "shutdown did not finish" in proc.stderr.read().decode()
    finally:
        for pid in log_pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        peer.kill()
        if proc.poll() is None:
            _kill_group(proc)
        for pid in log_pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    log = next((tmp_path / "logs").glob("*.mcap"))
    assert not is_torn(log)
    decisions = [
        e.envelope.record
        for e in open_log(log, {"/decision": DecisionRecord})
        if e.kind == "/decision"
    ]
    assert decisions[-1].kind == "shutdown"
