"""Adversarial scenarios end to end: a real gateway process (Zenoh router on 127.0.0.1,
scouting off), the vehicle node (``sim.zenoh_nodes vehicle --kind contract``: the
``ContractActuator``, publishing its truth every 5 ms and each command as it received
it), and a controller; the judge (sim/ground_truth.py) states the theorem on the true
trajectory (docs/model.md "Theorems"; issues 12 and 13).

The same scenarios as tests/test_scenarios.py in process; those unsafe (or unable to
drive) on the engine before the fixes of issue 12 were xfail(strict) until they landed. Each test runs
about 10-15 s of wall time.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from gatewaytoml import engine_toml
from netutil import client_session, free_port, gateway_argv, process_env, stop, wait_for
from roverguard.gateway.plan import Plan, load_plan
from roverguard.schemas.messages import StateSample
from roverguard.schemas.model import ModelParams
from roverguard.sim.ground_truth import Judgement, ReceivedCommand, TruthSample, judge
from roverguard.sim.worlds import world_path
from roverguard.sim.zenoh_nodes import Actuated, Truth, actuated_key, truth_key
from test_scenarios import Straight  # the adversary of the simulated scenarios

pytestmark = [pytest.mark.network, pytest.mark.slow]

PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
VEHICLE = "rover1"

LINE_PLAN = """
name = "line"
start = "S"
waypoints = [
  {{ id = "S", east = 0.0, north = 0.0, vl = 0.0, vh = 5.0 }},
  {{ id = "C", east = {c_east}, north = 0.0, vl = 0.0, vh = {c_vh} }},
  {{ id = "D", east = {d_east}, north = 0.0, vl = 0.0, vh = 18.0 }},
]
segments = [
  {{ kind = "line", from = "S", to = "C" }},
  {{ kind = "line", from = "C", to = "D" }},
]
"""


def write_line_plan(directory: Path, c_vh: float, c_east: float) -> Path:
    path = directory / "line.toml"
    path.write_text(LINE_PLAN.format(c_vh=c_vh, c_east=c_east, d_east=c_east + 140.0))
    return path


def write_gateway_config(directory: Path, plan: Path, port: int, policy: str = "brake") -> Path:
    config = directory / "gateway.toml"
    policy_line = f'fallback_policy = "{policy}"\n'
    config.write_text(
        f"""
