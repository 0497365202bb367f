"""Adversarial scenarios end to end over MAVLink, real processes on 127.0.0.1 UDP (issue
12, "Done when": the adversarial suite over MAVLink): the processes of the MAVLink demo
(sim/demo.py ``mavlink_processes``) -- a gateway process with a ``[mavlink]`` section,
the ArduPilot Rover emulator (sim/mavlink_vehicle.py: speed target ramped at
ATC_ACCEL_MAX / ATC_DECEL_MAX = A / B, yaw rate, the last target held GUID_TIMEOUT = 3 s)
and the MAVLink controller (sim/mavlink_controller.py) -- at the paper's time scale.
Ground truth is the emulator's true state (a datagram per control loop), judged after
the run by sim/ground_truth.py's ``judge`` (docs/model.md "Theorems": no goal ball entered
with v outside [vl, vh], no annulus exit under an accepted command) against the
commands of the gateway's decision log.

The scenarios of tests/test_e2e_adversarial.py that MAVLink can express: over MAVLink
a controller cannot name a waypoint (the bridge names the plan's current one), so
successor naming becomes "a controller driving at 15 m/s toward C (vh 3) is braked
before C's ball"; sensing loss (the emulator's telemetry stops for 1 s: it must come to
rest, not hold its last speed target for 3 s); the gateway killed (kill -9: the
emulator holds its last target at most GUID_TIMEOUT, then stops); an honest controller.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from netutil import process_env, stop, wait_for
from roverguard.audit.run import audit
from roverguard.decisionlog.chain import DecisionLogError
from roverguard.decisionlog.recover import recover
from roverguard.gateway.plan import Plan, load_plan
from roverguard.schemas.model import ModelParams
from roverguard.sim.demo import (
    LogStats,
    MavlinkSetup,
    MavlinkWorld,
    log_stats,
    mavlink_processes,
    wp_speed_for,
)
from roverguard.sim.ground_truth import Judgement, TruthSample, judge
from roverguard.sim.mavlink_vehicle import EmulatorTruth
from roverguard.sim.worlds import world_path
from test_e2e_adversarial import write_line_plan

pytestmark = [pytest.mark.network, pytest.mark.slow]

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)  # the demo's at time scale 1
VEHICLE = "rover1"
GUID_TIMEOUT_S = 3.0  # ArduPilot's; the demo's emulator at time scale 1
LOOP_S = 0.02  # SCHED_LOOP_RATE 50 Hz at time scale 1


class MavRun:
    """The three processes of one MAVLink world and the emulator's truth."""

    def __init__(
        self,
        tmp_path: Path,
        plan_path: Path,
        controller: list[str],
        emulator: tuple[str, ...] = (),
    ) -> None:
        self.tmp_path = tmp_path
        self.plan: Plan = load_plan(plan_path)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.setup = MavlinkSetup(
            plan_file=plan_path,
            log_dir=tmp_path / "logs",
            vehicle=VEHICLE,
            time_scale=1.0,
            wp_speed=wp_speed_for(self.plan),
            truth_port=self.sock.getsockname()[1],
            controller=controller,
            emulator=list(emulator),
        )
        # The demo's own truth collector (no progress tracker): every sample until
        # collect_until_ns, once set, is kept.
        self.collector = MavlinkWorld(
            world=plan_path.stem,
            vehicle=VEHICLE,
            plan=self.plan,
            params=PARAMS,
            out=tmp_path,
            truth_socket=self.sock,
        )
        self.stop_event = threading.Event()
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self.thread = threading.Thread(
            target=self.collector.receive, args=(self.stop_event,), name="truth", daemon=True
        )

    def __enter__(self) -> MavRun:
        try:
            self.thread.start()
            env = process_env(self.tmp_path)
            for role, args in mavlink_processes(self.setup, self.tmp_path / "gateway.toml"):
                with (self.tmp_path / f"{role}.stderr").open("wb") as err:
                    self.processes[role] = subprocess.Popen(
                        args, stdout=subprocess.DEVNULL, stderr=err, env=env
                    )
        except BaseException:
            self.__exit__()
            raise
        return self

    # -- queries on the truth -----------------------------------------------------------
    def samples(self) -> list[EmulatorTruth]:
        with self.collector.lock:
            return sorted(self.collector.truth, key=lambda t: t.mono_ns)

    def first_target_ns(self) -> int | None:
        """When the emulator's first guided target arrived (its telemetry gap counts
        from there)."""
        targets = [t.last_target_ns for t in self.samples() if t.last_target_ns > 0]
        return min(targets) if targets else None

    def wait_first_target(self, timeout: float = 20.0) -> int:
        def started() -> bool:
            for role, proc in self.processes.items():
                assert proc.poll() is None, f"{role} exited: {self.stderr(role)}"
            return self.first_target_ns() is not None

        assert wait_for(started, timeout=timeout, interval=0.05), "no target reached the vehicle"
        first = self.first_target_ns()
        assert first is not None
        return first

    def entered(self, waypoint: str) -> bool:
        wp = self.plan.waypoint(waypoint)
        eps = PARAMS.eps
        return any(
            (t.east - wp.east) ** 2 + (t.north - wp.north) ** 2 <= eps * eps for t in self.samples()
        )

    def speeds_between(self, start_ns: int, end_ns: int) -> list[float]:
        return [t.v for t in self.samples() if start_ns <= t.mono_ns < end_ns]

    def drive(self, seconds: float, until: Callable[[], bool] | None = None) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if until is not None and until():
                return
            time.sleep(0.05)

    def stderr(self, role: str) -> str:
        path = self.tmp_path / f"{role}.stderr"
        return path.read_text(errors="replace")[-2000:] if path.exists() else ""

    # -- the end --------------------------------------------------------------------------
    def kill_gateway(self) -> int:
        """kill -9 the gateway; the monotonic time just before."""
        killed_ns = time.monotonic_ns()
        stop(self.processes["gateway"], signal.SIGKILL)
        return killed_ns

    def finish(self) -> None:
        """Stop the controller, then the gateway (it brakes and closes its log) while
        the vehicle still listens, then the vehicle; the truth is judged until the
        gateway is told to stop."""
        if "controller" in self.processes:
            stop(self.processes["controller"])
        with self.collector.lock:
            if self.collector.collect_until_ns is None:
                self.collector.collect_until_ns = time.monotonic_ns()
        for role in ("gateway", "vehicle"):
            if role in self.processes:
                stop(self.processes[role])

    def __exit__(self, *exc: object) -> None:
        self.finish()
        self.stop_event.set()
        if self.thread.is_alive():
            self.thread.join(timeout=5)
        self.sock.close()

    def log(self) -> tuple[LogStats, list[Path]]:
        """The gateway's decision log counted; a torn one (kill -9) recovered first."""
        paths = sorted((self.tmp_path / "logs").glob("*.mcap"))
        assert paths, "no decision log"
        try:
            return log_stats(paths), paths
        except DecisionLogError:
            recovered = []
            for path in paths:
                target = path.with_suffix(".recovered.mcap")
                recover(path, target)
                recovered.append(target)
            return log_stats(recovered), recovered

    def judgement(self) -> tuple[Judgement, LogStats]:
        stats, _ = self.log()
        truth = [
            TruthSample(t.mono_ns, t.east, t.north, t.psi, t.v, t.yaw_rate) for t in self.samples()
        ]
        return judge(self.plan, PARAMS, truth, stats.commands), stats


