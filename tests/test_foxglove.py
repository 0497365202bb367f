"""Issue 15: the live view and the logs that open as scenes.

* ``roverguard demo --foxglove PORT`` serves the Foxglove WebSocket protocol
  (``foxglove.websocket.v1``): a plain WebSocket client sees the scene, pose and
  decision channels advertised with their schemas and receives the decisions, all of
  them while subscribed; the demo's MCAP files, read back by the mcap library's own
  reader, carry ``foxglove.SceneUpdate`` (and FrameTransform, PosesInFrame) on
  ``/<vehicle>/...`` topics beside the records, verify and audit.
* The demo audits only its own run's logs; its summary fits 80 columns, plain.
* A log written with the old topic names (``/decision`` ...) still verifies and audits.
* The scene's channels are outside the chain, and cannot hide a record: a record
  channel marked derived is a chain break.
"""

from __future__ import annotations

import itertools
import json
import struct
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest
import test_audit
from mcap.reader import make_reader
from mcap.records import Channel
from mcaputil import rewrite_mcap
from netutil import free_port, process_env
from roverguard.audit.run import audit
from roverguard.decisionlog.reading import open_log, verify_chain
from roverguard.decisionlog.writer import DecisionLogWriter
from roverguard.gateway import runtime
from roverguard.schemas.log import DERIVED_CHANNEL_KEY, SceneSource, record_kind

websockets = pytest.importorskip("websockets.sync.client")
websockets_exceptions = pytest.importorskip("websockets.exceptions")
pytest.importorskip("foxglove")

# foxglove-sdk 0.30's server speaks "foxglove.sdk.v1" (the successor of the protocol
# spec's "foxglove.websocket.v1", same messages) and refuses a client offering only the
# older name; Foxglove offers both. So does this client, and checks which was chosen.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
ROOT = Path(__file__).resolve().parents[1]


def topics_and_schemas(path: Path) -> dict[str, str]:
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return {
        channel.topic: summary.schemas[channel.schema_id].name
        for channel in summary.channels.values()
    }


class LegacyTopics(runtime.LogTopics):
    """The topic names of logs written before issue 15: ``/decision`` ..."""

    def topic(self, kind_topic: str) -> str:
        return kind_topic


def test_a_log_with_the_old_topic_names_still_verifies_and_audits(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(runtime, "LogTopics", LegacyTopics)
    paths = test_audit.simulate(tmp_path / "old", steps=150)
    topics = topics_and_schemas(paths[0])
    assert {"/decision", "/state", "/setpoint", "/plan"} <= set(topics)
    assert not any(t.startswith("/r1/") for t in topics)  # an old-format log indeed
    assert verify_chain(paths) is None
    report = audit(paths)
    assert report.exit_code == 0, report.runs[0].findings
    assert report.total.stats.decisions > 100
    kinds = {e.kind for e in open_log(paths[0])}
    assert {"/decision", "/state"} <= kinds


def scene_simulation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, max_hz: float = 1e4
) -> list[Path]:
    scene = SceneSource(
        vehicle="r1",
        eps=test_audit.PARAMS.eps,
        plan_attachment=test_audit.PLAN.name,
        plan_format="toml",
        max_hz=max_hz,
    )
    monkeypatch.setattr(test_audit, "DecisionLogWriter", partial(DecisionLogWriter, scene=scene))
    return test_audit.simulate(tmp_path / "new", steps=150)


