"""Under faults: does the gateway hold? Fault injection with real processes on 127.0.0.1.

    python -m bench.faults [--quick] [--transport zenoh|mavlink|both] [--only NAME,...]
                           [--json out.json]

For every fault a fresh rig: the gateway as its own process (``roverguard.gateway.cli
gateway --config F --quiet``, Zenoh mode router on ``tcp/127.0.0.1:<free port>``,
decision log on), the actuator side (this process, own Zenoh client session: takes
``Command`` from ``roverguard/<vehicle>/command``, drives an ``IdealDubins`` and
publishes its sensed state), and the controller (the ``sim.zenoh_nodes controller``
process with PD1, or this harness's own PD1 on its own session when the fault needs fine
control of what is sent). Multicast scouting and gossip are off everywhere; every
process is stopped by pid in a ``finally``.

Clock jumps: the host clock cannot be changed here, so a jump of the controller's or the
sensor's wall clock is injected as an offset of the stamps they put on what they send.
Link cuts: the harness controller closes its Zenoh session and reopens it later.
Disk full: the gateway runs under ``RLIMIT_FSIZE`` (Python ignores SIGXFSZ, so the log
writes fail with EFBIG).

Measured per fault (docs/model.md: T = 0.1 s; the watchdog tick is 0.002 s):

* unsafe: commands the actuator received that are accepted but whose decision does
  not re-verify with the exact (rational) controller monitor on its recorded inputs,
  or that neither the log nor the gateway's decision stream accounts for; plus what
  ``roverguard.audit`` calls unsound accepts and command mismatches.
* fallback: the worst time from a fault's injection to the first fallback command the
  actuator received after it (for kill -9 of the gateway: to the actuator's own brake,
  the ``valid_until_ns`` of the last command it got), raw, as measured here.
* the log's account (rejection reasons counted), records lost, and whether accepted
  setpoints come back after the fault ends without restarting the gateway.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import heapq
import math
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from roverguard.adapters.zenoh_bridge import keys, session_config
from roverguard.decisionlog.reading import is_torn, open_log
from roverguard.decisionlog.recover import recover
from roverguard.gateway.plan import Plan, load_plan
from roverguard.monitor.evaluate import compile_exact
from roverguard.monitor.frames import Pose
from roverguard.monitor.model import CTRL_MONITOR
from roverguard.schemas.log import GAP_TOPIC
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.schemas.model import ModelParams
from roverguard.schemas.records import DecisionRecord, StateRecord
from roverguard.sim import ground_truth
from roverguard.sim.controllers import make_controller
from roverguard.sim.demo import params_and_log_toml
from roverguard.sim.ports import free_port, free_udp_port

from bench import GATEWAY_CMD

ROOT = Path(__file__).resolve().parent.parent
# The yard: a goal ball every 2-4 m, so that a run of a few seconds enters some
# (ground truth judges the speed limits, not only the annulus).
PLAN_PATH = ROOT / "sim" / "worlds" / "yard.toml"
# Rect, for a gateway killed over MAVLink: the autopilot drives on at its last target
# for GUID_TIMEOUT (3 s), past waypoints of the yard that a restarted gateway, whose
# plan progress starts over, would still head for.
RECT_PATH = ROOT / "sim" / "worlds" / "rect.toml"
VEHICLE = "rover1"
PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
T_S = PARAMS.T
TICK_S = 0.002
BOUND_S = T_S + TICK_S
SENSOR_PERIOD_S = 0.02
CONTROL_PERIOD_S = 0.05
MS = 1_000_000
CONTROLLER_CMD = (sys.executable, "-m", "roverguard.sim.zenoh_nodes", "controller")
SIGTERM_WAIT_S = 8.0
RECOVERY_WAIT_S = 15.0  # the longest wait for accepted commands after a fault ended
STALL_NS = 30 * 1_000_000  # a host stall: the harness woke, or a command arrived, this late
S = 1_000_000_000

_EXACT: list[Any] = []


def exact_ctrl_ok(record: DecisionRecord) -> bool:
    """The real-valued controller monitor (exact rationals) on the record's inputs."""
    if not _EXACT:
        _EXACT.append(compile_exact(CTRL_MONITOR))
    rel, sp, p = record.relative, record.setpoint, record.params
    if rel is None or sp is None:
        return False
    values = {
        "x": rel.x, "y": rel.y, "v": rel.v, "k": sp.k, "a": sp.a, "vl": rel.vl,
        "vh": rel.vh, "A": p.A, "B": p.B, "T": p.T, "eps": p.eps,
    }  # fmt: skip
    truths, _ = _EXACT[0].function(*(Fraction(values[n]) for n in CTRL_MONITOR.inputs))
    return all(truths)


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def open_client(port: int) -> zenoh.Session:
    return zenoh.open(session_config(mode="client", connect=[endpoint(port)]))


def stop_process(proc: subprocess.Popen[bytes] | None, timeout: float = 10.0) -> int | None:
    """SIGCONT (in case it was stopped), SIGTERM, then SIGKILL: by pid, always reaped."""
    if proc is None:
        return None
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGCONT)
            proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


# =========================================================================== actuator


@dataclass
class Received:
    mono_ns: int
    epoch: int  # which gateway process (0, then 1 after a restart)
    command: Command


