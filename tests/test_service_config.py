"""Gateway configurations that cannot be used fail before anything opens, with an error
naming the file and the field (gateway/service.py ``build``, schemas/config.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from roverguard.gateway.service import ConfigError, build, load_config
from roverguard.sim.worlds import world_path

# wp_speed: the autopilot's speed cap (the engine checks commands as capped), above the
# plan's highest vl.
MAVLINK = '[mavlink]\ncontroller = "udpin:127.0.0.1:14540"\nvehicle = "udpout:127.0.0.1:14557"\nwp_speed = 20.0\n'
ENGINE = '[engine]\nvehicle = "r1"\n[engine.params]\nA = 1\nB = 1\nT = 0.1\neps = 1\n'


def write(tmp_path: Path, body: str) -> Path:
    config = tmp_path / "gw.toml"
    config.write_text(f'plan = "{world_path("rect")}"\n{ENGINE}{body}')
    return config


@pytest.mark.parametrize(
    "transports",
    [
        "",
        MAVLINK + "enabled = false\n",
        "[zenoh]\nenabled = false\n" + MAVLINK + "enabled = false\n",
    ],
)
def test_a_gateway_with_no_transport_is_refused(tmp_path: Path, transports: str) -> None:
    config = write(tmp_path, transports)
    with pytest.raises(ConfigError, match=r"gw\.toml: no transport: enable `\[zenoh\]` or"):
        load_config(config)


@pytest.mark.parametrize("stem", ["", "../../x", "a/b", ".hidden", "x" * 101])
def test_a_log_stem_that_is_not_a_plain_name_is_refused(tmp_path: Path, stem: str) -> None:
    config = write(tmp_path, MAVLINK + f'[log]\nstem = "{stem}"\n')
    with pytest.raises(ConfigError, match=r"gw\.toml: .* at `\$\.log\.stem`"):
        load_config(config)


def test_a_log_directory_that_is_a_file_is_a_config_error(tmp_path: Path) -> None:
    (tmp_path / "logs").write_text("not a directory")
    config = write(tmp_path, MAVLINK + '[log]\ndirectory = "logs"\n')
    with pytest.raises(ConfigError, match=r"gw\.toml: at `\$\.log\.directory`: cannot use .*logs"):
        build(config)


def test_a_rotation_size_below_the_writer_minimum_is_a_config_error(tmp_path: Path) -> None:
    config = write(tmp_path, MAVLINK + f'[log]\ndirectory = "{tmp_path}"\nrotate_mib = 0.001\n')
    with pytest.raises(
        ConfigError, match=r"gw\.toml: at `\$\.log`: .*rotate_bytes must be >= 4096"
    ):
        build(config)
