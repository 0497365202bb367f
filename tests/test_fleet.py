"""A fleet on one Zenoh network (issue 15, deliver 4): gateways as clients of a router,
``roverguard fleet status``, ``fleet demo`` judged on ground truth, and the parallel
audit of a fleet's directory of logs with a summary per vehicle.

Loopback only: the router listens on tcp/127.0.0.1:<free port>, everyone else connects
to it; multicast scouting and gossip are off everywhere. Every process a test starts is
stopped by its pid.
"""

from __future__ import annotations

import io
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from gatewaytoml import engine_toml
from netutil import free_port, stop, wait_for
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.adapters.zenoh_fleet import FleetWatcher, open_router, vehicle_of_key
from roverguard.audit.run import audit
from roverguard.gateway.cli import app
from roverguard.gateway.fleet_status import plain_lines, show
from roverguard.sim import fleet as fleet_module
from roverguard.sim.demo import Child
from roverguard.sim.fleet import FleetResult, gateway_section, rover_names, run_fleet
from typer.testing import CliRunner

pytestmark = [pytest.mark.network, pytest.mark.slow]

PLAN = Path(__file__).resolve().parent.parent / "sim" / "worlds" / "rect.toml"
CLI = [sys.executable, "-m", "roverguard.gateway.cli"]


def gateway_config(tmp_path: Path, vehicle: str, endpoint: str) -> Path:
    config = tmp_path / f"{vehicle}.toml"
    config.write_text(
        f"""
plan = "{PLAN}"
{engine_toml(vehicle)}[log]
directory = "{tmp_path / "logs"}"
stem = "{vehicle}"
{gateway_section(endpoint)}"""
    )
    return config


def listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), 0.5):
            return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def three_gateways(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, list[str]]]:
    """A router process and three sidecar gateway processes, clients of it."""
    tmp_path = tmp_path_factory.mktemp("gateways")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(
        [*CLI, "fleet", "router", "--listen", endpoint], stderr=subprocess.DEVNULL
    )
    gateways: list[subprocess.Popen[bytes]] = []
    vehicles = ["alpha", "bravo", "charlie"]
    try:
        assert wait_for(lambda: listening(port), timeout=60), "the router did not listen"
        for vehicle in vehicles:
            config = gateway_config(tmp_path, vehicle, endpoint)
            gateways.append(
                subprocess.Popen(
                    [*CLI, "gateway", "--config", str(config), "--quiet"],
                    stdout=subprocess.DEVNULL,
                    stderr=(tmp_path / f"{vehicle}.stderr").open("wb"),
                )
            )
        yield endpoint, vehicles
    finally:
        for process in gateways:
            stop(process, timeout=15)
        stop(router, timeout=15)


def test_fleet_status_once_reads_every_gateway_through_the_router(
    three_gateways: tuple[str, list[str]],
) -> None:
    endpoint, vehicles = three_gateways
    command = [*CLI, "fleet", "status", "--connect", endpoint, "--once", "--expect", "3"]
    result = subprocess.run(
        [*command, "--wait", "60", "--json"], capture_output=True, text=True, timeout=90
    )
    assert result.returncode == 0, result.stderr
    items = json.loads(result.stdout)
    assert sorted(item["vehicle"] for item in items) == vehicles
    for item in items:
        assert item["status"]["vehicle"] == item["vehicle"]
        assert item["status"]["state"] in ("waiting", "running")
    # The table, not on a terminal: plain fixed-width lines, a header and one per vehicle.
    table = CliRunner().invoke(app, [*command[len(CLI) :], "--wait", "30"])
    assert table.exit_code == 0, table.output
    lines = table.stdout.splitlines()
    assert lines[0].split()[:3] == ["vehicle", "state", "ok"]
    assert [line.split()[0] for line in lines[1:]] == vehicles
    assert all(len(line) <= 80 for line in lines)


def test_fleet_watcher_follows_published_statuses(
    three_gateways: tuple[str, list[str]],
) -> None:
    """Without a query, from the publications alone (``status_period_s``), and the
    decision rate appears once two statuses came."""
    import zenoh

    endpoint, vehicles = three_gateways
    session = zenoh.open(session_config(mode="client", connect=[endpoint]))
    try:
        watcher = FleetWatcher(session)
        assert watcher.wait_for(3, timeout_s=60)
        assert [e.key_vehicle for e in watcher.snapshot()] == vehicles
        assert wait_for(lambda: all(e.rate is not None for e in watcher.snapshot()), 30)
        watcher.close()
    finally:
        session.close()  # type: ignore[no-untyped-call]


