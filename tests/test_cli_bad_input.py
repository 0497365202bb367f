"""Bad input to the CLI: a clear message naming the option or file and the bad value,
exit status 2, never a traceback; and the demo fails when one of its processes dies."""

from __future__ import annotations

import re
import subprocess
import sys
import time
import typing
from pathlib import Path
from typing import Any

import msgspec
import pytest
from roverguard.gateway.cli import app
from roverguard.sim.worlds import world_path
from typer.testing import CliRunner, Result

runner = CliRunner()


def _usage_error(result: Result, *needles: str) -> None:
    """Exit status 2, every needle in stderr, no exception but the exit, no traceback."""
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(
        result.exception
    )
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in result.stderr, (needle, result.stderr)


def _must_not_run(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError("bad input must be refused before anything runs")


# roverguard demo: options are validated before any process starts.


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--controller", "XX"], ["--controller", "'XX'", "PD3", "liveness"]),
        (["--vehicle", "car"], ["--vehicle", "'car'", "ideal, bicycle"]),
        (["--worlds", "mars"], ["--worlds", "'mars'", "rect, turns, clover"]),
        (["--worlds", "rect,rect"], ["--worlds", "'rect'", "twice"]),
        (["--worlds", ","], ["--worlds", "at least one"]),
        (["--time-scale", "-1"], ["--time-scale", "-1.0", "> 0"]),
        (["--time-scale", "nan"], ["--time-scale", "nan"]),
        (["--budget", "0"], ["--budget", "0.0", "> 0"]),
    ],
)
def test_demo_rejects_bad_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], needles: list[str]
) -> None:
    import roverguard.sim.demo

    monkeypatch.setattr(roverguard.sim.demo, "run_demo", _must_not_run)
    result = runner.invoke(app, ["demo", "--out", str(tmp_path / "demo"), "-q", *args])
    _usage_error(result, "roverguard demo: ", *needles)


def test_demo_out_that_is_a_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import roverguard.sim.demo

    monkeypatch.setattr(roverguard.sim.demo, "run_demo", _must_not_run)
    file = tmp_path / "file"
    file.write_text("")
    result = runner.invoke(app, ["demo", "--out", str(file), "-q"])
    _usage_error(result, "--out", str(file), "not a directory")


