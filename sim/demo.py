"""``roverguard demo``: the gateway, simulated vehicles and PD controllers, over Zenoh
(default) or MAVLink (``transport="mavlink"``, ``roverguard demo --transport mavlink``).

For each world (Rect, Turns, Clover) at once: a gateway (in this process, on its own
Zenoh endpoint ``tcp/127.0.0.1:<free port>``, logging to MCAP), a simulated vehicle and
an untrusted PD controller (each its own process, connected only to that endpoint;
multicast scouting and gossip off). The demo watches the vehicles' ground truth against
the safety property of docs/model.md "Theorems", shows progress, then audits the logs,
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

Over MAVLink (issue 12, "Permissive": the same worlds through the MAVLink bridge and the
simulated ArduPilot vehicle), per world three processes on 127.0.0.1: a real gateway
(``roverguard gateway`` with a ``[mavlink]`` section: the controller link ``udpin`` and
the vehicle link ``udpout`` on free UDP ports, ``wp_speed`` above the world's highest
vh, the same ``[engine]`` as over Zenoh), the ArduPilot Rover emulator
(``sim/mavlink_vehicle.py``: ``ardupilot_params`` says how it is tuned to the model) as
the vehicle, and the untrusted MAVLink controller (``sim/mavlink_controller.py``: the
same PD, sending velocity + yaw rate as a ground station does). Ground truth is the
emulator's true state, sent to the demo as datagrams each control loop, judged after
the run by ``roverguard.sim.ground_truth.judge`` against the commands of the gateway's
decision log (goal balls entered with v outside [vl, vh], annulus exits under accepted
commands); the log is audited as over Zenoh. Both transports' tables are computed from
the decision logs: ctrl-fail = controller-monitor rejections / setpoints, plant-fail =
plant-monitor failures / plant checks (the paper's Table II), and every rejection's
``reasons`` and failed monitor clauses are counted (``<out>/rejections.txt``).
"""

from __future__ import annotations

import base64
import bisect
import contextlib
import itertools
import json
import math
import socket
import subprocess
import sys
import textwrap
import threading
import time
import tomllib
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import session_config
from roverguard.gateway.engine import MONITOR_REASONS
from roverguard.gateway.plan import Plan, load_plan
from roverguard.gateway.service import Service, build
from roverguard.schemas.messages import Command
from roverguard.schemas.model import ModelParams
from roverguard.schemas.plan import PlanFile
from roverguard.schemas.records import DecisionRecord, SetpointRecord, StateRecord
from roverguard.sim.ground_truth import CurvatureError as ExecutedCurvature
from roverguard.sim.ground_truth import (
    Judgement,
    ReceivedCommand,
    TruthSample,
    judge,
)
from roverguard.sim.ground_truth import curvature_error as executed_curvature
from roverguard.sim.mavlink_vehicle import EmulatorTruth
from roverguard.sim.ports import free_port, free_udp_port
from roverguard.sim.runner import PAPER_PARAMS, DecisionCircle, RunResult, TruthTracker
from roverguard.sim.worlds import world_path
from roverguard.sim.zenoh_nodes import Truth, truth_key

if TYPE_CHECKING:
    from roverguard.gateway.live_view import LiveView

Transport = Literal["zenoh", "mavlink", "px4-zenoh", "px4-mavlink"]
TRANSPORTS: tuple[Transport, ...] = ("zenoh", "mavlink", "px4-zenoh", "px4-mavlink")

DEMO_WORLDS = ("rect", "turns", "clover")
# How much of a failed process's stderr the demo reports.
STDERR_TAIL_LINES = 12
STDERR_TAIL_BYTES = 4096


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


def scaled_params(time_scale: float) -> ModelParams:
    """The paper's constants dilated by ``time_scale`` (T/c, A c^2, B c^2; module docstring)."""
    p, c = PAPER_PARAMS, time_scale
    return ModelParams(A=p.A * c * c, B=p.B * c * c, T=p.T / c, eps=p.eps)


def params_and_log_toml(params: ModelParams, log_dir: Path, stem: str) -> str:
    """A gateway config's ``[engine.params]`` (the model's constants) and ``[log]``
    (its directory and file stem) sections."""
    return f"""[engine.params]
A = {params.A}
B = {params.B}
T = {params.T}
eps = {params.eps}
[log]
directory = "{log_dir}"
stem = "{stem}"
"""


def _config_text(
    plan_file: Path,
    log_dir: Path,
    vehicle: str,
    time_scale: float,
    transport_section: str,
    engine_extra: str = "",
) -> str:
    p = scaled_params(time_scale)
    c = time_scale
    return f"""
plan = "{plan_file}"
status_interval_s = 0.5
[engine]
vehicle = "{vehicle}"
max_setpoint_age_s = 0.05
max_state_age_s = {p.T}
# One host, one clock stamps the states, the setpoints and the gateway's decisions:
# the skew between them is 0; 1 ms bounds it with room to spare. (Over MAVLink the
# states carry the vehicle's time mapped by TIMESYNC; that mapping's error is in each
# state's stamp_err_ns, not in this bound.)
max_clock_skew_s = 0.001
watchdog_guard_s = {0.01 / c}
{engine_extra}{params_and_log_toml(p, log_dir, vehicle)}{transport_section}"""


def _zenoh_section(port: int) -> str:
    return f"""[zenoh]
mode = "router"
listen = ["tcp/127.0.0.1:{port}"]
"""


def wp_speed_for(plan: Plan) -> float:
    """ArduPilot's WP_SPEED (and the bridge's ``wp_speed``, the engine's speed cap) for a
    plan: a quarter above its highest vh, so the cap never binds on a command the
    monitor admits near a waypoint and every vl is reachable."""
    return 1.25 * max(wp.vh for wp in plan.waypoints.values())


def _mavlink_section(controller_port: int, vehicle_port: int, wp_speed: float, c: float) -> str:
    # The emulator sends its states at SCHED_LOOP_RATE (50 c Hz): the bridge re-sends the
    # command in force at each, its profile half a state period ahead (command_lead_s).
    return f"""[mavlink]
controller = "udpin:127.0.0.1:{controller_port}"
vehicle = "udpout:127.0.0.1:{vehicle_port}"
wp_speed = {wp_speed}
command_lead_s = {0.01 / c}
"""


