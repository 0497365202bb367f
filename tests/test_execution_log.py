"""The execution limits in force are in the decision log, and the audit re-checks every
accepted command against them (audit/execution.py): limits set at run time (an
ArduPilot Rover's parameters, ``Gateway.on_vehicle_limits``) are logged on
``/<vehicle>/execution_limits``; those of the config (a PX4 rover's
``[px4_zenoh.params]``) are in the chained config."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import msgspec
import pytest
import test_audit
from mcap.reader import make_reader
from roverguard.audit.execution import execution_clause_failed
from roverguard.gateway.runtime import Gateway
from roverguard.schemas.config import EngineConfig
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.messages import StateSample
from test_audit import run_audit, simulate

# Rect's PD proposals accelerate at 1.5 m/s^2 (and 9 now and then): above accel_max.
LIMITS = ExecutionLimits(turn_rate_max_rad_s=0.5, accel_max_mps2=1.0)
CHANGE_AT = 100  # the state seq at which the vehicle reports LIMITS


class ReportsLimits(Gateway):
    """A gateway whose vehicle reports LIMITS at state CHANGE_AT (as the ArduPilot
    profile does once it has read the parameters)."""

    def on_state(self, sample: StateSample, *, transport: str) -> None:
        if sample.seq == CHANGE_AT:
            self.on_vehicle_limits(LIMITS)
        super().on_state(sample, transport=transport)


class LogsButIgnoresLimits(ReportsLimits):
    """A deliberate bug: the limits are logged but the engine does not check them."""

    def on_vehicle_limits(self, limits: ExecutionLimits | None) -> None:
        super().on_vehicle_limits(limits)
        self.engine.set_vehicle_limits(None)


def _limit_records(paths: list[Path]) -> list[Any]:
    found = []
    for path in paths:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                if channel.topic == "/r1/execution_limits":
                    found.append(message)
    return found


def test_runtime_limits_are_logged_and_the_audit_passes_what_the_engine_checked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(test_audit, "Gateway", ReportsLimits)
    paths = simulate(tmp_path / "log")
    assert len(_limit_records(paths)) == 1
    report = run_audit(paths)
    assert report.runs[0].ok, [f.message for run in report.runs for f in run.findings]
    assert report.runs[0].stats.accepted > 0


def test_the_audit_fails_accepts_the_logged_limits_reject(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(test_audit, "Gateway", LogsButIgnoresLimits)
    report = run_audit(simulate(tmp_path / "log"))
    assert not report.runs[0].ok
    messages = [f.message for f in report.runs[0].findings if f.kind == "unsound-accept"]
    assert messages and all("execution limits in force" in m for m in messages), messages
    assert any("accel a = 1.5 > 1 m/s^2" in m for m in messages), messages[:3]


def test_configured_limits_are_rechecked_from_the_chained_config(tmp_path: Path) -> None:
    """No record: the config's ``engine.execution_limits`` are in force from the start
    (a PX4 rover's stated parameters end up there). The engine enforced them: pass; a
    config claiming tighter limits than were enforced: the audit fails the accepts."""
    limits = msgspec.to_builtins(LIMITS)
    paths = simulate(tmp_path / "ok", config_options={"execution_limits": LIMITS})
    assert run_audit(paths).runs[0].ok
    engine = EngineConfig(vehicle="r1", params=test_audit.PARAMS, **test_audit.CONTRACT_NEUTRAL)  # type: ignore[arg-type]
    tighter = {**msgspec.to_builtins(engine), "execution_limits": limits}
    report = run_audit(simulate(tmp_path / "claimed", metadata_engine=tighter))
    assert any(
        f.kind == "unsound-accept" and "execution limits" in f.message
        for f in report.runs[0].findings
    )


def test_exact_clauses_at_the_boundary() -> None:
    """Binary-exact numbers: on the boundary passes, past it fails."""
    limits = ExecutionLimits(turn_rate_max_rad_s=0.5, turn_accel_max_rad_s2=1.0)
    v, T = Fraction(4), 0.25
    assert execution_clause_failed(limits, 0.125, 0.0, v, 0.0625, T) is None  # 0.5 exactly
    why = execution_clause_failed(limits, 0.125, 0.5, v, 0.0625, T)  # at 4.125 m/s
    assert why is not None and why.startswith("turn rate"), why
    # The slew from the command in force: |0.125 - 0.0625| 4 = 0.25 = 1.0 x T; from 0: 0.5.
    why = execution_clause_failed(limits, 0.125, 0.0, v, 0.0, T)
    assert why is not None and why.startswith("slew"), why
