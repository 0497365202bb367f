"""The gateway.toml pieces the process tests share: one place for the [engine] table
with the tests' model parameters, so a config written by a test differs from another
only in what that test is about."""

from __future__ import annotations

from pathlib import Path

from roverguard.schemas.model import ModelParams

MODEL_PARAMS = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
"""The model parameters of the test configs (docs/model.md, "Reference settings")."""


def engine_toml(
    vehicle: str = "rover1", extra: str = "", params: ModelParams = MODEL_PARAMS
) -> str:
    """The [engine] table for ``vehicle`` with ``params``; ``extra`` is more [engine]
    lines (each ending in a newline), written before [engine.params]."""
    return (
        f'[engine]\nvehicle = "{vehicle}"\n{extra}[engine.params]\n'
        f"A = {params.A}\nB = {params.B}\nT = {params.T}\neps = {params.eps}\n"
    )


PX4_ARC_PLAN = """
name = "line"
start = "a"
[[waypoints]]
id = "a"
east = 0.0
north = 0.0
vl = 0.0
vh = 5.0
[[waypoints]]
id = "b"
east = 40.0
north = 40.0
vl = 0.0
vh = 5.0
[[segments]]
kind = "arc"
from = "a"
to = "b"
k = 0.025
"""
"""The PX4 gateway tests' plan: a quarter circle of radius 40 m to the left, a to b."""
PX4_STALENESS_LIMITS = "max_setpoint_age_s = 0.2\nmax_clock_skew_s = 0.02\nmax_state_age_s = 0.2\n"


def px4_gateway_config(
    tmp_path: Path, controller_port: int, px4_port: int, params: str, engine_extra: str = ""
) -> Path:
    """A gateway.toml in ``tmp_path`` (and its plan, :data:`PX4_ARC_PLAN`): the
    controller's Zenoh router on ``controller_port``, the PX4 side a client of
    tcp/127.0.0.1:``px4_port`` told ``params`` (a ``[px4_zenoh.params]`` section);
    ``engine_extra`` more [engine] lines."""
    (tmp_path / "plan.toml").write_text(PX4_ARC_PLAN)
    config = tmp_path / "gateway.toml"
    config.write_text(
        f"""
plan = "plan.toml"
{engine_toml(extra=PX4_STALENESS_LIMITS + engine_extra)}[log]
directory = "{tmp_path / "logs"}"
[zenoh]
mode = "router"
listen = ["tcp/127.0.0.1:{controller_port}"]
[px4_zenoh]
stream_hz = 50
{params}[px4_zenoh.session]
mode = "client"
connect = ["tcp/127.0.0.1:{px4_port}"]
"""
    )
    return config