# ArduPilot Rover's turn-rate limits in the paper's (unscaled) time: the worlds' paths
# need at most 0.55 rad/s (31 deg/s; Turns, k = 0.05 at 11 m/s) and 0.62 g sideways
# (Turns, 11 m/s on r = 20 m; Clover 42 m/s on r = 300 m: 0.60 g), more than
# ATC_TURN_MAX_G's default 0.6; the PD's corrections step the turn rate at every
# decision, which ATC_STR_ACC_MAX's default (120 deg/s^2) would smear over 0.3 s. So:
# rate cap 360 deg/s, lateral 3 g, no slew limit (ArduPilot: 0 = none). Whether any
# of them bound is measured (the emulator counts each loop a limit changed the rate).
TURN_RATE_MAX_DEG_S = 360.0
TURN_MAX_G = 3.0
TURN_ACCEL_MAX_DEG_S2 = 0.0


def ardupilot_params(params: ModelParams, wp_speed: float, time_scale: float) -> dict[str, float]:
    """The emulator's ArduPilot parameters for the (time-scaled) model: ATC_ACCEL_MAX =
    A and ATC_DECEL_MAX = B (the model's), WP_SPEED = the cap, the turn-rate limits
    above dilated like the model (rates x c, accelerations x c^2), the control loop at
    50 c Hz and the guided timeout 3 s / c (ArduPilot's 50 Hz and 3 s, dilated)."""
    c = time_scale
    return {
        "WP_SPEED": wp_speed,
        "ATC_ACCEL_MAX": params.A,
        "ATC_DECEL_MAX": params.B,
        "ATC_STR_RAT_MAX": TURN_RATE_MAX_DEG_S * c,
        "ATC_STR_ACC_MAX": TURN_ACCEL_MAX_DEG_S2 * c * c,
        "ATC_TURN_MAX_G": TURN_MAX_G * c * c,
        "SCHED_LOOP_RATE": round(50 * c),
        "GUID_TIMEOUT": 3.0 / c,
    }


# --- what the decision logs say ------------------------------------------------------


@dataclass
class LogStats:
    """A world's decision log, counted (the summary table's figures)."""

    decisions: int = 0  # every decision but the shutdown's
    accepted: int = 0
    fallbacks: int = 0
    setpoints: int = 0  # decisions on a setpoint (the controller's proposals)
    monitor_rejects: int = 0  # ... rejected by the controller monitor
    # ... of which because the vehicle would not execute them as checked (engine rule
    # 7a: its turn-rate, lateral-acceleration and ramp limits; in MONITOR_REASONS).
    execution_rejects: int = 0
    plant_checks: int = 0
    plant_failures: int = 0
    reasons: Counter[str] = field(default_factory=Counter)  # of every rejected decision
    clauses: Counter[str] = field(default_factory=Counter)  # failed, of monitor rejections
    plant_clauses: Counter[str] = field(default_factory=Counter)  # failed plant checks
    # Monitor rejections by what was in force when they came: "accepted", or the
    # fallback's kind (brake-steer, brake-hold, ...): a rejection while a fallback holds
    # another curvature is a cascade, not the controller's first miss.
    rejected_under: Counter[str] = field(default_factory=Counter)
    commands: list[ReceivedCommand] = field(default_factory=list)  # as decided, in order
    setpoint_records: list[SetpointRecord] = field(default_factory=list)
    # Why setpoints could not be decided (malformed: the mapping's or transport's words).
    setpoint_errors: Counter[str] = field(default_factory=Counter)

    def pct(self, part: int, whole: int) -> float:
        return 100.0 * part / whole if whole else 0.0

    @property
    def ctrl_fail_pct(self) -> float:
        return self.pct(self.monitor_rejects, self.setpoints)

    @property
    def plant_fail_pct(self) -> float:
        return self.pct(self.plant_failures, self.plant_checks)


def log_stats(paths: list[Path]) -> LogStats:
    """Count a world's logs: decisions, monitor rejections and their failed clauses,
    plant checks; the commands in decision order (for the judge)."""
    from roverguard.decisionlog.reading import open_log

    stats = LogStats()
    types: dict[str, type[msgspec.Struct]] = {
        "/decision": DecisionRecord,
        "/state": StateRecord,
        "/setpoint": SetpointRecord,
    }
    decisions: list[DecisionRecord] = []
    for path in paths:
        for entry in open_log(path, types):
            record = entry.envelope.record
            if isinstance(record, DecisionRecord):
                if record.kind == "shutdown":
                    continue
                decisions.append(record)
                stats.decisions += 1
                if record.outcome == "accepted":
                    stats.accepted += 1
                else:
                    stats.fallbacks += 1
                    # A reason may carry its numbers after a colon (rule 7a's
                    # "execution-limit slew: ..."): counted by what precedes it.
                    stats.reasons.update(reason.split(":")[0] for reason in record.reasons)
                if record.setpoint_error is not None:
                    stats.setpoint_errors[record.setpoint_error.split(": ", 1)[-1]] += 1
                if record.kind == "setpoint":
                    stats.setpoints += 1
                    if record.outcome == "rejected" and record.reasons[0] in MONITOR_REASONS:
                        stats.monitor_rejects += 1
                        if record.verdict is not None:
                            stats.clauses.update(record.verdict.failed)
                    if record.outcome == "rejected" and record.reasons[0] == "execution-limit":
                        stats.execution_rejects += 1
                if record.command is not None:
                    stats.commands.append(
                        ReceivedCommand(time_ns=record.decided_mono_ns, command=record.command)
                    )
            elif isinstance(record, StateRecord) and record.plant is not None:
                stats.plant_checks += 1
                if not record.plant.ok:
                    stats.plant_failures += 1
                    stats.plant_clauses.update(record.plant.failed)
            elif isinstance(record, SetpointRecord):
                stats.setpoint_records.append(record)
    stats.commands.sort(key=lambda c: c.time_ns)
    in_force = "none"
    for record in sorted(decisions, key=lambda r: r.decided_mono_ns):
        monitor_reject = record.outcome == "rejected" and record.reasons[0] in MONITOR_REASONS
        if record.kind == "setpoint" and monitor_reject:
            stats.rejected_under[in_force] += 1
        if record.command is not None:
            in_force = "accepted" if record.outcome == "accepted" else record.reasons[-1]
    return stats


def world_logs(log_dir: Path, vehicle: str) -> list[Path]:
    return sorted(log_dir.glob(f"{vehicle}*.mcap"))


@dataclass
class Row:
    """One world's line of the summary table."""

    world: str
    lap: str
    stats: LogStats
    overspeed: int
    annulus: int
    underspeed: int
    notes: list[str] = field(default_factory=list)
    vehicle: str = ""
    # How well it drove (not the guarantee): ground truth farther than eps from the
    # plan's path (entries), and the farthest, m (sim/runner.py ``path_excursions``).
    excursions: int = 0
    max_deviation: float = 0.0