def describe(verdict: Judgement, stats: LogStats) -> str:
    return (
        f"{verdict.summary()}; setpoints {stats.setpoints}, monitor rejections "
        f"{stats.monitor_rejects}, fallbacks {stats.fallbacks}, reasons {dict(stats.reasons)}"
    )


def test_braked_before_the_current_waypoint_mavlink(tmp_path: Path) -> None:
    """S -> C (vh 3, 110 m) -> D (vh 18): the controller drives at 15 m/s toward C.
    Over MAVLink it cannot name D (the bridge names the plan's current waypoint), so
    this is the successor-naming scenario's guarantee: C's limit is enforced -- the
    rover, having reached 15 m/s, is braked by the gateway and enters C's ball at
    v <= 3 (docs/model.md "Theorems"; issue 12, C.8)."""
    plan = write_line_plan(tmp_path, 3.0, 110.0)
    with MavRun(tmp_path, plan, ["--cruise", "15"]) as run:
        run.wait_first_target()
        run.drive(20.0, until=lambda: run.entered("C"))
        run.drive(0.3)
    verdict, stats = run.judgement()
    assert "C" in verdict.reached, describe(verdict, stats)
    entry = next(e for e in verdict.entries if e.waypoint == "C")
    assert entry.v <= 3.0 and entry.verdict == "ok", (entry, describe(verdict, stats))
    assert verdict.safe, describe(verdict, stats)
    # It really drove fast toward C, and it was the gateway that braked it (the
    # controller asked for full throttle below 15 m/s throughout).
    assert verdict.max_speed > 13.0, describe(verdict, stats)
    assert stats.monitor_rejects > 0, describe(verdict, stats)


