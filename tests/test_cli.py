"""Exit codes and messages of the smaller CLI commands."""

from __future__ import annotations

from pathlib import Path

import pytest
from roverguard.gateway.cli import app
from roverguard.sim.worlds import WORLD_NAMES, world_path
from typer.testing import CliRunner

runner = CliRunner()


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("roverguard ")


def test_plan_check_shipped_worlds() -> None:
    for name in WORLD_NAMES:
        result = runner.invoke(app, ["plan", "check", str(world_path(name))])
        assert result.exit_code == 0, result.output
        assert result.output.strip().endswith("ok")


def test_plan_check_reports_findings_and_errors(tmp_path: Path) -> None:
    narrow = tmp_path / "narrow.toml"
    narrow.write_text(
        'name = "n"\nstart = "a"\n'
        'waypoints = [{ id = "a", east = 0.0, north = 0.0, vl = 0.0, vh = 5.0 },\n'
        '             { id = "b", east = 50.0, north = 0.0, vl = 2.0, vh = 2.2 }]\n'
        'segments = [{ kind = "line", from = "a", to = "b" }, { kind = "line", from = "b", to = "a" }]\n'
    )
    result = runner.invoke(app, ["plan", "check", str(narrow)])
    assert result.exit_code == 1
    assert "speed window too narrow at b" in result.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x"}')
    result = runner.invoke(app, ["plan", "check", str(bad)])
    assert result.exit_code == 2
    assert "plan bad.json: at $: Object missing required field `start`" in result.output


def test_gateway_config_errors_name_file_and_field(tmp_path: Path) -> None:
    config = tmp_path / "gw.toml"
    config.write_text(
        f'plan = "{world_path("rect")}"\n[engine]\nvehicle = "r1"\n[engine.params]\nA = -1\nB = 1\nT = 0.1\neps = 1\n'
    )
    result = runner.invoke(app, ["gateway", "--config", str(config), "--quiet"])
    assert result.exit_code == 2
    assert f"config {config}: Expected `float` > 0.0 - at `$.engine.params.A`" in result.output
    config.write_text(
        'plan = "missing.toml"\n[engine]\nvehicle = "r1"\n[engine.params]\nA = 1\nB = 1\nT = 0.1\neps = 1\n'
        '[mavlink]\ncontroller = "udpin:127.0.0.1:14540"\nvehicle = "udpout:127.0.0.1:14557"\n'
    )
    result = runner.invoke(app, ["gateway", "--config", str(config), "--quiet"])
    assert result.exit_code == 2 and "at `$.plan`: cannot read" in result.output
    config.write_text(
        f'plan = "{world_path("rect")}"\n[engine]\nvehicle = "r1"\nbogus = 1\n[engine.params]\nA = 1\nB = 1\nT = 0.1\neps = 1\n'
    )
    result = runner.invoke(app, ["gateway", "--config", str(config), "--quiet"])
    assert result.exit_code == 2 and "unknown field `bogus` - at `$.engine`" in result.output


def test_verify_and_recover_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert runner.invoke(app, ["verify", str(junk)]).exit_code == 2
    assert runner.invoke(app, ["recover", str(junk)]).exit_code == 2


def test_shipped_gateway_config_validates() -> None:
    from roverguard.gateway.service import load_config

    config = load_config(Path(__file__).resolve().parent.parent / "deploy" / "gateway.toml")
    assert config.engine.params.T == 0.1 and config.zenoh is not None
    assert config.zenoh.multicast_scouting is False
    assert config.log.process is True and config.gil_switch_interval_ms == 0.2


def test_gil_switch_interval_out_of_range_is_a_clear_error(tmp_path: Path) -> None:
    from roverguard.gateway.service import ConfigError, load_config

    shipped = Path(__file__).resolve().parent.parent / "deploy" / "gateway.toml"
    text = shipped.read_text().replace("gil_switch_interval_ms = 0.2", "gil_switch_interval_ms = 0")
    bad = tmp_path / "gateway.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"gil_switch_interval_ms"):
        load_config(bad)


def test_verify_says_whether_each_run_closed(tmp_path: Path) -> None:
    from test_decision_log import Tick, copy_mcap, make_writer

    writer = make_writer(tmp_path)
    for n in range(5):
        writer.write("/tick", Tick(n=n), n)
    writer.close()
    (path,) = writer.paths
    result = runner.invoke(app, ["verify", str(path), "--require-closed"])
    assert result.exit_code == 0 and "chain intact" in result.output
    assert "closed cleanly (end record at seq 6)" in result.output
    cut = tmp_path / "cut.mcap"
    copy_mcap(path, cut, drop_seq=6)  # the end record (seq 0 is the start record)
    result = runner.invoke(app, ["verify", str(cut)])
    assert result.exit_code == 0 and "not closed: no end record after seq 5" in result.output
    assert runner.invoke(app, ["verify", str(cut), "--require-closed"]).exit_code == 1