def test_the_scene_is_beside_the_records_and_outside_the_chain(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    paths = scene_simulation(tmp_path, monkeypatch)
    topics = topics_and_schemas(paths[0])
    assert topics["/r1/decision"] == "roverguard.schemas.records.DecisionRecord"
    assert topics["/r1/scene"] == "foxglove.SceneUpdate"
    assert topics["/r1/annulus"] == "foxglove.SceneUpdate"
    assert topics["/r1/tf"] == "foxglove.FrameTransform"
    assert topics["/r1/pose"] == "foxglove.PosesInFrame"
    assert verify_chain(paths) is None
    report = audit(paths)
    assert report.exit_code == 0, report.runs[0].findings
    # The scene is plain JSON, as Foxglove reads it: the plan's lines, goal balls, poses.
    seen: dict[str, list[dict[str, object]]] = {}
    with paths[0].open("rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages():
            if channel.metadata.get(DERIVED_CHANNEL_KEY):
                seen.setdefault(channel.topic, []).append(json.loads(message.data))
    (plan,) = seen["/r1/scene"]
    lines = plan["entities"][0]["lines"]  # type: ignore[index]
    balls = plan["entities"][1]["spheres"]  # type: ignore[index]
    assert len(lines) == 12 and len(balls) == 12  # Rect's segments and waypoints
    drawn = [
        e
        for e in open_log(paths[0])
        if e.kind == "/decision" and e.envelope.record["state"] and e.envelope.record["command"]
    ]
    assert len(seen["/r1/annulus"]) == len(drawn) > 100  # one annulus per decision
    pose = seen["/r1/pose"][-1]["poses"][0]["position"]  # type: ignore[index]
    assert set(pose) == {"x", "y", "z"}  # type: ignore[arg-type]
    plot = seen["/r1/plot"][0]
    assert {"v", "vl", "vh", "k", "a", "accepted"} <= set(plot)


def test_the_scene_is_drawn_at_most_max_hz_but_every_change_of_outcome(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """At 1 kHz drawing every decision's annulus was most of the log's cost: the scene
    is thinned to ``max_hz`` drawings a second, but a decision whose outcome differs
    from the last drawn one is always drawn (a brief fallback stays visible)."""
    paths = scene_simulation(tmp_path, monkeypatch, max_hz=5.0)
    assert verify_chain(paths) is None
    decisions = [e for e in open_log(paths[0]) if e.kind == "/decision"]
    drawn_colours = []
    times = []
    with paths[0].open("rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages():
            if channel.topic == "/r1/annulus":
                times.append(message.log_time)
                entity = json.loads(message.data)["entities"][0]
                drawn_colours.append(entity["lines"][0]["color"]["r"] > 0.5)  # red: fallback
    outcomes = [e.envelope.record["outcome"] for e in decisions]
    changes = sum(1 for a, b in itertools.pairwise(outcomes) if a != b)
    assert 0 < len(times) < len(decisions)  # thinned, not gone
    span_s = (times[-1] - times[0]) / 1e9
    assert len(times) <= span_s * 5.0 + changes + 2
    # Each drawn colour change is a real change of outcome, and none is lost.
    drawn_changes = sum(1 for a, b in itertools.pairwise(drawn_colours) if a != b)
    assert drawn_changes == changes > 0


def test_a_record_channel_marked_derived_is_a_chain_break(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Relabelling the decisions' channel as the scene would hide them from verify and
    the audit: verify refuses it."""
    (path,) = scene_simulation(tmp_path, monkeypatch)
    forged = tmp_path / "forged.mcap"

    def relabel_decisions(record: Channel) -> dict[str, str]:
        metadata = dict(record.metadata)
        if record_kind(record.topic) == "/decision":
            metadata[DERIVED_CHANNEL_KEY] = "scene"
        return metadata

    rewrite_mcap(path, forged, channel_metadata=relabel_decisions)
    broken = verify_chain(forged)
    assert broken is not None and "marked derived" in broken.reason


# --- the live view ------------------------------------------------------------------

ADVERTISED = {
    "/rover-rect/scene": "foxglove.SceneUpdate",
    "/rover-rect/annulus": "foxglove.SceneUpdate",
    "/rover-rect/tf": "foxglove.FrameTransform",
    "/rover-rect/pose": "foxglove.PosesInFrame",
    "/rover-rect/decision": "roverguard.schemas.records.DecisionRecord",
    "/rover-rect/state": "roverguard.schemas.records.StateRecord",
    "/rover-rect/status": "roverguard.schemas.messages.Status",
}


def connect(port: int, deadline: float, demo: subprocess.Popen[bytes]):  # type: ignore[no-untyped-def]
    while True:
        try:
            return websockets.connect(
                f"ws://127.0.0.1:{port}",
                subprotocols=SUBPROTOCOLS,  # type: ignore[arg-type]
                open_timeout=5,
            )
        except (OSError, websockets_exceptions.InvalidHandshake):
            if time.monotonic() > deadline or demo.poll() is not None:
                raise
            time.sleep(0.2)


def test_the_demo_streams_live_to_a_foxglove_client_and_logs_scenes(tmp_path: Path) -> None:
    """Also: the demo counts and audits only its own run's logs (an earlier file in the
    directory that fails the audit fails nothing), and its summary fits 80 columns
    without colour codes in a pipe."""
    port = free_port()
    out = tmp_path / "demo"
    (out / "logs").mkdir(parents=True)
    earlier = out / "logs" / "rover-rect-19700101T000000000Z-0000.mcap"
    earlier.write_bytes(b"not a log: an earlier run's file the audit would fail")
    demo = subprocess.Popen(
        [sys.executable, "-m", "roverguard.gateway.cli", "demo", "--out", str(out),
         "--worlds", "rect", "--budget", "5", "--quiet", "--foxglove", str(port)],
        env=process_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    received: dict[int, list[bytes]] = {}
    try:
        deadline = time.monotonic() + 90
        with connect(port, deadline, demo) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[str, dict[str, object]] = {}
            subscribed: dict[int, str] = {}
            while time.monotonic() < deadline:
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    if demo.poll() is not None:
                        break
                    continue
                except Exception:  # the demo ended and closed the server
                    break
                if isinstance(frame, str):
                    message = json.loads(frame)
                    if message["op"] == "advertise":
                        for channel in message["channels"]:
                            channels[channel["topic"]] = channel
                    elif message["op"] == "status" and "Unknown channel" in message["message"]:
                        # foxglove-sdk may advertise a channel a moment before it takes
                        # subscriptions to it: subscribe again
                        unknown = int(message["message"].rsplit(":", 1)[1])
                        subscribed = {
                            i: t for i, t in subscribed.items() if channels[t]["id"] != unknown
                        }
                        time.sleep(0.1)
                    wanted = [
                        (i, channels[t]["id"])
                        for i, t in enumerate(ADVERTISED)
                        if t in channels and i not in subscribed
                    ]
                    if wanted:
                        ws.send(
                            json.dumps(
                                {
                                    "op": "subscribe",
                                    "subscriptions": [{"id": i, "channelId": c} for i, c in wanted],
                                }
                            )
                        )
                        for i, _ in wanted:
                            subscribed[i] = list(ADVERTISED)[i]
                    continue
                opcode, subscription, _stamp = struct.unpack_from("<BIQ", frame)
                assert opcode == 1  # message data
                received.setdefault(subscription, []).append(bytes(frame[13:]))
        stdout, stderr = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    assert demo.returncode == 0, (stdout.decode()[-3000:], stderr.decode()[-3000:])
    for topic, schema in ADVERTISED.items():
        assert topic in channels, sorted(channels)
        assert channels[topic]["schemaName"] == schema
        assert channels[topic]["encoding"] == "json"
        assert json.loads(str(channels[topic]["schema"]))  # a JSON Schema, not empty
    by_topic = {subscribed[i]: frames for i, frames in received.items()}
    for topic in ("/rover-rect/scene", "/rover-rect/pose", "/rover-rect/decision"):
        assert by_topic.get(topic), f"nothing received on {topic}"
    live = [json.loads(f)["record"]["seq"] for f in by_topic["/rover-rect/decision"]]

    # The log: read back by the mcap library's reader, not roverguard's.
    (log,) = sorted(p for p in (out / "logs").glob("*.mcap") if p != earlier)
    topics = topics_and_schemas(log)
    assert topics["/rover-rect/scene"] == "foxglove.SceneUpdate"
    assert topics["/rover-rect/tf"] == "foxglove.FrameTransform"
    assert topics["/rover-rect/pose"] == "foxglove.PosesInFrame"
    assert topics["/rover-rect/decision"] == "roverguard.schemas.records.DecisionRecord"
    assert "/decision" not in topics
    logged: list[int] = []
    with log.open("rb") as stream:
        for _, _channel, message in make_reader(stream).iter_messages(
            topics=["/rover-rect/decision"]
        ):
            logged.append(json.loads(message.data)["record"]["seq"])
    # At the decision rate: every decision made while subscribed reached the client
    # (the feed drops only when full, and the status says so).
    window = [seq for seq in logged if min(live) <= seq <= max(live)]
    assert len(live) > 20 and sorted(live) == window
    text = stdout.decode()
    assert "guarantee: PASS" in text  # the earlier file was not audited
    assert "\x1b" not in text  # no colour codes in a pipe
    for line in text.splitlines():
        if not line.startswith("picture: "):  # a path, as long as the machine's
            assert len(line) <= 80, line


def test_the_shipped_layout_is_the_generated_one_and_names_real_channels() -> None:
    from roverguard.decisionlog.scene import SCENE_TOPICS, foxglove_layout
    from roverguard.sim.demo import DEMO_WORLDS

    vehicles = [f"rover-{world}" for world in DEMO_WORLDS]
    shipped = json.loads((ROOT / "deploy" / "foxglove" / "roverguard-demo.json").read_text())
    assert shipped == foxglove_layout(vehicles)
    known = {f"/{v}/{s}" for v in vehicles for s in [*SCENE_TOPICS, "decision", "status"]}
    scene = shipped["configById"]["3D!scene"]["topics"]
    assert scene and set(scene) <= known
    plotted = [p["value"].split("{")[0] for p in shipped["configById"]["Plot!speed"]["paths"]]
    assert plotted and set(plotted) <= known


def test_a_gateway_config_with_a_foxglove_section_serves_the_live_view(tmp_path: Path) -> None:
    from roverguard.gateway.service import build

    plan = ROOT / "sim" / "worlds" / "rect.toml"
    config = tmp_path / "gateway.toml"
    config.write_text(
        f'plan = "{plan}"\n[engine]\nvehicle = "r9"\n[engine.params]\n'
        "A = 3.5\nB = 1.5\nT = 0.1\neps = 1.0\n[log]\nenabled = false\n"
        f'[zenoh]\nmode = "peer"\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
        "[foxglove]\nport = 0\n"
    )
    service = build(config)
    try:
        assert service.live_view is not None and service.live_view.port > 0
        assert service.gateway.live is not None and service.gateway.live.vehicle == "r9"
        assert service.gateway.status().live_dropped == 0
    finally:
        service.close()


def test_a_torn_log_with_the_scene_recovers_and_verifies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from roverguard.decisionlog.recover import recover

    (path,) = scene_simulation(tmp_path, monkeypatch)
    torn = tmp_path / "torn.mcap"
    data = path.read_bytes()
    torn.write_bytes(data[: len(data) * 2 // 3])  # killed mid-run: no summary
    report = recover(torn, tmp_path / "recovered.mcap")
    assert verify_chain(tmp_path / "recovered.mcap") is None
    records = [e for e in open_log(tmp_path / "recovered.mcap")]
    assert report.records == len(records) > 0  # the scene is copied, not counted
    assert "foxglove.SceneUpdate" in topics_and_schemas(tmp_path / "recovered.mcap").values()
