"""The shipped configurations (issue 14, 4): every gateway config under deploy/ passes
``roverguard gateway --config FILE --check`` from the repository as is; a bad one gives
one line (what and where) and exit 2; the runnable examples run, with the emulators,
for a few seconds (their ports replaced by free ones, their log in a temporary folder).
Every process a test starts, it stops (by pid)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
from netutil import free_port, gateway_argv, stop
from roverguard.gateway.cli import app
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
PLAN = DEPLOY / "plan.toml"
runner = CliRunner()


def gateway_configs() -> list[Path]:
    """Every TOML under deploy/ with an [engine] table (plans have none)."""
    found = []
    for path in sorted(DEPLOY.rglob("*.toml")):
        if "engine" in tomllib.loads(path.read_text(encoding="utf-8")):
            found.append(path)
    return found


def test_the_examples_are_all_there() -> None:
    names = {p.name for p in gateway_configs()}
    for name in (
        "gateway.toml",
        "ardupilot-serial.toml",
        "ardupilot-sitl-udp.toml",
        "mavsdk-offboard.toml",
        "zenoh-native.toml",
        "px4-zenoh.toml",
    ):
        assert name in names, names


@pytest.mark.parametrize("config", gateway_configs(), ids=lambda p: str(p.relative_to(ROOT)))
def test_shipped_config_passes_check(config: Path) -> None:
    from roverguard.schemas.config import GatewayConfig

    if "px4_zenoh" in tomllib.loads(config.read_text()) and (
        "px4_zenoh" not in GatewayConfig.__struct_fields__
    ):
        pytest.skip("the [px4_zenoh] section arrives with the PX4 Zenoh adapter (branch px4)")
    logs = config.parent / "logs"
    existed = logs.exists()
    result = runner.invoke(app, ["gateway", "--config", str(config), "--check"])
    assert result.exit_code == 0, result.output
    assert ": ok (plan 'Yard'" in result.output, result.output
    assert logs.exists() == existed  # --check creates nothing


def check_fails(config: Path, *expected: str) -> str:
    result = runner.invoke(app, ["gateway", "--config", str(config), "--check"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


def example(tmp_path: Path, name: str, **replace: str) -> Path:
    """A copy of an example in ``tmp_path``, the plan absolute, texts replaced."""
    text = (DEPLOY / "examples" / name).read_text()
    text = text.replace('plan = "../plan.toml"', f'plan = "{PLAN}"')
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def test_bad_configs_give_one_line_and_exit_2(tmp_path: Path) -> None:
    # The plan it names is missing.
    bad = example(tmp_path, "zenoh-native.toml")
    bad.write_text(bad.read_text().replace(str(PLAN), "nowhere.toml"))
    check_fails(bad, str(bad), "at `$.plan`", "nowhere.toml")
    # A log key file that does not exist.
    bad = example(
        tmp_path,
        "zenoh-native.toml",
        **{'directory = "logs"': 'directory = "logs"\nhmac_key_file = "log.key"'},
    )
    check_fails(bad, "log key file", "log.key")
    # A log directory that cannot be created (a file is in the way).
    (tmp_path / "afile").write_text("")
    bad = example(
        tmp_path,
        "zenoh-native.toml",
        **{'directory = "logs"': f'directory = "{tmp_path / "afile" / "logs"}"'},
    )
    check_fails(bad, "at `$.log.directory`", "afile")
    # A TLS certificate that does not exist.
    bad = example(
        tmp_path,
        "zenoh-native.toml",
        **{"multicast_scouting = false": 'multicast_scouting = false\ntls_root_ca_file = "ca.pem"'},
    )
    check_fails(bad, "at `$.zenoh`", "ca.pem")
    # A MAVLink signing key others may read.
    key = tmp_path / "vehicle.key"
    key.write_text("ab" * 32)
    key.chmod(0o644)
    bad = example(
        tmp_path,
        "ardupilot-sitl-udp.toml",
        **{
            "max_attitude_age_s = 0.1": f'max_attitude_age_s = 0.1\nvehicle_signing_key_file = "{key}"'
        },
    )
    check_fails(bad, "at `$.mavlink`", "too open")
    # A field that does not exist.
    bad = example(
        tmp_path, "ardupilot-serial.toml", **{"baud = 921600": "baud = 921600\nbaudrate = 1"}
    )
    check_fails(bad, "baudrate")
    # The speed cap the engine checks with differs from the bridge's.
    bad = example(
        tmp_path,
        "mavsdk-offboard.toml",
        **{"max_state_age_s = 0.1": "max_state_age_s = 0.1\nspeed_cap_mps = 5.0"},
    )
    check_fails(bad, "at `$.mavlink.wp_speed`")


# -- the runnable examples -----------------------------------------------------------------
def run_example(
    tmp_path: Path, config: Path, others: list[list[str]], seconds: float
) -> dict[str, Any]:
    """The gateway on ``config`` for ``seconds`` with the ``others`` (vehicle, controller)
    running; its final status (the "stopped" line)."""
    env = dict(os.environ)
    procs: list[subprocess.Popen[Any]] = []
    err = (tmp_path / "gateway.err").open("w")
    try:
        gateway = subprocess.Popen(
            gateway_argv(config, "--duration", str(seconds), "--log-dir", str(tmp_path / "logs")),
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
        )
        procs.append(gateway)
        # The others connect once the gateway listens (a Zenoh client fails at once
        # without its router).
        log = tmp_path / "gateway.err"
        deadline = time.monotonic() + 60.0
        while '"started"' not in log.read_text() and gateway.poll() is None:
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.05)
        for i, argv in enumerate(others):
            out = (tmp_path / f"other{i}.log").open("w")
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", *argv], stdout=out, stderr=subprocess.STDOUT, env=env
                )
            )
        code = gateway.wait(timeout=seconds + 60.0)
    finally:
        for proc in reversed(procs):
            stop(proc)
        err.close()
    text = (tmp_path / "gateway.err").read_text()
    assert code == 0, text[-3000:]
    stopped = [
        json.loads(line)
        for line in text.splitlines()
        if line.startswith("{") and '"stopped"' in line
    ]
    assert stopped, text[-3000:]
    status: dict[str, Any] = stopped[-1]
    assert list((tmp_path / "logs").glob("*.mcap")), "no decision log"
    return status


@pytest.mark.network
@pytest.mark.slow
def test_zenoh_native_example_runs(tmp_path: Path) -> None:
    port = free_port(1)  # SOCK_STREAM
    endpoint = f"tcp/127.0.0.1:{port}"
    config = example(tmp_path, "zenoh-native.toml", **{"tcp/127.0.0.1:7447": endpoint})
    model = ["--A", "1", "--B", "1", "--plan", str(PLAN)]
    status = run_example(
        tmp_path,
        config,
        [
            ["roverguard.sim.zenoh_nodes", "vehicle", "--connect", endpoint, *model],
            ["roverguard.sim.zenoh_nodes", "controller", "--connect", endpoint, *model],
        ],
        seconds=6.0,
    )
    assert status["accepted"] > 10, status
    assert status["malformed"] == 0, status


@pytest.mark.network
@pytest.mark.slow
def test_ardupilot_sitl_udp_example_runs(tmp_path: Path) -> None:
    import socket

    controller, vehicle = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    config = example(
        tmp_path,
        "ardupilot-sitl-udp.toml",
        **{
            "udpin:127.0.0.1:14550": f"udpin:127.0.0.1:{controller}",
            "udpout:127.0.0.1:14551": f"udpout:127.0.0.1:{vehicle}",
        },
    )
    model = ["--A", "1", "--B", "1", "--plan", str(PLAN)]
    status = run_example(
        tmp_path,
        config,
        [
            [
                "roverguard.sim.mavlink_vehicle",
                "--port",
                str(vehicle),
                "--armed",
                *model,
                "--param",
                "WP_SPEED=2.5",
            ],
            [
                "roverguard.sim.mavlink_controller",
                "--connect",
                f"udpout:127.0.0.1:{controller}",
                *model,
            ],
        ],
        seconds=6.0,
    )
    assert status["accepted"] > 10, status
    mavlink = status["transports"]["mavlink"]
    assert mavlink["vehicle"]["states"] > 50, mavlink
    assert mavlink["controller"]["blocked"] == 0, mavlink


def test_example_texts_name_runnable_commands() -> None:
    """The commands in the examples' comments name modules and options that exist."""
    for config in gateway_configs():
        for module in re.findall(r"python -m (roverguard\.[\w.]+)", config.read_text()):
            __import__(module)


