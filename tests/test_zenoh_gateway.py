"""The gateway over real Zenoh sessions on 127.0.0.1 (scouting off, explicit endpoints)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
import pytest
from gatewaytoml import engine_toml
from netutil import client_session, free_port, wait_for
from roverguard.decisionlog.reading import LogEntry, open_log
from roverguard.gateway.service import build
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.records import DecisionRecord, SetpointRecord

pytestmark = pytest.mark.network

PLAN = Path(__file__).resolve().parent.parent / "sim" / "worlds" / "rect.toml"


def write_config(tmp_path: Path, port: int, encoding: str = "msgpack") -> Path:
    config = tmp_path / "gateway.toml"
    config.write_text(
        f"""
plan = "{PLAN}"
{engine_toml()}[log]
directory = "{tmp_path / "logs"}"
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
encoding = "{encoding}"
"""
    )
    return config


class Client:
    """The untrusted controller and the actuator side, on one test session."""

    def __init__(self, port: int, encoding: str = "msgpack") -> None:
        self.session = client_session(port)
        self.enc = msgspec.msgpack.Encoder() if encoding == "msgpack" else msgspec.json.Encoder()
        self.dec = (
            msgspec.msgpack.Decoder(Command)
            if encoding == "msgpack"
            else msgspec.json.Decoder(Command)
        )
        self.commands: list[tuple[int, Command]] = []
        self.lock = threading.Lock()
        self.setpoint_pub = self.session.declare_publisher("roverguard/rover1/setpoint")
        self.state_pub = self.session.declare_publisher("roverguard/rover1/state")
        self.sub = self.session.declare_subscriber("roverguard/rover1/command", self._on_command)
        self.seq = 0

    def _on_command(self, sample: object) -> None:
        command = self.dec.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with self.lock:
            self.commands.append((time.monotonic_ns(), command))

    def state(self, east: float, v: float = 2.0) -> None:
        self.seq += 1
        self.state_pub.put(
            self.enc.encode(
                StateSample(
                    vehicle="rover1",
                    seq=self.seq,
                    stamp_ns=time.time_ns(),
                    east=east,
                    north=0.0,
                    psi=0.0,
                    v=v,
                )
            )
        )

    def setpoint(
        self,
        *,
        a: float = 0.0,
        k: float = 0.0,
        waypoint: str = "s_mid",
        stamp_offset_s: float = 0.0,
    ) -> None:
        self.seq += 1
        stamp = time.time_ns() + int(stamp_offset_s * 1e9)
        self.setpoint_pub.put(
            self.enc.encode(
                Setpoint(
                    vehicle="rover1", seq=self.seq, stamp_ns=stamp, waypoint=waypoint, k=k, a=a
                )
            )
        )

    def close(self) -> None:
        self.session.close()


def logged(tmp_path: Path, types: dict[str, type[msgspec.Struct]]) -> list[LogEntry]:
    """The records of the (one) log file a test's gateway wrote under ``tmp_path``."""
    return list(open_log(next((tmp_path / "logs").glob("*.mcap")), types))


