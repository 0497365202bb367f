"""The Zenoh bridge: key expressions under ``<prefix>/<vehicle>/``.

| key          | direction | payload                          |
|--------------|-----------|----------------------------------|
| ``setpoint`` | in        | ``Setpoint`` (untrusted)         |
| ``state``    | in        | ``StateSample`` (trusted sensing)|
| ``plan``     | in        | a plan file as JSON (trusted)    |
| ``command``  | out       | ``Command``, express, REAL_TIME  |
| ``decision`` | out       | ``DecisionRecord``               |
| ``status``   | queryable | ``Status``                       |
| ``status``   | out       | ``Status``, every status_period_s |

Payloads are msgspec Structs from ``schemas/``, msgpack by default, JSON selectable.
Inputs larger than ``MAX_MESSAGE_BYTES`` (setpoint, state) or ``MAX_PLAN_BYTES`` (plan)
are refused unread: a malformed setpoint (the gateway brakes) or a rejected input, logged
with the payload's first ``OVERSIZED_LOG_BYTES``. Commands are sent with congestion
control DROP: a stalled subscriber never stalls a decision.
Multicast scouting and gossip are off unless configured on: peers are found only at
the configured endpoints.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import msgspec
import zenoh
from roverguard.adapters.base import GatewayPort
from roverguard.schemas.messages import Command, Setpoint, StateSample
from roverguard.schemas.records import DecisionRecord
from roverguard.schemas.zenoh import ZenohConfig

MAX_MESSAGE_BYTES = 16 * 1024
"""Largest setpoint or state payload accepted (a JSON one is a few hundred bytes)."""
MAX_PLAN_BYTES = 4 * 1024 * 1024
"""Largest plan payload accepted (the paper's plans have up to about 80 segments)."""
OVERSIZED_LOG_BYTES = 256
"""How much of a refused oversized payload the log keeps."""
COMMAND_WAIT_BEFORE_DROP_US = 10_000
"""Longest a command put waits for room before it is dropped (a tenth of the paper's T)."""
REAL_TIME_QUEUE_BATCHES = 16
"""Depth of the REAL_TIME transmit queue (Zenoh's default is 2)."""

Encoding = Literal["msgpack", "json"]


def session_config(
    *,
    mode: str = "peer",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    multicast_scouting: bool = False,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints; scouting off unless asked for."""
    conf = zenoh.Config()
    conf.insert_json5("mode", msgspec.json.encode(mode).decode())
    conf.insert_json5("connect/endpoints", msgspec.json.encode(connect or []).decode())
    conf.insert_json5("listen/endpoints", msgspec.json.encode(listen or []).decode())
    flag = "true" if multicast_scouting else "false"
    conf.insert_json5("scouting/multicast/enabled", flag)
    conf.insert_json5("scouting/gossip/enabled", flag)
    return conf


def open_session(config: ZenohConfig, *, base_dir: str | Path | None = None) -> zenoh.Session:
    """A session from our config: endpoints, scouting off, and the security settings
    (TLS, user-password identity, access control) of adapters/zenoh_security.py."""
    # Imported here: zenoh_security builds on session_config from this module.
    from roverguard.adapters.zenoh_security import build_config

    conf = build_config(config, base_dir=base_dir)
    # Commands are sent with congestion control DROP (see ZenohBridge.start): a put
    # waits at most COMMAND_WAIT_BEFORE_DROP_US for room in the REAL_TIME queue, then
    # drops (the command expires at its valid_until and the actuator brakes). Zenoh's
    # defaults (2 batches, 1 ms) dropped commands whenever this busy host delayed the
    # transmit task by a millisecond; a deeper queue and 10 ms bound the stall instead.
    conf.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        str(COMMAND_WAIT_BEFORE_DROP_US),
    )
    conf.insert_json5("transport/link/tx/queue/size/real_time", str(REAL_TIME_QUEUE_BATCHES))
    return zenoh.open(conf)


class AdapterSession:
    """An adapter's Zenoh session: the one it was given (several adapters may share it;
    its giver closes it), or else one it opens from ``config`` on ``open`` and closes on
    ``close``. ``base_dir``: what the config's relative paths (TLS files) are against."""

    def __init__(
        self, config: ZenohConfig, given: zenoh.Session | None, base_dir: str | Path | None
    ) -> None:
        self._config = config
        self._owned = given is None
        self._base_dir = base_dir
        self._session = given

    def open(self) -> zenoh.Session:
        """The session, opened now if it is the adapter's own and not open yet."""
        if self._session is None:
            self._session = open_session(self._config, base_dir=self._base_dir)
        return self._session

    def close(self) -> None:
        """Close the session if the adapter opened it (a given one stays open)."""
        if self._owned and self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]
            self._session = None


