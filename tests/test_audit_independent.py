"""The audit is independent of what it audits: it catches an engine made to misbehave.

Each test alters the engine (monkeypatch: its monitor, its plan progress, its box, a
command field), drives it with the real gateway and decision log (tests/test_audit.py
``simulate``), and checks that the audit, which shares no code with the engine, the
runtime or model.py, flags the run; the same scenario with the engine unaltered audits
clean, so each test can fail for the right reason only.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import pytest
from mcaputil import rewrite_mcap
from roverguard.gateway import engine as engine_module
from roverguard.gateway.engine import Engine
from roverguard.monitor import checks as monitor_module
from roverguard.monitor.expr import And, Cmp, Formula, Or
from roverguard.monitor.model import CTRL_MONITOR
from roverguard.schemas.audit import RunReport
from roverguard.schemas.messages import Command
from test_audit import copy_mcap, run_audit, simulate


def _kinds(run: RunReport) -> dict[str, int]:
    return dict(run.findings_total)


def _messages(run: RunReport, kind: str) -> list[str]:
    return [f.message for f in run.findings if f.kind == kind]


def test_the_audit_imports_nothing_of_the_engine_runtime_or_model(tmp_path: Path) -> None:
    """A whole audit run in a fresh interpreter loads none of the audited modules."""
    (log,) = simulate(tmp_path / "log", steps=40)
    code = (
        "import sys\n"
        "from roverguard.audit.run import audit\n"
        f"report = audit([{str(log)!r}])\n"
        "audited = ('engine', 'runtime', 'model', 'monitor', 'evaluate', 'admissible', 'arith', 'checks',"
        " 'expr')\n"
        "loaded = sorted(m for m in sys.modules if m.rsplit('.', 1)[-1] in audited"
        " and m.startswith(('roverguard.monitor.', 'roverguard.gateway.')))\n"
        "print(report.exit_code, loaded)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    assert out.stdout.split(" ", 1) == ["0", "[]\n"], out.stdout + out.stderr


# ------------------------------------------------------------------ an unsound monitor


def _flip(formula: Formula, name: str) -> Formula:
    """The formula with comparison ``name`` turned around (lhs <= rhs -> rhs <= lhs)."""
    if isinstance(formula, Cmp):
        if formula.name == name:
            return Cmp(formula.name, formula.op, formula.rhs, formula.lhs)
        return formula
    parts = tuple(_flip(part, name) for part in formula.parts)
    return And(parts) if isinstance(formula, And) else Or(parts)


def _engine_with_flipped(monkeypatch: pytest.MonkeyPatch, comparison: str) -> None:
    """The engine's controller monitor with one Go.upper comparison flipped."""
    clauses = tuple(
        dataclasses.replace(clause, formula=_flip(clause.formula, comparison))
        if clause.name == "Go.upper"
        else clause
        for clause in CTRL_MONITOR.clauses
    )
    altered = monitor_module._compile(dataclasses.replace(CTRL_MONITOR, clauses=clauses))

    def ctrl_box_check(params: object, boxes: object) -> monitor_module.BoxCheck:
        bounds = monitor_module.box_bounds(altered, params, boxes)  # type: ignore[arg-type]
        return monitor_module.BoxCheck(
            monitor_module._evaluate_bounds(altered, bounds, False), altered, bounds
        )

    def ctrl_point_box_check(params: Any, x: Any, y: Any, v: Any, *points: float) -> Any:
        k, a, vl, vh = points
        boxes = {"x": x, "y": y, "v": v, "k": (k, k), "a": (a, a), "vl": (vl, vl), "vh": (vh, vh)}
        return ctrl_box_check(params, boxes)

    monkeypatch.setattr(engine_module, "ctrl_box_check", ctrl_box_check)
    monkeypatch.setattr(engine_module, "ctrl_point_box_check", ctrl_point_box_check)