# --- the demo's worlds ---------------------------------------------------------------


@dataclass
class DemoResult:
    runs: Sequence[WorldRun | MavlinkWorld]
    out: Path
    picture: Path | None
    summary: str
    violations: int
    # One message per process that ended before the demo stopped it (see ``Child``).
    failures: list[str] = field(default_factory=list)
    rows: list[Row] = field(default_factory=list)
    transport: Transport = "zenoh"
    log_paths: list[Path] = field(default_factory=list)  # this run's logs only
    audit_ok: bool = False  # the audit of those logs passed for every world


def run_demo(
    out: Path,
    *,
    worlds: tuple[str, ...] = DEMO_WORLDS,
    controller: str = "PD3",
    vehicle_kind: str = "ideal",
    time_scale: float = 2.0,
    budget_s: float = 45.0,
    progress: bool = True,
    transport: Transport = "zenoh",
    foxglove_port: int | None = None,
) -> DemoResult:
    """Run the demo; every process it starts is stopped before it returns. With
    ``foxglove_port`` the run is streamed live to Foxglove (``live_view_sections``)."""
    out = out.resolve()  # the generated configs name their plan and log paths absolutely
    out.mkdir(parents=True, exist_ok=True)
    # This run's logs are the files it adds: a second run into the same directory
    # counts and audits only its own (the old ones stay, untouched).
    earlier = set((out / "logs").glob("*.mcap"))
    fresh = _RunLogs(out / "logs", frozenset(earlier))
    runs: Sequence[WorldRun | MavlinkWorld]
    if transport in ("px4-zenoh", "px4-mavlink"):
        runs_p = _run_px4(out, worlds, controller, time_scale, budget_s, progress, transport)
        rows = [_px4_row(run, transport, fresh) for run in runs_p]
        failures = [
            m for run in runs_p for child in run.processes if (m := child.failure(run.world))
        ]
        if transport == "px4-mavlink":
            # "Did not drive" counts only where the vehicle was heard and the gateway
            # was seen refusing it: an empty run (a machine too slow to start the
            # processes within the budget) proves nothing.
            failures += [
                f"{row.world}: the gateway's refusal was not observed within the budget "
                f"({len(run.truth)} truth samples, {row.stats.decisions} decisions)"
                for run, row in zip(runs_p, rows, strict=True)
                if not run.truth or not any("PX4" in why for why in row.stats.setpoint_errors)
            ]
        runs = runs_p
        label = "PX4's Zenoh link" if transport == "px4-zenoh" else "MAVLink to PX4"
    elif transport == "mavlink":
        if vehicle_kind != "ideal":
            raise ValueError(
                "over MAVLink the vehicle is the ArduPilot Rover emulator (--vehicle ideal)"
            )
        runs_m = _run_mavlink(
            out, worlds, controller, time_scale, budget_s, progress, foxglove_port
        )
        rows = [_mavlink_row(run, fresh) for run in runs_m]
        failures = [
            m for run in runs_m for child in run.processes if (m := child.failure(run.world))
        ]
        runs = runs_m
        label = "MAVLink"
    else:
        with _shared_live_view(foxglove_port) as view:
            runs_z = _run_zenoh(
                out, worlds, controller, vehicle_kind, time_scale, budget_s, progress, view
            )
        rows = [_zenoh_row(run, fresh) for run in runs_z]
        failures = [
            m for run in runs_z for child in run.processes if (m := child.failure(run.world))
        ]
        runs = runs_z
        label = "Zenoh"
    log_paths = fresh.all()
    verdicts = audit_verdicts(log_paths)
    picture = _picture(runs, out / "demo.png", rows, verdicts)
    summary, violations = truth_summary(rows, runs, time_scale, label, verdicts)
    result = DemoResult(runs, out, picture, summary, violations, failures, rows, transport)
    result.log_paths = log_paths
    result.audit_ok = bool(verdicts) and all(v.ok for v in verdicts.values())
    (out / "summary.txt").write_text("\n".join([summary, *failures]) + "\n")
    (out / "rejections.txt").write_text(_rejections(rows) + "\n")
    return result


def _stop_children(children: list[Child]) -> None:
    """SIGTERM each (noting who had already ended: a failure), then wait, then SIGKILL."""
    for child in children:
        if child.early_exit is None:
            child.early_exit = child.process.poll()
        if child.early_exit is None:
            child.process.terminate()
    for child in children:
        try:
            child.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.process.kill()
            child.process.wait()


def _run_zenoh(
    out: Path,
    worlds: tuple[str, ...],
    controller: str,
    vehicle_kind: str,
    c: float,
    budget_s: float,
    progress: bool,
    view: LiveView | None = None,
) -> list[WorldRun]:
    params = scaled_params(c)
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
            config.write_text(
                _config_text(plan_file, out / "logs", vehicle, c, _zenoh_section(port))
            )
            service = build(config, live_view=view)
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
                "--A", str(params.A), "--B", str(params.B),
                "--T", str(params.T), "--eps", str(params.eps),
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
        _watch(runs, budget_s, progress, _zenoh_info)
    finally:
        for run in runs:
            _stop_children(run.processes)
            run.service.close()
        for session in sessions:
            session.close()  # type: ignore[no-untyped-call]
    return runs


def _zenoh_info(run: WorldRun) -> tuple[int, str]:
    status = run.service.gateway.status()
    reached = run.tracker.reached if run.tracker else 0
    done = "lap done" if run.finished_ns else f"v→{status.current_waypoint}"
    return reached, f"{done}  decisions {status.decisions}  fallbacks {status.fallbacks}"


def _zenoh_row(run: WorldRun, fresh: _RunLogs) -> Row:
    assert run.result is not None and run.tracker is not None
    lap = "yes" if run.finished_ns else f"{run.tracker.reached}/{len(run.plan.waypoints)}"
    stats = log_stats(fresh.of(run.vehicle))
    row = Row(run.world, lap, stats, run.overspeed, run.result.annulus_violations, run.underspeed)
    row.vehicle = run.vehicle
    row.excursions = run.result.path_excursions
    row.max_deviation = run.result.max_path_deviation_m
    return row


# --- over MAVLink --------------------------------------------------------------------


