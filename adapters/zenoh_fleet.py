"""A fleet on one Zenoh network: the router and the fleet's status feed.

Each rover runs its own sidecar gateway (``roverguard gateway``, ``[zenoh] mode =
"client"``, connected to the router). The router is a Zenoh session in router mode
(``roverguard fleet router``; where a ``zenohd`` binary is available it does the same
job). Every gateway publishes its ``Status`` on ``<prefix>/<vehicle>/status`` each
``[zenoh] status_period_s`` and answers queries on the same key (adapters/zenoh_bridge.py);
``FleetWatcher`` subscribes to ``<prefix>/*/status`` and queries it once at the start,
so a view has every vehicle at once instead of after one period.

Multicast scouting and gossip stay off: the router listens on explicit endpoints and
everyone else connects to it.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import Codec, Encoding, session_config
from roverguard.schemas.messages import Status


def open_router(listen: Sequence[str]) -> zenoh.Session:
    """A Zenoh router listening on ``listen`` (e.g. ``tcp/127.0.0.1:7447``), scouting
    and gossip off: clients and peers reach it only at those endpoints."""
    if not listen:
        raise ValueError("a router needs at least one listen endpoint, e.g. tcp/127.0.0.1:7447")
    return zenoh.open(session_config(mode="router", listen=list(listen)))


def serve_router(
    listen: Sequence[str], stop: threading.Event, on_listening: Callable[[], None] | None = None
) -> None:
    """Run a router until ``stop`` is set; ``on_listening`` once it listens."""
    session = open_router(listen)
    try:
        if on_listening is not None:
            on_listening()
        stop.wait()
    finally:
        session.close()  # type: ignore[no-untyped-call]


def status_key(prefix: str) -> str:
    """The key expression of every vehicle's status under ``prefix``."""
    return f"{prefix.rstrip('/')}/*/status"


def vehicle_of_key(key: str, prefix: str) -> str:
    """``<prefix>/<vehicle>/status`` -> ``<vehicle>``."""
    head = prefix.rstrip("/") + "/"
    rest = key[len(head) :] if key.startswith(head) else key
    return rest.removesuffix("/status")


RATE_WINDOW_S = 0.2
"""Shortest interval a decision rate is measured over."""


@dataclass
class VehicleStatus:
    """The latest status of one vehicle, when it came, and its decision rate."""

    key_vehicle: str  # the vehicle as named by the key expression
    status: Status
    received_s: float  # time.monotonic() at receipt
    rate: float | None = None  # decisions per second over the last RATE_WINDOW_S or more
    base_s: float = 0.0  # where the rate is measured from: time ...
    base_decisions: int = 0  # ... and the decision count then

    @property
    def vehicle(self) -> str:
        return self.status.vehicle or self.key_vehicle


class FleetWatcher:
    """Every vehicle's latest ``Status`` under ``prefix``, from the subscription and an
    initial query; undecodable samples are counted, not fatal (one bad gateway must not
    blind the view of the others)."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        prefix: str = "roverguard",
        encoding: Encoding = "msgpack",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.prefix = prefix
        self.codec = Codec(encoding)
        self._session = session
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[str, VehicleStatus] = {}
        self._changed = threading.Condition(self._lock)
        self.undecodable = 0
        self._subscriber = session.declare_subscriber(status_key(prefix), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._take(str(sample.key_expr), sample.payload.to_bytes())

    def _take(self, key: str, data: bytes) -> None:
        try:
            status: Status = self.codec.decode(data, Status)
        except (msgspec.DecodeError, msgspec.ValidationError):
            with self._lock:
                self.undecodable += 1
            return
        now = self._clock()
        name = vehicle_of_key(key, self.prefix)
        with self._changed:
            previous = self._latest.get(name)
            entry = VehicleStatus(name, status, now, None, now, status.decisions)
            if previous is not None:
                entry.rate = previous.rate
                entry.base_s, entry.base_decisions = previous.base_s, previous.base_decisions
                # A query reply and a publication can come a few ms apart: the rate is
                # taken over at least RATE_WINDOW_S.
                elapsed = now - previous.base_s
                if elapsed >= RATE_WINDOW_S and status.decisions >= previous.base_decisions:
                    entry.rate = (status.decisions - previous.base_decisions) / elapsed
                    entry.base_s, entry.base_decisions = now, status.decisions
                elif status.decisions < previous.base_decisions:  # the gateway restarted
                    entry.rate, entry.base_s, entry.base_decisions = None, now, status.decisions
            self._latest[name] = entry
            self._changed.notify_all()

    def query(self, timeout_s: float = 2.0) -> None:
        """Ask every gateway's status queryable now (replies are taken as they come)."""
        for reply in self._session.get(status_key(self.prefix), timeout=timeout_s):
            ok = reply.ok
            if ok is not None:
                self._take(str(ok.key_expr), ok.payload.to_bytes())

    def snapshot(self) -> list[VehicleStatus]:
        with self._lock:
            return sorted(self._latest.values(), key=lambda v: v.key_vehicle)

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Until ``count`` vehicles are known, or ``timeout_s`` passed."""
        deadline = self._clock() + timeout_s
        with self._changed:
            while len(self._latest) < count:
                left = deadline - self._clock()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.1))
            return True

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._subscriber.undeclare()  # type: ignore[no-untyped-call]
