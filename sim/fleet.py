"""``roverguard fleet demo --rovers N``: N simulated rovers on one Zenoh network.

One Zenoh router (``roverguard fleet router``, a process: a Zenoh session in router
mode, listening on ``tcp/127.0.0.1:<free port>``, scouting and gossip off). Per rover,
across the worlds in turn (rover 1 on Rect, 2 on Turns, 3 on Clover, 4 on Rect, ...),
three processes, each a Zenoh client of the router: its own sidecar gateway
(``roverguard gateway``, logging to MCAP through its log process), the simulated vehicle
and the untrusted PD controller (``roverguard.sim.zenoh_nodes``). Every rover has its
own vehicle id, so its keys are ``<prefix>/<vehicle>/...`` and its log is its own.

While the rovers drive, this process follows the fleet's statuses (``<prefix>/*/status``,
the same feed as ``roverguard fleet status``) and collects every rover's ground truth
(``sim/<vehicle>/truth``) and the commands as its actuators received them
(``sim/<vehicle>/actuated``). After the run each rover is judged on its ground truth by
``roverguard.sim.ground_truth.judge`` (docs/model.md "Theorems": a goal ball entered
with v outside [vl, vh] under an accepted command, or an exit from the annulus of the
accepted command in force, is a safety violation), then the fleet's logs are audited in
parallel (``roverguard.audit.audit``, one worker process per log up to
``workers``) with a per-vehicle summary.

Every process is stopped by its pid when the demo ends, on an error and on Ctrl-C
(controllers first, then the gateways, which brake and close their logs while the
vehicles still listen, then the vehicles, then the router). A process that ends before
that fails the demo (its stderr tail is reported), as in ``roverguard demo``.

Each run writes under ``<out>/run-<time>/`` so the audit sees only this run's logs.
"""

from __future__ import annotations

import contextlib
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.adapters.zenoh_fleet import FleetWatcher
from roverguard.gateway.plan import Plan, load_plan
from roverguard.schemas.model import ModelParams
from roverguard.sim.demo import (
    DEMO_WORLDS,
    Child,
    _config_text,
    _stop_children,
    log_stats,
    scaled_params,
    scaled_plan_file,
    spawn,
    world_logs,
)
from roverguard.sim.ground_truth import Judgement, ReceivedCommand, TruthSample, judge
from roverguard.sim.ports import free_port
from roverguard.sim.zenoh_nodes import Actuated, Truth

PREFIX = "roverguard"
STATUS_PERIOD_S = 0.5
STARTUP_TIMEOUT_S = 120.0
"""Longest the fleet may take to start (every gateway's first status)."""


def rover_names(rovers: int, worlds: tuple[str, ...]) -> list[tuple[str, str]]:
    """(vehicle id, world) of each rover: the worlds in turn, ids ``rover01-rect``, ..."""
    width = max(2, len(str(rovers)))
    return [
        (f"rover{i + 1:0{width}d}-{worlds[i % len(worlds)]}", worlds[i % len(worlds)])
        for i in range(rovers)
    ]


def wait_listening(port: int, process: Child, timeout_s: float = 30.0) -> None:
    """Until 127.0.0.1:port accepts a TCP connection (the router is up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.process.poll() is not None:
            process.early_exit = process.process.returncode
            raise RuntimeError(process.failure("fleet") or "the router ended")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise RuntimeError(f"the Zenoh router did not listen on 127.0.0.1:{port} in {timeout_s} s")


def router_command(endpoint: str) -> list[str]:
    return [sys.executable, "-m", "roverguard.gateway.cli", "fleet", "router", "--listen", endpoint]


def gateway_section(endpoint: str) -> str:
    """The sidecar's ``[zenoh]``: a client of the fleet's router, publishing its status."""
    return f"""[zenoh]
