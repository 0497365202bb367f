"""The live view: a Foxglove WebSocket server (foxglove-sdk) showing each vehicle's run.

Never on the decision path. The gateway's only work per record is ``LiveFeed.offer``:
one length check and a deque append (no lock, no wake-up: the view's thread polls),
after the command is out and the record handed to the log. A feed holding
``queue_limit`` records drops the new one and counts it (``LiveFeed.dropped``), so a
slow or stalled view makes the view miss frames, never a decision wait. The view's own
thread (``LiveView``) drains every feed each ``POLL_S``, builds the scene
(decisionlog/scene.py) and publishes it; the foxglove-sdk server sends from its own
(Rust) threads.

Channels per vehicle (``/<vehicle>/...``): the scene channels of decisionlog/scene.py
(``scene``, ``annulus``, ``markers``, ``rover``, ``tf``, ``pose``, ``plot``), and the
records as logged: ``decision``, ``state`` (JSON, the records' JSON Schemas), and
``status`` (the gateway's ``Status`` with the view's own counters, every
``STATUS_INTERVAL_S``). A client that connects late gets the plan again (the scene is
re-sent every ``PLAN_INTERVAL_S``).

foxglove-sdk is an optional dependency (``pip install 'roverguard[foxglove]'``):
imported only when a view starts, with a clear error if it is missing.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import TYPE_CHECKING, Any

import msgspec
from roverguard.decisionlog.chain import envelope_schema
from roverguard.decisionlog.scene import SCHEMAS, SceneBuilder
from roverguard.gateway.plan import Plan
from roverguard.schemas.messages import Status
from roverguard.schemas.records import DecisionRecord, StateRecord

if TYPE_CHECKING:
    from roverguard.gateway.runtime import Gateway

POLL_S = 0.02
STATUS_INTERVAL_S = 0.5
PLAN_INTERVAL_S = 2.0
MISSING = (
    "the live view needs foxglove-sdk: pip install 'roverguard[foxglove]' "
    "(or pip install foxglove-sdk)"
)


class LiveViewError(Exception):
    """The live view cannot start (foxglove-sdk missing, the port taken)."""


def import_foxglove() -> Any:
    try:
        import foxglove
    except ImportError as error:
        raise LiveViewError(f"{MISSING} ({error})") from None
    return foxglove


class LiveFeed:
    """One gateway's records on their way to the view: a bounded deque, dropped and
    counted when full (module docstring)."""

    def __init__(self, vehicle: str, eps: float, plan: Plan, queue_limit: int = 4096) -> None:
        self.vehicle = vehicle
        self.builder = SceneBuilder(vehicle, eps, plan)
        self.queue_limit = queue_limit
        self._items: collections.deque[tuple[DecisionRecord | StateRecord | Plan, int]] = (
            collections.deque()
        )
        self.offered = 0
        self.dropped = 0

    def offer(self, record: DecisionRecord | StateRecord, wall_ns: int) -> None:
        """Called by the gateway after each decision and state: never blocks."""
        self.offered += 1
        if len(self._items) >= self.queue_limit:
            self.dropped += 1
            return
        self._items.append((record, wall_ns))

    def offer_plan(self, plan: Plan) -> None:
        self._items.append((plan, time.time_ns()))  # rare, never dropped

    def take(self) -> list[tuple[DecisionRecord | StateRecord | Plan, int]]:
        items = []
        while True:
            try:
                items.append(self._items.popleft())
            except IndexError:
                return items


class LiveView:
    """The Foxglove WebSocket server and the thread that feeds it (module docstring)."""

    def __init__(self, port: int = 8765, host: str = "127.0.0.1", name: str = "roverguard"):
        foxglove = import_foxglove()
        self._fg = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._context
            )
        except Exception as error:  # the SDK raises its own error types
            raise LiveViewError(f"live view on {host}:{port}: cannot start: {error}") from None
        self.port: int = self._server.port
        self._feeds: list[tuple[LiveFeed, Gateway | None, dict[str, Any]]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.published = 0
        self.error = ""
        self._thread = threading.Thread(target=self._run, name="roverguard-live-view", daemon=True)
        self._thread.start()

    def _channel(self, topic: str, schema_name: str, schema: bytes) -> Any:
        fg = self._fg
        return fg.Channel(
            topic,
            schema=fg.Schema(name=schema_name, encoding="jsonschema", data=schema),
            message_encoding="json",
            context=self._context,
        )

    def attach(self, gateway: Gateway, queue_limit: int = 4096) -> LiveFeed:
        """Give ``gateway`` a feed into this view (its vehicle's channels)."""
        config = gateway.engine.config
        feed = LiveFeed(config.vehicle, config.params.eps, gateway.engine.plan, queue_limit)
        self.add_feed(feed, gateway)
        gateway.live = feed
        return feed

    def add_feed(self, feed: LiveFeed, gateway: Gateway | None = None) -> None:
        channels: dict[str, Any] = {}
        for topic, schema_name in feed.builder.topics():
            channels[topic] = self._channel(topic, schema_name, SCHEMAS[schema_name])
        for suffix, struct_type in (("decision", DecisionRecord), ("state", StateRecord)):
            topic = f"/{feed.vehicle}/{suffix}"
            name = f"{struct_type.__module__}.{struct_type.__qualname__}"
            channels[topic] = self._channel(topic, name, envelope_schema(struct_type))
        status = f"/{feed.vehicle}/status"
        channels[status] = self._channel(
            status,
            "roverguard.schemas.messages.Status",
            msgspec.json.encode(msgspec.json.schema(Status)),
        )
        with self._lock:
            self._feeds.append((feed, gateway, channels))

    # ---------------------------------------------------------------- the view's thread

    def _run(self) -> None:
        # A view that fails stops viewing, never the gateway: its feeds then fill and
        # drop (counted), and ``error`` says why.
        try:
            self._serve()
        except Exception as error:
            self.error = f"{type(error).__name__}: {error}"

    def _serve(self) -> None:
        encode = msgspec.json.encode
        next_status = next_plan = 0.0
        seq = 0
        while not self._stop.wait(POLL_S):
            now = time.monotonic()
            with self._lock:
                feeds = list(self._feeds)
            for feed, gateway, channels in feeds:
                builder = feed.builder
                if now >= next_plan:
                    for topic, _, data in builder.plan_scene(time.time_ns()):
                        channels[topic].log(data)
                for item, wall_ns in feed.take():
                    if isinstance(item, Plan):
                        builder.set_plan(item)
                        messages = builder.plan_scene(wall_ns)
                    elif isinstance(item, DecisionRecord):
                        messages = builder.decision(item, wall_ns)
                        seq += 1
                        channels[builder.topic("decision")].log(
                            _envelope(seq, encode(item)), log_time=wall_ns
                        )
                    else:
                        messages = builder.state(item, wall_ns)
                        seq += 1
                        channels[builder.topic("state")].log(
                            _envelope(seq, encode(item)), log_time=wall_ns
                        )
                    for topic, _, data in messages:
                        channels[topic].log(data, log_time=wall_ns)
                    self.published += 1
                if gateway is not None and now >= next_status:
                    channels[builder.topic("status")].log(encode(gateway.status()))
            if now >= next_plan:
                next_plan = now + PLAN_INTERVAL_S
            if now >= next_status:
                next_status = now + STATUS_INTERVAL_S

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._server.stop()


def _envelope(seq: int, record: bytes) -> bytes:
    """The log's envelope shape (schemas/log.py) with a zero link: the live records are
    copies for viewing, not chained (the log is the record)."""
    return b'{"seq":%d,"link":"%s","record":%s}' % (seq, b"0" * 64, record)