def test_demo_bad_world_has_no_traceback_in_a_real_process(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "roverguard.gateway.cli", "demo", "--worlds", "mars", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "ValueError" not in result.stderr
    assert "roverguard demo: --worlds: unknown world 'mars'" in result.stderr
    assert not (tmp_path / "roverguard-demo" / "config").exists()  # nothing was started


@pytest.mark.network
def test_demo_fails_when_a_child_process_dies(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A controller that dies at once (an unknown name, which the CLI itself refuses, so
    it is slipped past the CLI here) fails the demo quickly: its stderr is shown, exit 1."""
    import roverguard.sim.demo

    real_run_demo = roverguard.sim.demo.run_demo

    def run_demo_with_dying_controller(out: Path, **kwargs: Any) -> Any:
        return real_run_demo(out, **{**kwargs, "controller": "XX"})

    monkeypatch.setattr(roverguard.sim.demo, "run_demo", run_demo_with_dying_controller)
    out = tmp_path / "demo"
    started = time.monotonic()
    result = runner.invoke(
        app, ["demo", "--out", str(out), "--worlds", "rect", "--budget", "20", "-q"]
    )
    elapsed = time.monotonic() - started
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "rect controller exited with status 1" in result.stderr, result.stderr
    assert "unknown controller 'XX'" in result.stderr  # the tail of the child's stderr
    assert "demo FAILED" in result.stdout and "rect controller" in result.stdout
    assert elapsed < 15, f"the demo should stop as soon as a process dies ({elapsed:.1f} s)"
    assert "unknown controller 'XX'" in (out / "processes" / "rect-controller.stderr").read_text()
    assert "demo FAILED" in (out / "summary.txt").read_text()


# roverguard verify --key-file


def test_verify_missing_key_file(tmp_path: Path) -> None:
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    missing = tmp_path / "missing.key"
    result = runner.invoke(app, ["verify", str(log), "--key-file", str(missing)])
    _usage_error(result, "roverguard verify: key file", str(missing), "cannot read")


def test_verify_empty_key_file_names_the_file(tmp_path: Path) -> None:
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    empty = tmp_path / "empty.key"
    empty.write_bytes(b"\n")
    result = runner.invoke(app, ["verify", str(log), "--key-file", str(empty)])
    _usage_error(result, "roverguard verify: key file", str(empty), "1 to 64 bytes, got 0")


# roverguard sim study: lists are validated before the study runs.


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--seeds", "1,x"], ["--seeds", "'x'", "not an integer"]),
        (["--seeds", ""], ["--seeds", "at least one"]),
        (["--worlds", "nowhere"], ["--worlds", "'nowhere'", "rect, turns, clover"]),
        (["--controllers", "PD1,XX"], ["--controllers", "'XX'", "BB, PD1"]),
        (["--vehicle", "car"], ["--vehicle", "'car'", "ideal, bicycle"]),
        (["--csv", "/nonexistent-dir/rows.csv"], ["--csv", "/nonexistent-dir", "does not exist"]),
    ],
)
def test_sim_study_rejects_bad_options(
    monkeypatch: pytest.MonkeyPatch, args: list[str], needles: list[str]
) -> None:
    import roverguard.sim.study

    monkeypatch.setattr(roverguard.sim.study, "study_main", _must_not_run)
    result = runner.invoke(app, ["sim", "study", *args])
    _usage_error(result, "roverguard sim study: ", *needles)


def test_sim_study_passes_canonical_names(monkeypatch: pytest.MonkeyPatch) -> None:
    import roverguard.sim.study

    calls: list[tuple[Any, ...]] = []

    def fake_study_main(*args: Any, **kwargs: Any) -> str:
        calls.append(args)
        return "table"

    monkeypatch.setattr(roverguard.sim.study, "study_main", fake_study_main)
    result = runner.invoke(
        app,
        ["sim", "study", "--worlds", "RECT, turns", "--controllers", "pd1,BB", "--seeds", "3,1",
         "--vehicle", "Ideal"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert calls == [(("rect", "turns"), ("PD1", "BB"), (3, 1), "ideal")]


def test_sim_study_bad_seed_has_no_traceback_in_a_real_process() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "roverguard.gateway.cli", "sim", "study", "--seeds", "1,x"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "ValueError" not in result.stderr
    assert "roverguard sim study: --seeds: 'x' is not an integer" in result.stderr


# roverguard plan check: A, B, T, eps are validated as ModelParams.


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--A", "-1"], ["--A -1.0", "> 0"]),
        (["--T", "0"], ["--T 0.0", "> 0"]),
        (["--B", "nan"], ["--B nan"]),
        (["--eps", "inf"], ["--eps inf", "finite"]),
    ],
)
def test_plan_check_rejects_bad_model_params(args: list[str], needles: list[str]) -> None:
    result = runner.invoke(app, ["plan", "check", str(world_path("rect")), *args])
    _usage_error(result, "roverguard plan check: ", *needles)
    assert "ok" not in result.stdout.split()


# roverguard gateway --help documents every config field, generated from the schema.


def _config_structs() -> dict[str, type[msgspec.Struct]]:
    """Every Struct of the gateway config, by TOML table ("" = top level)."""
    from roverguard.schemas.config import GatewayConfig

    found: dict[str, type[msgspec.Struct]] = {}

    def walk(cls: type[msgspec.Struct], table: str) -> None:
        found[table] = cls
        hints = typing.get_type_hints(cls)
        for name in cls.__struct_fields__:
            for candidate in (hints[name], *typing.get_args(hints[name])):
                if isinstance(candidate, type) and issubclass(candidate, msgspec.Struct):
                    walk(candidate, f"{table}.{name}" if table else name)

    walk(GatewayConfig, "")
    return found


def test_gateway_help_lists_every_config_field() -> None:
    from roverguard.schemas.config import EngineConfig, FoxgloveConfig, GatewayConfig, LogConfig
    from roverguard.schemas.execution import ExecutionLimits
    from roverguard.schemas.mavlink import MavlinkConfig
    from roverguard.schemas.model import ModelParams
    from roverguard.schemas.px4_zenoh import Px4RoverLimitParams, Px4ZenohConfig
    from roverguard.schemas.ros2 import Ros2Config
    from roverguard.schemas.zenoh import ZenohConfig

    structs = _config_structs()
    assert set(structs.values()) == {
        GatewayConfig,
        EngineConfig,
        ModelParams,
        ExecutionLimits,
        LogConfig,
        ZenohConfig,
        MavlinkConfig,
        Ros2Config,
        Px4ZenohConfig,
        Px4RoverLimitParams,
        FoxgloveConfig,
    }
    result = runner.invoke(app, ["gateway", "--help"])
    assert result.exit_code == 0, result.output
    text = result.output
    # Each table's block: from its heading (not eaten as Rich markup) to the next one.
    starts = {
        table: text.index(f"[{table}] (" if table else "Top-level fields:") for table in structs
    }
    ends = sorted([*starts.values(), len(text)])
    for table, cls in structs.items():
        block = text[starts[table] : ends[ends.index(starts[table]) + 1]]
        for name in cls.__struct_fields__:
            if (f"{table}.{name}" if table else name) in structs:
                continue  # a nested table: its own heading
            entry = rf"^\s+{re.escape(name)} (=|\(required)"
            assert re.search(entry, block, re.MULTILINE), (table, name, block)
    # Defaults and choices come with the names.
    for needle in ("baud = 115200", '"router"', 'command_frame = "body_ned"', "tick_s = 0.002"):
        assert needle in text, needle
    # The top-level listing still shows the short summary only.
    summary = runner.invoke(app, ["--help"])
    assert summary.exit_code == 0 and "Run the gateway" in summary.output
    assert "baud" not in summary.output
