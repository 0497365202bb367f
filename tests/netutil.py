"""Helpers for network tests: free loopback ports, Zenoh sessions with scouting off."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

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


def stop(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, timeout: float = 10.0) -> None:
    """Stop a process this test started, by its pid: ``sig``, then SIGKILL after
    ``timeout`` s; always reaped."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def process_env(directory: Path) -> dict[str, str]:
    """The environment for a roverguard subprocess when roverguard is imported from a
    source tree, not installed: the gateway records ``importlib.metadata.version`` in
    its log, so a minimal dist-info (name and version from pyproject.toml) is written
    under ``directory`` and put on PYTHONPATH after the existing entries."""
    project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    name, version = project["project"]["name"], project["project"]["version"]
    info = directory / "dist-meta" / f"{name}-{version}.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    env = dict(os.environ)
    path = env.get("PYTHONPATH", "")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (path, str(info.parent)) if p)
    return env


ROVERGUARD_CLI = [sys.executable, "-m", "roverguard.gateway.cli"]
"""The roverguard command line run from the source tree (the tests' interpreter)."""


def gateway_argv(config: Path, *extra: str) -> list[str]:
    """The command line of a quiet gateway process on ``config`` (``extra`` options after)."""
    return [*ROVERGUARD_CLI, "gateway", "--config", str(config), "--quiet", *extra]