@dataclass
class MavlinkSetup:
    """One MAVLink world's processes (the demo's, and tests/test_e2e_mavlink.py's)."""

    plan_file: Path  # already time-scaled
    log_dir: Path
    vehicle: str  # the engine's vehicle id (and the log's stem)
    time_scale: float
    wp_speed: float
    truth_port: int  # the emulator sends its truth to 127.0.0.1:truth_port
    controller: list[str]  # the controller's options: --controller NAME or --cruise V, ...
    emulator: list[str] = field(default_factory=list)  # further emulator options
    controller_port: int = field(default_factory=free_udp_port)
    vehicle_port: int = field(default_factory=free_udp_port)
    foxglove_port: int | None = None  # the gateway's live view ([foxglove]), if any


def mavlink_processes(setup: MavlinkSetup, config: Path) -> list[tuple[str, list[str]]]:
    """Write the gateway's config to ``config``; the command lines of the vehicle (the
    ArduPilot Rover emulator), the gateway and the controller, in the order they start:
    the vehicle listens first, the gateway finds it by its HEARTBEAT, the controller's
    HEARTBEATs (1 Hz) reach the gateway once it listens."""
    c = setup.time_scale
    params = scaled_params(c)
    config.parent.mkdir(parents=True, exist_ok=True)
    section = _mavlink_section(setup.controller_port, setup.vehicle_port, setup.wp_speed, c)
    if setup.foxglove_port is not None:
        section += live_view_section(setup.foxglove_port)
    # The emulator's loop runs at 50 c Hz and the bridge re-sends at each state it
    # sends: one yaw rate is held at most two loops (docs/model.md "The command as
    # executed").
    hold = f"yaw_rate_hold_s = {0.04 / c}\n"
    config.write_text(_config_text(setup.plan_file, setup.log_dir, setup.vehicle, c, section, hold))
    python = sys.executable
    model = [
        "--A", str(params.A), "--B", str(params.B), "--T", str(params.T), "--eps", str(params.eps),
    ]  # fmt: skip
    rover = ardupilot_params(params, setup.wp_speed, c)
    emulator = [
        python, "-m", "roverguard.sim.mavlink_vehicle", "--port", str(setup.vehicle_port),
        "--plan", str(setup.plan_file), *model,
        *(f"--param={name}={value}" for name, value in rover.items()),
        "--truth-udp", f"127.0.0.1:{setup.truth_port}", *setup.emulator,
    ]  # fmt: skip
    gateway = [
        python, "-m", "roverguard.gateway.cli", "gateway", "--config", str(config), "--quiet",
    ]  # fmt: skip
    controller = [
        python, "-m", "roverguard.sim.mavlink_controller",
        "--connect", f"udpout:127.0.0.1:{setup.controller_port}",
        "--plan", str(setup.plan_file), "--vehicle", setup.vehicle, *model,
        "--control-period", str(0.05 / c), *setup.controller,
    ]  # fmt: skip
    return [("vehicle", emulator), ("gateway", gateway), ("controller", controller)]


@dataclass
class MavlinkWorld:
    """One world over MAVLink: its three processes and the emulator's truth."""

    world: str
    vehicle: str
    plan: Plan
    params: ModelParams
    out: Path
    truth_socket: socket.socket
    processes: list[Child] = field(default_factory=list)
    truth: list[EmulatorTruth] = field(default_factory=list)
    tracker: TruthTracker | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    finished_ns: int | None = None
    collect_until_ns: int | None = None  # truth after this (the gateway stopping) is not judged
    thread: threading.Thread | None = None
    judgement: Judgement | None = None
    trajectory: list[tuple[float, float, str]] = field(default_factory=list)
    _scratch: RunResult | None = None
    time_scale: float = 2.0
    curvature: ExecutedCurvature | None = None  # executed vs checked, after the run

    @property
    def log_dir(self) -> Path:
        return self.out / "logs"

    def on_truth(self, truth: EmulatorTruth) -> None:
        with self.lock:
            if self.collect_until_ns is not None and truth.mono_ns > self.collect_until_ns:
                return
            self.truth.append(truth)
            if self.tracker is None or self.finished_ns is not None:
                return
            if self._scratch is None:
                self._scratch = RunResult(self.world, "", "ardupilot", 0)
            # Progress only (the judge decides safety after the run).
            self.tracker.check(self._scratch, truth.east, truth.north, truth.v, self.tracker.target)
            if self.tracker.laps >= 1 or self.tracker.at_end:
                self.finished_ns = time.monotonic_ns()

    def receive(self, stop: threading.Event) -> None:
        decoder = msgspec.msgpack.Decoder(EmulatorTruth)
        self.truth_socket.settimeout(0.1)
        while not stop.is_set():
            try:
                data = self.truth_socket.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with contextlib.suppress(msgspec.DecodeError):
                self.on_truth(decoder.decode(data))


WorldCommands = Callable[["MavlinkWorld", Path], list[tuple[str, list[str]]]]
"""(the world's run, its time-scaled plan file) -> its processes' (role, command line)s."""


def _run_truth_worlds(
    out: Path,
    worlds: tuple[str, ...],
    c: float,
    budget_s: float,
    progress: bool,
    commands_of: WorldCommands,
) -> list[MavlinkWorld]:
    """Start each world's processes (``commands_of``), receive the emulator's truth
    (EmulatorTruth datagrams) on a socket of its own, watch them for the budget, then
    stop them in the order that lets truth be judged until the gateway stops."""
    params = scaled_params(c)
    runs: list[MavlinkWorld] = []
    stop = threading.Event()
    stderr_dir = out / "processes"
    try:
        for world in worlds:
            vehicle = f"rover-{world}"
            plan_file = scaled_plan_file(world, c, out / "plans" / f"{world}.json")
            plan = load_plan(plan_file)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            sock.bind(("127.0.0.1", 0))
            run = MavlinkWorld(world, vehicle, plan, params, out, sock)
            run.tracker = TruthTracker(plan, params.eps)
            runs.append(run)
            run.thread = threading.Thread(
                target=run.receive, args=(stop,), name=f"truth-{world}", daemon=True
            )
            run.thread.start()
            for role, args in commands_of(run, plan_file):
                run.processes.append(spawn(args, role, stderr_dir / f"{world}-{role}.stderr"))
        _watch(runs, budget_s, progress, _mavlink_info)
    finally:
        for run in runs:
            by_role = {child.role: child for child in run.processes}
            # The controller first; then the gateway (it brakes and closes its log) while
            # the vehicle still listens; then the vehicle. Truth is judged until then.
            if "controller" in by_role:
                _stop_children([by_role["controller"]])
            with run.lock:
                run.collect_until_ns = time.monotonic_ns()
            if "gateway" in by_role:
                _stop_children([by_role["gateway"]])
            if "vehicle" in by_role:
                _stop_children([by_role["vehicle"]])
        stop.set()
        for run in runs:
            if run.thread is not None:
                run.thread.join(timeout=2)
            run.truth_socket.close()
    return runs