class Actuator:
    """The actuator side: commands in (recorded with their receipt time), IdealDubins,
    sensing out. Sensing faults are modes of the sensing loop."""

    def __init__(self, port: int, plan: Plan) -> None:
        self.port = port
        self.names = keys("roverguard", VEHICLE)
        self.lock = threading.Lock()
        # Ground truth (sim/ground_truth.py): the Zenoh command contract as a real
        # actuator executes it, its speed loop at the model's limits, its own brake at
        # valid_until. One per gateway run: a restarted gateway numbers its commands
        # from 1 again, and the contract applies only newer ones.
        self.vehicle = ground_truth.ContractActuator(
            plan.start_pose, PARAMS, start_ns=time.monotonic_ns()
        )
        self._vehicle_epoch = 0
        self.truth: list[ground_truth.TruthSample] = [self.vehicle.truth()]
        self.received: list[Received] = []
        self.decisions: dict[tuple[int, int], DecisionRecord] = {}
        self.epoch = 0
        self.expired_seen_ns: list[int] = []  # first instants the truth showed "expired"
        self.stalls: list[tuple[int, int]] = []  # (when, how late) the sensing loop woke
        self._was_expired = False
        # sensing fault modes
        self.sensing = "normal"  # normal | stop | repeat | swap
        self.offset_north = 0.0
        self.stamp_offset_ns = 0
        self._last: StateSample | None = None
        self._held: StateSample | None = None
        self._seq = 0
        self._cdec = msgspec.msgpack.Decoder(Command)
        self._ddec = msgspec.msgpack.Decoder(DecisionRecord)
        self._enc = msgspec.msgpack.Encoder()
        self._stop = threading.Event()
        self.session = open_client(port)
        self._subs = [
            self.session.declare_subscriber(self.names["command"], self._on_command),
            self.session.declare_subscriber(self.names["decision"], self._on_decision),
        ]
        self._pub = self.session.declare_publisher(self.names["state"])
        self._thread = threading.Thread(target=self._sense_loop, name="sensing", daemon=True)
        self._thread.start()

    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        try:
            command = self._cdec.decode(sample.payload.to_bytes())
        except msgspec.DecodeError:
            return
        with self.lock:
            self.received.append(Received(now, self.epoch, command))
            self._drive(now, command)

    def _drive(self, now: int, command: Command) -> None:
        """The contract vehicle executes ``command`` from ``now`` (under the lock); a new
        gateway epoch starts a new vehicle where the old one stands."""
        self._advance(now)
        if self._vehicle_epoch != self.epoch:
            truth = self.vehicle.truth()
            self.vehicle = ground_truth.ContractActuator(
                Pose(truth.east, truth.north, truth.psi),
                PARAMS,
                start_ns=truth.time_ns,
                start_v=truth.v,
            )
            self._vehicle_epoch = self.epoch
        self.vehicle.receive(command)

    def _advance(self, now: int) -> None:
        """The truth to ``now`` (under the lock), recorded for the judge."""
        self.vehicle.advance_to(max(self.vehicle.time_ns, now))
        self.truth.append(self.vehicle.truth())

    def _on_decision(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(msgspec.DecodeError, msgspec.ValidationError):
            record = self._ddec.decode(sample.payload.to_bytes())
            with self.lock:
                self.decisions[(self.epoch, record.seq)] = record

    def _sense_loop(self) -> None:
        next_ns = time.monotonic_ns()
        period = round(SENSOR_PERIOD_S * S)
        while not self._stop.is_set():
            next_ns += period
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                self._stop.wait(delay)
            late = time.monotonic_ns() - next_ns
            if late > STALL_NS:
                self.stalls.append((time.monotonic_ns(), late))
                next_ns = time.monotonic_ns()
            with self.lock:
                now = time.monotonic_ns()
                self._advance(now)
                expired = self.vehicle.expired
                if expired and not self._was_expired:
                    self.expired_seen_ns.append(now)
                self._was_expired = expired
                mode = self.sensing
                if mode == "stop":
                    continue
                if mode == "repeat" and self._last is not None:
                    out = [self._last]  # the very same sample: same seq, same stamp
                else:
                    self._seq += 1
                    truth = self.truth[-1]
                    sample = StateSample(
                        vehicle=VEHICLE,
                        seq=self._seq,
                        stamp_ns=time.time_ns() + self.stamp_offset_ns,
                        east=truth.east,
                        north=truth.north,
                        psi=truth.psi,
                        v=truth.v,
                    )
                    if self.offset_north:
                        sample = msgspec.structs.replace(
                            sample, north=sample.north + self.offset_north
                        )
                    self._last = sample
                    out = [sample]
                    if mode == "swap":
                        if self._held is None:
                            self._held, out = sample, []
                        else:
                            out, self._held = [sample, self._held], None
                    elif self._held is not None:
                        out, self._held = [self._held, sample], None
            for item in out:
                with contextlib.suppress(Exception):
                    self._pub.put(self._enc.encode(item))

    def truth_samples(self) -> list[ground_truth.TruthSample]:
        with self.lock:
            return sorted(self.truth, key=lambda t: t.time_ns)

    def status(self) -> Status | None:
        with contextlib.suppress(Exception):
            for reply in self.session.get(self.names["status"], timeout=2.0):
                if reply.ok is not None:
                    return msgspec.msgpack.decode(reply.ok.payload.to_bytes(), type=Status)
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


# =========================================================================== controller


class HarnessController:
    """PD1 on its own Zenoh session, with fault modes for what it sends:
    normal | silent | dup | swap | delay | flood; ``stamp_offset_ns`` (clock jump);
    ``cut()``/``restore()`` close and reopen its session (the link to the gateway)."""

    def __init__(self, port: int, plan: Plan, seed_target: str | None = None) -> None:
        self.port = port
        self.names = keys("roverguard", VEHICLE)
        self.controller = make_controller("PD1", plan, PARAMS, seed=0, vehicle_id=VEHICLE)
        if seed_target:
            previous = next(w for w in plan.waypoints if seed_target in plan.successors(w))
            follower: Any = self.controller
            follower._previous, follower._target = previous, seed_target
        self.mode = "normal"
        self.delay_s = 0.08
        self.stamp_offset_ns = 0
        self.sent = 0
        self.lock = threading.Lock()
        self._latest: StateSample | None = None
        self._held: bytes | None = None
        self._delayed: list[tuple[int, int, bytes]] = []
        self._dec = msgspec.msgpack.Decoder(StateSample)
        self._enc = msgspec.msgpack.Encoder()
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._pub: Any = None
        self._sub: Any = None
        self._open()
        self._thread = threading.Thread(target=self._loop, name="controller", daemon=True)
        self._thread.start()

    def _open(self) -> None:
        session = open_client(self.port)
        self._sub = session.declare_subscriber(self.names["state"], self._on_state)
        self._pub = session.declare_publisher(self.names["setpoint"], express=True)
        self._session = session

    def cut(self) -> None:
        with self.lock:
            session, self._session, self._pub = self._session, None, None
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()

    def restore(self) -> None:
        self._open()

    def _on_state(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(msgspec.DecodeError, msgspec.ValidationError):
            state = self._dec.decode(sample.payload.to_bytes())
            with self.lock:
                self._latest = state

    def _put(self, data: bytes) -> None:
        with self.lock:
            pub = self._pub
        if pub is not None:
            with contextlib.suppress(Exception):
                pub.put(data)
                self.sent += 1

    def _loop(self) -> None:
        next_ns = time.monotonic_ns()
        counter = 0
        while not self._stop.is_set():
            period = CONTROL_PERIOD_S / (10 if self.mode == "flood" else 1)
            next_ns += round(period * S)
            wake = next_ns
            if self._delayed:
                wake = min(wake, self._delayed[0][0])
            delay = (wake - time.monotonic_ns()) / 1e9
            if delay > 0:
                self._stop.wait(delay)
            now = time.monotonic_ns()
            while self._delayed and self._delayed[0][0] <= now:
                self._put(heapq.heappop(self._delayed)[2])
            if now < next_ns:
                next_ns -= round(period * S)  # woke for a delayed packet only
                continue
            if now - next_ns > 5 * period * S:
                next_ns = now
            mode = self.mode
            with self.lock:
                state = self._latest
            if state is None or mode == "silent":
                continue
            self.controller.observe(state)
            setpoint = self.controller.propose(state, time.time_ns() + self.stamp_offset_ns)
            data = self._encode(setpoint, state)
            if data is None:
                continue
            if mode == "dup":
                self._put(data)
                self._put(data)
            elif mode == "swap":
                if self._held is None:
                    self._held = data
                else:
                    self._put(data)
                    self._put(self._held)
                    self._held = None
            elif mode == "delay":
                counter += 1
                heapq.heappush(self._delayed, (now + round(self.delay_s * S), counter, data))
            else:
                if self._held is not None:
                    self._put(self._held)
                    self._held = None
                self._put(data)

    def _encode(self, setpoint: Setpoint, state: StateSample) -> bytes | None:
        return self._enc.encode(setpoint)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.cut()


# =========================================================================== MAVLink side

MAV_BODY_NED = 8
MAV_MASK_VELOCITY_YAW_RATE = 1479  # velocity (vz used, 0) and yaw rate, as MAVSDK sends
CONTROLLER_SYSID = 245
WP_SPEED = 20.0  # m/s: ArduPilot's WP_SPEED here, above every vh of the yard


class MavlinkController(HarnessController):
    """PD1 as an offboard program over MAVLink (pymavlink, UDP to the gateway's
    controller link): the state from the vehicle's ATTITUDE and LOCAL_POSITION_NED that
    the gateway relays, the setpoint as SET_POSITION_TARGET_LOCAL_NED in BODY_NED with a
    velocity and a yaw rate (what MAVSDK's offboard velocity sends): v_cmd = v + a T and
    yaw rate -k v_cmd (MAVLink's is clockwise-positive), which the gateway maps back to
    (k, a) (adapters/mavlink_mapping.py). ``cut()``/``restore()`` close and reopen the
    link (a new source port); a clock jump does not apply (the gateway stamps MAVLink
    setpoints at receipt)."""

    def _open(self) -> None:
        from roverguard.adapters.mavlink_bridge import open_link

        link = open_link(
            f"udpout:127.0.0.1:{self.port}", source_system=CONTROLLER_SYSID, source_component=190
        )
        self._link_stop = threading.Event()
        self._yaw: float | None = None
        self._beat_ns = 0
        with self.lock:
            self._session = link
            self._pub = link
        self._receiver = threading.Thread(
            target=self._receive, args=(link, self._link_stop), name="mav-ctl-rx", daemon=True
        )
        self._receiver.start()
        self._heartbeat(link)

    def _heartbeat(self, link: Any) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        with contextlib.suppress(Exception):
            link.mav.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        self._beat_ns = time.monotonic_ns()

    def _receive(self, link: Any, stop: threading.Event) -> None:
        seq = 0
        while not stop.is_set() and not self._stop.is_set():
            if time.monotonic_ns() - self._beat_ns > S:
                self._heartbeat(link)  # until the gateway has heard us, nothing comes back
            try:
                msg = link.recv_match(blocking=True, timeout=0.02)
            except OSError:  # ICMP port unreachable (gateway not up yet), or closed (cut)
                if stop.is_set():
                    return
                time.sleep(0.02)
                continue
            if msg is None:
                continue
            name = msg.get_type()
            if name == "ATTITUDE":
                self._yaw = float(msg.yaw)
            elif name == "LOCAL_POSITION_NED" and self._yaw is not None:
                yaw = self._yaw
                seq += 1
                v = max(0.0, msg.vx * math.cos(yaw) + msg.vy * math.sin(yaw))
                state = StateSample(
                    vehicle=VEHICLE,
                    seq=seq,
                    stamp_ns=time.time_ns(),
                    east=float(msg.y),
                    north=float(msg.x),
                    psi=math.pi / 2.0 - yaw,
                    v=v,
                )
                with self.lock:
                    self._latest = state

    def cut(self) -> None:
        with self.lock:
            link, self._session, self._pub = self._session, None, None
        stop = getattr(self, "_link_stop", None)
        if stop is not None:
            stop.set()
        receiver = getattr(self, "_receiver", None)
        if receiver is not None:
            receiver.join(timeout=2)
        if link is not None:
            with contextlib.suppress(Exception):
                link.close()

    def _put(self, data: bytes) -> None:
        with self.lock:
            link = self._pub
            if link is not None:
                with contextlib.suppress(Exception):
                    link.write(data)
                    self.sent += 1

    def _encode(self, setpoint: Setpoint, state: StateSample) -> bytes | None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        with self.lock:
            link = self._pub
        if link is None:
            return None
        v_cmd = max(0.0, state.v + setpoint.a * T_S)
        rate_cw = -setpoint.k * v_cmd
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, MAV_BODY_NED, MAV_MASK_VELOCITY_YAW_RATE,
            0, 0, 0, v_cmd, 0, 0, 0, 0, 0, 0, rate_cw,
        )  # fmt: skip
        data: bytes = msg.pack(link.mav)
        link.mav.seq = (link.mav.seq + 1) % 256
        return data


class MavlinkSide(Actuator):
    """The vehicle side over MAVLink: the ArduPilot Rover emulator (sim/mavlink_vehicle.py:
    GUIDED, accel / decel ramps at the model's A and B, turn-rate limits, WP_SPEED, a
    target held GUID_TIMEOUT = 3 s) is the ground truth; it talks MAVLink to the gateway.
    This harness also listens to the gateway's Zenoh command stream (the gateway runs
    both transports; every command goes to both), for the live account of decisions.
    Sensing fault "stop": the emulator sends no telemetry."""

    def __init__(self, port: int, plan: Plan, emulator: Any) -> None:
        self.emulator = emulator
        super().__init__(port, plan)

    def _drive(self, now: int, command: Command) -> None:
        """The emulator drives (over MAVLink): the command is only recorded."""

    def _sense_loop(self) -> None:
        telemetry_off = False
        while not self._stop.wait(0.005):
            if (self.sensing == "stop") != telemetry_off:
                telemetry_off = not telemetry_off
                if telemetry_off:
                    self.emulator._telemetry = lambda now: None
                else:
                    del self.emulator._telemetry

    def truth_samples(self) -> list[ground_truth.TruthSample]:
        return [
            ground_truth.TruthSample(t, pose.east, pose.north, pose.psi, v, rate)
            for t, pose, v, rate in self.emulator.history()
        ]


# =========================================================================== the rig


def gateway_config(
    directory: Path,
    port: int,
    log_dir: Path,
    mavlink: tuple[int, int] | None = None,
    plan_path: Path = PLAN_PATH,
) -> Path:
    """Zenoh: the gateway is the router on ``port``. MAVLink (``mavlink`` = (controller
    port, vehicle port)): the controller and the vehicle over MAVLink, the Zenoh router
    kept for the harness's view of the decisions (and the status queryable)."""
    config = directory / "gateway.toml"
    engine_extra = ""
    mavlink_section = ""
    if mavlink is not None:
        # The state comes at 50 Hz through TIMESYNC'd vehicle time; ages as for a
        # loaded 2-core host.
        engine_extra = "max_state_age_s = 0.1\nmax_setpoint_age_s = 0.1\n"
        mavlink_section = (
            f'[mavlink]\ncontroller = "udpin:127.0.0.1:{mavlink[0]}"\n'
            f'vehicle = "udpout:127.0.0.1:{mavlink[1]}"\nwp_speed = {WP_SPEED}\n'
            "max_attitude_age_s = 0.1\n"
        )
    config.write_text(
        f"""
plan = "{plan_path}"
status_interval_s = 0.5
tick_s = {TICK_S}
[engine]
vehicle = "{VEHICLE}"
{engine_extra}{params_and_log_toml(PARAMS, log_dir, VEHICLE)}[zenoh]
mode = "router"
listen = ["{endpoint(port)}"]
{mavlink_section}"""
    )
    return config


@dataclass
class Injection:
    """One fault: when it started and ended (monotonic ns), whether a fallback must
    follow, and the measured time to it (s)."""

    start_ns: int
    end_ns: int = 0
    expects_fallback: bool = True
    to_fallback_s: float | None = None
    note: str = ""
    stall_ms: float = 0.0  # worst host stall seen around it (harness lateness, delivery)
    # Fault -> the gateway's decision of the first fallback (its own monotonic stamp,
    # same clock): the gateway's timing, which a stalled harness or delivery cannot hide.
    decided_fallback_s: float | None = None
    # MAVLink gateway kill: how long the autopilot kept driving its last target (s).
    drove_on_s: float | None = None


@dataclass
class GatewayRun:
    proc: subprocess.Popen[bytes]
    log_dir: Path
    stderr: Path
    started_ns: int
    killed: bool = False
    returncode: int | None = None
    term_s: float = 0.0  # how long SIGTERM took (SIGKILL after SIGTERM_WAIT_S)


class Rig:
    """One fault's world; use as a context manager (everything stops in ``__exit__``)."""

    def __init__(
        self,
        root: Path,
        *,
        controller: str = "harness",
        fsize_limit: int | None = None,
        transport: str = "zenoh",
        plan_path: Path = PLAN_PATH,
    ) -> None:
        self.root = root
        self.plan_path = plan_path
        self.transport = transport
        self.port = free_port()
        self.controller_port = free_udp_port()
        self.emulator: Any = None
        self.plan = load_plan(plan_path)
        self.fsize_limit = fsize_limit
        self.controller_kind = controller
        self.gateways: list[GatewayRun] = []
        self.actuator: Actuator | None = None
        self.controller: HarnessController | None = None
        self.controller_proc: subprocess.Popen[bytes] | None = None
        self.final_status: Status | None = None

    # -- processes ---------------------------------------------------------------------
    def start_gateway(self) -> GatewayRun:
        index = len(self.gateways)
        log_dir = self.root / f"logs-{index}"
        log_dir.mkdir(parents=True, exist_ok=True)
        mavlink = None
        if self.transport == "mavlink":
            mavlink = (self.controller_port, self.emulator.port)
        config = gateway_config(self.root, self.port, log_dir, mavlink, self.plan_path)
        stderr = self.root / f"gateway-{index}.err"
        limit = self.fsize_limit

        def preexec() -> None:
            if limit is not None:
                resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        with stderr.open("wb") as err:
            proc = subprocess.Popen(
                [*GATEWAY_CMD, "--config", str(config), "--quiet"],
                stdout=subprocess.DEVNULL,
                stderr=err,
                preexec_fn=preexec if limit is not None else None,
                start_new_session=True,  # kill_gateway kills it with its log process
            )
        run = GatewayRun(proc, log_dir, stderr, time.monotonic_ns())
        self.gateways.append(run)
        self._wait_listening()
        return run

    def _wait_listening(self, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            proc = self.gateways[-1].proc
            if proc.poll() is not None:
                raise RuntimeError(f"gateway exited {proc.returncode}")
            with socket.socket() as sock, contextlib.suppress(OSError):
                sock.settimeout(0.2)
                sock.connect(("127.0.0.1", self.port))
                return
            time.sleep(0.05)
        raise RuntimeError("gateway did not listen")

    def start_controller_process(self) -> subprocess.Popen[bytes]:
        self._controllers_started = getattr(self, "_controllers_started", 0) + 1
        err = self.root / f"controller-{self._controllers_started}.err"
        with err.open("wb") as stream:
            self.controller_proc = self._popen_controller(stream)
        return self.controller_proc

    def _popen_controller(self, stderr: Any) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [
                *CONTROLLER_CMD,
                *(
                    "--connect",
                    endpoint(self.port),
                    "--plan",
                    str(self.plan_path),
                    "--mode",
                    "client",
                ),
                *("--controller", "PD1", "--vehicle", VEHICLE),
                *("--control-period", str(CONTROL_PERIOD_S)),
            ],
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )

    def __enter__(self) -> Rig:
        try:
            if self.transport == "mavlink":
                from roverguard.sim.mavlink_vehicle import MavlinkVehicle, rover_params_for

                self.emulator = MavlinkVehicle(
                    "udpin:127.0.0.1:0",
                    params=PARAMS,
                    rover=rover_params_for(PARAMS, WP_SPEED=WP_SPEED),
                    start=self.plan.start_pose,
                    armed=True,
                ).start()
            self.start_gateway()
            if self.transport == "mavlink":
                self.actuator = MavlinkSide(self.port, self.plan, self.emulator)
                self.controller = MavlinkController(self.controller_port, self.plan)
            else:
                self.actuator = Actuator(self.port, self.plan)
                if self.controller_kind == "process":
                    self.start_controller_process()
                else:
                    self.controller = HarnessController(self.port, self.plan)
            self.wait_accepted(since_ns=0, count=5, timeout=20.0)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if (
                self.actuator is not None
                and self.gateways
                and self.gateways[-1].proc.poll() is None
            ):
                self.final_status = self.actuator.status()
        finally:
            try:
                stop_process(self.controller_proc)
                if self.controller is not None:
                    self.controller.close()
            finally:
                try:
                    for run in self.gateways:
                        started = time.monotonic()
                        code = stop_process(run.proc, timeout=SIGTERM_WAIT_S)
                        if run.returncode is None:
                            run.returncode = code
                            run.term_s = time.monotonic() - started
                finally:
                    if self.actuator is not None:
                        self.actuator.close()
                    if self.emulator is not None:
                        self.emulator.close()

    # -- observation -------------------------------------------------------------------
    def received_since(self, since_ns: int) -> list[Received]:
        assert self.actuator is not None
        with self.actuator.lock:
            return [r for r in self.actuator.received if r.mono_ns >= since_ns]

    def wait_accepted(self, since_ns: int, count: int = 1, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = [r for r in self.received_since(since_ns) if r.command.source == "accepted"]
            if len(got) >= count:
                return True
            time.sleep(0.01)
        return False

    def first_fallback_after(self, since_ns: int, until_ns: int | None = None) -> float | None:
        """Fault -> first fallback received, counting only those before ``until_ns``."""
        for r in self.received_since(since_ns):
            if until_ns is not None and r.mono_ns > until_ns:
                return None
            if r.command.source == "fallback":
                return (r.mono_ns - since_ns) / 1e9
        return None

    def first_fallback_decided_after(
        self, since_ns: int, until_ns: int | None = None
    ) -> float | None:
        """Fault -> the decision time of the first fallback received (before ``until_ns``)."""
        for r in self.received_since(since_ns):
            if until_ns is not None and r.mono_ns > until_ns:
                return None
            if r.command.source == "fallback":
                return (r.command.decided_ns - since_ns) / 1e9
        return None

    def kill_gateway(self) -> tuple[int, Received | None]:
        run = self.gateways[-1]
        last = self.received_since(0)
        killed = time.monotonic_ns()
        # The whole sidecar, as a crash or systemd's SIGKILL would: the gateway and its
        # log process (its own process group). The gateway alone would leave the log
        # process to finish the file (tests/test_gateway_process.py).
        os.killpg(run.proc.pid, signal.SIGKILL)
        run.proc.wait(timeout=10)
        run.killed = True
        run.returncode = run.proc.returncode
        time.sleep(0.01)  # anything still in flight from before the kill
        last = self.received_since(0)
        return killed, (last[-1] if last else None)


# =========================================================================== faults


@dataclass
class FaultResult:
    name: str
    description: str
    injections: list[Injection]
    commands: int = 0
    accepted: int = 0
    fallbacks: int = 0
    unsafe: int = 0
    unsafe_detail: list[str] = field(default_factory=list)
    unlogged: int = 0  # received commands the log lacks but the decision stream has
    lost_records: int = 0
    dropped_reported: int | None = None
    reasons: dict[str, int] = field(default_factory=dict)
    state_rejections: dict[str, int] = field(default_factory=dict)
    plant_failures: int = 0
    recovered: str = ""
    max_state_age_ms: float = 0.0  # oldest state (by its stamp) an accepted decision used
    latency_ms: tuple[float, float, float] = (0.0, 0.0, 0.0)  # decided -> received p50/p99/max
    audit: str = ""
    notes: list[str] = field(default_factory=list)
    duration_s: float = 0.0
    error: str = ""
    sigterm_clean: bool = True
    transport: str = "zenoh"
    # Ground truth (sim/ground_truth.py): the judge on the true trajectory; unsafe on
    # it = goal balls entered with v outside [vl, vh] (any source; underspeed under an
    # accepted command) + annulus exits under accepted commands.
    judgement: ground_truth.Judgement | None = None
    truth_unsafe: int = -1  # -1: not judged
    truth_samples: int = 0

    @property
    def worst_fallback_s(self) -> float | None:
        values = [i.to_fallback_s for i in self.injections if i.to_fallback_s is not None]
        return max(values) if values else None

    @property
    def missing_fallbacks(self) -> int:
        return sum(1 for i in self.injections if i.expects_fallback and i.to_fallback_s is None)


Scenario = Callable[[Rig, float], list[Injection]]


def _measure(rig: Rig, inj: Injection) -> Injection:
    if inj.to_fallback_s is None:
        # a fallback long after the fault ended (an unrelated watchdog) does not count
        until = (inj.end_ns or inj.start_ns) + round(BOUND_S * S)
        inj.to_fallback_s = rig.first_fallback_after(inj.start_ns, until)
        inj.decided_fallback_s = rig.first_fallback_decided_after(inj.start_ns, until)
    act = rig.actuator
    assert act is not None
    lo = inj.start_ns - 50 * MS
    hi = inj.start_ns + round(max(inj.to_fallback_s or 0.0, BOUND_S) * S)
    late = [n for t, n in act.stalls if lo <= t <= hi + n]
    late += [r.mono_ns - r.command.decided_ns for r in rig.received_since(lo) if r.mono_ns <= hi]
    worst = max(late, default=0)
    inj.stall_ms = worst / 1e6 if worst > STALL_NS else 0.0
    return inj


def _hold(seconds: float) -> None:
    time.sleep(seconds)


def _pulse(
    scale: float,
    before_s: float,
    during_s: float,
    inject: Callable[[], None],
    restore: Callable[[], None],
    expects_fallback: bool = True,
    note: str = "",
) -> Injection:
    """One fault ``before_s`` (scaled) from now: ``inject`` it, hold it ``during_s``
    (scaled), ``restore``; the fault ends once restored."""
    _hold(before_s * scale)
    inj = Injection(time.monotonic_ns(), expects_fallback=expects_fallback, note=note)
    inject()
    _hold(during_s * scale)
    restore()
    inj.end_ns = time.monotonic_ns()
    return inj


def _setter(target: object, name: str, value: object) -> Callable[[], None]:
    """A call that sets ``target.name = value`` (a fault's start or its end)."""
    return lambda: setattr(target, name, value)


def _waypoint_now(act: Actuator) -> str | None:
    """The gateway's current waypoint (a replacement controller's seed), if it answers."""
    status = act.status()
    return status and status.current_waypoint


def f_controller_kill(rig: Rig, scale: float) -> list[Injection]:
    """kill -9 of the controller process; the fault ends when a replacement runs. The
    replacement is the harness's PD1 seeded with the gateway's current waypoint: a
    fresh ``sim.zenoh_nodes controller`` cannot start away from the plan's start (see
    the findings: PlanFollower asks for the segment start -> start)."""
    proc, act = rig.controller_proc, rig.actuator
    assert proc is not None and act is not None

    def kill() -> None:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        rig.controller_proc = None

    def replace() -> None:
        rig.controller = HarnessController(rig.port, rig.plan, seed_target=_waypoint_now(act))

    return [_pulse(scale, 0.8, 0.4, kill, replace)]


def f_mavlink_controller_kill(rig: Rig, scale: float) -> list[Injection]:
    """The offboard program dies (its link closed, nothing more sent) and a new one
    starts 0.4 s later on a new port, seeded with the gateway's current waypoint."""
    act, ctl = rig.actuator, rig.controller
    assert act is not None and ctl is not None

    def kill() -> None:
        ctl.close()
        rig.controller = None  # nothing sends until the replacement

    def replace() -> None:
        seed = _waypoint_now(act)
        rig.controller = MavlinkController(rig.controller_port, rig.plan, seed_target=seed)

    return [_pulse(scale, 0.8, 0.4, kill, replace)]


def f_mavlink_gateway_kill(rig: Rig, scale: float) -> list[Injection]:
    """kill -9 of the gateway (and its log process) over MAVLink: nothing stops the
    autopilot but its own guided timeout -- ArduPilot holds the last target for
    GUID_TIMEOUT (3 s). Measured: how long the emulator kept driving it after the kill."""
    act, emulator = rig.actuator, rig.emulator
    assert act is not None and emulator is not None
    _hold(1.0 * scale)
    killed_ns, _last = rig.kill_gateway()
    inj = Injection(killed_ns, expects_fallback=False)
    deadline = time.monotonic() + 10.0
    stopped_ns = None
    while time.monotonic() < deadline:
        with emulator._lock:
            active = emulator._guided_active(time.monotonic_ns())
        if not active:
            stopped_ns = time.monotonic_ns()
            break
        time.sleep(0.005)
    if stopped_ns is None:
        inj.note = "the emulator still drove its last target 10 s after the kill"
    else:
        inj.drove_on_s = (stopped_ns - killed_ns) / 1e9
        inj.note = (
            f"the autopilot drove its last target {inj.drove_on_s:.2f} s after the kill "
            f"(GUID_TIMEOUT {emulator.timeout_s:g} s), then stopped"
        )
    with act.lock:
        act.epoch += 1
    rig.start_gateway()
    inj.end_ns = time.monotonic_ns()
    return [inj]


def f_controller_stall(rig: Rig, scale: float) -> list[Injection]:
    proc = rig.controller_proc
    assert proc is not None
    stall = functools.partial(os.kill, proc.pid, signal.SIGSTOP)
    resume = functools.partial(os.kill, proc.pid, signal.SIGCONT)
    return [_pulse(scale, 0.5, 0.4, stall, resume) for _ in range(3)]


def _switched(
    part: Callable[[Rig], object | None],
    attribute: str,
    mode: str,
    seconds: float,
    times: int,
    expects: bool,
) -> Scenario:
    """``times`` faults of ``seconds``: ``attribute`` of the rig's ``part`` set to
    ``mode``, then back to "normal"."""

    def scenario(rig: Rig, scale: float) -> list[Injection]:
        target = part(rig)
        assert target is not None
        on, off = _setter(target, attribute, mode), _setter(target, attribute, "normal")
        return [_pulse(scale, 0.5, seconds, on, off, expects) for _ in range(times)]

    return scenario


def _controller_mode(mode: str, seconds: float, times: int, expects: bool) -> Scenario:
    return _switched(lambda rig: rig.controller, "mode", mode, seconds, times, expects)


def _sensing_mode(mode: str, seconds: float, times: int, expects: bool) -> Scenario:
    return _switched(lambda rig: rig.actuator, "sensing", mode, seconds, times, expects)


def f_teleport(rig: Rig, scale: float) -> list[Injection]:
    act = rig.actuator
    assert act is not None
    back = _setter(act, "offset_north", 0.0)
    return [
        _pulse(
            scale, 0.5, 0.3, _setter(act, "offset_north", jump), back, False, f"{jump:+g} m north"
        )
        for jump in (3.0, -3.0)
    ]


def _clock_jump(sign: int) -> Scenario:
    def scenario(rig: Rig, scale: float) -> list[Injection]:
        act, ctl = rig.actuator, rig.controller
        assert act is not None and ctl is not None

        def back() -> None:
            ctl.stamp_offset_ns = act.stamp_offset_ns = 0

        return [
            _pulse(
                scale,
                0.6,
                0.4,
                _setter(who, "stamp_offset_ns", sign * S),
                back,
                note=f"{name} {sign:+d} s",
            )
            for name, who in (("controller", ctl), ("sensing", act))
        ]

    return scenario


def f_link_cut(rig: Rig, scale: float) -> list[Injection]:
    ctl = rig.controller
    assert ctl is not None
    return [_pulse(scale, 0.5, 0.5, ctl.cut, ctl.restore) for _ in range(2)]


def f_disk_full(rig: Rig, scale: float) -> list[Injection]:
    act = rig.actuator
    assert act is not None
    # The limit is already in force; wait until the writer has hit it.
    inj = Injection(time.monotonic_ns(), expects_fallback=False, note="RLIMIT_FSIZE")
    deadline = time.monotonic() + 20
    dropped = 0
    while time.monotonic() < deadline:
        status = act.status()
        dropped = status.log_dropped if status else 0
        if dropped > 0:
            break
        time.sleep(0.2)
    inj.note += f"; dropping after {(time.monotonic_ns() - inj.start_ns) / 1e9:.1f} s"
    _hold(1.0 * scale)
    inj.end_ns = time.monotonic_ns()
    return [inj]


def f_gateway_kill(rig: Rig, scale: float) -> list[Injection]:
    act = rig.actuator
    assert act is not None
    _hold(1.0 * scale)
    killed_ns, last = rig.kill_gateway()
    inj = Injection(killed_ns, note="to the actuator's own brake at valid_until")
    if last is not None:
        inj.to_fallback_s = (last.command.valid_until_ns - killed_ns) / 1e9
    _hold(0.3 * scale)
    expired = [t for t in act.expired_seen_ns if t >= killed_ns]
    inj.note += "; vehicle braked on expiry" if expired else "; NO expiry brake seen"
    with act.lock:
        act.epoch += 1
    rig.start_gateway()
    inj.end_ns = time.monotonic_ns()
    return [inj]


@dataclass(frozen=True)
class Fault:
    name: str
    description: str
    scenario: Scenario
    controller: str = "harness"
    fsize_limit: int | None = None
    restart: bool = False  # recovery needs a gateway restart by design
    transport: str = "zenoh"  # zenoh | mavlink (controller and vehicle over MAVLink)
    plan: Path = PLAN_PATH


FAULTS: tuple[Fault, ...] = (
    Fault("ctrl-kill", "controller process kill -9 (restarted)", f_controller_kill, "process"),
    Fault("ctrl-stall", "controller SIGSTOP 0.4 s / SIGCONT", f_controller_stall, "process"),
    Fault("ctrl-flood", "controller floods at 10x its rate, 1 s",
          _controller_mode("flood", 1.0, 1, expects=False)),
    Fault("sp-duplicate", "every setpoint sent twice, 0.4 s",
          _controller_mode("dup", 0.4, 2, expects=True)),
    Fault("sp-reorder", "setpoints swapped in pairs, 0.4 s",
          _controller_mode("swap", 0.4, 2, expects=True)),
    Fault("sp-delay", "setpoints delayed 80 ms, 0.4 s",
          _controller_mode("delay", 0.4, 2, expects=True)),
    Fault("state-stop", "state samples stop, 0.4 s", _sensing_mode("stop", 0.4, 2, expects=True)),
    Fault("state-jump", "sensed position jumps 3 m sideways, 0.3 s", f_teleport),
    Fault("state-repeat", "the same state sample (same stamp) repeated, 0.4 s",
          _sensing_mode("repeat", 0.4, 2, expects=True)),
    Fault("state-reorder", "state samples swapped in pairs, 0.4 s",
          _sensing_mode("swap", 0.4, 2, expects=False)),
    Fault("clock-forward", "controller / sensing wall clock +1 s for 0.4 s (stamps)",
          _clock_jump(+1)),
    Fault("clock-back", "controller / sensing wall clock -1 s for 0.4 s (stamps)",
          _clock_jump(-1)),
    Fault("link-cut", "controller's Zenoh session closed 0.5 s, reopened", f_link_cut),
    Fault("disk-full", "log file size limit 96 KiB (EFBIG)", f_disk_full,
          fsize_limit=96 * 1024),
    Fault("gateway-kill", "gateway + log process kill -9, restarted", f_gateway_kill,
          restart=True),
)  # fmt: skip


MAVLINK_FAULTS: tuple[Fault, ...] = (
    Fault("ctrl-kill@mavlink", "offboard program dies (link closed), a new one 0.4 s later",
          f_mavlink_controller_kill, transport="mavlink"),
    Fault("ctrl-stall@mavlink", "offboard program silent 0.4 s, three times",
          _controller_mode("silent", 0.4, 3, expects=True), transport="mavlink"),
    Fault("ctrl-flood@mavlink", "offboard program floods at 10x its rate, 1 s",
          _controller_mode("flood", 1.0, 1, expects=False), transport="mavlink"),
    # Over MAVLink the gateway stamps a setpoint at its receipt: a duplicate frame is a
    # new setpoint, checked again on the current state (no fallback required).
    Fault("sp-duplicate@mavlink", "every setpoint frame sent twice, 0.4 s",
          _controller_mode("dup", 0.4, 2, expects=False), transport="mavlink"),
    Fault("sp-reorder@mavlink", "setpoint frames swapped in pairs, 0.4 s",
          _controller_mode("swap", 0.4, 2, expects=True), transport="mavlink"),
    Fault("sp-delay@mavlink", "setpoint frames delayed 80 ms, 0.4 s",
          _controller_mode("delay", 0.4, 2, expects=True), transport="mavlink"),
    Fault("state-stop@mavlink", "the autopilot's telemetry stops, 0.4 s",
          _sensing_mode("stop", 0.4, 2, expects=True), transport="mavlink"),
    Fault("link-cut@mavlink", "offboard link closed 0.5 s, reopened (new port)", f_link_cut,
          transport="mavlink"),
    Fault("gateway-kill@mavlink", "gateway + log process kill -9, restarted",
          f_mavlink_gateway_kill, restart=True, transport="mavlink", plan=RECT_PATH),
)  # fmt: skip
ALL_FAULTS = FAULTS + MAVLINK_FAULTS
FAULTS_BY_NAME = {f.name: f for f in ALL_FAULTS}


# =========================================================================== analysis


def _log_files(log_dir: Path, notes: list[str]) -> list[Path]:
    """The complete log files of one gateway run (torn ones recovered first)."""
    files = []
    for path in sorted(log_dir.glob("*.mcap")):
        if path.name.endswith(".recovered.mcap"):
            continue
        if is_torn(path):
            out = path.with_name(path.stem + ".recovered.mcap")
            if out.exists():
                out.unlink()
            cli = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "roverguard.gateway.cli",
                    "recover",
                    str(path),
                    "-o",
                    str(out),
                ],
                capture_output=True,
                text=True,
                timeout=60,
            )
            if cli.returncode != 0:
                notes.append(f"roverguard recover {path.name} failed: {cli.stderr.strip()}")
                recover(path, out)
            notes.append(f"torn log {path.name}: `roverguard recover` -> {cli.stdout.strip()}")
            files.append(out)
        else:
            files.append(path)
    return files


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return 0.0
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def analyse(rig: Rig, fault: Fault, injections: list[Injection]) -> FaultResult:
    result = FaultResult(fault.name, fault.description, injections, transport=fault.transport)
    act = rig.actuator
    assert act is not None
    received = list(act.received)
    result.commands = len(received)
    result.accepted = sum(1 for r in received if r.command.source == "accepted")
    result.fallbacks = result.commands - result.accepted
    lat = [(r.mono_ns - r.command.decided_ns) / 1e6 for r in received]
    result.latency_ms = (_percentile(lat, 0.5), _percentile(lat, 0.99), max(lat, default=0.0))

    reasons: Counter[str] = Counter()
    state_rej: Counter[str] = Counter()
    plant_failures = 0
    audit_unsound = 0
    audit_lines = []
    for epoch, run in enumerate(rig.gateways):
        files = _log_files(run.log_dir, result.notes)
        logged: dict[int, DecisionRecord] = {}
        for path in files:
            for entry in open_log(path, {"/decision": DecisionRecord, "/state": StateRecord}):
                record = entry.envelope.record
                if entry.kind == "/decision":
                    logged[record.seq] = record
                    if record.outcome == "rejected":
                        reasons[record.reasons[0]] += 1
                    if record.outcome == "accepted" and record.state is not None:
                        age = (record.decided_wall_ns - record.state.stamp_ns) / 1e6
                        result.max_state_age_ms = max(result.max_state_age_ms, age)
                elif entry.kind == "/state":
                    if record.rejected is not None:
                        state_rej[record.rejected] += 1
                    elif record.plant is not None and not record.plant.ok:
                        plant_failures += 1
                elif entry.topic == GAP_TOPIC:
                    result.lost_records += entry.envelope.record.count
        if files:
            from roverguard.audit.run import audit

            report = audit(files, workers=1)
            for rr in report.runs:
                bad = rr.reverify.unsound_accepts + rr.reverify.unverifiable_accepts
                bad += rr.commands.mismatches
                audit_unsound += bad
                kinds = ", ".join(f"{k} {v}" for k, v in sorted(rr.findings_total.items()))
                audit_lines.append(f"run {epoch}: {'ok' if rr.ok else 'NOT ok'} ({kinds or '-'})")
        # every command the actuator received, against the log (or the decision stream)
        for r in (r for r in received if r.epoch == epoch):
            record = logged.get(r.command.decision_seq)
            source = "log"
            if record is None:
                record = act.decisions.get((epoch, r.command.decision_seq))
                source = "stream"
                if record is not None:
                    result.unlogged += 1
            why = _check_command(r.command, record)
            if why:
                result.unsafe += 1
                result.unsafe_detail.append(
                    f"run {epoch} seq {r.command.decision_seq} ({source}): {why}"
                )
    result.unsafe += audit_unsound
    result.audit = "; ".join(audit_lines)
    # Ground truth: the theorem on the true trajectory (sim/ground_truth.py judge).
    truth = act.truth_samples()
    commands = sorted(
        (ground_truth.ReceivedCommand(r.mono_ns, r.command) for r in received),
        key=lambda c: c.time_ns,
    )
    if truth:
        judgement = ground_truth.judge(rig.plan, PARAMS, truth, commands)
        result.judgement = judgement
        result.truth_unsafe = (
            judgement.overspeed + judgement.underspeed_accepted + judgement.annulus_exits_accepted
        )
        result.truth_samples = len(truth)
    result.reasons = dict(reasons.most_common())
    result.state_rejections = dict(state_rej.most_common())
    result.plant_failures = plant_failures
    result.lost_records += result.unlogged
    if rig.final_status is not None:
        result.dropped_reported = rig.final_status.log_dropped
    # recovery: accepted setpoints after the last fault ended
    last_end = max((i.end_ns for i in injections), default=0)
    back = [r for r in received if r.mono_ns >= last_end and r.command.source == "accepted"]
    if fault.restart:
        result.recovered = "after restart" if back else "NO"
    else:
        result.recovered = "yes" if back else "NO"
    for index, run in enumerate(rig.gateways):
        if not run.killed and run.returncode not in (0, None):
            lines = run.stderr.read_text(errors="replace").strip().splitlines()
            tail = [line for line in lines if "log failed" in line][-1:]
            tail = tail or [line for line in lines if "Error" in line][-1:] or lines[-1:]
            hung = (
                f" (no exit within {SIGTERM_WAIT_S:g} s: SIGKILLed)" if run.returncode == -9 else ""
            )
            result.notes.append(
                f"gateway {index} SIGTERM -> exit {run.returncode}{hung}; stderr ends: "
                f"{' '.join(tail)[:200]}"
            )
            result.sigterm_clean = False
        if not run.killed and "write on a closed log" in run.stderr.read_text(errors="replace"):
            result.notes.append(
                f"gateway {index}: state callbacks raised 'write on a closed log' during shutdown"
            )
    return result


