"""The networked demo as a smoke test: gateway, vehicle and controller over Zenoh."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from roverguard.gateway.decision_log import verify_chain

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_demo_smoke(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    # A relative --out, as in the Quick start (run from tmp_path).
    result = subprocess.run(
        [sys.executable, "-m", "roverguard.gateway.cli", "demo", "--out", "demo",
         "--worlds", "rect", "--budget", "8", "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "safety violations: 0" in result.stdout
    logs = sorted((out / "logs").glob("*.mcap"))
    assert logs and verify_chain(logs[0]) is None
    assert (out / "summary.txt").exists()
    decisions = int(result.stdout.split("rect")[1].split()[1])
    assert decisions > 100  # it really drove: ~40 decisions/s for 8 s
