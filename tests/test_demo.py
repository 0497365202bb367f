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


def test_demo_mavlink_smoke(tmp_path: Path) -> None:
    """The demo over MAVLink, one world (issue 12, "Permissive"): a gateway process, the
    ArduPilot Rover emulator and the MAVLink PD controller on 127.0.0.1 UDP; the truth
    judged by the theorem (docs/model.md "Theorems": no goal ball entered outside [vl, vh],
    no annulus exit under an accepted command) and the log audited PASS."""
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "roverguard.gateway.cli", "demo", "--transport", "mavlink",
         "--out", str(out), "--worlds", "rect", "--budget", "12", "--quiet"],
        capture_output=True,
        text=True,
        timeout=40,
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "over MAVLink" in result.stdout
    assert "safety violations: 0" in result.stdout, result.stdout
    assert "audit rover-rect: PASS" in result.stdout, result.stdout
    logs = sorted((out / "logs").glob("*.mcap"))
    assert logs and verify_chain(logs[0]) is None
    row = result.stdout.split("\nrect")[1].split()
    lap, decisions, setpoints = row[0], int(row[1]), int(row[4])
    assert decisions > 100 and setpoints > 100, result.stdout  # it drove: ~40 setpoints/s
    assert lap == "yes" or int(lap.split("/")[0]) >= 1, result.stdout  # and got somewhere