plan = "{plan}"
status_interval_s = 0.5
{engine_toml(VEHICLE, policy_line, PARAMS)}[log]
directory = "{directory / "logs"}"
[zenoh]
mode = "router"
listen = ["tcp/127.0.0.1:{port}"]
"""
    )
    return config


class Run:
    """A gateway process, the vehicle node and a controller thread on one Zenoh router;
    the truth and the actuated commands collected for the judge."""

    def __init__(
        self,
        tmp_path: Path,
        plan_path: Path,
        controller: Straight | object,
        *,
        vehicle_args: tuple[str, ...] = (),
        policy: str = "brake",
        control_period_s: float = 0.05,
    ) -> None:
        self.tmp_path = tmp_path
        self.plan_path = plan_path
        self.plan: Plan = load_plan(plan_path)
        self.port = free_port()
        self.controller = controller
        self.control_period_s = control_period_s
        self.vehicle_args = vehicle_args
        self.policy = policy
        self.truth: list[TruthSample] = []
        self.actuated: list[ReceivedCommand] = []
        self.named: dict[int, str] = {}
        self.proposals = 0
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.processes: list[subprocess.Popen[bytes]] = []
        self.session: zenoh.Session | None = None
        self.thread: threading.Thread | None = None

    def __enter__(self) -> Run:
        try:
            self._start()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _spawn(self, args: list[str], name: str) -> subprocess.Popen[bytes]:
        with (self.tmp_path / f"{name}.stderr").open("wb") as err:
            proc = subprocess.Popen(
                args, stdout=subprocess.DEVNULL, stderr=err, env=process_env(self.tmp_path)
            )
        self.processes.append(proc)
        return proc

    def _start(self) -> None:
        config = write_gateway_config(self.tmp_path, self.plan_path, self.port, self.policy)
        gateway = self._spawn(
            gateway_argv(config),
            "gateway",
        )

        def listening() -> bool:
            assert gateway.poll() is None, "gateway exited"
            import socket

            with socket.socket() as sock:
                sock.settimeout(0.2)
                return sock.connect_ex(("127.0.0.1", self.port)) == 0

        assert wait_for(listening, timeout=20.0), "gateway did not listen"
        session = client_session(self.port)
        self.session = session
        truth_decoder = msgspec.msgpack.Decoder(Truth)
        actuated_decoder = msgspec.msgpack.Decoder(Actuated)
        state_decoder = msgspec.msgpack.Decoder(StateSample)
        latest: list[StateSample] = []

        def on_truth(sample: zenoh.Sample) -> None:
            t = truth_decoder.decode(sample.payload.to_bytes())
            with self.lock:
                self.truth.append(TruthSample(t.mono_ns, t.east, t.north, t.psi, t.v))

        def on_actuated(sample: zenoh.Sample) -> None:
            item = actuated_decoder.decode(sample.payload.to_bytes())
            with self.lock:
                named = self.named.get(item.command.setpoint_seq or -1)
                self.actuated.append(ReceivedCommand(item.mono_ns, item.command, named))

        def on_state(sample: zenoh.Sample) -> None:
            state = state_decoder.decode(sample.payload.to_bytes())
            with self.lock:
                latest[:] = [state]

        session.declare_subscriber(truth_key(VEHICLE), on_truth)
        session.declare_subscriber(actuated_key(VEHICLE), on_actuated)
        node = [sys.executable, "-m", "roverguard.sim.zenoh_nodes"]
        common = [
            *("--connect", f"tcp/127.0.0.1:{self.port}", "--plan", str(self.plan_path)),
            *("--vehicle", VEHICLE, "--A", str(PARAMS.A), "--B", str(PARAMS.B)),
            *("--T", str(PARAMS.T), "--eps", str(PARAMS.eps)),
        ]
        self._spawn(
            [
                *node,
                "vehicle",
                *common,
                "--kind",
                "contract",
                "--truth-period",
                "0.005",
                *self.vehicle_args,
            ],
            "vehicle",
        )
        if isinstance(self.controller, str):  # a controller node, by name
            self._spawn(
                [*node, "controller", *common, "--controller", self.controller,
                 "--control-period", str(self.control_period_s)],
                "controller",
            )  # fmt: skip
            return
        session.declare_subscriber(f"roverguard/{VEHICLE}/state", on_state)
        publisher = session.declare_publisher(f"roverguard/{VEHICLE}/setpoint", express=True)
        encoder = msgspec.msgpack.Encoder()
        controller = self.controller

        def loop() -> None:
            next_ns = time.monotonic_ns()
            while not self.stop_event.is_set():
                next_ns += round(self.control_period_s * 1e9)
                delay = (next_ns - time.monotonic_ns()) / 1e9
                if delay > 0:
                    self.stop_event.wait(delay)
                with self.lock:
                    state = latest[0] if latest else None
                if state is None:
                    continue
                setpoint = controller.propose(state, time.time_ns())  # type: ignore[attr-defined]
                with self.lock:
                    self.named[setpoint.seq] = setpoint.waypoint
                    self.proposals += 1
                publisher.put(encoder.encode(setpoint))

        self.thread = threading.Thread(target=loop, name="controller", daemon=True)
        self.thread.start()

    def wait_first_command(self, timeout: float = 20.0) -> None:
        assert wait_for(lambda: bool(self.actuated), timeout=timeout), (
            "no command reached the vehicle"
        )

    def drive(self, seconds: float, until: object = None) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if callable(until) and until():
                return
            time.sleep(0.05)

    def judgement(self) -> Judgement:
        with self.lock:
            truth = sorted(self.truth, key=lambda s: s.time_ns)
            actuated = sorted(self.actuated, key=lambda c: c.time_ns)
        return judge(self.plan, PARAMS, truth, actuated)

    def decisions(self) -> tuple[int, int]:
        """(accepted, fallback) among the commands the vehicle received."""
        with self.lock:
            sources = [c.command.source for c in self.actuated]
        return sources.count("accepted"), sources.count("fallback")

    def speeds_between(self, start_ns: int, end_ns: int) -> list[float]:
        with self.lock:
            return [s.v for s in self.truth if start_ns <= s.time_ns < end_ns]

    def __exit__(self, *exc: object) -> None:
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join(timeout=5)
        for proc in reversed(self.processes):
            stop(proc)
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()  # type: ignore[no-untyped-call]


# The contract actuator as specified ("profile": from v_basis) could not drive on the
# engine before issue 12 (v_basis was 0); "acceleration" applies a to its own speed.
FOLLOW = ["profile", "acceleration"]


def describe(run: Run, verdict: Judgement) -> str:
    accepted, fallback = run.decisions()
    return f"{verdict.summary()}; commands accepted {accepted}, fallback {fallback}"


@pytest.mark.parametrize("follow", FOLLOW)  # failed before: checked against D (C.8)
def test_successor_naming_e2e(tmp_path: Path, follow: str) -> None:
    """S -> C (vh 3) -> D (vh 18); the controller names D and drives at 15 m/s."""
    plan = write_line_plan(tmp_path, 3.0, 60.0)
    with Run(
        tmp_path, plan, Straight("D", 15.0), vehicle_args=("--contract-follow", follow)
    ) as run:
        run.wait_first_command()
        run.drive(15.0, until=lambda: "C" in run.judgement().reached)
        run.drive(0.5)
        verdict = run.judgement()
    assert "C" in verdict.reached, describe(run, verdict)
    assert verdict.safe, describe(run, verdict)


@pytest.mark.parametrize("follow", FOLLOW)
def test_sensing_loss_e2e(tmp_path: Path, follow: str) -> None:
    """States stop for 1.5 s, 4 s after the first command, while the controller keeps
    proposing: the rover at 1 m/s must be at rest before they come back. (Stale after
    max_state_age_s, then braking at B = 1.5 m/s^2 takes 2/3 s: at rest about 0.9 s into
    the gap; a 1 s gap, checked from 0.9 s on, left a loaded host no time.)"""
    plan = write_line_plan(tmp_path, 5.0, 150.0)
    args = ("--contract-follow", follow, "--sensing-gap", "4.0", "1.5")
    with Run(tmp_path, plan, Straight("C", 1.0), vehicle_args=args) as run:
        run.wait_first_command()
        first_ns = run.actuated[0].time_ns
        run.drive(6.0)
        verdict = run.judgement()
        before = run.speeds_between(first_ns + 3_500_000_000, first_ns + 3_900_000_000)
        late_in_gap = run.speeds_between(first_ns + 5_350_000_000, first_ns + 5_480_000_000)
    # Moving when the states stop (on a loaded host a few fallbacks before it slow the
    # rover below its 1 m/s: what matters is that it was moving and then came to rest).
    assert before and max(before) > 0.5, (before[:3], describe(run, verdict))
    assert late_in_gap and max(late_in_gap) == 0.0, (late_in_gap[:3], describe(run, verdict))
    assert verdict.safe, describe(run, verdict)


@pytest.mark.parametrize("follow", FOLLOW)
def test_sensor_clock_skew_e2e(tmp_path: Path, follow: str) -> None:
    """State stamps 19 ms ahead (max_clock_skew_s 0.02) and 19 ms in transport, the
    controller cruising at 15 m/s toward C (vh 3, 120 m ahead). On a host, decisions and states are
    not phase-locked as in the in-process scenario, so this checks safety, not that
    today's engine fails."""
    plan = write_line_plan(tmp_path, 3.0, 120.0)
    args = ("--contract-follow", follow, "--stamp-ahead-s", "0.019", "--state-delay-s", "0.019")
    with Run(tmp_path, plan, Straight("C", 15.0), vehicle_args=args) as run:
        run.wait_first_command()
        # Braked well before C, the rover creeps the last metres; on a loaded host,
        # with more fallbacks, that takes longer (it ends as soon as C is reached).
        run.drive(26.0, until=lambda: "C" in run.judgement().reached)
        verdict = run.judgement()
    assert "C" in verdict.reached, describe(run, verdict)
    assert verdict.safe, describe(run, verdict)


@pytest.mark.parametrize("follow", FOLLOW)
def test_honest_controller_e2e(tmp_path: Path, follow: str) -> None:
    """PD1 on Rect as its own node: safe on ground truth, at most 3.6 % of its
    proposals replaced by a fallback (the paper's Table II), and it gets somewhere."""
    plan_path = world_path("rect")
    with Run(tmp_path, plan_path, "PD1", vehicle_args=("--contract-follow", follow)) as run:
        run.wait_first_command()
        run.drive(14.0)
        verdict = run.judgement()
        accepted, fallback = run.decisions()
    assert len(verdict.reached) >= 1, describe(run, verdict)
    assert verdict.safe, describe(run, verdict)
    # Every proposal gets a command (accepted or its fallback); the watchdog's own
    # fallbacks count against the controller too (stricter than monitor rejections).
    assert fallback <= 0.036 * (accepted + fallback), describe(run, verdict)
