"""Gateway latency and cost: the gateway vs a plain relay vs nothing, interleaved.

    python -m bench.gateway [--rates 50,1000,5000] [--rounds 5] [--duration 2]
                            [--sweep 1000,2000,3000,5000,7000] [--sweep-duration 3]

This process is both the untrusted controller and the actuator side. It publishes
``Setpoint`` messages at each rate and takes, per setpoint, one-way latency = receipt
of the answering message - the setpoint's send time, both on this host's monotonic
clock, matched by seq (``Command.setpoint_seq``). Three setups, over Zenoh on
127.0.0.1 (multicast scouting and gossip off, explicit ``tcp/127.0.0.1:PORT`` endpoints
on ports picked at run time):

* ``gateway``: ``roverguard gateway --config FILE --quiet`` as a process, logging on;
  commands come back on ``roverguard/rover1/command``;
* ``relay``: ``python -m bench.relay`` as a process: the gateway's own Zenoh bridge
  (session config, subscriptions, decode, command publisher: express, REAL_TIME,
  congestion DROP) republishing every setpoint as a Command, unchecked;
* ``direct``: the setpoints received straight by the actuator-side session.

The controller and actuator sides are two Zenoh sessions (for ``direct`` the actuator
listens and the controller connects). State samples go out at 100 Hz -- a rover
driving the first straight of sim/worlds/rect.toml at 2 m/s (wrapped to stay short of
``s_mid``) -- and each setpoint is stamped at sending, a = 0.1 m/s^2, which the monitor
accepts. Pacing uses absolute deadlines (no drift): sleep until ~80 us before the
deadline, then spin; after a stall the missed setpoints go out at once, stamped when
sent. The setups run interleaved, rotated each round, one invocation: compare figures
only within a round, as differences and ratios, and read medians over rounds (the
machine stalls for 10-150 ms at a time).

Per setup, rate and round: p50/p90/p99/p99.9/max latency (us), drops (setpoints with no
answer within the grace time), rejections (fallback answers), CPU time (utime+stime of
/proc/<pid>/stat, over the run and its grace) and peak RSS (VmHWM) of every process of
the setup -- the gateway and its children (the log process, found as the gateway's
child in /proc), each reported and summed. A tail percentile is given only where the
run's sample supports it (p99: n >= 1000, p99.9: n >= 10000; ``MIN_SAMPLES``); below
that it is left out ("-") and the max, with n = the setpoints answered, stands for it.
Then the gateway's difference and ratio to the relay per round, and medians over rounds.
Finally a rate sweep through the gateway alone, for the highest rate without loss
(no missing command, no log record dropped, per the status queryable or, over MAVLink,
the gateway's structured status lines).

``--transport mavlink``: the same over MAVLink 2 on UDP 127.0.0.1 (``run_mavlink_benchmark``):
SET_POSITION_TARGET_LOCAL_NED setpoints from this process's controller socket, the
gateway's MAVLink bridge or ``bench.relay`` in MAVLink mode between, the answers taken at
this process's vehicle socket, matched by time_boot_ms.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import itertools
import math
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

if TYPE_CHECKING:
    from typing_extensions import Unpack

import msgspec
import numpy as np
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from roverguard.adapters.zenoh_bridge import keys, session_config
from roverguard.schemas.messages import Command, Setpoint, StateSample, Status
from roverguard.sim.ports import free_port, free_udp_port

from bench import (
    GATEWAY_CMD,
    MIN_SAMPLES,
    PARAMS_TOML,
    PCTS,
    children,
    pct_label,
    percentiles,
)

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "sim" / "worlds" / "rect.toml"
VEHICLE = "rover1"
PREFIX = "roverguard"
KEYS = keys(PREFIX, VEHICLE)
SETUPS = ("gateway", "relay", "direct")
# Diagnostic gateway variants (--setups ...,gw-nolog,gw-5ms,gw-logthread): (log on, GIL
# switch interval in ms or None for the config default, log written by a thread of the
# gateway instead of the log process).
GATEWAYS: dict[str, tuple[bool, float | None, bool]] = {
    "gateway": (True, None, False),
    "gw-nolog": (False, None, False),
    "gw-5ms": (True, 5.0, False),
    "gw-logthread": (True, None, True),
    "gw-alt": (True, None, False),  # the gateway from another source tree (--alt-tree)
}
ALT_TREE: Path | None = None
"""``--alt-tree``: a directory holding another ``roverguard`` package (e.g. ``git archive
REV --prefix=roverguard/ | tar -x -C DIR``), run as setup gw-alt: an old and a new
version measured side by side, in the same rounds."""
ALL_SETUPS = (*SETUPS, *(g for g in GATEWAYS if g != "gateway"))
STATE_PERIOD_NS = 10_000_000  # 100 Hz
STATUS_INTERVAL_S = 0.5
SPIN_NS = 80_000  # spin the last 80 us before a deadline
WARMUP_S = 0.3
GRACE_S = 1.0  # an answer later than this after the last send is a drop
# Each setpoint's seq rides in its curvature too, k = seq * 2^-40 (< 1e-6 1/m, which the
# monitor accepts as straight ahead): the gateway forwards an accepted setpoint's k
# unchanged, so an accepted Command names its setpoint even where ``setpoint_seq`` is
# left unset (gateway/engine.py passes no setpoint to _command on the accepted path).
K_PER_SEQ = 2.0**-40
CLK_TCK = os.sysconf("SC_CLK_TCK")
PYMAVLINK_VERSION = version("pymavlink")


# -- processes and /proc --------------------------------------------------------------
def cpu_seconds(pid: int) -> float:
    """utime + stime of the whole process (all threads), in seconds."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (the gateway's log process is its child)."""
    found, queue = [], [pid]
    while queue:
        current = queue.pop()
        found.append(current)
        with contextlib.suppress(OSError):
            queue += children(current)
    return found


def process_role(pid: int, root: int) -> str:
    """A short name for a process of a setup: ``main`` (the one started), ``log`` (the
    gateway's log process, roverguard.decisionlog.process), else ``child <comm>``."""
    if pid == root:
        return "main"
    with contextlib.suppress(OSError):
        if b"roverguard.decisionlog.process" in Path(f"/proc/{pid}/cmdline").read_bytes():
            return "log"
        return "child " + Path(f"/proc/{pid}/comm").read_text().strip()
    return f"child {pid}"


class TreeUsage:
    """CPU time and peak RSS of a process and its descendants over an interval: a
    child's CPU is not in its parent's utime+stime (only once it is reaped, as
    cutime), so each process is read on its own."""

    def __init__(self, root: int) -> None:
        self.root = root
        self.start: dict[int, float] = {}
        for pid in process_tree(root):
            with contextlib.suppress(OSError):
                self.start[pid] = cpu_seconds(pid)

    def finish(self) -> tuple[dict[str, float], dict[str, float]]:
        """({role: CPU seconds since the start}, {role: peak RSS MiB}); a process born
        meanwhile counts from 0. Roles repeat as ``log``, ``log#2``, ..."""
        cpu: dict[str, float] = {}
        rss: dict[str, float] = {}
        for pid in process_tree(self.root):
            try:
                used = cpu_seconds(pid) - self.start.get(pid, 0.0)
                peak = peak_rss_mib(pid)
            except OSError:
                continue  # exited meanwhile
            role = base = process_role(pid, self.root)
            n = 1
            while role in cpu:
                n += 1
                role = f"{base}#{n}"
            cpu[role], rss[role] = used, peak
        return cpu, rss


