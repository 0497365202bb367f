"""``roverguard demo``: the gateway, simulated vehicles and PD controllers over Zenoh.

For each world (Rect, Turns, Clover) at once: a gateway (in this process, on its own
Zenoh endpoint ``tcp/127.0.0.1:<free port>``, logging to MCAP), a simulated vehicle and
an untrusted PD controller (each its own process, connected only to that endpoint;
multicast scouting and gossip off). The demo watches the vehicles' ground truth against
the safety property of MODEL.md "Theorems", shows progress, then audits the logs,
prints a summary and saves a picture of the trajectories over the plans' annuli.

Time: the worlds are driven ``time_scale`` times faster than real time (default 2):
with T/c, A c^2, B c^2 and speed limits x c the model is the paper's setting dilated
(see ``roverguard.sim.zenoh_nodes``), so every guarantee carries over. Rect and Turns
finish a lap inside the default budget; Clover's lap (7.6 km) takes longer than a
minute, so the demo drives as much of it as the budget allows (``roverguard sim study``
drives full laps in-process).

Safety violations (exit status 1 if any): entering a goal ball faster than vh, or
leaving the annulus of the decision in force. Arriving slower than vl is reported apart:
it is what braking (the fallback) does, and no hazard.

A vehicle or controller process that ends before the demo stops it is a failure of the
demo (``DemoResult.failures``, exit status 1): the demo stops at once and reports the
process's exit status and the tail of its stderr. Each process's stderr goes to a file
(``<out>/processes/<world>-<role>.stderr``), never to a pipe nobody reads, so a chatty
process cannot block on a full pipe and its last words are kept.
"""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.gateway.plan import Plan, load_plan
from roverguard.gateway.service import Service, build
from roverguard.schemas.messages import Command
from roverguard.schemas.plan import PlanFile
from roverguard.schemas.records import DecisionRecord
from roverguard.sim.runner import PAPER_PARAMS, DecisionCircle, RunResult, TruthTracker
from roverguard.sim.worlds import world_path
from roverguard.sim.zenoh_nodes import Truth, truth_key

DEMO_WORLDS = ("rect", "turns", "clover")
# How much of a failed process's stderr the demo reports.
STDERR_TAIL_LINES = 12
STDERR_TAIL_BYTES = 4096


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def scaled_plan_file(world: str, time_scale: float, out: Path) -> Path:
    """The world's plan with speed limits x time_scale, as JSON (geometry unchanged)."""
    data = tomllib.loads(world_path(world).read_text(encoding="utf-8"))
    plan_file = msgspec.convert(data, PlanFile)
    waypoints = tuple(
        msgspec.structs.replace(wp, vl=wp.vl * time_scale, vh=wp.vh * time_scale)
        for wp in plan_file.waypoints
    )
    scaled = msgspec.structs.replace(plan_file, waypoints=waypoints)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(msgspec.json.encode(scaled))
    return out


@dataclass
class Child:
    """A process of one world (its vehicle or controller), its stderr in a file."""

    role: str
    process: subprocess.Popen[bytes]
    stderr_path: Path
    # Its exit status if it ended before the demo stopped it (a failure), else None.
    early_exit: int | None = None

    def failure(self, world: str) -> str | None:
        """What went wrong, with the tail of its stderr; None if it ran until stopped."""
        if self.early_exit is None:
            return None
        code = self.early_exit
        how = f"was killed by signal {-code}" if code < 0 else f"exited with status {code}"
        tail = stderr_tail(self.stderr_path)
        said = f"; its stderr ({self.stderr_path}) ends:\n{tail}" if tail else "; no stderr"
        return f"{world} {self.role} {how} before the demo stopped it{said}"