def test_an_engine_whose_go_upper_is_flipped_is_caught(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A controller that always asks for full throttle (a = A) toward Rect's first
    waypoint (vh 18 m/s): with one Go.upper comparison flipped, the engine accepts
    decisions the real formula rejects; the chain is intact and every record is
    consistent with itself, and the audit finds them (its monitor is KeYmaera X's)."""
    honest = run_audit(simulate(tmp_path / "honest", steps=500, accel=3.5)).runs[0]
    assert honest.ok, honest.findings
    assert honest.stats.ctrl_failures > 0  # the honest engine did reject some

    # f (...) + eps <= d flipped: the stopping distance is "enough" when it is not
    _engine_with_flipped(monkeypatch, "Go.upper.dist")
    run = run_audit(simulate(tmp_path / "flipped", steps=500, accel=3.5)).runs[0]
    assert run.chain.status == "intact"
    assert run.reverify.unsound_accepts > 0, run.findings_total
    assert "Go.upper" in _messages(run, "unsound-accept")[0]
    assert not run.ok


# ------------------------------------------------------------------ plan progress


def test_an_engine_that_reaches_a_far_waypoint_is_caught(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``_advance`` altered to "reach" the current waypoint while the rover is 80 m and
    more away from it: the engine then monitors the next one, records consistent boxes
    for it, and the audit (replaying progress from the logged states) flags the
    departure and every decision toward a waypoint that was not current."""
    original = Engine._advance

    def far_reach(self: Engine, sample: object, previous: object, now: object) -> str | None:
        if self.counters.states == 20 and self.counters.waypoints_reached == 0:
            successors = self.plan.successors(self._current)
            self._current = successors[0]
            self.counters.waypoints_reached += 1
            return self._current
        return original(self, sample, previous, now)  # type: ignore[arg-type]

    monkeypatch.setattr(Engine, "_advance", far_reach)
    run = run_audit(simulate(tmp_path / "far", steps=60)).runs[0]
    assert run.chain.status == "intact"
    assert run.progress_departures >= 1
    (departure, *_) = [m for m in _messages(run, "progress") if m.startswith("state")]
    assert "not certainly within eps" in departure
    heading = [m for m in _messages(run, "progress") if m.startswith("decision")]
    assert len(heading) >= 10 and "replayed from the logged states" in heading[0]
    assert not run.ok


# ------------------------------------------------------------------ the box


def test_an_engine_that_leaves_the_skew_bound_out_of_the_age_is_caught(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The age rule before the engine contract (issue 12, B.6 and B.7): a state aged by
    its receipt and its stamp only, without the skew bound, the stamp error and the
    actuation bound, gives a box too narrow. The audit rebuilds the box from the logged
    inputs by the contract's rule and flags every narrower one (an engine that
    under-widened), not only a verdict to re-check on the logged box."""

    def old_rule(self: Engine, sensed: object, waypoint_id: str, now: object) -> object:
        sample = sensed.sample  # type: ignore[attr-defined]
        age_ns = max(
            0,
            now.mono_ns - sensed.received.mono_ns,  # type: ignore[attr-defined]
            now.wall_ns - sample.stamp_ns,  # type: ignore[attr-defined]
        )
        kappa = engine_module.curvature_bound(
            self._k_history,
            now.mono_ns - age_ns,
            self.params.eps,  # type: ignore[attr-defined]
        )
        relative = self._relative(sample, waypoint_id)
        return engine_module.aged_box(relative, self.params, age_ns / 1e9, kappa)

    options = {"max_clock_skew_s": 0.02, "actuation_bound_s": 0.005}
    monkeypatch.setattr(Engine, "_decision_relative", old_rule)
    monkeypatch.setattr(Engine, "_aged_relative", old_rule)
    run = run_audit(simulate(tmp_path / "skew", steps=60, config_options=options)).runs[0]
    assert run.reverify.narrow_boxes > 50
    assert all("under-widened" in m for m in _messages(run, "input-mismatch"))
    assert not run.ok


# ------------------------------------------------------------------ every command field


def _tampered(
    monkeypatch: pytest.MonkeyPatch, field: str, change: Callable[[Command], object]
) -> None:
    """Every 7th command the engine makes has ``field`` changed (before it is sent and
    logged: the log is consistent, the command is not the model's)."""
    original = Engine._command
    made = [0]

    def command(self: Engine, *args: object, **kwargs: object) -> Command:
        sent = original(self, *args, **kwargs)  # type: ignore[arg-type]
        made[0] += 1
        if made[0] % 7 == 3:
            return msgspec.structs.replace(sent, **{field: change(sent)})
        return sent

    monkeypatch.setattr(Engine, "_command", command)


FIELD_CHANGES: dict[str, Callable[[Command], object]] = {
    "k": lambda c: c.k + 0.01,
    "a": lambda c: c.a + 0.2 if c.a < 3.0 else c.a - 0.2,
    "v_target": lambda c: c.v_target + 0.5,
    "valid_until_ns": lambda c: c.decided_ns + 30 * (c.valid_until_ns - c.decided_ns),
    "valid_until_wall_ns": lambda c: c.valid_until_wall_ns + 10**9,
    "decided_ns": lambda c: c.decided_ns - 10**6,
    "waypoint": lambda c: "sw_out" if c.waypoint != "sw_out" else "s_mid",
}


@pytest.mark.parametrize("field", sorted(FIELD_CHANGES))
def test_each_command_field_an_actuator_reads_is_audited(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, field: str
) -> None:
    _tampered(monkeypatch, field, FIELD_CHANGES[field])
    run = run_audit(simulate(tmp_path / field, steps=80)).runs[0]
    assert run.chain.status == "intact"
    assert run.commands.by_field.get(field, 0) >= 5, (run.commands, run.findings_total)
    assert not run.ok


def test_v_basis_is_audited_once_the_engine_fills_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The execution contract's v_basis: an accepted command's profile starts at a speed
    of the box the monitor accepted; a fallback's at the highest speed the rover may
    have. An engine that fills it correctly audits clean; one that is off by 0.5 m/s in
    every 7th command is caught."""
    original = Engine._command

    def with_basis(
        self: Engine, now: object, source: str, reason: str, *rest: object, **kwargs: object
    ) -> Command:
        sent = original(self, now, source, reason, *rest, **kwargs)  # type: ignore[arg-type]
        if sent.v_basis > 0.0:
            return sent  # the engine fills it itself
        sensed = self._sensed
        if sensed is None:
            return sent
        relative = self._decision_relative(sensed, self._current, now)  # type: ignore[arg-type]
        basis = relative.v if source == "accepted" else relative.v + relative.dv
        if reason == "brake-steer" or reason == "brake-hold":
            a = engine_module.fallback_acceleration(basis, self.params.B, self.params.T)
            return msgspec.structs.replace(
                sent, v_basis=basis, a=a, v_target=max(0.0, basis + a * self.params.T)
            )
        return msgspec.structs.replace(
            sent, v_basis=basis, v_target=max(0.0, basis + sent.a * self.params.T)
        )

    monkeypatch.setattr(Engine, "_command", with_basis)
    clean = run_audit(simulate(tmp_path / "clean", steps=80)).runs[0]
    assert "contract" not in clean.findings_total and clean.ok, clean.findings

    made = [0]

    def off(self: Engine, *args: object, **kwargs: object) -> Command:
        sent = with_basis(self, *args, **kwargs)  # type: ignore[arg-type]
        made[0] += 1
        if made[0] % 7 == 3:
            return msgspec.structs.replace(sent, v_basis=sent.v_basis + 0.5)
        return sent

    monkeypatch.setattr(Engine, "_command", off)
    run = run_audit(simulate(tmp_path / "off", steps=80)).runs[0]
    assert run.commands.by_field.get("v_basis", 0) >= 5, run.commands
    assert not run.ok


# ------------------------------------------------------------------ the chained config


def test_params_not_the_chained_configs_are_flagged(tmp_path: Path) -> None:
    """The config the gateway logged says eps = 0.5, the engine decided with eps = 1:
    every decision's params are checked against the (chained) config."""
    from test_audit import PARAMS

    engine = {
        "vehicle": "r1",
        "params": {**msgspec.to_builtins(PARAMS), "eps": 0.5},
        "max_clock_skew_s": 0.0,
        "actuation_bound_s": 0.0,
    }
    run = run_audit(simulate(tmp_path / "p", steps=30, metadata_engine=engine)).runs[0]
    assert run.chain.metadata_chained is True
    messages = _messages(run, "config")
    assert messages and "eps=0.5" in messages[0]
    assert not run.ok


def test_a_rewritten_config_fails_the_audit(tmp_path: Path) -> None:
    """Deleting max_state_age_s from the logged config: the chain breaks at the start
    record (the config is chained), so the audit fails."""
    (log,) = simulate(tmp_path / "c", steps=30)
    out = tmp_path / "rewritten.mcap"

    def delete_max_state_age(name: str, metadata: dict[str, str]) -> dict[str, str]:
        if "config" in metadata:
            config = json.loads(metadata["config"])
            del config["engine"]["max_state_age_s"]
            metadata["config"] = json.dumps(config)
        return metadata

    rewrite_mcap(log, out, metadata=delete_max_state_age)
    run = run_audit(out).runs[0]
    assert run.chain.status == "broken" and "metadata not as chained" in (run.chain.reason or "")
    assert not run.ok
    # an untouched copy audits clean: the break is the rewrite
    same = tmp_path / "same.mcap"
    copy_mcap(log, same)
    assert run_audit(same).runs[0].ok


# ------------------------------------------------------------------ a crossed goal ball


def _crossing_log(directory: Path, north: float, gap_ms: float = 55.0) -> Path:
    """A rover at 40 m/s on a line through C (vh 45), sampled 1.1 m before and 1.1 m
    after C: no sample in its ball, the chord through it (``north`` = 0) or beside it.
    ``gap_ms``: the time between the last two samples; the watchdog decides (it brakes on
    the stale state) every T meanwhile."""
    from roverguard.decisionlog.writer import DecisionLogWriter
    from roverguard.gateway.plan import plan_from_bytes
    from roverguard.gateway.runtime import Gateway, register_log_topics
    from roverguard.gateway.service import plan_record
    from roverguard.schemas.config import EngineConfig
    from roverguard.schemas.messages import Setpoint, StateSample
    from test_audit import FakeClock
    from test_execution_rules import PARAMS, plan_scd_data

    directory.mkdir(parents=True)
    plan_bytes = json.dumps(plan_scd_data(vh_c=45.0)).encode()
    plan_file = directory / "scd.json"
    plan_file.write_bytes(plan_bytes)
    plan = plan_from_bytes(plan_bytes, "json", "scd.json")
    config = EngineConfig(vehicle="r1", params=PARAMS, max_clock_skew_s=0.001)
    engine = Engine(config, plan)
    writer = DecisionLogWriter(
        directory,
        stem="r1",
        metadata={"config": json.dumps({"engine": msgspec.to_builtins(config)})},
        attachments=[(plan_file.name, plan_bytes)],
    )
    register_log_topics(writer)
    clock = FakeClock()
    gateway = Gateway(engine, log=writer, clock=clock)
    gateway.log_plan(plan_record(plan, plan_file, plan_bytes))
    seq = 0
    for east, step_ms in ((57.0, 0.0), (58.9, 47.5), (61.1, gap_ms)):
        while step_ms > 100.0:  # a decision every T while the states stay away
            clock.ns += 100_000_000
            step_ms -= 100.0
            gateway.tick()
        clock.ns += round(step_ms * 1_000_000)
        seq += 1
        now = clock()
        gateway.on_state(
            StateSample(
                vehicle="r1", seq=seq, stamp_ns=now.wall_ns, east=east, north=north, psi=0.0, v=40.0
            ),
            transport="test",
        )
        if seq == 1:
            seq += 1
            gateway.on_setpoint(
                Setpoint(vehicle="r1", seq=seq, stamp_ns=now.wall_ns, waypoint="C", k=0.0, a=0.0),
                transport="test",
            )
    gateway.shutdown()
    (path,) = writer.paths
    return path


def test_a_ball_crossed_between_two_samples_is_replayed_as_reached(tmp_path: Path) -> None:
    through = run_audit([_crossing_log(tmp_path / "through", 0.0)]).runs[0]
    assert through.progress_departures == 0, _messages(through, "progress")
    assert "progress" not in _kinds(through)


def test_a_crossing_after_a_gap_longer_than_the_engines_history_is_judged_as_it_judges(
    tmp_path: Path,
) -> None:
    """The engine keeps the curvatures in force for max_state_age_s + max_clock_skew_s
    + T before its newest decision; a crossing since a state older than that is judged
    with the largest curvature Ann admits (1/eps), so it is not certain, and the engine
    does not advance. The audit's replay keeps the same history: it agrees (found in a
    fleet run on a loaded host: the audit replayed an advance the engine did not make)."""
    run = run_audit([_crossing_log(tmp_path / "gap", 0.0, gap_ms=350.0)]).runs[0]
    assert run.progress_departures == 0, _messages(run, "progress")


def test_an_engine_that_claims_a_crossing_it_did_not_make_is_caught(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(Engine, "_passed_through", lambda self, wp, previous, sample, now: True)
    beside = run_audit([_crossing_log(tmp_path / "beside", 1.1)]).runs[0]
    assert beside.progress_departures >= 1


def test_a_setpointless_brake_steer_is_checked_on_the_engines_box_or_the_audits(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fallback without a setpoint (a tick, the shutdown) steers on the box the engine
    logged (a prediction the audit rebuilds to within rounding, and checks to contain
    its own): the arc through either centre passes, any other k is a mismatch."""
    original = Engine._command
    steered = [0]

    def off(
        self: Engine, now: object, source: str, reason: str, *rest: object, **kw: object
    ) -> Command:
        sent = original(self, now, source, reason, *rest, **kw)  # type: ignore[arg-type]
        if reason == "brake-steer" and sent.setpoint_seq is None:
            steered[0] += 1
            return msgspec.structs.replace(sent, k=sent.k * 1.001 + 1e-6)
        return sent

    clean = run_audit(simulate(tmp_path / "clean", steps=80)).runs[0]
    assert clean.ok, clean.findings
    monkeypatch.setattr(Engine, "_command", off)
    run = run_audit(simulate(tmp_path / "off", steps=80)).runs[0]
    assert steered[0] >= 1
    assert run.commands.by_field.get("k", 0) >= steered[0], run.findings_total
    assert not run.ok


def test_the_audits_fallback_acceleration_equals_the_models() -> None:
    """Two derivations of the brake that does not reverse (the model's steps the rounded
    quotient toward zero, the audit's rounds it up) give the same float."""
    import math
    import random

    from roverguard.audit.commands import fallback_acceleration as audits
    from roverguard.monitor.model import fallback_acceleration as models

    rng = random.Random(8)
    for _ in range(50000):
        v = rng.choice([rng.uniform(0.0, 30.0), rng.uniform(0.0, 1e-6), 10 ** rng.uniform(-300, 3)])
        T = rng.choice([0.1, 0.05, rng.uniform(1e-3, 1.0), 10 ** rng.uniform(-5, 1)])
        B = rng.choice([1.5, rng.uniform(0.1, 10.0), v / T, math.nextafter(v / T, 0.0)])
        assert repr(audits(v, B, T)) == repr(models(v, B, T)), (v, B, T)
    assert audits(0.0, 1.5, 0.1) == models(0.0, 1.5, 0.1) == 0.0