def installed_command(line: str, tmp_path: Path) -> list[str]:
    """A command line of the unit or the container with the installed paths mapped to
    the repository's (the config) and a temporary folder (the log)."""
    argv = [arg.strip('[]",') for arg in line.split()]
    argv = argv[argv.index("gateway") :]
    out = []
    for arg in argv:
        if arg == "/etc/roverguard/gateway.toml":
            arg = str(DEPLOY / "gateway.toml")
        elif arg == "/var/log/roverguard":
            arg = str(tmp_path / "log")
        if arg:
            out.append(arg)
    return out


def test_systemd_unit_and_container_run_valid_commands(tmp_path: Path) -> None:
    """The unit's ExecStartPre / ExecStart and the container's ENTRYPOINT + CMD name the
    venv's binary and options the CLI knows: with the shipped config they pass --check."""
    unit = (DEPLOY / "roverguard.service").read_text()
    commands = [line.split("=", 1)[1] for line in unit.splitlines() if line.startswith("Exec")]
    assert len(commands) == 2 and all(
        c.startswith("/opt/roverguard/bin/roverguard gateway") for c in commands
    )
    assert "User=roverguard" in unit and "LogsDirectory=roverguard" in unit
    container = (DEPLOY / "Containerfile").read_text()
    entry = next(line for line in container.splitlines() if line.startswith("ENTRYPOINT"))
    cmd = next(line for line in container.splitlines() if line.startswith("CMD"))
    assert (
        "USER roverguard" in container
        and 'VOLUME ["/etc/roverguard", "/var/log/roverguard"]' in container
    )
    (tmp_path / "log").mkdir()
    for line in [*commands, f"{entry} {cmd.removeprefix('CMD')}"]:
        argv = [a for a in installed_command(line, tmp_path) if a not in ("--check", "--quiet")]
        result = runner.invoke(app, [*argv, "--check"])
        assert result.exit_code == 0, (line, result.output)