def stderr_tail(path: Path) -> str:
    """The last lines of a process's stderr file, indented (empty if none or unreadable)."""
    try:
        with path.open("rb") as handle:
            size = handle.seek(0, 2)
            handle.seek(max(0, size - STDERR_TAIL_BYTES))
            data = handle.read()
    except OSError:
        return ""
    lines = data.decode("utf-8", "replace").rstrip().splitlines()[-STDERR_TAIL_LINES:]
    return "\n".join(f"    {line}" for line in lines)


def spawn(args: list[str], role: str, stderr_path: Path) -> Child:
    """Start a process with its stdout discarded and its stderr written to a file."""
    stderr_path.parent.mkdir(parents=True, exist_ok=True)
    with stderr_path.open("wb") as stderr:  # the child keeps its own descriptor
        process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=stderr)
    return Child(role=role, process=process, stderr_path=stderr_path)


@dataclass
class WorldRun:
    """One world of the demo: its gateway, processes and ground-truth checks."""

    world: str
    vehicle: str
    plan: Plan
    service: Service
    port: int
    processes: list[Child] = field(default_factory=list)
    result: RunResult | None = None
    tracker: TruthTracker | None = None
    circle: DecisionCircle | None = None
    trajectory: list[tuple[float, float, str]] = field(default_factory=list)
    underspeed: int = 0
    overspeed: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    started_ns: int = 0
    finished_ns: int | None = None

    # CommandSink: every decision the gateway sends also updates the decision circle.
    name = "demo-truth"

    def send_command(self, command: Command) -> None:
        return None

    def send_decision(self, record: DecisionRecord) -> None:
        state, command = record.state, record.command
        if state is not None and command is not None:
            with self.lock:
                self.circle = DecisionCircle(state.east, state.north, state.psi, command.k)

    def on_truth(self, truth: Truth) -> None:
        with self.lock:
            if self.tracker is None or self.result is None or self.finished_ns is not None:
                return
            target = self.plan.waypoint(self.tracker.target)
            entering = (
                math.hypot(target.east - truth.east, target.north - truth.north) <= self.plan_eps
            )
            if entering and truth.v > target.vh:
                self.overspeed += 1
            elif entering and truth.v < target.vl:
                self.underspeed += 1
            before = self.result.goal_violations
            self.tracker.check(
                self.result,
                truth.east,
                truth.north,
                truth.v,
                self.service.gateway.current_waypoint(),
            )
            self.result.goal_violations = before  # counted above, split by direction
            if (
                self.circle is not None
                and self.circle.distance(truth.east, truth.north) > self.plan_eps
            ):
                self.result.annulus_violations += 1
            self.trajectory.append((truth.east, truth.north, truth.source))
            if self.tracker.laps >= 1 or self.tracker.at_end:
                self.finished_ns = time.monotonic_ns()

    plan_eps: float = PAPER_PARAMS.eps


def _config_text(plan_file: Path, port: int, log_dir: Path, vehicle: str, time_scale: float) -> str:
    p = PAPER_PARAMS
    c = time_scale
    return f"""
plan = "{plan_file}"
status_interval_s = 0.5
[engine]
vehicle = "{vehicle}"
max_setpoint_age_s = 0.05
max_state_age_s = {p.T / c}
# One host, one clock stamps the states, the setpoints and the gateway's decisions:
# the skew between them is 0; 1 ms bounds it with room to spare.
max_clock_skew_s = 0.001
watchdog_guard_s = {0.01 / c}
[engine.params]
A = {p.A * c * c}
B = {p.B * c * c}
T = {p.T / c}
eps = {p.eps}
[log]
directory = "{log_dir}"
stem = "{vehicle}"
[zenoh]
mode = "router"
listen = ["tcp/127.0.0.1:{port}"]
"""


@dataclass
class DemoResult:
    runs: list[WorldRun]
    out: Path
    picture: Path | None
    summary: str
    violations: int
    # One message per process that ended before the demo stopped it (see ``Child``).
    failures: list[str] = field(default_factory=list)