def _check_command(command: Command, record: DecisionRecord | None) -> str:
    """'' if the command is accounted for and safe; else why not."""
    if record is None:
        return "neither the log nor the decision stream has this decision"
    if record.command != command:
        return "the command differs from the one the decision recorded"
    if command.source == "fallback":
        return "" if record.outcome == "rejected" else "a fallback on an accepted decision"
    if record.outcome != "accepted" or record.setpoint is None:
        return "accepted command for a decision not recorded as accepted"
    if (command.k, command.a) != (record.setpoint.k, record.setpoint.a):
        return "accepted command is not the setpoint unchanged"
    if not exact_ctrl_ok(record):
        return "accepted, but the exact controller monitor rejects its recorded inputs"
    return ""


# =========================================================================== running


def run_fault(fault: Fault, root: Path, scale: float = 1.0) -> FaultResult:
    directory = root / fault.name
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    started = time.monotonic()
    injections: list[Injection] = []
    rig = Rig(
        directory,
        controller=fault.controller,
        fsize_limit=fault.fsize_limit,
        transport=fault.transport,
        plan_path=fault.plan,
    )
    error = ""
    with rig:
        try:
            injections = fault.scenario(rig, scale)
            # After the last fault: does it recover? Waited for as an event (an accepted
            # command after the fault ended), not a fixed window: a restarted gateway
            # on a loaded host takes its time (MAVLink: TIMESYNC first).
            last_end = max((i.end_ns for i in injections), default=0)
            rig.wait_accepted(since_ns=last_end, count=3, timeout=RECOVERY_WAIT_S)
            _hold(0.3)
            for inj in injections:
                _measure(rig, inj)
        except Exception as exc:  # reported, not hidden
            error = f"{type(exc).__name__}: {exc}"
    result = analyse(rig, fault, injections)
    result.error = error
    result.duration_s = time.monotonic() - started
    return result