class Codec:
    """msgpack or JSON encoding of schema structs, one decoder per type."""

    def __init__(self, encoding: Encoding) -> None:
        self.encoding = encoding
        self._encoder: Any = (
            msgspec.msgpack.Encoder() if encoding == "msgpack" else msgspec.json.Encoder()
        )
        self._decoders: dict[type[Any], Any] = {}

    def encode(self, value: msgspec.Struct) -> bytes:
        data: bytes = self._encoder.encode(value)
        return data

    def decode(self, data: bytes, struct_type: type[Any]) -> Any:
        decoder = self._decoders.get(struct_type)
        if decoder is None:
            decoder = (
                msgspec.msgpack.Decoder(struct_type)
                if self.encoding == "msgpack"
                else msgspec.json.Decoder(struct_type)
            )
            self._decoders[struct_type] = decoder
        return decoder.decode(data)


def keys(prefix: str, vehicle: str) -> dict[str, str]:
    base = f"{prefix.rstrip('/')}/{vehicle}"
    return {
        name: f"{base}/{name}"
        for name in ("setpoint", "state", "plan", "command", "decision", "status")
    }


class ZenohBridge:
    """Adapter: Zenoh subscriptions in, command and decision publications out."""

    name = "zenoh"

    def __init__(
        self,
        config: ZenohConfig,
        vehicle: str,
        *,
        session: zenoh.Session | None = None,
        on_plan: Callable[[bytes], str | None] | None = None,
        base_dir: Path | None = None,
    ) -> None:
        self.config = config
        self.vehicle = vehicle
        self.codec = Codec(config.encoding)
        self.keys = keys(config.prefix, vehicle)
        self._session = AdapterSession(config, session, base_dir)
        self._on_plan = on_plan
        self._port: GatewayPort | None = None
        self._declared: list[Any] = []
        self._command_pub: Any = None
        self._decision_pub: Any = None
        self._lock = threading.Lock()
        self._status_stop = threading.Event()
        self._status_thread: threading.Thread | None = None
        self.counters = {
            "setpoints": 0,
            "states": 0,
            "malformed": 0,
            "oversized": 0,
            "commands": 0,
            "plans": 0,
        }

    def start(self, port: GatewayPort) -> None:
        self._port = port
        session = self._session.open()
        self._command_pub = session.declare_publisher(
            self.keys["command"],
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            # DROP, not BLOCK: a stalled subscriber must not stall the gateway, which
            # sends under its decision lock (found in review: a SIGSTOPped subscriber
            # held every decision and the watchdog for 5 s). A dropped command expires
            # at its valid_until and the actuator side brakes.
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._decision_pub = session.declare_publisher(
            self.keys["decision"], priority=zenoh.Priority.DATA
        )
        self._declared += [
            session.declare_subscriber(self.keys["setpoint"], self._on_setpoint),
            session.declare_subscriber(self.keys["state"], self._on_state),
            session.declare_subscriber(self.keys["plan"], self._on_plan_sample),
            session.declare_queryable(self.keys["status"], self._on_status),
            self._command_pub,
            self._decision_pub,
        ]
        if self.config.status_period_s > 0:
            # Off the decision path: its own thread, lowest priority, DROP (a fleet
            # view that stalls must not hold anything the gateway does).
            status_pub = session.declare_publisher(
                self.keys["status"],
                priority=zenoh.Priority.BACKGROUND,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._declared.append(status_pub)
            self._status_stop.clear()
            self._status_thread = threading.Thread(
                target=self._publish_status,
                args=(status_pub, port, self.config.status_period_s),
                name="roverguard-zenoh-status",
                daemon=True,
            )
            self._status_thread.start()

    def _publish_status(self, publisher: Any, port: GatewayPort, period_s: float) -> None:
        """The status, every ``period_s``, for fleet views (``roverguard fleet status``)."""
        while not self._status_stop.wait(period_s):
            with contextlib.suppress(Exception):  # the session closing under us
                publisher.put(self.codec.encode(port.status()))

    # -- in ----------------------------------------------------------------------------
    def _oversized(
        self, sample: zenoh.Sample, payload: zenoh.ZBytes, limit: int
    ) -> tuple[str, bytes] | None:
        """(error, the payload's head for the log) when the untrusted payload is larger
        than ``limit``: it is refused before it is copied or decoded (a 100 MB setpoint
        held the decision lock for longer than T, found in review)."""
        size = len(payload)
        if size <= limit:
            return None
        self.counters["oversized"] += 1
        head = payload.to_bytes()[:OVERSIZED_LOG_BYTES]
        return f"at {sample.key_expr}: payload of {size} bytes exceeds {limit}", head

    def _decoded(self, sample: zenoh.Sample, struct_type: type[Any]) -> tuple[Any, bytes, str]:
        """(the untrusted payload decoded as ``struct_type``, its bytes, ""), or (None,
        the bytes or their head for the log, why) for an oversized or undecodable one
        (counted as malformed)."""
        payload = sample.payload  # each read of the attribute makes a new object
        oversized = self._oversized(sample, payload, MAX_MESSAGE_BYTES)
        if oversized is not None:
            self.counters["malformed"] += 1
            return None, oversized[1], oversized[0]
        raw = payload.to_bytes()
        try:
            return self.codec.decode(raw, struct_type), raw, ""
        except (msgspec.ValidationError, msgspec.DecodeError) as error:
            self.counters["malformed"] += 1
            return None, raw, f"at {sample.key_expr}: {error}"

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        port = self._port
        if port is None:
            return
        self.counters["setpoints"] += 1
        setpoint, raw, error = self._decoded(sample, Setpoint)
        if error:
            port.on_malformed_setpoint(error, transport=self.name, raw=raw)
            return
        port.on_setpoint(setpoint, transport=self.name, raw=raw)

    def _on_state(self, sample: zenoh.Sample) -> None:
        port = self._port
        if port is None:
            return
        self.counters["states"] += 1
        state, raw, error = self._decoded(sample, StateSample)
        if error:
            port.on_rejected_input("state", error, transport=self.name, raw=raw)
            return
        port.on_state(state, transport=self.name)

    def _on_plan_sample(self, sample: zenoh.Sample) -> None:
        port = self._port
        self.counters["plans"] += 1
        payload = sample.payload
        oversized = self._oversized(sample, payload, MAX_PLAN_BYTES)
        if oversized is not None:
            if port is not None:
                port.on_rejected_input("plan", oversized[0], transport=self.name, raw=oversized[1])
            return
        raw = payload.to_bytes()
        error = "no plan handler" if self._on_plan is None else self._on_plan(raw)
        if error is not None and port is not None:
            port.on_rejected_input("plan", error, transport=self.name, raw=raw)

    def _on_status(self, query: zenoh.Query) -> None:
        port = self._port
        if port is None:
            return
        query.reply(self.keys["status"], self.codec.encode(port.status()))

    # -- out ---------------------------------------------------------------------------
    def send_command(self, command: Command) -> None:
        if self._command_pub is None:
            return
        self._command_pub.put(self.codec.encode(command))
        self.counters["commands"] += 1

    def send_decision(self, record: DecisionRecord) -> None:
        publisher = self._decision_pub
        # Encoding a decision costs the decision path a few microseconds: skip it when
        # nobody subscribes (the log has every decision anyway).
        if publisher is None or not publisher.matching_status.matching:
            return
        publisher.put(self.codec.encode(record))

    def report(self) -> dict[str, object]:
        return dict(self.counters)

    def close(self) -> None:
        self._status_stop.set()
        if self._status_thread is not None:
            self._status_thread.join(timeout=2.0)
            self._status_thread = None
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self._declared.clear()
        self._command_pub = self._decision_pub = None
        self._session.close()