@pytest.mark.parametrize("encoding", ["msgpack", "json"])
def test_zenoh_end_to_end(tmp_path: Path, encoding: str) -> None:
    port = free_port()
    service = build(write_config(tmp_path, port, encoding))
    service.start()
    client = Client(port, encoding)
    try:
        # Wait until the sessions see each other: a state round trip reaches the engine.
        assert wait_for(lambda: (client.state(30.0), service.gateway.latest_state() is not None)[1])
        kinds = []
        east = 30.0
        # 50 Hz for 2 s: mostly good setpoints, with bad ones mixed in.
        for i in range(100):
            east += 0.04
            client.state(east)
            mode = i % 10
            if mode == 3:
                client.setpoint(stamp_offset_s=-1.0)  # stale
            elif mode == 5:
                client.setpoint(stamp_offset_s=+1.0)  # future
            elif mode == 7:
                client.setpoint(waypoint="n_mid")  # out of plan
            elif mode == 9:
                client.setpoint_pub.put(b"\x00garbage")  # malformed
            else:
                client.setpoint(a=0.2)
            kinds.append(mode)
            time.sleep(0.02)
        assert wait_for(lambda: len(client.commands) >= 100, timeout=5)
        # The controller goes silent: the watchdog's fallback arrives within T + a tick.
        with client.lock:
            last_before_silence, last_command = client.commands[-1]
        assert wait_for(
            lambda: any(
                c.reason != "accepted" and c.source == "fallback" and t > last_before_silence
                for t, c in list(client.commands)
            ),
            timeout=2,
        )
        with client.lock:
            after = [(t, c) for t, c in client.commands if t > last_before_silence]
        # On the gateway's own clock (decided_ns), so this test process's GIL and the
        # loopback delivery do not count: the fallback is decided within T + a tick.
        first_fallback_delay = (after[0][1].decided_ns - last_command.decided_ns) / 1e9
        assert after[0][1].source == "fallback"
        assert first_fallback_delay <= 0.1 + 0.002 + 0.01  # T + tick (+ a wake-up margin)
    finally:
        client.close()
        service.close()

    records = logged(tmp_path, {"/decision": DecisionRecord, "/setpoint": SetpointRecord})
    decisions = [e.envelope.record for e in records if e.kind == "/decision"]
    setpoint_records = [e.envelope.record for e in records if e.kind == "/setpoint"]
    by_kind = [d for d in decisions if d.kind in ("setpoint", "malformed")]
    # Every setpoint has exactly one decision.
    assert len(by_kind) == 100 == len(setpoint_records)
    assert sorted(s.decision_seq for s in setpoint_records) == sorted(d.seq for d in by_kind)
    for mode, decision in zip(kinds, by_kind, strict=True):
        if mode in (3, 5, 7, 9):
            assert decision.outcome == "rejected"
            assert decision.command is not None and decision.command.source == "fallback"
            expected = {3: "stale", 5: "future", 7: "out-of-plan", 9: "malformed"}[mode]
            assert decision.reasons[0] == expected
        elif decision.relative is not None and decision.relative.kappa == 1.0 / 1.0:
            # Checked on a state measured before any decision was in force: the robot's
            # curvature since is bounded only by 1/eps (engine.curvature_bound), which
            # 90 m from the waypoint may leave Ann undecided. Braking is then right.
            assert decision.outcome == "accepted" or decision.reasons[0] == "monitor"
        else:
            # A good setpoint is accepted, unless the shared host stalled it (or the state
            # it is checked on) past its age bound: then the screening rule says so.
            timed_out = decision.reasons[:1] in (("stale",), ("state-stale",))
            assert decision.outcome == "accepted" or timed_out, (decision.reasons, decision.verdict)
    good = [d for mode, d in zip(kinds, by_kind, strict=True) if mode not in (3, 5, 7, 9)]
    assert sum(d.outcome == "accepted" for d in good) >= 0.8 * len(good)
    # What reached the actuator side is exactly what the log says was sent.
    sent = {d.command.seq: d.command for d in decisions if d.command is not None}
    for _, command in client.commands:
        assert sent[command.seq] == command
        if command.source == "accepted":
            assert next(d for d in decisions if d.seq == command.decision_seq).outcome == "accepted"
    assert any(d.kind == "watchdog" for d in decisions)
    assert decisions[-1].kind == "shutdown"


def test_status_queryable(tmp_path: Path) -> None:
    port = free_port()
    service = build(write_config(tmp_path, port))
    service.start()
    client = Client(port)
    try:
        from roverguard.schemas.messages import Status

        def query() -> list[Status]:
            replies = client.session.get("roverguard/rover1/status", timeout=1.0)
            return [
                msgspec.msgpack.decode(r.ok.payload.to_bytes(), type=Status)
                for r in replies
                if r.ok
            ]

        assert wait_for(lambda: bool(query()), timeout=5)
        status = query()[0]
        assert status.vehicle == "rover1" and status.current_waypoint == "s_mid"
        assert len(status.config_hash) == 16
    finally:
        client.close()
        service.close()


def test_oversized_payloads_are_refused_unread(tmp_path: Path) -> None:
    """A setpoint or state far larger than any real one is refused before it is copied
    or decoded (a 100 MB setpoint held the decision lock for longer than T, found in
    review): the setpoint as malformed (the gateway brakes), the state as a rejected
    input, each logged with the payload's head; then the gateway carries on."""
    from roverguard.adapters.zenoh_bridge import MAX_MESSAGE_BYTES, OVERSIZED_LOG_BYTES
    from roverguard.schemas.records import RejectedInputRecord

    port = free_port()
    service = build(write_config(tmp_path, port))
    service.start()
    client = Client(port)
    big = b"{" + b" " * (MAX_MESSAGE_BYTES + 10) + b"}"
    try:
        assert wait_for(lambda: (client.state(30.0), service.gateway.latest_state() is not None)[1])
        client.setpoint_pub.put(big)
        client.state_pub.put(big)
        assert wait_for(lambda: any(c.source == "fallback" for _, c in list(client.commands)))

        def carries_on() -> bool:
            # A fresh state, then a setpoint: accepted once a state measured after the
            # fallback is used (on an older one, nothing is known of the curvature the
            # robot drove before the gateway's first decision: kappa = 1/eps, and the
            # monitor may reject it).
            client.state(30.5)
            time.sleep(0.02)
            client.setpoint(a=0.2)
            time.sleep(0.05)
            return any(c.source == "accepted" for _, c in list(client.commands))

        assert wait_for(carries_on)
    finally:
        client.close()
        service.close()
    records = logged(tmp_path, {"/decision": DecisionRecord, "/rejected": RejectedInputRecord})
    malformed = [
        e.envelope.record
        for e in records
        if e.kind == "/decision" and e.envelope.record.kind == "malformed"
    ]
    (decision,) = malformed
    assert f"exceeds {MAX_MESSAGE_BYTES}" in (decision.setpoint_error or "")
    (rejected,) = [e.envelope.record for e in records if e.kind == "/rejected"]
    assert rejected.channel == "state" and "exceeds" in rejected.error
    assert rejected.raw is not None and len(rejected.raw) == OVERSIZED_LOG_BYTES