def run_demo(
    out: Path,
    *,
    worlds: tuple[str, ...] = DEMO_WORLDS,
    controller: str = "PD3",
    vehicle_kind: str = "ideal",
    time_scale: float = 2.0,
    budget_s: float = 45.0,
    progress: bool = True,
) -> DemoResult:
    """Run the demo; every process it starts is stopped before it returns."""
    out = out.resolve()  # the generated configs name their plan and log paths absolutely
    out.mkdir(parents=True, exist_ok=True)
    c = time_scale
    runs: list[WorldRun] = []
    sessions: list[zenoh.Session] = []
    decoder = msgspec.msgpack.Decoder(Truth)
    try:
        for world in worlds:
            vehicle = f"rover-{world}"
            plan_file = scaled_plan_file(world, c, out / "plans" / f"{world}.json")
            port = free_port()
            config = out / "config" / f"{world}.toml"
            config.parent.mkdir(parents=True, exist_ok=True)
            config.write_text(_config_text(plan_file, port, out / "logs", vehicle, c))
            service = build(config)
            service.start()
            run = WorldRun(
                world=world, vehicle=vehicle, plan=load_plan(plan_file), service=service, port=port
            )
            run.result = RunResult(world=world, controller=controller, vehicle=vehicle_kind, seed=0)
            run.tracker = TruthTracker(run.plan, PAPER_PARAMS.eps)
            service.gateway.attach(run)
            runs.append(run)
            session = zenoh.open(session_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
            sessions.append(session)

            def on_truth(sample: zenoh.Sample, run: WorldRun = run) -> None:
                with contextlib.suppress(msgspec.DecodeError):
                    run.on_truth(decoder.decode(sample.payload.to_bytes()))

            session.declare_subscriber(truth_key(vehicle), on_truth)
            common = [
                "--connect", f"tcp/127.0.0.1:{port}", "--plan", str(plan_file), "--vehicle", vehicle,
                "--A", str(PAPER_PARAMS.A * c * c), "--B", str(PAPER_PARAMS.B * c * c),
                "--T", str(PAPER_PARAMS.T / c), "--eps", str(PAPER_PARAMS.eps),
            ]  # fmt: skip
            node = [sys.executable, "-m", "roverguard.sim.zenoh_nodes"]
            stderr_dir = out / "processes"
            roles = (
                ("vehicle", ["--kind", vehicle_kind, "--sensor-period", str(0.02 / c)]),
                ("controller", ["--controller", controller, "--control-period", str(0.05 / c)]),
            )
            for role, options in roles:
                run.processes.append(
                    spawn(
                        [*node, role, *common, *options],
                        role,
                        stderr_dir / f"{world}-{role}.stderr",
                    )
                )
        started = time.monotonic_ns()
        for run in runs:
            run.started_ns = started
        _watch(runs, budget_s, progress)
    finally:
        for run in runs:
            for child in run.processes:
                child.early_exit = child.process.poll()
                if child.early_exit is None:
                    child.process.terminate()
            for child in run.processes:
                try:
                    child.process.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    child.process.kill()
                    child.process.wait()
            run.service.close()
        for session in sessions:
            session.close()  # type: ignore[no-untyped-call]
    picture = _picture(runs, out / "demo.png")
    summary, violations = _summary(runs, c)
    failures = [
        message
        for run in runs
        for child in run.processes
        if (message := child.failure(run.world)) is not None
    ]
    (out / "summary.txt").write_text("\n".join([summary, *failures]) + "\n")
    return DemoResult(
        runs=runs,
        out=out,
        picture=picture,
        summary=summary,
        violations=violations,
        failures=failures,
    )


def _watch(runs: list[WorldRun], budget_s: float, progress: bool) -> None:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    deadline = time.monotonic() + budget_s
    columns = (
        TextColumn("{task.description:>8}"),
        BarColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, disable=not progress, transient=False) as bar:
        tasks = {
            run.world: bar.add_task(run.world, total=len(run.plan.waypoints), info="starting")
            for run in runs
        }
        while time.monotonic() < deadline:
            for run in runs:
                status = run.service.gateway.status()
                reached = run.tracker.reached if run.tracker else 0
                done = "lap done" if run.finished_ns else f"v→{status.current_waypoint}"
                bar.update(
                    tasks[run.world],
                    completed=min(reached, len(run.plan.waypoints)),
                    info=f"{done}  decisions {status.decisions}  fallbacks {status.fallbacks}",
                )
            if all(run.finished_ns is not None for run in runs):
                break
            if any(child.process.poll() is not None for run in runs for child in run.processes):
                break  # a vehicle or controller died: the demo has failed (run_demo reports it)
            time.sleep(0.2)


def _summary(runs: list[WorldRun], time_scale: float) -> tuple[str, int]:
    lines = [
        f"roverguard demo: {len(runs)} worlds over Zenoh on 127.0.0.1, time scale {time_scale:g}",
        f"{'world':8} {'lap':>5} {'decisions':>9} {'accepted':>9} {'fallbacks':>9} "
        f"{'ctrl-fail':>9} {'plant-fail':>10} {'overspeed':>9} {'annulus':>7} {'below vl':>8}",
    ]
    violations = 0
    for run in runs:
        status = run.service.gateway.status()
        result = run.result
        assert result is not None and run.tracker is not None
        lap = "yes" if run.finished_ns else f"{run.tracker.reached}/{len(run.plan.waypoints)}"
        monitor_rejects = run.service.gateway.engine.counters.rejected.get("monitor", 0)
        world_violations = run.overspeed + result.annulus_violations
        violations += world_violations
        lines.append(
            f"{run.world:8} {lap:>5} {status.decisions:9d} {status.accepted:9d} {status.fallbacks:9d} "
            f"{monitor_rejects:9d} {status.plant_failures:10d} {run.overspeed:9d} "
            f"{result.annulus_violations:7d} {run.underspeed:8d}"
        )
    lines.append(f"safety violations: {violations}")
    failed = [
        f"{run.world} {child.role}"
        for run in runs
        for child in run.processes
        if child.early_exit is not None
    ]
    if failed:
        lines.append(f"processes that ended early (demo FAILED): {', '.join(failed)}")
    return "\n".join(lines), violations


def _picture(runs: list[WorldRun], path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Wedge
    except ImportError:
        return None
    from roverguard.gateway.plan import ArcBand, LineBand, segment_bands

    figure, axes = plt.subplots(1, len(runs), figsize=(6 * len(runs), 6), squeeze=False)
    for axis, run in zip(axes[0], runs, strict=True):
        for band in segment_bands(run.plan, PAPER_PARAMS.eps):
            if isinstance(band, LineBand):
                (e0, n0), (e1, n1) = band.start, band.end
                axis.plot([e0, e1], [n0, n1], color="0.8", linewidth=4, solid_capstyle="butt")
            elif isinstance(band, ArcBand):
                start = math.degrees(band.start_angle)
                end = start + math.degrees(band.sweep)
                lo, hi = min(start, end), max(start, end)
                axis.add_patch(
                    Wedge(band.centre, band.outer_radius, lo, hi,
                          width=band.outer_radius - band.inner_radius, color="0.8")
                )  # fmt: skip
        plotted = False
        for source, colour in (
            ("accepted", "tab:green"),
            ("fallback", "tab:red"),
            ("expired", "tab:orange"),
        ):
            points = [(e, n) for e, n, s in run.trajectory if s == source]
            if points:
                east, north = zip(*points, strict=True)
                axis.scatter(east, north, s=1, color=colour, label=source, zorder=3)
                plotted = True
        wps = list(run.plan.waypoints.values())
        axis.scatter([w.east for w in wps], [w.north for w in wps], s=8, color="k", marker="x")
        axis.set_title(f"{run.world}: trajectory over the annuli")
        axis.set_aspect("equal")
        if plotted:
            axis.legend(loc="upper right", markerscale=6)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path
