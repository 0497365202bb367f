"""PX4 rovers' execution limits (issue 14): ``[px4_zenoh.params]`` in PX4's units ->
ExecutionLimits (gateway/execution_limits.py ``px4_rover_limits``), the start-up refusals,
rule 7a in the engine, and the PX4 emulator driving only what was checked."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import pytest
from arcstream import ArcStream
from gatewaytoml import px4_gateway_config
from mcaputil import logged_decisions
from netutil import free_port, wait_for
from roverguard.gateway.execution_limits import px4_rover_limits, px4_unrealisable
from roverguard.gateway.service import ConfigError, build, check
from roverguard.schemas.execution import ExecutionLimits
from roverguard.schemas.model import ModelParams
from roverguard.schemas.px4_zenoh import Px4RoverLimitParams
from roverguard.sim.px4_zenoh_vehicle import Px4RoverParams, Px4ZenohVehicle, params_section
from test_engine import Rig
from test_execution_limits import rejected_for_its_turn_rate

MODEL = ModelParams(A=3.5, B=1.5, T=0.1, eps=1.0)
STATED = Px4RoverLimitParams(
    RO_YAW_RATE_LIM=90.0,
    RO_YAW_ACCEL_LIM=-1.0,
    RO_YAW_DECEL_LIM=-1.0,
    RO_YAW_RATE_TH=0.0,
    RO_SPEED_LIM=5.0,
    RO_ACCEL_LIM=3.5,
    RO_DECEL_LIM=1.5,
)


def test_px4_units_degrees_and_minus_one_disables() -> None:
    assert px4_rover_limits(STATED) == ExecutionLimits(
        turn_rate_max_rad_s=math.pi / 2, accel_max_mps2=3.5, decel_max_mps2=1.5
    )
    slewed = msgspec.structs.replace(
        STATED, RO_YAW_ACCEL_LIM=180.0, RO_YAW_DECEL_LIM=90.0, RO_ACCEL_LIM=-1.0
    )
    limits = px4_rover_limits(slewed)
    # One slew limit both ways: the tighter of the two (deg/s^2 -> rad/s^2).
    assert limits.turn_accel_max_rad_s2 == pytest.approx(math.pi / 2)
    assert limits.accel_max_mps2 == 0.0  # -1: no limit
    only_decel = msgspec.structs.replace(STATED, RO_YAW_DECEL_LIM=45.0)
    assert px4_rover_limits(only_decel).turn_accel_max_rad_s2 == pytest.approx(math.pi / 4)
    assert px4_rover_limits(STATED).lateral_accel_max_mps2 == 0.0  # PX4 has none


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"RO_YAW_RATE_LIM": 0.0}, "RO_YAW_RATE_LIM = 0"),
        ({"RO_SPEED_LIM": -1.0}, "RO_SPEED_LIM = -1"),
        ({"RO_YAW_RATE_TH": 3.0}, "RO_YAW_RATE_TH = 3 deg/s"),
        ({"RO_DECEL_LIM": 1.0}, "RO_DECEL_LIM = 1 m/s^2 but the model brakes at B = 1.5"),
    ],
)
def test_unrealisable_px4_parameters(change: dict[str, float], needle: str) -> None:
    assert px4_unrealisable(STATED, MODEL) is None
    assert px4_unrealisable(msgspec.structs.replace(STATED, RO_DECEL_LIM=-1.0), MODEL) is None
    why = px4_unrealisable(msgspec.structs.replace(STATED, **change), MODEL)
    assert why is not None and needle in why, why


def test_every_px4_parameter_is_required_and_finite() -> None:
    fields = msgspec.to_builtins(STATED)
    del fields["RO_YAW_RATE_TH"]
    with pytest.raises(msgspec.ValidationError, match="RO_YAW_RATE_TH"):
        msgspec.convert(fields, Px4RoverLimitParams)
    with pytest.raises(msgspec.ValidationError, match="RO_ACCEL_LIM"):
        msgspec.convert(
            {**msgspec.to_builtins(STATED), "RO_ACCEL_LIM": math.nan}, Px4RoverLimitParams
        )


def test_engine_rejects_a_yaw_rate_above_ro_yaw_rate_lim() -> None:
    """RO_YAW_RATE_LIM = 0.3 deg/s (0.00524 rad/s): k = 0.002 at 2 m/s (0.004 rad/s)
    passes, k = 0.004 (0.008 rad/s) is rejected by rule 7a (both are monitor-safe)."""
    low = px4_rover_limits(msgspec.structs.replace(STATED, RO_YAW_RATE_LIM=0.3))
    rig = Rig(execution_limits=low)
    rig.state(0.0, 0.0, v=2.0)
    assert rig.setpoint(k=0.002, a=0.0).record.outcome == "accepted"
    rejected_for_its_turn_rate(rig)
    # Without the PX4 limits the same command passes: the rejection is rule 7a's.
    free = Rig()
    free.state(0.0, 0.0, v=2.0)
    assert free.setpoint(k=0.004, a=0.0).record.outcome == "accepted"


# -- the gateway config -------------------------------------------------------------------
def test_the_gateway_refuses_to_start_unless_told_realisable_px4_parameters(
    tmp_path: Path,
) -> None:
    ports = (free_port(), free_port())
    stated = params_section(STATED)
    assert "ok" in check(px4_gateway_config(tmp_path, *ports, stated))
    with pytest.raises(ConfigError, match=r"`\$\.px4_zenoh\.params`: missing: .*RO_YAW_RATE_LIM"):
        check(px4_gateway_config(tmp_path, *ports, ""))
    threshold = params_section(msgspec.structs.replace(STATED, RO_YAW_RATE_TH=3.0))
    with pytest.raises(ConfigError, match="cannot realise the model: RO_YAW_RATE_TH = 3"):
        check(px4_gateway_config(tmp_path, *ports, threshold))
    with pytest.raises(ConfigError, match=r"`\$\.engine\.speed_cap_mps`: 6.0 m/s is above"):
        check(px4_gateway_config(tmp_path, *ports, stated, engine_extra="speed_cap_mps = 6.0\n"))
    with pytest.raises(
        ConfigError, match=r"unknown field `RO_ACCEL_MAX` - at `\$\.px4_zenoh\.params`"
    ):
        check(px4_gateway_config(tmp_path, *ports, stated.replace("RO_ACCEL_LIM", "RO_ACCEL_MAX")))


# -- the emulator drives only what was checked -------------------------------------------
LOW_RATE_LIM_DEG_S = 4.0
"""0.0698 rad/s: on the plan's arc (k ~ 0.025 1/m) reached at about 2.8 m/s."""