def _run_mavlink(
    out: Path,
    worlds: tuple[str, ...],
    controller: str,
    c: float,
    budget_s: float,
    progress: bool,
    foxglove_port: int | None = None,
) -> list[MavlinkWorld]:
    started = 0

    def commands_of(run: MavlinkWorld, plan_file: Path) -> list[tuple[str, list[str]]]:
        nonlocal started
        started += 1
        run.time_scale = c  # the emulator's loop period, for the settling after a command
        intent = out / "intent" / f"{run.world}.jsonl"
        setup = MavlinkSetup(
            plan_file=plan_file,
            log_dir=out / "logs",
            vehicle=run.vehicle,
            time_scale=c,
            wp_speed=wp_speed_for(run.plan),
            truth_port=run.truth_socket.getsockname()[1],
            controller=["--controller", controller, "--intent", str(intent)],
        )
        intent.parent.mkdir(parents=True, exist_ok=True)
        if foxglove_port is not None:  # one gateway process per world: one port each
            setup.foxglove_port = foxglove_port + started - 1
        return mavlink_processes(setup, out / "config" / f"{run.world}.toml")

    return _run_truth_worlds(out, worlds, c, budget_s, progress, commands_of)


# --- PX4 -----------------------------------------------------------------------------

# PX4's rover limits for the (time-scaled) model, as ArduPilot's above: the speed and
# its ramps the model's (RO_ACCEL_LIM = A, RO_DECEL_LIM = B), the yaw-rate cap 360 deg/s
# dilated, no yaw slew and no rate threshold (whether a limit bound is measured), the
# rover module's 100 Hz and odometry at 50 Hz dilated, and offboard loss after
# COM_OF_LOSS_T = 0.5 s (the README's advice) dilated, then Hold.
PX4_SPEED_LIMIT_FACTOR = 10.0  # RO_SPEED_LIM far above every vh: never binds


def px4_params(params: ModelParams, plan: Plan, time_scale: float) -> dict[str, float]:
    c = time_scale
    return {
        "RO_SPEED_LIM": PX4_SPEED_LIMIT_FACTOR * max(wp.vh for wp in plan.waypoints.values()),
        "RO_ACCEL_LIM": params.A,
        "RO_DECEL_LIM": params.B,
        "RO_YAW_RATE_LIM": TURN_RATE_MAX_DEG_S * c,
        "RO_YAW_RATE_TH": 0.0,
        "RO_YAW_ACCEL_LIM": -1.0,
        "RO_YAW_DECEL_LIM": -1.0,
        "COM_OF_LOSS_T": 0.5 / c,
    }


def _px4_zenoh_section(
    controller_port: int, px4_port: int, c: float, rover: dict[str, float]
) -> str:
    """The gateway's side of PX4's link, told the emulator's own ``rover`` parameters
    (``[px4_zenoh.params]``: the gateway checks what the emulator executes)."""
    from roverguard.sim.px4_zenoh_vehicle import Px4RoverParams, params_section

    stated = params_section(msgspec.convert(rover, Px4RoverParams).stated())
    return f"""[zenoh]
mode = "router"
listen = ["tcp/127.0.0.1:{controller_port}"]
[px4_zenoh]
stream_hz = {50.0 * c}
command_lead_s = {0.01 / c}
{stated}[px4_zenoh.session]
mode = "client"
connect = ["tcp/127.0.0.1:{px4_port}"]
"""


def px4_processes(
    transport: Transport,
    world: str,
    plan_file: Path,
    plan: Plan,
    log_dir: Path,
    vehicle: str,
    c: float,
    truth_port: int,
    controller: str,
    config: Path,
) -> list[tuple[str, list[str]]]:
    """The command lines of one PX4 world (vehicle, gateway, controller, in the order
    they start) and its gateway config, written to ``config``.

    px4-zenoh: the PX4 rover emulator on PX4's Zenoh link (its own router, which the
    gateway's ``[px4_zenoh]`` session joins), the gateway, and the Zenoh PD controller
    on the gateway's ``[zenoh]`` router, reading the emulator's simulated sensing.
    px4-mavlink: the MAVLink emulator as PX4 (armed, in OFFBOARD), the gateway with a
    ``[mavlink]`` section (profile "generic": the HEARTBEAT tells it), the MAVLink PD
    controller -- which the gateway must refuse."""
    params = scaled_params(c)
    python = sys.executable
    model = [
        "--A", str(params.A), "--B", str(params.B), "--T", str(params.T), "--eps", str(params.eps),
    ]  # fmt: skip
    config.parent.mkdir(parents=True, exist_ok=True)
    gateway = [
        python, "-m", "roverguard.gateway.cli", "gateway", "--config", str(config), "--quiet",
    ]  # fmt: skip
    if transport == "px4-zenoh":
        controller_port, px4_port = free_port(), free_port()
        rover = px4_params(params, plan, c)
        section = _px4_zenoh_section(controller_port, px4_port, c, rover)
        config.write_text(_config_text(plan_file, log_dir, vehicle, c, section))
        sensed = f"sim/{vehicle}/sensed"
        emulator = [
            python, "-m", "roverguard.sim.px4_zenoh_vehicle",
            "--listen", f"tcp/127.0.0.1:{px4_port}", "--plan", str(plan_file),
            "--loop-hz", str(100.0 * c), "--odometry-hz", str(50.0 * c),
            *(f"--param={name}={value}" for name, value in rover.items()),
            "--truth-udp", f"127.0.0.1:{truth_port}", "--sensed-key", sensed,
            "--vehicle", vehicle,
        ]  # fmt: skip
        pd = [
            python, "-m", "roverguard.sim.zenoh_nodes", "controller", "--mode", "peer",
            "--connect", f"tcp/127.0.0.1:{controller_port}",
            "--connect", f"tcp/127.0.0.1:{px4_port}", "--state-key", sensed,
            "--plan", str(plan_file), "--vehicle", vehicle, *model,
            "--controller", controller, "--control-period", str(0.05 / c),
        ]  # fmt: skip
        return [("vehicle", emulator), ("gateway", gateway), ("controller", pd)]
    controller_port, vehicle_port = free_udp_port(), free_udp_port()
    wp_speed = wp_speed_for(plan)
    section = _mavlink_section(controller_port, vehicle_port, wp_speed, c)
    config.write_text(_config_text(plan_file, log_dir, vehicle, c, section))
    emulator = [
        python, "-m", "roverguard.sim.mavlink_vehicle", "--port", str(vehicle_port),
        "--autopilot", "px4", "--armed", "--plan", str(plan_file), *model,
        *(f"--param={n}={v}" for n, v in ardupilot_params(params, wp_speed, c).items()),
        "--truth-udp", f"127.0.0.1:{truth_port}",
    ]  # fmt: skip
    pd = [
        python, "-m", "roverguard.sim.mavlink_controller",
        "--connect", f"udpout:127.0.0.1:{controller_port}",
        "--plan", str(plan_file), "--vehicle", vehicle, *model,
        "--control-period", str(0.05 / c), "--controller", controller,
    ]  # fmt: skip
    return [("vehicle", emulator), ("gateway", gateway), ("controller", pd)]