def test_fleet_status_with_no_router_answer_exits_1() -> None:
    """A router with no gateway: --once finds nobody, says so, exits 1."""
    port = free_port()
    router = open_router([f"tcp/127.0.0.1:{port}"])
    try:
        result = subprocess.run(
            [*CLI, "fleet", "status", "--connect", f"tcp/127.0.0.1:{port}", "--once",
             "--wait", "0.5"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        router.close()  # type: ignore[no-untyped-call]
    assert result.returncode == 1
    assert "no vehicle answered" in result.stderr


def test_names_and_keys() -> None:
    assert rover_names(4, ("rect", "turns", "clover")) == [
        ("rover01-rect", "rect"),
        ("rover02-turns", "turns"),
        ("rover03-clover", "clover"),
        ("rover04-rect", "rect"),
    ]
    assert vehicle_of_key("roverguard/rover01-rect/status", "roverguard") == "rover01-rect"
    assert vehicle_of_key("fleet/a/status", "fleet/") == "a"
    assert plain_lines([], 0.0, 3.0)[0].startswith("vehicle")


def test_fleet_status_follows_in_plain_lines_when_not_a_terminal() -> None:
    """Not --once, not a terminal: one timestamped line per vehicle per refresh until
    stopped."""
    from roverguard.adapters.zenoh_fleet import VehicleStatus
    from roverguard.schemas.messages import Status

    status = Status(
        vehicle="alpha", healthy=True, state="running", decisions=40, accepted=39,
        fallbacks=1, rejected_setpoints=1, malformed=0, plant_failures=0,
        current_waypoint="s_mid", waypoints_reached=2, config_hash="h",
    )  # fmt: skip
    entry = VehicleStatus("alpha", status, time.monotonic(), 20.0)
    out = io.StringIO()
    stop = threading.Event()
    refreshes: list[int] = []

    def snapshot() -> list[VehicleStatus]:
        refreshes.append(1)
        if len(refreshes) >= 2:
            stop.set()
        return [entry]

    code = show(snapshot, once=False, json_out=False, interval_s=0.01, stale_after_s=3.0,
                stop=stop, out=out)  # fmt: skip
    assert code == 0
    lines = out.getvalue().splitlines()
    assert len(lines) == 4  # two refreshes: a header and alpha's line each
    cells = lines[1].split()
    assert cells[1:8] == ["alpha", "running", "yes", "20.0", "40", "97.5", "1"]
    assert cells[8] == "s_mid(2)"


def test_fleet_demo_stops_every_process_on_ctrl_c(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C (KeyboardInterrupt) once the fleet is up: every process the demo started
    (router, gateway, vehicle, controller) has exited when run_fleet returns."""
    started: list[Child] = []
    real_spawn = fleet_module.spawn

    def spawn(args: list[str], role: str, stderr_path: Path) -> Child:
        child = real_spawn(args, role, stderr_path)
        started.append(child)
        return child

    def interrupted_watch(rovers: list[object], watcher: object, *_: object) -> None:
        assert watcher.wait_for(len(rovers), 60)  # type: ignore[attr-defined]
        raise KeyboardInterrupt

    monkeypatch.setattr(fleet_module, "spawn", spawn)
    monkeypatch.setattr(fleet_module, "_watch", interrupted_watch)
    with pytest.raises(KeyboardInterrupt):
        run_fleet(tmp_path, rovers=1, budget_s=30.0, progress=False, audit=False)
    assert sorted(child.role for child in started) == [
        "controller", "gateway", "router", "vehicle",
    ]  # fmt: skip
    assert all(child.process.poll() is not None for child in started)


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory: pytest.TempPathFactory) -> FleetResult:
    out = tmp_path_factory.mktemp("fleet")
    return run_fleet(out, rovers=2, budget_s=5.0, progress=False, workers=2)


def test_fleet_demo_two_rovers_is_safe_on_ground_truth(fleet_run: FleetResult) -> None:
    result = fleet_run
    assert result.failures == []
    assert [r.vehicle for r in result.rovers] == ["rover01-rect", "rover02-turns"]
    for rover in result.rovers:
        assert rover.judgement is not None
        assert len(rover.truth) > 100, rover.vehicle  # it was watched while it drove
        assert rover.decisions > 50, rover.vehicle  # and it drove: ~20 decisions/s
        assert rover.actuated, rover.vehicle
        assert rover.judgement.safe, (rover.vehicle, rover.judgement.summary())
    assert result.violations == 0
    assert "safety violations: 0" in result.summary
    assert result.audit_ok, result.audit_lines
    # Each rover's log is its own (named by its vehicle id).
    logs = sorted((result.out / "logs").glob("*.mcap"))
    assert {p.name.split("-")[0] for p in logs} == {"rover01", "rover02"}


def test_parallel_audit_of_a_fleet_directory_per_vehicle(fleet_run: FleetResult) -> None:
    logs = fleet_run.out / "logs"
    report = audit([logs], workers=2)
    # The vehicle of each run comes from its log's metadata.
    assert [v.vehicle for v in report.vehicles] == ["rover01-rect", "rover02-turns"]
    assert report.exit_code == 0
    result = subprocess.run(
        [*CLI, "audit", str(logs), "--summary", "--workers", "2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    assert [line.split(":")[0] for line in lines] == [
        "audit rover01-rect",
        "audit rover02-turns",
        "audit total",
    ]
    assert all(": PASS - " in line for line in lines)