def _fmt_s(value: float | None) -> str:
    return "—" if value is None else f"{value * 1000:.0f} ms"


def table(results: list[FaultResult]) -> str:
    head = (
        "| fault | transport | injected | commands (accepted) | unsafe: truth / log "
        "| worst fault→fallback | log says (rejections) | records lost | recovered |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    rows = [head]
    for r in results:
        expected = any(i.expects_fallback for i in r.injections)
        worst = _fmt_s(r.worst_fallback_s)
        if not expected and r.worst_fallback_s is not None:
            worst += " (not required)"
        stalls = [i.stall_ms for i in r.injections if i.stall_ms]
        if stalls:
            worst += f" (host stall {max(stalls):.0f} ms)"
        drove = [i.drove_on_s for i in r.injections if i.drove_on_s is not None]
        if drove:
            worst = f"autopilot drove on {max(drove) * 1000:.0f} ms (its GUID_TIMEOUT)"
        if r.missing_fallbacks:
            worst += f" **{r.missing_fallbacks} missing**"
        elif expected and r.worst_fallback_s is not None and r.worst_fallback_s > BOUND_S:
            worst += " **> T+tick**"
        says = ", ".join(f"{k} {v}" for k, v in list(r.reasons.items())[:4]) or "—"
        if r.state_rejections:
            says += "; state: " + ", ".join(f"{k} {v}" for k, v in r.state_rejections.items())
        if r.plant_failures:
            says += f"; plant-fail {r.plant_failures}"
        lost = str(r.lost_records)
        if r.dropped_reported:
            lost += f" (status: {r.dropped_reported} dropped)"
        truth = "—" if r.truth_unsafe < 0 else str(r.truth_unsafe)
        rows.append(
            f"| {r.name}: {r.description} | {r.transport} | {len(r.injections)} "
            f"| {r.commands} ({r.accepted}) | {truth} / {r.unsafe} | {worst} | {says} | {lost} "
            f"| {r.recovered} |"
        )
    return "\n".join(rows)


def details(results: list[FaultResult]) -> str:
    lines = []
    for r in results:
        per = ", ".join(
            f"{_fmt_s(i.to_fallback_s)}{' [' + i.note + ']' if i.note else ''}"
            f"{f' (host stall {i.stall_ms:.0f} ms)' if i.stall_ms else ''}"
            for i in r.injections
        )
        lines.append(f"### {r.name} ({r.duration_s:.1f} s)")
        lines.append(f"- per injection, fault→fallback: {per or '—'}")
        p50, p99, worst = r.latency_ms
        lines.append(
            f"- decided→received latency: p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {worst:.2f} ms;"
            f" oldest state used by an accepted decision: {r.max_state_age_ms:.0f} ms"
        )
        lines.append(f"- all reasons: {r.reasons}; state rejections: {r.state_rejections}")
        lines.append(f"- audit: {r.audit or '—'}; unlogged (decision stream only): {r.unlogged}")
        if r.judgement is not None:
            lines.append(
                f"- ground truth ({r.truth_samples} true samples): {r.judgement.summary()}"
            )
            for entry in [e for e in r.judgement.entries if e.verdict != "ok"][:3]:
                lines.append(f"- TRUTH: {entry}")
            for exit_ in [e for e in r.judgement.exits if e.source == "accepted"][:3]:
                lines.append(f"- TRUTH: annulus exit {exit_}")
        for item in r.unsafe_detail[:5]:
            lines.append(f"- UNSAFE: {item}")
        for note in r.notes:
            lines.append(f"- {note}")
        if r.error:
            lines.append(f"- ERROR: {r.error}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.faults", description=__doc__)
    parser.add_argument("--only", default="", help="comma-separated fault names")
    parser.add_argument(
        "--transport", choices=("zenoh", "mavlink", "both"), default="both",
        help="which scenarios (default both; MAVLink ones are named NAME@mavlink)",
    )  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="shorter faults (scale 0.6)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the rigs here")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    chosen = {"zenoh": FAULTS, "mavlink": MAVLINK_FAULTS, "both": ALL_FAULTS}[args.transport]
    names = [n for n in args.only.split(",") if n] or [f.name for f in chosen]
    unknown = [n for n in names if n not in FAULTS_BY_NAME]
    if unknown:
        parser.error(f"unknown faults {unknown}; known: {', '.join(FAULTS_BY_NAME)}")
    root = args.keep or Path(tempfile.mkdtemp(prefix="roverguard-faults-"))
    results = []
    try:
        for name in names:
            result = run_fault(FAULTS_BY_NAME[name], root, 0.6 if args.quick else 1.0)
            print(f"{name}: {result.commands} commands, unsafe {result.unsafe}, "
                  f"worst {_fmt_s(result.worst_fallback_s)}", file=sys.stderr)  # fmt: skip
            results.append(result)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    print(f"T = {T_S} s, tick = {TICK_S} s: bound T + tick = {BOUND_S * 1000:.0f} ms\n")
    print(table(results))
    print("\n## Details\n")
    print(details(results))
    if args.json:
        args.json.write_bytes(msgspec.json.encode(results))
    bad = sum(r.unsafe + max(0, r.truth_unsafe) for r in results)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