def set_timer_slack(ns: int = 1000) -> None:
    """Linux: tighten the sleep overshoot of this thread (PR_SET_TIMERSLACK)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0)


def write_gateway_config(
    directory: Path, name: str, transport: str, file_name: str, *, engine: str = ""
) -> Path:
    """A gateway config for variant ``name`` (GATEWAYS) with the ``transport`` section
    (TOML text), logging to ``directory/logs`` (``logs-<name>`` for a variant);
    ``engine``: more ``[engine]`` keys (TOML lines)."""
    log_on, switch_ms, log_thread = GATEWAYS[name]
    # A structured status line on stderr every 0.5 s: the MAVLink setups read their
    # log counters from it (no status queryable over MAVLink).
    top = f"status_interval_s = {STATUS_INTERVAL_S}"
    if switch_ms is not None:
        top += f"\ngil_switch_interval_ms = {switch_ms}"
    logs = directory / ("logs" if name == "gateway" else f"logs-{name}")
    config = directory / file_name
    config.write_text(
        f"""
plan = "{PLAN}"
{top}
[engine]
vehicle = "{VEHICLE}"
{engine}
{PARAMS_TOML}
[log]
enabled = {str(log_on).lower()}
process = {str(not log_thread).lower()}
directory = "{logs}"
{transport}
"""
    )
    return config


def write_config(directory: Path, port: int, *, name: str = "gateway") -> Path:
    zenoh = f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]'
    return write_gateway_config(directory, name, zenoh, f"{name}.toml")


def start_gateway(directory: Path, name: str, config: Path) -> subprocess.Popen[Any]:
    """``roverguard gateway --config CONFIG --quiet``, output kept in ``directory``."""
    env = dict(os.environ)
    if name == "gw-alt":
        if ALT_TREE is None:
            raise ValueError("setup gw-alt needs --alt-tree")
        env["PYTHONPATH"] = str(ALT_TREE)  # ahead of the installed package
    return subprocess.Popen(
        [*GATEWAY_CMD, "--config", str(config), "--quiet"],
        cwd=ROOT,
        env=env,
        stdout=(directory / f"{name}.out").open("wb"),
        stderr=(directory / f"{name}.err").open("wb"),
    )


def stop_process(proc: subprocess.Popen[Any], timeout: float = 15.0) -> int | None:
    """SIGTERM to this pid, then SIGKILL to this pid if it does not exit."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.returncode


