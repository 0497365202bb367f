"""The networked demo as a smoke test: gateway, vehicle and controller over Zenoh."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from roverguard.decisionlog.reading import verify_chain

pytestmark = [pytest.mark.network, pytest.mark.slow]


def run_demo(cwd: Path, options: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    """``roverguard demo OPTIONS --quiet`` run in ``cwd``, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "roverguard.gateway.cli", "demo", *options, "--quiet"],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def table_rows(stdout: str, world: str) -> list[list[str]]:
    """The cells of ``world``'s rows in the summary's tables, in order: the guarantee
    (world, audit, overspeed, annulus exits, lap), then the driving (world, decisions,
    fallback, off path, max off, ctrl, plant, <vl)."""
    return [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in stdout.splitlines()
        if line.startswith(f"| {world} ")
    ]


def test_demo_smoke(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    # A relative --out, as in the Quick start (run from tmp_path).
    result = run_demo(tmp_path, ["--out", "demo", "--worlds", "rect", "--budget", "8"], 120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "safety violations: 0" in result.stdout
    logs = sorted((out / "logs").glob("*.mcap"))
    assert logs and verify_chain(logs[0]) is None
    assert (out / "summary.txt").exists()
    guarantee, driving = table_rows(result.stdout, "rect")
    assert guarantee[1] == "PASS" and "guarantee: PASS" in result.stdout
    assert int(driving[1]) > 100  # it really drove: ~40 decisions/s for 8 s


def test_demo_mavlink_smoke(tmp_path: Path) -> None:
    """The demo over MAVLink, one world (issue 12, "Permissive"): a gateway process, the
    ArduPilot Rover emulator and the MAVLink PD controller on 127.0.0.1 UDP; the truth
    judged by the theorem (docs/model.md "Theorems": no goal ball entered outside [vl, vh],
    no annulus exit under an accepted command) and the log audited PASS."""
    out = tmp_path / "demo"
    options = ["--transport", "mavlink", "--out", str(out), "--worlds", "rect", "--budget", "12"]
    result = run_demo(tmp_path, options, 40)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "over MAVLink" in result.stdout
    assert "safety violations: 0" in result.stdout, result.stdout
    guarantee, driving = table_rows(result.stdout, "rect")
    assert guarantee[1] == "PASS", result.stdout  # the audit of its log
    logs = sorted((out / "logs").glob("*.mcap"))
    assert logs and verify_chain(logs[0]) is None
    lap, decisions = guarantee[4], int(driving[1])
    assert decisions > 100, result.stdout  # it drove: ~40 decisions/s
    assert lap == "yes" or int(lap.split("/")[0]) >= 1, result.stdout  # and got somewhere
