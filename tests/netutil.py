"""Helpers for network tests: free loopback ports, Zenoh sessions with scouting off."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import zenoh
from roverguard.adapters.zenoh_bridge import session_config


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def client_session(port: int) -> zenoh.Session:
    """A peer that connects only to tcp/127.0.0.1:port (no multicast, no gossip)."""
    return zenoh.open(session_config(mode="peer", connect=[f"tcp/127.0.0.1:{port}"]))


def wait_for(predicate: Callable[[], bool], timeout: float = 5.0, interval: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()