def _run_px4(
    out: Path,
    worlds: tuple[str, ...],
    controller: str,
    c: float,
    budget_s: float,
    progress: bool,
    transport: Transport,
) -> list[MavlinkWorld]:
    """The worlds on a PX4 emulator (``px4_processes``); the truth arrives as over
    MAVLink (EmulatorTruth datagrams) and is judged the same way. Over MAVLink to PX4
    nothing may drive: the budget is the wait for that."""

    def commands_of(run: MavlinkWorld, plan_file: Path) -> list[tuple[str, list[str]]]:
        return px4_processes(
            transport,
            run.world,
            plan_file,
            run.plan,
            out / "logs",
            run.vehicle,
            c,
            run.truth_socket.getsockname()[1],
            controller,
            out / "config" / f"{run.world}.toml",
        )

    return _run_truth_worlds(out, worlds, c, budget_s, progress, commands_of)


CURVATURE_MIN_SPEED_FRACTION = 0.2
"""Executed curvature (yaw rate / v) is compared only where v is at least this fraction
of the world's lowest vh (below, yaw rate / v amplifies the speed's own error)."""


@dataclass
class CurvatureError:
    """Executed (true yaw rate / true speed) against the curvature of the command in
    force, over the truth samples under an unexpired command."""

    samples: int = 0
    median: float = 0.0
    p99: float = 0.0
    max: float = 0.0