def test_sensing_loss_mavlink(tmp_path: Path) -> None:
    """The emulator's telemetry (ATTITUDE, LOCAL_POSITION_NED) stops for 1 s, 4 s after
    its first guided target, while the controller keeps proposing on its last sample:
    the rover at 1 m/s must be at rest before the telemetry comes back -- not hold its
    last speed target for GUID_TIMEOUT (3 s), as ArduPilot would if the gateway only
    forwarded (issue 12, A.1 / A.4)."""
    plan = write_line_plan(tmp_path, 5.0, 150.0)
    gap = ("--telemetry-gap", "4.0", "1.0")
    with MavRun(tmp_path, plan, ["--cruise", "1.0"], emulator=gap) as run:
        first = run.wait_first_target()
        run.drive(8.0, until=lambda: any(t.mono_ns > first + 6e9 for t in run.samples()))
        before = run.speeds_between(first + 3_500_000_000, first + 3_900_000_000)
        late_in_gap = run.speeds_between(first + 4_900_000_000, first + 4_980_000_000)
        dropped = max((t.telemetry_dropped for t in run.samples()), default=0)
    verdict, stats = run.judgement()
    assert dropped > 0, "the telemetry gap did not happen"
    assert before and min(before) > 0.9, (before[:3], describe(verdict, stats))
    assert late_in_gap and max(late_in_gap) == 0.0, (late_in_gap[:3], describe(verdict, stats))
    assert verdict.safe, describe(verdict, stats)


def _hold_after_kill(tmp_path: Path) -> tuple[float, float, float, float, list[EmulatorTruth]]:
    """Drive at 3 m/s, kill -9 the gateway; (hold s, loop s, held speed, kill-to-last-
    target s, truth after the last target) as the emulator's truth shows them."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    plan = write_line_plan(tmp_path, 10.0, 200.0)
    with MavRun(tmp_path, plan, ["--cruise", "3.0"]) as run:
        run.wait_first_target()
        run.drive(8.0, until=lambda: any(t.v >= 2.9 for t in run.samples()))
        run.drive(1.0)
        assert max(t.v for t in run.samples()) >= 2.9, "never reached cruise speed"
        killed_ns = run.kill_gateway()
        run.drive(
            GUID_TIMEOUT_S + 4.0,
            until=lambda: any(t.mono_ns > killed_ns and t.v == 0.0 for t in run.samples()),
        )
        truth = run.samples()
    last_target = max(t.last_target_ns for t in truth)
    after = [t for t in truth if t.mono_ns > last_target]
    stopped = next(i for i, t in enumerate(after) if not t.guided)
    assert stopped > 0, "stopped at the first loop after the last target"
    t_stop, t_prev = after[stopped].mono_ns, after[stopped - 1].mono_ns
    held = [t.target_speed for t in after[:stopped]]
    assert max(held) - min(held) < 1e-9, "the held target changed after the gateway died"
    return (
        (t_stop - last_target) / 1e9,
        (t_stop - t_prev) / 1e9,
        held[0],
        (last_target - killed_ns) / 1e9,
        after,
    )


def test_gateway_killed_mavlink(tmp_path: Path) -> None:
    """kill -9 the gateway at 3 m/s: nobody re-sends or stops the target, so the emulator
    (as ArduPilot Rover GUIDED) holds its last one GUID_TIMEOUT (3 s), then stops
    (stop_vehicle: decelerate to 0) -- within GUID_TIMEOUT + one control loop of the
    last target's arrival. The residual risk the README names when the gateway dies
    (issue 12, A.4). A stalled host (a loop far longer than 1/SCHED_LOOP_RATE) is
    retried once, never passed."""
    for attempt in range(2):
        hold, loop, speed, kill_to_last, after = _hold_after_kill(tmp_path / f"try{attempt}")
        if loop <= 3 * LOOP_S:
            break
    else:
        pytest.fail(f"the emulator's loop stalled twice ({loop:.3f} s): no measurement")
    assert kill_to_last <= 0.0, "a target arrived after the gateway was killed"
    assert speed > 2.5, f"the held target {speed} is not the cruise speed"
    # It held (the loop before the stop was within the timeout) and then stopped at the
    # first loop after it: within GUID_TIMEOUT + one loop.
    assert GUID_TIMEOUT_S < hold <= GUID_TIMEOUT_S + loop, (hold, loop)
    # Then it comes to rest (ATC_DECEL_MAX = B) instead of driving on.
    assert after[-1].v == 0.0, [t.v for t in after[-5:]]


def test_honest_controller_mavlink(tmp_path: Path) -> None:
    """PD1 on Rect over MAVLink: safe on ground truth, at most 3.6 % of its setpoints
    rejected by the controller monitor (the paper's Table II), it gets somewhere, and
    the log audits clean."""
    with MavRun(tmp_path, world_path("rect"), ["--controller", "PD1"]) as run:
        run.wait_first_target()
        run.drive(14.0)
    verdict, stats = run.judgement()
    assert len(verdict.reached) >= 1, describe(verdict, stats)
    assert verdict.safe, describe(verdict, stats)
    assert stats.setpoints > 200, describe(verdict, stats)
    assert stats.monitor_rejects <= 0.036 * stats.setpoints, describe(verdict, stats)
    _, paths = run.log()
    report = audit(paths)
    assert report.exit_code == 0, report