@pytest.mark.network
@pytest.mark.parametrize("told_deg_s", [LOW_RATE_LIM_DEG_S, 90.0], ids=["told", "told-looser"])
def test_emulator_with_a_low_yaw_rate_limit_drives_the_checked_curvature(
    tmp_path: Path, told_deg_s: float
) -> None:
    """The controller follows the arc and speeds up to 3.5 m/s; with RO_YAW_RATE_LIM =
    4 deg/s the arc's yaw rate k v passes the cap near 2.8 m/s. Told the vehicle's
    value, the gateway rejects those commands (execution-limit), so the emulator never
    has to clip a yaw rate: what it drives under an accepted command is the checked
    curvature. Told a looser one (90 deg/s: a wrong config), the gateway lets them
    through and the emulator clips: the check, not luck, kept the curvature."""
    told = told_deg_s == LOW_RATE_LIM_DEG_S
    rover = Px4RoverParams(
        RO_SPEED_LIM=5.0,
        RO_ACCEL_LIM=3.5,
        RO_DECEL_LIM=1.5,
        RO_YAW_RATE_LIM=LOW_RATE_LIM_DEG_S,
        COM_OF_LOSS_T=0.5,
    )
    controller_port, px4_port = free_port(), free_port()
    vehicle = Px4ZenohVehicle(
        listen=[f"tcp/127.0.0.1:{px4_port}"], rover=rover, sensed_key="sim/rover1/sensed"
    ).start()
    stated = msgspec.structs.replace(rover.stated(), RO_YAW_RATE_LIM=told_deg_s)
    config = px4_gateway_config(tmp_path, controller_port, px4_port, params_section(stated))
    service = build(config)
    controller: ArcStream | None = None
    try:
        limits = service.gateway.engine.config.execution_limits
        assert limits is not None
        assert limits.turn_rate_max_rad_s == pytest.approx(math.radians(told_deg_s))
        assert service.gateway.engine.config.speed_cap_mps == 5.0  # RO_SPEED_LIM
        service.start()
        assert wait_for(lambda: service.gateway.latest_state() is not None, timeout=10.0)
        controller = ArcStream(service, controller_port, lambda: vehicle.snapshot()[1], 3.5)
        if told:
            assert wait_for(
                lambda: service.gateway.engine.counters.rejected.get("execution-limit", 0) >= 3,
                timeout=20.0,
            ), (service.gateway.engine.counters.rejected, vehicle.snapshot())
        else:
            assert wait_for(lambda: vehicle.binds["rate"] >= 3, timeout=20.0), vehicle.binds
    finally:
        if controller is not None:
            controller.close()
        service.close()
        vehicle.close()
    cap = math.radians(LOW_RATE_LIM_DEG_S)
    with vehicle._lock:
        trace = list(vehicle.trace)
        binds = dict(vehicle.binds)
    # The vehicle drove (the arc's yaw rate came close to the cap).
    assert max(abs(rate) for _, _, _, rate in trace) > 0.5 * cap
    decisions = logged_decisions(sorted((tmp_path / "logs").glob("*.mcap")))
    assert any(d.outcome == "accepted" for d in decisions)
    if not told:
        assert service.gateway.engine.counters.rejected.get("execution-limit", 0) == 0
        return
    # It never had to cut a yaw rate: every rate it was sent is one the gateway checked.
    assert binds["rate"] == 0, binds
    turn_rate = [
        d
        for d in decisions
        if d.outcome == "rejected"
        and any(r.startswith("execution-limit turn-rate") for r in d.reasons)
    ]
    assert turn_rate, [d.reasons for d in decisions if d.outcome == "rejected"][:5]