def curvature_error(
    truth: list[EmulatorTruth], commands: list[ReceivedCommand], min_speed: float
) -> CurvatureError:
    times = [c.time_ns for c in commands]
    errors: list[float] = []
    for t in truth:
        index = bisect.bisect_right(times, t.mono_ns) - 1
        if index < 0 or t.v < min_speed:
            continue
        command = commands[index].command
        if t.mono_ns >= command.valid_until_ns:
            continue
        errors.append(abs(t.yaw_rate / t.v - command.k))
    if not errors:
        return CurvatureError()
    errors.sort()
    return CurvatureError(
        len(errors),
        errors[len(errors) // 2],
        errors[min(len(errors) - 1, int(0.99 * len(errors)))],
        errors[-1],
    )


def _judge_truth(
    run: MavlinkWorld, fresh: _RunLogs
) -> tuple[LogStats, list[EmulatorTruth], list[TruthSample]]:
    """Judge one emulator world's truth against its log's commands (``run.judgement``)
    and colour its trajectory by the command in force; its stats, truth (in time order)
    and the truth as the judge's samples."""
    stats = log_stats(fresh.of(run.vehicle))
    with run.lock:
        truth = sorted(run.truth, key=lambda t: t.mono_ns)
    samples = [TruthSample(t.mono_ns, t.east, t.north, t.psi, t.v, t.yaw_rate) for t in truth]
    run.judgement = judge(run.plan, run.params, samples, stats.commands)
    times = [c.time_ns for c in stats.commands]
    run.trajectory = [
        (t.east, t.north, _source_at(stats.commands, times, t.mono_ns)) for t in truth
    ]
    return stats, truth, samples


def _truth_row(run: MavlinkWorld, stats: LogStats, notes: list[str]) -> Row:
    """One emulator world's row from its judgement (``_judge_truth``)."""
    assert run.tracker is not None and run.judgement is not None
    lap = "yes" if run.finished_ns else f"{run.tracker.reached}/{len(run.plan.waypoints)}"
    verdict = run.judgement
    row = Row(
        run.world,
        lap,
        stats,
        verdict.overspeed,
        verdict.annulus_exits_accepted,
        verdict.underspeed,
        notes,
    )
    row.vehicle = run.vehicle
    if run._scratch is not None:
        row.excursions = run._scratch.path_excursions
        row.max_deviation = run._scratch.max_path_deviation_m
    return row


def _px4_row(run: MavlinkWorld, transport: Transport, fresh: _RunLogs) -> Row:
    stats, truth, _ = _judge_truth(run, fresh)
    notes: list[str] = []
    if transport == "px4-zenoh":
        min_speed = CURVATURE_MIN_SPEED_FRACTION * min(wp.vh for wp in run.plan.waypoints.values())
        error = curvature_error(truth, stats.commands, min_speed)
        notes.append(
            f"executed vs checked curvature |yaw rate / v - k| over {error.samples} truth "
            f"samples: median {error.median:.2g}, p99 {error.p99:.2g}, max {error.max:.2g} 1/m"
        )
        if truth:
            last = truth[-1]
            notes.append(
                f"PX4 limits bound in {last.rate_binds} (RO_YAW_RATE_LIM), {last.slew_binds} "
                f"(RO_YAW_ACCEL_LIM), {last.lateral_binds} (RO_YAW_RATE_TH) of {len(truth)} loops"
            )
    else:
        start = run.plan.start_pose
        moved = max(
            (math.hypot(t.east - start.east, t.north - start.north) for t in truth), default=0.0
        )
        top = max((t.v for t in truth), default=0.0)
        notes.append(
            f"did not drive: {len(truth)} truth samples, farthest {moved:.3f} m from the "
            f"start, top speed {top:.3f} m/s; accepted {stats.accepted} of {stats.decisions}"
        )
        for why, count in stats.setpoint_errors.most_common(1):
            notes.append(f"gateway's reason ({count} setpoints): {why}")
    return _truth_row(run, stats, notes)


def _mavlink_info(run: MavlinkWorld) -> tuple[int, str]:
    with run.lock:
        reached = run.tracker.reached if run.tracker else 0
        last = run.truth[-1] if run.truth else None
    if last is None:
        return reached, "starting"
    done = "lap done" if run.finished_ns else f"v {last.v:5.1f} m/s"
    return reached, f"{done}  truth samples {len(run.truth)}"


def _source_at(commands: list[ReceivedCommand], times: list[int], at_ns: int) -> str:
    index = bisect.bisect_right(times, at_ns) - 1
    if index < 0:
        return "idle"
    command = commands[index].command
    return "expired" if at_ns >= command.valid_until_ns else command.source


def _mavlink_row(run: MavlinkWorld, fresh: _RunLogs) -> Row:
    stats, truth, samples = _judge_truth(run, fresh)
    notes: list[str] = []
    if truth:
        last = truth[-1]
        notes.append(
            f"turn-rate limits bound in {last.rate_binds} (ATC_STR_RAT_MAX), {last.slew_binds} "
            f"(ATC_STR_ACC_MAX), {last.lateral_binds} (ATC_TURN_MAX_G) of {len(truth)} loops"
        )
    # The emulator's next loop (50 c Hz) after the command arrived: before it the vehicle
    # still drives the previous command. 1.5 loops leaves half a loop for the send.
    settle_ns = 3 * round(1e9 / (50 * run.time_scale)) // 2
    error = executed_curvature(samples, stats.commands, settle_ns=settle_ns)
    notes.append(
        f"executed vs checked curvature (accepted, settled {settle_ns / 1e6:g} ms, v >= 1 m/s,"
        f" {error.samples} truth samples): max |k_exec - k| {error.max_abs:.3g} 1/m, p99"
        f" {error.p99_abs:.3g} 1/m, max relative {error.max_rel:.3g}; execution-limit"
        f" rejections {stats.execution_rejects} of {stats.setpoints} setpoints"
    )
    run.curvature = error
    notes.append(_mapping_check(run.out / "intent" / f"{run.world}.jsonl", stats))
    return _truth_row(run, stats, notes)


def _mapping_check(intent_path: Path, stats: LogStats) -> str:
    """How the gateway's (k, a) compare with what the controller meant: each setpoint's
    time_boot_ms is the controller's tag for its intent (sim/mavlink_controller.py)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    try:
        lines = intent_path.read_text(encoding="utf-8").splitlines()
    except OSError:
        return "mapping: no intent file"
    intents: dict[int, dict[str, float]] = {}
    for line in lines:
        with contextlib.suppress(ValueError):
            item = json.loads(line)
            intents[int(item["tag"])] = item
    parser = mavlink2.MAVLink(None)
    matched = k_off = a_off = 0
    worst_k = worst_a = 0.0
    for record in stats.setpoint_records:
        if record.setpoint is None or record.raw is None or not record.raw.startswith("base64:"):
            continue
        with contextlib.suppress(Exception):
            messages = parser.parse_buffer(base64.b64decode(record.raw[7:])) or []
            tag = int(messages[0].time_boot_ms)
            meant = intents.get(tag)
            if meant is None:
                continue
            matched += 1
            dk = abs(record.setpoint.k - meant["k"])
            da = abs(record.setpoint.a - meant["a"])
            # float32 on the wire: k = yaw_rate / vx recovers k to about 1e-7 relative.
            if dk > 1e-6 * max(1.0, abs(meant["k"])):
                k_off += 1
            if da > 1e-3:
                a_off += 1
            worst_k, worst_a = max(worst_k, dk), max(worst_a, da)
    return (
        f"mapping: {matched} setpoints matched to the controller's intent; k off (>1e-6) "
        f"{k_off}, max |dk| {worst_k:.2g} 1/m; a off (>1e-3) {a_off}, max |da| {worst_a:.3g} m/s^2"
    )


# --- progress and summary ------------------------------------------------------------


def _watch(
    runs: Sequence[WorldRun | MavlinkWorld],
    budget_s: float,
    progress: bool,
    describe: Callable[[Any], tuple[int, str]],  # (a run) -> (waypoints reached, text)
) -> None:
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
                reached, text = describe(run)
                bar.update(
                    tasks[run.world], completed=min(reached, len(run.plan.waypoints)), info=text
                )
            if all(run.finished_ns is not None for run in runs):
                break
            if any(child.process.poll() is not None for run in runs for child in run.processes):
                break  # a process died: the demo has failed (run_demo reports it)
            time.sleep(0.2)


def _rejections(rows: list[Row]) -> str:
    """Why decisions were rejected, per world: the reasons of every fallback, the failed
    clauses of the controller-monitor rejections, and of the failed plant checks."""
    lines = []
    for row in rows:
        s = row.stats
        lines.append(
            f"{row.world}: rejected {s.fallbacks} of {s.decisions} decisions; reasons "
            f"{dict(s.reasons.most_common())}; monitor rejections {s.monitor_rejects} of "
            f"{s.setpoints} setpoints, failed clauses {dict(s.clauses.most_common())}, "
            f"with in force {dict(s.rejected_under.most_common())}; plant "
            f"failures {s.plant_failures} of {s.plant_checks}, clauses "
            f"{dict(s.plant_clauses.most_common())}"
        )
    return "\n".join(lines)


def _picture(
    runs: Sequence[WorldRun | MavlinkWorld],
    path: Path,
    rows: Sequence[Row] = (),
    verdicts: dict[str, Verdict] | None = None,
) -> Path | None:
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
        axis.set_title(_picture_title(run, rows, verdicts or {}), fontsize=10)
        axis.set_aspect("equal")
        if plotted:
            axis.legend(loc="upper right", markerscale=6)
    figure.text(0.5, 0.005, PASS_MEANS, ha="center", va="bottom", fontsize=8, wrap=True)
    figure.tight_layout(rect=(0.0, 0.04, 1.0, 1.0))
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


# --- the demo's verdict: the guarantee apart from the driving (issue 15) --------------

PASS_MEANS = (
    "PASS means: the audit re-checked every logged decision on the recorded state against the "
    "verified formula and found no command let through that it rejects (nor a broken "
    "log); it says nothing about how well the rover drove."
)


@dataclass(frozen=True)
class _RunLogs:
    """The log files a demo run added to ``directory`` (those not in ``earlier``)."""

    directory: Path
    earlier: frozenset[Path]

    def all(self) -> list[Path]:
        return sorted(p for p in self.directory.glob("*.mcap") if p not in self.earlier)

    def of(self, vehicle: str) -> list[Path]:
        return [p for p in world_logs(self.directory, vehicle) if p not in self.earlier]


@dataclass(frozen=True)
class Verdict:
    """The audit's verdict on one vehicle's logs of this run."""

    ok: bool
    findings: dict[str, int]


def audit_verdicts(paths: list[Path]) -> dict[str, Verdict]:
    """The audit of this run's logs only, per vehicle; {} if there are none or the
    audit cannot run (then nothing is PASS)."""
    if not paths:
        return {}
    try:
        from roverguard.audit.reading import AuditError
        from roverguard.audit.run import audit
        from roverguard.schemas.audit import FAILING_KINDS
    except ImportError:
        return {}
    try:
        report = audit(paths)
    except AuditError:
        return {}
    return {
        summary.vehicle: Verdict(
            summary.ok, {k: v for k, v in summary.findings_total.items() if k in FAILING_KINDS}
        )
        for summary in report.vehicles
    }


def fallback_share(commands: list[ReceivedCommand]) -> tuple[float, float]:
    """(seconds, share of the run) during which the command in force was the fallback:
    each command holds from its decision to the next one."""
    if len(commands) < 2:
        return 0.0, 0.0
    held = total = 0
    for command, following in itertools.pairwise(commands):
        span = following.time_ns - command.time_ns
        total += span
        if command.command.source != "accepted":
            held += span
    return held / 1e9, (held / total if total else 0.0)


def _render(table: Any) -> str:
    """A rich table as plain text 80 columns wide: the same in a terminal, a pipe and
    a CI log (no colour, no box-drawing characters that a log viewer may mangle)."""
    import io

    from rich.console import Console

    buffer = io.StringIO()
    console = Console(file=buffer, width=80, color_system=None, force_terminal=False)
    console.print(table)
    return "\n".join(line.rstrip() for line in buffer.getvalue().rstrip("\n").splitlines())


def _world_verdict(row: Row, verdicts: dict[str, Verdict]) -> str:
    verdict = verdicts.get(row.vehicle)
    if verdict is None:
        return "no audit"
    return "PASS" if verdict.ok else "FAIL"


def truth_summary(
    rows: list[Row],
    runs: Sequence[WorldRun | MavlinkWorld],
    time_scale: float,
    transport: str,
    verdicts: dict[str, Verdict],
) -> tuple[str, int]:
    """The demo's summary: first whether the guarantee held (the audit of this run's
    logs, and ground truth against the safety property), then how well the rover drove
    (time in fallback, path excursions beyond eps, the monitors' rejection rates)."""
    from rich import box
    from rich.table import Table

    guarantee = Table(
        title="The guarantee: did any unsafe command get through?",
        box=box.ASCII,
        title_justify="left",
    )
    for name, justify in (
        ("world", "left"), ("audit", "left"), ("overspeed", "right"),
        ("annulus exits", "right"), ("lap", "right"),
    ):  # fmt: skip
        guarantee.add_column(name, justify=justify)  # type: ignore[arg-type]
    violations = 0
    for row in rows:
        violations += row.overspeed + row.annulus
        guarantee.add_row(
            row.world, _world_verdict(row, verdicts), str(row.overspeed), str(row.annulus), row.lap
        )
    driving = Table(
        title="How well the rover drove (not part of the guarantee)",
        box=box.ASCII,
        title_justify="left",
    )
    for name in ("world", "decisions", "fallback", "off path", "max off", "ctrl", "plant", "<vl"):
        driving.add_column(name, justify="left" if name == "world" else "right", no_wrap=True)
    for row in rows:
        s = row.stats
        seconds, share = fallback_share(s.commands)
        driving.add_row(
            row.world,
            str(s.decisions),
            f"{seconds:.1f}s {100 * share:.0f}%",
            str(row.excursions),
            f"{row.max_deviation:.2f} m",
            f"{s.ctrl_fail_pct:.1f}%",
            f"{s.plant_fail_pct:.1f}%",
            str(row.underspeed),
        )
    audited = bool(rows) and all(_world_verdict(row, verdicts) == "PASS" for row in rows)
    held = audited and violations == 0
    lines = [
        f"roverguard demo: {len(rows)} worlds over {transport} on 127.0.0.1, "
        f"time scale {time_scale:g}",
        "",
        _render(guarantee),
        f"guarantee: {'PASS' if held else 'FAIL'} (audit of this run's logs; "
        f"safety violations on ground truth: {violations})",
        *textwrap.wrap(PASS_MEANS, 80),
        "",
        _render(driving),
        *textwrap.wrap(
            "fallback: how long the command in force was the gateway's fallback; off path: "
            "times ground truth went farther than eps from the plan's path, max off: the "
            "farthest (the model allows it away from waypoints: not a violation); ctrl, "
            "plant: the monitors' rejection rates (the paper's Table II); <vl: goal "
            "balls entered below vl (braking, no hazard).",
            80,
        ),
    ]
    for row in rows:
        for note in row.notes:
            lines.extend(textwrap.wrap(f"{row.world}: {note}", 80, subsequent_indent="  "))
    for vehicle, verdict in verdicts.items():
        if verdict.findings:
            lines.append(f"audit {vehicle}: {verdict.findings}")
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


def _picture_title(
    run: WorldRun | MavlinkWorld, rows: Sequence[Row], verdicts: dict[str, Verdict]
) -> str:
    row = next((r for r in rows if r.world == run.world), None)
    if row is None:
        return f"{run.world}: trajectory over the annuli"
    share = fallback_share(row.stats.commands)[1]
    held = _world_verdict(row, verdicts) == "PASS" and row.overspeed + row.annulus == 0
    return (
        f"{run.world}: guarantee {'PASS' if held else 'FAIL'}\n"
        f"driving: fallback {100 * share:.0f}% of the time, "
        f"{row.excursions} excursions > eps (max {row.max_deviation:.1f} m)"
    )


# --- the live view (roverguard demo --foxglove PORT) --------------------------------


def live_view_section(port: int) -> str:
    """A gateway config's ``[foxglove]`` section: its live view on 127.0.0.1:port."""
    return f"""[foxglove]
port = {port}
host = "127.0.0.1"
"""


@contextlib.contextmanager
def _shared_live_view(port: int | None) -> Iterator[LiveView | None]:
    """One Foxglove server for every world's gateway in this process (each world its
    own vehicle, ``/<vehicle>/...``), closed after them; None without a port."""
    if port is None:
        yield None
        return
    from roverguard.gateway.live_view import LiveView

    view = LiveView(port, "127.0.0.1", name="roverguard demo")
    try:
        yield view
    finally:
        view.close()