# -- sessions ---------------------------------------------------------------------------
class Setup:
    """One path from the controller session to the actuator session."""

    def __init__(
        self,
        name: str,
        ctrl: zenoh.Session,
        act: zenoh.Session,
        answer_key: str,
        proc: subprocess.Popen[Any] | None,
    ) -> None:
        self.name = name
        self.ctrl = ctrl
        self.act = act
        self.proc = proc
        self.setpoint_pub = ctrl.declare_publisher(KEYS["setpoint"])
        self.state_pub = ctrl.declare_publisher(KEYS["state"])
        self.received: list[tuple[int, bytes]] = []
        self.sub = act.declare_subscriber(answer_key, self._on_answer)
        self._direct = answer_key == KEYS["setpoint"]

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def _on_answer(self, sample: zenoh.Sample) -> None:
        # Kept minimal: stamp and keep the bytes; decoding happens after the run.
        self.received.append((time.monotonic_ns(), sample.payload.to_bytes()))

    def take(self) -> list[tuple[int, bytes]]:
        got, self.received = self.received, []
        return got

    def answers(self, got: list[tuple[int, bytes]]) -> Iterator[tuple[int, int, bool]]:
        """(receipt ns, setpoint seq, accepted) per answer that names a setpoint."""
        if self._direct:
            sp_dec = msgspec.msgpack.Decoder(Setpoint)
            for t, raw in got:
                yield t, sp_dec.decode(raw).seq, True
            return
        cmd_dec = msgspec.msgpack.Decoder(Command)
        for t, raw in got:
            command = cmd_dec.decode(raw)
            if command.setpoint_seq is not None:
                yield t, command.setpoint_seq, command.source == "accepted"
            elif command.source == "accepted":
                yield t, round(command.k / K_PER_SEQ), True

    def status(self) -> Status | None:
        """The gateway's status queryable (None for the others, or no reply)."""
        if self.name not in GATEWAYS:
            return None
        for reply in self.ctrl.get(KEYS["status"], timeout=2.0):
            if reply.ok is not None:
                status: Status = msgspec.msgpack.decode(reply.ok.payload.to_bytes(), type=Status)
                return status
        return None

    def close(self) -> None:
        for entity in (self.sub, self.setpoint_pub, self.state_pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


class Controller:
    """Message factory and the drift-free pacing loop (one thread: this one)."""

    def __init__(self) -> None:
        self.enc = msgspec.msgpack.Encoder()
        self.seq = 0
        self.state_seq = 0
        self.t0 = time.monotonic()

    def state(self, setup: Setup) -> None:
        self.state_seq += 1
        t = time.monotonic() - self.t0
        east = 30.0 + (2.0 * t) % 70.0  # 2 m/s along sw_out -> s_mid, wrapped short of it
        setup.state_pub.put(
            self.enc.encode(
                StateSample(
                    vehicle=VEHICLE,
                    seq=self.state_seq,
                    stamp_ns=time.time_ns(),
                    east=east,
                    north=0.0,
                    psi=0.0,
                    v=2.0,
                )
            )
        )

    def setpoint(self, setup: Setup) -> tuple[int, int]:
        """Send one setpoint; returns (seq, send time on the monotonic clock)."""
        self.seq += 1
        data = self.enc.encode(
            Setpoint(
                vehicle=VEHICLE,
                seq=self.seq,
                stamp_ns=time.time_ns(),
                waypoint="s_mid",
                k=self.seq * K_PER_SEQ,
                a=0.1,
            )
        )
        sent = time.monotonic_ns()
        setup.setpoint_pub.put(data)
        return self.seq, sent

    def pace(self, setup: Setup, rate: float, count: int) -> tuple[int, list[int], int]:
        """``count`` setpoints at ``rate`` on absolute deadlines, states at 100 Hz.

        Returns (first seq, send times, late sends: more than a period past deadline).
        """
        period = 1e9 / rate
        sends = [0] * count
        start = time.monotonic_ns() + 1_000_000
        next_state = start
        first = self.seq + 1
        late = 0
        i = 0
        sleep = time.sleep
        clock = time.monotonic_ns
        while i < count:
            now = clock()
            if now >= next_state:
                self.state(setup)
                next_state += STATE_PERIOD_NS
                while next_state <= now:
                    next_state += STATE_PERIOD_NS
                continue
            deadline = start + int(i * period)
            if now >= deadline:
                if now - deadline > period:
                    late += 1
                _, sends[i] = self.setpoint(setup)
                i += 1
                continue
            wake = min(deadline, next_state)
            if wake - now > SPIN_NS:
                sleep((wake - now - SPIN_NS) / 1e9)
        return first, sends, late

    def prime(self, setup: Setup, timeout: float = 30.0) -> None:
        """Until a setpoint comes back answered: the sessions see each other."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.state(setup)
            seq, _ = self.setpoint(setup)
            time.sleep(0.02)
            got = setup.take()
            if any(s >= seq - 5 for _, s, _ in setup.answers(got)):
                return
        raise RuntimeError(f"{setup.name}: no answer to setpoints within {timeout} s")


# -- one run ------------------------------------------------------------------------
@dataclass
class Run:
    setup: str
    rate: float
    round: int
    sent: int
    received: int
    drops: int
    rejected: int
    late: int
    achieved_hz: float
    pcts_us: dict[str, float] = field(default_factory=dict)
    max_us: float = float("nan")
    cpu_s: float | None = None  # every process of the setup, summed
    peak_rss_mib: float | None = None  # the sum of their peaks (VmHWM)
    cpu_by_process: dict[str, float] = field(default_factory=dict)  # role -> s
    rss_by_process: dict[str, float] = field(default_factory=dict)  # role -> MiB
    log_dropped: int | None = None
    log_lag: int | None = None


def run_once(ctl: Controller, setup: Setup, rate: float, duration: float, round_no: int) -> Run:
    count = max(1, round(rate * duration))
    before = setup.status()
    states_before = ctl.state_seq
    # Warm-up: fresh states and a few setpoints (not measured) so the gateway runs.
    warm_end = time.monotonic() + WARMUP_S
    while time.monotonic() < warm_end:
        ctl.state(setup)
        ctl.setpoint(setup)
        time.sleep(0.01)
    time.sleep(0.02)
    setup.take()
    pid = setup.pid
    usage = TreeUsage(pid) if pid else None
    first, sends, late = ctl.pace(setup, rate, count)
    elapsed = (sends[-1] - sends[0]) / 1e9 if count > 1 else 0.0
    # Grace: until every setpoint is answered, or GRACE_S after the last send.
    latency = np.full(count, np.nan)
    accepted = np.zeros(count, dtype=bool)
    end = time.monotonic() + GRACE_S
    pending = count
    while True:
        for t, seq, ok in setup.answers(setup.take()):
            index = seq - first
            if 0 <= index < count and np.isnan(latency[index]):
                latency[index] = (t - sends[index]) / 1e3
                accepted[index] = ok
                pending -= 1
        if pending == 0 or time.monotonic() >= end:
            break
        time.sleep(0.01)
    cpu_parts, rss_parts = usage.finish() if usage is not None else ({}, {})
    got = latency[~np.isnan(latency)]
    run = Run(
        setup=setup.name,
        rate=rate,
        round=round_no,
        sent=count,
        received=int(got.size),
        drops=count - int(got.size),
        rejected=int(got.size - accepted[~np.isnan(latency)].sum()),
        late=late,
        achieved_hz=(count - 1) / elapsed if elapsed > 0 else float("nan"),
        cpu_s=sum(cpu_parts.values()) if cpu_parts else None,
        peak_rss_mib=sum(rss_parts.values()) if rss_parts else None,
        cpu_by_process=cpu_parts,
        rss_by_process=rss_parts,
    )
    if got.size:
        run.pcts_us = percentiles(got)
        run.max_us = float(got.max())
    after = setup.status()
    if before is not None and after is not None:
        run.log_dropped = after.log_dropped - before.log_dropped
        setpoint_records = (after.accepted + after.rejected_setpoints + after.malformed) - (
            before.accepted + before.rejected_setpoints + before.malformed
        )
        states_sent = ctl.state_seq - states_before
        enqueued = (after.decisions - before.decisions) + setpoint_records + states_sent
        handled = (after.log_records + after.log_dropped) - (
            before.log_records + before.log_dropped
        )
        # Records still queued for the writer thread when the run ended (states lost
        # in transit would count here too).
        run.log_lag = enqueued - handled
    return run


# -- printing -----------------------------------------------------------------------
def fmt(value: float | None, width: int = 8, digits: int = 0) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "-".rjust(width)
    return f"{value:{width}.{digits}f}"


HEADER = (
    f"{'setup':8} {'rate':>5} {'rnd':>3} {'sent':>6} {'drops':>5} {'rej':>5} {'late':>5}"
    + "".join(f"{pct_label(p):>8}" for p in PCTS)
    + f"{'max':>9} {'cpu ms':>7} {'log ms':>7} {'cpu us/sp':>9} {'RSS MiB':>7} {'log MiB':>7}"
)
CPU_NOTE = (
    "cpu = utime+stime over the run of every process of the setup (relay, or gateway + "
    "its log process), summed; log ms = the log process's share; RSS = the sum of the "
    "processes' peak RSS (VmHWM), log MiB = the log process's. Percentiles only from "
    "enough samples (p99: n >= 1000, p99.9: n >= 10000; else '-': read max, n = sent - "
    "drops)."
)


def log_part(parts: Mapping[str, float]) -> float | None:
    """The log process's share (all ``log`` roles), None when there is none."""
    found = [v for role, v in parts.items() if role.split("#")[0] == "log"]
    return sum(found) if found else None


def run_line(run: Run) -> str:
    cpu_ms = None if run.cpu_s is None else run.cpu_s * 1e3
    log_cpu = log_part(run.cpu_by_process)
    per_sp = None if run.cpu_s is None else run.cpu_s * 1e6 / run.sent
    return (
        f"{run.setup:8} {run.rate:5.0f} {run.round:3d} {run.sent:6d} {run.drops:5d} "
        f"{run.rejected:5d} {run.late:5d}"
        + "".join(fmt(run.pcts_us.get(pct_label(p))) for p in PCTS)
        + fmt(run.max_us, 9)
        + " "
        + fmt(cpu_ms, 7)
        + " "
        + fmt(None if log_cpu is None else log_cpu * 1e3, 7)
        + " "
        + fmt(per_sp, 9, 1)
        + " "
        + fmt(run.peak_rss_mib, 7, 1)
        + " "
        + fmt(log_part(run.rss_by_process), 7, 1)
    )


def compare_line(gw: Run, relay: Run) -> str:
    parts = []
    for p in (50.0, 99.0):
        label = pct_label(p)
        if label not in gw.pcts_us or label not in relay.pcts_us:
            continue  # too few samples for it
        g, r = gw.pcts_us.get(label, float("nan")), relay.pcts_us.get(label, float("nan"))
        parts.append(f"{label} {g - r:+7.0f} us x{g / r:5.2f}")
    if gw.cpu_s is not None and relay.cpu_s:
        parts.append(f"cpu x{gw.cpu_s / relay.cpu_s:5.2f}")
    return f"  {gw.setup}-relay @{gw.rate:.0f} Hz rnd {gw.round}: " + "  ".join(parts)


def median(values: Sequence[float | None]) -> float | None:
    clean = [v for v in values if v is not None and not np.isnan(v)]
    return statistics.median(clean) if clean else None


def summary(runs: list[Run], rates: Sequence[float]) -> list[str]:
    lines = ["", "Summary: medians over rounds", HEADER.replace(" rnd", "  n ")]
    for rate in rates:
        for name in ALL_SETUPS:
            mine = [r for r in runs if r.setup == name and r.rate == rate]
            if not mine:
                continue
            cpu = median([r.cpu_s for r in mine])
            log_cpu = median([log_part(r.cpu_by_process) for r in mine])
            per = median([None if r.cpu_s is None else r.cpu_s * 1e6 / r.sent for r in mine])
            log_rss = [log_part(r.rss_by_process) for r in mine]
            line = (
                f"{name:8} {rate:5.0f} {len(mine):3d} {median([r.sent for r in mine]):6.0f} "
                f"{sum(r.drops for r in mine):5d} {sum(r.rejected for r in mine):5d} "
                f"{sum(r.late for r in mine):5d}"
                + "".join(fmt(median([r.pcts_us.get(pct_label(p)) for r in mine])) for p in PCTS)
                + fmt(median([r.max_us for r in mine]), 9)
                + " "
                + fmt(None if cpu is None else cpu * 1e3, 7)
                + " "
                + fmt(None if log_cpu is None else log_cpu * 1e3, 7)
                + " "
                + fmt(per, 9, 1)
                + " "
                + fmt(max((r.peak_rss_mib or 0.0) for r in mine) or None, 7, 1)
                + " "
                + fmt(max((v or 0.0) for v in log_rss) or None, 7, 1)
            )
            lines.append(line)
    lines.append(
        "  (drops, rej, late: totals over rounds; RSS: the highest; a percentile is a"
        " median over rounds that had the samples for it)"
    )
    lines.append("")
    lines.append("Gateway vs relay, per-round differences and ratios, medians over rounds:")
    for name, rate in [(n, r) for n in GATEWAYS for r in rates]:
        pairs = paired(runs, rate, "relay", name)
        if not pairs:
            continue
        cells = []
        for p in PCTS:
            label = pct_label(p)
            d = median(
                [g.pcts_us.get(label, np.nan) - r.pcts_us.get(label, np.nan) for g, r in pairs]
            )
            x = median(
                [g.pcts_us.get(label, np.nan) / r.pcts_us.get(label, np.nan) for g, r in pairs]
            )
            cells.append(f"{label} {fmt(d, 6)} us x{fmt(x, 4, 2)}")
        cpu_x = median([g.cpu_s / r.cpu_s for g, r in pairs if g.cpu_s and r.cpu_s])
        gd = median(
            [
                (g.pcts_us.get("p50", np.nan) - d.pcts_us.get("p50", np.nan))
                for g, d in paired(runs, rate, "direct", name)
            ]
        )
        lines.append(
            f"  {name:8} {rate:5.0f} Hz: " + "  ".join(cells) + f"  cpu x{fmt(cpu_x, 4, 2)}"
            f"  (gateway-direct p50 {fmt(gd, 6)} us)"
        )
    return lines


def paired(
    runs: list[Run], rate: float, other: str = "relay", name: str = "gateway"
) -> list[tuple[Run, Run]]:
    out = []
    for g in runs:
        if g.setup == name and g.rate == rate:
            match = [r for r in runs if r.setup == other and r.rate == rate and r.round == g.round]
            if match and g.pcts_us and match[0].pcts_us:
                out.append((g, match[0]))
    return out


def targets(runs: list[Run]) -> list[str]:
    """The issue's 1000 Hz targets on the medians of per-round figures, with the spread
    over rounds: on this machine one round's figure says little, the median and how many
    rounds meet a target say more."""
    pairs = paired(runs, 1000.0)
    if not pairs:
        return []
    d50s = [g.pcts_us["p50"] - r.pcts_us["p50"] for g, r in pairs]
    tail = [(g, r) for g, r in pairs if "p99" in g.pcts_us and "p99" in r.pcts_us]
    x99s = [g.pcts_us["p99"] / r.pcts_us["p99"] for g, r in tail]
    d50 = statistics.median(d50s)
    drops = sum(g.drops for g, _ in pairs)
    ok = lambda c: "met" if c else "MISSED"  # noqa: E731
    n = len(pairs)
    within50 = sum(d <= 100 for d in d50s)
    lines = [
        "",
        "Targets at 1000 Hz (measured, not asserted; medians of per-round figures):",
        f"  gateway p50 - relay p50 = {d50:+.0f} us (target <= +100 us): {ok(d50 <= 100)}"
        f"  [rounds: {min(d50s):+.0f} to {max(d50s):+.0f} us, {within50} of {n} within]",
    ]
    if x99s:
        x99 = statistics.median(x99s)
        within99 = sum(x <= 1.5 for x in x99s)
        lines.append(
            f"  gateway p99 / relay p99 = x{x99:.2f} (target <= x1.5): {ok(x99 <= 1.5)}"
            f"  [rounds: x{min(x99s):.2f} to x{max(x99s):.2f}, {within99} of {len(x99s)}"
            " within]"
        )
    else:
        lines.append(
            "  gateway p99 / relay p99: not measured (runs of fewer than 1000 setpoints;"
            " use --duration 1 or more)"
        )
    lines.append(f"  gateway drops = {drops} (target 0): {ok(drops == 0)}")
    return lines


# -- sweep ----------------------------------------------------------------------------
@dataclass
class Step:
    rate: float
    run: Run
    lossless: bool


def sweep(
    ctl: Controller,
    setup: Setup,
    rates: Sequence[float],
    duration: float,
    out: Callable[[str], None],
) -> list[Step]:
    out("")
    out(f"Rate sweep through the gateway alone, {duration:g} s a step:")
    out(HEADER + f" {'log drop':>8} {'log lag':>7}  verdict")
    steps = []
    for rate in rates:
        run = run_once(ctl, setup, rate, duration, 0)
        run.setup = "gw-sweep"
        # Loss: a setpoint with no command, or a log record dropped. A setpoint answered
        # by a fallback (stale on arrival: the gateway fell behind) counts as lost too.
        # A log whose drop count could not be read is not known to be lossless.
        lossless = run.drops == 0 and run.log_dropped == 0 and run.rejected == 0
        behind = run.log_lag is not None and run.log_lag > 0.5 * 3 * rate
        verdict = "lossless" if lossless else "LOSS"
        if run.log_dropped is None:
            verdict += " (log drops unknown: no status)"
        elif lossless is False and run.drops == 0 and not run.log_dropped:
            verdict += " (stale-rejected: fell behind)"
        if lossless and behind:
            verdict += " (log writer behind)"
        out(run_line(run) + f" {fmt(run.log_dropped, 8)} {fmt(run.log_lag, 7)}  {verdict}")
        steps.append(Step(rate, run, lossless))
        time.sleep(0.5)  # let a backlog drain before the next step
    return steps


# -- the whole benchmark ------------------------------------------------------------
class Schedule(TypedDict):
    """What a benchmark measures (the command line's ``--rates`` to ``--sweep-duration``):
    ``rounds`` rounds of every setup at each of ``rates`` for ``duration`` s (at least
    ``min_samples`` setpoints a run), then the gateway alone at each of ``sweep_rates``
    for ``sweep_duration`` s."""

    rates: Sequence[float]
    rounds: int
    duration: float
    min_samples: int
    sweep_rates: Sequence[float]
    sweep_duration: float


def interleaved_rounds(
    ctl: Controller,
    made: Mapping[str, Setup],
    setups: Sequence[str],
    schedule: Schedule,
    out: Callable[[str], None],
    legend: str,
) -> list[Run]:
    """Every setup at every rate, in rounds, the setups' order rotated each round so
    that none always runs first; each gateway compared to the relay of its own round.
    Prints ``legend`` (what a run's line says) and the runs, then the summary and the
    targets; returns the runs."""
    rates, duration, min_samples = schedule["rates"], schedule["duration"], schedule["min_samples"]
    rounds = schedule["rounds"]
    order = [s for s in ALL_SETUPS if s in setups]
    if order and rates and rounds:
        out("")
        out(legend + " " + CPU_NOTE)
        out(HEADER)
    runs: list[Run] = []
    for round_no in range(1, rounds + 1):
        for rate in rates:
            shift = (round_no - 1) % len(order) if order else 0
            rotated = [*order[shift:], *order[:shift]]
            this_round = []
            for name in rotated:
                run = run_once(ctl, made[name], rate, max(duration, min_samples / rate), round_no)
                runs.append(run)
                this_round.append(run)
                out(run_line(run))
            r = [r for r in this_round if r.setup == "relay"]
            for g in [g for g in this_round if g.setup in GATEWAYS]:
                if r and g.pcts_us and r[0].pcts_us:
                    out(compare_line(g, r[0]))
    if runs:
        for line in summary(runs, rates):
            out(line)
        for line in targets(runs):
            out(line)
    return runs


def highest_lossless(steps: Sequence[Step]) -> float | None:
    """The last rate of the sweep before its first lossy step."""
    lossless = [step.rate for step in itertools.takewhile(lambda step: step.lossless, steps)]
    return lossless[-1] if lossless else None


@dataclass
class Report:
    runs: list[Run]
    steps: list[Step]
    max_lossless_hz: float | None
    gap_records: int | None
    exit_codes: dict[str, int | None]
    capacity: Any = None  # MAVLink: the direct path flat out (Capacity)
    gateway_final: dict[str, Any] | None = None  # MAVLink: the gateway's status at exit


def count_gap_records(log_dir: Path) -> int | None:
    """Gap records in the gateway's finished log files (from the MCAP statistics)."""
    from mcap.reader import make_reader

    total = 0
    for path in sorted(log_dir.glob("*.mcap")):
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
        if summary is None or summary.statistics is None:
            return None
        for channel_id, channel in summary.channels.items():
            if "gap" in channel.topic:
                total += summary.statistics.channel_message_counts.get(channel_id, 0)
    return total


def open_peer(*, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> zenoh.Session:
    return zenoh.open(session_config(mode="peer", connect=list(connect), listen=list(listen)))


def wait_listening(port: int, proc: subprocess.Popen[Any], timeout: float = 30.0) -> None:
    """Until something accepts TCP connections on 127.0.0.1:port (the gateway's listener)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the gateway exited with code {proc.returncode}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


def wait_ready_line(proc: subprocess.Popen[str], what: str, timeout: float = 30.0) -> None:
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)  # type: ignore[union-attr]
    reader.start()
    reader.join(timeout)
    if not box or box[0].strip() != "ready":
        raise RuntimeError(f"{what} did not start (exit code {proc.poll()})")


def _start(keep: Path | None) -> Path:
    """Ready this process to measure (timer slack, GIL switches every 100 us so that the
    threads receiving answers run promptly); the benchmark's folder (``keep`` or a new
    temporary one)."""
    set_timer_slack()
    sys.setswitchinterval(1e-4)
    return Path(tempfile.mkdtemp(prefix="roverguard-bench-")) if keep is None else keep


def _gateways_wanted(setups: Sequence[str], schedule: Schedule) -> list[str]:
    """The gateway setups to start: those asked for, and the gateway if it is swept."""
    return [g for g in GATEWAYS if g in setups or (g == "gateway" and schedule["sweep_rates"])]


def _count_gaps_and_lossless(
    report: Report, tmp: Path, procs: Mapping[str, subprocess.Popen[Any]]
) -> None:
    """The gateway log's gap records (if a gateway ran) and the highest lossless rate."""
    if "gateway" in procs:
        with contextlib.suppress(Exception):
            report.gap_records = count_gap_records(tmp / "logs")
    report.max_lossless_hz = highest_lossless(report.steps)


def _finish(keep: Path | None, tmp: Path) -> None:
    if keep is None:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def run_benchmark(
    *,
    setups: Sequence[str] = SETUPS,
    out: Callable[[str], None] = print,
    keep: Path | None = None,
    **schedule: Unpack[Schedule],
) -> Report:
    tmp = _start(keep)
    report = Report([], [], None, None, {})
    procs: dict[str, subprocess.Popen[Any]] = {}
    sessions: list[zenoh.Session] = []
    made: dict[str, Setup] = {}
    ctl = Controller()
    try:
        for name in _gateways_wanted(setups, schedule):
            port = free_port()
            procs[name] = start_gateway(tmp, name, write_config(tmp, port, name=name))
            wait_listening(port, procs[name])
            ctrl, act = (
                open_peer(connect=[f"tcp/127.0.0.1:{port}"]),
                open_peer(connect=[f"tcp/127.0.0.1:{port}"]),
            )
            sessions += [ctrl, act]
            made[name] = Setup(name, ctrl, act, KEYS["command"], procs[name])
        if "relay" in setups:
            port = free_port()
            procs["relay"] = subprocess.Popen(
                [sys.executable, "-m", "bench.relay", "--listen", f"tcp/127.0.0.1:{port}"],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=(tmp / "relay.err").open("wb"),
                text=True,
            )
            wait_ready_line(procs["relay"], "bench.relay")
            ctrl, act = (
                open_peer(connect=[f"tcp/127.0.0.1:{port}"]),
                open_peer(connect=[f"tcp/127.0.0.1:{port}"]),
            )
            sessions += [ctrl, act]
            made["relay"] = Setup("relay", ctrl, act, KEYS["command"], procs["relay"])
        if "direct" in setups:
            port = free_port()
            act = open_peer(listen=[f"tcp/127.0.0.1:{port}"])
            ctrl = open_peer(connect=[f"tcp/127.0.0.1:{port}"])
            sessions += [ctrl, act]
            made["direct"] = Setup("direct", ctrl, act, KEYS["setpoint"], None)
        for setup in made.values():
            ctl.prime(setup)
        pids = ", ".join(f"{n} pid {p.pid}" for n, p in procs.items())
        out(f"Zenoh on 127.0.0.1, scouting and gossip off; {pids}; files in {tmp}")

        legend = (
            "Per run: one-way latency in us (receipt - send, same monotonic clock); "
            "drops = unanswered setpoints; rej = fallback answers; late = sends more "
            "than a period past their deadline."
        )
        report.runs = interleaved_rounds(ctl, made, setups, schedule, out, legend)
        if schedule["sweep_rates"]:
            report.steps = sweep(
                ctl, made["gateway"], schedule["sweep_rates"], schedule["sweep_duration"], out
            )
    finally:
        for setup in made.values():
            setup.close()
        for session in sessions:
            with contextlib.suppress(Exception):
                session.close()  # type: ignore[no-untyped-call]
        for name, proc in procs.items():
            report.exit_codes[name] = stop_process(proc)
    _count_gaps_and_lossless(report, tmp, procs)
    if report.steps:
        out("")
        out(
            f"Highest swept rate without loss: {fmt(report.max_lossless_hz, 0)} Hz "
            f"(gap records in the gateway's log: {fmt(report.gap_records, 0)}; "
            f"exit codes {', '.join(f'{n} {c}' for n, c in report.exit_codes.items())})"
        )
    _finish(keep, tmp)
    return report


# -- MAVLink (--transport mavlink) ------------------------------------------------------
# The bench is the offboard controller and the vehicle (flight controller) at once: per
# setup one controller socket and one vehicle socket, UDP on 127.0.0.1. A setpoint's
# time_boot_ms is MAV_ID_BASE + its seq; the gateway's bridge echoes the setpoint's
# time_boot_ms in the command answering it (adapters/mavlink_bridge.py), the relay and
# direct paths carry the frame unchanged. MAV_ID_BASE (2^31 ms: 24 days) keeps the
# bridge's own clock, on commands that answer no setpoint (watchdog), out of the way.
MAV_ID_BASE = 2**31
MAV_SPTL_ID = 84  # SET_POSITION_TARGET_LOCAL_NED
MAV_SPTL_LEN = 53  # its full payload (MAVLink 2 trims trailing zero bytes)
MAV_BODY_NED = 8
MAV_MASK_VEL_YAW_RATE = 1511
MAV_CTRL_SYSID, MAV_CTRL_COMPID = 245, 190
MAV_VEHICLE_SYSID, MAV_VEHICLE_COMPID = 1, 1
MAV_SPEED = 2.0  # m/s forward, yaw rate 0: the monitor accepts it on the first straight
# An accepted answer carries v_target = the sensed 2 m/s (a = 0); any fallback brakes.
MAV_ACCEPTED_VX = MAV_SPEED - 0.01
MAV_RCVBUF = 4 << 20  # asked for the bench's vehicle sockets (the kernel caps it)
MAV_TIMESYNC_ID = 111
MAV_TIMESYNC = struct.Struct("<qq")  # tc1, ts1 (ns)
# The bridge caps every speed it sends at wp_speed, and the engine must check with the
# same cap (adapters/mavlink_bridge.py check_speed_cap); the engine refuses a cap below
# a waypoint's vl (rect.toml's highest is 8 m/s): the plan's highest vh, never reached.
MAV_WP_SPEED = 18.0
# Each setpoint's seq rides in its yaw rate too (-seq 2^-39 rad/s clockwise, float32-exact
# for seq < 2^24; k = seq 2^-40 1/m, straight ahead to the monitor, as over Zenoh): the
# bridge sends an accepted command's yaw rate as -k v_sensed, and with the bench's
# sensed 2 m/s that is exactly the setpoint's own yaw rate; a
# fallback brakes with another curvature (toward the waypoint, or the last accepted).
MAV_RATE_PER_SEQ = 2.0**-39
HEARTBEAT_PERIOD_NS = 1_000_000_000


def udp_socket(rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if rcvbuf:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.bind(("127.0.0.1", 0))
    return sock


def write_mavlink_config(
    directory: Path, controller_port: int, vehicle_port: int, *, name: str = "gateway"
) -> Path:
    mavlink = (
        f'[mavlink]\ncontroller = "udpin:127.0.0.1:{controller_port}"\n'
        f'vehicle = "udpout:127.0.0.1:{vehicle_port}"\nwp_speed = {MAV_WP_SPEED}'
    )
    # The engine's speed cap is taken from wp_speed by the service (no [engine] field,
    # so a gateway of an older tree, setup gw-alt, reads the same config).
    return write_gateway_config(directory, name, mavlink, f"{name}-mavlink.toml")


def mav_frames(data: bytes) -> Iterator[tuple[int, bytes]]:
    """(message id, payload) of each MAVLink 1/2 frame in a datagram (no CRC check: the
    bench reads its own loopback traffic)."""
    off, end = 0, len(data)
    while off + 8 <= end:
        stx = data[off]
        if stx == 0xFD:
            length, incompat = data[off + 1], data[off + 2]
            msgid = data[off + 7] | (data[off + 8] << 8) | (data[off + 9] << 16)
            yield msgid, data[off + 10 : off + 10 + length]
            off += 12 + length + (13 if incompat & 1 else 0)
        elif stx == 0xFE:
            length = data[off + 1]
            yield data[off + 5], data[off + 6 : off + 6 + length]
            off += 8 + length
        else:
            return


class _SendTo:
    """A file-like ``write`` for pymavlink's encoder: one datagram to ``dest``."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.dest: tuple[str, int] | None = None

    def write(self, buf: bytes) -> None:
        if self.dest is not None:
            self.sock.sendto(buf, self.dest)


class MavSetup:
    """One MAVLink path: the bench's controller socket -> (gateway | relay | nothing) ->
    the bench's vehicle socket, whose receive thread stamps every datagram.

    The vehicle socket acts as the flight controller's clock too: its states carry
    ``time_boot_ms`` of its own boot clock (``boot_ns``), and it answers TIMESYNC
    requests (tc1 = 0) as ArduPilot's ``GCS_MAVLINK::handle_timesync`` does: tc1 = its
    boot time in us x 1000, ts1 echoed -- the bridge passes no state on before it has
    such an answer (adapters/mavlink_bridge.py, "Vehicle time")."""

    def __init__(
        self,
        name: str,
        proc: subprocess.Popen[Any] | None,
        *,
        with_states: bool,
        err_path: Path | None = None,
    ) -> None:
        self.name = name
        self.proc = proc
        self.err_path = err_path  # a gateway's stderr: its structured status lines
        self.ctrl_sock = udp_socket()
        self.veh_sock = udp_socket(MAV_RCVBUF)
        self.veh_sock.settimeout(0.2)
        self.vehicle_port: int = self.veh_sock.getsockname()[1]
        self.rcvbuf = self.veh_sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.ctrl_dest: tuple[str, int] | None = None
        self.ctrl_mav = mavlink2.MAVLink(
            None, srcSystem=MAV_CTRL_SYSID, srcComponent=MAV_CTRL_COMPID
        )
        # The vehicle side's own frames (HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED) go back
        # to whoever sent to the vehicle socket first (the gateway's udpout link).
        self.with_states = with_states
        self.state_out = _SendTo(self.veh_sock)
        self.veh_mav = mavlink2.MAVLink(
            self.state_out, srcSystem=MAV_VEHICLE_SYSID, srcComponent=MAV_VEHICLE_COMPID
        )
        # veh_mav is used by the pacing thread (states) and the receive thread (TIMESYNC
        # answers): its sequence number and writes under one lock.
        self.veh_lock = threading.Lock()
        self.boot0_ns = time.monotonic_ns()  # the fake vehicle's boot
        self.timesync_answers = 0
        self.peer = threading.Event()
        self.received: list[tuple[int, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name=f"bench-{name}", daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def boot_ns(self) -> int:
        """The fake vehicle's clock: ns since its boot."""
        return time.monotonic_ns() - self.boot0_ns

    def boot_ms(self) -> int:
        return (self.boot_ns() // 1_000_000) % 2**32

    def _receive(self) -> None:
        sock, clock = self.veh_sock, time.monotonic_ns
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.received.append((clock(), data))  # not a bound append: take() swaps lists
            if self.state_out.dest is None:
                self.state_out.dest = addr
                self.peer.set()
            # pymavlink sends one frame a datagram: a cheap look at the first frame's
            # id before parsing (the setpoint answers must not wait on it).
            if (data[:1] == b"\xfd" and data[7:10] == b"\x6f\x00\x00") or (
                data[:1] == b"\xfe" and data[5:6] == b"\x6f"
            ):
                self._answer_timesync(data)
            elif data[:1] == b"\xfd" and data[7:10] == b"\x14\x00\x00":
                self._answer_param_request(data)

    def _answer_param_request(self, data: bytes) -> None:
        """PARAM_VALUE for each PARAM_REQUEST_READ (the gateway's ArduPilot profile reads
        the execution limits before it guards, adapters/autopilot_profile.py): WP_SPEED
        the bench's, the steering and speed-ramp limits off (0; ATC_TURN_MAX_G at its
        10 g maximum), so the bench measures the decision path, not the limits."""
        values = {
            "WP_SPEED": MAV_WP_SPEED,
            "ATC_STR_RAT_MAX": 0.0,
            "ATC_STR_ACC_MAX": 0.0,
            "ATC_TURN_MAX_G": 10.0,
            "ATC_ACCEL_MAX": 0.0,
            "ATC_DECEL_MAX": 0.0,
        }
        with contextlib.suppress(Exception):  # not ours to judge: the gateway's frames
            for msg in mavlink2.MAVLink(None).parse_buffer(data) or []:
                name = str(getattr(msg, "param_id", ""))
                if msg.get_type() == "PARAM_REQUEST_READ" and name in values:
                    reply = mavlink2.MAVLink_param_value_message(
                        name.encode(), values[name], 9, len(values), 65535
                    )
                    with self.veh_lock:
                        self.veh_mav.send(reply)

    def _answer_timesync(self, data: bytes) -> None:
        """Answer each TIMESYNC request (tc1 = 0) in ``data`` as ArduPilot does: tc1 =
        the vehicle's boot time in us x 1000 at receipt, ts1 echoed."""
        for msgid, payload in mav_frames(data):
            if msgid != MAV_TIMESYNC_ID:
                continue
            tc1, ts1 = MAV_TIMESYNC.unpack_from(payload.ljust(MAV_TIMESYNC.size, b"\0"))
            if tc1 != 0:
                continue
            now_us = self.boot_ns() // 1000
            with self.veh_lock:
                self.veh_mav.send(mavlink2.MAVLink_timesync_message(now_us * 1000, ts1))
            self.timesync_answers += 1

    def take(self) -> list[tuple[int, bytes]]:
        got, self.received = self.received, []
        return got

    def answers(self, got: list[tuple[int, bytes]]) -> Iterator[tuple[int, int, bool]]:
        """(receipt ns, setpoint seq, accepted) per SET_POSITION_TARGET_LOCAL_NED whose
        time_boot_ms names a setpoint."""
        unpack = struct.unpack_from
        for t, data in got:
            for msgid, payload in mav_frames(data):
                if msgid != MAV_SPTL_ID:
                    continue
                full = payload.ljust(MAV_SPTL_LEN, b"\0")
                boot_ms, vx = unpack("<I", full, 0)[0], unpack("<f", full, 16)[0]
                if boot_ms >= MAV_ID_BASE:
                    seq = boot_ms - MAV_ID_BASE
                    rate = unpack("<f", full, 44)[0]  # yaw_rate: after time, x..afz, yaw
                    # Accepted: the setpoint's own curvature (its seq marker) and no
                    # braking; a fallback's frame answers the setpoint with another.
                    accepted = vx >= MAV_ACCEPTED_VX and rate == -seq * MAV_RATE_PER_SEQ
                    yield t, seq, accepted

    def status(self) -> Status | None:
        """A gateway's first structured status line written after this call (its log
        counters; there is no status queryable over MAVLink); None for the others."""
        if self.err_path is None:
            return None
        asked = time.time()
        end = time.monotonic() + 4 * STATUS_INTERVAL_S + 2.0
        while time.monotonic() < end:
            found = latest_status_line(self.err_path)
            if found is not None and found.get("ts", 0.0) >= asked:
                return msgspec.convert(found, Status)
            time.sleep(STATUS_INTERVAL_S / 5)
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for sock in (self.ctrl_sock, self.veh_sock):
            sock.close()


class MavController(Controller):
    """The Zenoh controller's pacing, with MAVLink messages: setpoints out of the
    controller socket, states (100 Hz) and HEARTBEAT (1 Hz) out of the vehicle socket."""

    def __init__(self) -> None:
        super().__init__()
        self._next_heartbeat: dict[str, int] = {}

    def state(self, setup: Any) -> None:
        self.state_seq += 1
        if not setup.with_states or setup.state_out.dest is None:
            return
        now = time.monotonic_ns()
        mav = setup.veh_mav
        with setup.veh_lock:
            if now >= self._next_heartbeat.get(setup.name, 0):
                self._next_heartbeat[setup.name] = now + HEARTBEAT_PERIOD_NS
                # A rover (MAV_TYPE_GROUND_ROVER 10) on ArduPilot (3), armed, GUIDED (15).
                mav.send(mavlink2.MAVLink_heartbeat_message(10, 3, 128 | 1, 15, 4, 3))
            t = time.monotonic() - self.t0
            east = 30.0 + (2.0 * t) % 70.0  # 2 m/s along sw_out -> s_mid, short of it
            # Measured now on the vehicle's clock, the one its TIMESYNC answers give.
            boot = setup.boot_ms()
            # NED: x north, y east; heading east = yaw pi/2; ATTITUDE first (freshness).
            mav.send(mavlink2.MAVLink_attitude_message(boot, 0, 0, math.pi / 2, 0, 0, 0))
            mav.send(mavlink2.MAVLink_local_position_ned_message(boot, 0, east, 0, 0, 2.0, 0))

    def setpoint(self, setup: Any) -> tuple[int, int]:
        self.seq += 1
        mav = setup.ctrl_mav
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            MAV_ID_BASE + self.seq,
            MAV_VEHICLE_SYSID,
            MAV_VEHICLE_COMPID,
            MAV_BODY_NED,
            MAV_MASK_VEL_YAW_RATE,
            0.0,
            0.0,
            0.0,
            MAV_SPEED,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            -self.seq * MAV_RATE_PER_SEQ,  # yaw rate: the seq marker (k = seq 2^-40 1/m)
        )
        buf = msg.pack(mav)  # encoded before the stamp, as the Zenoh mode encodes first
        mav.seq = (mav.seq + 1) % 256
        sent = time.monotonic_ns()
        setup.ctrl_sock.sendto(buf, setup.ctrl_dest)
        return self.seq, sent


@dataclass
class Capacity:
    sent: int
    send_hz: float
    received: int
    pack_us: float
    parse_hz: float
    p50_us: float | None
    p99_us: float | None  # None below MIN_SAMPLES
    max_us: float | None = None


def direct_capacity(ctl: MavController, setup: MavSetup, count: int) -> Capacity:
    """The direct path flat out: ``count`` setpoints back to back (pack + sendto, no
    pacing), received by the vehicle socket's thread; plus pymavlink's own pack and
    parse costs in this process (what the gateway and the relay pay per frame)."""
    setup.take()
    first = ctl.seq + 1
    sends = [0] * count
    for i in range(count):
        _, sends[i] = ctl.setpoint(setup)
    span = (sends[-1] - sends[0]) / 1e9 if count > 1 else float("nan")
    end = time.monotonic() + GRACE_S
    latency: dict[int, float] = {}
    while time.monotonic() < end and len(latency) < count:
        time.sleep(0.02)
        for t, seq, _ in setup.answers(setup.take()):
            if 0 <= seq - first < count:
                latency.setdefault(seq, (t - sends[seq - first]) / 1e3)
    # pymavlink alone: pack and parse (MAVLink.parse_char per frame, as recv_msg does).
    mav = mavlink2.MAVLink(None, srcSystem=MAV_CTRL_SYSID, srcComponent=MAV_CTRL_COMPID)
    n = min(count, 5000)
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        MAV_ID_BASE, 1, 1, MAV_BODY_NED, MAV_MASK_VEL_YAW_RATE, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
    )
    t0 = time.perf_counter()
    frames = [msg.pack(mav) for _ in range(n)]
    pack_us = (time.perf_counter() - t0) * 1e6 / n
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    t0 = time.perf_counter()
    for frame in frames:
        parser.parse_char(frame)
    parse_hz = n / (time.perf_counter() - t0)
    values = np.array(list(latency.values()))
    return Capacity(
        sent=count,
        send_hz=(count - 1) / span if span > 0 else float("nan"),
        received=len(latency),
        pack_us=pack_us,
        parse_hz=parse_hz,
        p50_us=float(np.percentile(values, 50)) if values.size else None,
        p99_us=float(np.percentile(values, 99)) if values.size >= MIN_SAMPLES[99.0] else None,
        max_us=float(values.max()) if values.size else None,
    )


def last_json_line(err_path: Path, msg: str) -> dict[str, Any] | None:
    """The last JSON line on the gateway's stderr whose ``msg`` is ``msg``."""
    with contextlib.suppress(OSError):
        for line in reversed(err_path.read_text(errors="replace").splitlines()):
            with contextlib.suppress(ValueError):
                entry = msgspec.json.decode(line)
                if isinstance(entry, dict) and entry.get("msg") == msg:
                    return entry
    return None


def gateway_stop_status(err_path: Path) -> dict[str, Any] | None:
    """The gateway's final status (its ``stopped`` JSON line on stderr)."""
    return last_json_line(err_path, "stopped")


def latest_status_line(err_path: Path) -> dict[str, Any] | None:
    """The gateway's latest periodic status (a ``status`` JSON line on stderr)."""
    return last_json_line(err_path, "status")


def wait_event(event: threading.Event, proc: subprocess.Popen[Any], what: str) -> None:
    end = time.monotonic() + 30.0
    while not event.wait(0.05):
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with code {proc.returncode}")
        if time.monotonic() > end:
            raise RuntimeError(f"{what}: nothing received within 30 s")


def run_mavlink_benchmark(
    *,
    setups: Sequence[str] = SETUPS,
    out: Callable[[str], None] = print,
    keep: Path | None = None,
    capacity_count: int = 20000,
    **schedule: Unpack[Schedule],
) -> Report:
    """As ``run_benchmark``, over MAVLink (UDP on 127.0.0.1): the gateway process with
    its MAVLink bridge (log on), ``bench.relay`` in MAVLink mode, or nothing."""
    unknown = set(setups) - set(ALL_SETUPS)
    if unknown:
        raise ValueError(f"unknown setups {sorted(unknown)}")
    tmp = _start(keep)
    report = Report([], [], None, None, {})
    procs: dict[str, subprocess.Popen[Any]] = {}
    made: dict[str, MavSetup] = {}
    ctl = MavController()
    try:
        for name in _gateways_wanted(setups, schedule):
            setup = MavSetup(name, None, with_states=True, err_path=tmp / f"{name}.err")
            port = free_udp_port()
            config = write_mavlink_config(tmp, port, setup.vehicle_port, name=name)
            setup.ctrl_dest = ("127.0.0.1", port)
            setup.proc = procs[name] = start_gateway(tmp, name, config)
            made[name] = setup
            wait_event(setup.peer, setup.proc, f"the {name}")  # its first HEARTBEAT
        if "relay" in setups:
            # The vehicle's state goes through the relay too (relayed back to the
            # controller socket), as through the gateway: same traffic on both paths.
            setup = MavSetup("relay", None, with_states=True)
            port = free_udp_port()
            setup.ctrl_dest = ("127.0.0.1", port)
            setup.proc = procs["relay"] = subprocess.Popen(
                [
                    sys.executable,
                    *("-m", "bench.relay", "--mavlink-in", f"udpin:127.0.0.1:{port}"),
                    *("--mavlink-out", f"udpout:127.0.0.1:{setup.vehicle_port}"),
                ],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=(tmp / "relay.err").open("wb"),
                text=True,
            )
            made["relay"] = setup
            wait_ready_line(setup.proc, "bench.relay")
        if "direct" in setups:
            setup = MavSetup("direct", None, with_states=False)
            setup.ctrl_dest = ("127.0.0.1", setup.vehicle_port)
            made["direct"] = setup
        for setup in made.values():
            ctl.prime(setup)  # type: ignore[arg-type]
        pids = ", ".join(f"{n} pid {p.pid}" for n, p in procs.items())
        rcvbuf = ", ".join(f"{s.name} {s.rcvbuf // 1024} KiB" for s in made.values())
        out(
            f"MAVLink 2 over UDP on 127.0.0.1 (pymavlink {PYMAVLINK_VERSION}); {pids}; "
            f"bench vehicle-socket SO_RCVBUF {rcvbuf}; files in {tmp}"
        )
        legend = (
            "Per run: one-way latency in us (receipt at the bench's vehicle socket - "
            "send at its controller socket, same monotonic clock, matched by "
            "time_boot_ms); drops = setpoints with no answer; rej = answers that "
            "brake (fallbacks); late = sends more than a period past their deadline."
        )
        report.runs = interleaved_rounds(ctl, made, setups, schedule, out, legend)  # type: ignore[arg-type]
        if "direct" in made and capacity_count > 1:
            report.capacity = capacity = direct_capacity(ctl, made["direct"], capacity_count)
            out("")
            out(
                f"Direct path flat out ({capacity.sent} setpoints back to back from this "
                f"process): sent at {capacity.send_hz:.0f} msg/s (pymavlink pack + sendto), "
                f"received {capacity.received} (p50 {fmt(capacity.p50_us, 0)} us, p99 "
                f"{fmt(capacity.p99_us, 0)} us, max {fmt(capacity.max_us, 0)} us); "
                "pymavlink in this process: pack "
                f"{capacity.pack_us:.1f} us/msg, parse {capacity.parse_hz:.0f} msg/s"
            )
        if schedule["sweep_rates"]:
            report.steps = sweep(
                ctl,
                made["gateway"],  # type: ignore[arg-type]
                schedule["sweep_rates"],
                schedule["sweep_duration"],
                out,
            )
    finally:
        for setup in made.values():
            setup.close()
        for name, proc in procs.items():
            report.exit_codes[name] = stop_process(proc)
    final = gateway_stop_status(tmp / "gateway.err") if "gateway" in procs else None
    report.gateway_final = final
    _count_gaps_and_lossless(report, tmp, procs)
    out("")
    if report.steps:
        out(f"Highest swept rate without loss: {fmt(report.max_lossless_hz, 0)} Hz")
    if final is not None:
        out(
            f"Gateway at exit: {final.get('decisions')} decisions, {final.get('accepted')} "
            f"accepted, log records {final.get('log_records')}, log dropped "
            f"{final.get('log_dropped')} (whole-run totals)"
        )
    out(
        f"Gap records in the gateway's log: {fmt(report.gap_records, 0)}; exit codes "
        f"{', '.join(f'{n} {c}' for n, c in report.exit_codes.items())}"
    )
    _finish(keep, tmp)
    return report


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="python -m bench.gateway", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--transport", default="zenoh", choices=["zenoh", "mavlink"])
    parser.add_argument("--rates", type=floats, default=[50.0, 1000.0, 5000.0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--duration", type=float, default=2.0, help="seconds a run")
    parser.add_argument(
        "--min-samples", type=int, default=200, help="a low-rate run lasts for at least this many"
    )
    parser.add_argument(
        "--setups",
        default=",".join(SETUPS),
        help=f"comma-separated, of {', '.join(ALL_SETUPS)} (diagnostics: gw-nolog: log off; "
        "gw-5ms: CPython's default GIL switch interval; gw-logthread: the log written by a "
        "thread of the gateway; gw-alt: the gateway of --alt-tree)",
    )
    parser.add_argument(
        "--alt-tree",
        type=Path,
        help="a directory with another roverguard package, for setup gw-alt (e.g. "
        "git archive REV --prefix=roverguard/ | tar -x -C DIR)",
    )
    parser.add_argument(
        "--sweep",
        type=floats,
        default=[1000.0, 2000.0, 3000.0, 5000.0, 7000.0],
        help="gateway-only rate steps, Hz ('' for none)",
    )
    parser.add_argument("--sweep-duration", type=float, default=3.0)
    parser.add_argument("--keep", type=Path, help="keep config, logs and process output here")
    parser.add_argument("--json", type=Path, help="write every run as JSON here")
    args = parser.parse_args(argv)
    setups = [s for s in args.setups.split(",") if s]
    unknown = set(setups) - set(ALL_SETUPS)
    if unknown:
        parser.error(f"unknown setups for --transport {args.transport}: {sorted(unknown)}")
    if "gw-alt" in setups:
        if args.alt_tree is None or not (args.alt_tree / "roverguard" / "gateway").is_dir():
            parser.error("setup gw-alt needs --alt-tree DIR holding DIR/roverguard/gateway/")
        global ALT_TREE
        ALT_TREE = args.alt_tree.resolve()
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
    bench = run_mavlink_benchmark if args.transport == "mavlink" else run_benchmark
    report = bench(
        rates=args.rates,
        rounds=args.rounds,
        duration=args.duration,
        min_samples=args.min_samples,
        sweep_rates=args.sweep,
        sweep_duration=args.sweep_duration,
        setups=setups,
        keep=args.keep,
    )
    if args.json:
        args.json.write_text(
            msgspec.json.encode(
                {
                    "runs": [asdict(r) for r in report.runs],
                    "sweep": [asdict(s) for s in report.steps],
                    "max_lossless_hz": report.max_lossless_hz,
                    "gap_records": report.gap_records,
                    "transport": args.transport,
                    "direct_capacity": None if report.capacity is None else asdict(report.capacity),
                    "gateway_final": report.gateway_final,
                }
            ).decode()
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