mode = "client"
connect = ["{endpoint}"]
prefix = "{PREFIX}"
status_period_s = {STATUS_PERIOD_S}
"""


@dataclass
class Rover:
    """One rover of the fleet: its processes, and what its actuators and truth said."""

    vehicle: str
    world: str
    plan: Plan
    processes: list[Child] = field(default_factory=list)
    truth: list[TruthSample] = field(default_factory=list)
    actuated: list[ReceivedCommand] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    collect_until_ns: int | None = None  # truth and commands after this are not judged
    judgement: Judgement | None = None
    decisions: int = 0
    fallbacks: int = 0
    logged_commands: int = 0

    def take_truth(self, truth: Truth) -> None:
        with self.lock:
            if self.collect_until_ns is None or truth.mono_ns <= self.collect_until_ns:
                self.truth.append(
                    TruthSample(truth.mono_ns, truth.east, truth.north, truth.psi, truth.v)
                )

    def take_actuated(self, item: Actuated) -> None:
        with self.lock:
            if self.collect_until_ns is None or item.mono_ns <= self.collect_until_ns:
                self.actuated.append(ReceivedCommand(item.mono_ns, item.command))

    @property
    def violations(self) -> int:
        j = self.judgement
        if j is None:
            return 0
        return j.overspeed + j.underspeed_accepted + j.annulus_exits_accepted


@dataclass
class FleetResult:
    out: Path
    rovers: list[Rover]
    summary: str
    violations: int
    failures: list[str]
    audit_lines: list[str]
    audit_ok: bool


def _subscribe(session: zenoh.Session, by_vehicle: dict[str, Rover]) -> list[object]:
    truth_decoder = msgspec.msgpack.Decoder(Truth)
    actuated_decoder = msgspec.msgpack.Decoder(Actuated)

    def vehicle_of(sample: zenoh.Sample) -> Rover | None:
        parts = str(sample.key_expr).split("/")
        return by_vehicle.get(parts[1]) if len(parts) == 3 else None

    def on_truth(sample: zenoh.Sample) -> None:
        rover = vehicle_of(sample)
        if rover is not None:
            with contextlib.suppress(msgspec.DecodeError):
                rover.take_truth(truth_decoder.decode(sample.payload.to_bytes()))

    def on_actuated(sample: zenoh.Sample) -> None:
        rover = vehicle_of(sample)
        if rover is not None:
            with contextlib.suppress(msgspec.DecodeError):
                rover.take_actuated(actuated_decoder.decode(sample.payload.to_bytes()))

    return [
        session.declare_subscriber("sim/*/truth", on_truth),
        session.declare_subscriber("sim/*/actuated", on_actuated),
    ]


def _watch(
    rovers: list[Rover],
    watcher: FleetWatcher,
    budget_s: float,
    progress: bool,
) -> None:
    """Until every rover has done a lap (per its gateway's status), a process ended, or
    the budget is spent; on a terminal the fleet's status table, live."""
    from roverguard.gateway.fleet_status import rich_table

    laps = {rover.vehicle: len(rover.plan.waypoints) for rover in rovers}

    def done() -> bool:
        entries = {e.key_vehicle: e for e in watcher.snapshot()}
        return all(v in entries and entries[v].status.waypoints_reached >= laps[v] for v in laps)

    def died() -> bool:
        return any(child.process.poll() is not None for r in rovers for child in r.processes)

    live: contextlib.AbstractContextManager[object] = contextlib.nullcontext()
    update: Callable[[], None] = lambda: None  # noqa: E731
    if progress and sys.stdout.isatty():
        from rich.live import Live

        table = Live(rich_table(watcher.snapshot(), time.monotonic(), 3.0), refresh_per_second=2)
        live = table

        def update() -> None:
            table.update(rich_table(watcher.snapshot(), time.monotonic(), 3.0))

    with live:
        # The budget counts from when every gateway is up (its status came): starting
        # dozens of processes on a busy host takes a while.
        startup_end = time.monotonic() + STARTUP_TIMEOUT_S
        while len(watcher.snapshot()) < len(rovers) and not died():
            if time.monotonic() > startup_end:
                raise RuntimeError(
                    f"only {len(watcher.snapshot())} of {len(rovers)} gateways reported "
                    f"their status within {STARTUP_TIMEOUT_S:g} s"
                )
            update()
            time.sleep(0.25)
        deadline = time.monotonic() + budget_s
        while time.monotonic() < deadline and not done() and not died():
            update()
            time.sleep(0.25)
        update()


def run_fleet(
    out: Path,
    *,
    rovers: int = 8,
    worlds: tuple[str, ...] = DEMO_WORLDS,
    controller: str = "PD3",
    vehicle_kind: str = "ideal",
    time_scale: float = 1.0,
    budget_s: float = 40.0,
    workers: int = 2,
    progress: bool = True,
    audit: bool = True,
) -> FleetResult:
    """Run the fleet demo; every process it starts is stopped before it returns."""
    if rovers < 1:
        raise ValueError(f"rovers must be at least 1, got {rovers}")
    c = time_scale
    params = scaled_params(c)
    run_dir = (out / time.strftime("run-%Y%m%d-%H%M%S")).resolve()
    suffix = 1
    while run_dir.exists():
        suffix += 1
        run_dir = (out / time.strftime(f"run-%Y%m%d-%H%M%S-{suffix}")).resolve()
    run_dir.mkdir(parents=True)
    log_dir = run_dir / "logs"
    stderr_dir = run_dir / "processes"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn(router_command(endpoint), "router", stderr_dir / "router.stderr")
    fleet: list[Rover] = []
    session: zenoh.Session | None = None
    watcher: FleetWatcher | None = None
    try:
        wait_listening(port, router)
        session = zenoh.open(session_config(mode="client", connect=[endpoint]))
        plans = {w: scaled_plan_file(w, c, run_dir / "plans" / f"{w}.json") for w in worlds}
        for vehicle, world in rover_names(rovers, worlds):
            fleet.append(Rover(vehicle, world, load_plan(plans[world])))
        by_vehicle = {rover.vehicle: rover for rover in fleet}
        _subscribe(session, by_vehicle)  # undeclared with the session
        watcher = FleetWatcher(session, prefix=PREFIX)
        for rover in fleet:
            _start_rover(rover, plans[rover.world], run_dir, endpoint, params, controller,
                         vehicle_kind, c)  # fmt: skip
        _watch(fleet, watcher, budget_s, progress)
    finally:
        for rover in fleet:  # the controllers first: the gateways brake on silence
            _stop_children([p for p in rover.processes if p.role == "controller"])
        now = time.monotonic_ns()
        for rover in fleet:
            with rover.lock:
                rover.collect_until_ns = now
        _stop_children([p for r in fleet for p in r.processes if p.role == "gateway"])
        _stop_children([p for r in fleet for p in r.processes if p.role == "vehicle"])
        if watcher is not None:
            watcher.close()
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        _stop_children([router])
    failures = [m for r in fleet for child in r.processes if (m := child.failure(r.vehicle))]
    if (m := router.failure("fleet")) is not None:
        failures.append(m)
    for rover in fleet:
        _judge(rover, log_dir, params)
    violations = sum(rover.violations for rover in fleet)
    audit_lines: list[str] = []
    audit_ok = True
    if audit:
        audit_lines, audit_ok = audit_fleet(log_dir, workers)
    summary = fleet_summary(fleet, c, endpoint, violations)
    (run_dir / "summary.txt").write_text("\n".join([summary, *audit_lines, *failures]) + "\n")
    return FleetResult(run_dir, fleet, summary, violations, failures, audit_lines, audit_ok)


def _start_rover(
    rover: Rover,
    plan_file: Path,
    run_dir: Path,
    endpoint: str,
    params: ModelParams,
    controller: str,
    vehicle_kind: str,
    c: float,
) -> None:
    config = run_dir / "config" / f"{rover.vehicle}.toml"
    config.parent.mkdir(parents=True, exist_ok=True)
    text = _config_text(plan_file, run_dir / "logs", rover.vehicle, c, gateway_section(endpoint))
    config.write_text(text)
    python = sys.executable
    common = [
        "--connect", endpoint, "--mode", "client", "--prefix", PREFIX,
        "--plan", str(plan_file), "--vehicle", rover.vehicle,
        "--A", str(params.A), "--B", str(params.B), "--T", str(params.T), "--eps", str(params.eps),
    ]  # fmt: skip
    node = [python, "-m", "roverguard.sim.zenoh_nodes"]
    commands = (
        ("gateway", [python, "-m", "roverguard.gateway.cli", "gateway", "--config", str(config),
                     "--quiet"]),
        ("vehicle", [*node, "vehicle", *common, "--kind", vehicle_kind,
                     "--sensor-period", str(0.02 / c)]),
        ("controller", [*node, "controller", *common, "--controller", controller,
                        "--control-period", str(0.05 / c)]),
    )  # fmt: skip
    stderr_dir = run_dir / "processes"
    for role, args in commands:
        rover.processes.append(spawn(args, role, stderr_dir / f"{rover.vehicle}-{role}.stderr"))


def _judge(rover: Rover, log_dir: Path, params: ModelParams) -> None:
    """The theorem on the rover's ground truth, with the commands as its actuators
    received them; the decision counts from its log."""
    stats = log_stats(world_logs(log_dir, rover.vehicle))
    rover.decisions, rover.fallbacks = stats.decisions, stats.fallbacks
    rover.logged_commands = len(stats.commands)
    with rover.lock:
        truth = sorted(rover.truth, key=lambda t: t.time_ns)
        commands = sorted(rover.actuated, key=lambda c: c.time_ns)
    rover.judgement = judge(rover.plan, params, truth, commands)


def fleet_summary(fleet: list[Rover], time_scale: float, endpoint: str, violations: int) -> str:
    """One line per rover (80 columns), then the verdict."""
    lines = [
        f"roverguard fleet demo: {len(fleet)} rover(s) through one Zenoh router at {endpoint}, "
        f"time scale {time_scale:g}",
        f"{'vehicle':14} {'world':6} {'reached':>7} {'decisions':>9} {'fallbk':>6} "
        f"{'truth':>6} {'over':>4} {'under':>5} {'annulus':>7} {'safe':>4}",
    ]
    for rover in fleet:
        j = rover.judgement
        assert j is not None
        lines.append(
            f"{rover.vehicle:14} {rover.world:6} {len(j.reached):7d} {rover.decisions:9d} "
            f"{rover.fallbacks:6d} {len(rover.truth):6d} {j.overspeed:4d} "
            f"{j.underspeed_accepted:5d} {j.annulus_exits_accepted:7d} "
            f"{'yes' if rover.violations == 0 else 'NO':>4}"
        )
    lines += [
        "on ground truth (sim/ground_truth.py): over = goal balls entered above vh;",
        "under = below vl, annulus = exits from Ann, both under an accepted command",
    ]
    lines.append(f"safety violations: {violations}")
    return "\n".join(lines)


def audit_fleet(log_dir: Path, workers: int) -> tuple[list[str], bool]:
    """The fleet's logs audited in parallel: one line per vehicle and the total."""
    from roverguard.audit.run import summary_lines

    paths = sorted(log_dir.glob("*.mcap"))
    lines = summary_lines(paths, workers=workers)
    return lines, bool(lines) and all(" PASS " in line for line in lines)
